//! Distributed training with real processes on loopback: a server hosting a
//! TD3+OE run and two sim workers. Both feed the learner; one is killed
//! (SIGKILL) mid-run and training goes on with the other; a third joins late,
//! gets the current actor and contributes; at the run's update budget the
//! server saves the run and exits by itself.

use std::process::Command;
use std::time::Duration;
use system_tests::*;

fn by_worker(r: &serde_json::Value, w: &str) -> u64 {
    r["training"]["transitions_by_worker"][w]
        .as_u64()
        .unwrap_or(0)
}

fn updates(r: &serde_json::Value) -> u64 {
    r["training"]["updates"].as_u64().unwrap_or(0)
}

fn alive_workers(r: &serde_json::Value) -> Vec<String> {
    r["alive"]["worker"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn training_goes_on_when_a_worker_dies() {
    let ort = ort_dylib();
    let dir = temp_dir("training");
    // A short run: small warm-up, frequent actor versions and monitoring.
    write_short_run_config(&dir);
    let zport = free_port();
    let hport = free_port();
    let endpoint = format!("tcp/127.0.0.1:{zport}");
    let total_updates = 600u64;
    let mut cmd = Command::new(bin("server"));
    cmd.env("ORT_DYLIB_PATH", &ort)
        .args(["serve", "--listen", &endpoint])
        .args(["--http", &format!("127.0.0.1:{hport}")])
        .args(["--queue-batches", "2"]);
    let mut server = Proc::spawn("server", hub_args(&mut cmd, &dir, total_updates), &dir);
    let worker = |name: &str, seed: &str| {
        Proc::spawn(
            name,
            Command::new(bin("sim_worker"))
                .env("ORT_DYLIB_PATH", &ort)
                .args(["train", "--run", "dist", "--worker", name, "--seed", seed])
                .args(["--batch", "32", "--connect", &endpoint])
                .arg("--report")
                .arg(dir.join(format!("{name}.json"))),
            &dir,
        )
    };
    let mut a = worker("wa", "1");
    let mut b = worker("wb", "2");
    let limit = Duration::from_secs(240);

    // Both workers feed the learner, and it trains.
    let r = wait_for(
        "both workers' transitions and a first update",
        limit,
        || {
            let r = readyz(hport)?;
            (by_worker(&r, "wa") > 0 && by_worker(&r, "wb") > 0 && updates(&r) > 0).then_some(r)
        },
    );
    assert_eq!(alive_workers(&r), ["wa", "wb"], "{r}");
    assert!(updates(&r) < total_updates, "the run ended too early: {r}");

    // Kill one worker mid-run.
    b.kill();
    let at_kill = readyz(hport).expect("server up");
    let (u0, a0, b0) = (
        updates(&at_kill),
        by_worker(&at_kill, "wa"),
        by_worker(&at_kill, "wb"),
    );
    eprintln!("killed wb at {u0} updates (wa sent {a0}, wb {b0})");
    // Its liveliness token goes, training goes on with the other.
    let r = wait_for("training to progress after the kill", limit, || {
        let r = readyz(hport)?;
        (updates(&r) >= u0 + 40 && by_worker(&r, "wa") > a0 && alive_workers(&r) == ["wa"])
            .then_some(r)
    });
    // Only what wb had sent before it died (at most the queue, 2 batches of
    // 32, and one query in flight) can still reach the learner.
    assert!(
        by_worker(&r, "wb") <= b0 + 96,
        "a dead worker sent transitions: {r}"
    );
    assert!(r["training"]["actor_version"].as_u64().unwrap() >= 1, "{r}");

    // A worker joining late gets the current actor (a get on the actor key)
    // and its transitions are taken.
    let mut c = Proc::spawn(
        "wc",
        Command::new(bin("sim_worker"))
            .env("ORT_DYLIB_PATH", &ort)
            .args(["train", "--run", "dist", "--worker", "wc", "--seed", "3"])
            .args(["--batch", "32", "--max-steps", "64", "--connect", &endpoint])
            .arg("--report")
            .arg(dir.join("wc.json")),
        &dir,
    );
    let status = c.wait_exit(limit);
    assert!(status.success(), "wc: {}", c.log_text());
    let wc = read_json(&dir.join("wc.json"));
    assert!(wc["actor_versions_seen"].as_u64().unwrap() >= 1, "{wc}");
    assert_eq!(wc["transitions_acked"].as_u64(), Some(64), "{wc}");
    // The hub's line is published; it never holds more workers than sent.
    let (_, metrics) = http_get(hport, "/metrics").expect("metrics");
    let waiting = metrics
        .lines()
        .find_map(|l| l.strip_prefix("tether_transition_workers_waiting "))
        .unwrap_or_else(|| panic!("no waiting-line gauge in\n{metrics}"));
    assert!(
        waiting.trim().parse::<u64>().is_ok_and(|n| n <= 3),
        "{waiting}"
    );

    // The run finishes by itself; the server saves it and exits cleanly.
    let status = server.wait_exit(limit);
    assert!(status.success(), "server: {status}\n{}", server.log_text());
    let summary = read_json(&dir.join("run/summary.json"));
    assert_eq!(
        summary["updates"].as_u64(),
        Some(total_updates),
        "{summary}"
    );
    let wb = summary["transitions_by_worker"]["wb"].as_u64().unwrap();
    assert!(wb > 0 && wb <= b0 + 96, "{summary}");
    assert!(dir.join("run/model.onnx").exists());
    let metrics = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert!(last["deviation_mean"].as_f64().is_some(), "{last}");
    // Actor versions went into the model repository (the last few kept).
    assert!(
        std::fs::read_dir(dir.join("models/dist"))
            .unwrap()
            .flatten()
            .any(|e| e.path().join("model.onnx").exists())
    );
    // The run store indexes the hub's run as one fed over zenoh, with every
    // monitoring record and its model.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let url = format!("sqlite://{}", dir.join("runs.db").display());
        let store = server::runs::RunStore::connect(&url).await.unwrap();
        let r = server::runs::index_root(&store, &dir, None).await.unwrap();
        assert!(r.problems.is_empty(), "{r:?}");
        let run = store.run("run").await.unwrap().expect("the run is indexed");
        assert_eq!(
            (run.kind.as_str(), run.source.as_str(), run.method.as_str()),
            ("train", "zenoh", "td3oe")
        );
        assert_eq!(run.finished, 1);
        assert_eq!(
            store.metrics("run").await.unwrap().len(),
            metrics.lines().count()
        );
        assert_eq!(store.models("run").await.unwrap().len(), 1);
        store.close().await;
    });

    // The surviving worker learns that the run is over and stops by itself.
    let status = a.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "wa: {status}\n{}", a.log_text());
    let report = read_json(&dir.join("wa.json"));
    assert_eq!(report["finished_by_server"], true, "{report}");
    assert!(
        report["actor_versions_seen"].as_u64().unwrap() >= 1,
        "{report}"
    );
    // Every transition the learner acknowledged is in the run (and its replay buffer).
    assert_eq!(
        report["transitions_acked"].as_u64(),
        summary["transitions_by_worker"]["wa"].as_u64(),
        "{report} vs {summary}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
