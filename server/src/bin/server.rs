//! `server`: the zenoh policy server (with an optional distributed training run),
//! local training, the web portal, and the benchmarks.

use anyhow::{Context, Result};
use artifacts::ModelRepository;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use learner::{Method, TrainConfig, TrainRequest, train};
use planners::PlannerKind;
use sim_worker::map::Map;
use std::path::PathBuf;
use std::time::Instant;

// candle allocates a fresh buffer for every op's output: glibc's malloc returns
// the larger ones to the kernel and faults them in again on every update, and
// so does mimalloc unless told to keep them (`server::allocator`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "server",
    version,
    about = "Tether's server: certified policy serving, training, benchmarks"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

/// Where the portal keeps its data, and how it serves.
#[derive(clap::Args, Clone)]
struct PortalDbArgs {
    /// Serve HTTPS with this PEM certificate chain (with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Serve plain HTTP on an address other than loopback (refused otherwise).
    #[arg(long)]
    insecure_http: bool,
    /// Minutes without a request after which an admin session is over.
    #[arg(long, default_value_t = 30)]
    session_idle_minutes: u64,
    /// A rating posted before its video could have played to its end since
    /// the page was served: refuse (409) or flag (stored; the CSV's `early`).
    #[arg(long, default_value = "refuse")]
    early_ratings: web::EarlyRatings,
    /// sqlite://PATH (created on first start) or postgres://USER@HOST/DB.
    #[arg(
        long,
        env = "DATABASE_URL",
        default_value = "sqlite://portal/portal.db"
    )]
    database: String,
    /// Directory of the video files (content-addressed).
    #[arg(long, default_value = "portal/media")]
    media: PathBuf,
    /// Run directories the dashboard indexes (training and evaluation runs).
    #[arg(long, default_value = "runs")]
    runs: PathBuf,
    /// The model repository whose published versions the dashboard lists.
    #[arg(long = "models-dir", default_value = "models")]
    models_dir: PathBuf,
}

impl PortalDbArgs {
    fn options(&self, listen: std::net::SocketAddr) -> server::portal::PortalOptions {
        let mut o =
            server::portal::PortalOptions::new(listen, self.database.clone(), self.media.clone());
        o.runs = Some(self.runs.clone());
        o.models = Some(self.models_dir.clone());
        o.admin_password = std::env::var("TETHER_ADMIN_PASSWORD").ok();
        o.tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(server::portal::PortalTls {
                cert: cert.clone(),
                key: key.clone(),
            }),
            _ => None,
        };
        o.insecure_http = self.insecure_http;
        o.web.session_idle = std::time::Duration::from_secs(self.session_idle_minutes * 60);
        o.web.early_ratings = self.early_ratings;
        o
    }
}

// Parsed once per process: the size of the largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Serve the models of a repository (DIR/NAME/VERSION/model.onnx) over zenoh:
    /// `tether/policy/{NAME}/act`, every reply inside the certified trust region.
    Serve {
        #[command(flatten)]
        zenoh: node::ZenohArgs,
        #[arg(long, default_value = "models")]
        models: PathBuf,
        /// Largest batch of concurrent act queries run as one ONNX call.
        #[arg(long, default_value_t = 32)]
        max_batch: usize,
        /// Under load, how long a batch waits for more queries (microseconds).
        /// A query that finds its model idle is answered at once whatever this
        /// is; one that finds it busy queues, and the batch it joins waits up
        /// to this long to fill. 0 (greedy): run at once with whatever is
        /// queued (docs/BENCHMARKS.md has both).
        #[arg(long, default_value_t = 0)]
        max_delay_us: u64,
        /// Project onto this radius instead of each model card's eps_max. Only a
        /// tighter radius is accepted: a model whose card certifies less is not
        /// served (the default: the card's own radius).
        #[arg(long)]
        eps_max: Option<f64>,
        #[command(flatten)]
        shield: certificate::ShieldArgs,
        /// Act queries waiting per model at most; more are answered 503
        /// (overloaded) and counted.
        #[arg(long, default_value_t = 256)]
        act_queue: usize,
        /// An act query that waited longer than this (ms) when its batch runs
        /// is answered 503 (stale) and counted: its robot has fallen back.
        #[arg(long, default_value_t = 250)]
        act_max_age_ms: u64,
        /// Stop after this many seconds (tests, benchmarks); default: run until killed.
        #[arg(long)]
        duration_s: Option<f64>,
        /// HTTP address of /healthz, /readyz and /metrics ("off" for none).
        #[arg(long, default_value = "127.0.0.1:8080")]
        http: String,
        /// Host a training run of this name: sim workers (`sim_worker train --run
        /// NAME`) send it transitions, it trains and publishes actor versions.
        #[arg(long)]
        train: Option<String>,
        #[arg(long, value_enum, default_value = "td3oe")]
        method: Method,
        #[arg(long, value_enum, default_value = "dwa")]
        expert: PlannerKind,
        /// Learner updates of the training run (it stops the server when done).
        #[arg(long, default_value_t = 100_000)]
        updates: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Training run directory (default runs/NAME).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Training configuration (TOML, as for `train`).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        warmup: Option<u64>,
        /// Updates between published actor versions.
        #[arg(long, default_value_t = 250)]
        publish_every: u64,
        /// Transition batches queued for the learner before workers are told to wait.
        #[arg(long, default_value_t = 8)]
        queue_batches: usize,
        /// Continue the training run in --out from its last checkpoint and
        /// transition journal (its updates, replay buffer and actor versions go
        /// on from there).
        #[arg(long, requires = "train")]
        resume: bool,
        /// Checkpoint the training run at least this often (seconds), besides
        /// every `checkpoint_every` transitions: what a killed server relearns.
        #[arg(long, default_value_t = 300.0)]
        checkpoint_s: f64,
        /// Also serve the web portal (studies and the operator dashboard, whose
        /// live view then shows this server) at this address, e.g. 127.0.0.1:8090.
        #[arg(long)]
        portal: Option<std::net::SocketAddr>,
        #[command(flatten)]
        portal_db: PortalDbArgs,
    },
    /// Train a policy in the simulator (collector and learner on separate threads).
    Train {
        #[arg(long, value_enum, default_value = "td3oe")]
        method: Method,
        /// The online expert (and, for Residual, the base policy; APPLR needs dwa).
        #[arg(long, value_enum, default_value = "dwa")]
        expert: PlannerKind,
        /// Environment steps (one learner update per step after the warm-up).
        #[arg(long, default_value_t = 100_000)]
        steps: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Run directory (config.toml, metrics.jsonl, episodes.jsonl, checkpoint/, model.onnx).
        #[arg(long)]
        out: PathBuf,
        /// Training configuration (TOML: warmup_steps, ..., [td3], [residual], [net], [world]).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override the warm-up length (DESIGN default 5000).
        #[arg(long)]
        warmup: Option<u64>,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
    },
    /// End-to-end training throughput: a short TD3+OE run (simulator and learner
    /// threads) into a temporary directory; prints steps/s and updates/s.
    BenchTrain {
        #[arg(long, value_enum, default_value = "dwa")]
        expert: PlannerKind,
        #[arg(long, default_value_t = 3000)]
        steps: u64,
        #[arg(long, default_value_t = 1000)]
        warmup: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Training configuration (TOML, as `train --config`; default: the paper preset).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Figures 4–8 of evaluations (`sim_worker eval --out RUNS/NAME`) as SVG
    /// files, drawn as the dashboard's compare page draws them (Fig. 8, the
    /// contacts, is Tether's own).
    Figures {
        /// The directory holding the evaluations.
        #[arg(long, default_value = "runs")]
        runs: PathBuf,
        /// The rows, EVAL/METHOD, comma-separated, in the figures' order.
        #[arg(long, value_delimiter = ',', required = true)]
        rows: Vec<String>,
        /// The baseline row (EVAL/METHOD), one of --rows.
        #[arg(long)]
        baseline: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// A transfer suite's degradation figures (`eval --suite ... --out
    /// RUNS/SUITE`), one SVG per metric, as the dashboard draws them.
    TransferFigures {
        /// The directory holding the suite's directory.
        #[arg(long, default_value = "runs")]
        runs: PathBuf,
        /// The suite (its directory's name under --runs).
        #[arg(long)]
        suite: String,
        /// The method the page tests against the others (the figures are the
        /// same either way).
        #[arg(long)]
        focus: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
    /// The web portal: the user study (videos, consent, the six-item Likert
    /// questionnaire, MOS with 95% CIs, CSV export) behind an admin login.
    Portal {
        /// HTTP address (8090: `serve --http` uses 8080).
        #[arg(long, default_value = "127.0.0.1:8090")]
        listen: std::net::SocketAddr,
        /// SQLite durability: full (survives power loss) or normal (survives a killed process).
        #[arg(long, default_value = "full")]
        sqlite_sync: String,
        #[arg(long, default_value_t = 200)]
        max_upload_mib: usize,
        /// Do not mark the session cookie Secure (only for plain-HTTP clients
        /// that refuse Secure cookies on loopback; browsers do not need this).
        #[arg(long)]
        insecure_cookies: bool,
        /// Video files (MP4/WebM) to add to the library at start.
        #[arg(long, num_args = 1..)]
        import: Vec<PathBuf>,
        #[command(flatten)]
        portal_db: PortalDbArgs,
    },
    /// The whole system from one command: train TD3+OE against DWA for a short
    /// budget, evaluate both on the same seeded episodes, render the study's
    /// videos, create a demo study, then serve the zenoh server (with a demo
    /// robot) and the portal with its dashboard until Ctrl-C.
    Quickstart(server::quickstart::QuickstartOptions),
    /// Rating submissions through the portal on loopback: N participants at
    /// once, each posting its videos' six-item forms; then every rating is read
    /// back (lost / wrong / extra must be 0).
    BenchSubmissions {
        #[arg(long, default_value_t = 200)]
        participants: usize,
        #[arg(long, default_value_t = 30)]
        videos: usize,
        /// sqlite://PATH or postgres://... (default: a fresh SQLite file).
        #[arg(long)]
        database: Option<String>,
        #[arg(long, default_value = "full")]
        sqlite_sync: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Open loop: forms per second on a fixed schedule (default: closed
        /// loop, every participant as fast as answered).
        #[arg(long)]
        rate: Option<f64>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Act round trips from client processes to `serve` on loopback, beside
    /// a bare zenoh get of the same sizes and the Python reference, with the
    /// serving process's CPU per act.
    BenchAct(server::bench::act::ActBenchConfig),
    /// One client of `bench-act` (started by it): queries one after another.
    #[command(hide = true)]
    BenchActClient(server::bench::act::ClientConfig),
    /// Act round trips through `tether router` over plain TCP, the TLS link
    /// and (in a build with QUIC) the QUIC link, with the server's and the
    /// router's CPU per act and the time to an answer after a server kill.
    BenchLinks(server::bench::links::LinkBenchConfig),
    /// The bare zenoh queryable of `bench-act` (started by it).
    #[command(hide = true)]
    BenchActEcho {
        #[command(flatten)]
        zenoh: node::ZenohArgs,
        #[arg(long)]
        key: String,
        #[arg(long)]
        reply_bytes: usize,
    },
    /// Time the trust-region projection (inside / closed form / clarabel).
    BenchProjection {
        #[arg(long, default_value_t = 200_000)]
        calls: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Situations from DWA's episodes for the shielded projection beside
        /// today's (0: skip it).
        #[arg(long, default_value_t = 20_000)]
        situations: usize,
        /// Std of the policy actions around the expert's, per axis.
        #[arg(long, default_value_t = 0.3)]
        spread: f64,
        /// A late base: the periods of commands it still holds when each
        /// command is checked (DWA's last ones; 0: a prompt base).
        #[arg(long, default_value_t = 0)]
        pending: usize,
        /// Write the figures as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Time TD3+OE updates (default networks) on a replay buffer of random transitions.
    BenchUpdate {
        #[arg(long, default_value_t = 256)]
        batch: usize,
        #[arg(long, default_value_t = 40)]
        iters: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Training configuration (TOML, as `train --config`): its preset,
        /// networks and TD3+OE settings (default: the paper preset).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override the network sizes.
        #[arg(long)]
        sectors: Option<usize>,
        #[arg(long, value_delimiter = ',')]
        hidden: Option<Vec<usize>>,
        #[arg(long)]
        gru_hidden: Option<usize>,
    },
}

fn main() {
    server::allocator::keep_freed_memory();
    // candle's CPU kernels use RAYON_NUM_THREADS threads. One: the learner's
    // parallelism is coarse instead (the critic step on two batch halves in two
    // threads, beside the light simulator thread), which beats candle's per-op
    // threading on tensors this small (set before any thread starts).
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    node::set_zenoh_runtime();
    node::init_logging();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn load_config(path: Option<&std::path::Path>) -> Result<TrainConfig> {
    Ok(match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => TrainConfig::default(),
    })
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Quickstart(mut opts) => {
            opts.admin_password = std::env::var("TETHER_ADMIN_PASSWORD").ok();
            server::quickstart::run(opts)?;
            Ok(())
        }
        Cmd::Portal {
            listen,
            sqlite_sync,
            max_upload_mib,
            insecure_cookies,
            import,
            portal_db,
        } => {
            let mut o = portal_db.options(listen);
            o.sqlite_sync = server::portal::parse_sqlite_sync(&sqlite_sync)?;
            o.web.max_upload_bytes = max_upload_mib * 1024 * 1024;
            o.web.secure_cookies = !insecure_cookies;
            o.import = import;
            server::portal::run(o)
        }
        Cmd::BenchSubmissions {
            participants,
            videos,
            database,
            sqlite_sync,
            seed,
            rate,
            json,
        } => {
            let r = server::portal_load::run_load(&server::portal_load::LoadOptions {
                participants,
                videos,
                resubmit_first: false,
                database,
                sqlite_sync: server::portal::parse_sqlite_sync(&sqlite_sync)?,
                seed,
                rate,
            })?;
            println!(
                "{}, {} ({} sync): {} participants x {} videos = {} submissions ({} ratings) in {:.2} s",
                r.mode,
                r.backend,
                sqlite_sync,
                r.participants,
                r.videos_per_participant,
                r.submissions,
                r.ratings_sent,
                r.wall_s
            );
            println!(
                "  {:.0} submissions/s ({:.0} ratings/s); latency p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
                r.submissions_per_s, r.ratings_per_s, r.p50_ms, r.p99_ms, r.max_ms
            );
            println!(
                "  read back: lost {}, wrong {}, extra {}",
                r.lost, r.wrong, r.extra
            );
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&r)?)?;
            }
            anyhow::ensure!(
                r.lost == 0 && r.wrong == 0 && r.extra == 0,
                "ratings were lost or altered"
            );
            Ok(())
        }
        Cmd::Serve {
            zenoh,
            models,
            max_batch,
            max_delay_us,
            act_queue,
            act_max_age_ms,
            eps_max,
            shield,
            duration_s,
            http,
            train,
            method,
            expert,
            updates,
            seed,
            out,
            config,
            warmup,
            publish_every,
            queue_batches,
            resume,
            checkpoint_s,
            portal,
            portal_db,
        } => {
            let http = match http.as_str() {
                "off" => None,
                a => Some(
                    a.parse()
                        .with_context(|| format!("--http {a}: expected IP:PORT or off"))?,
                ),
            };
            let training = match train {
                Some(run) => {
                    let mut cfg = load_config(config.as_deref())?;
                    if let Some(w) = warmup {
                        cfg.warmup_steps = w;
                    }
                    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&run));
                    let mut h = server::hub::HubConfig::new(&run, method, expert, out);
                    h.updates = updates;
                    h.seed = seed;
                    h.publish_every = publish_every;
                    h.queue_batches = queue_batches;
                    h.resume = resume;
                    h.checkpoint_interval = std::time::Duration::try_from_secs_f64(checkpoint_s)
                        .with_context(|| format!("--checkpoint-s {checkpoint_s}"))?;
                    h.train = cfg;
                    Some(h)
                }
                None => None,
            };
            let cfg = server::serve::ServeConfig {
                endpoints: zenoh.endpoints(node::Side::Listen),
                models: ModelRepository::new(models),
                max_batch,
                max_delay: std::time::Duration::from_micros(max_delay_us),
                eps_max,
                shield: shield.config(),
                http,
                queue: act_queue,
                max_age: std::time::Duration::from_millis(act_max_age_ms),
                training,
                ..Default::default()
            };
            cfg.validate()?;
            let state = std::sync::Arc::new(server::state::ServerState::default());
            if let Some(addr) = portal {
                let (opts, st) = (portal_db.options(addr), state.clone());
                // The portal stops with the process.
                std::thread::spawn(move || {
                    if let Err(e) =
                        server::portal::run_with(opts, Some(st), server::portal::shutdown_signal())
                    {
                        tracing::error!("{e:#}");
                    }
                });
            }
            let t0 = Instant::now();
            // SIGINT/SIGTERM: stop serving, save a training run, exit (the
            // portal thread ends with the process).
            let signals = node::shutdown::stop_on_signals()?;
            Ok(server::serve::serve_with_state(cfg, state, &|| {
                signals.stopped() || duration_s.is_some_and(|d| t0.elapsed().as_secs_f64() >= d)
            })?)
        }
        Cmd::Train {
            method,
            expert,
            steps,
            seed,
            out,
            config,
            warmup,
            resume,
        } => {
            let mut cfg = load_config(config.as_deref())?;
            if let Some(w) = warmup {
                cfg.warmup_steps = w;
            }
            let bar = ProgressBar::new(steps);
            bar.set_style(
                ProgressStyle::with_template(
                    "{prefix} [{bar:25}] {pos}/{len} steps {elapsed_precise} eta {eta} {msg}",
                )
                .unwrap()
                .progress_chars("=> "),
            );
            bar.set_prefix(format!("{}/{}", method.name(), expert.name()));
            let summary = train(
                TrainRequest {
                    method,
                    expert,
                    steps,
                    seed,
                    out,
                    resume,
                    cfg,
                    map: std::sync::Arc::new(Map::hospital()),
                },
                &mut |pos, msg| {
                    bar.set_position(pos);
                    if !msg.is_empty() {
                        bar.set_message(msg.to_string());
                    }
                },
            )?;
            bar.finish_and_clear();
            println!(
                "{} with {}: {} steps, {} updates, {} episodes in {:.1} s ({:.1} steps/s, {:.1} updates/s); model {}",
                summary.method.name(),
                summary.expert,
                summary.env_steps,
                summary.updates,
                summary.episodes,
                summary.wall_s,
                summary.steps_per_s,
                summary.updates_per_s,
                summary.model.display()
            );
            Ok(())
        }
        Cmd::Figures {
            runs,
            rows,
            baseline,
            out,
        } => {
            for p in server::dashboard::write_figures(&runs, &rows, &baseline, &out)? {
                println!("wrote {}", p.display());
            }
            Ok(())
        }
        Cmd::TransferFigures {
            runs,
            suite,
            focus,
            out,
        } => {
            for p in
                server::dashboard::write_transfer_figures(&runs, &suite, focus.as_deref(), &out)?
            {
                println!("wrote {}", p.display());
            }
            Ok(())
        }
        Cmd::BenchTrain {
            expert,
            steps,
            warmup,
            seed,
            config,
        } => {
            anyhow::ensure!(steps > warmup, "--steps must exceed --warmup");
            let out =
                std::env::temp_dir().join(format!("tether-bench-train-{}", std::process::id()));
            let cfg = TrainConfig {
                warmup_steps: warmup,
                checkpoint_every: 0,
                ..load_config(config.as_deref())?
            };
            let preset = cfg.preset.name();
            let t0 = std::time::Instant::now();
            let mut warm_done: Option<f64> = None;
            let s = train(
                TrainRequest {
                    method: Method::Td3oe,
                    expert,
                    steps,
                    seed,
                    out: out.clone(),
                    resume: false,
                    cfg,
                    map: std::sync::Arc::new(Map::hospital()),
                },
                &mut |pos, _| {
                    if pos == warmup && warm_done.is_none() {
                        warm_done = Some(t0.elapsed().as_secs_f64());
                    }
                },
            )?;
            let _ = std::fs::remove_dir_all(&out);
            // The pedestrian routes are computed before the first step.
            let warm = warm_done.unwrap_or(0.0) - s.routes_s;
            let learn = s.wall_s - s.routes_s - warm;
            println!(
                "TD3+OE training with {expert}, {preset} preset, learner: critic step on two batch halves in two threads, candle kernels on {} thread(s) each: pedestrian routes in {:.1} s; warm-up {warmup} steps in {warm:.1} s ({:.0} steps/s, simulator + expert alone); then {} steps with {} updates in {learn:.1} s: {:.1} steps/s = {:.1} updates/s ({:.1} ms per step); 1e5 steps at this rate: {:.0} min",
                std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
                s.routes_s,
                warmup as f64 / warm.max(1e-9),
                steps - warmup,
                s.updates,
                (steps - warmup) as f64 / learn,
                s.updates as f64 / learn,
                1e3 * learn / (steps - warmup) as f64,
                1e5 * learn / (steps - warmup) as f64 / 60.0,
            );
            Ok(())
        }
        Cmd::BenchAct(cfg) => {
            use server::bench::act;
            if cfg.python.is_none() {
                println!("no TETHER_PYTHON: the Python reference is skipped");
            }
            let b = act::bench_act(&cfg)?;
            println!(
                "query {} B (with only the newest scan {} B), reply {} B, batcher delay {} us; every party its own process on loopback",
                b.query_bytes, b.newest_scan_query_bytes, b.reply_bytes, b.max_delay_us
            );
            println!(
                "every party's ZENOH_RUNTIME: {}",
                std::env::var("ZENOH_RUNTIME").unwrap_or_default()
            );
            println!(
                "{:<11} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9} {:>13} {:>12} {:>6} {:>6}",
                "server",
                "clients",
                "n",
                "p50 us",
                "p90 us",
                "p99 us",
                "per s",
                "server CPU us",
                "per core s",
                "batch",
                "steal%"
            );
            for p in &b.phases {
                let l = &p.latency;
                println!(
                    "{:<11} {:>7} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.0} {:>13.1} {:>12.0} {:>6} {:>6}",
                    p.name,
                    p.clients,
                    l.n,
                    l.p50_us,
                    l.p90_us,
                    l.p99_us,
                    l.per_s,
                    p.server_cpu_us,
                    p.per_core_s,
                    p.mean_batch.map(|m| format!("{m:.1}")).unwrap_or_default(),
                    p.steal_pct.map(|s| format!("{s:.0}")).unwrap_or_default(),
                );
                if p.errors > 0 {
                    println!("  {} errors", p.errors);
                }
            }
            println!("act p50 over the bare get's: {:.2}x", b.p50_ratio);
            if let Some(r) = b.per_core_vs_python {
                println!("queries per server core, Tether over Python: {r:.1}x");
            }
            println!("{}", serde_json::to_string(&b)?);
            Ok(())
        }
        Cmd::BenchActClient(c) => server::bench::act::client(&c),
        Cmd::BenchActEcho {
            zenoh,
            key,
            reply_bytes,
        } => server::bench::act::echo(&zenoh.endpoints(node::Side::Listen), &key, reply_bytes),
        Cmd::BenchLinks(cfg) => {
            let b = server::bench::links::bench_links(&cfg)?;
            println!(
                "act query {} B, reply {} B; every party its own process on loopback, through `tether router`",
                b.query_bytes, b.reply_bytes
            );
            println!(
                "{:<5} {:<9} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9} {:>13} {:>13} {:>6}",
                "link",
                "server",
                "clients",
                "n",
                "p50 us",
                "p90 us",
                "p99 us",
                "per s",
                "server CPU us",
                "router CPU us",
                "steal%"
            );
            for r in &b.rows {
                let link = serde_json::to_value(r.link)?;
                let link = link.as_str().unwrap_or_default();
                for p in &r.phases {
                    let l = &p.latency;
                    println!(
                        "{:<5} {:<9} {:>7} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.0} {:>13.1} {:>13} {:>6}",
                        link,
                        p.name,
                        p.clients,
                        l.n,
                        l.p50_us,
                        l.p90_us,
                        l.p99_us,
                        l.per_s,
                        p.server_cpu_us,
                        p.relay_cpu_us
                            .map(|c| format!("{c:.1}"))
                            .unwrap_or_default(),
                        p.steal_pct.map(|s| format!("{s:.0}")).unwrap_or_default(),
                    );
                    if p.errors > 0 {
                        println!("  {} errors", p.errors);
                    }
                }
                let k = &r.kill_to_answer_ms;
                if !k.is_empty() {
                    let mean = k.iter().sum::<f64>() / k.len() as f64;
                    let max = k.iter().copied().fold(f64::NAN, f64::max);
                    println!(
                        "{link:<5} server SIGKILL to its first answer, restarted at once ({} kills): mean {mean:.0} ms, max {max:.0} ms",
                        k.len()
                    );
                }
            }
            println!("{}", serde_json::to_string(&b)?);
            Ok(())
        }
        Cmd::BenchProjection {
            calls,
            seed,
            situations,
            spread,
            pending,
            json,
        } => {
            let b = server::bench::bench_projection(calls, seed);
            println!(
                "TrustRegion::project: inside {:.0} ns ({} calls), ball {:.0} ns ({}), ball and box {:.0} ns ({}); clarabel on the ball-and-box problems {:.0} ns",
                b.inside_ns,
                b.calls[0],
                b.ball_ns,
                b.calls[1],
                b.ball_and_box_ns,
                b.calls[2],
                b.clarabel_ns
            );
            let shield = (situations > 0)
                .then(|| server::bench::bench_shield(situations, spread, pending, seed))
                .transpose()?;
            if let Some(s) = &shield {
                let line = |name: &str, t: &server::bench::CallTimes| {
                    println!(
                        "  {name:<34} {:>7} calls  mean {:>8.0} ns  p50 {:>8.0} ns  p99 {:>8.0} ns  max {:>9.0} ns",
                        t.n, t.mean_ns, t.p50_ns, t.p99_ns, t.max_ns
                    )
                };
                println!(
                    "certify on {} situations of DWA's episodes ({} beams), policy = a_e + N(0, {spread}²), {} pending command(s):",
                    s.situations, s.beams, s.pending
                );
                line("trust region alone (today)", &s.projection);
                line("with the safety layer", &s.shielded);
                line("  of which the projection was safe", &s.shielded_safe);
                line("  of which the layer searched", &s.shielded_search);
                println!("  statuses: {:?}", s.statuses);
                println!("  answers sha256: {}", s.answers_sha256);
            }
            if let Some(p) = json {
                std::fs::write(
                    &p,
                    serde_json::to_string_pretty(&serde_json::json!({
                        "projection": b,
                        "shield": shield,
                    }))?,
                )
                .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
        Cmd::BenchUpdate {
            batch,
            iters,
            seed,
            config,
            sectors,
            hidden,
            gru_hidden,
        } => {
            let cfg = load_config(config.as_deref())?;
            let mut net = cfg.net_for(Method::Td3oe, PlannerKind::Dwa);
            if let Some(s) = sectors {
                net.sectors = s;
            }
            if let Some(h) = hidden {
                anyhow::ensure!(h.len() == 2, "--hidden takes two sizes, e.g. 256,256");
                net.hidden = [h[0], h[1]];
            }
            if let Some(g) = gru_hidden {
                net.gru_hidden = g;
            }
            let b = learner::bench::bench_update(
                &cfg.td3_for(Method::Td3oe),
                &net,
                batch,
                iters,
                seed,
            )?;
            println!(
                "TD3+OE update ({} preset), batch {batch}, {:?} encoders ({} sectors, GRU {}, heads {:?}), critic step on two batch halves in two threads, candle kernels on {} thread(s) each: mean {:.2} ms, p50 {:.2} ms, max {:.2} ms over {iters} updates; critic step only {:.2} ms, with the delayed actor step {:.2} ms",
                cfg.preset.name(),
                net.encoders,
                net.sectors,
                net.gru_hidden,
                net.hidden,
                std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into()),
                b.mean_ms,
                b.p50_ms,
                b.max_ms,
                b.critic_only_ms,
                b.with_actor_ms,
            );
            Ok(())
        }
    }
}
