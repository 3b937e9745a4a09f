//! The study's storage in the portal's database ([`crate::db`]: an SQLite file
//! by default, PostgreSQL when the URL is a `postgres://` one); [`Store`]
//! holds either pool and runs the same statements on it through `on_pool!`.
//!
//! Durability: every write is committed before the caller acknowledges it.
//! Rating submissions go through one writer task that commits
//! whatever is waiting as one transaction (group commit, each form in its own
//! savepoint); other writes are one transaction each. SQLite runs in WAL mode
//! with `synchronous = FULL` by default, so an acknowledged rating survives a
//! killed process and a power cut; `synchronous = NORMAL` survives a killed
//! process only. PostgreSQL gets the same group-commit writer.

use crate::design::participant_order;
use crate::questionnaire::Item;
use crate::results::Rating;
use serde::Serialize;
use sqlx::postgres::PgPoolOptions;
use sqlx::sqlite::{SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use std::time::Duration;

pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrating the database: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("unsupported database URL {0:?}: use sqlite://PATH or postgres://...")]
    Url(String),
    #[error("{0}")]
    Invalid(String),
    #[error("not found: {0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
}

pub use crate::db::Pool;
use crate::db::{Backend, sqlite_options};
use crate::on_pool;

#[derive(Clone, Debug)]
pub struct Store {
    /// Reads.
    pool: Pool,
    /// Writes. On SQLite a separate pool of one connection: SQLite has one
    /// writer at a time anyway, and queueing writers on the pool (fair, async)
    /// instead of on SQLite's lock (busy-wait with sleeps, and SQLITE_BUSY
    /// when a read transaction must upgrade) keeps latency flat under load.
    write: Pool,
    /// The group-commit writer of rating submissions (None for a pool from
    /// `from_pool`: one transaction per form).
    writer: Option<tokio::sync::mpsc::Sender<(SubmitJob, SubmitReply)>>,
}

/// SQLite's durability/speed trade-off (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SqliteSync {
    Full,
    Normal,
}

/// Milliseconds since the Unix epoch: the database's clock.
pub use artifacts::now_ms;

/// A random token of `bytes` bytes, hex-encoded (ThreadRng is a CSPRNG).
pub fn random_token(bytes: usize) -> String {
    use rand::RngCore;
    let mut b = vec![0u8; bytes];
    rand::rng().fill_bytes(&mut b);
    hex::encode(b)
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct Video {
    pub sha256: String,
    pub media_type: String,
    pub bytes: i64,
    pub original_name: String,
    pub uploaded_ms: i64,
    /// Playing time read from the container at import (None: not readable,
    /// or imported before durations were read).
    pub duration_ms: Option<i64>,
}

impl Video {
    pub fn extension(&self) -> &'static str {
        if self.media_type == "video/webm" {
            "webm"
        } else {
            "mp4"
        }
    }
    pub fn file_name(&self) -> String {
        format!("{}.{}", self.sha256, self.extension())
    }
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct Study {
    pub id: String,
    pub name: String,
    pub seed: i64,
    pub baseline: String,
    pub attention_check: bool,
    pub created_ms: i64,
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct Condition {
    pub id: String,
    pub study_id: String,
    pub position: i64,
    pub method: String,
    pub scenario: String,
    pub video_sha256: String,
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct Participant {
    pub token: String,
    pub study_id: String,
    pub number: i64,
    pub csrf: String,
    pub order_json: String,
    pub created_ms: i64,
    pub consented_ms: Option<i64>,
    pub completed_ms: Option<i64>,
}

impl Participant {
    /// The condition ids in presentation order.
    pub fn order(&self) -> Vec<String> {
        serde_json::from_str(&self.order_json).unwrap_or_default()
    }
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct Session {
    pub token_sha256: String,
    pub csrf: String,
    pub created_ms: i64,
    pub expires_ms: i64,
    /// The last request seen (moved at most once per [`SESSION_TOUCH_MS`]).
    pub last_seen_ms: i64,
}

/// How stale a session's `last_seen_ms` may get before a request moves it
/// (or a tenth of the idle timeout, if shorter): an idle timeout of minutes
/// needs no write per request.
pub const SESSION_TOUCH_MS: i64 = 60_000;

/// A stored rating with everything the CSV export lists.
#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct ExportRow {
    pub participant: String,
    pub participant_number: i64,
    pub video_sha256: String,
    pub condition_id: String,
    pub method: String,
    pub scenario: String,
    pub item: String,
    pub rating: i64,
    pub order_position: i64,
    pub first_ms: i64,
    pub updated_ms: i64,
    pub revisions: i64,
    /// When the portal first served this participant the video's page.
    pub video_served_ms: Option<i64>,
    /// When it last served it, and how many times.
    pub video_last_served_ms: Option<i64>,
    pub video_serves: Option<i64>,
    pub video_duration_ms: Option<i64>,
}

/// How the portal served one participant one video's page.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::FromRow)]
pub struct VideoView {
    /// The first serve: the watch-time rule's clock.
    pub first_served_ms: i64,
    pub last_served_ms: Option<i64>,
    pub serves: i64,
}

impl ExportRow {
    /// Whether the form was posted before the video could have played to
    /// its end since its page was served (see [`watched_enough`]).
    pub fn early(&self) -> bool {
        !watched_enough(self.video_served_ms, self.video_duration_ms, self.first_ms)
    }
}

/// Slack on the watch-time rule: container durations and the clock are
/// rounded, and a browser may report `ended` a frame early.
pub const WATCH_SLACK_MS: i64 = 500;

/// The server-side watch-time rule: a rating posted at `posted_ms` counts
/// as watched if the video's page was served at least the video's duration
/// before (less [`WATCH_SLACK_MS`]). Never served: not watched. Duration
/// unknown: served is all that can be checked.
pub fn watched_enough(served_ms: Option<i64>, duration_ms: Option<i64>, posted_ms: i64) -> bool {
    match served_ms {
        None => false,
        Some(served) => posted_ms - served + WATCH_SLACK_MS >= duration_ms.unwrap_or(0),
    }
}

/// How long after `now_ms` [`watched_enough`] first holds for a page served
/// at `served_ms` (0: it holds now); None if it was never served.
pub fn watch_wait_ms(served_ms: Option<i64>, duration_ms: Option<i64>, now_ms: i64) -> Option<i64> {
    served_ms.map(|served| (served + duration_ms.unwrap_or(0) - WATCH_SLACK_MS - now_ms).max(0))
}

/// The key of the optional attention-check item (stored with the ratings,
/// left out of the MOS).
pub const ATTENTION_ITEM: &str = "attention_check";
/// The answer the attention check asks for ("Agree").
pub const ATTENTION_EXPECTED: i64 = 4;

/// A new study: its conditions are (method, scenario, video sha256).
#[derive(Debug, Clone)]
pub struct NewStudy {
    pub name: String,
    pub seed: u64,
    pub baseline: String,
    pub attention_check: bool,
    pub conditions: Vec<(String, String, String)>,
}

/// What a submission did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Submitted {
    pub inserted: usize,
    pub updated: usize,
}

/// The methods of a study's conditions, sorted and distinct: the order the
/// blinded labels index.
pub fn methods_of(conditions: &[Condition]) -> Vec<String> {
    let mut m: Vec<String> = conditions.iter().map(|c| c.method.clone()).collect();
    m.sort();
    m.dedup();
    m
}

/// One participant's form for one video, on its way to the database.
#[derive(Debug, Clone)]
struct SubmitJob {
    token: String,
    condition_id: String,
    order_position: usize,
    ratings: Vec<(String, u8)>,
}

type SubmitReply = tokio::sync::oneshot::Sender<Result<Submitted, StoreError>>;

/// The body of a submission on an open transaction `$conn`: refuse unknown or
/// completed participants, then one multi-row upsert for the whole form.
/// Evaluates to `Result<Submitted, StoreError>`; the caller commits.
macro_rules! submit_core {
    ($conn:expr, $job:expr, $now:expr) => {
        async {
            let job: &SubmitJob = $job;
            let now: i64 = $now;
            let completed: Option<Option<i64>> =
                sqlx::query_scalar("SELECT completed_ms FROM participants WHERE token = $1")
                    .bind(&job.token)
                    .fetch_optional(&mut *$conn)
                    .await?;
            match completed {
                None => return Err(StoreError::NotFound("participant".into())),
                Some(Some(_)) => {
                    return Err(StoreError::Conflict(
                        "this participant has completed the study; ratings can no longer be changed"
                            .into(),
                    ));
                }
                Some(None) => {}
            }
            let mut qb = sqlx::QueryBuilder::new(
                "INSERT INTO ratings (participant_token, condition_id, item, rating, order_position, first_ms, updated_ms, revisions) ",
            );
            qb.push_values(&job.ratings, |mut b, (item, r)| {
                b.push_bind(&job.token)
                    .push_bind(&job.condition_id)
                    .push_bind(item.as_str())
                    .push_bind(*r as i64)
                    .push_bind(job.order_position as i64)
                    .push_bind(now)
                    .push_bind(now)
                    .push_bind(0i64);
            });
            qb.push(
                " ON CONFLICT (participant_token, condition_id, item) DO UPDATE \
                 SET rating = excluded.rating, updated_ms = excluded.updated_ms, \
                 revisions = ratings.revisions + 1 RETURNING revisions",
            );
            let revisions: Vec<i64> = qb.build_query_scalar().fetch_all(&mut *$conn).await?;
            let inserted = revisions.iter().filter(|&&r| r == 0).count();
            Ok::<Submitted, StoreError>(Submitted {
                inserted,
                updated: revisions.len() - inserted,
            })
        }
        .await
    };
}

/// Most submissions one group commit takes.
const GROUP_COMMIT_MAX: usize = 256;

/// The writer of rating submissions (SQLite and PostgreSQL): group commit. It takes every submission waiting (up to
/// [`GROUP_COMMIT_MAX`]), runs each in its own savepoint (a refused one is
/// rolled back alone), commits once — one fsync for the group — and only then
/// answers each caller. Under load the groups grow, so throughput rises with
/// the load instead of queueing behind one fsync per form.
async fn group_writer(pool: Pool, mut rx: tokio::sync::mpsc::Receiver<(SubmitJob, SubmitReply)>) {
    let mut group = Vec::with_capacity(GROUP_COMMIT_MAX);
    while rx.recv_many(&mut group, GROUP_COMMIT_MAX).await > 0 {
        let results = group_commit(&pool, &group).await;
        match results {
            Ok(results) => {
                for ((_, reply), r) in group.drain(..).zip(results) {
                    let _ = reply.send(r);
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for (_, reply) in group.drain(..) {
                    let _ = reply.send(Err(StoreError::Invalid(format!(
                        "the ratings were not saved: {msg}"
                    ))));
                }
            }
        }
    }
}

/// Checkpoints the WAL into the database every 250 ms (PASSIVE: never waits
/// for, nor blocks, the writer or readers) until the store is closed.
async fn sqlite_checkpointer(pool: SqlitePool, writer: SqlitePool) {
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        if writer.is_closed() {
            pool.close().await;
            return;
        }
        if let Err(e) = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
            .execute(&pool)
            .await
        {
            if pool.is_closed() {
                return;
            }
            tracing::warn!("WAL checkpoint failed (retrying): {e}");
        }
    }
}

async fn group_commit(
    pool: &Pool,
    group: &[(SubmitJob, SubmitReply)],
) -> Result<Vec<Result<Submitted, StoreError>>, sqlx::Error> {
    use sqlx::Acquire;
    on_pool!(pool, p => {
        let mut conn = p.acquire().await?;
        let mut tx = conn.begin().await?;
        let now = now_ms();
        let mut results = Vec::with_capacity(group.len());
        for (job, _) in group {
            let mut sp = tx.begin().await?;
            let r = submit_core!(&mut *sp, job, now);
            if r.is_ok() {
                sp.commit().await?;
            } else {
                sp.rollback().await?;
            }
            results.push(r);
        }
        tx.commit().await?;
        Ok(results)
    })
}

impl Store {
    /// Opens (creating an SQLite file if needed) and migrates.
    pub async fn connect(url: &str, sync: SqliteSync) -> Result<Store, StoreError> {
        let backend = Backend::of(url).map_err(|e| StoreError::Url(e.0))?;
        if backend == Backend::Postgres {
            let pool = PgPoolOptions::new()
                .max_connections(16)
                .acquire_timeout(Duration::from_secs(10))
                .connect(url)
                .await?;
            MIGRATOR.run(&pool).await?;
            // Rating submissions: group commit on one connection, as on SQLite
            // (one WAL flush per group instead of one per form).
            let writer_pool = PgPoolOptions::new()
                .max_connections(1)
                .acquire_timeout(Duration::from_secs(30))
                .connect(url)
                .await?;
            let (tx, rx) = tokio::sync::mpsc::channel(4 * GROUP_COMMIT_MAX);
            tokio::spawn(group_writer(Pool::Postgres(writer_pool), rx));
            Ok(Store {
                write: Pool::Postgres(pool.clone()),
                pool: Pool::Postgres(pool),
                writer: Some(tx),
            })
        } else {
            let opts = sqlite_options(url)?.synchronous(match sync {
                SqliteSync::Full => SqliteSynchronous::Full,
                SqliteSync::Normal => SqliteSynchronous::Normal,
            });
            // The writer never checkpoints (a checkpoint on the commit path
            // copies pages and fsyncs the database file: a latency spike for
            // every caller waiting); a background task does, every 250 ms.
            let write = SqlitePoolOptions::new()
                .max_connections(1)
                .acquire_timeout(Duration::from_secs(30))
                .connect_with(opts.clone().pragma("wal_autocheckpoint", "0"))
                .await?;
            // Migrate (creating the file) before the readers open it.
            MIGRATOR.run(&write).await?;
            let read = SqlitePoolOptions::new()
                .max_connections(4)
                .acquire_timeout(Duration::from_secs(10))
                .connect_with(opts.clone().read_only(true))
                .await?;
            let checkpointer = SqlitePoolOptions::new()
                .max_connections(1)
                .connect_with(opts.clone())
                .await?;
            tokio::spawn(sqlite_checkpointer(checkpointer, write.clone()));
            let (tx, rx) = tokio::sync::mpsc::channel(4 * GROUP_COMMIT_MAX);
            tokio::spawn(group_writer(Pool::Sqlite(write.clone()), rx));
            Ok(Store {
                pool: Pool::Sqlite(read),
                write: Pool::Sqlite(write),
                writer: Some(tx),
            })
        }
    }

    /// Wraps an existing pool (tests get theirs from `#[sqlx::test]`).
    /// Submissions run one transaction each here (no group-commit writer).
    pub fn from_pool(pool: Pool) -> Store {
        Store {
            write: pool.clone(),
            pool,
            writer: None,
        }
    }

    pub fn backend(&self) -> &'static str {
        self.pool.backend()
    }

    pub async fn close(&self) {
        self.pool.close().await;
        self.write.close().await;
    }

    // ---- admin and sessions ----

    pub async fn admin_password_hash(&self) -> Result<Option<String>, StoreError> {
        let q = "SELECT password_hash FROM admin WHERE id = 1";
        Ok(on_pool!(&self.pool, p => sqlx::query_scalar(q).fetch_optional(p).await?))
    }

    /// Sets the admin password hash (replacing any previous one) and ends
    /// every session, in one transaction: a changed password locks out
    /// whoever held a session under the old one.
    pub async fn set_admin_password_hash(&self, hash: &str) -> Result<(), StoreError> {
        let q = "INSERT INTO admin (id, password_hash, created_ms) VALUES (1, $1, $2)
                 ON CONFLICT (id) DO UPDATE SET password_hash = excluded.password_hash";
        on_pool!(&self.write, p => {
            let mut tx = p.begin().await?;
            sqlx::query(q).bind(hash).bind(now_ms()).execute(&mut *tx).await?;
            sqlx::query("DELETE FROM sessions").execute(&mut *tx).await?;
            tx.commit().await?;
        });
        Ok(())
    }

    pub async fn create_session(&self, s: &Session) -> Result<(), StoreError> {
        let q = "INSERT INTO sessions (token_sha256, csrf, created_ms, expires_ms, last_seen_ms) VALUES ($1, $2, $3, $4, $5)";
        on_pool!(&self.write, p => { sqlx::query(q)
            .bind(&s.token_sha256).bind(&s.csrf).bind(s.created_ms).bind(s.expires_ms).bind(s.last_seen_ms)
            .execute(p).await?; });
        Ok(())
    }

    /// The session if it exists, has not expired and has seen a request in
    /// the last `idle_ms`; a live one's `last_seen_ms` moves to now (written
    /// only when older than [`SESSION_TOUCH_MS`] or a tenth of `idle_ms`).
    pub async fn session(
        &self,
        token_sha256: &str,
        idle_ms: i64,
    ) -> Result<Option<Session>, StoreError> {
        let now = now_ms();
        let q = "SELECT * FROM sessions WHERE token_sha256 = $1 AND expires_ms > $2 AND last_seen_ms > $3";
        let found = on_pool!(&self.pool, p => sqlx::query_as::<_, Session>(q)
            .bind(token_sha256).bind(now).bind(now - idle_ms).fetch_optional(p).await?);
        if let Some(s) = &found
            && now - s.last_seen_ms >= SESSION_TOUCH_MS.min(idle_ms / 10)
        {
            let q = "UPDATE sessions SET last_seen_ms = $1 WHERE token_sha256 = $2";
            on_pool!(&self.write, p => { sqlx::query(q).bind(now).bind(token_sha256).execute(p).await?; });
        }
        Ok(found)
    }

    pub async fn delete_session(&self, token_sha256: &str) -> Result<(), StoreError> {
        let q = "DELETE FROM sessions WHERE token_sha256 = $1 OR expires_ms <= $2";
        on_pool!(&self.write, p => { sqlx::query(q).bind(token_sha256).bind(now_ms()).execute(p).await?; });
        Ok(())
    }

    // ---- videos ----

    /// Records a video; the same content uploaded twice is one row.
    pub async fn insert_video(&self, v: &Video) -> Result<(), StoreError> {
        let q = "INSERT INTO videos (sha256, media_type, bytes, original_name, uploaded_ms, duration_ms)
                 VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (sha256) DO NOTHING";
        on_pool!(&self.write, p => { sqlx::query(q)
            .bind(&v.sha256).bind(&v.media_type).bind(v.bytes).bind(&v.original_name).bind(v.uploaded_ms)
            .bind(v.duration_ms)
            .execute(p).await?; });
        Ok(())
    }

    /// Records a video's playing time (for rows stored before it was read).
    pub async fn set_video_duration(
        &self,
        sha256: &str,
        duration_ms: i64,
    ) -> Result<(), StoreError> {
        let q = "UPDATE videos SET duration_ms = $1 WHERE sha256 = $2";
        on_pool!(&self.write, p => { sqlx::query(q).bind(duration_ms).bind(sha256).execute(p).await?; });
        Ok(())
    }

    // ---- watch time ----

    /// Records that the portal served the participant the page of
    /// `condition_id` now: the participant's one record of that video keeps
    /// its first serve (the watch-time rule's clock) and gets this one as its
    /// last.
    pub async fn record_view(&self, token: &str, condition_id: &str) -> Result<(), StoreError> {
        let q = "INSERT INTO video_views (participant_token, condition_id, first_served_ms, last_served_ms, serves)
                 VALUES ($1, $2, $3, $4, 1)
                 ON CONFLICT (participant_token, condition_id) DO UPDATE
                 SET last_served_ms = excluded.last_served_ms, serves = video_views.serves + 1";
        let now = now_ms();
        on_pool!(&self.write, p => { sqlx::query(q).bind(token).bind(condition_id).bind(now).bind(now).execute(p).await?; });
        Ok(())
    }

    /// The participant's record of `condition_id`'s page (None: never served).
    pub async fn view(
        &self,
        token: &str,
        condition_id: &str,
    ) -> Result<Option<VideoView>, StoreError> {
        let q = "SELECT first_served_ms, last_served_ms, serves FROM video_views
                 WHERE participant_token = $1 AND condition_id = $2";
        Ok(on_pool!(&self.pool, p => sqlx::query_as::<_, VideoView>(q)
            .bind(token).bind(condition_id).fetch_optional(p).await?))
    }

    /// When the participant's page of `condition_id` was first served, and
    /// the video's duration: (None, _) if it never was.
    pub async fn watch_times(
        &self,
        token: &str,
        condition_id: &str,
    ) -> Result<(Option<i64>, Option<i64>), StoreError> {
        let q = "SELECT v.first_served_ms, d.duration_ms FROM conditions c
                 JOIN videos d ON d.sha256 = c.video_sha256
                 LEFT JOIN video_views v ON v.condition_id = c.id AND v.participant_token = $1
                 WHERE c.id = $2";
        let row: Option<(Option<i64>, Option<i64>)> = on_pool!(&self.pool, p => sqlx::query_as(q)
            .bind(token).bind(condition_id).fetch_optional(p).await?);
        Ok(row.unwrap_or((None, None)))
    }

    pub async fn video(&self, sha256: &str) -> Result<Option<Video>, StoreError> {
        let q = "SELECT * FROM videos WHERE sha256 = $1";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, Video>(q).bind(sha256).fetch_optional(p).await?),
        )
    }

    pub async fn videos(&self) -> Result<Vec<Video>, StoreError> {
        let q = "SELECT * FROM videos ORDER BY uploaded_ms, sha256";
        Ok(on_pool!(&self.pool, p => sqlx::query_as::<_, Video>(q).fetch_all(p).await?))
    }

    // ---- studies ----

    /// Creates a study and its conditions in one transaction. Every video must
    /// exist; (method, scenario) pairs must be distinct; the baseline must be
    /// one of the methods.
    pub async fn create_study(&self, s: &NewStudy) -> Result<Study, StoreError> {
        if s.name.trim().is_empty() {
            return Err(StoreError::Invalid("the study needs a name".into()));
        }
        if s.conditions.is_empty() {
            return Err(StoreError::Invalid(
                "the study needs at least one video".into(),
            ));
        }
        if !s.conditions.iter().any(|(m, _, _)| *m == s.baseline) {
            return Err(StoreError::Invalid(format!(
                "the baseline {:?} is not one of the study's methods",
                s.baseline
            )));
        }
        for (i, (m, sc, _)) in s.conditions.iter().enumerate() {
            if m.trim().is_empty() || sc.trim().is_empty() {
                return Err(StoreError::Invalid(format!(
                    "video {}: empty method or scenario",
                    i + 1
                )));
            }
            if s.conditions[..i]
                .iter()
                .any(|(m2, sc2, _)| m2 == m && sc2 == sc)
            {
                return Err(StoreError::Invalid(format!(
                    "method {m:?} on scenario {sc:?} is listed twice"
                )));
            }
        }
        for (_, _, sha) in &s.conditions {
            if self.video(sha).await?.is_none() {
                return Err(StoreError::Invalid(format!("unknown video {sha:?}")));
            }
        }
        let study = Study {
            id: random_token(6),
            name: s.name.trim().to_string(),
            // Stored as i64 (BIGINT); the bits are what matter.
            seed: s.seed as i64,
            baseline: s.baseline.clone(),
            attention_check: s.attention_check,
            created_ms: now_ms(),
        };
        on_pool!(&self.write, p => {
            let mut tx = p.begin().await?;
            sqlx::query("INSERT INTO studies (id, name, seed, baseline, attention_check, created_ms) VALUES ($1, $2, $3, $4, $5, $6)")
                .bind(&study.id).bind(&study.name).bind(study.seed).bind(&study.baseline)
                .bind(study.attention_check).bind(study.created_ms)
                .execute(&mut *tx).await?;
            for (i, (m, sc, sha)) in s.conditions.iter().enumerate() {
                sqlx::query("INSERT INTO conditions (id, study_id, position, method, scenario, video_sha256) VALUES ($1, $2, $3, $4, $5, $6)")
                    .bind(format!("{}-{i}", study.id)).bind(&study.id).bind(i as i64)
                    .bind(m.trim()).bind(sc.trim()).bind(sha)
                    .execute(&mut *tx).await?;
            }
            tx.commit().await?;
        });
        Ok(study)
    }

    pub async fn studies(&self) -> Result<Vec<Study>, StoreError> {
        let q = "SELECT * FROM studies ORDER BY created_ms, id";
        Ok(on_pool!(&self.pool, p => sqlx::query_as::<_, Study>(q).fetch_all(p).await?))
    }

    pub async fn study(&self, id: &str) -> Result<Option<Study>, StoreError> {
        let q = "SELECT * FROM studies WHERE id = $1";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, Study>(q).bind(id).fetch_optional(p).await?),
        )
    }

    pub async fn conditions(&self, study_id: &str) -> Result<Vec<Condition>, StoreError> {
        let q = "SELECT * FROM conditions WHERE study_id = $1 ORDER BY position";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, Condition>(q).bind(study_id).fetch_all(p).await?),
        )
    }

    /// The study's methods in a fixed order (sorted), which the blinded labels index.
    pub async fn methods(&self, study_id: &str) -> Result<Vec<String>, StoreError> {
        Ok(methods_of(&self.conditions(study_id).await?))
    }

    // ---- participants ----

    /// Adds `count` participants (links). Participant k gets row k of the
    /// study's counterbalancing design; the order is recorded with them.
    pub async fn add_participants(
        &self,
        study_id: &str,
        count: usize,
    ) -> Result<Vec<Participant>, StoreError> {
        if count == 0 || count > 10_000 {
            return Err(StoreError::Invalid(format!(
                "participants to add: {count}; allowed 1 to 10000"
            )));
        }
        let study = self
            .study(study_id)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("study {study_id:?}")))?;
        let conds = self.conditions(study_id).await?;
        let mut out = Vec::with_capacity(count);
        on_pool!(&self.write, p => {
            let mut tx = p.begin().await?;
            let next: Option<i64> = sqlx::query_scalar("SELECT MAX(number) FROM participants WHERE study_id = $1")
                .bind(study_id).fetch_one(&mut *tx).await?;
            let first = next.map_or(0, |n| n + 1);
            for k in 0..count as i64 {
                let number = first + k;
                let order: Vec<&str> = participant_order(conds.len(), number as usize, study.seed as u64)
                    .into_iter().map(|i| conds[i].id.as_str()).collect();
                let part = Participant {
                    token: random_token(24),
                    study_id: study_id.to_string(),
                    number,
                    csrf: random_token(16),
                    order_json: serde_json::to_string(&order).expect("strings serialise"),
                    created_ms: now_ms(),
                    consented_ms: None,
                    completed_ms: None,
                };
                sqlx::query("INSERT INTO participants (token, study_id, number, csrf, order_json, created_ms) VALUES ($1, $2, $3, $4, $5, $6)")
                    .bind(&part.token).bind(&part.study_id).bind(part.number).bind(&part.csrf)
                    .bind(&part.order_json).bind(part.created_ms)
                    .execute(&mut *tx).await?;
                out.push(part);
            }
            tx.commit().await?;
        });
        Ok(out)
    }

    pub async fn participant(&self, token: &str) -> Result<Option<Participant>, StoreError> {
        let q = "SELECT * FROM participants WHERE token = $1";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, Participant>(q).bind(token).fetch_optional(p).await?),
        )
    }

    pub async fn participants(&self, study_id: &str) -> Result<Vec<Participant>, StoreError> {
        let q = "SELECT * FROM participants WHERE study_id = $1 ORDER BY number";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, Participant>(q).bind(study_id).fetch_all(p).await?),
        )
    }

    /// Records consent (the first time only).
    pub async fn consent(&self, token: &str) -> Result<(), StoreError> {
        let q =
            "UPDATE participants SET consented_ms = $1 WHERE token = $2 AND consented_ms IS NULL";
        on_pool!(&self.write, p => { sqlx::query(q).bind(now_ms()).bind(token).execute(p).await?; });
        Ok(())
    }

    /// Marks the participant done once every video has all its items rated.
    pub async fn complete(&self, token: &str) -> Result<(), StoreError> {
        let q =
            "UPDATE participants SET completed_ms = $1 WHERE token = $2 AND completed_ms IS NULL";
        on_pool!(&self.write, p => { sqlx::query(q).bind(now_ms()).bind(token).execute(p).await?; });
        Ok(())
    }

    /// Stores one video's ratings for a participant in one transaction: new
    /// (video, item) pairs are inserted, existing ones updated (updated_ms,
    /// revisions + 1) — the primary key makes a duplicate impossible. Refused
    /// once the participant has completed the study.
    pub async fn submit_ratings(
        &self,
        token: &str,
        condition_id: &str,
        order_position: usize,
        ratings: &[(String, u8)],
    ) -> Result<Submitted, StoreError> {
        if ratings.is_empty() {
            return Ok(Submitted {
                inserted: 0,
                updated: 0,
            });
        }
        for (item, r) in ratings {
            if !(1..=5).contains(r) {
                return Err(StoreError::Invalid(format!(
                    "rating {r} for {item} is outside 1-5"
                )));
            }
        }
        let job = SubmitJob {
            token: token.to_string(),
            condition_id: condition_id.to_string(),
            order_position,
            ratings: ratings.to_vec(),
        };
        if let Some(writer) = &self.writer {
            let (reply, rx) = tokio::sync::oneshot::channel();
            writer
                .send((job, reply))
                .await
                .map_err(|_| StoreError::Invalid("the database writer has stopped".into()))?;
            return rx
                .await
                .map_err(|_| StoreError::Invalid("the database writer has stopped".into()))?;
        }
        on_pool!(&self.write, p => {
            let mut tx = p.begin().await?;
            let done = submit_core!(&mut *tx, &job, now_ms());
            if done.is_ok() {
                tx.commit().await?;
            }
            done
        })
    }

    /// The participant's ratings: (condition id, item, rating).
    pub async fn ratings_of(&self, token: &str) -> Result<Vec<(String, String, i64)>, StoreError> {
        let q = "SELECT condition_id, item, rating FROM ratings WHERE participant_token = $1";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, (String, String, i64)>(q).bind(token).fetch_all(p).await?),
        )
    }

    /// How many items the participant has answered per condition.
    pub async fn answered_counts(&self, token: &str) -> Result<Vec<(String, i64)>, StoreError> {
        let q = "SELECT condition_id, COUNT(*) FROM ratings WHERE participant_token = $1 GROUP BY condition_id";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, (String, i64)>(q).bind(token).fetch_all(p).await?),
        )
    }

    /// Every rating of the study, for the CSV export and the results.
    pub async fn export(&self, study_id: &str) -> Result<Vec<ExportRow>, StoreError> {
        let q = "SELECT r.participant_token AS participant, p.number AS participant_number,
                        c.video_sha256, c.id AS condition_id, c.method, c.scenario, r.item, r.rating,
                        r.order_position, r.first_ms, r.updated_ms, r.revisions,
                        w.first_served_ms AS video_served_ms, w.last_served_ms AS video_last_served_ms,
                        w.serves AS video_serves, d.duration_ms AS video_duration_ms
                 FROM ratings r
                 JOIN participants p ON p.token = r.participant_token
                 JOIN conditions c ON c.id = r.condition_id
                 JOIN videos d ON d.sha256 = c.video_sha256
                 LEFT JOIN video_views w ON w.participant_token = r.participant_token
                                        AND w.condition_id = r.condition_id
                 WHERE p.study_id = $1
                 ORDER BY p.number, r.order_position, r.item";
        Ok(
            on_pool!(&self.pool, p => sqlx::query_as::<_, ExportRow>(q).bind(study_id).fetch_all(p).await?),
        )
    }

    /// The ratings that enter Table II: the six items of participants who did
    /// not fail the attention check (if the study has one). Returns the ratings
    /// and the number of participants excluded.
    pub async fn ratings_for_results(
        &self,
        study: &Study,
    ) -> Result<(Vec<Rating>, usize), StoreError> {
        let rows = self.export(&study.id).await?;
        let failed: std::collections::BTreeSet<&str> = rows
            .iter()
            .filter(|r| r.item == ATTENTION_ITEM && r.rating != ATTENTION_EXPECTED)
            .map(|r| r.participant.as_str())
            .collect();
        let ratings = rows
            .iter()
            .filter(|r| !failed.contains(r.participant.as_str()))
            .filter_map(|r| {
                Some(Rating {
                    participant: r.participant.clone(),
                    method: r.method.clone(),
                    scenario: r.scenario.clone(),
                    item: Item::from_key(&r.item)?,
                    rating: r.rating as u8,
                })
            })
            .collect();
        Ok((ratings, failed.len()))
    }
}
