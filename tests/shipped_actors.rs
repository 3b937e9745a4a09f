//! The actors and evaluations committed under docs/table1 are what they say:
//! every actor loads with its model card, and the first episodes of every
//! committed evaluation come out again, episode for episode, when
//! `sim_worker eval` runs the committed actors with the evaluation's seed
//! and its safety layer (off, `--no-shield`, for those recorded before it
//! existed). Every field a committed record has must come out the same; an
//! evaluation recorded before contacts were told apart lacks those fields,
//! and they are checked to be there now.

use std::path::{Path, PathBuf};
use std::process::Command;
use system_tests::*;

/// Episodes of each committed evaluation evaluated again.
const EPISODES: usize = 3;

fn docs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/table1")
}

fn jsonl(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn shipped_actors_carry_their_cards() {
    ort_dylib();
    let models = docs().join("models");
    let mut checked = 0;
    for entry in std::fs::read_dir(&models).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("onnx") {
            continue;
        }
        // NAME = METHOD_EXPERT[_VARIANT]_seedK, as the card says (a variant:
        // how it was trained, e.g. with the safety layer in the loop).
        let stem = path.file_stem().unwrap().to_str().unwrap().to_string();
        let (name, _) = stem
            .rsplit_once("_seed")
            .expect("METHOD_EXPERT[_VARIANT]_seedK");
        let mut parts = name.split('_');
        let (method, expert) = (parts.next().unwrap(), parts.next().unwrap_or(""));
        let card = sim_worker::policy::OnnxPolicy::load(
            &stem,
            &path,
            sim_worker::world::WorldConfig::default().observation_layout(),
        )
        .unwrap_or_else(|e| panic!("{stem}: {e}"))
        .card;
        assert_eq!(card.method, method, "{stem}");
        assert_eq!(card.expert.as_deref(), Some(expert), "{stem}");
        if method == "td3oe" {
            assert_eq!(
                card.eps_max,
                Some(learner::agent::Td3OeConfig::paper().eps_max),
                "{stem}: the paper preset's certified radius"
            );
        }
        assert_eq!(card.training_steps, Some(100_000), "{stem}");
        checked += 1;
    }
    assert!(checked >= 1, "no actor under {}", models.display());
}

#[test]
fn committed_evaluations_come_out_again() {
    let ort = ort_dylib();
    let evals = docs().join("evals");
    // Every evaluation's replay starts at once (each a one-thread process),
    // then each is compared: the cores share them.
    let mut running = Vec::new();
    for entry in std::fs::read_dir(&evals).unwrap() {
        let dir = entry.unwrap().path();
        if !dir.join("eval.json").exists() {
            continue;
        }
        let manifest: serde_json::Value = read_json(&dir.join("eval.json"));
        let baseline = manifest["baseline"].as_str().unwrap();
        // The layer's settings as the manifest records them, or none.
        let shield = match manifest.get("shield") {
            None => vec!["--no-shield".to_string()],
            Some(s) => vec![
                "--shield-margin".to_string(),
                s["margin"].to_string(),
                "--shield-dt".to_string(),
                s["dt"].to_string(),
                "--shield-margin-speed".to_string(),
                s["margin_speed"].to_string(),
                "--shield-floor".to_string(),
                s["floor"].to_string(),
            ],
        };
        let seed = manifest["seed"].as_u64().unwrap().to_string();
        let eval_name = dir.file_name().unwrap().to_string_lossy().to_string();
        let out = temp_dir(&format!("shipped-eval-{eval_name}"));
        let mut cmd = Command::new(bin("sim_worker"));
        cmd.env("ORT_DYLIB_PATH", &ort)
            .args([
                "eval",
                "--planner",
                baseline,
                "--seed",
                &seed,
                "--threads",
                "1",
            ])
            .args(["--episodes", &EPISODES.to_string()])
            .args(&shield)
            .arg("--out")
            .arg(&out);
        for m in manifest["methods"].as_array().unwrap() {
            if m["driver"] == "onnx" {
                let name = m["name"].as_str().unwrap();
                let model = docs().join("models").join(format!("{name}.onnx"));
                cmd.arg("--policy")
                    .arg(format!("{name}={}", model.display()));
            }
        }
        let child = cmd.stdout(std::process::Stdio::null()).spawn().unwrap();
        running.push((dir, manifest, out, child));
    }
    assert!(
        !running.is_empty(),
        "no evaluation under {}",
        evals.display()
    );
    for (dir, manifest, out, mut child) in running {
        let status = child.wait().unwrap();
        assert!(status.success(), "{}: eval failed", dir.display());
        let committed = jsonl(&dir.join("episodes.jsonl"));
        let again = jsonl(&out.join("episodes.jsonl"));
        assert_eq!(
            again.len(),
            EPISODES * manifest["methods"].as_array().unwrap().len()
        );
        for e in &again {
            let want = committed
                .iter()
                .find(|c| c["method"] == e["method"] && c["episode"] == e["episode"])
                .unwrap_or_else(|| panic!("{}: no committed {e}", dir.display()));
            for (k, v) in want.as_object().unwrap() {
                assert_eq!(
                    &e[k],
                    v,
                    "{}: {k} of {} episode {} differs",
                    dir.display(),
                    e["method"],
                    e["episode"]
                );
            }
            assert!(e["contacts_walker"].is_u64(), "contacts recorded: {e}");
        }
        let _ = std::fs::remove_dir_all(out);
    }
}
