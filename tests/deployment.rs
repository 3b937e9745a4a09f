//! A secure multi-host deployment on one machine: six network namespaces on
//! one LAN, `tether certs` for the deployment, `tether router` (the zenoh crate
//! in router mode, with the generated access control) on the first host, and
//! the server, two sim workers, a robot (its body and agent) and a hostile
//! client on the others, every link mutual TLS through the router.
//!
//! Shown: distributed training runs to its budget and the robot drives on a
//! served model; a client without a certificate cannot connect; a client with
//! a worker's certificate that answers act queries, publishes an actor and
//! commands the robot reaches nobody (no act query gets to it, the workers
//! never take its actor, the robot never executes its command).
//!
//! Needs root (network namespaces): elsewhere the test says why and skips.

use std::process::Command;
use std::time::Duration;
use system_tests::netns::Lan;
use system_tests::*;

const ROUTER: usize = 0;
const SERVER: usize = 1;
const W1: usize = 2;
const W2: usize = 3;
const ROBOT: usize = 4;
const INTRUDER: usize = 5;

#[test]
fn a_deployment_over_mutual_tls_trains_drives_and_refuses_intruders() {
    let lan = match Lan::new(&["router", "server", "w1", "w2", "robot", "intruder"]) {
        Ok(l) => l,
        Err(why) => {
            eprintln!(
                "SKIPPED: network namespaces are unavailable here ({})",
                why.0
            );
            return;
        }
    };
    let ort = ort_dylib();
    let dir = temp_dir("deployment");
    let certs = dir.join("deploy");
    let status = Command::new(bin("tether"))
        .args([
            "certs",
            "--router-host",
            &lan.address(ROUTER),
            "--robot",
            "r1",
        ])
        .arg("--out")
        .arg(&certs)
        .status()
        .unwrap();
    assert!(status.success());
    let cfg = |role: &str| certs.join(format!("{role}.json5"));

    let mut router = Proc::spawn(
        "router",
        lan.command(ROUTER, &bin("tether"))
            .arg("router")
            .arg("--config")
            .arg(cfg("router")),
        &dir,
    );
    write_model(&dir.join("models"), "pilot", 3);
    write_short_run_config(&dir);
    // Enough updates (~50/s here) to outlast the robot's 12 s drive: the
    // server exits when its run is over.
    let total_updates = 1200u64;
    let hport = free_port();
    let mut cmd = lan.command(SERVER, &bin("server"));
    cmd.env("ORT_DYLIB_PATH", &ort)
        .arg("serve")
        .arg("--zenoh-config")
        .arg(cfg("server"))
        .args(["--http", &format!("127.0.0.1:{hport}")])
        .args(["--queue-batches", "2"]);
    let mut server = Proc::spawn("server", hub_args(&mut cmd, &dir, total_updates), &dir);
    let ready = |lan: &Lan| lan.run_in(SERVER, move || readyz(hport));
    let limit = Duration::from_secs(240);
    wait_for("the server to load the model", limit, || {
        ready(&lan).filter(|r| r["models"]["pilot"]["version"] == 1)
    });
    let worker = |host: usize, name: &str, seed: &str| {
        Proc::spawn(
            name,
            lan.command(host, &bin("sim_worker"))
                .env("ORT_DYLIB_PATH", &ort)
                .args(["train", "--run", "dist", "--worker", name, "--seed", seed])
                .args(["--batch", "32"])
                .arg("--zenoh-config")
                .arg(cfg("worker"))
                .arg("--report")
                .arg(dir.join(format!("{name}.json"))),
            &dir,
        )
    };
    let mut w1 = worker(W1, "w1", "1");
    let mut w2 = worker(W2, "w2", "2");
    let _agent = Proc::spawn(
        "agent",
        lan.command(ROBOT, &bin("robot_agent"))
            .args(["--robot", "r1", "--model", "pilot"])
            .arg("--zenoh-config")
            .arg(cfg("agent-r1"))
            .args(["--deadline-ms", "150", "--stale-ms", "1000"]),
        &dir,
    );
    wait_for("the robot to be alive at the server", limit, || {
        ready(&lan).filter(|r| r["alive"]["robot"][0] == "r1")
    });
    wait_for(
        "both workers' transitions and a first update",
        limit,
        || {
            ready(&lan).filter(|r| {
                let by = &r["training"]["transitions_by_worker"];
                by["w1"].as_u64() > Some(0)
                    && by["w2"].as_u64() > Some(0)
                    && r["training"]["updates"].as_u64() > Some(0)
            })
        },
    );

    // No certificate: no session.
    let text = std::fs::read_to_string(cfg("worker")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let tls = v["transport"]["link"]["tls"].as_object_mut().unwrap();
    tls.remove("connect_certificate");
    tls.remove("connect_private_key");
    std::fs::write(dir.join("nocert.json5"), v.to_string()).unwrap();
    let probe = |args: &[&str]| -> serde_json::Value {
        let out = lan
            .command(INTRUDER, &bin("zenoh_probe"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let nocert = dir.join("nocert.json5");
    let r = probe(&["connect", nocert.to_str().unwrap()]);
    assert_eq!(r["connected"], false, "{r}");

    // The robot drives on the served model while a client holding a worker's
    // certificate forges act replies, an actor and the robot's commands.
    let steps = 60u64;
    let period_ms = 200u64;
    let mut body = Proc::spawn(
        "body",
        lan.command(ROBOT, &bin("sim_worker"))
            .args(["body", "--robot", "r1"])
            .arg("--zenoh-config")
            .arg(cfg("robot-r1"))
            .args(["--period-ms", &period_ms.to_string()])
            .args(["--max-steps", &steps.to_string(), "--episodes", "5"])
            .arg("--report")
            .arg(dir.join("body.json")),
        &dir,
    );
    let onnx = dir.join("models/pilot/1/model.onnx");
    let seconds = (steps * period_ms / 1000).to_string();
    let forged = probe(&[
        "forge",
        cfg("worker").to_str().unwrap(),
        "r1",
        "pilot",
        "dist",
        onnx.to_str().unwrap(),
        &seconds,
    ]);
    eprintln!("intruder: {forged}");
    assert_eq!(forged["connected"], true, "{forged}");
    assert!(forged["commands_sent"].as_u64().unwrap() > 100, "{forged}");
    assert!(forged["actors_sent"].as_u64().unwrap() > 10, "{forged}");
    // The router never sent it an act query, though the robot asked every step.
    assert_eq!(forged["act_queries_received"], 0, "{forged}");

    let status = body.wait_exit(Duration::from_secs(steps * period_ms / 1000 + 60));
    assert!(status.success(), "body: {}", body.log_text());
    let b = read_json(&dir.join("body.json"));
    let sources: String = b["sources"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| &s.as_str().unwrap()[..1])
        .collect();
    eprintln!("robot executed per step: {sources}");
    assert_eq!(b["steps"].as_u64(), Some(steps), "{b}");
    assert_eq!(
        (b["none"].as_u64(), b["stop"].as_u64()),
        (Some(0), Some(0)),
        "{b}"
    );
    // Mostly on the served model; a step whose reply missed the agent's
    // deadline (a loaded machine) falls back to the expert, as designed.
    let certified = b["policy"].as_u64().unwrap() + b["projected"].as_u64().unwrap();
    // A server that died here is named with its signal: zenoh-link-tls
    // reads and writes one rustls connection from two tasks at once
    // (eclipse-zenoh/zenoh#2557), which can corrupt it under TLS traffic.
    assert!(
        certified * 2 >= steps,
        "the robot was not on the served model (server: {:?}): {b}",
        server.child.try_wait()
    );
    // The forged command (-0.2, 1.5) is far from any expert command the
    // robot saw; what it executed stayed in the certified radius.
    assert!(b["max_deviation"].as_f64().unwrap() <= 1.0 + 1e-6, "{b}");

    // Training ran to its budget through the router; the forged actor
    // (version u32::MAX) never reached the workers.
    let status = server.wait_exit(limit);
    assert!(status.success(), "server {status}: {}", server.log_text());
    let summary = read_json(&dir.join("run/summary.json"));
    assert_eq!(
        summary["updates"].as_u64(),
        Some(total_updates),
        "{summary}"
    );
    for (w, name) in [(&mut w1, "w1"), (&mut w2, "w2")] {
        let status = w.wait_exit(Duration::from_secs(60));
        assert!(status.success(), "{name}: {}", w.log_text());
        let r = read_json(&dir.join(format!("{name}.json")));
        assert_eq!(r["finished_by_server"], true, "{name}: {r}");
        let last = r["last_actor_version"].as_u64().unwrap();
        assert!(last >= 1 && last < u64::from(u32::MAX), "{name}: {r}");
        assert!(r["transitions_acked"].as_u64().unwrap() > 0, "{name}: {r}");
    }
    router.kill();
    drop(lan);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every binary refuses a plain zenoh link off loopback, naming the way out;
/// `--insecure-network` lets it start (with a warning).
#[test]
fn plain_links_off_loopback_are_refused_unless_waived() {
    let dir = temp_dir("plain-links");
    let cases: [(&str, Vec<String>); 3] = [
        (
            "server",
            vec!["serve".into(), "--listen".into(), "tcp/0.0.0.0:0".into()],
        ),
        (
            "robot_agent",
            vec![
                "--robot".into(),
                "r1".into(),
                "--model".into(),
                "m".into(),
                "--connect".into(),
                "tcp/10.255.0.1:7447".into(),
            ],
        ),
        (
            "sim_worker",
            vec![
                "body".into(),
                "--robot".into(),
                "r1".into(),
                "--connect".into(),
                "tcp/10.255.0.1:7447".into(),
                "--max-steps".into(),
                "1".into(),
            ],
        ),
    ];
    for (binary, args) in &cases {
        let out = Command::new(bin(binary))
            .args(args)
            .env("ORT_DYLIB_PATH", ort_dylib())
            .current_dir(&dir)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{binary} started: {err}");
        assert!(
            err.contains("--insecure-network") && err.contains("not on loopback"),
            "{binary}: {err}"
        );
    }
    // Waived: the agent starts and keeps running (it retries its connection).
    let mut agent = Proc::spawn(
        "agent",
        Command::new(bin("robot_agent"))
            .args(&cases[1].1)
            .arg("--insecure-network"),
        &dir,
    );
    std::thread::sleep(Duration::from_secs(2));
    assert!(agent.alive(), "{}", agent.log_text());
    assert!(
        agent.log_text().contains("--insecure-network"),
        "{}",
        agent.log_text()
    );
    agent.kill();
    let _ = std::fs::remove_dir_all(&dir);
}
