//! `server bench-act`: the act path timed from other processes, as robots
//! see it, with the server's own CPU per act beside the latencies.
//!
//! Every party is its own process on loopback, started from this binary:
//! - the server: `server serve` on a model repository holding one actor;
//! - the floor: `server bench-act-echo`, a bare zenoh queryable answering a
//!   query of an act's size with a reply of an act reply's size;
//! - the reference: `act_peer.py` (beside this file), the act path written
//!   plainly in Python (eclipse-zenoh + onnxruntime + the projection), serving
//!   the same model;
//! - the robots: `server bench-act-client` processes, each one zenoh session
//!   sending its queries one after another.
//!
//! A phase starts its clients, waits until each has had answers (warm), reads
//! the serving process's CPU clock (the sum of its threads' run time from
//! `/proc/PID/task/*/schedstat`), releases the clients at once and reads the
//! clock again when the last is done. CPU per act is that difference over the
//! acts answered: it includes zenoh's own work in the serving process, which
//! the echo's figure shows alone.
//!
//! The floor runs twice, at 1 client and at the largest client count: with an
//! act query's size, and with the size of a query carrying only the newest
//! scan (what a robot would send if the server kept its scan history): the
//! difference bounds what moving the history server-side can save in zenoh.
//! Each phase also reports the machine's steal time (`/proc/stat`): on a
//! shared VM, CPU the hypervisor gave to other guests shows up as run time.

use super::{Latency, latency};
use anyhow::{Context, Result, anyhow, bail};
use artifacts::ModelRepository;
use learner::agent::{Td3Oe, Td3OeConfig};
use learner::nets::NetConfig;
use protocol::{ActRequest, ActStatus, Message, keys};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

/// The Python reference server, written next to the benchmark.
pub const PYTHON_PEER: &str = include_str!("act_peer.py");

/// The log filter of the benchmark's processes: errors only (zenoh warns at
/// every peer session that gossip is off, which is this benchmark's setup).
pub(super) const QUIET: &str = "error";

#[derive(Debug, Clone, clap::Args)]
pub struct ActBenchConfig {
    /// Queries per phase, split between its clients.
    #[arg(long, default_value_t = 4000)]
    pub queries: usize,
    /// The concurrent phases' client processes, e.g. 8,64.
    #[arg(long, value_delimiter = ',', default_value = "8,64")]
    pub clients: Vec<usize>,
    /// The server's queueing delay (as `serve --max-delay-us`).
    #[arg(long, default_value_t = 0)]
    pub max_delay_us: u64,
    /// The server's largest batch (as `serve --max-batch`).
    #[arg(long, default_value_t = 32)]
    pub max_batch: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The exported actor to serve (default: an untrained actor of the
    /// default networks).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A Python with eclipse-zenoh and onnxruntime for the reference
    /// server (scripts/venv.sh sets TETHER_PYTHON); without it, skipped.
    #[arg(long, env = "TETHER_PYTHON")]
    pub python: Option<PathBuf>,
}

/// One phase: who served, how many clients, and what it cost.
#[derive(Debug, Serialize)]
pub struct Phase {
    pub name: String,
    pub clients: usize,
    pub latency: Latency,
    pub errors: usize,
    /// CPU time of the serving process per answered query (µs).
    pub server_cpu_us: f64,
    /// CPU time of the process relaying the queries (a router), per answered
    /// query (µs); None without one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relay_cpu_us: Option<f64>,
    /// Queries answered per second of the serving process's CPU.
    pub per_core_s: f64,
    /// The mean batch the server ran (Tether only).
    pub mean_batch: Option<f64>,
    /// Share of the machine's CPU time stolen by the hypervisor over the
    /// phase (%; None where `/proc/stat` has no steal column).
    pub steal_pct: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct ActBench {
    pub query_bytes: usize,
    /// A query with only the newest of the observation's scans.
    pub newest_scan_query_bytes: usize,
    pub reply_bytes: usize,
    pub obs_dim: usize,
    pub max_delay_us: u64,
    pub phases: Vec<Phase>,
    /// Tether's sequential p50 over the bare get's.
    pub p50_ratio: f64,
    /// Tether's queries per server core-second over Python's, at the largest
    /// client count both ran (None without the reference).
    pub per_core_vs_python: Option<f64>,
}

/// What a client process prints when it is done (one JSON line).
#[derive(Debug, Serialize, Deserialize)]
pub struct ClientReport {
    pub latencies_us: Vec<f64>,
    pub errors: usize,
    pub projected: usize,
}

/// An act reply's encoded size (the echo answers with as many bytes).
pub fn reply_bytes() -> usize {
    Message::ActReply(protocol::ActReply {
        request_id: 1,
        status: ActStatus::Projected,
        reason: String::new(),
        model: "bench".into(),
        model_version: 1,
        certified: [0.5, 0.1],
        raw: [0.6, 0.2],
        deviation: 0.1,
        eps_max: 1.0,
    })
    .encode()
    .expect("a valid reply")
    .len()
}

/// A seeded act request of `dim` observation values.
pub fn act_request(rng: &mut ChaCha8Rng, id: u64, dim: usize) -> Vec<u8> {
    let observation: Vec<f32> = (0..dim).map(|_| rng.random_range(0.2..1.0)).collect();
    Message::ActRequest(ActRequest {
        request_id: id,
        robot: String::new(),
        observation,
        expert: [rng.random_range(0.0..1.0), rng.random_range(-1.0..1.0)],
        velocity: [0.3, 0.0],
    })
    .encode()
    .expect("valid request")
}

/// `server bench-act-echo`: answer every query on `key` with `reply_bytes` zeros.
pub fn echo(net: &node::Endpoints, key: &str, reply_bytes: usize) -> Result<()> {
    use zenoh::Wait;
    let session = node::open(net)?;
    let _q = session
        .declare_queryable(key)
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), vec![0u8; reply_bytes]).wait();
        })
        .wait()
        .map_err(|e| anyhow!("the echo queryable: {e}"))?;
    println!("ready");
    std::io::stdout().flush()?;
    // Until the benchmark closes our stdin.
    let _ = std::io::stdin().read_to_end(&mut Vec::new());
    Ok(())
}

/// What one client process sends.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientConfig {
    /// Where the server is (`--connect`, or a deployment's `--zenoh-config`).
    #[command(flatten)]
    pub zenoh: node::ZenohArgs,
    #[arg(long)]
    pub key: String,
    #[arg(long)]
    pub queries: usize,
    #[arg(long)]
    pub seed: u64,
    #[arg(long)]
    pub obs_dim: usize,
    /// Send this many zero bytes instead of act requests (the bare reference).
    #[arg(long)]
    pub bare_bytes: Option<usize>,
}

/// `server bench-act-client`: warm up, print "ready", wait for a line on
/// stdin, send the queries one after another, print a [`ClientReport`].
pub fn client(c: &ClientConfig) -> Result<()> {
    let net = c.zenoh.endpoints(node::Side::Connect);
    let session = node::open(&net)?;
    let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
    // Encoded once: each query sends a reference to its bytes, not a copy.
    let requests: Vec<zenoh::bytes::ZBytes> = match c.bare_bytes {
        Some(n) => vec![vec![0u8; n].into()],
        None => (0..64)
            .map(|i| act_request(&mut rng, i, c.obs_dim).into())
            .collect(),
    };
    let ask = |i: usize| {
        node::query(
            &session,
            &c.key,
            requests[i % requests.len()].clone(),
            Duration::from_secs(5),
        )
    };
    let t0 = Instant::now();
    while ask(0).is_err() {
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("{} did not answer on {net:?} within 60 s", c.key);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    for i in 0..20 {
        let _ = ask(i);
    }
    println!("ready");
    std::io::stdout().flush()?;
    let mut go = String::new();
    std::io::stdin().read_line(&mut go)?;
    let mut report = ClientReport {
        latencies_us: Vec::with_capacity(c.queries),
        errors: 0,
        projected: 0,
    };
    for i in 0..c.queries {
        let t = Instant::now();
        match ask(i) {
            Ok(b) => {
                report.latencies_us.push(t.elapsed().as_secs_f64() * 1e6);
                match Message::decode(&b) {
                    Ok(Message::ActReply(a)) => {
                        report.projected += (a.status == ActStatus::Projected) as usize
                    }
                    _ if c.bare_bytes.is_some() => {}
                    _ => report.errors += 1,
                }
            }
            Err(_) => report.errors += 1,
        }
    }
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// A process of the benchmark, killed when dropped.
pub(super) struct Party {
    child: Child,
    stdin: Option<ChildStdin>,
    /// None for a party whose output is not read (the server's).
    stdout: Option<BufReader<ChildStdout>>,
    what: String,
}

impl Party {
    pub(super) fn spawn(mut cmd: Command, what: &str) -> Result<Party> {
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {what}"))?;
        Ok(Party {
            stdin: child.stdin.take(),
            stdout: child.stdout.take().map(BufReader::new),
            child,
            what: what.to_string(),
        })
    }

    /// A party whose standard output is discarded.
    pub(super) fn spawn_quiet(mut cmd: Command, what: &str) -> Result<Party> {
        let child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {what}"))?;
        Ok(Party {
            stdin: None,
            stdout: None,
            child,
            what: what.to_string(),
        })
    }

    /// The next line it prints (an error if it exits first).
    fn line(&mut self) -> Result<String> {
        let mut s = String::new();
        let out = self.stdout.as_mut().expect("a party whose output is read");
        if out.read_line(&mut s)? == 0 {
            let status = self.child.wait()?;
            bail!("{} exited ({status}) before answering", self.what);
        }
        Ok(s.trim_end().to_string())
    }

    pub(super) fn expect_ready(&mut self) -> Result<()> {
        let l = self.line()?;
        if l != "ready" {
            bail!("{} printed {l:?}, not ready", self.what);
        }
        Ok(())
    }

    fn go(&mut self) -> Result<()> {
        let i = self.stdin.as_mut().expect("piped");
        writeln!(i)?;
        i.flush()?;
        Ok(())
    }

    pub(super) fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Party {
    fn drop(&mut self) {
        drop(self.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The machine's (stolen, total) CPU time in ticks: `/proc/stat`'s first line.
fn machine_steal() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let ticks: Vec<u64> = stat
        .lines()
        .next()?
        .strip_prefix("cpu ")?
        .split_whitespace()
        .map(|x| x.parse().ok())
        .collect::<Option<_>>()?;
    // user nice system idle iowait irq softirq steal [guest guest_nice]; the
    // guest columns are already counted in user and nice.
    Some((*ticks.get(7)?, ticks.iter().take(8).sum()))
}

/// The CPU time (ns) of every live thread of `pid`.
pub fn process_cpu_ns(pid: u32) -> Result<u64> {
    let mut total = 0u64;
    for t in std::fs::read_dir(format!("/proc/{pid}/task"))? {
        let path = t?.path().join("schedstat");
        // A thread that ended since the listing has no file left: skip it.
        if let Ok(s) = std::fs::read_to_string(&path) {
            total += s
                .split_whitespace()
                .next()
                .and_then(|x| x.parse::<u64>().ok())
                .with_context(|| format!("{}: {s:?}", path.display()))?;
        }
    }
    Ok(total)
}

/// The server's /metrics, read between phases.
pub(super) struct MetricsEndpoint {
    url: String,
    client: reqwest::Client,
    rt: tokio::runtime::Runtime,
}

impl MetricsEndpoint {
    pub(super) fn new(http: std::net::SocketAddr) -> Result<MetricsEndpoint> {
        Ok(MetricsEndpoint {
            url: format!("http://{http}/metrics"),
            client: reqwest::Client::builder()
                .timeout(Duration::from_secs(5))
                .build()?,
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?,
        })
    }

    /// The server's batches so far: (acts batched, batches).
    fn batches(&self) -> Result<(f64, f64)> {
        let body = self.rt.block_on(async {
            self.client
                .get(&self.url)
                .send()
                .await?
                .error_for_status()?
                .text()
                .await
        })?;
        let value = |name: &str| {
            body.lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse::<f64>().ok())
                .with_context(|| format!("/metrics has no {name}"))
        };
        Ok((
            value("tether_act_batch_size_sum")?,
            value("tether_act_batch_size_count")?,
        ))
    }
}

pub(super) fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .context("a free port")?
        .port())
}

pub(super) struct Target<'a> {
    pub name: &'a str,
    /// How a client reaches it: `--connect EP` or `--zenoh-config FILE`.
    pub net: Vec<String>,
    pub key: &'a str,
    pub pid: u32,
    /// A process whose CPU per query is reported beside the server's (a
    /// router the queries pass through).
    pub relay: Option<u32>,
    pub bare_bytes: Option<usize>,
    pub metrics: Option<&'a MetricsEndpoint>,
}

/// `--connect endpoint`, as a [`Target`]'s `net`.
fn connect(endpoint: &str) -> Vec<String> {
    vec!["--connect".into(), endpoint.into()]
}

pub(super) fn phase(
    exe: &Path,
    t: &Target,
    clients: usize,
    queries: usize,
    obs_dim: usize,
    seed: u64,
) -> Result<Phase> {
    let per_client = (queries / clients).max(1);
    let mut parties = Vec::with_capacity(clients);
    for c in 0..clients {
        let mut cmd = Command::new(exe);
        cmd.arg("bench-act-client")
            .args(&t.net)
            .args(["--key", t.key])
            .args(["--queries", &per_client.to_string()])
            .args(["--seed", &(seed + c as u64).to_string()])
            .args(["--obs-dim", &obs_dim.to_string()])
            .env("RUST_LOG", QUIET);
        if let Some(n) = t.bare_bytes {
            cmd.args(["--bare-bytes", &n.to_string()]);
        }
        parties.push(Party::spawn(cmd, &format!("client {c} of {}", t.name))?);
    }
    for p in &mut parties {
        p.expect_ready()?;
    }
    let b0 = t.metrics.map(MetricsEndpoint::batches).transpose()?;
    let steal0 = machine_steal();
    let cpu0 = process_cpu_ns(t.pid)?;
    let relay0 = t.relay.map(process_cpu_ns).transpose()?;
    let start = Instant::now();
    for p in &mut parties {
        p.go()?;
    }
    let mut reports = Vec::with_capacity(clients);
    for p in &mut parties {
        let l = p.line()?;
        reports.push(
            serde_json::from_str::<ClientReport>(&l)
                .with_context(|| format!("{}'s report {l:?}", p.what))?,
        );
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu = process_cpu_ns(t.pid)? - cpu0;
    let relay_cpu = match (t.relay, relay0) {
        (Some(pid), Some(c0)) => Some(process_cpu_ns(pid)? - c0),
        _ => None,
    };
    let steal_pct = match (steal0, machine_steal()) {
        (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => {
            Some(100.0 * (s1 - s0) as f64 / (t1 - t0) as f64)
        }
        _ => None,
    };
    let b1 = t.metrics.map(MetricsEndpoint::batches).transpose()?;
    let errors = reports.iter().map(|r| r.errors).sum();
    let all: Vec<f64> = reports.into_iter().flat_map(|r| r.latencies_us).collect();
    if all.is_empty() {
        bail!("{}: no query of {clients} clients was answered", t.name);
    }
    let answered = all.len() as f64;
    let server_cpu_us = cpu as f64 / 1e3 / answered;
    Ok(Phase {
        name: t.name.to_string(),
        clients,
        latency: latency(all, wall),
        errors,
        server_cpu_us,
        relay_cpu_us: relay_cpu.map(|c| c as f64 / 1e3 / answered),
        per_core_s: 1e6 / server_cpu_us,
        mean_batch: match (b0, b1) {
            (Some((s0, n0)), Some((s1, n1))) if n1 > n0 => Some((s1 - s0) / (n1 - n0)),
            _ => None,
        },
        steal_pct,
    })
}

/// The actor a benchmark serves (`model`, or an untrained actor of the
/// default networks), stored as model `bench` v1 in a repository at
/// `dir/models`: its file and its observation's length.
pub(super) fn store_model(model: Option<&Path>, seed: u64, dir: &Path) -> Result<(PathBuf, usize)> {
    let model_bytes = match model {
        Some(p) => std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
        None => Td3Oe::new(Td3OeConfig::default(), NetConfig::default(), seed)?
            .export_onnx("td3oe", "dwa", 0)?,
    };
    let repo = ModelRepository::new(dir.join("models"));
    let model_path = repo.store("bench", 1, &model_bytes, 0)?;
    let layout = sim_worker::world::WorldConfig::default().observation_layout();
    let obs_dim = sim_worker::policy::OnnxPolicy::load("bench", &model_path, layout)?.obs_dim;
    Ok((model_path, obs_dim))
}

/// Run every phase: bare get, Tether and the Python reference, sequential
/// and with each client count.
pub fn bench_act(cfg: &ActBenchConfig) -> Result<ActBench> {
    let exe = std::env::current_exe().context("this binary's path")?;
    let dir = std::env::temp_dir().join(format!("tether-bench-act-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let (model_path, obs_dim) = store_model(cfg.model.as_deref(), cfg.seed, &dir)?;
    let layout = sim_worker::world::WorldConfig::default().observation_layout();
    let reply_bytes = reply_bytes();
    let query_len = |dim| act_request(&mut ChaCha8Rng::seed_from_u64(0), 0, dim).len();
    let query_bytes = query_len(obs_dim);
    let newest_scan_query_bytes =
        query_len(obs_dim.saturating_sub((layout.history - 1) * layout.beams));
    let act_key = keys::act("bench");
    let echo_key = "tether/bench/echo";

    let server_ep = format!("tcp/127.0.0.1:{}", free_port()?);
    let http: std::net::SocketAddr = format!("127.0.0.1:{}", free_port()?).parse()?;
    let mut server_cmd = Command::new(&exe);
    server_cmd
        .args(["serve", "--listen", &server_ep, "--http", &http.to_string()])
        .arg("--models")
        .arg(dir.join("models"))
        .args(["--max-delay-us", &cfg.max_delay_us.to_string()])
        .args(["--max-batch", &cfg.max_batch.to_string()])
        .env("RUST_LOG", QUIET);
    let server = Party::spawn_quiet(server_cmd, "the server")?;

    let echo_ep = format!("tcp/127.0.0.1:{}", free_port()?);
    let mut echo_cmd = Command::new(&exe);
    echo_cmd
        .args(["bench-act-echo", "--listen", &echo_ep, "--key", echo_key])
        .args(["--reply-bytes", &reply_bytes.to_string()])
        .env("RUST_LOG", QUIET);
    let mut echo = Party::spawn(echo_cmd, "the echo")?;
    echo.expect_ready()?;

    let python_ep = format!("tcp/127.0.0.1:{}", free_port()?);
    let python = match &cfg.python {
        Some(py) => {
            let script = dir.join("act_peer.py");
            std::fs::write(&script, PYTHON_PEER)?;
            let mut cmd = Command::new(py);
            cmd.arg(&script)
                .args(["--listen", &python_ep, "--name", "bench", "--model"])
                .arg(&model_path);
            let mut p = Party::spawn(cmd, "the Python reference")?;
            p.expect_ready()?;
            Some(p)
        }
        None => None,
    };

    let metrics = MetricsEndpoint::new(http)?;
    let tether = Target {
        name: "tether",
        net: connect(&server_ep),
        key: &act_key,
        pid: server.pid(),
        relay: None,
        bare_bytes: None,
        metrics: Some(&metrics),
    };
    let bare = Target {
        name: "bare get",
        net: connect(&echo_ep),
        key: echo_key,
        pid: echo.pid(),
        relay: None,
        bare_bytes: Some(query_bytes),
        metrics: None,
    };
    let bare_newest_scan = Target {
        name: "bare 1 scan",
        net: bare.net.clone(),
        bare_bytes: Some(newest_scan_query_bytes),
        ..bare
    };
    let py = python.as_ref().map(|p| Target {
        name: "python",
        net: connect(&python_ep),
        key: &act_key,
        pid: p.pid(),
        relay: None,
        bare_bytes: None,
        metrics: None,
    });
    let mut phases = Vec::new();
    let run = |t: &Target, k: usize| phase(&exe, t, k, cfg.queries, obs_dim, cfg.seed);
    // Sequential: the floor, Tether, the reference, in turn.
    phases.push(run(&bare, 1)?);
    phases.push(run(&bare_newest_scan, 1)?);
    phases.push(run(&tether, 1)?);
    if let Some(p) = &py {
        phases.push(run(p, 1)?);
    }
    for &k in &cfg.clients {
        phases.push(run(&tether, k)?);
        if let Some(p) = &py {
            phases.push(run(p, k)?);
        }
    }
    // The floor at load, after the rest: its clients are the same processes.
    if let Some(&k) = cfg.clients.iter().max() {
        phases.push(run(&bare, k)?);
        phases.push(run(&bare_newest_scan, k)?);
    }
    drop(python);
    drop(echo);
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);

    let find = |name: &str, k: usize| phases.iter().find(|p| p.name == name && p.clients == k);
    let p50_ratio = find("tether", 1).expect("ran").latency.p50_us
        / find("bare get", 1).expect("ran").latency.p50_us;
    let per_core_vs_python = std::iter::once(1)
        .chain(cfg.clients.iter().copied())
        .filter_map(|k| Some((k, find("tether", k)?, find("python", k)?)))
        .max_by_key(|(k, _, _)| *k)
        .map(|(_, t, p)| t.per_core_s / p.per_core_s);
    Ok(ActBench {
        query_bytes,
        newest_scan_query_bytes,
        reply_bytes,
        obs_dim,
        max_delay_us: cfg.max_delay_us,
        phases,
        p50_ratio,
        per_core_vs_python,
    })
}
