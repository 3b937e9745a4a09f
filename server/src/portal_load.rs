//! A loopback load generator for the portal's rating submissions: N
//! participants at once, each posting its videos' forms (six items each) as
//! fast as the server answers, through real HTTP on 127.0.0.1. Used by
//! `server bench-submissions` and by the concurrency test, which both then
//! read every rating back and compare it with what was sent (none lost, none
//! duplicated, each the last value sent).

use anyhow::{Context, Result, bail, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use survey::questionnaire::Item;
use survey::store::{NewStudy, SqliteSync, Video, now_ms};

#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub participants: usize,
    pub videos: usize,
    /// Each participant submits its first video twice (different values):
    /// the second must update, not duplicate.
    pub resubmit_first: bool,
    /// None: a fresh SQLite file in a temporary directory.
    pub database: Option<String>,
    pub sqlite_sync: SqliteSync,
    pub seed: u64,
    /// None: closed loop (each participant posts its next form as soon as the
    /// last is answered: measures capacity). Some(r): open loop, r forms per
    /// second on a fixed schedule whatever the latency (measures latency at
    /// that rate, without coordinated omission).
    pub rate: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub backend: String,
    /// "closed loop" or "open loop at R/s".
    pub mode: String,
    pub participants: usize,
    pub videos_per_participant: usize,
    pub submissions: usize,
    pub ratings_sent: usize,
    pub wall_s: f64,
    pub submissions_per_s: f64,
    pub ratings_per_s: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Expected (participant, video, item) rows missing from the database.
    pub lost: usize,
    /// Rows whose value is not the last one acknowledged.
    pub wrong: usize,
    /// Rows beyond the expected set (the primary key should make this 0).
    pub extra: usize,
}

/// Six random ratings, one per item.
fn random_form(rng: &mut ChaCha8Rng) -> Vec<(&'static str, u8)> {
    Item::ALL
        .iter()
        .map(|i| (i.key(), rng.random_range(1..=5u8)))
        .collect()
}

/// Posts one video's form as a browser does; Ok once the 303 (the
/// acknowledgement) arrives.
async fn post_form(
    client: &reqwest::Client,
    addr: std::net::SocketAddr,
    (k, token, csrf): (usize, &str, &str),
    pos: usize,
    values: &[(&'static str, u8)],
) -> Result<()> {
    let mut form: Vec<(String, String)> = vec![("csrf".into(), csrf.to_string())];
    form.extend(values.iter().map(|(k, v)| (k.to_string(), v.to_string())));
    let res = client
        .post(format!("http://{addr}/s/{token}/v/{pos}"))
        .form(&form)
        .send()
        .await
        .with_context(|| format!("participant {k} video {pos}"))?;
    if res.status() != reqwest::StatusCode::SEE_OTHER {
        let s = res.status();
        bail!(
            "participant {k} video {pos}: {s}: {}",
            res.text().await.unwrap_or_default()
        );
    }
    Ok(())
}

pub fn run_load(opts: &LoadOptions) -> Result<LoadReport> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(run_load_async(opts))
}

pub async fn run_load_async(opts: &LoadOptions) -> Result<LoadReport> {
    ensure!(
        opts.participants > 0 && opts.videos > 0,
        "need participants and videos"
    );
    let dir = std::env::temp_dir().join(format!(
        "tether-load-{}-{}",
        std::process::id(),
        survey::store::random_token(4)
    ));
    std::fs::create_dir_all(&dir)?;
    let database = opts
        .database
        .clone()
        .unwrap_or_else(|| format!("sqlite://{}", dir.join("portal.db").display()));
    let mut portal = crate::portal::PortalOptions::new(
        "127.0.0.1:0".parse().expect("address"),
        database,
        dir.join("media"),
    );
    portal.sqlite_sync = opts.sqlite_sync;
    portal.web.max_upload_bytes = 1 << 20;
    let state = crate::portal::open(&portal).await?;
    let store = state.store.clone();
    // A study of `videos` conditions over two methods (the files are not
    // needed to submit ratings).
    let mut conditions = Vec::new();
    for i in 0..opts.videos {
        let sha = format!("{:056x}{:08x}", opts.seed, i);
        store
            .insert_video(&Video {
                sha256: sha.clone(),
                media_type: "video/webm".into(),
                bytes: 1,
                original_name: format!("load-{i}.webm"),
                uploaded_ms: now_ms(),
                duration_ms: Some(0),
            })
            .await?;
        let method = if i % 2 == 0 { "dwa" } else { "td3oe" };
        conditions.push((method.to_string(), format!("scenario{}", i / 2), sha));
    }
    let study = store
        .create_study(&NewStudy {
            name: "load".into(),
            seed: opts.seed,
            baseline: "dwa".into(),
            attention_check: false,
            conditions,
        })
        .await?;
    let parts = store.add_participants(&study.id, opts.participants).await?;
    // Consented, and every video's page served (a duration of 0): the
    // watch-time rule lets each form through, and the figure is the submission's.
    let study_conditions = store.conditions(&study.id).await?;
    for p in &parts {
        store.consent(&p.token).await?;
        for c in &study_conditions {
            store.record_view(&p.token, &c.id).await?;
        }
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(web::serve(listener, state.clone(), async move {
        let _ = stop_rx.await;
    }));

    let client = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .pool_max_idle_per_host(opts.participants)
        .timeout(Duration::from_secs(30))
        .build()?;
    let t0 = Instant::now();
    let mut tasks = tokio::task::JoinSet::new();
    if let Some(rate) = opts.rate {
        ensure!(rate > 0.0, "--rate must be positive");
    }
    // Open loop: form i (participant i % P, video i / P) is due at t0 + i / rate.
    // A participant still sends its videos in order (the portal refuses a
    // video before the next one), so a late answer delays its next form:
    // that delay counts, since latency is measured from when the form was due.
    let due = |k: usize, pos: usize| {
        opts.rate.map(|r| {
            tokio::time::Instant::from_std(t0)
                + Duration::from_secs_f64((pos * opts.participants + k) as f64 / r)
        })
    };
    for (k, p) in parts.iter().enumerate() {
        let client = client.clone();
        let (token, csrf) = (p.token.clone(), p.csrf.clone());
        let (videos, resubmit) = (opts.videos, opts.resubmit_first);
        let seed = opts.seed ^ (k as u64).wrapping_mul(0x9E37_79B9);
        let forms = videos + usize::from(resubmit);
        let schedule: Vec<Option<tokio::time::Instant>> = (0..forms).map(|n| due(k, n)).collect();
        tasks.spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut latencies = Vec::new();
            // (position, item) -> last acknowledged value
            let mut acked: BTreeMap<(usize, &'static str), u8> = BTreeMap::new();
            let mut plan: Vec<usize> = (0..videos).collect();
            if resubmit {
                plan.insert(1, 0);
            }

            for (n, pos) in plan.into_iter().enumerate() {
                let values = random_form(&mut rng);
                let t = match schedule.get(n).copied().flatten() {
                    Some(at) => {
                        tokio::time::sleep_until(at).await;
                        at
                    }
                    None => tokio::time::Instant::now(),
                };
                post_form(&client, addr, (k, &token, &csrf), pos, &values).await?;
                latencies.push(t.elapsed().as_secs_f64() * 1e3);
                for (item, v) in values {
                    acked.insert((pos, item), v);
                }
            }
            Ok::<_, anyhow::Error>((token, latencies, acked))
        });
    }
    let mut latencies = Vec::new();
    let mut expected: BTreeMap<(String, usize, &'static str), u8> = BTreeMap::new();
    while let Some(r) = tasks.join_next().await {
        let (token, lat, acked) = r??;
        latencies.extend(lat);
        for ((pos, item), v) in acked {
            expected.insert((token.clone(), pos, item), v);
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let _ = stop_tx.send(());
    server.await??;

    let rows = store.export(&study.id).await?;
    let mut found: BTreeMap<(String, usize, String), i64> = BTreeMap::new();
    let mut extra = 0;
    for r in &rows {
        if found
            .insert(
                (
                    r.participant.clone(),
                    r.order_position as usize,
                    r.item.clone(),
                ),
                r.rating,
            )
            .is_some()
        {
            extra += 1;
        }
    }
    let (mut lost, mut wrong) = (0, 0);
    for ((token, pos, item), v) in &expected {
        match found.get(&(token.clone(), *pos, item.to_string())) {
            None => lost += 1,
            Some(&got) if got != *v as i64 => wrong += 1,
            Some(_) => {}
        }
    }
    extra += found.len().saturating_sub(expected.len() - lost);
    store.close().await;
    if opts.database.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    latencies.sort_by(f64::total_cmp);
    let submissions = latencies.len();
    Ok(LoadReport {
        backend: store.backend().into(),
        mode: match opts.rate {
            None => "closed loop".into(),
            Some(r) => format!("open loop at {r}/s"),
        },
        participants: opts.participants,
        videos_per_participant: opts.videos,
        submissions,
        ratings_sent: submissions * Item::ALL.len(),
        wall_s: wall,
        submissions_per_s: submissions as f64 / wall,
        ratings_per_s: (submissions * Item::ALL.len()) as f64 / wall,
        p50_ms: stats::quantile_sorted(&latencies, 0.5),
        p99_ms: stats::quantile_sorted(&latencies, 0.99),
        max_ms: latencies.last().copied().unwrap_or(f64::NAN),
        lost,
        wrong,
        extra,
    })
}
