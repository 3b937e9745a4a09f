//! The run store: training and evaluation runs indexed in the portal's
//! database ([`survey::db`]: an SQLite file or PostgreSQL), for the operator
//! dashboard.
//!
//! Every way a run is made ends in a directory ([`artifacts`]): `server
//! train` (in-process workers), `server serve --train` (a hub fed by remote
//! sim workers over zenoh) and `sim_worker eval --out` all write one, and
//! files copied from elsewhere are just directories too. The [`index_root`]
//! pass reads them: a
//! training run's `metrics.jsonl` is tailed from the last byte read (complete
//! lines only, so a line being written is read next time), so curves grow
//! while a run trains; an evaluation (`eval.json`, written last) is indexed
//! once per manifest, replacing what was there in one transaction.

use artifacts::eval_dir::EvalDir;
use artifacts::{
    FileError, ModelRepository, ModelVersion, RunDir, RunManifest, now_ms, read_jsonl,
};
use serde::Serialize;
use sha2::{Digest, Sha256};
use sim_worker::eval::{EpisodeMetrics, StepSignal};
use sqlx::migrate::Migrator;
use sqlx::postgres::PgPoolOptions;
use sqlx::sqlite::SqlitePoolOptions;
use sqlx::{FromRow, QueryBuilder};
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::time::Duration;
pub use survey::db::Pool as RunPool;
use survey::db::{Backend, sqlite_options};
use survey::on_pool;

/// The run store's migrations, tracked in their own table so that they live
/// beside the study's (`survey::store::MIGRATOR`) in one database.
pub static MIGRATOR: Migrator = Migrator {
    table_name: Cow::Borrowed("_tether_runs_migrations"),
    ..sqlx::migrate!("./migrations")
};

#[derive(Debug, thiserror::Error)]
pub enum RunStoreError {
    #[error("run store database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrating the run store: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("unsupported database URL {0:?}: use sqlite://PATH or postgres://...")]
    Url(String),
    #[error("{0}")]
    Invalid(String),
}

/// One run as indexed.
#[derive(Debug, Clone, PartialEq, FromRow, Serialize)]
pub struct RunRow {
    pub name: String,
    /// `train` or `eval`.
    pub kind: String,
    /// A training run's method; an evaluation's methods, comma-separated.
    pub method: String,
    /// A training run's expert; an evaluation's reference planner.
    pub expert: String,
    pub source: String,
    pub dir: String,
    pub manifest: String,
    pub config: String,
    pub finished: i64,
    pub created_ms: i64,
    pub updated_ms: i64,
}

/// One transfer suite as indexed.
#[derive(Debug, Clone, PartialEq, FromRow, Serialize)]
pub struct SuiteRow {
    pub name: String,
    pub reference: String,
    /// Its conditions in order, comma-separated.
    pub conditions: String,
    pub dir: String,
    pub manifest: String,
    pub created_ms: i64,
    pub updated_ms: i64,
}

#[derive(Debug, Clone, PartialEq, FromRow, Serialize)]
pub struct ModelRow {
    pub run: String,
    pub label: String,
    pub path: String,
    pub sha256: String,
    pub bytes: i64,
    pub modified_ms: i64,
}

#[derive(FromRow)]
struct EpisodeRow {
    method: String,
    episode: i64,
    seed: i64,
    scenario: String,
    outcome: String,
    steps: i64,
    proximity_pct: f64,
    stuck_steps: i64,
    stuck_pct: f64,
    rmse: f64,
    collisions: i64,
    replans: i64,
    episode_return: f64,
    path_length: f64,
    contacts_walker: Option<i64>,
    contacts_wheelchair: Option<i64>,
    contacts_static: Option<i64>,
    at_fault_contacts: Option<i64>,
    at_fault_people: Option<i64>,
    shield_commands: Option<i64>,
    shield_shielded: Option<i64>,
    shield_brakes: Option<i64>,
    shield_steps: Option<i64>,
}

impl EpisodeRow {
    fn into_metrics(self) -> Result<EpisodeMetrics, RunStoreError> {
        let outcome = serde_json::from_value(serde_json::Value::String(self.outcome.clone()))
            .map_err(|_| RunStoreError::Invalid(format!("unknown outcome {:?}", self.outcome)))?;
        Ok(EpisodeMetrics {
            method: self.method,
            episode: self.episode as usize,
            seed: self.seed as u64,
            name: self.scenario,
            outcome,
            steps: self.steps as usize,
            proximity_pct: self.proximity_pct,
            stuck_steps: self.stuck_steps as usize,
            stuck_pct: self.stuck_pct,
            rmse: self.rmse,
            collisions: self.collisions as usize,
            replans: self.replans as usize,
            episode_return: self.episode_return,
            path_length: self.path_length,
            proximity_clearance_pct: None,
            stuck_clearance_pct: None,
            contacts_walker: self.contacts_walker.map(|n| n as usize),
            contacts_wheelchair: self.contacts_wheelchair.map(|n| n as usize),
            contacts_static: self.contacts_static.map(|n| n as usize),
            at_fault_contacts: self.at_fault_contacts.map(|n| n as usize),
            at_fault_people: self.at_fault_people.map(|n| n as usize),
            shield_commands: self.shield_commands.map(|n| n as usize),
            shield_shielded: self.shield_shielded.map(|n| n as usize),
            shield_brakes: self.shield_brakes.map(|n| n as usize),
            shield_steps: self.shield_steps.map(|n| n as usize),
        })
    }
}

fn outcome_text(e: &EpisodeMetrics) -> String {
    serde_json::to_value(e.outcome)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// Rows per multi-row INSERT (at most 24 binds each: far under SQLite's 32766).
const INSERT_CHUNK: usize = 500;

#[derive(Clone, Debug)]
pub struct RunStore {
    pool: RunPool,
}

impl RunStore {
    /// Opens (creating an SQLite file if needed) and migrates.
    pub async fn connect(url: &str) -> Result<RunStore, RunStoreError> {
        let pool = match Backend::of(url).map_err(|e| RunStoreError::Url(e.0))? {
            Backend::Postgres => RunPool::Postgres(
                PgPoolOptions::new()
                    .max_connections(4)
                    .acquire_timeout(Duration::from_secs(10))
                    .connect(url)
                    .await?,
            ),
            Backend::Sqlite => RunPool::Sqlite(
                SqlitePoolOptions::new()
                    .max_connections(2)
                    .acquire_timeout(Duration::from_secs(30))
                    .connect_with(sqlite_options(url)?)
                    .await?,
            ),
        };
        Self::from_pool(pool).await
    }

    /// Wraps a pool (tests get theirs from `#[sqlx::test]`) and migrates it.
    pub async fn from_pool(pool: RunPool) -> Result<RunStore, RunStoreError> {
        on_pool!(&pool, p => MIGRATOR.run(p).await?);
        Ok(RunStore { pool })
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }

    pub async fn upsert_run(&self, r: &RunRow) -> Result<(), RunStoreError> {
        let q = "INSERT INTO runs (name, kind, method, expert, source, dir, manifest, config, \
                 finished, created_ms, updated_ms) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11) \
                 ON CONFLICT (name) DO UPDATE SET kind = excluded.kind, method = excluded.method, \
                 expert = excluded.expert, source = excluded.source, dir = excluded.dir, \
                 manifest = excluded.manifest, config = excluded.config, finished = excluded.finished, \
                 updated_ms = excluded.updated_ms";
        on_pool!(&self.pool, p => {
            sqlx::query(q)
                .bind(&r.name)
                .bind(&r.kind)
                .bind(&r.method)
                .bind(&r.expert)
                .bind(&r.source)
                .bind(&r.dir)
                .bind(&r.manifest)
                .bind(&r.config)
                .bind(r.finished)
                .bind(r.created_ms)
                .bind(r.updated_ms)
                .execute(p)
                .await?;
        });
        Ok(())
    }

    pub async fn upsert_suite(&self, r: &SuiteRow) -> Result<(), RunStoreError> {
        let q = "INSERT INTO suites (name, reference, conditions, dir, manifest, created_ms, \
                 updated_ms) VALUES ($1, $2, $3, $4, $5, $6, $7) \
                 ON CONFLICT (name) DO UPDATE SET reference = excluded.reference, \
                 conditions = excluded.conditions, dir = excluded.dir, \
                 manifest = excluded.manifest, created_ms = excluded.created_ms, \
                 updated_ms = excluded.updated_ms";
        on_pool!(&self.pool, p => {
            sqlx::query(q)
                .bind(&r.name)
                .bind(&r.reference)
                .bind(&r.conditions)
                .bind(&r.dir)
                .bind(&r.manifest)
                .bind(r.created_ms)
                .bind(r.updated_ms)
                .execute(p)
                .await?;
        });
        Ok(())
    }

    /// Every suite, newest first.
    pub async fn suites(&self) -> Result<Vec<SuiteRow>, RunStoreError> {
        let q = "SELECT * FROM suites ORDER BY created_ms DESC, name";
        Ok(on_pool!(&self.pool, p => sqlx::query_as(q).fetch_all(p).await?))
    }

    pub async fn suite(&self, name: &str) -> Result<Option<SuiteRow>, RunStoreError> {
        let q = "SELECT * FROM suites WHERE name = $1";
        Ok(on_pool!(&self.pool, p => sqlx::query_as(q).bind(name).fetch_optional(p).await?))
    }

    /// Every run, newest first.
    pub async fn runs(&self) -> Result<Vec<RunRow>, RunStoreError> {
        let q = "SELECT * FROM runs ORDER BY created_ms DESC, name";
        Ok(on_pool!(&self.pool, p => sqlx::query_as(q).fetch_all(p).await?))
    }

    pub async fn run(&self, name: &str) -> Result<Option<RunRow>, RunStoreError> {
        let q = "SELECT * FROM runs WHERE name = $1";
        Ok(on_pool!(&self.pool, p => sqlx::query_as(q).bind(name).fetch_optional(p).await?))
    }

    /// Adds monitoring records `(updates, env_steps, json)`; a record already
    /// stored (same run and update count) is kept as it was.
    pub async fn append_metrics(
        &self,
        run: &str,
        records: &[(i64, i64, String)],
    ) -> Result<(), RunStoreError> {
        for chunk in records.chunks(INSERT_CHUNK) {
            on_pool!(&self.pool, p => {
                let mut qb = QueryBuilder::new("INSERT INTO train_metrics (run, updates, env_steps, record) ");
                qb.push_values(chunk, |mut b, (u, s, rec)| {
                    b.push_bind(run).push_bind(*u).push_bind(*s).push_bind(rec.as_str());
                });
                qb.push(" ON CONFLICT (run, updates) DO NOTHING");
                qb.build().execute(p).await?;
            });
        }
        Ok(())
    }

    /// A training run's monitoring records (parsed JSON objects), in update order.
    pub async fn metrics(&self, run: &str) -> Result<Vec<serde_json::Value>, RunStoreError> {
        let q = "SELECT record FROM train_metrics WHERE run = $1 ORDER BY updates";
        let rows: Vec<(String,)> =
            on_pool!(&self.pool, p => sqlx::query_as(q).bind(run).fetch_all(p).await?);
        rows.into_iter()
            .map(|(r,)| {
                serde_json::from_str(&r)
                    .map_err(|e| RunStoreError::Invalid(format!("stored record of {run}: {e}")))
            })
            .collect()
    }

    /// A training run's newest monitoring record.
    pub async fn last_metrics(
        &self,
        run: &str,
    ) -> Result<Option<serde_json::Value>, RunStoreError> {
        let q = "SELECT record FROM train_metrics WHERE run = $1 ORDER BY updates DESC LIMIT 1";
        let last: Option<(String,)> =
            on_pool!(&self.pool, p => sqlx::query_as(q).bind(run).fetch_optional(p).await?);
        last.map(|(r,)| serde_json::from_str(&r))
            .transpose()
            .map_err(|e| RunStoreError::Invalid(format!("stored record of {run}: {e}")))
    }

    pub async fn upsert_model(&self, m: &ModelRow) -> Result<(), RunStoreError> {
        let q = "INSERT INTO model_versions (run, label, path, sha256, bytes, modified_ms) \
                 VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (run, label) DO UPDATE SET \
                 path = excluded.path, sha256 = excluded.sha256, bytes = excluded.bytes, \
                 modified_ms = excluded.modified_ms";
        on_pool!(&self.pool, p => {
            sqlx::query(q)
                .bind(&m.run)
                .bind(&m.label)
                .bind(&m.path)
                .bind(&m.sha256)
                .bind(m.bytes)
                .bind(m.modified_ms)
                .execute(p)
                .await?;
        });
        Ok(())
    }

    pub async fn models(&self, run: &str) -> Result<Vec<ModelRow>, RunStoreError> {
        let q = "SELECT * FROM model_versions WHERE run = $1 ORDER BY modified_ms, label";
        Ok(on_pool!(&self.pool, p => sqlx::query_as(q).bind(run).fetch_all(p).await?))
    }

    /// Stores an evaluation: the run row, its episodes and signals, replacing
    /// whatever the run had, in one transaction.
    pub async fn replace_eval(
        &self,
        run: &RunRow,
        episodes: &[EpisodeMetrics],
        signals: &[StepSignal],
    ) -> Result<(), RunStoreError> {
        self.upsert_run(run).await?;
        let name = run.name.as_str();
        on_pool!(&self.pool, p => {
            let mut tx = p.begin().await?;
            sqlx::query("DELETE FROM eval_signals WHERE run = $1").bind(name).execute(&mut *tx).await?;
            sqlx::query("DELETE FROM eval_episodes WHERE run = $1").bind(name).execute(&mut *tx).await?;
            for chunk in episodes.chunks(INSERT_CHUNK) {
                let mut qb = QueryBuilder::new(
                    "INSERT INTO eval_episodes (run, method, episode, seed, scenario, outcome, steps, \
                     proximity_pct, stuck_steps, stuck_pct, rmse, collisions, replans, episode_return, path_length, \
                     contacts_walker, contacts_wheelchair, contacts_static, at_fault_contacts, at_fault_people, \
                     shield_commands, shield_shielded, shield_brakes, shield_steps) ",
                );
                qb.push_values(chunk, |mut b, e| {
                    b.push_bind(name)
                        .push_bind(e.method.clone())
                        .push_bind(e.episode as i64)
                        .push_bind(e.seed as i64)
                        .push_bind(e.name.clone())
                        .push_bind(outcome_text(e))
                        .push_bind(e.steps as i64)
                        .push_bind(e.proximity_pct)
                        .push_bind(e.stuck_steps as i64)
                        .push_bind(e.stuck_pct)
                        .push_bind(e.rmse)
                        .push_bind(e.collisions as i64)
                        .push_bind(e.replans as i64)
                        .push_bind(e.episode_return)
                        .push_bind(e.path_length);
                    for n in [
                        e.contacts_walker,
                        e.contacts_wheelchair,
                        e.contacts_static,
                        e.at_fault_contacts,
                        e.at_fault_people,
                        e.shield_commands,
                        e.shield_shielded,
                        e.shield_brakes,
                        e.shield_steps,
                    ] {
                        b.push_bind(n.map(|n| n as i64));
                    }
                });
                qb.build().execute(&mut *tx).await?;
            }
            for chunk in signals.chunks(INSERT_CHUNK) {
                let mut qb = QueryBuilder::new(
                    "INSERT INTO eval_signals (run, method, episode, step, t, min_range, clearance, \
                     v, w, cmd_v, cmd_w, expert_v, expert_w, stuck) ",
                );
                qb.push_values(chunk, |mut b, s| {
                    b.push_bind(name)
                        .push_bind(s.method.clone())
                        .push_bind(s.episode as i64)
                        .push_bind(s.step as i64)
                        .push_bind(s.t)
                        .push_bind(s.min_range)
                        .push_bind(s.clearance)
                        .push_bind(s.v)
                        .push_bind(s.w)
                        .push_bind(s.cmd_v)
                        .push_bind(s.cmd_w)
                        .push_bind(s.expert_v)
                        .push_bind(s.expert_w)
                        .push_bind(s.stuck as i64);
                });
                qb.build().execute(&mut *tx).await?;
            }
            tx.commit().await?;
        });
        Ok(())
    }

    /// The methods of an evaluation with episodes stored.
    pub async fn eval_methods(&self, run: &str) -> Result<Vec<String>, RunStoreError> {
        let q = "SELECT DISTINCT method FROM eval_episodes WHERE run = $1 ORDER BY method";
        let rows: Vec<(String,)> =
            on_pool!(&self.pool, p => sqlx::query_as(q).bind(run).fetch_all(p).await?);
        Ok(rows.into_iter().map(|(m,)| m).collect())
    }

    /// One method's episodes of an evaluation, in episode order.
    pub async fn episodes(
        &self,
        run: &str,
        method: &str,
    ) -> Result<Vec<EpisodeMetrics>, RunStoreError> {
        let q = "SELECT method, episode, seed, scenario, outcome, steps, proximity_pct, stuck_steps, \
                 stuck_pct, rmse, collisions, replans, episode_return, path_length, \
                 contacts_walker, contacts_wheelchair, contacts_static, at_fault_contacts, at_fault_people, \
                 shield_commands, shield_shielded, shield_brakes, shield_steps \
                 FROM eval_episodes WHERE run = $1 AND method = $2 ORDER BY episode";
        let rows: Vec<EpisodeRow> =
            on_pool!(&self.pool, p => sqlx::query_as(q).bind(run).bind(method).fetch_all(p).await?);
        rows.into_iter().map(EpisodeRow::into_metrics).collect()
    }

    /// Every step's distance from the LiDAR to the nearest return (Fig. 6).
    pub async fn min_ranges(&self, run: &str, method: &str) -> Result<Vec<f64>, RunStoreError> {
        let q = "SELECT min_range FROM eval_signals WHERE run = $1 AND method = $2 \
                 ORDER BY episode, step";
        let rows: Vec<(f64,)> =
            on_pool!(&self.pool, p => sqlx::query_as(q).bind(run).bind(method).fetch_all(p).await?);
        Ok(rows.into_iter().map(|(v,)| v).collect())
    }

    /// `(offset, stamp)` recorded for a file.
    pub async fn offset(&self, path: &str) -> Result<Option<(i64, i64)>, RunStoreError> {
        let q = "SELECT offset_bytes, stamp FROM ingest_offsets WHERE path = $1";
        Ok(on_pool!(&self.pool, p => sqlx::query_as(q).bind(path).fetch_optional(p).await?))
    }

    pub async fn set_offset(
        &self,
        path: &str,
        offset: i64,
        stamp: i64,
    ) -> Result<(), RunStoreError> {
        let q = "INSERT INTO ingest_offsets (path, offset_bytes, stamp) VALUES ($1, $2, $3) \
                 ON CONFLICT (path) DO UPDATE SET offset_bytes = excluded.offset_bytes, \
                 stamp = excluded.stamp";
        on_pool!(&self.pool, p => {
            sqlx::query(q).bind(path).bind(offset).bind(stamp).execute(p).await?;
        });
        Ok(())
    }
}

/// What one indexing pass did.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct IndexReport {
    pub training_runs: usize,
    pub metrics_added: usize,
    pub evals_indexed: usize,
    pub models_added: usize,
    /// Directories or lines that could not be read, with the reason (the
    /// rest of the pass goes on; nothing already stored is removed).
    pub problems: Vec<String>,
}

/// Indexes every run directory directly under `root` (and, if given, the
/// hub's published versions in `models/{run}/{version}/model.onnx`).
pub async fn index_root(
    store: &RunStore,
    root: &Path,
    models: Option<&Path>,
) -> Result<IndexReport, RunStoreError> {
    let mut report = IndexReport::default();
    let Ok(entries) = std::fs::read_dir(root) else {
        return Ok(report);
    };
    let mut dirs: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    // The hub's published versions, read once for every run of this pass.
    let versions = models
        .map(|m| ModelRepository::new(m).latest())
        .unwrap_or_default();
    for dir in dirs {
        let Some(name) = dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if !protocol::keys::valid_name(&name) {
            continue;
        }
        let r = if dir.join(sim_worker::suite::SUITE_RECORD).is_file() {
            index_suite(store, &name, &dir, &mut report).await
        } else if EvalDir::holds_eval(&dir) {
            index_eval(store, &name, &dir, &mut report).await
        } else if RunDir::holds_run(&dir) {
            index_training(store, &name, &dir, &versions, &mut report).await
        } else {
            continue;
        };
        if let Err(e) = r {
            report.problems.push(format!("{}: {e}", dir.display()));
        }
    }
    Ok(report)
}

/// Why one directory could not be indexed (the pass goes on with the rest).
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error(transparent)]
    Store(#[from] RunStoreError),
    #[error("reading the records: {0}")]
    Join(#[from] tokio::task::JoinError),
}

async fn index_eval(
    store: &RunStore,
    name: &str,
    dir: &Path,
    report: &mut IndexReport,
) -> Result<(), IndexError> {
    let eval = EvalDir::new(dir);
    let (text, manifest) = eval.read_manifest()?;
    let key = eval.manifest().display().to_string();
    let seen = store.offset(&key).await?;
    if seen.is_some_and(|(_, stamp)| stamp == manifest.created_ms) {
        return Ok(());
    }
    let files = eval.clone();
    let (episodes, signals) = tokio::task::spawn_blocking(move || {
        Ok::<_, FileError>((
            read_jsonl::<EpisodeMetrics>(&files.episodes())?,
            read_jsonl::<StepSignal>(&files.signals())?,
        ))
    })
    .await??;
    let row = RunRow {
        name: name.into(),
        kind: "eval".into(),
        method: manifest
            .methods
            .iter()
            .map(|m| m.name.as_str())
            .collect::<Vec<_>>()
            .join(","),
        expert: manifest.reference.clone(),
        source: if manifest.methods.iter().any(|m| m.driver == "remote") {
            "zenoh".into()
        } else {
            "files".into()
        },
        dir: dir.display().to_string(),
        manifest: text,
        config: String::new(),
        finished: 1,
        created_ms: manifest.created_ms,
        updated_ms: now_ms(),
    };
    store.replace_eval(&row, &episodes, &signals).await?;
    store.set_offset(&key, 0, manifest.created_ms).await?;
    report.evals_indexed += 1;
    Ok(())
}

/// The run a suite's condition is indexed as: `SUITE.CONDITION`.
pub fn suite_condition_run(suite: &str, condition: &str) -> String {
    format!("{suite}.{condition}")
}

/// A suite's output directory (`sim_worker eval --suite ... --out DIR`):
/// each condition's evaluation as the run `SUITE.CONDITION`, then the suite
/// itself (its suite.json as manifest).
async fn index_suite(
    store: &RunStore,
    name: &str,
    dir: &Path,
    report: &mut IndexReport,
) -> Result<(), IndexError> {
    let record = sim_worker::suite::SuiteRecord::read(dir)?;
    for c in &record.conditions {
        let run = suite_condition_run(name, &c.name);
        if !protocol::keys::valid_name(&run) {
            return Err(FileError::Name(run).into());
        }
        index_eval(store, &run, &dir.join(&c.name), report).await?;
    }
    // The suite's own row only when its record changed since the last pass.
    let path = dir.join(sim_worker::suite::SUITE_RECORD);
    let created_ms = std::fs::metadata(&path).map_or(0, |m| modified_ms(&m));
    let key = path.display().to_string();
    if store
        .offset(&key)
        .await?
        .is_some_and(|(_, stamp)| stamp == created_ms)
    {
        return Ok(());
    }
    store
        .upsert_suite(&SuiteRow {
            name: name.into(),
            reference: record.reference.clone(),
            conditions: record
                .conditions
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(","),
            dir: dir.display().to_string(),
            manifest: serde_json::to_string(&record).map_err(|source| FileError::Json {
                path: path.clone(),
                source,
            })?,
            created_ms,
            updated_ms: now_ms(),
        })
        .await?;
    store.set_offset(&key, 0, created_ms).await?;
    Ok(())
}

fn modified_ms(meta: &std::fs::Metadata) -> i64 {
    meta.modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_millis() as i64)
}

/// The bytes of `path` after `offset` (all of it if the file is now shorter:
/// rewritten from scratch), and where they start. Only the new part is read.
fn read_from(path: &Path, offset: u64) -> std::io::Result<(u64, Vec<u8>)> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path)?;
    let start = if offset <= f.metadata()?.len() {
        offset
    } else {
        0
    };
    f.seek(SeekFrom::Start(start))?;
    let mut tail = Vec::new();
    f.read_to_end(&mut tail)?;
    Ok((start, tail))
}

async fn index_training(
    store: &RunStore,
    name: &str,
    dir: &Path,
    versions: &[ModelVersion],
    report: &mut IndexReport,
) -> Result<(), IndexError> {
    report.training_runs += 1;
    let run = RunDir::new(dir);
    let (manifest_text, manifest): (String, Option<RunManifest>) = match run.read_manifest()? {
        Some((text, m)) => (text, Some(m)),
        None => (String::new(), None),
    };
    // A run from before run.json: its summary names the method and expert.
    let summary: Option<serde_json::Value> = std::fs::read_to_string(run.summary())
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok());
    let field = |k: &str| -> String {
        summary
            .as_ref()
            .and_then(|s| s.get(k))
            .and_then(|v| v.as_str())
            .unwrap_or("unknown")
            .to_string()
    };
    let existing = store.run(name).await?;
    let created = manifest
        .as_ref()
        .map(|m| m.created_ms)
        .or(existing.as_ref().map(|r| r.created_ms))
        .unwrap_or_else(|| {
            std::fs::metadata(run.config())
                .map(|m| modified_ms(&m))
                .unwrap_or_else(|_| now_ms())
        });
    let row = RunRow {
        name: name.into(),
        kind: "train".into(),
        method: manifest
            .as_ref()
            .map_or_else(|| field("method"), |m| m.method.clone()),
        expert: manifest
            .as_ref()
            .map_or_else(|| field("expert"), |m| m.expert.clone()),
        source: manifest
            .as_ref()
            .map_or_else(|| "files".into(), |m| m.source.clone()),
        dir: dir.display().to_string(),
        manifest: manifest_text,
        config: std::fs::read_to_string(run.config()).unwrap_or_default(),
        finished: summary.is_some() as i64,
        created_ms: created,
        updated_ms: now_ms(),
    };
    if existing.as_ref().is_none_or(|e| {
        (e.finished, &e.method, &e.manifest, &e.config)
            != (row.finished, &row.method, &row.manifest, &row.config)
    }) {
        store.upsert_run(&row).await?;
    }
    // Tail metrics.jsonl: complete lines after the stored offset.
    let mpath = run.metrics();
    let key = mpath.display().to_string();
    let offset = store.offset(&key).await?.map_or(0, |(o, _)| o);
    if let Ok((start, tail)) = read_from(&mpath, offset as u64) {
        let tail = &tail[..];
        if let Some(end) = tail.iter().rposition(|&b| b == b'\n') {
            let mut records = Vec::new();
            for (i, line) in tail[..end].split(|&b| b == b'\n').enumerate() {
                if line.iter().all(u8::is_ascii_whitespace) {
                    continue;
                }
                match serde_json::from_slice::<serde_json::Value>(line) {
                    Ok(v) => match (
                        v.get("updates").and_then(|u| u.as_i64()),
                        v.get("env_steps").and_then(|u| u.as_i64()),
                    ) {
                        (Some(u), Some(s)) => records.push((u, s, v.to_string())),
                        _ => report.problems.push(format!(
                            "{key}: record {} after byte {start} has no updates/env_steps",
                            i + 1
                        )),
                    },
                    Err(e) => report
                        .problems
                        .push(format!("{key}: record {} after byte {start}: {e}", i + 1)),
                }
            }
            store.append_metrics(name, &records).await?;
            report.metrics_added += records.len();
            store
                .set_offset(&key, (start as usize + end + 1) as i64, 0)
                .await?;
        }
    }
    // Models: the run directory's model*.onnx and the hub's versions.
    let mut files: Vec<(String, PathBuf)> = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if n.starts_with("model") && n.ends_with(".onnx") {
                files.push((n.trim_end_matches(".onnx").to_string(), e.path()));
            }
        }
    }
    for v in versions.iter().filter(|v| v.name == name) {
        files.push((format!("v{}", v.version), v.path.clone()));
    }
    if !files.is_empty() {
        let known = store.models(name).await?;
        for (label, path) in files {
            let Ok(meta) = std::fs::metadata(&path) else {
                continue;
            };
            let (bytes, modified) = (meta.len() as i64, modified_ms(&meta));
            if known
                .iter()
                .any(|k| k.label == label && k.bytes == bytes && k.modified_ms == modified)
            {
                continue;
            }
            let Ok(content) = std::fs::read(&path) else {
                continue;
            };
            store
                .upsert_model(&ModelRow {
                    run: name.into(),
                    label,
                    path: path.display().to_string(),
                    sha256: hex::encode(Sha256::digest(&content)),
                    bytes,
                    modified_ms: modified,
                })
                .await?;
            report.models_added += 1;
        }
    }
    Ok(())
}

/// Indexes `root` every `every` until the returned handle is aborted;
/// problems are printed once each.
pub fn spawn_indexer(
    store: RunStore,
    root: PathBuf,
    models: Option<PathBuf>,
    every: Duration,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut reported = std::collections::HashSet::new();
        loop {
            match index_root(&store, &root, models.as_deref()).await {
                Ok(r) => {
                    for p in r.problems {
                        if reported.insert(p.clone()) {
                            tracing::warn!("{p}");
                        }
                    }
                }
                Err(e) => tracing::error!("indexing {}: {e}", root.display()),
            }
            tokio::time::sleep(every).await;
        }
    })
}
