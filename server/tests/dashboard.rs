//! The operator dashboard on fixture runs: run directories written to a
//! temporary root, indexed into a fresh database per test (`#[sqlx::test]`,
//! SQLite and PostgreSQL), then the routes driven with `oneshot`. Table I's
//! numbers are checked against values computed here from the fixture with
//! statrs directly (not through the `stats` crate the server uses).

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use http_body_util::BodyExt;
use rand::{Rng, SeedableRng};
use server::dashboard::DashboardSource;
use server::runs::{RunPool, RunStore, index_root};
use sim_worker::eval::{
    EpisodeMetrics, EvalManifest, EvalMethod, MethodRun, StepSignal, write_eval_dir,
};
use sim_worker::world::Outcome;
use sqlx::{PgPool, SqlitePool};
use statrs::distribution::{ContinuousCDF, StudentsT};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use survey::store::{Pool, Store};
use tower::ServiceExt;
use web::{AppState, PortalConfig, router};

struct TempDir(PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!(
        "tether-dash-{tag}-{}",
        survey::store::random_token(6)
    ));
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

const METHODS: [&str; 3] = ["dwa", "rl_oe", "applr"];

/// The fixture evaluation's own definitions, which its pages must show.
static FIXTURE_DEFINITIONS: std::sync::LazyLock<artifacts::MetricDefinitions> =
    std::sync::LazyLock::new(|| artifacts::MetricDefinitions {
        proximity: "proximity = % of control steps with min_range < 0.5 m (fixture)".into(),
        stuck:
            "stuck = % of control steps with |progress| < 0.01 m and min_range < 0.15 m (fixture)"
                .into(),
        contacts: "contacts = one per object touched (fixture)".into(),
    });
const EPISODES: usize = 14;

/// A seeded fixture: per method, episodes with outcomes, steps, proximity,
/// stuck steps and RMSE drawn from method-specific ranges, and a few signals each.
fn fixture_runs(seed: u64) -> Vec<MethodRun> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    METHODS
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let mut episodes = Vec::new();
            let mut signals = Vec::new();
            for e in 0..EPISODES {
                let outcome = match rng.random_range(0..10) {
                    0 => Outcome::AbortedTrapped,
                    1 if m == 2 => Outcome::AbortedNoPlan,
                    2 if m == 1 => Outcome::Timeout,
                    _ => Outcome::ReachedGoal,
                };
                let steps = rng.random_range(80..140) + 15 * m;
                let stuck = rng.random_range(0..4);
                episodes.push(EpisodeMetrics {
                    method: name.to_string(),
                    episode: e,
                    seed: seed + e as u64,
                    name: "random".into(),
                    outcome,
                    steps,
                    proximity_pct: rng.random_range(20.0..60.0) - 5.0 * m as f64,
                    stuck_steps: stuck,
                    stuck_pct: 100.0 * stuck as f64 / steps as f64,
                    rmse: if m == 0 {
                        0.0
                    } else {
                        rng.random_range(0.2..0.9)
                    },
                    collisions: 0,
                    replans: 1,
                    episode_return: rng.random_range(-5.0..10.0),
                    path_length: 20.0,
                    proximity_clearance_pct: None,
                    stuck_clearance_pct: None,
                    contacts_walker: Some((e % 4 == 0 && m > 0) as usize),
                    contacts_wheelchair: Some((e == 5 && m == 2) as usize),
                    contacts_static: Some(e % 3 % 2),
                    at_fault_contacts: Some(e % 3 % 2 + (e % 4 == 0 && m > 0) as usize),
                    at_fault_people: Some((e % 4 == 0 && m > 0) as usize),
                    shield_commands: None,
                    shield_shielded: None,
                    shield_brakes: None,
                    shield_steps: None,
                });
                for step in 0..5 {
                    let d: f64 = rng.random_range(0.2..3.4);
                    signals.push(StepSignal {
                        method: name.to_string(),
                        episode: e,
                        seed: seed + e as u64,
                        step,
                        t: step as f64 * 0.5,
                        x: 0.0,
                        y: 0.0,
                        theta: 0.0,
                        v: 0.3,
                        w: 0.0,
                        cmd_v: 0.3,
                        cmd_w: 0.0,
                        expert_v: 0.3,
                        expert_w: 0.0,
                        min_range: d,
                        clearance: d - 0.3,
                        reward: 0.0,
                        stuck: false,
                        collision: false,
                        requested_v: None,
                        requested_w: None,
                    });
                }
            }
            MethodRun {
                method: name.to_string(),
                episodes,
                signals,
                contacts: Vec::new(),
            }
        })
        .collect()
}

fn write_fixture_eval(root: &Path, name: &str, runs: &[MethodRun]) {
    let manifest = EvalManifest {
        map: "hospital".into(),
        episodes: EPISODES,
        seed: 1,
        source: "random".into(),
        baseline: "dwa".into(),
        reference: "dwa".into(),
        methods: runs
            .iter()
            .map(|r| EvalMethod {
                name: r.method.clone(),
                driver: if r.method == "dwa" { "planner" } else { "onnx" }.into(),
                model: None,
                seed: None,
            })
            .collect(),
        created_ms: 1_765_000_000_000,
        definitions: Some(FIXTURE_DEFINITIONS.clone()),
        shield: None,
    };
    write_eval_dir(&root.join(name), &manifest, runs).unwrap();
}

/// A training run directory with `n` complete monitoring records.
fn write_fixture_training(root: &Path, name: &str, n: usize) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    artifacts::RunDir::new(&dir)
        .write_manifest(&artifacts::RunManifest {
            method: "td3oe".into(),
            expert: "dwa".into(),
            seed: 1,
            target: 10_000,
            source: "in-process".into(),
            created_ms: 1_765_000_000_000,
        })
        .unwrap();
    std::fs::write(dir.join("config.toml"), "warmup_steps = 500\n").unwrap();
    let mut text = String::new();
    for i in 1..=n {
        text.push_str(&record_line(i));
    }
    std::fs::write(dir.join("metrics.jsonl"), text).unwrap();
    std::fs::write(dir.join("model.onnx"), b"not really a model").unwrap();
    dir
}

fn record_line(i: usize) -> String {
    format!(
        "{{\"updates\":{u},\"env_steps\":{s},\"episode_return\":{r},\"episode_length\":{l},\
         \"lambda\":{lam},\"lambda_tilde\":0.1,\"deviation_mean\":{d},\"deviation_max\":{dm},\
         \"eps_max\":0.5,\"action_grad_mean\":{g},\"action_grad_max\":{gm},\"g_max\":10.0}}\n",
        u = 500 * i,
        s = 500 * i + 500,
        r = i as f64 * 0.7 - 2.0,
        l = 150.0 - i as f64,
        lam = 3.0 / i as f64,
        d = 0.4 / i as f64,
        dm = 1.2 / i as f64,
        g = 0.5 + 0.1 * i as f64,
        gm = 4.0 + i as f64,
    )
}

struct Dash {
    state: AppState,
    runs: RunStore,
    cookie: String,
    _media: TempDir,
}

async fn dash_for(study_pool: Pool, runs: RunStore) -> Dash {
    let media = temp_dir("media");
    let store = Store::from_pool(study_pool);
    let source = Arc::new(DashboardSource::new(runs.clone(), None));
    let state = AppState::with_runs(
        store,
        PortalConfig::new(media.0.join("media")),
        Some(source),
    )
    .unwrap();
    let c = web::auth::start_session(&state).await.unwrap();
    Dash {
        cookie: format!("{}={}", c.name(), c.value()),
        state,
        runs,
        _media: media,
    }
}

async fn sqlite_dash(pool: SqlitePool) -> Dash {
    survey::store::MIGRATOR.run(&pool).await.unwrap();
    let runs = RunStore::from_pool(RunPool::Sqlite(pool.clone()))
        .await
        .unwrap();
    dash_for(Pool::Sqlite(pool), runs).await
}

async fn pg_dash(pool: PgPool) -> Dash {
    survey::store::MIGRATOR.run(&pool).await.unwrap();
    let runs = RunStore::from_pool(RunPool::Postgres(pool.clone()))
        .await
        .unwrap();
    dash_for(Pool::Postgres(pool), runs).await
}

struct Res {
    status: StatusCode,
    content_type: String,
    body: String,
}

impl Dash {
    async fn get_as(&self, uri: &str, cookie: &str) -> Res {
        let req = Request::get(uri)
            .header(header::COOKIE, cookie)
            .body(Body::empty())
            .unwrap();
        let res = router(self.state.clone()).oneshot(req).await.unwrap();
        let (parts, body) = res.into_parts();
        let bytes = body.collect().await.unwrap().to_bytes().to_vec();
        Res {
            status: parts.status,
            content_type: parts
                .headers
                .get(header::CONTENT_TYPE)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .to_string(),
            body: String::from_utf8_lossy(&bytes).into_owned(),
        }
    }
    async fn get(&self, uri: &str) -> Res {
        self.get_as(uri, &self.cookie).await
    }
}

// ---- independent reference computations (statrs only) ----

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

fn var(x: &[f64]) -> f64 {
    let m = mean(x);
    x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)
}

/// Mean and the Student-t 95% interval.
fn ci95(x: &[f64]) -> (f64, f64, f64) {
    let m = mean(x);
    let t = StudentsT::new(0.0, 1.0, x.len() as f64 - 1.0)
        .unwrap()
        .inverse_cdf(0.975);
    let h = t * (var(x) / x.len() as f64).sqrt();
    (m, m - h, m + h)
}

/// Welch's two-sided p-value.
fn welch_p(a: &[f64], b: &[f64]) -> f64 {
    let (va, vb) = (var(a) / a.len() as f64, var(b) / b.len() as f64);
    let t = (mean(a) - mean(b)) / (va + vb).sqrt();
    let df =
        (va + vb).powi(2) / (va * va / (a.len() as f64 - 1.0) + vb * vb / (b.len() as f64 - 1.0));
    2.0 * (1.0 - StudentsT::new(0.0, 1.0, df).unwrap().cdf(t.abs()))
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-9 * (1.0 + b.abs()),
        "{what}: dashboard {a} vs reference {b}"
    );
}

fn field(rec: &csv::StringRecord, headers: &csv::StringRecord, name: &str) -> f64 {
    let i = headers.iter().position(|h| h == name).unwrap();
    rec[i]
        .parse()
        .unwrap_or_else(|_| panic!("{name}: {:?}", &rec[i]))
}

async fn check_compare_against_reference(d: &Dash) {
    let root = temp_dir("runs");
    let runs = fixture_runs(7);
    write_fixture_eval(&root.0, "evalA", &runs);
    let report = index_root(&d.runs, &root.0, None).await.unwrap();
    assert_eq!(report.evals_indexed, 1, "{report:?}");
    assert!(report.problems.is_empty(), "{report:?}");
    // Indexing again changes nothing (the manifest is the same).
    assert_eq!(
        index_root(&d.runs, &root.0, None)
            .await
            .unwrap()
            .evals_indexed,
        0
    );

    let q = "rows=evalA/dwa,evalA/rl_oe,evalA/applr&baseline=evalA/dwa";
    let res = d.get(&format!("/ops/compare.csv?{q}")).await;
    assert_eq!(res.status, StatusCode::OK, "{}", res.body);
    assert!(res.content_type.starts_with("text/csv"));
    let mut rdr = csv::Reader::from_reader(res.body.as_bytes());
    let headers = rdr.headers().unwrap().clone();
    let recs: Vec<csv::StringRecord> = rdr.records().map(Result::unwrap).collect();
    assert_eq!(recs.len(), 3);

    let reached = |r: &MethodRun| -> Vec<f64> {
        r.episodes
            .iter()
            .filter(|e| e.outcome == Outcome::ReachedGoal)
            .map(|e| e.steps as f64)
            .collect()
    };
    let prox = |r: &MethodRun| -> Vec<f64> { r.episodes.iter().map(|e| e.proximity_pct).collect() };
    let base = &runs[0];
    for (rec, run) in recs.iter().zip(&runs) {
        assert_eq!(&rec[1], run.method.as_str());
        let f = |n: &str| field(rec, &headers, n);
        let steps = reached(run);
        let (m, lo, hi) = ci95(&steps);
        close(f("steps_mean"), m, "steps mean");
        close(f("steps_ci_low"), lo, "steps CI low");
        close(f("steps_ci_high"), hi, "steps CI high");
        assert_eq!(f("steps_n") as usize, steps.len());
        assert_eq!(f("reached") as usize, steps.len());
        let (pm, plo, phi) = ci95(&prox(run));
        close(f("proximity_pct_mean"), pm, "proximity mean");
        close(f("proximity_ci_low"), plo, "proximity CI low");
        close(f("proximity_ci_high"), phi, "proximity CI high");
        let aborted = run
            .episodes
            .iter()
            .filter(|e| matches!(e.outcome, Outcome::AbortedNoPlan | Outcome::AbortedTrapped))
            .count();
        assert_eq!(f("aborted") as usize, aborted);
        let stuck: usize = run.episodes.iter().map(|e| e.stuck_steps).sum();
        let total: usize = run.episodes.iter().map(|e| e.steps).sum();
        close(
            f("stuck_pct"),
            100.0 * stuck as f64 / total as f64,
            "stuck %",
        );
        let rmse: Vec<f64> = run.episodes.iter().map(|e| e.rmse).collect();
        close(f("rmse_mean"), mean(&rmse), "rmse mean");
        // Contacts by kind and fault, and per km (20 m per fixture episode).
        let sum = |g: fn(&EpisodeMetrics) -> Option<usize>| -> usize {
            run.episodes.iter().map(|e| g(e).unwrap()).sum()
        };
        let people = sum(|e| e.contacts_walker) + sum(|e| e.contacts_wheelchair);
        let total = people + sum(|e| e.contacts_static);
        assert_eq!(f("contacts") as usize, total, "{}", run.method);
        assert_eq!(f("contacts_people") as usize, people, "{}", run.method);
        assert_eq!(
            f("at_fault_contacts") as usize,
            sum(|e| e.at_fault_contacts)
        );
        assert_eq!(f("at_fault_people") as usize, sum(|e| e.at_fault_people));
        let km = 20.0 * EPISODES as f64 / 1000.0;
        close(f("contacts_per_km"), total as f64 / km, "contacts per km");
        close(
            f("at_fault_per_km"),
            sum(|e| e.at_fault_contacts) as f64 / km,
            "at-fault contacts per km",
        );
        if run.method == "dwa" {
            assert_eq!(&rec[2], "1", "dwa is the baseline");
            assert_eq!(
                &rec[headers.iter().position(|h| h == "steps_welch_p").unwrap()],
                ""
            );
        } else {
            let (rm, rlo, rhi) = ci95(&rmse);
            close(f("rmse_mean"), rm, "rmse mean");
            close(f("rmse_ci_low"), rlo, "rmse CI low");
            close(f("rmse_ci_high"), rhi, "rmse CI high");
            let bs = reached(base);
            close(
                f("steps_delta_pct"),
                100.0 * (mean(&steps) - mean(&bs)) / mean(&bs),
                "steps delta %",
            );
            close(f("steps_welch_p"), welch_p(&steps, &bs), "steps Welch p");
            let bp = prox(base);
            close(
                f("proximity_delta_pct"),
                100.0 * (pm - mean(&bp)) / mean(&bp),
                "proximity delta %",
            );
            close(
                f("proximity_welch_p"),
                welch_p(&prox(run), &bp),
                "proximity Welch p",
            );
        }
    }

    // The HTML table: sorted by steps, ascending then descending.
    let means: Vec<(String, f64)> = runs
        .iter()
        .map(|r| (format!("evalA/{}", r.method), mean(&reached(r))))
        .collect();
    let order = |body: &str| -> Vec<String> {
        body.split("data-row=\"")
            .skip(1)
            .map(|s| s[..s.find('"').unwrap()].to_string())
            .collect()
    };
    let mut asc = means.clone();
    asc.sort_by(|a, b| a.1.total_cmp(&b.1));
    let asc: Vec<String> = asc.into_iter().map(|x| x.0).collect();
    let page = d.get(&format!("/ops/compare?{q}&sort=steps")).await;
    assert_eq!(page.status, StatusCode::OK, "{}", page.body);
    assert_eq!(order(&page.body), asc);
    let page = d.get(&format!("/ops/compare?{q}&sort=steps&desc=1")).await;
    let mut desc = asc.clone();
    desc.reverse();
    assert_eq!(order(&page.body), desc);
    // Each metric's words are the evaluation's own, not a fixed text.
    for text in [
        &FIXTURE_DEFINITIONS.proximity,
        &FIXTURE_DEFINITIONS.stuck,
        &FIXTURE_DEFINITIONS.contacts,
    ] {
        let html = text
            .replace('&', "&#38;")
            .replace('<', "&#60;")
            .replace('>', "&#62;");
        assert!(
            page.body.contains(text.as_str()) || page.body.contains(&html),
            "the page says {text:?}"
        );
    }
    assert!(
        !page.body.contains("clearance under"),
        "no fixed definition of proximity"
    );
    // The baseline's mean with its CI, as the table prints it.
    let (m, lo, hi) = ci95(&reached(base));
    assert!(
        page.body.contains(&format!("{m:.2} [{lo:.2}, {hi:.2}]")),
        "the page shows the baseline's steps"
    );
    // The sorted CSV follows the table.
    let sorted = d
        .get(&format!("/ops/compare.csv?{q}&sort=steps&desc=1"))
        .await;
    let methods: Vec<String> = csv::Reader::from_reader(sorted.body.as_bytes())
        .records()
        .map(|r| format!("evalA/{}", &r.unwrap()[1]))
        .collect();
    assert_eq!(methods, desc);
}

#[sqlx::test(migrations = false)]
async fn compare_view_matches_an_independent_computation_sqlite(pool: SqlitePool) {
    check_compare_against_reference(&sqlite_dash(pool).await).await;
}

#[sqlx::test(migrations = false)]
async fn compare_view_matches_an_independent_computation_postgres(pool: PgPool) {
    check_compare_against_reference(&pg_dash(pool).await).await;
}

#[sqlx::test(migrations = false)]
async fn compare_refuses_bad_selections_and_needs_a_login(pool: SqlitePool) {
    let d = sqlite_dash(pool).await;
    let root = temp_dir("runs");
    write_fixture_eval(&root.0, "evalA", &fixture_runs(3));
    index_root(&d.runs, &root.0, None).await.unwrap();
    let ok = "/ops/compare?rows=evalA/dwa,evalA/rl_oe";
    assert_eq!(d.get(ok).await.status, StatusCode::OK);
    let anonymous = d.get_as(ok, "").await;
    assert_eq!(anonymous.status, StatusCode::SEE_OTHER);
    for (uri, code) in [
        ("/ops/compare", StatusCode::BAD_REQUEST),
        ("/ops/compare?rows=nomethod", StatusCode::BAD_REQUEST),
        (
            "/ops/compare?rows=evalA/dwa&sort=colour",
            StatusCode::BAD_REQUEST,
        ),
        (
            "/ops/compare?rows=evalA/dwa&bogus=1",
            StatusCode::BAD_REQUEST,
        ),
        ("/ops/compare?rows=evalA/teb", StatusCode::NOT_FOUND),
        ("/ops/compare?rows=evalZ/dwa", StatusCode::NOT_FOUND),
        (
            "/ops/compare/fig9.svg?rows=evalA/dwa",
            StatusCode::NOT_FOUND,
        ),
        ("/ops/runs/evalA", StatusCode::NOT_FOUND),
        ("/ops/runs/nope/curves/return.svg", StatusCode::NOT_FOUND),
    ] {
        let r = d.get(uri).await;
        assert_eq!(r.status, code, "{uri}: {}", r.body);
    }
    // Eleven rows: more than the figures have colours for.
    let many: Vec<String> = (0..11).map(|i| format!("run{i}/m")).collect();
    let r = d
        .get(&format!("/ops/compare?rows={}", many.join(",")))
        .await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
}

/// Every element's fill/stroke colours and every text of an SVG document.
fn svg_parts(svg: &str) -> (Vec<String>, Vec<String>) {
    let doc = roxmltree::Document::parse(svg).expect("the figure is well-formed XML");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let mut colours = Vec::new();
    let mut texts = Vec::new();
    for n in doc.descendants() {
        for a in ["fill", "stroke"] {
            if let Some(v) = n.attribute(a) {
                colours.push(v.to_ascii_uppercase());
            }
        }
        if n.tag_name().name() == "text"
            && let Some(t) = n.text()
        {
            texts.push(t.trim().to_string());
        }
    }
    (colours, texts)
}

#[sqlx::test(migrations = false)]
async fn figures_are_svg_with_one_series_per_method(pool: SqlitePool) {
    let d = sqlite_dash(pool).await;
    let root = temp_dir("runs");
    write_fixture_eval(&root.0, "evalA", &fixture_runs(11));
    write_fixture_training(&root.0, "trainA", 6);
    index_root(&d.runs, &root.0, None).await.unwrap();
    let q = "rows=evalA/dwa,evalA/rl_oe,evalA/applr&baseline=evalA/dwa";
    let palette: Vec<String> = (0..10).map(web::figures::method_color_hex).collect();
    for fig in ["fig4", "fig5", "fig6", "fig7", "fig8"] {
        let r = d.get(&format!("/ops/compare/{fig}.svg?{q}")).await;
        assert_eq!(r.status, StatusCode::OK, "{fig}: {}", r.body);
        assert_eq!(r.content_type, "image/svg+xml");
        let (colours, texts) = svg_parts(&r.body);
        for (i, m) in METHODS.iter().enumerate() {
            assert!(
                texts.iter().any(|t| t == m),
                "{fig}: a legend entry for {m} (texts: {texts:?})"
            );
            assert!(
                colours.contains(&palette[i]),
                "{fig}: {m}'s colour {} is drawn",
                palette[i]
            );
        }
        // No fourth method colour: one series per method, no more.
        assert!(
            !colours.contains(&palette[3]),
            "{fig}: a colour beyond the three methods"
        );
    }
    // Training curves: the deviation plot has its two series and eps_max.
    let r = d.get("/ops/runs/trainA/curves/deviation.svg").await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.body);
    let (colours, texts) = svg_parts(&r.body);
    for (i, label) in ["mean deviation", "max deviation", "eps_max"]
        .iter()
        .enumerate()
    {
        assert!(texts.iter().any(|t| t == label), "{label} in {texts:?}");
        assert!(colours.contains(&palette[i]));
    }
    for (metric, _) in web::figures::CURVES {
        let r = d
            .get(&format!("/ops/runs/trainA/curves/{metric}.svg"))
            .await;
        assert_eq!(r.status, StatusCode::OK, "{metric}");
        svg_parts(&r.body);
    }
    assert_eq!(
        d.get("/ops/runs/trainA/curves/colour.svg").await.status,
        StatusCode::NOT_FOUND
    );
}

/// `server figures` writes the same SVGs the compare page serves.
#[sqlx::test(migrations = false)]
async fn written_figures_are_the_dashboards(pool: SqlitePool) {
    let d = sqlite_dash(pool).await;
    let root = temp_dir("runs-figures");
    write_fixture_eval(&root.0, "evalA", &fixture_runs(11));
    index_root(&d.runs, &root.0, None).await.unwrap();
    let out = temp_dir("figures-out");
    let rows: Vec<String> = ["evalA/dwa", "evalA/rl_oe", "evalA/applr"]
        .map(String::from)
        .to_vec();
    let (r0, o0) = (root.0.clone(), out.0.clone());
    let written = tokio::task::spawn_blocking(move || {
        server::dashboard::write_figures(&r0, &rows, "evalA/dwa", &o0)
    })
    .await
    .unwrap()
    .unwrap();
    assert_eq!(written.len(), 5);
    let q = "rows=evalA/dwa,evalA/rl_oe,evalA/applr&baseline=evalA/dwa";
    for fig in ["fig4", "fig5", "fig6", "fig7", "fig8"] {
        let served = d.get(&format!("/ops/compare/{fig}.svg?{q}")).await;
        assert_eq!(served.status, StatusCode::OK);
        let file = std::fs::read_to_string(out.0.join(format!("{fig}.svg"))).unwrap();
        assert_eq!(file, served.body, "{fig}");
    }
    let e = tokio::task::spawn_blocking(move || {
        server::dashboard::write_figures(
            &root.0,
            &["evalA/dwa".to_string(), "evalA/nope".to_string()],
            "evalA/dwa",
            &out.0,
        )
    })
    .await
    .unwrap()
    .unwrap_err();
    assert!(e.to_string().contains("nope"), "{e}");
}

#[sqlx::test(migrations = false)]
async fn training_runs_are_indexed_as_they_grow(pool: SqlitePool) {
    let d = sqlite_dash(pool).await;
    let root = temp_dir("runs");
    let dir = write_fixture_training(&root.0, "trainA", 4);
    // A record being written (no newline yet) is not read.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(dir.join("metrics.jsonl"))
        .unwrap();
    use std::io::Write;
    let line5 = record_line(5);
    f.write_all(&line5.as_bytes()[..20]).unwrap();
    let r = index_root(&d.runs, &root.0, None).await.unwrap();
    assert_eq!(
        (r.training_runs, r.metrics_added, r.models_added),
        (1, 4, 1)
    );
    assert_eq!(d.runs.metrics("trainA").await.unwrap().len(), 4);
    // The rest of the line, a malformed line, and one more good record.
    f.write_all(&line5.as_bytes()[20..]).unwrap();
    f.write_all(b"{not json\n").unwrap();
    f.write_all(record_line(6).as_bytes()).unwrap();
    let r = index_root(&d.runs, &root.0, None).await.unwrap();
    assert_eq!(r.metrics_added, 2, "{r:?}");
    assert_eq!(r.problems.len(), 1, "{r:?}");
    assert!(r.problems[0].contains("metrics.jsonl"), "{r:?}");
    let recs = d.runs.metrics("trainA").await.unwrap();
    let updates: Vec<i64> = recs
        .iter()
        .map(|r| r["updates"].as_i64().unwrap())
        .collect();
    assert_eq!(updates, vec![500, 1000, 1500, 2000, 2500, 3000]);
    // Nothing new: nothing added, the model not hashed again.
    let r = index_root(&d.runs, &root.0, None).await.unwrap();
    assert_eq!((r.metrics_added, r.models_added), (0, 0));

    let page = d.get("/ops").await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(page.body.contains("href=\"/ops/runs/trainA\""));
    let page = d.get("/ops/runs/trainA").await;
    assert_eq!(page.status, StatusCode::OK, "{}", page.body);
    assert!(page.body.contains("<span id=\"record-count\">6</span>"));
    assert!(
        page.body.contains("training"),
        "no summary.json: still training"
    );
    let json = d.get("/ops/runs/trainA/metrics.json").await;
    let v: serde_json::Value = serde_json::from_str(&json.body).unwrap();
    assert_eq!(v["records"].as_array().unwrap().len(), 6);
    assert_eq!(v["models"][0]["label"], "model");
    // Finished once summary.json appears.
    std::fs::write(dir.join("summary.json"), "{}").unwrap();
    index_root(&d.runs, &root.0, None).await.unwrap();
    assert_eq!(d.runs.run("trainA").await.unwrap().unwrap().finished, 1);
}

#[sqlx::test(migrations = false)]
async fn a_malformed_evaluation_is_reported_and_keeps_what_was_indexed(pool: SqlitePool) {
    let d = sqlite_dash(pool).await;
    let root = temp_dir("runs");
    let runs = fixture_runs(5);
    write_fixture_eval(&root.0, "evalA", &runs);
    index_root(&d.runs, &root.0, None).await.unwrap();
    // A new manifest whose episodes file is cut mid-line.
    let mut m: EvalManifest =
        serde_json::from_str(&std::fs::read_to_string(root.0.join("evalA/eval.json")).unwrap())
            .unwrap();
    m.created_ms += 1;
    std::fs::write(
        root.0.join("evalA/eval.json"),
        serde_json::to_vec(&m).unwrap(),
    )
    .unwrap();
    let eps = std::fs::read_to_string(root.0.join("evalA/episodes.jsonl")).unwrap();
    std::fs::write(root.0.join("evalA/episodes.jsonl"), &eps[..eps.len() / 2]).unwrap();
    let r = index_root(&d.runs, &root.0, None).await.unwrap();
    assert_eq!(r.evals_indexed, 0);
    assert_eq!(r.problems.len(), 1, "{r:?}");
    assert!(r.problems[0].contains("episodes.jsonl line"), "{r:?}");
    // The earlier index is intact.
    assert_eq!(
        d.runs.episodes("evalA", "rl_oe").await.unwrap().len(),
        EPISODES
    );
}

#[sqlx::test(migrations = false)]
async fn the_live_view_shows_the_server_state(pool: SqlitePool) {
    use server::state::{ModelInfo, ServerState, TrainingInfo};
    survey::store::MIGRATOR.run(&pool).await.unwrap();
    let runs = RunStore::from_pool(RunPool::Sqlite(pool.clone()))
        .await
        .unwrap();
    let st = Arc::new(ServerState::default());
    st.set_alive("worker", "w1", true);
    st.set_alive("robot", "r1", true);
    st.set_alive("robot", "r2", true);
    st.set_alive("robot", "r2", false);
    st.models.lock().unwrap().insert(
        "m".into(),
        ModelInfo {
            version: 7,
            method: "td3oe".into(),
            eps_max: 0.5,
            path: "models/m/7/model.onnx".into(),
        },
    );
    *st.training.lock().unwrap() = Some(TrainingInfo {
        run: "dist".into(),
        updates: 40,
        target_updates: 100,
        actor_version: 3,
        transitions_by_worker: [("w1".to_string(), 640u64)].into(),
        actor_version_by_worker: [("w1".to_string(), 2u32)].into(),
        ..Default::default()
    });
    let source = DashboardSource::new(runs, Some(st.clone()));
    use web::run_source::RunSource;
    let first = source.live().await;
    assert!(first.connected);
    assert_eq!(first.act_rate_hz, 0.0, "no window yet");
    // 10 queries answered in 2 ms each: 3 inside, 1 projected, 6 expert.
    for _ in 0..10 {
        st.metrics.act_queries.inc();
        st.metrics.observe_act_latency(0.002);
    }
    for (status, n) in [("policy", 3), ("projected", 1), ("expert", 6)] {
        for _ in 0..n {
            st.metrics.reply(status);
        }
    }
    // Robot r1 asked model m four times: policy, then the safety layer
    // braked it three times; its agent published a fallback after them.
    // Robot r3 was never answered, only heard stopping.
    use protocol::{ActStatus, CommandSource};
    st.robot_reply("m", "r1", ActStatus::Policy);
    for _ in 0..3 {
        st.robot_reply("m", "r1", ActStatus::Brake);
    }
    st.robot_command("r1", CommandSource::Brake);
    st.robot_command("r1", CommandSource::Fallback);
    st.robot_command("r3", CommandSource::Stop);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let live = source.live().await;
    let names: Vec<&str> = live.robots.iter().map(|r| r.robot.as_str()).collect();
    assert_eq!(names, ["r1", "r3"]);
    let r1 = &live.robots[0];
    assert_eq!((r1.model.as_str(), r1.mode.as_str()), ("m", "fallback"));
    assert_eq!(r1.shielded_share, Some(0.75));
    assert_eq!(r1.fallback_share, Some(0.5));
    assert!(r1.acts_per_s > 0.0, "{r1:?}");
    assert_eq!(
        r1.replies,
        vec![("policy".to_string(), 1), ("brake".to_string(), 3)]
    );
    assert_eq!(live.robots[1].mode, "stop");
    // The per-robot counts are Prometheus's too.
    let text = st.metrics.encode();
    assert!(
        text.contains(
            "tether_act_replies_by_robot_total{model=\"m\",robot=\"r1\",status=\"brake\"} 3"
        ),
        "{text}"
    );
    assert_eq!(
        live.alive,
        vec![
            ("robot".to_string(), vec!["r1".to_string()]),
            ("worker".to_string(), vec!["w1".to_string()])
        ]
    );
    assert_eq!(live.models.len(), 1);
    assert_eq!(
        (live.models[0].name.as_str(), live.models[0].version),
        ("m", 7)
    );
    // Ten queries over at least 0.3 s and (on any machine) well under 10 s.
    assert!(
        live.act_rate_hz > 1.0 && live.act_rate_hz <= 10.0 / 0.3,
        "{}",
        live.act_rate_hz
    );
    assert!((live.act_latency_ms.unwrap() - 2.0).abs() < 1e-9);
    assert_eq!(
        (
            live.replies_inside,
            live.replies_projected,
            live.replies_expert
        ),
        (3, 1, 6)
    );
    assert_eq!(live.projection_share, Some(0.25));
    let t = live.training.unwrap();
    assert_eq!(t.workers, vec![("w1".to_string(), 640, 2)]);

    // The page shows it (behind the login).
    let media = temp_dir("media");
    let state = AppState::with_runs(
        Store::from_pool(Pool::Sqlite(pool)),
        PortalConfig::new(media.0.join("media")),
        Some(Arc::new(source)),
    )
    .unwrap();
    let c = web::auth::start_session(&state).await.unwrap();
    let req = Request::get("/ops/live")
        .header(header::COOKIE, format!("{}={}", c.name(), c.value()))
        .body(Body::empty())
        .unwrap();
    let res = router(state).oneshot(req).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let body =
        String::from_utf8(res.into_body().collect().await.unwrap().to_bytes().to_vec()).unwrap();
    assert!(
        body.contains("<code>w1</code></td><td class=\"num\">640</td><td class=\"num\">2</td>"),
        "{body}"
    );
    assert!(body.contains("25.0%"), "the projection share");
    assert!(
        body.contains("<tr data-robot=\"r1\"><td><code>r1</code></td><td>m</td><td class=\"mode\">fallback</td>"),
        "a row for r1 with its mode: {body}"
    );
}

/// A suite directory: the fixture as the reference condition, and a
/// perturbed copy (the same episodes, rl_oe's proximity 3 higher and
/// applr's 6) as the second; suite.json names both.
fn write_fixture_suite(root: &Path, name: &str) -> PathBuf {
    let dir = root.join(name);
    let reference = fixture_runs(21);
    let mut perturbed = fixture_runs(21);
    for r in &mut perturbed {
        let shift = match r.method.as_str() {
            "rl_oe" => 3.0,
            "applr" => 6.0,
            _ => 0.0,
        };
        for e in &mut r.episodes {
            e.proximity_pct += shift;
        }
    }
    write_fixture_eval(&dir, "as_trained", &reference);
    write_fixture_eval(&dir, "noisy", &perturbed);
    let info = |n: &str, d: &str| sim_worker::suite::ConditionInfo {
        name: n.into(),
        description: d.into(),
        map: "hospital".into(),
        world: vec![],
    };
    sim_worker::suite::SuiteRecord {
        suite: "fixture.toml".into(),
        reference: "as_trained".into(),
        conditions: vec![
            info("as_trained", "as trained"),
            info("noisy", "a noisier LiDAR"),
        ],
    }
    .write(&dir)
    .unwrap();
    dir
}

#[sqlx::test(migrations = false)]
async fn the_transfer_view_is_the_transfer_table_of_the_files_sqlite(pool: SqlitePool) {
    check_transfer(&sqlite_dash(pool).await).await;
}

#[sqlx::test(migrations = false)]
async fn the_transfer_view_is_the_transfer_table_of_the_files_postgres(pool: PgPool) {
    check_transfer(&pg_dash(pool).await).await;
}

async fn check_transfer(d: &Dash) {
    let root = temp_dir("runs");
    let dir = write_fixture_suite(&root.0, "suiteA");
    let report = index_root(&d.runs, &root.0, None).await.unwrap();
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(report.evals_indexed, 2, "each condition is an evaluation");
    // The dashboard lists it.
    let home = d.get("/ops").await;
    assert!(home.body.contains("/ops/transfer/suiteA"), "{}", home.body);
    assert!(home.body.contains("as_trained, noisy"), "{}", home.body);
    // The page's numbers are the table the command line prints from the files.
    let record = sim_worker::suite::SuiteRecord::read(&dir).unwrap();
    let evals =
        sim_worker::seeds::read_evaluations(&[dir.join("as_trained"), dir.join("noisy")]).unwrap();
    let table = sim_worker::transfer::transfer_table(&record, &evals, Some("rl_oe")).unwrap();
    let r = d.get("/ops/transfer/suiteA?focus=rl_oe").await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.body);
    let page = r.body.replace("&#60;", "<").replace("&lt;", "<");
    let noisy = &table.conditions[1];
    assert!(noisy.paired);
    for cell in &noisy.cells {
        let m = sim_worker::transfer::Metric::Proximity;
        let c = web::dashboard::fmt_transfer_cell(
            &web::run_source::TransferCell {
                mean: cell.means.get(&m).map(|x| x.mean),
                half_width: cell.means.get(&m).map_or(0.0, |x| x.half_width),
                delta: cell.changes.get(&m).map(|x| x.delta),
                p: cell.changes.get(&m).and_then(|x| x.p),
            },
            2,
        );
        assert!(page.contains(&c), "{}: {c} not on the page", cell.method);
    }
    // rl_oe moved by exactly 3, applr by 6: paired, the gap rl_oe - applr
    // shrank by 3 (rl_oe degraded less), with no variance (p 0).
    assert!(page.contains("(+3.00, p <0.001)"), "{page}");
    let v = noisy.versus.iter().find(|v| v.other == "applr").unwrap();
    let g = v.gap_change[&sim_worker::transfer::Metric::Proximity];
    assert!((g.delta + 3.0).abs() < 1e-9 && g.paired);
    assert!(page.contains("-3.00 (p <0.001)"), "{page}");
    // A figure per metric, one series per method.
    let palette: Vec<String> = (0..10).map(web::figures::method_color_hex).collect();
    let fig = d
        .get("/ops/transfer/suiteA/proximity.svg?focus=rl_oe")
        .await;
    assert_eq!(fig.status, StatusCode::OK, "{}", fig.body);
    assert_eq!(fig.content_type, "image/svg+xml");
    let (colours, texts) = svg_parts(&fig.body);
    for (i, m) in METHODS.iter().enumerate() {
        assert!(texts.iter().any(|t| t == m), "{m} in {texts:?}");
        assert!(colours.contains(&palette[i]));
    }
    // Unknown suites, figures and focus methods are refused by name.
    assert_eq!(
        d.get("/ops/transfer/nope").await.status,
        StatusCode::NOT_FOUND
    );
    assert_eq!(
        d.get("/ops/transfer/suiteA/colour.svg").await.status,
        StatusCode::NOT_FOUND
    );
    let r = d.get("/ops/transfer/suiteA?focus=ppo").await;
    assert_eq!(r.status, StatusCode::NOT_FOUND);
    assert!(
        r.body.contains("ppo") && r.body.contains("rl_oe"),
        "{}",
        r.body
    );
    let r = d.get("/ops/transfer/suiteA?colour=red").await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST, "{}", r.body);
    // Behind the login.
    let r = d.get_as("/ops/transfer/suiteA", "").await;
    assert_ne!(r.status, StatusCode::OK);
}

/// `server transfer-figures` writes the SVGs the transfer page serves.
#[sqlx::test(migrations = false)]
async fn written_transfer_figures_are_the_dashboards(pool: SqlitePool) {
    let d = sqlite_dash(pool).await;
    let root = temp_dir("runs-transfer-figures");
    write_fixture_suite(&root.0, "suiteB");
    index_root(&d.runs, &root.0, None).await.unwrap();
    let out = temp_dir("transfer-figures-out");
    let (r0, o0) = (root.0.clone(), out.0.clone());
    let written = tokio::task::spawn_blocking(move || {
        server::dashboard::write_transfer_figures(&r0, "suiteB", None, &o0)
    })
    .await
    .unwrap()
    .unwrap();
    let keys = [
        "reached",
        "proximity",
        "at_fault",
        "at_fault_people",
        "rmse",
    ];
    assert_eq!(written.len(), keys.len());
    for key in keys {
        let served = d.get(&format!("/ops/transfer/suiteB/{key}.svg")).await;
        assert_eq!(served.status, StatusCode::OK);
        let file = std::fs::read_to_string(out.0.join(format!("degradation_{key}.svg"))).unwrap();
        assert_eq!(file, served.body, "{key}");
    }
    let e = tokio::task::spawn_blocking(move || {
        server::dashboard::write_transfer_figures(&root.0, "nope", None, &out.0)
    })
    .await
    .unwrap()
    .unwrap_err();
    assert!(e.to_string().contains("nope"), "{e}");
}
