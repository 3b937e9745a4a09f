//! The TLS link Tether carries (`vendor/zenoh-link-tls`, its reader and
//! writer separated), on its own: a router and two clients in one process
//! over mutual TLS, with large payloads both ways at once, every byte checked,
//! and a client closed and reconnected mid-traffic. The bounded load test of
//! the link under CPU contention is `tls_stress` (docs/BENCHMARKS.md).

use protocol::keys;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn open(dir: &std::path::Path, stem: &str) -> zenoh::Session {
    let c = zenoh::Config::from_file(dir.join(format!("{stem}.json5"))).unwrap();
    zenoh::open(c).wait().unwrap()
}

/// `n` bytes determined by `seed`, and the seed back from such bytes.
fn payload(n: usize, seed: u64) -> Vec<u8> {
    let mut v = Vec::with_capacity(n);
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    v.extend_from_slice(&seed.to_le_bytes());
    while v.len() < n {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        v.push(x as u8);
    }
    v
}

fn intact(bytes: &[u8]) -> bool {
    bytes.len() >= 8
        && bytes
            == payload(
                bytes.len(),
                u64::from_le_bytes(bytes[..8].try_into().unwrap()),
            )
}

#[test]
fn large_payloads_both_ways_arrive_intact_and_a_closed_link_reconnects() {
    node::init_logging();
    let dir = std::env::temp_dir().join(format!("tether-tls-link-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let port = free_port();
    let d = deploy::Deployment {
        router_hosts: vec!["127.0.0.1".into()],
        port,
        listen: Some(format!("tls/127.0.0.1:{port}")),
        robots: vec![],
        portal_hosts: vec![],
        days: 1,
        install_dir: None,
    };
    deploy::write_deployment(&d, &dir).unwrap();
    let _router = open(&dir, "router");
    let server = open(&dir, "server");
    let run = "link";
    // The server answers each 1.5 MB batch with 1 MB derived from it, and
    // publishes a 1 MB actor every 20 ms: both directions of both clients'
    // links carry large payloads at once.
    let bad = Arc::new(AtomicU64::new(0));
    let bad_in = bad.clone();
    let _q = server
        .declare_queryable(keys::transitions(run))
        .callback(move |q| {
            let ok = q.payload().is_some_and(|p| intact(&p.to_bytes()));
            if !ok {
                bad_in.fetch_add(1, Ordering::Relaxed);
            }
            let seed = q
                .payload()
                .map(|p| p.to_bytes()[..8].to_vec())
                .map_or(0, |b| u64::from_le_bytes(b.try_into().unwrap()));
            let _ = q
                .reply(q.key_expr().clone(), payload(1_000_000, seed ^ 0xFF))
                .wait();
        })
        .wait()
        .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let publisher = {
        let (server, stop) = (server.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut k = 0u64;
            while !stop.load(Ordering::Relaxed) {
                k += 1;
                server
                    .put(keys::actor(run), payload(1_000_000, 1 << 40 | k))
                    .wait()
                    .unwrap();
                std::thread::sleep(Duration::from_millis(20));
            }
        })
    };

    // Two workers for 4 s each; each closes its session halfway and opens
    // another, so the link's close and a new handshake happen under traffic.
    let worker = |secs: f64, seed0: u64| {
        let dir = dir.clone();
        std::thread::spawn(move || {
            let (mut answered, mut heard, mut corrupt) = (0u64, 0u64, 0u64);
            for phase in 0..2 {
                let s = open(&dir, "worker");
                let sub = s.declare_subscriber(keys::actor(run)).wait().unwrap();
                let t0 = Instant::now();
                let mut k = 0;
                while t0.elapsed().as_secs_f64() < secs / 2.0 {
                    k += 1;
                    let seed = seed0 + 1000 * phase + k;
                    let replies = s
                        .get(keys::transitions(run))
                        .payload(payload(1_500_000, seed))
                        .timeout(Duration::from_secs(10))
                        .wait()
                        .unwrap();
                    while let Ok(r) = replies.recv() {
                        if let Ok(sample) = r.result() {
                            let b = sample.payload().to_bytes();
                            answered += 1;
                            if !intact(&b) || b[..8] != (seed ^ 0xFF).to_le_bytes() {
                                corrupt += 1;
                            }
                        }
                    }
                    while let Ok(Some(a)) = sub.try_recv() {
                        heard += 1;
                        corrupt += !intact(&a.payload().to_bytes()) as u64;
                    }
                }
                s.close().wait().unwrap();
            }
            (answered, heard, corrupt)
        })
    };
    let (w1, w2) = (worker(4.0, 1 << 20), worker(4.0, 2 << 20));
    let (a1, h1, c1) = w1.join().unwrap();
    let (a2, h2, c2) = w2.join().unwrap();
    stop.store(true, Ordering::Relaxed);
    publisher.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!("batches answered {a1} + {a2}, actors heard {h1} + {h2}");
    assert_eq!(
        bad.load(Ordering::Relaxed),
        0,
        "batches corrupted on the way in"
    );
    assert_eq!(
        (c1, c2),
        (0, 0),
        "replies or actors corrupted on the way out"
    );
    // Both directions carried traffic, before and after each reconnect.
    for (answered, heard) in [(a1, h1), (a2, h2)] {
        assert!(answered >= 4, "{answered} batches answered");
        assert!(heard >= 4, "{heard} actors heard");
    }
}
