//! Short seeded training runs on a small world and small networks: the
//! collector/learner loop is repeatable, truncation is not termination, the
//! warm-up noise is applied, a resumed run continues, every method trains as
//! recorded before the loop was shared with the hub, and bad configurations
//! are refused.

use learner::replay::ReplayBuffer;
use learner::{Method, TrainConfig, TrainError, TrainRequest, train};
use planners::PlannerKind;
use sim_worker::map::Map;
use sim_worker::world::Preset;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

fn map() -> Arc<Map> {
    static MAP: OnceLock<Arc<Map>> = OnceLock::new();
    MAP.get_or_init(|| Arc::new(Map::hospital())).clone()
}

/// Small networks in a small `tether-v1` world (the settings the goldens
/// were recorded with).
fn tiny() -> TrainConfig {
    let mut c = TrainConfig {
        warmup_steps: 100,
        buffer: 2000,
        sync_every: 10,
        policy_lag: 10,
        log_every: 20,
        checkpoint_every: 0,
        ..TrainConfig::preset(Preset::TetherV1)
    };
    c.td3.batch = 32;
    c.net.beams = 72;
    c.net.sectors = 12;
    c.net.conv_channels = [4, 4];
    c.net.scan_features = 8;
    c.net.gru_hidden = 8;
    c.net.embed = 4;
    c.net.hidden = [16, 16];
    c.world.lidar.beams = 72;
    c.world.crowd.count = 4;
    // Short episodes: most of them end in a timeout (a truncation).
    c.world.episode.max_steps = 40;
    c
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tether-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn run(
    method: Method,
    expert: PlannerKind,
    steps: u64,
    out: &Path,
    cfg: TrainConfig,
    resume: bool,
) -> Result<learner::run::TrainSummary, TrainError> {
    train(
        TrainRequest {
            method,
            expert,
            steps,
            seed: 7,
            out: out.to_path_buf(),
            resume,
            cfg,
            map: map(),
        },
        &mut |_, _| {},
    )
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap()
}

/// metrics.jsonl without the wall-clock fields.
fn metrics_without_timing(p: &Path) -> Vec<serde_json::Value> {
    learner::run::metrics_without_timing(p).unwrap()
}

#[test]
fn a_run_is_repeatable_and_monitors_the_certificate() {
    let (a, b) = (dir("rep-a"), dir("rep-b"));
    let sa = run(Method::Td3oe, PlannerKind::Dwa, 260, &a, tiny(), false).unwrap();
    let sb = run(Method::Td3oe, PlannerKind::Dwa, 260, &b, tiny(), false).unwrap();
    assert_eq!(sa.env_steps, 260);
    assert_eq!(sa.updates, 160, "one update per step after the warm-up");
    assert_eq!(sb.updates, 160);
    assert_eq!(
        read(&a.join("episodes.jsonl")),
        read(&b.join("episodes.jsonl"))
    );
    let (ma, mb) = (
        metrics_without_timing(&a.join("metrics.jsonl")),
        metrics_without_timing(&b.join("metrics.jsonl")),
    );
    assert_eq!(ma, mb);
    assert_eq!(ma.len(), 8, "one record every 20 updates");
    assert_eq!(
        std::fs::read(a.join("model.onnx")).unwrap(),
        std::fs::read(b.join("model.onnx")).unwrap()
    );
    // The monitoring record carries the certificate's quantities.
    let last = ma.last().unwrap();
    for k in [
        "lambda",
        "lambda_tilde",
        "lambda0",
        "deviation_mean",
        "deviation_max",
        "fraction_above_eps_max",
        "action_grad_mean",
        "action_grad_max",
        "g_max",
        "eps_max",
        "critic_loss",
        "actor_loss",
        "gradient_penalty",
    ] {
        assert!(
            last.get(k).and_then(|v| v.as_f64()).is_some(),
            "metrics lack {k}: {last}"
        );
    }
    assert!(last["lambda_tilde"].as_f64().unwrap() <= last["lambda0"].as_f64().unwrap() + 1e-12);
    // Another seed gives another run.
    let c = dir("rep-c");
    train(
        TrainRequest {
            method: Method::Td3oe,
            expert: PlannerKind::Dwa,
            steps: 260,
            seed: 8,
            out: c.clone(),
            resume: false,
            cfg: tiny(),
            map: map(),
        },
        &mut |_, _| {},
    )
    .unwrap();
    assert_ne!(
        read(&a.join("episodes.jsonl")),
        read(&c.join("episodes.jsonl"))
    );
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn truncation_is_stored_as_bootstrap_and_warmup_noise_is_applied() {
    let out = dir("trunc");
    let mut cfg = tiny();
    cfg.warmup_steps = 300;
    run(
        Method::Td3oe,
        PlannerKind::Dwa,
        300,
        &out,
        cfg.clone(),
        false,
    )
    .unwrap();
    let buf = ReplayBuffer::load(
        &artifacts::RunDir::new(&out).replay(),
        cfg.net.pooled_dim(),
        2,
    )
    .unwrap();
    assert_eq!(buf.len(), 300);
    let episodes: Vec<serde_json::Value> = read(&out.join("episodes.jsonl"))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let timeouts = episodes
        .iter()
        .filter(|e| e["outcome"] == "timeout")
        .count();
    let terminal = episodes.len() - timeouts;
    assert!(
        timeouts >= 3,
        "the 40-step cap should end several episodes: {episodes:?}"
    );
    let dones = (0..buf.len()).filter(|&i| buf.get(i).unwrap().3).count();
    assert_eq!(
        dones, terminal,
        "only goal/abort transitions are terminal; timeouts bootstrap"
    );
    // Warm-up actions are the expert's plus noise: (almost) never equal to it.
    let differ = (0..buf.len())
        .filter(|&i| {
            let (a, e, _, _) = buf.get(i).unwrap();
            (a[0] - e[0]).abs() > 1e-6 || (a[1] - e[1]).abs() > 1e-6
        })
        .count();
    assert!(
        differ > 290,
        "only {differ} of 300 warm-up actions were perturbed"
    );

    // With the noise switched off they are exactly the expert's.
    let quiet = dir("quiet");
    let mut cfg0 = cfg.clone();
    cfg0.warmup_noise = 0.0;
    run(Method::Td3oe, PlannerKind::Dwa, 120, &quiet, cfg0, false).unwrap();
    let buf = ReplayBuffer::load(
        &artifacts::RunDir::new(&quiet).replay(),
        cfg.net.pooled_dim(),
        2,
    )
    .unwrap();
    for i in 0..buf.len() {
        let (a, e, _, _) = buf.get(i).unwrap();
        assert_eq!([a[0], a[1]], e);
    }
    let _ = std::fs::remove_dir_all(out);
    let _ = std::fs::remove_dir_all(quiet);
}

#[test]
fn a_resumed_run_continues_where_it_stopped() {
    for method in [Method::Td3oe, Method::Residual] {
        resumed_run_continues(method);
    }
}

fn resumed_run_continues(method: Method) {
    let out = dir(&format!("resume-{}", method.name()));
    let first = run(method, PlannerKind::Dwa, 180, &out, tiny(), false).unwrap();
    assert_eq!(first.updates, 80);
    let second = run(method, PlannerKind::Dwa, 300, &out, tiny(), true).unwrap();
    assert_eq!(second.env_steps, 300);
    assert_eq!(
        second.updates, 200,
        "updates continue from the checkpoint's count"
    );
    let buf = ReplayBuffer::load(
        &artifacts::RunDir::new(&out).replay(),
        tiny().net.pooled_dim(),
        2,
    )
    .unwrap();
    assert_eq!(
        buf.len(),
        300,
        "the replay buffer was restored, not refilled"
    );
    let steps: Vec<u64> = read(&out.join("episodes.jsonl"))
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["env_step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert!(
        steps.windows(2).all(|w| w[0] < w[1]),
        "episode log continues: {steps:?}"
    );
    assert!(*steps.last().unwrap() > 180);
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn every_baseline_trains_and_exports() {
    for (method, expert) in [
        (Method::Td3, PlannerKind::Dwa),
        (Method::Residual, PlannerKind::Dwa),
        (Method::Applr, PlannerKind::Dwa),
        (Method::Td3oe, PlannerKind::Teb),
        (Method::Applr, PlannerKind::Teb),
    ] {
        let out = dir(&format!("{}-{}", method.name(), expert.name()));
        let s = run(method, expert, 160, &out, tiny(), false)
            .unwrap_or_else(|e| panic!("{method:?}: {e}"));
        assert_eq!(s.updates, 60);
        assert!(out.join("model.onnx").exists());
        let _ = std::fs::remove_dir_all(out);
    }
}

#[test]
fn bad_configurations_are_refused() {
    let out = dir("bad");
    let mut c = tiny();
    c.td3.eps_max = 0.0;
    let e = run(Method::Td3oe, PlannerKind::Dwa, 10, &out, c, false).unwrap_err();
    assert!(e.to_string().contains("eps_max must be > 0"), "{e}");
    let mut c = tiny();
    c.td3.g_max = -1.0;
    assert!(
        run(Method::Td3oe, PlannerKind::Dwa, 10, &out, c, false)
            .unwrap_err()
            .to_string()
            .contains("g_max")
    );
    let mut c = tiny();
    c.net.beams = 720; // the world's LiDAR has 72
    let e = run(Method::Td3oe, PlannerKind::Dwa, 10, &out, c, false).unwrap_err();
    assert!(e.to_string().contains("beams"), "{e}");
    // Finite, positive eps_max and g_max whose lambda0 overflows.
    let mut c = tiny();
    c.td3.eps_max = 1e300;
    c.td3.g_max = 1e-300;
    let e = run(Method::Td3oe, PlannerKind::Dwa, 10, &out, c, false).unwrap_err();
    assert!(e.to_string().contains("lambda0 = inf"), "{e}");
    let mut c = tiny();
    c.residual.rho = 0.0;
    let e = run(Method::Residual, PlannerKind::Dwa, 10, &out, c, false).unwrap_err();
    assert!(e.to_string().contains("rho must be > 0"), "{e}");
    let mut c = tiny();
    c.net.command_box = learner::nets::CommandBox::Symmetric(-2.0);
    let e = run(Method::Td3oe, PlannerKind::Dwa, 10, &out, c, false).unwrap_err();
    assert!(e.to_string().contains("command_box"), "{e}");
    let _ = std::fs::remove_dir_all(out);
}

/// A configuration file names its preset or starts from the paper's; an
/// unknown preset, key or value is refused by name; the world follows the
/// learner's preset unless it names its own.
#[test]
fn configuration_files_start_from_their_preset() {
    let parse = |t: &str| toml::from_str::<TrainConfig>(t);
    let c = parse("").unwrap();
    assert_eq!(c, TrainConfig::default());
    assert_eq!(c.preset, Preset::Paper);
    assert_eq!(c.td3, learner::agent::Td3OeConfig::paper());
    assert_eq!(c.net.encoders, learner::nets::Encoders::Separate);
    let v1 = parse("preset = \"tether-v1\"\n[td3]\nbatch = 64\n").unwrap();
    assert_eq!(v1.td3.batch, 64);
    assert_eq!(v1.td3.imitation, learner::td3oe::Imitation::SquaredNorm);
    assert_eq!(v1.world.preset, Preset::TetherV1, "the world follows");
    let mixed = parse("[world]\npreset = \"tether-v1\"\n").unwrap();
    assert_eq!(mixed.preset, Preset::Paper);
    assert_eq!(mixed.world.preset, Preset::TetherV1);
    let mixed = parse("preset = \"tether-v1\"\n[world]\npreset = \"paper\"\n").unwrap();
    assert_eq!(mixed.net.encoders, learner::nets::Encoders::Shared);
    assert_eq!(mixed.world.preset, Preset::Paper);
    let e = parse("preset = \"gazebo\"\n").unwrap_err().to_string();
    assert!(e.contains("unknown preset \"gazebo\""), "{e}");
    let e = parse("[td3]\nimitation = \"l1\"\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("imitation") || e.contains("l1"), "{e}");
    let e = parse("[net]\nencoders = \"some\"\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("some"), "{e}");
    let e = parse("warmup = 3\n").unwrap_err().to_string();
    assert!(e.contains("warmup"), "{e}");
    // A written configuration reads back as it was.
    for p in [Preset::Paper, Preset::TetherV1] {
        let c = TrainConfig::preset(p);
        let back = parse(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c, "{p:?}");
    }
    let sym = parse("[net]\ncommand_box = { symmetric = 1.5 }\n").unwrap();
    assert_eq!(
        sym.net.command_box,
        learner::nets::CommandBox::Symmetric(1.5)
    );
}

/// Every method's short run, and a resumed one, against recorded goldens
/// (`tests/golden/train_tiny.json`): episodes.jsonl to the bit (its SHA-256),
/// the metrics without wall-clock fields to a relative 1e-9. The exported
/// actor's SHA-256 is recorded, not compared: on this machine candle's CPU
/// matmul (Residual's and APPLR's networks) moves the last bit of a loss
/// from run to run under thread contention, and with it the weights' bytes,
/// while every episode stays the same. Re-record with `TETHER_GOLDEN=record`
/// only for a change meant to alter training.
#[test]
fn every_method_trains_as_recorded() {
    use sha2::{Digest, Sha256};
    let sha = |p: &Path| hex::encode(Sha256::digest(std::fs::read(p).unwrap()));
    let mut runs = serde_json::Map::new();
    let mut record = |name: String, out: &Path| {
        runs.insert(
            name,
            serde_json::json!({
                "metrics": metrics_without_timing(&out.join("metrics.jsonl")),
                "model_sha256": sha(&out.join("model.onnx")),
                "episodes_sha256": sha(&out.join("episodes.jsonl")),
            }),
        );
    };
    for (method, expert) in [
        (Method::Td3oe, PlannerKind::Dwa),
        (Method::Td3, PlannerKind::Dwa),
        (Method::Residual, PlannerKind::Dwa),
        (Method::Applr, PlannerKind::Dwa),
        (Method::Td3oe, PlannerKind::Teb),
        (Method::Applr, PlannerKind::Teb),
    ] {
        let out = dir(&format!("golden-{}-{}", method.name(), expert.name()));
        run(method, expert, 160, &out, tiny(), false).unwrap();
        record(format!("{}_{}", method.name(), expert.name()), &out);
        let _ = std::fs::remove_dir_all(out);
    }
    for method in [Method::Td3oe, Method::Residual] {
        let out = dir(&format!("golden-resume-{}", method.name()));
        run(method, PlannerKind::Dwa, 180, &out, tiny(), false).unwrap();
        run(method, PlannerKind::Dwa, 300, &out, tiny(), true).unwrap();
        record(format!("{}_dwa_resumed", method.name()), &out);
        let _ = std::fs::remove_dir_all(out);
    }
    let got = serde_json::Value::Object(runs);
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/train_tiny.json");
    if std::env::var("TETHER_GOLDEN").as_deref() == Ok("record") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_string_pretty(&got).unwrap() + "\n").unwrap();
        return;
    }
    let want: serde_json::Value = serde_json::from_str(&read(&path)).unwrap();
    for (name, w) in want.as_object().unwrap() {
        let g = &got[name];
        assert_eq!(
            g["episodes_sha256"], w["episodes_sha256"],
            "{name}: episodes differ from the recorded golden"
        );
        if let Some(at) = json_close(&g["metrics"], &w["metrics"], 1e-9) {
            panic!("{name}: metrics differ from the recorded golden at {at}");
        }
    }
    assert_eq!(
        got.as_object().unwrap().len(),
        want.as_object().unwrap().len()
    );
}

/// Where `a` and `b` differ (structure, strings, or numbers beyond a
/// relative `tol`), or None.
fn json_close(a: &serde_json::Value, b: &serde_json::Value, tol: f64) -> Option<String> {
    use serde_json::Value;
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64()?, y.as_f64()?);
            let ok = (x - y).abs() <= tol * x.abs().max(y.abs()).max(1e-300);
            (!ok).then(|| format!("{x} against {y}"))
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .find_map(|(i, (p, q))| json_close(p, q, tol).map(|at| format!("[{i}]: {at}"))),
        (Value::Object(x), Value::Object(y)) if x.len() == y.len() => {
            x.iter().find_map(|(k, p)| match y.get(k) {
                Some(q) => json_close(p, q, tol).map(|at| format!(".{k}: {at}")),
                None => Some(format!(".{k}: missing")),
            })
        }
        _ => (a != b).then(|| format!("{a} against {b}")),
    }
}
