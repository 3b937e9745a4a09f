//! `server quickstart`: the whole system from one command, on embedded
//! defaults (an SQLite file, zenoh on loopback, in-process workers).
//!
//! What it compares is the real result: the RL+OE actor trained to the
//! paper's budget against DWA ([`SHIPPED_ACTOR`]: 1e5 steps, g_max 2, seed
//! 1, committed under docs/table1/models; seed 1 was chosen before any
//! result was seen). Its own short training only shows the machinery, and
//! is labelled so.
//!
//! Stages, each with its own progress bar:
//! 1. train TD3+OE with DWA as the online expert for a short budget, with
//!    the compared actor's certificate (the learner and the simulator on
//!    separate threads, as `server train`);
//! 2. evaluate DWA, the shipped actor and the short run's actor over the
//!    same seeded episodes (`eval.json` + episodes + signals, as `sim_worker
//!    eval --out`);
//! 3. render the study's three scenarios for DWA and the shipped actor to
//!    WebM (ffmpeg);
//! 4. open the portal database, index the runs, import the videos, create a
//!    demo study with one participant link;
//! 5. serve: the zenoh policy server with both actors, a demo robot on the
//!    shipped one
//!    driving the hospital through it over zenoh (so the live view has
//!    something to show), and the portal with the dashboard, until Ctrl-C.
//!
//! Everything lands in one directory (default `demo/`), marked as the quick
//! start's so that a second run may replace it and nothing else is touched.

use crate::portal::{PortalOptions, open_with, shutdown_signal};
use crate::state::ServerState;
use anyhow::{Context, Result, bail};
use artifacts::ModelRepository;
use indicatif::{ProgressBar, ProgressStyle};
use learner::{Method, TrainConfig, TrainRequest, train};
use planners::PlannerKind;
use sim_worker::eval::{
    self, Controller, EpisodeSource, EvalConfig, MethodSpec, PlannerController,
};
use sim_worker::map::Map;
use sim_worker::policy::{OnnxPolicy, PolicyController};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The study's scenarios (the paper's three recorded situations).
pub const SCENARIOS: [&str; 3] = [
    "hallway_trash_can_person",
    "corridor_person",
    "doorway_crossing",
];

/// The run names the quick start writes.
pub const TRAIN_RUN: &str = "td3oe_dwa_quick";
pub const EVAL_RUN: &str = "eval_quick";
/// The shipped actor's name in the evaluation and on the server
/// (`tether/policy/td3oe/act`).
pub const MODEL: &str = "td3oe";
/// The short run's actor, served too.
pub const QUICK_MODEL: &str = "td3oe_quick";
/// The RL+OE actor the quick start compares with DWA and serves unless
/// `--actor` names another (docs/RESULTS.md, "Which setting ships", says
/// why this one).
pub const SHIPPED_ACTOR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../docs/table1/models/td3oe_dwa_gmax2_seed1.onnx"
);
const MARKER: &str = ".tether-quickstart";

#[derive(Debug, Clone, clap::Args)]
pub struct QuickstartOptions {
    /// Where everything goes (replaced if it is a previous quick start's).
    #[arg(long, default_value = "demo")]
    pub dir: PathBuf,
    /// The RL+OE actor compared with DWA: an exported actor with its model
    /// card (default: the shipped one, trained to the paper's 1e5 steps).
    #[arg(long, default_value = SHIPPED_ACTOR)]
    pub actor: PathBuf,
    /// Environment steps of the short training run that shows the machinery
    /// (one update per step after the warm-up).
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    /// Noisy-expert warm-up steps (no updates).
    #[arg(long, default_value_t = 1000)]
    pub warmup: u64,
    /// Paired evaluation episodes per method.
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The portal's address.
    #[arg(long, default_value = "127.0.0.1:8090")]
    pub listen: SocketAddr,
    /// The zenoh server's TCP port on 127.0.0.1.
    #[arg(long, default_value_t = 7447)]
    pub zenoh_port: u16,
    /// Stop once everything is set up instead of serving until Ctrl-C.
    #[arg(long)]
    pub exit: bool,
    /// From TETHER_ADMIN_PASSWORD (never a command-line argument).
    #[arg(skip)]
    pub admin_password: Option<String>,
}

/// What the quick start made (printed at the end; tests read it).
#[derive(Debug, Clone)]
pub struct QuickstartReport {
    pub model: PathBuf,
    pub table: String,
    pub videos: Vec<PathBuf>,
    pub study_id: String,
    pub participant_url: String,
    pub dashboard_url: String,
    pub admin_password: Option<String>,
    pub stage_seconds: Vec<(&'static str, f64)>,
    /// What the portal's front page and dashboard say these runs are.
    pub welcome: String,
}

fn bar(len: u64, prefix: &str, unit: &str) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(&format!(
            "{{prefix:>9}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{elapsed_precise}} {{msg}}"
        ))
        .expect("a valid template")
        .progress_chars("=> "),
    );
    b.set_prefix(prefix.to_string());
    b
}

/// Empties `dir` if it is a previous quick start's (or new); refuses otherwise.
fn prepare_dir(dir: &Path) -> Result<()> {
    if dir.exists() {
        let empty = std::fs::read_dir(dir)?.next().is_none();
        if !empty && !dir.join(MARKER).exists() {
            bail!(
                "{} exists and is not a quick start's directory; give another --dir",
                dir.display()
            );
        }
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir.join("runs"))?;
    std::fs::write(
        dir.join(MARKER),
        b"made by `server quickstart`; it may replace it\n",
    )?;
    Ok(())
}

pub fn run(opts: QuickstartOptions) -> Result<QuickstartReport> {
    if opts.steps <= opts.warmup {
        bail!(
            "--steps ({}) must exceed --warmup ({}): the updates happen after the warm-up",
            opts.steps,
            opts.warmup
        );
    }
    if opts.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    sim_worker::policy::environment().map_err(|e| {
        anyhow::anyhow!(
            "{e}\n(the quick start runs the ONNX actor through onnxruntime: `bash scripts/quickstart.sh` \
             sets ORT_DYLIB_PATH to the PyPI wheel's libonnxruntime.so)"
        )
    })?;
    // The compared actor first: a bad --actor fails before anything of a
    // previous quick start is cleared or any training is done.
    let model = opts.actor.clone();
    let world = TrainConfig::default().world;
    let policy = OnnxPolicy::load(MODEL, &model, world.observation_layout())
        .with_context(|| format!("loading the shipped actor {}", model.display()))?;
    let dir = opts.dir.clone();
    prepare_dir(&dir)?;
    let runs_dir = dir.join("runs");
    let mut stages = Vec::new();
    let map = Arc::new(Map::hospital());

    // 1. Train.
    let t = Instant::now();
    let cfg = TrainConfig {
        warmup_steps: opts.warmup,
        log_every: (opts.steps / 40).clamp(50, 500),
        checkpoint_every: opts.steps,
        td3: certificate_of(&policy.card),
        world: world.clone(),
        ..Default::default()
    };
    let b = bar(opts.steps, "train", "steps");
    let summary = train(
        TrainRequest {
            method: Method::Td3oe,
            expert: PlannerKind::Dwa,
            steps: opts.steps,
            seed: opts.seed,
            out: runs_dir.join(TRAIN_RUN),
            resume: false,
            cfg,
            map: map.clone(),
        },
        &mut |pos, msg| {
            b.set_position(pos);
            if !msg.is_empty() {
                b.set_message(msg.to_string());
            }
        },
    )?;
    b.finish_with_message(format!(
        "{} updates, {} episodes, {:.1} updates/s",
        summary.updates, summary.episodes, summary.updates_per_s
    ));
    stages.push(("train", t.elapsed().as_secs_f64()));
    let quick_model = summary.model.clone();
    let shipped = std::fs::read(&model)
        .with_context(|| format!("the shipped actor {} (--actor)", model.display()))?;
    let models = ModelRepository::new(dir.join("models"));
    models.store(MODEL, 1, &shipped, 0)?;
    models.store(QUICK_MODEL, 1, &std::fs::read(&quick_model)?, 0)?;

    // 2. Evaluate DWA, the shipped actor and the short run's over the same
    //    seeded episodes.
    let t = Instant::now();
    let ecfg = EvalConfig {
        episodes: opts.episodes,
        seed: opts.seed,
        source: EpisodeSource::Random {
            pedestrians: world.crowd.count,
        },
        reference: PlannerKind::Dwa,
        world: world.clone(),
        keep_signals: true,
        shield: Some(certificate::ShieldConfig::default()),
    };
    let quick = OnnxPolicy::load(QUICK_MODEL, &quick_model, world.observation_layout())?;
    let params = world.planners.clone();
    let b = bar(3 * opts.episodes as u64, "evaluate", "episodes");
    let evaluation = eval::evaluate_methods(
        &map,
        &ecfg,
        PlannerKind::Dwa,
        vec![
            MethodSpec::planner(PlannerKind::Dwa, &params),
            MethodSpec::onnx(MODEL, &model, policy.clone(), &params, PlannerKind::Dwa)?,
            MethodSpec::onnx(QUICK_MODEL, &quick_model, quick, &params, PlannerKind::Dwa)?,
        ],
        &|_| b.inc(1),
    )?;
    b.finish_with_message("done");
    let table = evaluation.table();
    evaluation.write_dir(&runs_dir.join(EVAL_RUN))?;
    stages.push(("evaluate", t.elapsed().as_secs_f64()));

    // 3. Render the three scenarios for both.
    let t = Instant::now();
    let video_dir = dir.join("videos");
    std::fs::create_dir_all(&video_dir)?;
    let b = bar(2 * SCENARIOS.len() as u64, "render", "videos");
    let mut videos = Vec::new();
    let mut conditions = Vec::new();
    for scenario in SCENARIOS {
        for method in ["dwa", "td3oe"] {
            b.set_message(format!("{method} {scenario}"));
            let spec = sim_worker::EpisodeSpec::scenario(&map, scenario, opts.seed)?;
            let mut w = sim_worker::World::new(map.clone(), world.clone())?;
            let mut reference = PlannerKind::Dwa.build_with(&params);
            let mut ctrl: Box<dyn Controller> = if method == "dwa" {
                Box::new(PlannerController::with_params(PlannerKind::Dwa, &params))
            } else {
                Box::new(PolicyController::new(&policy, &params, PlannerKind::Dwa)?)
            };
            let mut trace = sim_worker::render::Trace::default();
            eval::run_episode(
                &mut w,
                &spec,
                0,
                ctrl.as_mut(),
                reference.as_mut(),
                PlannerKind::Dwa,
                &mut eval::EpisodeLog::default(),
                Some(&mut trace),
            )?;
            let path = video_dir.join(format!("{method}_{scenario}.webm"));
            sim_worker::render::write_video(
                &map,
                &trace,
                0.025,
                world.episode.control_period,
                10,
                &path,
            )
            .with_context(|| format!("rendering {}", path.display()))?;
            conditions.push((method.to_string(), scenario.to_string(), path.clone()));
            videos.push(path);
            b.inc(1);
        }
    }
    b.finish_with_message("done");
    stages.push(("render", t.elapsed().as_secs_f64()));

    // 4 and 5 on one tokio runtime.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    let report = rt.block_on(portal_and_serve(
        opts.clone(),
        conditions,
        QuickstartReport {
            model,
            table,
            videos,
            study_id: String::new(),
            participant_url: String::new(),
            dashboard_url: String::new(),
            admin_password: None,
            stage_seconds: stages,
            welcome: welcome(&opts, &policy.card),
        },
    ))?;
    Ok(report)
}

async fn portal_and_serve(
    opts: QuickstartOptions,
    conditions: Vec<(String, String, PathBuf)>,
    mut report: QuickstartReport,
) -> Result<QuickstartReport> {
    let t = Instant::now();
    let dir = &opts.dir;
    let b = bar(4, "portal", "steps");
    let mut popts = PortalOptions::new(
        opts.listen,
        format!("sqlite://{}", dir.join("portal/portal.db").display()),
        dir.join("portal/media"),
    );
    popts.runs = Some(dir.join("runs"));
    popts.models = Some(dir.join("models"));
    popts.admin_password = opts.admin_password.clone();
    popts.web.welcome = Some(report.welcome.clone());
    let server_state = Arc::new(ServerState::default());
    b.set_message("database and run index");
    let (state, indexer) = open_with(&popts, Some(server_state.clone())).await?;
    b.inc(1);
    report.admin_password =
        match web::auth::ensure_admin_password(&state.store, opts.admin_password.as_deref())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?
        {
            web::auth::AdminPassword::Generated(p) => Some(p),
            _ => None,
        };
    b.set_message("videos");
    let mut study_conditions = Vec::new();
    for (method, scenario, path) in &conditions {
        let v = web::media::import_file(&state, path)
            .await
            .map_err(|e| anyhow::anyhow!("importing {}: {e}", path.display()))?;
        study_conditions.push((method.clone(), scenario.clone(), v.sha256));
    }
    b.inc(1);
    b.set_message("demo study");
    let study = state
        .store
        .create_study(&survey::store::NewStudy {
            name: "Tether demo: TD3+OE against DWA".into(),
            seed: opts.seed,
            baseline: "dwa".into(),
            attention_check: false,
            conditions: study_conditions,
        })
        .await?;
    let participant = state
        .store
        .add_participants(&study.id, 1)
        .await?
        .pop()
        .context("a participant link")?;
    b.inc(1);
    let listener = tokio::net::TcpListener::bind(opts.listen)
        .await
        .with_context(|| format!("binding {}", opts.listen))?;
    let addr = listener.local_addr()?;
    report.study_id = study.id.clone();
    report.participant_url = format!("http://{addr}/s/{}", participant.token);
    report.dashboard_url = format!("http://{addr}/ops");
    b.inc(1);
    b.finish_with_message("done");
    report
        .stage_seconds
        .push(("portal", t.elapsed().as_secs_f64()));
    print_report(&report, &opts);
    if opts.exit {
        if let Some(i) = indexer {
            i.abort();
        }
        state.store.close().await;
        return Ok(report);
    }

    // 5. Serve: zenoh policy server, a demo robot, the portal.
    let stop = Arc::new(AtomicBool::new(false));
    let endpoint = format!("tcp/127.0.0.1:{}", opts.zenoh_port);
    let server = {
        let (stop, state, endpoint) = (stop.clone(), server_state.clone(), endpoint.clone());
        let cfg = crate::serve::ServeConfig {
            endpoints: node::Endpoints::listen_on(&endpoint),
            models: ModelRepository::new(dir.join("models")),
            ..Default::default()
        };
        std::thread::spawn(move || {
            if let Err(e) =
                crate::serve::serve_with_state(cfg, state, &|| stop.load(Ordering::Relaxed))
            {
                tracing::error!("zenoh server: {e}");
            }
        })
    };
    let robot = {
        let (stop, seed) = (stop.clone(), opts.seed);
        std::thread::spawn(move || {
            if let Err(e) = demo_robot(&endpoint, seed, &stop) {
                tracing::error!("demo robot: {e:#}");
            }
        })
    };
    println!("serving until Ctrl-C");
    web::serve(listener, state.clone(), shutdown_signal()).await?;
    stop.store(true, Ordering::Relaxed);
    let _ = server.join();
    // The robot may be mid-episode; it holds nothing that needs closing.
    drop(robot);
    if let Some(i) = indexer {
        i.abort();
    }
    state.store.close().await;
    Ok(report)
}

/// The short run's TD3+OE settings: the paper preset's, with the shipped
/// actor's certificate (its card's eps_max and g_max, hence lambda0) where
/// the card gives one, so that the machinery shown trains the setting
/// compared and served.
fn certificate_of(card: &protocol::ModelCard) -> learner::agent::Td3OeConfig {
    let mut td3 = TrainConfig::default().td3;
    if Method::from_name(&card.method) == Some(Method::Td3oe) {
        td3.eps_max = card.eps_max.unwrap_or(td3.eps_max);
        td3.g_max = card.g_max.unwrap_or(td3.g_max);
    }
    td3
}

/// What the quick start's portal shows, on its front page and dashboard:
/// the compared actor as its model card describes it, so that another
/// `--actor` is described as what it is.
fn welcome(opts: &QuickstartOptions, card: &protocol::ModelCard) -> String {
    let actor = opts
        .actor
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(
        "This is Tether's quick start. Its Table I (the evaluation {EVAL_RUN}) compares DWA with \
         {MODEL}, {}, over the same {} seeded episodes. The demo robot on the live view drives \
         with {MODEL}, and the demo study's videos show it against DWA.\n\n\
         The training run {TRAIN_RUN} and its actor {QUICK_MODEL} are this quick start's own \
         {}-step training: they show the machinery (training curves, export, serving). A run \
         this short is not the paper's result: its actor stays close to DWA, which it \
         imitates, and it is not compared over seeds. docs/RESULTS.md has every method over \
         several seeds.",
        describe_actor(&actor, card),
        opts.episodes,
        opts.steps
    )
}

/// An actor as its card tells it: method, expert, training budget and, for
/// RL+OE, the certificate's settings.
fn describe_actor(file: &str, card: &protocol::ModelCard) -> String {
    let mut s = match Method::from_name(&card.method) {
        Some(m) => format!("the {} actor {file}", m.paper_name()),
        None => format!("the actor {file}"),
    };
    if let Some(e) = &card.expert {
        s += &format!(", trained with {} as its expert", e.to_uppercase());
    }
    if let Some(n) = card.training_steps {
        s += &format!(" for {:e} steps", n as f64);
        if n == 100_000 {
            s += " (the paper's budget)";
        }
    }
    if let (Some(g), Some(l), Some(e)) = (card.g_max, card.lambda0, card.eps_max) {
        s += &format!(", g_max {g} and lambda0 {l} (certified radius eps_max {e})");
    }
    s
}

fn print_report(r: &QuickstartReport, opts: &QuickstartOptions) {
    println!();
    println!(
        "Table I (quick start, {} paired episodes, seed {}): DWA; {MODEL}, the RL+OE actor \
         trained to the paper's 1e5 steps ({}); {QUICK_MODEL}, this run's {}-step training, \
         which shows the machinery, not the paper's budget:",
        opts.episodes,
        opts.seed,
        opts.actor.display(),
        opts.steps
    );
    print!("{}", r.table);
    println!();
    for (stage, s) in &r.stage_seconds {
        println!("  {stage:<9} {s:>7.1} s");
    }
    println!();
    println!("Dashboard:        {}", r.dashboard_url);
    println!(
        "Compare:          {}/compare?rows={EVAL_RUN}/dwa,{EVAL_RUN}/{MODEL},{EVAL_RUN}/{QUICK_MODEL}&baseline={EVAL_RUN}/dwa",
        r.dashboard_url
    );
    println!("Training curves:  {}/runs/{TRAIN_RUN}", r.dashboard_url);
    println!("Demo study link:  {}", r.participant_url);
    match &r.admin_password {
        Some(p) => println!(
            "Admin password:   {p}  (generated, shown once; TETHER_ADMIN_PASSWORD sets it)"
        ),
        None => println!("Admin password:   as set before (TETHER_ADMIN_PASSWORD)"),
    }
    if opts.exit {
        println!(
            "Serve it again:   server serve --listen tcp/127.0.0.1:{} --models {} --portal {} \
             --database sqlite://{} --media {} --runs {} --models-dir {}",
            opts.zenoh_port,
            opts.dir.join("models").display(),
            opts.listen,
            opts.dir.join("portal/portal.db").display(),
            opts.dir.join("portal/media").display(),
            opts.dir.join("runs").display(),
            opts.dir.join("models").display(),
        );
    }
}

/// A controller that asks the server over zenoh and keeps to a real-time-ish
/// pace, like a robot would (not as fast as the simulator can go).
struct Paced(sim_worker::remote::RemotePolicy);

impl Controller for Paced {
    fn name(&self) -> String {
        self.0.name()
    }
    fn reset(&mut self) {
        self.0.reset()
    }
    fn act(
        &mut self,
        world: &sim_worker::World,
        obs: &sim_worker::world::Observation,
        expert: sim_worker::robot::Twist,
    ) -> sim_worker::robot::Twist {
        std::thread::sleep(Duration::from_millis(50));
        self.0.act(world, obs, expert)
    }
}

/// The demo robot's name on the network and the live view.
pub const DEMO_ROBOT: &str = "demo-robot";

/// Drives seeded hospital episodes through the served model until `stop`.
fn demo_robot(endpoint: &str, seed: u64, stop: &AtomicBool) -> Result<()> {
    let session = node::open(&node::Endpoints::connect_to(endpoint))?;
    let _token = node::alive(&session, "robot", DEMO_ROBOT)?;
    let map = Arc::new(Map::hospital());
    let world_cfg = sim_worker::world::WorldConfig::default();
    let stats = Arc::new(sim_worker::remote::RemoteStats::default());
    let mut episode = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let spec = sim_worker::EpisodeSpec::random(
            &map,
            seed.wrapping_add(1000 + episode),
            world_cfg.crowd.count,
            world_cfg.robot.radius,
        )?;
        let mut w = sim_worker::World::new(map.clone(), world_cfg.clone())?;
        let mut reference = PlannerKind::Dwa.build_with(&world_cfg.planners);
        let mut ctrl = Paced(
            sim_worker::remote::RemotePolicy::new(
                MODEL,
                session.clone(),
                Duration::from_millis(200),
                stats.clone(),
            )
            .as_robot(DEMO_ROBOT),
        );
        eval::run_episode(
            &mut w,
            &spec,
            episode as usize,
            &mut ctrl,
            reference.as_mut(),
            PlannerKind::Dwa,
            &mut eval::EpisodeLog::default(),
            None,
        )?;
        episode += 1;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_actor_fails_before_a_previous_quick_start_is_cleared() {
        let dir = std::env::temp_dir().join(format!("tether-qs-actor-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(MARKER), b"a previous quick start").unwrap();
        std::fs::write(dir.join("kept.txt"), b"its results").unwrap();
        let actor = dir.join("not_a_model.onnx");
        std::fs::write(&actor, b"not an ONNX model").unwrap();
        let opts = QuickstartOptions {
            dir: dir.clone(),
            actor,
            steps: 3000,
            warmup: 1000,
            episodes: 1,
            seed: 1,
            listen: "127.0.0.1:0".parse().unwrap(),
            zenoh_port: 0,
            exit: true,
            admin_password: None,
        };
        let e = format!("{:#}", run(opts).unwrap_err());
        assert!(e.contains("loading the shipped actor"), "{e}");
        assert_eq!(std::fs::read(dir.join("kept.txt")).unwrap(), b"its results");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_welcome_describes_the_actor_by_its_card() {
        let mut card = protocol::ModelCard::new("td3oe", protocol::PolicyOutput::Command);
        card.expert = Some("dwa".into());
        card.training_steps = Some(100_000);
        card.g_max = Some(2.0);
        card.lambda0 = Some(0.5);
        card.eps_max = Some(1.0);
        assert_eq!(
            describe_actor("a.onnx", &card),
            "the RL+OE actor a.onnx, trained with DWA as its expert for 1e5 steps \
             (the paper's budget), g_max 2 and lambda0 0.5 (certified radius eps_max 1)"
        );
        // The short run trains that certificate.
        let td3 = certificate_of(&card);
        assert_eq!((td3.eps_max, td3.g_max, td3.lambda0()), (1.0, 2.0, 0.5));
        // A card that says less is told as less, not filled in.
        let mut short = protocol::ModelCard::new("td3", protocol::PolicyOutput::Command);
        short.training_steps = Some(3000);
        assert_eq!(
            describe_actor("b.onnx", &short),
            "the RL (TD3) actor b.onnx for 3e3 steps"
        );
        // and trains the paper preset's certificate.
        assert_eq!(certificate_of(&short), TrainConfig::default().td3);
    }
}
