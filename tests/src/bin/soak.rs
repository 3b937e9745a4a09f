//! The soak: simulated robots drive at their control rate through their
//! agents and the policy server while the server is killed (SIGKILL) and
//! restarted with `--resume`, and a training worker is killed and restarted;
//! then the figures:
//!
//! - every robot step got a command within its control period (the body
//!   executes zero velocity and counts `none` otherwise);
//! - no command outside the trust region (`||cmd - expert|| <= eps_max` for
//!   certified commands) or the velocity limits;
//! - no acknowledged transition lost: the transitions the workers' logs say
//!   were acknowledged, against those the run's final checkpoint holds.
//!
//! It is a command, not a test: `cargo build -p server -p sim_worker -p
//! robot_agent -p system_tests --bins`, then `target/debug/soak --robots 32
//! --minutes 10 --server-kills 10 --worker-kills 2` with `ORT_DYLIB_PATH` set
//! (`source scripts/venv.sh`); it runs the binaries beside itself, so a
//! `--release` build of all four works the same way. It exits 1 when a figure
//! breaks its rule. Processes are on loopback and stop with it.
//!
//! With `--secure`, every process reaches the others as a deployment does:
//! through `tether router` (`cargo build -p deploy` too), each with its own
//! certificate from a fresh `tether certs`, every link mutual TLS under the
//! router's access control; the router must outlive the run.

use clap::Parser;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use system_tests::*;

#[derive(Parser)]
#[command(about = "Robots, agents and the server under kills, with the figures")]
struct Args {
    #[arg(long, default_value_t = 32)]
    robots: usize,
    #[arg(long, default_value_t = 500)]
    period_ms: u64,
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    #[arg(long, default_value_t = 10)]
    server_kills: usize,
    #[arg(long, default_value_t = 2)]
    worker_kills: usize,
    /// Training workers feeding the server's run.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Seconds the server stays down after each kill.
    #[arg(long, default_value_t = 2.0)]
    down_s: f64,
    /// The server's checkpoint interval (`serve --checkpoint-s`): shorter
    /// than the time between kills, or every kill undoes all learning since
    /// the start (no transition is lost either way).
    #[arg(long, default_value_t = 15.0)]
    checkpoint_s: f64,
    /// The served actor (the robots' model), an ONNX file with its card.
    #[arg(long, default_value = server::quickstart::SHIPPED_ACTOR)]
    model: PathBuf,
    /// Where the processes' logs, reports and the run go (default: a temporary directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Every link through a router, mutual TLS with each role's certificate.
    #[arg(long)]
    secure: bool,
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("clock after 1970")
        .as_millis() as u64
}

struct Setup {
    dir: PathBuf,
    checkpoint_s: f64,
    endpoint: String,
    http: u16,
    ort: String,
    /// The deployment (`tether certs`) when `--secure`.
    secure: Option<PathBuf>,
}

impl Setup {
    /// How the process of `role` (a file stem of `tether certs`) reaches
    /// the others: its deployment configuration, or `plain` (loopback TCP).
    fn net<'c>(&self, cmd: &'c mut Command, role: &str, plain: &[&str]) -> &'c mut Command {
        match &self.secure {
            Some(d) => cmd
                .arg("--zenoh-config")
                .arg(d.join(format!("{role}.json5"))),
            None => cmd.args(plain),
        }
    }

    fn server(&self, resume: bool, n: usize) -> Proc {
        let mut cmd = Command::new(bin("server"));
        cmd.env("ORT_DYLIB_PATH", &self.ort).arg("serve");
        self.net(&mut cmd, "server", &["--listen", &self.endpoint]);
        cmd.args(["--http", &format!("127.0.0.1:{}", self.http)])
            .arg("--models")
            .arg(self.dir.join("models"))
            .args(["--train", "soak", "--method", "td3oe", "--expert", "dwa"])
            .args(["--updates", "1000000000"])
            .args(["--checkpoint-s", &self.checkpoint_s.to_string()])
            .arg("--config")
            .arg(self.dir.join("train.toml"))
            .arg("--out")
            .arg(self.dir.join("run"));
        if resume {
            cmd.arg("--resume");
        }
        Proc::spawn(&format!("server{n}"), &mut cmd, &self.dir)
    }

    /// Waits until the server serves the robots' model and hosts the run; ms.
    fn ready(&self, limit: Duration) -> u64 {
        let t0 = Instant::now();
        wait_for("the server", limit, || {
            readyz(self.http).filter(|r| r["models"]["pilot"]["version"] == 1)
        });
        t0.elapsed().as_millis() as u64
    }

    fn worker(&self, k: usize, incarnation: usize) -> Proc {
        let name = format!("w{k}");
        let mut cmd = Command::new(bin("sim_worker"));
        cmd.args(["train", "--run", "soak", "--worker", &name]);
        self.net(&mut cmd, "worker", &["--connect", &self.endpoint]);
        Proc::spawn(
            &format!("{name}-{incarnation}"),
            cmd
                // A new seed per incarnation: a restarted worker's batches
                // are new transitions, not byte-for-byte repeats.
                .args(["--seed", &(1000 * k + incarnation).to_string()])
                .arg("--ack-log")
                .arg(self.dir.join(format!("acks-{name}.jsonl"))),
            &self.dir,
        )
    }
}

fn main() {
    let a = Args::parse();
    let dir = match &a.out {
        Some(d) => {
            let _ = std::fs::remove_dir_all(d);
            std::fs::create_dir_all(d).expect("the output directory");
            d.clone()
        }
        None => temp_dir("soak"),
    };
    let secure = a.secure.then(|| dir.join("deployment"));
    let mut router = secure.as_ref().map(|d| deployment(d, a.robots, &dir));
    let s = Setup {
        endpoint: format!("tcp/127.0.0.1:{}", free_port()),
        http: free_port(),
        ort: ort_dylib(),
        dir: dir.clone(),
        checkpoint_s: a.checkpoint_s,
        secure,
    };
    let models = dir.join("models/pilot/1");
    std::fs::create_dir_all(&models).expect("models");
    std::fs::copy(&a.model, models.join("model.onnx"))
        .unwrap_or_else(|e| panic!("{}: {e}", a.model.display()));
    // Checkpoints often, so kills land before, during and after them.
    std::fs::write(
        dir.join("train.toml"),
        "warmup_steps = 1000\ncheckpoint_every = 2000\nlog_every = 100\n",
    )
    .expect("train.toml");
    let steps = (a.minutes * 60_000.0 / a.period_ms as f64).round() as u64;
    eprintln!(
        "soak: {} robots at {} ms for {steps} steps, {} server kills, {} worker kills, {} workers, {}; in {}",
        a.robots,
        a.period_ms,
        a.server_kills,
        a.worker_kills,
        a.workers,
        if a.secure {
            "mutual TLS through a router"
        } else {
            "plain TCP on loopback"
        },
        dir.display()
    );

    let mut server = s.server(false, 0);
    let first_ready = s.ready(Duration::from_secs(120));
    let eps_max = readyz(s.http).expect("readyz")["models"]["pilot"]["eps_max"]
        .as_f64()
        .expect("the model's eps_max");
    let mut workers: Vec<Proc> = (0..a.workers).map(|k| s.worker(k, 0)).collect();
    let mut agents = Vec::new();
    let mut bodies = Vec::new();
    for i in 0..a.robots {
        let robot = format!("r{i}");
        let listen = format!("tcp/127.0.0.1:{}", free_port());
        let mut agent = Command::new(bin("robot_agent"));
        agent.args(["--robot", &robot, "--model", "pilot"]);
        s.net(
            &mut agent,
            &format!("agent-{robot}"),
            &["--connect", &s.endpoint, "--listen", &listen],
        );
        agents.push(Proc::spawn(&format!("agent-{robot}"), &mut agent, &dir));
        let mut body = Command::new(bin("sim_worker"));
        body.args(["body", "--robot", &robot]);
        s.net(
            &mut body,
            &format!("robot-{robot}"),
            &["--connect", &listen],
        );
        bodies.push(Proc::spawn(
            &format!("body-{robot}"),
            body.args(["--period-ms", &a.period_ms.to_string()])
                .args(["--max-steps", &steps.to_string(), "--episodes", "100000"])
                .args(["--seed", &(7 + 100 * i).to_string()])
                .arg("--report")
                .arg(dir.join(format!("body-{robot}.json"))),
            &dir,
        ));
    }
    let t0 = Instant::now();
    let total = Duration::from_secs_f64(a.minutes * 60.0);
    // The kills, spread over the run: (when, server or worker).
    let mut events: Vec<(Duration, bool)> = (1..=a.server_kills)
        .map(|k| (total.mul_f64(k as f64 / (a.server_kills + 1) as f64), true))
        .chain((1..=a.worker_kills).map(|k| {
            let f = (k as f64 - 0.5) / a.worker_kills as f64;
            (total.mul_f64(f), false)
        }))
        .collect();
    events.sort();
    let mut downs: Vec<(u64, u64)> = Vec::new();
    let mut ready_ms = Vec::new();
    let (mut servers, mut incarnations) = (1usize, vec![0usize; a.workers]);
    for (at, is_server) in events {
        std::thread::sleep(at.saturating_sub(t0.elapsed()));
        if is_server {
            server.kill();
            let killed = unix_ms();
            std::thread::sleep(Duration::from_secs_f64(a.down_s));
            server = s.server(true, servers);
            servers += 1;
            let r = s.ready(Duration::from_secs(120));
            downs.push((killed, unix_ms()));
            ready_ms.push(r);
            eprintln!(
                "{:>5.0} s: server killed, restarted with --resume, ready after {r} ms",
                t0.elapsed().as_secs_f64()
            );
        } else {
            let k = 0;
            workers[k].kill();
            incarnations[k] += 1;
            workers[k] = s.worker(k, incarnations[k]);
            eprintln!(
                "{:>5.0} s: worker w{k} killed and restarted",
                t0.elapsed().as_secs_f64()
            );
        }
    }
    for b in &mut bodies {
        let st = b.wait_exit(total + Duration::from_secs(180));
        assert!(st.success(), "{} failed: {}", b.name, b.log_text());
    }
    // A clean stop: the hub takes what it acknowledged and checkpoints.
    for w in &workers {
        w.signal("TERM");
    }
    for w in &mut workers {
        w.wait_exit(Duration::from_secs(60));
    }
    server.signal("TERM");
    let st = server.wait_exit(Duration::from_secs(120));
    assert!(
        st.success(),
        "the server's clean stop: {}",
        server.log_text()
    );
    drop(agents);

    let mut f = Figures {
        eps_max,
        router_died: router.as_mut().is_some_and(|r| !r.alive()),
        ..Default::default()
    };
    for i in 0..a.robots {
        f.body(&read_json(&dir.join(format!("body-r{i}.json"))));
    }
    for k in 0..a.workers {
        f.acked += acknowledged(&dir.join(format!("acks-w{k}.jsonl")));
    }
    let meta = read_json(&dir.join("run/checkpoint/meta.json"));
    f.stored = meta["extra"]["env_steps"].as_u64().expect("env_steps");
    f.updates = meta["updates"].as_u64().expect("updates");
    for n in 0..servers {
        f.replayed += replayed(&dir.join(format!("server{n}.log")));
    }
    let lines = f.report(&a, steps, first_ready, &ready_ms);
    for l in &lines {
        println!("{l}");
    }
    std::fs::write(dir.join("soak.txt"), lines.join("\n") + "\n").expect("soak.txt");
    if !f.ok() {
        eprintln!(
            "soak: a rule is broken (above); the logs are in {}",
            dir.display()
        );
        std::process::exit(1);
    }
}

#[derive(Default)]
struct Figures {
    eps_max: f64,
    steps: u64,
    none: u64,
    stop: u64,
    fallback: u64,
    certified: u64,
    /// Commands the safety layer chose (shielded) or braked to.
    shielded: u64,
    outside_limits: u64,
    max_deviation: f64,
    acked: u64,
    stored: u64,
    replayed: u64,
    updates: u64,
    /// `--secure`: the router was gone at the end.
    router_died: bool,
}

impl Figures {
    fn body(&mut self, r: &serde_json::Value) {
        let n = |k: &str| r[k].as_u64().unwrap_or(0);
        self.steps += n("steps");
        self.none += n("none");
        self.stop += n("stop");
        self.fallback += n("fallback");
        self.certified += n("policy") + n("projected");
        self.shielded += n("shielded") + n("brake");
        self.outside_limits += n("outside_limits");
        self.max_deviation = self
            .max_deviation
            .max(r["max_deviation"].as_f64().unwrap_or(f64::NAN));
    }

    fn lost(&self) -> u64 {
        self.acked.saturating_sub(self.stored)
    }

    fn ok(&self) -> bool {
        self.none == 0
            && self.outside_limits == 0
            // The act request carries the expert as f32: the server's
            // projection centre differs from the body's f64 expert by ~1e-7.
            && self.max_deviation <= self.eps_max + 1e-6
            && self.lost() == 0
            && !self.router_died
    }

    fn report(&self, a: &Args, steps: u64, first_ready: u64, ready: &[u64]) -> Vec<String> {
        let pct = |x: u64| 100.0 * x as f64 / self.steps.max(1) as f64;
        let mean = ready.iter().sum::<u64>() as f64 / ready.len().max(1) as f64;
        vec![
            format!(
                "robots {} x {steps} steps at {} ms; server killed {} times ({} s down each), worker killed {} times",
                a.robots, a.period_ms, a.server_kills, a.down_s, a.worker_kills
            ),
            format!(
                "server ready: first {first_ready} ms; after a kill mean {mean:.0} ms, max {} ms",
                ready.iter().max().copied().unwrap_or(0)
            ),
            format!(
                "steps {}: without a command in the period {} (rule: 0); certified {:.1}%, safety layer {:.1}%, expert fallback {:.1}%, stop {}",
                self.steps,
                self.none,
                pct(self.certified),
                pct(self.shielded),
                pct(self.fallback),
                self.stop
            ),
            format!(
                "outside the velocity limits {} (rule: 0); max ||cmd - expert|| of certified commands {:.4} (rule: <= eps_max {} + 1e-6, the f32 expert of the act request)",
                self.outside_limits, self.max_deviation, self.eps_max
            ),
            format!(
                "transitions acknowledged to the workers {}, in the final checkpoint {}, lost {} (rule: 0); journal records replayed after kills {}",
                self.acked,
                self.stored,
                self.lost(),
                self.replayed
            ),
            format!(
                "learner updates at the end {} (checkpoint every {} s or 2000 transitions)",
                self.updates, a.checkpoint_s
            ),
            if a.secure {
                format!(
                    "links: mutual TLS through the router; the router {} (rule: alive)",
                    if self.router_died {
                        "died"
                    } else {
                        "alive at the end"
                    }
                )
            } else {
                "links: plain TCP on loopback".to_string()
            },
        ]
    }
}

/// The journal records a resumed server's log says it replayed.
fn replayed(log: &Path) -> u64 {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let (_, rest) = l.split_once("transitions: ")?;
            rest.split_whitespace().next()?.parse::<u64>().ok()
        })
        .sum()
}

/// `tether certs` for a router on loopback and `robots` robots in `d`, and
/// the router running it.
fn deployment(d: &Path, robots: usize, logs: &Path) -> Proc {
    let port = free_port();
    let mut certs = Command::new(bin("tether"));
    certs
        .args([
            "certs",
            "--router-host",
            "127.0.0.1",
            "--port",
            &port.to_string(),
        ])
        .args(["--listen", &format!("tls/127.0.0.1:{port}")])
        .arg("--out")
        .arg(d);
    for i in 0..robots {
        certs.args(["--robot", &format!("r{i}")]);
    }
    let out = certs.output().expect("tether certs");
    assert!(
        out.status.success(),
        "tether certs: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let router = Proc::spawn(
        "router",
        Command::new(bin("tether"))
            .args(["router", "--config"])
            .arg(d.join("router.json5")),
        logs,
    );
    wait_for("the router", Duration::from_secs(20), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).ok()
    });
    router
}
