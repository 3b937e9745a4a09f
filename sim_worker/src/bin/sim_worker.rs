//! `sim_worker`: evaluate planners on seeded episodes, benchmark the simulator,
//! check maps. A thin CLI over the library.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use planners::PlannerKind;
use sim_worker::Map;
use sim_worker::collector::CollectorConfig;
use sim_worker::eval::{self, EpisodeSource, EvalConfig, MethodSpec, PlannerController};
use sim_worker::policy::{OnnxPolicy, PolicyController};
use sim_worker::suite::Suite;
use sim_worker::world::WorldConfig;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Parser)]
#[command(
    name = "sim_worker",
    version,
    about = "Tether's hospital simulator and classical planners"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum Format {
    Jsonl,
    Csv,
}

#[derive(clap::Args)]
struct WorldArgs {
    /// Map file: Tether TOML or ROS map_server YAML (default: the built-in hospital).
    #[arg(long)]
    map: Option<PathBuf>,
    /// World configuration (TOML with [robot], [lidar], [crowd], [reward], [episode]).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Pedestrians in random episodes (default from the config: 14).
    #[arg(long)]
    pedestrians: Option<usize>,
}

impl WorldArgs {
    fn load_map(&self) -> Result<Arc<Map>> {
        Ok(Arc::new(match &self.map {
            Some(p) => Map::load(p)?,
            None => Map::hospital(),
        }))
    }

    /// The configuration as a table a suite's overlays merge over (the
    /// file's, with `--pedestrians`; empty: the paper preset).
    fn table(&self) -> Result<toml::Table> {
        let mut t: toml::Table = match &self.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading config {}", p.display()))?;
                toml::from_str(&text)
                    .with_context(|| format!("config {} is not TOML", p.display()))?
            }
            None => toml::Table::new(),
        };
        if let Some(n) = self.pedestrians {
            let crowd = t
                .entry("crowd")
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            match crowd {
                toml::Value::Table(c) => {
                    c.insert("count".into(), toml::Value::Integer(n as i64));
                }
                _ => bail!("config's crowd is not a table"),
            }
        }
        Ok(t)
    }

    fn load(&self) -> Result<(Arc<Map>, WorldConfig)> {
        let map = self.load_map()?;
        let cfg = WorldConfig::try_from(self.table()?).with_context(|| match &self.config {
            Some(p) => format!("config {} is not a valid world configuration", p.display()),
            None => "the world configuration".into(),
        })?;
        cfg.validate()?;
        Ok((map, cfg))
    }
}

/// What `eval` runs, whatever the world: the methods, the episodes, the
/// safety layer. A suite runs it once per condition.
struct EvalRun {
    planner: Vec<PlannerKind>,
    policies: Vec<(String, PathBuf)>,
    remotes: Vec<String>,
    net: node::ZenohArgs,
    deadline_ms: u64,
    episodes: usize,
    seed: u64,
    baseline: PlannerKind,
    reference: PlannerKind,
    shield: Option<certificate::ShieldConfig>,
    keep_signals: bool,
}

impl EvalRun {
    /// Every method on the episodes of `map` under `cfg` (random, or the
    /// named scenario), with Table I and the safety layer's counts printed.
    fn run(
        &self,
        map: &Arc<Map>,
        cfg: WorldConfig,
        scenario: Option<String>,
    ) -> Result<eval::Evaluation> {
        let source = match scenario {
            Some(name) => {
                if map.scenario(&name).is_none() {
                    bail!(
                        "unknown scenario {name:?}; {} has: {}",
                        map.name,
                        map.scenarios
                            .iter()
                            .map(|s| s.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                }
                EpisodeSource::Scenario(name)
            }
            None => EpisodeSource::Random {
                pedestrians: cfg.crowd.count,
            },
        };
        let ecfg = EvalConfig {
            episodes: self.episodes,
            seed: self.seed,
            source,
            reference: self.reference,
            world: cfg,
            keep_signals: self.keep_signals,
            shield: self.shield,
        };
        let mut order = self.planner.clone();
        if !order.contains(&self.baseline) {
            order.insert(0, self.baseline);
        }
        let mut methods: Vec<MethodSpec> = order
            .iter()
            .map(|k| MethodSpec::planner(*k, &ecfg.world.planners))
            .collect();
        for (name, path) in &self.policies {
            let policy = OnnxPolicy::load(name, path, ecfg.world.observation_layout())?;
            methods.push(MethodSpec::onnx(
                name,
                path,
                policy,
                &ecfg.world.planners,
                self.reference,
            )?);
        }
        let mut remote_stats = Vec::new();
        if !self.remotes.is_empty() {
            let session = node::open(&self.net.endpoints(node::Side::Connect))?;
            let deadline = std::time::Duration::from_millis(self.deadline_ms);
            for name in &self.remotes {
                let stats = Arc::new(sim_worker::remote::RemoteStats::default());
                remote_stats.push((name.clone(), stats.clone()));
                let (s, n) = (session.clone(), name.clone());
                methods.push(MethodSpec {
                    method: eval::EvalMethod {
                        name: name.clone(),
                        driver: "remote".into(),
                        model: None,
                        seed: None,
                    },
                    planner: None,
                    make: Box::new(move || {
                        Box::new(sim_worker::remote::RemotePolicy::new(
                            &n,
                            s.clone(),
                            deadline,
                            stats.clone(),
                        ))
                    }),
                });
            }
        }
        let bar = ProgressBar::new((self.episodes * methods.len()) as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{msg:>6} [{bar:30}] {pos}/{len} episodes {elapsed_precise} eta {eta}",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        let evaluation = eval::evaluate_methods(map, &ecfg, self.baseline, methods, &|name| {
            bar.set_message(name.to_string());
            bar.inc(1)
        })?;
        bar.finish_and_clear();
        for (name, stats) in &remote_stats {
            let n = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
            tracing::info!(
                "remote {name}: {} inside, {} projected, {} by the safety layer, {} server fallbacks, {} no answer (expert executed)",
                n(&stats.policy),
                n(&stats.projected),
                n(&stats.shielded),
                n(&stats.server_expert),
                n(&stats.fallback)
            );
            if n(&stats.policy) + n(&stats.projected) + n(&stats.shielded) + n(&stats.server_expert)
                == 0
            {
                bail!(
                    "no server answered for model {name} (is `server serve` running and reachable at {:?}?)",
                    self.net.connect
                );
            }
        }
        println!(
            "Table I — {} episodes, seeds {}..{}, map {}, baseline {}, similarity to {}",
            self.episodes,
            self.seed,
            self.seed + self.episodes as u64 - 1,
            map.name,
            self.baseline,
            self.reference
        );
        print!("{}", evaluation.table());
        let d = ecfg.world.metric_definitions();
        println!(
            "Steps over episodes that reached the goal; {}; {}; {}; p: Welch's t-test.",
            d.proximity, d.stuck, d.contacts
        );
        match &ecfg.shield {
            Some(s) => println!("{}.", eval::shield_description(s)),
            None => println!("safety layer off (--no-shield)."),
        }
        for r in &evaluation.rows {
            if let Some(s) = &r.shield {
                println!(
                    "  {}: the safety layer changed {:.2}% of {} commands ({} shielded, {} braked), in {:.2}% of the steps",
                    r.method, s.changed_pct, s.commands, s.shielded, s.brakes, s.steps_pct
                );
            }
        }
        Ok(evaluation)
    }
}

/// Prints (and with `json`, writes) the transfer table of a suite's output
/// directory; writes transfer.md and transfer.json beside its evaluations.
fn print_transfer(dir: &std::path::Path, focus: Option<&str>, json: Option<PathBuf>) -> Result<()> {
    use sim_worker::suite::SuiteRecord;
    let record = SuiteRecord::read(dir).context("reading the suite's record")?;
    let dirs: Vec<PathBuf> = record
        .conditions
        .iter()
        .map(|c| dir.join(&c.name))
        .collect();
    let evaluations = sim_worker::seeds::read_evaluations(&dirs)
        .context("reading the conditions' evaluations")?;
    let table = sim_worker::transfer::transfer_table(&record, &evaluations, focus)?;
    let text = sim_worker::transfer::format_transfer(&table);
    println!("\nTransfer table ({}):{text}", dir.display());
    artifacts::write_atomic(&dir.join("transfer.md"), text.as_bytes())?;
    artifacts::write_json_atomic(&dir.join("transfer.json"), &table)?;
    if let Some(p) = json {
        artifacts::write_json_atomic(&p, &table)?;
    }
    Ok(())
}

#[derive(Subcommand)]
enum Cmd {
    /// Run paired seeded episodes for each planner and print the paper's Table I.
    Eval {
        /// Planners to evaluate, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "dwa,teb")]
        planner: Vec<PlannerKind>,
        /// Learned policies to evaluate on the same episodes, as NAME=PATH to an
        /// ONNX model from `server train` (repeatable; needs ORT_DYLIB_PATH).
        #[arg(long = "policy", value_parser = parse_policy)]
        policies: Vec<(String, PathBuf)>,
        /// Models served by a Tether server to evaluate through the network (the
        /// production path: every command certified by the server), repeatable.
        #[arg(long = "remote")]
        remotes: Vec<String>,
        #[command(flatten)]
        net: node::ZenohArgs,
        /// How long to wait for each remote action before executing the expert's.
        #[arg(long, default_value_t = 200)]
        deadline_ms: u64,
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Method the deltas and p-values are computed against (default: the first planner).
        #[arg(long)]
        baseline: Option<PlannerKind>,
        /// Planner whose commands the similarity RMSE is measured against (default: the baseline).
        #[arg(long)]
        reference: Option<PlannerKind>,
        /// Run a named scenario instead of random episodes.
        #[arg(long)]
        scenario: Option<String>,
        #[command(flatten)]
        world: WorldArgs,
        /// Directory for episodes.{jsonl,csv} and signals.{jsonl,csv}.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "jsonl")]
        format: Format,
        /// Write the summary (per method: steps, proximity, stuck, aborted, rmse with CIs) as JSON.
        #[arg(long)]
        summary_json: Option<PathBuf>,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// The safety layer between every method and the robot's base.
        #[command(flatten)]
        shield: certificate::ShieldArgs,
        /// Evaluate under every condition of this suite file (e.g.
        /// conditions/transfer.toml): one evaluation per condition under
        /// --out, then the transfer table.
        #[arg(long, requires = "out", conflicts_with_all = ["summary_json", "scenario"])]
        suite: Option<PathBuf>,
        /// With --suite: only these conditions (and the reference), comma-separated.
        #[arg(long, value_delimiter = ',', requires = "suite")]
        condition: Vec<String>,
        /// With --suite: the method whose degradation the table tests against
        /// every other's (a method name without its _seedK).
        #[arg(long, requires = "suite")]
        focus: Option<String>,
    },
    /// The transfer table of a suite's evaluations (`eval --suite ... --out
    /// DIR`): every method per condition, its change from the reference
    /// condition, and whether --focus degrades less than each other method.
    Transfer {
        /// The suite's output directory (with suite.json).
        dir: PathBuf,
        /// The method tested against every other (without its _seedK).
        #[arg(long)]
        focus: Option<String>,
        /// Write the table as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Measure control steps per second on one core and TEB's time per call.
    Bench {
        #[arg(long, default_value_t = 4000)]
        steps: usize,
        /// TEB calls to time (at 20 Hz, 3000 calls are 150 s of driving).
        #[arg(long, default_value_t = 3000)]
        teb_calls: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[command(flatten)]
        world: WorldArgs,
        /// Write the figures as JSON (includes control_steps_per_s).
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Run one episode and draw it (map, paths, robot and pedestrian tracks) as PNG.
    Render {
        #[arg(long, default_value = "dwa")]
        planner: PlannerKind,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        scenario: Option<String>,
        #[command(flatten)]
        world: WorldArgs,
        /// Drive with a trained actor (ONNX, run through ort, the planner as its
        /// expert) instead of the planner alone.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Metres per pixel.
        #[arg(long, default_value_t = 0.05)]
        px: f64,
        /// The whole episode in one PNG.
        #[arg(long)]
        out: Option<PathBuf>,
        /// The episode as a top-down video (.webm VP9 or .mp4 H.264, via ffmpeg).
        #[arg(long)]
        video: Option<PathBuf>,
        /// Video frames per second of simulated time (positions interpolated).
        #[arg(long, default_value_t = 10)]
        fps: u32,
        /// Metres per pixel of the video (it shows the episode's surroundings only).
        #[arg(long, default_value_t = 0.025)]
        video_px: f64,
    },
    /// Load a map, validate it and print what it holds.
    CheckMap { map: PathBuf },
    /// Write a map as ROS map_server files: DIR/NAME.yaml and DIR/NAME.pgm.
    ExportMap {
        map: PathBuf,
        /// The directory the two files go to (created if needed).
        #[arg(long)]
        out: PathBuf,
        /// Metres per pixel.
        #[arg(long, default_value_t = 0.05)]
        resolution: f64,
    },
    /// Table I over training seeds: methods evaluated as NAME_seedK on the
    /// baseline's paired episodes (`eval --out DIR`, one or more evaluations),
    /// pooled per method (docs/RESULTS.md).
    Seeds {
        /// Evaluation directories (written by `eval --out`), repeatable.
        #[arg(long = "eval", required = true)]
        evals: Vec<PathBuf>,
        /// The method the deltas and p-values are computed against.
        #[arg(long, default_value = "dwa")]
        baseline: String,
        /// Print the paper's Table I rows for this planner beside.
        #[arg(long)]
        paper: Option<PlannerKind>,
        /// Write the rows as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Two evaluations of the same methods on the same episodes, episode by
    /// episode (the safety layer on against off, say): steps, proximity and
    /// contacts with paired t-tests, reached and aborted, per method.
    Paired {
        /// The first evaluation directory (`eval --out`), the reference.
        #[arg(long)]
        a: PathBuf,
        /// The second: every figure is a's, then b's.
        #[arg(long)]
        b: PathBuf,
        /// Write the rows as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Be a worker of a server-hosted training run (`server serve --train RUN`):
    /// run episodes with the newest actor (the noisy expert before the first),
    /// send the transitions, wait when the learner says it is busy.
    Train {
        #[arg(long)]
        run: String,
        /// This worker's name (liveliness token tether/alive/worker/NAME).
        #[arg(long)]
        worker: String,
        #[arg(long, value_enum, default_value = "dwa")]
        expert: PlannerKind,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Exploration noise around the actor, and around the expert before the
        /// first actor (std as a fraction of the half action span; DESIGN: 0.1).
        #[arg(long, default_value_t = 0.1)]
        exploration_noise: f64,
        #[arg(long, default_value_t = 0.1)]
        warmup_noise: f64,
        /// Stop after this many environment steps (default: until the run finishes).
        #[arg(long)]
        max_steps: Option<u64>,
        #[command(flatten)]
        net: node::ZenohArgs,
        #[command(flatten)]
        world: WorldArgs,
        /// Write what the worker did as JSON.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Append a JSON line per batch the server acknowledged (survives a kill).
        #[arg(long)]
        ack_log: Option<PathBuf>,
    },
    /// Be a simulated robot: publish scan, odometry, waypoint and the expert's
    /// command under tether/robot/ROBOT/, execute the cmd_vel that comes back
    /// (zero when none comes within the period).
    Body {
        #[arg(long, default_value = "sim1")]
        robot: String,
        #[arg(long, value_enum, default_value = "dwa")]
        expert: PlannerKind,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 1)]
        episodes: u64,
        /// Stop after this many control steps.
        #[arg(long)]
        max_steps: Option<u64>,
        /// Wall-clock control period (the simulated step stays the world's 0.5 s).
        #[arg(long, default_value_t = 500)]
        period_ms: u64,
        #[command(flatten)]
        net: node::ZenohArgs,
        #[command(flatten)]
        world: WorldArgs,
        /// Write the executed commands and totals as JSON.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Play a ROS 2 robot under Nav2: scan, odom, plan and cmd_vel_nav
        /// out, cmd_vel in, on rmw_zenoh's keys (ros2_wire/ROS2.md).
        #[arg(long)]
        ros2: bool,
        #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0)]
        ros_domain: u32,
        #[arg(long, default_value = "/")]
        ros_namespace: String,
        /// Velocity commands as geometry_msgs/TwistStamped.
        #[arg(long)]
        stamped: bool,
    },
}

fn write_json<T: serde::Serialize>(path: &Option<PathBuf>, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    match path {
        Some(p) => std::fs::write(p, text).with_context(|| format!("writing {}", p.display())),
        None => {
            println!("{text}");
            Ok(())
        }
    }
}

fn main() {
    node::set_zenoh_runtime();
    node::init_logging();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Train {
            run,
            worker,
            expert,
            seed,
            batch,
            exploration_noise,
            warmup_noise,
            max_steps,
            net,
            world,
            report,
            ack_log,
        } => {
            let (map, cfg) = world.load()?;
            let mut c = sim_worker::remote::TrainWorkerConfig::new(
                &run,
                &worker,
                net.endpoints(node::Side::Connect),
            );
            c.collector = CollectorConfig {
                exploration_noise,
                warmup_noise,
                end_step: max_steps,
                ..CollectorConfig::new(seed)
            };
            c.expert = expert;
            c.batch = batch;
            c.world = cfg;
            c.ack_log = ack_log;
            let w = sim_worker::remote::TrainWorker::new(c, map)?;
            let signals = node::shutdown::stop_on_signals()?;
            let r = w.run(&|| signals.stopped())?;
            tracing::info!(
                "worker {worker}: {} steps, {} episodes, {} transitions acknowledged, {} deferred, actor v{}",
                r.env_steps,
                r.episodes,
                r.transitions_acked,
                r.deferred,
                r.last_actor_version
            );
            write_json(&report, &r)
        }
        Cmd::Body {
            robot,
            expert,
            seed,
            episodes,
            max_steps,
            period_ms,
            net,
            world,
            report,
            ros2,
            ros_domain,
            ros_namespace,
            stamped,
        } => {
            let (map, cfg) = world.load()?;
            let ros = if ros2 {
                Some(sim_worker::remote::RosBody {
                    interface: ros2_wire::nav2::Interface::new(
                        ros_domain,
                        &ros_namespace,
                        &ros2_wire::nav2::Topics::default(),
                        stamped,
                    )?,
                    node: "tether_sim_body".into(),
                })
            } else {
                None
            };
            let b = sim_worker::remote::Body::new(
                sim_worker::remote::BodyConfig {
                    robot,
                    endpoints: net.endpoints(node::Side::Connect),
                    expert,
                    world: cfg,
                    seed,
                    episodes,
                    period: std::time::Duration::from_millis(period_ms),
                    max_steps,
                    ros,
                },
                map,
            )?;
            let signals = node::shutdown::stop_on_signals()?;
            let r = b.run(&|| signals.stopped())?;
            tracing::info!(
                "{} steps, {} episodes ({} reached); commands: {} policy, {} projected, {} fallback, {} stop, {} over ROS, {} none",
                r.steps,
                r.episodes,
                r.reached,
                r.policy,
                r.projected,
                r.fallback,
                r.stop,
                r.ros,
                r.none
            );
            write_json(&report, &r)
        }
        Cmd::Eval {
            planner,
            policies,
            remotes,
            net,
            deadline_ms,
            episodes,
            seed,
            baseline,
            reference,
            scenario,
            world,
            out,
            format,
            summary_json,
            threads,
            shield,
            suite,
            condition,
            focus,
        } => {
            if planner.is_empty() {
                bail!("--planner needs at least one planner");
            }
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            if let Some(t) = threads {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build_global()
                    .ok();
            }
            let baseline = baseline.unwrap_or(planner[0]);
            let run = EvalRun {
                planner,
                policies,
                remotes,
                net,
                deadline_ms,
                episodes,
                seed,
                baseline,
                reference: reference.unwrap_or(baseline),
                shield: shield.config(),
                keep_signals: out.is_some(),
            };
            let Some(suite_path) = suite else {
                let (map, cfg) = world.load()?;
                let evaluation = run.run(&map, cfg, scenario)?;
                if let Some(dir) = out {
                    std::fs::create_dir_all(&dir)
                        .with_context(|| format!("creating {}", dir.display()))?;
                    if format == Format::Csv {
                        eval::write_csv(&dir.join("episodes.csv"), &evaluation.episodes())?;
                        eval::write_csv(&dir.join("signals.csv"), &evaluation.signals())?;
                        eval::write_csv(&dir.join("contacts.csv"), &evaluation.contacts())?;
                    } else {
                        evaluation.write_dir(&dir)?;
                    }
                    tracing::info!(
                        "wrote {} episodes and {} step signals to {}",
                        evaluation.episodes().len(),
                        evaluation.signals().len(),
                        dir.display()
                    );
                }
                if let Some(p) = summary_json {
                    std::fs::write(&p, serde_json::to_string_pretty(&evaluation.summary())?)
                        .with_context(|| format!("writing {}", p.display()))?;
                }
                return Ok(());
            };
            let out = out.context("--suite needs --out")?;
            if format == Format::Csv {
                bail!("--suite writes evaluation directories (JSON lines): drop --format csv");
            }
            let mut suite = Suite::load(&suite_path, &world.table()?, world.load_map()?)?;
            suite.select(&condition)?;
            if let Some(f) = &focus {
                // Checked before anything runs: a typo would cost the suite.
                let mut names: Vec<String> = run.planner.iter().map(|k| k.name().into()).collect();
                names.extend(run.policies.iter().map(|(n, _)| n.clone()));
                names.extend(run.remotes.iter().cloned());
                let methods: Vec<String> = names
                    .iter()
                    .map(|n| sim_worker::seeds::method_and_seed(n, None).0)
                    .collect();
                if !methods.contains(f) {
                    bail!(
                        "--focus {f:?} is not a method of this evaluation; it has: {}",
                        methods.join(", ")
                    );
                }
            }
            for c in &suite.conditions {
                println!(
                    "\n== condition {}: {} (map {})",
                    c.info.name, c.info.description, c.info.map
                );
                let evaluation = run.run(&c.map, c.world.clone(), None)?;
                let dir = out.join(&c.info.name);
                evaluation.write_dir(&dir)?;
                tracing::info!("wrote {}", dir.display());
            }
            let earlier = sim_worker::suite::SuiteRecord::read(&out).ok();
            suite.record_adding_to(earlier.as_ref()).write(&out)?;
            print_transfer(&out, focus.as_deref(), None)
        }
        Cmd::Transfer { dir, focus, json } => print_transfer(&dir, focus.as_deref(), json),
        Cmd::Bench {
            steps,
            teb_calls,
            seed,
            world,
            json,
        } => {
            let (map, cfg) = world.load()?;
            let r = sim_worker::bench::run(map, cfg, steps, teb_calls, seed)?;
            println!(
                "control steps/s (1 core, {} pedestrians, {} beams, DWA once per step): {:.0}",
                r.pedestrians, r.beams, r.control_steps_per_s
            );
            println!(
                "  world step (physics, pedestrians, LiDAR, global planner): {:.1} µs",
                r.world_step_us
            );
            println!("  DWA call: {:.1} µs", r.dwa_us);
            println!(
                "control steps/s with DWA driving at {} Hz within each step ({} steps): {:.0}",
                r.controller_frequency, r.controller_rate_steps, r.controller_rate_steps_per_s
            );
            println!(
                "  per episode ({} episodes): sampling start/goal {:.2} ms, reset {:.2} ms",
                r.episodes, r.episode_sample_ms, r.episode_reset_ms
            );
            for t in &r.teb {
                println!(
                    "TEB call (driving at {} Hz, homotopy classes {}, max_number_classes {}, \
                     {:.2} bands per call) over {} calls: mean {:.2} ms, p50 {:.2} ms, \
                     p99 {:.2} ms, max {:.2} ms",
                    r.controller_frequency,
                    if t.homotopy { "on" } else { "off" },
                    t.max_number_classes,
                    t.mean_classes,
                    t.calls,
                    t.mean_ms,
                    t.p50_ms,
                    t.p99_ms,
                    t.max_ms
                );
                for b in &t.by_bands {
                    println!(
                        "    calls optimising {} band(s): {} calls, mean {:.2} ms",
                        b.bands, b.calls, b.mean_ms
                    );
                }
                println!("    commands sha256: {}", t.commands_sha256);
            }
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&r)?)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
        Cmd::Render {
            planner,
            seed,
            scenario,
            world,
            policy,
            px,
            out,
            video,
            fps,
            video_px,
        } => {
            anyhow::ensure!(
                out.is_some() || video.is_some(),
                "give --out PNG and/or --video FILE.webm|mp4"
            );
            let (map, cfg) = world.load()?;
            let spec = match &scenario {
                Some(name) => sim_worker::EpisodeSpec::scenario(&map, name, seed)?,
                None => {
                    sim_worker::EpisodeSpec::random(&map, seed, cfg.crowd.count, cfg.robot.radius)?
                }
            };
            let params = cfg.planners.clone();
            let step_s = cfg.episode.control_period;
            let layout = cfg.observation_layout();
            let mut w = sim_worker::World::new(map.clone(), cfg)?;
            let mut reference = planner.build_with(&params);
            let loaded = match &policy {
                Some(path) => Some(OnnxPolicy::load(&path.display().to_string(), path, layout)?),
                None => None,
            };
            let mut ctrl: Box<dyn eval::Controller> = match &loaded {
                Some(p) => Box::new(PolicyController::new(p, &params, planner)?),
                None => Box::new(PlannerController::with_params(planner, &params)),
            };
            let mut trace = sim_worker::render::Trace::default();
            let m = eval::run_episode(
                &mut w,
                &spec,
                0,
                ctrl.as_mut(),
                reference.as_mut(),
                planner,
                &mut eval::EpisodeLog::default(),
                Some(&mut trace),
            )?;
            let mut wrote = Vec::new();
            if let Some(out) = &out {
                sim_worker::render::render_trace(&map, &trace, px).write_png(out)?;
                wrote.push(out.display().to_string());
            }
            if let Some(v) = &video {
                let frames =
                    sim_worker::render::write_video(&map, &trace, video_px, step_s, fps, v)?;
                wrote.push(format!("{} ({frames} frames)", v.display()));
            }
            println!(
                "{} seed {}: {:?} after {} steps, proximity {:.1}%, {} collisions, {} replans -> {}",
                spec.name,
                seed,
                m.outcome,
                m.steps,
                m.proximity_pct,
                m.collisions,
                m.replans,
                wrote.join(", ")
            );
            Ok(())
        }
        Cmd::Paired { a, b, json } => {
            let eps = sim_worker::seeds::read_evaluations(&[a.clone(), b.clone()])
                .context("reading the evaluations")?;
            let rows = sim_worker::paired::compare(&eps[0].episodes, &eps[1].episodes)?;
            println!("{} -> {}", a.display(), b.display());
            print!("{}", sim_worker::paired::format_paired(&rows));
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&rows)?)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
        Cmd::Seeds {
            evals,
            baseline,
            paper,
            json,
        } => {
            use sim_worker::seeds;
            let all = seeds::read_evaluations(&evals).context("reading the evaluations")?;
            let rows = seeds::seed_table(&all, &baseline)?;
            print!(
                "{}",
                seeds::format_seed_table(&rows, paper.map(seeds::paper_rows))
            );
            if let Some(p) = json {
                artifacts::write_json_atomic(&p, &rows)?;
            }
            Ok(())
        }
        Cmd::ExportMap {
            map,
            out,
            resolution,
        } => {
            let m = Map::load(&map)?;
            let image = format!("{}.pgm", m.name);
            let files = m.to_ros(&image, resolution)?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let yaml = out.join(format!("{}.yaml", m.name));
            artifacts::write_atomic(&out.join(&image), &files.pgm)?;
            artifacts::write_atomic(&yaml, files.yaml.as_bytes())?;
            println!(
                "wrote {} and {}",
                yaml.display(),
                out.join(&image).display()
            );
            Ok(())
        }
        Cmd::CheckMap { map } => {
            let m = Map::load(&map)?;
            println!(
                "map {}: {:.1} x {:.1} m, {} static shapes, {} rooms, {} pedestrian goals, scenarios: [{}]",
                m.name,
                m.max.x - m.min.x,
                m.max.y - m.min.y,
                m.scene.shapes.len(),
                m.rooms.len(),
                m.pedestrian_goals.len(),
                m.scenarios
                    .iter()
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Ok(())
        }
    }
}

/// A `--policy` that is not NAME=PATH.
#[derive(Debug, thiserror::Error)]
#[error("expected NAME=PATH, got {0:?}")]
struct NotNamePath(String);

fn parse_policy(s: &str) -> std::result::Result<(String, PathBuf), NotNamePath> {
    match s.split_once('=') {
        Some((name, path)) if !name.is_empty() && !path.is_empty() => {
            Ok((name.to_string(), PathBuf::from(path)))
        }
        _ => Err(NotNamePath(s.to_string())),
    }
}
