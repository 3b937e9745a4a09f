//! Goldens: what a short seeded `server train` run and a seeded 20-episode
//! `sim_worker eval --planner dwa,teb` produce, bit for bit, held against
//! files recorded from an earlier build (`tests/golden/*.json`). A change that
//! alters training or evaluation, however slightly, fails here; a change that
//! means to alter them re-records with `TETHER_GOLDEN=record` and says why.
//!
//! Compared exactly: every metrics record without its wall-clock fields, the
//! SHA-256 of the exported ONNX actor and of episodes.jsonl; the evaluation's
//! summary (every Table I figure) and the SHA-256 of its episodes.jsonl and
//! signals.jsonl. The evaluation runs with the safety layer off
//! (`--no-shield`): what it records since the golden was (contacts by kind
//! and fault, the metrics' definitions) is checked to be there and left out
//! of the comparison, so the recorded golden holds the rest bit for bit.

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;
use system_tests::*;

fn golden_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(name)
}

fn sha256_file(p: &Path) -> String {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    hex::encode(Sha256::digest(&bytes))
}

/// Records `value` as the golden when `TETHER_GOLDEN=record`; otherwise
/// compares with the recorded one, naming the first field that differs.
fn check_golden(name: &str, value: serde_json::Value) {
    let path = golden_path(name);
    if std::env::var("TETHER_GOLDEN").as_deref() == Ok("record") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_string_pretty(&value).unwrap() + "\n").unwrap();
        eprintln!("recorded {}", path.display());
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (record it with TETHER_GOLDEN=record)",
            path.display()
        )
    });
    let want: serde_json::Value = serde_json::from_str(&text).unwrap();
    if let Some(diff) = first_difference(&want, &value, String::new()) {
        panic!("{name} differs from the golden at {diff}");
    }
}

fn first_difference(a: &serde_json::Value, b: &serde_json::Value, at: String) -> Option<String> {
    use serde_json::Value::*;
    match (a, b) {
        (Object(x), Object(y)) => {
            for k in x.keys().chain(y.keys()) {
                match (x.get(k), y.get(k)) {
                    (Some(p), Some(q)) => {
                        if let Some(d) = first_difference(p, q, format!("{at}.{k}")) {
                            return Some(d);
                        }
                    }
                    (p, q) => return Some(format!("{at}.{k}: golden {p:?}, now {q:?}")),
                }
            }
            None
        }
        (Array(x), Array(y)) => {
            if x.len() != y.len() {
                return Some(format!("{at}: golden {} items, now {}", x.len(), y.len()));
            }
            x.iter()
                .zip(y)
                .enumerate()
                .find_map(|(i, (p, q))| first_difference(p, q, format!("{at}[{i}]")))
        }
        _ if a == b => None,
        _ => Some(format!("{at}: golden {a}, now {b}")),
    }
}

/// metrics.jsonl without the wall-clock fields.
fn metrics_without_timing(p: &Path) -> Vec<serde_json::Value> {
    learner::run::metrics_without_timing(p).unwrap()
}

/// `server train` of TD3+OE against DWA with the `tether-v1` learner and
/// world (the settings the goldens were recorded with, before the paper
/// presets): 1000 noisy-expert warm-up steps, then 300 updates, a record
/// every 50.
#[test]
fn a_short_seeded_training_run_is_unchanged() {
    let dir = temp_dir("golden-train");
    std::fs::write(
        dir.join("train.toml"),
        "preset = \"tether-v1\"\nwarmup_steps = 1000\nlog_every = 50\ncheckpoint_every = 0\n",
    )
    .unwrap();
    let out = dir.join("run");
    let status = Command::new(bin("server"))
        .args(["train", "--method", "td3oe", "--expert", "dwa"])
        .args(["--steps", "1300", "--seed", "1"])
        .arg("--config")
        .arg(dir.join("train.toml"))
        .arg("--out")
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "server train failed: {status}");
    let metrics = metrics_without_timing(&out.join("metrics.jsonl"));
    assert_eq!(metrics.len(), 6, "a record every 50 of the 300 updates");
    check_golden(
        "train_td3oe_dwa.json",
        serde_json::json!({
            "command": "server train --method td3oe --expert dwa --steps 1300 --seed 1 \
                        --config (warmup_steps = 1000, log_every = 50, checkpoint_every = 0)",
            "metrics": metrics,
            "model_sha256": sha256_file(&out.join("model.onnx")),
            "episodes_sha256": sha256_file(&out.join("episodes.jsonl")),
        }),
    );
    let _ = std::fs::remove_dir_all(dir);
}

/// Fields an evaluation's records carry that the golden predates: each
/// episode line's contact counts (its last fields), the summary's contacts
/// per method and its definitions.
const CONTACT_FIELDS: [&str; 5] = [
    "contacts_walker",
    "contacts_wheelchair",
    "contacts_static",
    "at_fault_contacts",
    "at_fault_people",
];

/// episodes.jsonl without its trailing contact fields, after checking that
/// every line has them.
fn episodes_as_recorded(p: &Path) -> Vec<u8> {
    let text = std::fs::read_to_string(p).unwrap();
    let mut out = String::new();
    for line in text.lines() {
        let at = line
            .find(&format!(",\"{}\":", CONTACT_FIELDS[0]))
            .unwrap_or_else(|| panic!("an episode without its contacts: {line}"));
        let tail = &line[at..];
        for f in CONTACT_FIELDS {
            assert!(tail.contains(&format!("\"{f}\":")), "{f} in {tail}");
        }
        out.push_str(&line[..at]);
        out.push_str("}\n");
    }
    out.into_bytes()
}

/// The summary without what the golden predates (checked to be there).
fn summary_as_recorded(mut s: serde_json::Value) -> serde_json::Value {
    let o = s.as_object_mut().unwrap();
    assert!(
        o.remove("definitions").is_some(),
        "the summary's definitions"
    );
    for m in o["methods"].as_array_mut().unwrap() {
        let c = m.as_object_mut().unwrap().remove("contacts");
        assert!(c.is_some_and(|c| c["people"].is_u64()), "contacts in {m}");
    }
    s
}

/// `sim_worker eval --planner dwa,teb --episodes 20 --seed 1 --no-shield` in
/// the `tether-v1` world.
#[test]
fn a_seeded_evaluation_of_the_planners_is_unchanged() {
    let dir = temp_dir("golden-eval");
    let out = dir.join("eval");
    let summary = dir.join("summary.json");
    std::fs::write(dir.join("world.toml"), "preset = \"tether-v1\"\n").unwrap();
    let status = Command::new(bin("sim_worker"))
        .args([
            "eval",
            "--planner",
            "dwa,teb",
            "--episodes",
            "20",
            "--seed",
            "1",
            "--no-shield",
        ])
        .arg("--config")
        .arg(dir.join("world.toml"))
        .arg("--out")
        .arg(&out)
        .arg("--summary-json")
        .arg(&summary)
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "sim_worker eval failed: {status}");
    let summary = summary_as_recorded(read_json(&summary));
    check_golden(
        "eval_dwa_teb.json",
        serde_json::json!({
            "command": "sim_worker eval --planner dwa,teb --episodes 20 --seed 1",
            "summary": summary,
            "episodes_sha256": hex::encode(Sha256::digest(episodes_as_recorded(&out.join("episodes.jsonl")))),
            "signals_sha256": sha256_file(&out.join("signals.jsonl")),
        }),
    );
    let _ = std::fs::remove_dir_all(dir);
}
