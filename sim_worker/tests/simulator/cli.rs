//! The `sim_worker` binary as users run it: eval, bench, check-map, render.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sim_worker"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tether-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn eval_prints_table_one_and_writes_summary_signals_and_episodes() {
    let dir = tmp("eval");
    let summary = dir.join("summary.json");
    let out = bin()
        .args([
            "eval",
            "--planner",
            "dwa,teb",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--scenario",
            "corridor_person",
        ])
        .args([
            "--out",
            dir.to_str().unwrap(),
            "--summary-json",
            summary.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("Table I") && stdout.contains("Proximity") && stdout.contains("Stuck"),
        "{stdout}"
    );
    assert!(
        stdout.lines().any(|l| l.starts_with("dwa"))
            && stdout.lines().any(|l| l.starts_with("teb")),
        "{stdout}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let methods = doc["methods"].as_array().unwrap();
    assert_eq!(methods.len(), 2);
    for m in methods {
        for key in ["steps", "proximity_pct", "stuck_pct", "aborted", "rmse"] {
            assert!(m.get(key).is_some(), "summary lacks {key}: {m}");
        }
    }
    assert_eq!(methods[0]["method"], "dwa");
    assert!(methods[1]["steps_p"].is_number() || methods[1]["steps"].is_null());
    // One signals row per step of every episode, for both methods.
    let episodes = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    let signals = std::fs::read_to_string(dir.join("signals.jsonl")).unwrap();
    let total_steps: u64 = episodes
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["steps"]
                .as_u64()
                .unwrap()
        })
        .sum();
    assert_eq!(episodes.lines().count(), 4);
    assert_eq!(signals.lines().count() as u64, total_steps);
    let first: serde_json::Value = serde_json::from_str(signals.lines().next().unwrap()).unwrap();
    for key in [
        "min_range",
        "x",
        "y",
        "v",
        "w",
        "cmd_v",
        "cmd_w",
        "expert_v",
        "expert_w",
    ] {
        assert!(first.get(key).is_some(), "signal lacks {key}");
    }
    // CSV output too.
    let csv_dir = tmp("csv");
    let out = bin()
        .args([
            "eval",
            "--planner",
            "dwa",
            "--episodes",
            "1",
            "--scenario",
            "corridor_person",
            "--format",
            "csv",
        ])
        .args(["--out", csv_dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let csv = std::fs::read_to_string(csv_dir.join("signals.csv")).unwrap();
    assert!(csv.lines().next().unwrap().contains("min_range"));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&csv_dir).ok();
}

#[test]
fn bench_writes_its_figures_as_json() {
    let dir = tmp("bench");
    let json = dir.join("bench.json");
    let out = bin()
        .args([
            "bench",
            "--steps",
            "150",
            "--teb-calls",
            "10",
            "--json",
            json.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(v["control_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["teb"][0]["mean_ms"].as_f64().unwrap() > 0.0);
    assert!(v["teb"][0]["mean_classes"].as_f64().unwrap() >= 1.0);
    assert_eq!(v["pedestrians"], 14);
    assert_eq!(v["beams"], 720);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_exits_with_a_clear_message() {
    let dir = tmp("bad");
    let bad = dir.join("broken.toml");
    std::fs::write(&bad, "name = 3").unwrap();
    let out = bin()
        .args(["check-map", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("broken.toml") && err.starts_with("error:"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");

    let out = bin()
        .args(["eval", "--scenario", "nowhere", "--episodes", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("hallway_trash_can_person"));

    let cfg = dir.join("cfg.toml");
    std::fs::write(&cfg, "[episode]\nphysics_dt = -1.0\n").unwrap();
    let out = bin()
        .args(["eval", "--episodes", "1", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("physics_dt"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn check_map_and_render_work_on_shipped_maps() {
    let out = bin()
        .args([
            "check-map",
            concat!(env!("CARGO_MANIFEST_DIR"), "/../maps/hospital.toml"),
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("doorway_crossing"));
    let dir = tmp("render");
    let png = dir.join("ep.png");
    let out = bin()
        .args([
            "render",
            "--scenario",
            "doorway_crossing",
            "--out",
            png.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    std::fs::remove_dir_all(&dir).ok();
}
