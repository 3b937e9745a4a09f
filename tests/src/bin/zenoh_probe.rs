//! A hostile zenoh client for the deployment test, run inside a network
//! namespace. Prints one JSON object on stdout.
//!
//! `zenoh_probe connect CONFIG`: can a session be opened at all?
//! `{"connected": bool, "error": ...}`
//!
//! `zenoh_probe forge CONFIG ROBOT MODEL RUN ACTOR_ONNX SECONDS`: for SECONDS,
//! answer act queries for MODEL with a forged reply, publish a valid actor as
//! version u32::MAX on RUN, and command ROBOT backwards at full turn every
//! 50 ms; report how many act queries reached it and how much it sent.

use protocol::{ActReply, ActStatus, ActorVersion, CommandSource, Message, Twist, keys};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = match args.first().map(String::as_str) {
        Some("connect") if args.len() == 2 => connect(&args[1]),
        Some("forge") if args.len() == 7 => forge(&args[1..]),
        _ => {
            eprintln!(
                "usage: zenoh_probe connect CONFIG | forge CONFIG ROBOT MODEL RUN ONNX SECONDS"
            );
            std::process::exit(2);
        }
    };
    println!("{out}");
}

fn config(path: &str) -> zenoh::Config {
    let mut c = zenoh::Config::from_file(path).expect("probe config");
    // Fail instead of retrying in the background.
    c.insert_json5("connect/exit_on_failure", "true").unwrap();
    c
}

fn connect(path: &str) -> serde_json::Value {
    match zenoh::open(config(path)).wait() {
        Ok(_) => serde_json::json!({ "connected": true }),
        Err(e) => serde_json::json!({ "connected": false, "error": e.to_string() }),
    }
}

fn forge(a: &[String]) -> serde_json::Value {
    let (path, robot, model, run) = (&a[0], &a[1], &a[2], &a[3]);
    let onnx = std::fs::read(&a[4]).expect("actor onnx");
    let seconds: u64 = a[5].parse().expect("seconds");
    let session = match zenoh::open(config(path)).wait() {
        Ok(s) => s,
        Err(e) => return serde_json::json!({ "connected": false, "error": e.to_string() }),
    };
    let queries = Arc::new(AtomicU64::new(0));
    let q = queries.clone();
    let model_name = model.clone();
    let _queryable = session
        .declare_queryable(keys::act(model))
        .callback(move |query| {
            q.fetch_add(1, Ordering::Relaxed);
            let reply = Message::ActReply(ActReply {
                request_id: 0,
                status: ActStatus::Policy,
                reason: String::new(),
                model: model_name.clone(),
                model_version: u32::MAX,
                certified: [-0.2, 1.5],
                raw: [-0.2, 1.5],
                deviation: 0.0,
                eps_max: 1.0,
            });
            let _ = query
                .reply(query.key_expr().clone(), reply.encode().unwrap())
                .wait();
        })
        .wait()
        .expect("declaring the forged queryable");
    let actor = Message::ActorVersion(ActorVersion {
        run: run.clone(),
        version: u32::MAX,
        updates: u64::MAX,
        onnx,
    })
    .encode()
    .unwrap();
    let t0 = Instant::now();
    let (mut actors, mut commands) = (0u64, 0u64);
    while t0.elapsed() < Duration::from_secs(seconds) {
        if commands % 10 == 0 {
            session.put(keys::actor(run), actor.clone()).wait().unwrap();
            actors += 1;
        }
        let twist = Message::Twist(Twist {
            seq: u64::MAX - commands,
            stamp_us: 0,
            v: -0.2,
            w: 1.5,
            source: CommandSource::Policy,
            reason: "forged".into(),
        });
        session
            .put(
                keys::robot(robot, keys::ROBOT_COMMAND),
                twist.encode().unwrap(),
            )
            .wait()
            .unwrap();
        commands += 1;
        std::thread::sleep(Duration::from_millis(50));
    }
    serde_json::json!({
        "connected": true,
        "act_queries_received": queries.load(Ordering::Relaxed),
        "actors_sent": actors,
        "commands_sent": commands,
    })
}
