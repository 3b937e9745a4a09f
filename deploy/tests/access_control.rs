//! The generated deployment on loopback, in one process: a zenoh router and
//! clients over mutual TLS with the generated certificates, and what each
//! role is let through. Every refusal has its positive control (the same
//! attempt by the role that is allowed), so the test cannot pass by nothing
//! getting through.

use protocol::keys;
use std::path::Path;
use std::time::Duration;
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn open(dir: &Path, stem: &str) -> zenoh::Session {
    let c = zenoh::Config::from_file(dir.join(format!("{stem}.json5"))).unwrap();
    zenoh::open(c).wait().unwrap()
}

const SETTLE: Duration = Duration::from_millis(700);

/// Replies to a get on `key`, as (payload) strings.
fn replies(s: &zenoh::Session, key: &str) -> Vec<String> {
    let r = s
        .get(key)
        // Every reply, not the one zenoh would keep of several on one key.
        .consolidation(zenoh::query::ConsolidationMode::None)
        .target(zenoh::query::QueryTarget::All)
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap();
    let mut out = Vec::new();
    while let Ok(reply) = r.recv() {
        if let Ok(sample) = reply.result() {
            out.push(sample.payload().try_to_string().unwrap().into_owned());
        }
    }
    out.sort();
    out
}

fn answer(s: &zenoh::Session, key: &str, marker: &'static str) -> zenoh::query::Queryable<()> {
    s.declare_queryable(key)
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), marker).wait();
        })
        .wait()
        .unwrap()
}

fn heard(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) -> Vec<String> {
    let mut out = Vec::new();
    while let Ok(Some(s)) = sub.try_recv() {
        out.push(s.payload().try_to_string().unwrap().into_owned());
    }
    out.sort();
    out
}

#[test]
fn each_role_is_let_through_only_as_its_certificate_allows() {
    node::init_logging();
    let dir = std::env::temp_dir().join(format!("tether-acl-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let port = free_port();
    let d = deploy::Deployment {
        router_hosts: vec!["127.0.0.1".into()],
        port,
        listen: Some(format!("tls/127.0.0.1:{port}")),
        robots: vec!["r1".into(), "r2".into()],
        portal_hosts: vec![],
        days: 1,
        install_dir: None,
    };
    deploy::write_deployment(&d, &dir).unwrap();
    let _router = open(&dir, "router");
    let server = open(&dir, "server");
    let worker = open(&dir, "worker");
    let worker2 = open(&dir, "worker");
    let agent1 = open(&dir, "agent-r1");
    let agent2 = open(&dir, "agent-r2");
    let body1 = open(&dir, "robot-r1");

    // Act queries: only a server's queryable is reached.
    let act = keys::act("pilot");
    let _q1 = answer(&server, &act, "server");
    let _q2 = answer(&worker, &act, "worker");
    std::thread::sleep(SETTLE);
    assert_eq!(replies(&agent1, &act), ["server"]);
    let server2 = open(&dir, "server");
    let _q3 = answer(&server2, &act, "server2");
    std::thread::sleep(SETTLE);
    assert_eq!(replies(&agent1, &act), ["server", "server2"]);

    // Actors: a worker's put does not reach the other workers; the server's does.
    let actor = keys::actor("run1");
    let sub = worker2.declare_subscriber(&actor).wait().unwrap();
    std::thread::sleep(SETTLE);
    worker.put(&actor, "forged").wait().unwrap();
    server.put(&actor, "real").wait().unwrap();
    std::thread::sleep(SETTLE);
    assert_eq!(heard(&sub), ["real"]);

    // A robot's commands: only its own agent's reach its body.
    let cmd = keys::robot("r1", keys::ROBOT_COMMAND);
    let sub = body1.declare_subscriber(&cmd).wait().unwrap();
    std::thread::sleep(SETTLE);
    worker.put(&cmd, "worker").wait().unwrap();
    agent2.put(&cmd, "agent-r2").wait().unwrap();
    server.put(&cmd, "server").wait().unwrap();
    agent1.put(&cmd, "agent-r1").wait().unwrap();
    std::thread::sleep(SETTLE);
    assert_eq!(heard(&sub), ["agent-r1"]);

    // A robot's sensors: only its body's reach its agent.
    let scan = keys::robot("r1", "scan");
    let sub = agent1.declare_subscriber(&scan).wait().unwrap();
    std::thread::sleep(SETTLE);
    agent2.put(&scan, "agent-r2").wait().unwrap();
    worker.put(&scan, "worker").wait().unwrap();
    body1.put(&scan, "robot-r1").wait().unwrap();
    std::thread::sleep(SETTLE);
    assert_eq!(heard(&sub), ["robot-r1"]);

    // Transitions are asked by workers; a robot's agent may not.
    let tr = keys::transitions("run1");
    let _q = answer(&server, &tr, "ack");
    std::thread::sleep(SETTLE);
    assert_eq!(replies(&worker, &tr), ["ack"]);
    assert!(replies(&agent1, &tr).is_empty());

    // No client certificate, or one from another CA: no session.
    let strip = |stem: &str| {
        let text = std::fs::read_to_string(dir.join(format!("{stem}.json5"))).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let tls = v["transport"]["link"]["tls"].as_object_mut().unwrap();
        tls.remove("connect_certificate");
        tls.remove("connect_private_key");
        v["connect"]["exit_on_failure"] = true.into();
        zenoh::Config::from_json5(&v.to_string()).unwrap()
    };
    assert!(
        zenoh::open(strip("worker")).wait().is_err(),
        "a client without a certificate connected"
    );
    let other = dir.join("other");
    let mut d2 = d.clone();
    d2.robots.clear();
    deploy::write_deployment(&d2, &other).unwrap();
    let text = std::fs::read_to_string(other.join("worker.json5")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["connect"]["exit_on_failure"] = true.into();
    // Trusts our CA, presents a certificate of another.
    v["transport"]["link"]["tls"]["root_ca_certificate"] =
        dir.join("ca.pem").to_string_lossy().into_owned().into();
    let c = zenoh::Config::from_json5(&v.to_string()).unwrap();
    assert!(
        zenoh::open(c).wait().is_err(),
        "a certificate of another CA was accepted"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
