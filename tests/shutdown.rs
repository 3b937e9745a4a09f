//! SIGTERM and SIGINT stop every binary cleanly within 5 s: the server with
//! its portal, zenoh node and training hub (which saves the run part-way),
//! a sim worker, the robot agent (which leaves the robot still) and the
//! simulated body; `serve --train --resume` continues the saved run.

use std::process::Command;
use std::time::{Duration, Instant};
use system_tests::*;

/// Sends `sig`, then waits at most 5 s for a clean exit.
fn stops_cleanly(p: &mut Proc, sig: &str) {
    let t0 = Instant::now();
    p.signal(sig);
    let status = p.wait_exit(Duration::from_secs(5));
    assert!(
        status.success(),
        "{} after {sig}: {status}\n{}",
        p.name,
        p.log_text()
    );
    eprintln!("{} stopped {:?} after {sig}", p.name, t0.elapsed());
}

#[test]
fn every_binary_stops_cleanly_on_sigterm_and_sigint() {
    let ort = ort_dylib();
    let dir = temp_dir("shutdown");
    write_model(&dir.join("models"), "pilot", 3);
    write_short_run_config(&dir);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let agent_ep = format!("tcp/127.0.0.1:{}", free_port());
    let (hport, pport) = (free_port(), free_port());
    let budget = 100_000u64;
    let serve = |name: &str, resume: bool| {
        let mut c = Command::new(bin("server"));
        c.env("ORT_DYLIB_PATH", &ort)
            .env("TETHER_ADMIN_PASSWORD", "a long enough password")
            .args(["serve", "--listen", &endpoint])
            .args(["--http", &format!("127.0.0.1:{hport}")])
            .args(["--portal", &format!("127.0.0.1:{pport}")]);
        hub_args(&mut c, &dir, budget);
        portal_data_args(&mut c, &dir);
        if resume {
            c.arg("--resume");
        }
        Proc::spawn(name, &mut c, &dir)
    };
    let mut server = serve("server", false);
    let limit = Duration::from_secs(120);
    wait_for("the server's model", limit, || {
        readyz(hport).filter(|r| r["models"]["pilot"]["version"] == 1)
    });
    wait_for_portal(pport);
    let mut worker = Proc::spawn(
        "worker",
        Command::new(bin("sim_worker"))
            .env("ORT_DYLIB_PATH", &ort)
            .args(["train", "--run", "dist", "--worker", "w1", "--seed", "1"])
            .args(["--batch", "32", "--connect", &endpoint])
            .arg("--report")
            .arg(dir.join("w1.json")),
        &dir,
    );
    let mut agent = Proc::spawn(
        "agent",
        Command::new(bin("robot_agent"))
            .args(["--robot", "r1", "--model", "pilot"])
            .args(["--connect", &endpoint, "--listen", &agent_ep]),
        &dir,
    );
    let mut body = Proc::spawn(
        "body",
        Command::new(bin("sim_worker"))
            .args(["body", "--robot", "r1", "--connect", &agent_ep])
            .args(["--period-ms", "100", "--max-steps", "100000"])
            .arg("--report")
            .arg(dir.join("body.json")),
        &dir,
    );
    wait_for("training updates", limit, || {
        readyz(hport).filter(|r| r["training"]["updates"].as_u64() > Some(50))
    });
    std::thread::sleep(Duration::from_secs(2));

    // The agent first: its last command is a stop, which the body executes.
    stops_cleanly(&mut agent, "INT");
    assert!(
        agent.log_text().contains("stopping"),
        "{}",
        agent.log_text()
    );
    std::thread::sleep(Duration::from_millis(500));
    stops_cleanly(&mut body, "TERM");
    let b = read_json(&dir.join("body.json"));
    assert!(b["stop"].as_u64().unwrap() >= 1, "{b}");
    assert!(
        b["policy"].as_u64().unwrap() + b["projected"].as_u64().unwrap() > 0,
        "{b}"
    );

    stops_cleanly(&mut worker, "TERM");
    let w = read_json(&dir.join("w1.json"));
    assert!(w["transitions_acked"].as_u64().unwrap() > 0, "{w}");

    // The server, portal and hub together; the run is saved part-way.
    stops_cleanly(&mut server, "TERM");
    assert!(
        http_get(pport, "/admin/login").is_none(),
        "the portal outlived its server"
    );
    let summary = read_json(&dir.join("run/summary.json"));
    let updates = summary["updates"].as_u64().unwrap();
    assert!(updates > 50 && updates < budget, "{summary}");
    assert!(dir.join("run/checkpoint/meta.json").exists());
    assert!(dir.join("run/model.onnx").exists());

    // `serve --train dist --resume` goes on from the checkpoint: its updates,
    // replay buffer, records and actor versions continue.
    let newest = |dir: &std::path::Path| {
        std::fs::read_dir(dir.join("models/dist"))
            .unwrap()
            .flatten()
            .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
            .max()
            .unwrap()
    };
    let (version0, env_steps0) = (newest(&dir), summary["env_steps"].as_u64().unwrap());
    let records0 = std::fs::read_to_string(dir.join("run/metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    let mut server = serve("server2", true);
    let mut worker = Proc::spawn(
        "worker2",
        Command::new(bin("sim_worker"))
            .env("ORT_DYLIB_PATH", &ort)
            .args(["train", "--run", "dist", "--worker", "w2", "--seed", "2"])
            .args(["--batch", "32", "--connect", &endpoint]),
        &dir,
    );
    let r = wait_for("the resumed run's updates", limit, || {
        readyz(hport).filter(|r| r["training"]["updates"].as_u64() > Some(updates + 60))
    });
    eprintln!("resumed: {}", r["training"]);
    stops_cleanly(&mut worker, "TERM");
    stops_cleanly(&mut server, "INT");
    let resumed = read_json(&dir.join("run/summary.json"));
    assert!(
        resumed["updates"].as_u64().unwrap() > updates + 60,
        "{resumed}"
    );
    assert!(
        resumed["env_steps"].as_u64().unwrap() > env_steps0,
        "{resumed}"
    );
    assert!(newest(&dir) > version0, "actor versions did not continue");
    // The transitions per worker count over the whole run: w1's, from before
    // the restart, are still there beside w2's.
    let by_worker = &resumed["transitions_by_worker"];
    assert_eq!(
        by_worker["w1"], summary["transitions_by_worker"]["w1"],
        "{resumed}"
    );
    assert!(by_worker["w2"].as_u64().unwrap() > 0, "{resumed}");
    let records = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap();
    assert!(records.lines().count() > records0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A server killed (SIGKILL) mid-run loses no transition it acknowledged:
/// the journal holds them, `--resume` replays those past the checkpoint, and
/// the batch in flight at the kill, sent again, is not stored twice.
#[test]
fn a_killed_server_loses_no_acknowledged_transition() {
    let ort = ort_dylib();
    let dir = temp_dir("journal");
    write_model(&dir.join("models"), "pilot", 3);
    std::fs::write(
        dir.join("train.toml"),
        "warmup_steps = 128\nlog_every = 25\ncheckpoint_every = 300\n[td3]\nbatch = 64\n",
    )
    .unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let hport = free_port();
    let serve = |name: &str, resume: bool| {
        let mut c = Command::new(bin("server"));
        c.env("ORT_DYLIB_PATH", &ort)
            .args(["serve", "--listen", &endpoint])
            .args(["--http", &format!("127.0.0.1:{hport}")]);
        hub_args(&mut c, &dir, 100_000);
        if resume {
            c.arg("--resume");
        }
        Proc::spawn(name, &mut c, &dir)
    };
    let limit = Duration::from_secs(120);
    let mut server = serve("server", false);
    let acks = dir.join("acks.jsonl");
    let mut worker = Proc::spawn(
        "worker",
        Command::new(bin("sim_worker"))
            .args(["train", "--run", "dist", "--worker", "w1", "--seed", "1"])
            .args(["--batch", "32", "--connect", &endpoint])
            .arg("--ack-log")
            .arg(&acks),
        &dir,
    );
    // Past a checkpoint (300 transitions), with more acknowledged since.
    wait_for("transitions past the first checkpoint", limit, || {
        (acknowledged(&acks) >= 500).then_some(())
    });
    server.kill();
    let before_kill = acknowledged(&acks);
    std::thread::sleep(Duration::from_secs(1));
    let mut server = serve("server2", true);
    wait_for("acknowledgements after the restart", limit, || {
        (acknowledged(&acks) >= before_kill + 200).then_some(())
    });
    stops_cleanly(&mut worker, "TERM");
    stops_cleanly(&mut server, "TERM");
    let acked = acknowledged(&acks);
    let meta = read_json(&dir.join("run/checkpoint/meta.json"));
    let stored = meta["extra"]["env_steps"].as_u64().unwrap();
    let log = server.log_text();
    let replay = log
        .lines()
        .find(|l| l.contains("journal records past the checkpoint"))
        .unwrap_or_else(|| panic!("the resumed server did not replay its journal:\n{log}"));
    eprintln!("acknowledged {acked} (before the kill {before_kill}), stored {stored}; {replay}");
    assert_eq!(
        stored, acked,
        "acknowledged transitions lost or stored twice"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
