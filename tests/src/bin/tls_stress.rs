//! A reproducer for zenoh's TLS link under load: one rustls connection read
//! and written from two tasks (eclipse-zenoh/zenoh#2557), which the upstream
//! report triggers with ~1 MB payloads both ways for minutes.
//!
//! For a bounded time, as separate processes on loopback: `tether router`
//! with a fresh deployment's mutual-TLS configuration and access control
//! (`tether certs`), a peer with the server's certificate that answers act
//! queries and transition batches and publishes an actor of `--actor-kb`
//! every 100 ms, `--workers` peers with the worker's certificate that each
//! send transition batches of `--batch-kb` back to back and act queries of
//! an act's size at 20 Hz and hear the actors, and `--hogs` busy loops for
//! CPU contention. Every process's end is reported (a JSON report on stdout
//! and in `--json`); the exit code is 1 when any died by a signal, hung past
//! the end, or moved nothing.
//!
//! ```text
//! cargo build --release -p deploy -p system_tests
//! target/release/tls_stress --seconds 300 --workers 2 --hogs 2
//! ```

use clap::Parser;
use protocol::keys;
use std::os::unix::process::ExitStatusExt;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The run the stress traffic uses.
const RUN: &str = "stress";
/// The model the act queries ask.
const MODEL: &str = "stress";
/// An act query's size on the wire (protocol v2, 720 beams × 4 scans).
const ACT_QUERY_BYTES: usize = 11_578;
/// An act reply's size.
const ACT_REPLY_BYTES: usize = 78;

#[derive(Parser, Debug)]
#[command(
    about = "Push large payloads both ways through mutual-TLS zenoh links under CPU contention; report any process's death by signal"
)]
struct Args {
    /// How long the traffic runs (s).
    #[arg(long, default_value_t = 300)]
    seconds: u64,
    /// Worker peers.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Busy-loop processes beside them.
    #[arg(long, default_value_t = 2)]
    hogs: usize,
    /// A transition batch's size (KB).
    #[arg(long, default_value_t = 1500)]
    batch_kb: usize,
    /// An actor publication's size (KB).
    #[arg(long, default_value_t = 1000)]
    actor_kb: usize,
    /// The router's TLS port on 127.0.0.1.
    #[arg(long, default_value_t = 17447)]
    port: u16,
    /// The link: `tls`, or `quic` in a build with QUIC (`--features
    /// node/quic`), with the same certificates and access control.
    #[arg(long, default_value = "tls", value_parser = ["tls", "quic"])]
    link: String,
    /// Write the report here too.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
    #[command(subcommand)]
    role: Option<Role>,
}

#[derive(clap::Subcommand, Debug)]
enum Role {
    /// (spawned) The server's side.
    Server {
        config: String,
        seconds: u64,
        actor_kb: usize,
    },
    /// (spawned) A worker's side.
    Worker {
        config: String,
        seconds: u64,
        batch_kb: usize,
    },
    /// (spawned) A busy loop.
    Hog { seconds: u64 },
}

fn main() {
    let args = Args::parse();
    match args.role {
        Some(Role::Server {
            config,
            seconds,
            actor_kb,
        }) => println!("{}", server(&config, seconds, actor_kb)),
        Some(Role::Worker {
            config,
            seconds,
            batch_kb,
        }) => println!("{}", worker(&config, seconds, batch_kb)),
        Some(Role::Hog { seconds }) => hog(seconds),
        None => {
            let report = run(&args);
            let text = serde_json::to_string_pretty(&report).unwrap();
            println!("{text}");
            if let Some(p) = &args.json {
                std::fs::write(p, &text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            }
            if report["failed"] != serde_json::Value::Bool(false) {
                std::process::exit(1);
            }
        }
    }
}

/// A client's session through the router, retried for 30 s (a client's
/// first connection fails rather than waits; under the hogs a QUIC
/// handshake can outlast its 1 s timeout).
fn session(config: &str) -> zenoh::Session {
    let e = node::Endpoints {
        config_file: Some(config.into()),
        ..Default::default()
    };
    node::open_within(&e, Duration::from_secs(30))
        .unwrap_or_else(|err| panic!("opening the session: {err}"))
}

/// A payload of `n` bytes that compresses to nothing useful.
fn payload(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

/// Answers every query on `key` with `reply`, counting them.
fn answer(
    s: &zenoh::Session,
    key: String,
    reply: Vec<u8>,
) -> (zenoh::query::Queryable<()>, Arc<AtomicU64>) {
    let n = Arc::new(AtomicU64::new(0));
    let counted = n.clone();
    let queryable = s
        .declare_queryable(key.clone())
        .callback(move |q| {
            counted.fetch_add(1, Ordering::Relaxed);
            let _ = q.reply(q.key_expr().clone(), reply.clone()).wait();
        })
        .wait()
        .unwrap_or_else(|e| panic!("the queryable on {key}: {e}"));
    (queryable, n)
}

/// Asks `key` with `payload` until `end`, `pause` between queries: the
/// replies received.
fn ask(
    s: &zenoh::Session,
    key: String,
    payload: Vec<u8>,
    timeout: Duration,
    pause: Duration,
    end: Instant,
) -> u64 {
    let mut answered = 0u64;
    while Instant::now() < end {
        let replies = s
            .get(key.clone())
            .payload(payload.clone())
            .timeout(timeout)
            .wait()
            .unwrap_or_else(|e| panic!("a query on {key}: {e}"));
        answered += replies.into_iter().filter(|r| r.result().is_ok()).count() as u64;
        std::thread::sleep(pause);
    }
    answered
}

fn server(config: &str, seconds: u64, actor_kb: usize) -> serde_json::Value {
    let s = session(config);
    let (_act, acts) = answer(&s, keys::act(MODEL), payload(ACT_REPLY_BYTES, 7));
    let (_batches, batches) = answer(&s, keys::transitions(RUN), vec![1u8; 16]);
    let actor = payload(actor_kb * 1000, 11);
    let t0 = Instant::now();
    let mut actors = 0u64;
    while t0.elapsed() < Duration::from_secs(seconds) {
        s.put(keys::actor(RUN), actor.clone())
            .wait()
            .expect("an actor put");
        actors += 1;
        std::thread::sleep(Duration::from_millis(100));
    }
    serde_json::json!({
        "actors_sent": actors,
        "act_queries_answered": acts.load(Ordering::Relaxed),
        "batches_answered": batches.load(Ordering::Relaxed),
    })
}

fn worker(config: &str, seconds: u64, batch_kb: usize) -> serde_json::Value {
    let s = session(config);
    let heard = Arc::new(AtomicU64::new(0));
    let h = heard.clone();
    let _actors = s
        .declare_subscriber(keys::actor(RUN))
        .callback(move |_| {
            h.fetch_add(1, Ordering::Relaxed);
        })
        .wait()
        .expect("the actor subscriber");
    let end = Instant::now() + Duration::from_secs(seconds);
    let (act_replies, batches_acked) = std::thread::scope(|scope| {
        let acts = scope.spawn(|| {
            let query = payload(ACT_QUERY_BYTES, 3);
            ask(
                &s,
                keys::act(MODEL),
                query,
                Duration::from_secs(5),
                Duration::from_millis(50),
                end,
            )
        });
        let batch = payload(batch_kb * 1000, 5);
        let acked = ask(
            &s,
            keys::transitions(RUN),
            batch,
            Duration::from_secs(10),
            Duration::ZERO,
            end,
        );
        (acts.join().unwrap(), acked)
    });
    serde_json::json!({
        "act_replies": act_replies,
        "batches_acked": batches_acked,
        "actors_heard": heard.load(Ordering::Relaxed),
    })
}

fn hog(seconds: u64) {
    let t0 = Instant::now();
    let mut x = 0u64;
    while t0.elapsed() < Duration::from_secs(seconds) {
        for i in 0..100_000u64 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(i));
        }
    }
}

/// A spawned process and what became of it.
struct Party {
    name: String,
    child: Child,
}

fn sibling(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("this binary's path");
    let p = exe.with_file_name(name);
    assert!(
        p.exists(),
        "{} is missing: cargo build -p deploy in the same profile",
        p.display()
    );
    p
}

fn run(args: &Args) -> serde_json::Value {
    let dir = std::env::temp_dir().join(format!("tls-stress-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let listen = format!("{}/127.0.0.1:{}", args.link, args.port);
    let status = Command::new(sibling("tether"))
        .args(["certs", "--router-host", "127.0.0.1", "--robot", "r1"])
        .args(["--port", &args.port.to_string(), "--listen", &listen])
        .arg("--out")
        .arg(&dir)
        .stdout(Stdio::null())
        .status()
        .expect("tether certs");
    assert!(status.success(), "tether certs failed");
    let cfg = |role: &str| dir.join(format!("{role}.json5")).display().to_string();
    let me = std::env::current_exe().unwrap();
    let t0 = Instant::now();
    let mut router = Party {
        name: "router".into(),
        child: Command::new(sibling("tether"))
            .args(["router", "--config", &cfg("router")])
            .stdout(Stdio::null())
            .spawn()
            .expect("tether router"),
    };
    // The router listens once its port accepts (QUIC's is UDP: the parties'
    // connection retries cover its start).
    let deadline = Instant::now() + Duration::from_secs(20);
    while args.link == "tls" && std::net::TcpStream::connect(("127.0.0.1", args.port)).is_err() {
        assert!(Instant::now() < deadline, "the router never listened");
        std::thread::sleep(Duration::from_millis(100));
    }
    let secs = args.seconds.to_string();
    let spawn = |name: String, extra: Vec<String>| Party {
        name,
        child: Command::new(&me)
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawning a party"),
    };
    let mut parties = vec![spawn(
        "server".into(),
        vec![
            "server".into(),
            cfg("server"),
            secs.clone(),
            args.actor_kb.to_string(),
        ],
    )];
    for i in 0..args.workers {
        parties.push(spawn(
            format!("worker-{i}"),
            vec![
                "worker".into(),
                cfg("worker"),
                secs.clone(),
                args.batch_kb.to_string(),
            ],
        ));
    }
    for i in 0..args.hogs {
        parties.push(spawn(format!("hog-{i}"), vec!["hog".into(), secs.clone()]));
    }
    // Each party ends by itself; past the end and a grace, it has hung.
    let end = Instant::now() + Duration::from_secs(args.seconds + 30);
    let mut ended = Vec::new();
    for mut p in parties {
        let status = loop {
            if let Some(s) = p.child.try_wait().expect("waiting on a party") {
                break Some(s);
            }
            if Instant::now() > end {
                let _ = p.child.kill();
                let _ = p.child.wait();
                break None;
            }
            // The router dying is the likeliest crash: watch it meanwhile.
            std::thread::sleep(Duration::from_millis(200));
        };
        let mut out = String::new();
        if let Some(mut o) = p.child.stdout.take() {
            use std::io::Read;
            let _ = o.read_to_string(&mut out);
        }
        ended.push((p.name, status, out));
    }
    let router_before_stop = router.child.try_wait().expect("the router");
    if router_before_stop.is_none() {
        // SIGTERM: the router's orderly shutdown.
        unsafe { libc::kill(router.child.id() as i32, libc::SIGTERM) };
    }
    let router_status = router_before_stop.or_else(|| router.child.wait().ok());
    let mut failed = false;
    let mut rows = Vec::new();
    let mut describe =
        |name: &str, status: Option<std::process::ExitStatus>, out: &str, stopped: bool| {
            let (outcome, bad) = match status {
                None => ("hung past the end".to_string(), true),
                Some(s) => match s.signal() {
                    Some(sig) if stopped && sig == libc::SIGTERM => ("stopped".into(), false),
                    Some(sig) => (format!("killed by signal {sig}"), true),
                    None if s.success() => ("exited 0".into(), false),
                    None => (format!("exited {}", s.code().unwrap_or(-1)), true),
                },
            };
            let counts: serde_json::Value =
                serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null);
            failed |= bad;
            rows.push(serde_json::json!({ "party": name, "end": outcome, "counts": counts }));
        };
    describe(
        &router.name,
        router_status,
        "",
        router_before_stop.is_none(),
    );
    for (name, status, out) in &ended {
        describe(name, *status, out, false);
    }
    // A run that moved nothing tested nothing.
    let moved = |party: &str, key: &str| {
        rows.iter()
            .filter(|r| r["party"].as_str().is_some_and(|n| n.starts_with(party)))
            .map(|r| r["counts"][key].as_u64().unwrap_or(0))
            .sum::<u64>()
    };
    let batches = moved("worker", "batches_acked");
    let actors = moved("worker", "actors_heard");
    if batches == 0 || actors == 0 {
        failed = true;
    }
    let _ = std::fs::remove_dir_all(&dir);
    serde_json::json!({
        "link": args.link,
        "seconds": args.seconds,
        "wall_s": t0.elapsed().as_secs_f64(),
        "workers": args.workers,
        "hogs": args.hogs,
        "batch_kb": args.batch_kb,
        "actor_kb": args.actor_kb,
        "batches_acked": batches,
        "actors_heard": actors,
        "parties": rows,
        "failed": failed,
    })
}
