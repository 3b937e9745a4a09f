//! Benchmarks of the serving path (`server bench-act`, `server bench-projection`),
//! printed as figures for docs/BENCHMARKS.md. Not tests: nothing here asserts a time.

use crate::serve::{ServeConfig, serve};
use crate::trust_region::{ProjectionKind, TrustRegion};
use anyhow::{Context, Result, anyhow, bail};
use artifacts::ModelRepository;
use learner::agent::{Td3Oe, Td3OeConfig};
use learner::nets::NetConfig;
use protocol::{ActRequest, ActStatus, Message, keys};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Debug, Serialize)]
pub struct Latency {
    pub n: usize,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub per_s: f64,
}

fn latency(mut v: Vec<f64>, wall: f64) -> Latency {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    let q = |p: f64| stats::quantile_sorted(&v, p);
    Latency {
        n: v.len(),
        p50_us: q(0.5),
        p90_us: q(0.9),
        p99_us: q(0.99),
        max_us: *v.last().expect("non-empty"),
        per_s: v.len() as f64 / wall,
    }
}

#[derive(Debug, Serialize)]
pub struct ActBench {
    /// A bare zenoh get/reply to another session over loopback, with the
    /// query and the reply of an act's sizes: the floor every act round trip
    /// sits on.
    pub bare_get: Latency,
    /// The bytes of an act query and of its reply (the bare get's too).
    pub query_bytes: usize,
    pub reply_bytes: usize,
    /// One client, one query at a time.
    pub act_sequential: Latency,
    /// `clients` threads querying at once (the batcher's case).
    pub act_concurrent: Latency,
    pub clients: usize,
    pub max_delay_us: u64,
    pub projected_share: f64,
}

fn get(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Result<Vec<u8>> {
    Ok(node::query(session, key, payload, Duration::from_secs(5))?)
}

/// Start a server (in this process, its own zenoh session on loopback) with an
/// untrained default-size actor, then time act queries from client sessions.
pub fn bench_act(
    queries: usize,
    clients: usize,
    max_delay: Duration,
    seed: u64,
) -> Result<ActBench> {
    let dir = std::env::temp_dir().join(format!("tether-bench-act-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let agent = Td3Oe::new(Td3OeConfig::default(), NetConfig::default(), seed)?;
    ModelRepository::new(&dir).store("bench", 1, &agent.export_onnx("td3oe", "dwa", 0)?, 0)?;
    let port = |()| -> Result<u16> {
        Ok(std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .context("a free port")?
            .port())
    };
    let server_ep = format!("tcp/127.0.0.1:{}", port(())?);
    let echo_ep = format!("tcp/127.0.0.1:{}", port(())?);
    let stop = Arc::new(AtomicBool::new(false));
    let cfg = ServeConfig {
        endpoints: node::Endpoints::listen_on(&server_ep),
        models: ModelRepository::new(&dir),
        max_delay,
        ..Default::default()
    };
    let s2 = stop.clone();
    let server = std::thread::spawn(move || serve(cfg, &|| s2.load(Ordering::Relaxed)));
    let open = |listen: Vec<String>, connect: Vec<String>| {
        node::open(&node::Endpoints {
            listen,
            connect,
            ..Default::default()
        })
    };
    let echo = open(vec![echo_ep.clone()], vec![])?;
    // An act reply's size, for the bare reference's reply.
    let reply_bytes = Message::ActReply(protocol::ActReply {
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
    .len();
    let _q = echo
        .declare_queryable("tether/bench/echo")
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), vec![0u8; reply_bytes]).wait();
        })
        .wait()
        .map_err(|e| anyhow!("the echo queryable: {e}"))?;
    let client = open(vec![], vec![server_ep, echo_ep])?;
    let dim = NetConfig::default().obs_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let request = |rng: &mut ChaCha8Rng, id: u64| {
        let observation: Vec<f32> = (0..dim).map(|_| rng.random_range(0.2..3.5)).collect();
        Message::ActRequest(ActRequest {
            request_id: id,
            observation,
            expert: [rng.random_range(0.0..1.0), rng.random_range(-1.0..1.0)],
            velocity: [0.3, 0.0],
        })
        .encode()
        .expect("valid request")
    };
    // Wait until the model is served.
    let t0 = Instant::now();
    loop {
        if let Ok(b) = get(&client, &keys::act("bench"), request(&mut rng, 0))
            && matches!(Message::decode(&b), Ok(Message::ActReply(_)))
        {
            break;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("the benchmark server did not come up");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let query_bytes = request(&mut rng, 0).len();
    let payload = vec![0u8; query_bytes];
    let mut bare = Vec::with_capacity(queries);
    let t = Instant::now();
    for _ in 0..queries {
        let q = Instant::now();
        get(&client, "tether/bench/echo", payload.clone())?;
        bare.push(q.elapsed().as_secs_f64() * 1e6);
    }
    let bare_get = latency(bare, t.elapsed().as_secs_f64());
    let reqs: Vec<Vec<u8>> = (0..queries)
        .map(|i| request(&mut rng, i as u64 + 1))
        .collect();
    let mut seq = Vec::with_capacity(queries);
    let mut projected = 0usize;
    let t = Instant::now();
    for r in &reqs {
        let q = Instant::now();
        let b = get(&client, &keys::act("bench"), r.clone())?;
        seq.push(q.elapsed().as_secs_f64() * 1e6);
        if let Ok(Message::ActReply(a)) = Message::decode(&b) {
            projected += (a.status == ActStatus::Projected) as usize;
        }
    }
    let act_sequential = latency(seq, t.elapsed().as_secs_f64());
    let per_client = queries / clients.max(1);
    let t = Instant::now();
    let all: Vec<Vec<f64>> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..clients)
            .map(|c| {
                let client = client.clone();
                let reqs = &reqs;
                s.spawn(move || {
                    let mut v = Vec::with_capacity(per_client);
                    for i in 0..per_client {
                        let q = Instant::now();
                        if get(
                            &client,
                            &keys::act("bench"),
                            reqs[(c * per_client + i) % reqs.len()].clone(),
                        )
                        .is_ok()
                        {
                            v.push(q.elapsed().as_secs_f64() * 1e6);
                        }
                    }
                    v
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().expect("client thread"))
            .collect()
    });
    let act_concurrent = latency(all.concat(), t.elapsed().as_secs_f64());
    stop.store(true, Ordering::Relaxed);
    server
        .join()
        .map_err(|_| anyhow!("the server thread panicked"))??;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(ActBench {
        bare_get,
        query_bytes,
        reply_bytes,
        act_sequential,
        act_concurrent,
        clients,
        max_delay_us: max_delay.as_micros() as u64,
        projected_share: projected as f64 / queries as f64,
    })
}

#[derive(Debug, Serialize)]
pub struct ProjectionBench {
    /// Nanoseconds per `TrustRegion::project` call, by the case it took.
    pub inside_ns: f64,
    pub ball_ns: f64,
    pub solver_ns: f64,
    pub calls: [usize; 3],
}

/// Time `TrustRegion::project` on random (policy, expert) pairs, split by case:
/// inside (no projection), ball (closed form), solver (clarabel SOCP).
pub fn bench_projection(calls: usize, seed: u64) -> ProjectionBench {
    let region = TrustRegion::new(0.5, protocol::VelocityLimits::PAPER).expect("valid region");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sums = [0.0f64; 3];
    let mut counts = [0usize; 3];
    for _ in 0..calls {
        let e = [rng.random_range(-0.2..1.0), rng.random_range(-1.5..1.5)];
        let raw = [rng.random_range(-1.0..2.0), rng.random_range(-3.0..3.0)];
        let t = Instant::now();
        let p = std::hint::black_box(region.project(std::hint::black_box(raw), e));
        let ns = t.elapsed().as_nanos() as f64;
        let k = match p.kind {
            ProjectionKind::Inside => 0,
            ProjectionKind::Ball => 1,
            ProjectionKind::Solver => 2,
            ProjectionKind::Expert(_) | ProjectionKind::Infeasible(_) => continue,
        };
        sums[k] += ns;
        counts[k] += 1;
    }
    let mean = |k: usize| sums[k] / counts[k].max(1) as f64;
    ProjectionBench {
        inside_ns: mean(0),
        ball_ns: mean(1),
        solver_ns: mean(2),
        calls: counts,
    }
}
