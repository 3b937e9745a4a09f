//! Evaluation suites (`conditions/*.toml`, `sim_worker eval --suite`): the
//! transfer suite loads with every condition what it says; a bad suite, a
//! bad overlay or an unknown condition is refused by name; a suite run
//! writes one evaluation per condition and the transfer table.

use sim_worker::Map;
use sim_worker::suite::{Suite, SuiteError, SuiteRecord};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tether-suite-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `sim_worker eval --planner dwa --episodes 1 --suite SUITE FLAGS --out
/// OUT`, which must fail: its stderr.
fn refused_suite_run(suite: &Path, flags: &[&str], out: &Path) -> String {
    let r = Command::new(env!("CARGO_BIN_EXE_sim_worker"))
        .args(["eval", "--planner", "dwa", "--episodes", "1", "--suite"])
        .arg(suite)
        .args(flags)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(!r.status.success(), "{flags:?} ran");
    String::from_utf8_lossy(&r.stderr).into_owned()
}

fn hospital() -> Arc<Map> {
    Arc::new(Map::hospital())
}

#[test]
fn the_transfer_suite_loads_every_condition_as_it_says() {
    let path = repo().join("conditions/transfer.toml");
    let suite = Suite::load(&path, &toml::Table::new(), hospital()).unwrap();
    let names: Vec<&str> = suite
        .conditions
        .iter()
        .map(|c| c.info.name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "in_distribution",
            "held_out_building",
            "lidar_noise",
            "scanner_270",
            "latency",
            "low_acceleration",
            "odometry_drift",
            "dense_fast_crowd"
        ]
    );
    let by = |n: &str| suite.conditions.iter().find(|c| c.info.name == n).unwrap();
    let paper = sim_worker::world::WorldConfig::default();
    assert_eq!(by("in_distribution").world, paper);
    assert_eq!(by("in_distribution").map.name, "hospital");
    assert_eq!(by("held_out_building").map.name, "clinic");
    assert_eq!(by("held_out_building").world, paper);
    let l = &by("lidar_noise").world.lidar;
    assert_eq!(
        (
            l.noise_std,
            l.dropout_prob,
            l.spurious_prob,
            l.spurious_max_range
        ),
        (0.03, 0.05, 0.002, 1.0)
    );
    let sc = by("scanner_270").world.lidar.scanner.unwrap();
    assert_eq!((sc.fov_deg, sc.beams), (270.0, 1440));
    assert_eq!(by("latency").world.base.command_delay_periods, 1);
    let r = &by("low_acceleration").world.robot;
    assert_eq!(
        (r.acc_v, r.acc_w),
        (paper.robot.acc_v / 2.0, paper.robot.acc_w / 2.0)
    );
    assert!(by("odometry_drift").world.base.drifts());
    let c = &by("dense_fast_crowd").world.crowd;
    assert_eq!(c.count, 24);
    assert!(c.walker_speed[0] >= paper.crowd.walker_speed[1]);
    // Each overlay changes only what it names: the rest is the paper's.
    let mut noisy = by("lidar_noise").world.clone();
    noisy.lidar = paper.lidar.clone();
    assert_eq!(noisy, paper);
    // Over another base configuration, the overlays merge over it.
    let base: toml::Table = toml::from_str("[crowd]\ncount = 5\n").unwrap();
    let suite = Suite::load(&path, &base, hospital()).unwrap();
    assert_eq!(suite.conditions[0].world.crowd.count, 5);
    let lat = suite
        .conditions
        .iter()
        .find(|c| c.info.name == "latency")
        .unwrap();
    assert_eq!(lat.world.crowd.count, 5);
}

fn suite_err(dir: &Path, suite: &str) -> SuiteError {
    let p = dir.join("suite.toml");
    std::fs::write(&p, suite).unwrap();
    Suite::load(&p, &toml::Table::new(), hospital()).unwrap_err()
}

#[test]
fn bad_suites_and_unknown_conditions_are_refused_by_name() {
    let dir = tmp("bad");
    std::fs::write(dir.join("typo.toml"), "[lidar]\nnoise = 0.1\n").unwrap();
    std::fs::write(dir.join("wild.toml"), "[lidar]\ndropout_prob = 2.0\n").unwrap();
    let cond = |name: &str, extra: &str| {
        format!("[[condition]]\nname = \"{name}\"\ndescription = \"d\"\n{extra}\n")
    };
    let ok = format!("reference = \"a\"\n{}{}", cond("a", ""), cond("b", ""));
    let cases: Vec<(String, &str)> = vec![
        (format!("{ok}colour = 1\n"), "colour"),
        (format!("reference = \"z\"\n{}", cond("a", "")), "\"z\""),
        (
            format!("reference = \"a\"\n{}{}", cond("a", ""), cond("a", "")),
            "twice",
        ),
        (format!("reference = \"a\"\n{}", cond("a b", "")), "\"a b\""),
        (
            format!("reference = \"a\"\n{}", cond("a", "map = \"nowhere.toml\"")),
            "condition a: map",
        ),
        (
            format!(
                "reference = \"a\"\n{}",
                cond("a", "world = [\"missing.toml\"]")
            ),
            "missing.toml",
        ),
        (
            format!(
                "reference = \"a\"\n{}",
                cond("a", "world = [\"typo.toml\"]")
            ),
            "condition a",
        ),
        (
            format!(
                "reference = \"a\"\n{}",
                cond("a", "world = [\"wild.toml\"]")
            ),
            "condition a",
        ),
        (
            format!("reference = \"a\"\n{}", cond("a", "weather = \"rain\"")),
            "weather",
        ),
        (
            "reference = \"a\"\ncondition = []\n".into(),
            "no conditions",
        ),
    ];
    for (text, want) in cases {
        let e = suite_err(&dir, &text);
        let chain = format!("{:#}", anyhow::Error::new(e));
        assert!(chain.contains(want), "{want}: {chain}");
    }
    // The overlay's own error is in the chain: the key, the bad value.
    let e = suite_err(
        &dir,
        &format!(
            "reference = \"a\"\n{}",
            cond("a", "world = [\"typo.toml\"]")
        ),
    );
    assert!(format!("{:#}", anyhow::Error::new(e)).contains("noise"));
    let e = suite_err(
        &dir,
        &format!(
            "reference = \"a\"\n{}",
            cond("a", "world = [\"wild.toml\"]")
        ),
    );
    assert!(format!("{:#}", anyhow::Error::new(e)).contains("dropout_prob"));
    // An unknown condition asked for is refused with the suite's names.
    std::fs::write(dir.join("suite.toml"), &ok).unwrap();
    let mut s = Suite::load(&dir.join("suite.toml"), &toml::Table::new(), hospital()).unwrap();
    let e = s.select(&["c".into()]).unwrap_err().to_string();
    assert!(e.contains("\"c\"") && e.contains("a, b"), "{e}");
    s.select(&["b".into()]).unwrap();
    assert_eq!(s.conditions.len(), 2);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_suite_run_writes_an_evaluation_per_condition_and_the_transfer_table() {
    let dir = tmp("run");
    std::fs::write(
        dir.join("suite.toml"),
        format!(
            "reference = \"as_trained\"\n\
             [[condition]]\nname = \"as_trained\"\ndescription = \"nothing changed\"\n\
             [[condition]]\nname = \"late\"\ndescription = \"one period late\"\nworld = [\"{}\"]\n",
            repo().join("conditions/latency.toml").display()
        ),
    )
    .unwrap();
    let out = dir.join("out");
    let run = Command::new(env!("CARGO_BIN_EXE_sim_worker"))
        .args(["eval", "--planner", "dwa", "--episodes", "2", "--seed", "3"])
        .args(["--pedestrians", "2", "--suite"])
        .arg(dir.join("suite.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("== condition late: one period late"),
        "{stdout}"
    );
    assert!(stdout.contains("Transfer table"), "{stdout}");
    let record = SuiteRecord::read(&out).unwrap();
    assert_eq!(record.reference, "as_trained");
    for c in ["as_trained", "late"] {
        let eps = std::fs::read_to_string(out.join(c).join("episodes.jsonl")).unwrap();
        assert_eq!(eps.lines().count(), 2, "{c}");
    }
    let md = std::fs::read_to_string(out.join("transfer.md")).unwrap();
    assert!(
        md.contains("### late") && md.contains("paired t-tests"),
        "{md}"
    );
    assert!(md.contains("| dwa | 0 | 2 |"), "{md}");
    // The table again from the files, and an unknown condition refused.
    let again = Command::new(env!("CARGO_BIN_EXE_sim_worker"))
        .arg("transfer")
        .arg(&out)
        .output()
        .unwrap();
    assert!(again.status.success());
    let suite = dir.join("suite.toml");
    let stderr = refused_suite_run(&suite, &["--condition", "fog"], &dir.join("refused"));
    assert!(
        stderr.contains("\"fog\"") && stderr.contains("as_trained, late"),
        "{stderr}"
    );
    // A focus that is not a method is refused before anything runs.
    let stderr = refused_suite_run(&suite, &["--focus", "ppo"], &dir.join("refused"));
    assert!(
        stderr.contains("\"ppo\"") && stderr.contains("dwa"),
        "{stderr}"
    );
    assert!(
        !dir.join("refused").join("as_trained").exists(),
        "nothing ran"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_of_some_conditions_adds_to_the_suites_record() {
    let dir = tmp("subset");
    let overlay = |f: &str| repo().join("conditions").join(f).display().to_string();
    std::fs::write(
        dir.join("suite.toml"),
        format!(
            "reference = \"as_trained\"\n\
             [[condition]]\nname = \"as_trained\"\ndescription = \"nothing changed\"\n\
             [[condition]]\nname = \"late\"\ndescription = \"late\"\nworld = [\"{}\"]\n\
             [[condition]]\nname = \"slow\"\ndescription = \"slow\"\nworld = [\"{}\"]\n",
            overlay("latency.toml"),
            overlay("low_acceleration.toml")
        ),
    )
    .unwrap();
    let out = dir.join("out");
    let run = |only: &str| {
        let r = Command::new(env!("CARGO_BIN_EXE_sim_worker"))
            .args(["eval", "--planner", "dwa", "--episodes", "1", "--seed", "4"])
            .args(["--pedestrians", "1", "--suite"])
            .arg(dir.join("suite.toml"))
            .args(["--condition", only, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        SuiteRecord::read(&out)
            .unwrap()
            .conditions
            .into_iter()
            .map(|c| c.name)
            .collect::<Vec<_>>()
    };
    assert_eq!(run("slow"), ["as_trained", "slow"]);
    assert_eq!(
        run("late"),
        ["as_trained", "late", "slow"],
        "in the suite's order"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
