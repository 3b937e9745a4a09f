//! Tether from Python. The protocol is language-neutral:
//! examples/act_client.py (eclipse-zenoh from PyPI, the struct module, no
//! Tether code) gets a certified action from the real server. The world is
//! too: the tether_sim extension (gym/) passes its pytest suite, held
//! against a real `sim_worker eval`.

use std::process::Command;
use std::time::Duration;
use system_tests::*;

#[test]
fn the_python_example_gets_a_certified_action() {
    let ort = ort_dylib();
    let python = std::env::var("TETHER_PYTHON").expect("TETHER_PYTHON (use bash scripts/test.sh)");
    let dir = temp_dir("python");
    write_model(&dir.join("models"), "rl_oe", 4);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let hport = free_port();
    let _server = Proc::spawn(
        "server",
        Command::new(bin("server"))
            .env("ORT_DYLIB_PATH", &ort)
            .args([
                "serve",
                "--listen",
                &ep,
                "--http",
                &format!("127.0.0.1:{hport}"),
            ])
            .arg("--models")
            .arg(dir.join("models")),
        &dir,
    );
    wait_for("the model to be served", Duration::from_secs(60), || {
        readyz(hport).filter(|r| r["models"]["rl_oe"]["version"] == 1)
    });
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/act_client.py");
    let out = Command::new(&python)
        .arg(example)
        .args(["--connect", &ep, "--model", "rl_oe"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("'certified'"), "{stdout}");
    assert!(stdout.contains("'model': 'rl_oe'"), "{stdout}");
    // And an unknown model is an error reply the client reports.
    let out = Command::new(&python)
        .arg(example)
        .args(["--connect", &ep, "--model", "nope"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("'error': 404"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `server bench-act` runs every party as its own process: the bare zenoh
/// echo, Tether's server and the Python reference (server/src/bench/act_peer.py),
/// each answering every query of one sequential and one concurrent phase with
/// a decodable reply; the server's CPU per act is measured from its threads.
#[test]
fn the_act_benchmark_runs_every_party_and_every_reply_decodes() {
    let ort = ort_dylib();
    let python = std::env::var("TETHER_PYTHON").expect("TETHER_PYTHON (use bash scripts/test.sh)");
    let dir = temp_dir("bench-act");
    write_model(&dir.join("models"), "bench", 5);
    let out = Command::new(bin("server"))
        .env("ORT_DYLIB_PATH", &ort)
        .env("TETHER_PYTHON", &python)
        .args(["bench-act", "--queries", "60", "--clients", "3"])
        .arg("--model")
        .arg(dir.join("models/bench/1/model.onnx"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(stdout.lines().last().expect("a JSON line")).unwrap();
    let phases = json["phases"].as_array().unwrap();
    let seen: Vec<(String, u64)> = phases
        .iter()
        .map(|p| {
            (
                p["name"].as_str().unwrap().to_string(),
                p["clients"].as_u64().unwrap(),
            )
        })
        .collect();
    let want = [
        ("bare get", 1),
        ("bare 1 scan", 1),
        ("tether", 1),
        ("python", 1),
        ("tether", 3),
        ("python", 3),
        ("bare get", 3),
        ("bare 1 scan", 3),
    ];
    assert_eq!(
        seen,
        want.map(|(n, k)| (n.to_string(), k)).to_vec(),
        "{stdout}"
    );
    for p in phases {
        assert_eq!(p["errors"], 0, "{p}");
        assert_eq!(p["latency"]["n"], 60, "{p}");
        let cpu = p["server_cpu_us"].as_f64().unwrap();
        assert!(cpu > 0.0 && cpu.is_finite(), "{p}");
        let steal = &p["steal_pct"];
        assert!(
            steal.is_null() || (0.0..=100.0).contains(&steal.as_f64().unwrap()),
            "{p}"
        );
    }
    // Tether's server reports its batches; 60 queries were run in some.
    assert!(phases[2]["mean_batch"].as_f64().unwrap() >= 1.0);
    // Header, id, an empty robot name, the observation, expert, velocity.
    assert_eq!(json["query_bytes"], 11_578);
    // Three of the four 720-beam scans fewer.
    assert_eq!(json["newest_scan_query_bytes"], 11_578 - 3 * 720 * 4);
    assert!(json["per_core_vs_python"].as_f64().unwrap() > 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// gym/tests/test_env.py against the extension this test build made
/// (`target/<profile>/deps/lib_core.so`, staged beside the Python package as
/// `tether_sim/_core.abi3.so`, so the tests never import a stale build):
/// Gymnasium's checker, bad input, the vector environment against
/// Gymnasium's SyncVectorEnv, and expert rollouts against this `sim_worker
/// eval`. maturin's packaging of the same crate is checked by its source
/// distribution, which needs no second build.
#[test]
fn the_gymnasium_environment_passes_its_python_tests() {
    let python = std::env::var("TETHER_PYTHON").expect("TETHER_PYTHON (use bash scripts/test.sh)");
    let dir = temp_dir("gym");
    let gym = concat!(env!("CARGO_MANIFEST_DIR"), "/../gym");
    let package = dir.join("site/tether_sim");
    std::fs::create_dir_all(&package).unwrap();
    std::fs::copy(
        format!("{gym}/python/tether_sim/__init__.py"),
        package.join("__init__.py"),
    )
    .unwrap();
    // cargo test builds the crate's cdylib beside the test executables.
    let exe = std::env::current_exe().unwrap();
    let built = exe.with_file_name("lib_core.so");
    assert!(
        built.exists(),
        "{} is missing: run the tests with `bash scripts/test.sh` (cargo test --workspace builds it)",
        built.display()
    );
    std::fs::copy(&built, package.join("_core.abi3.so")).unwrap();
    let eval = dir.join("eval");
    let out = Command::new(bin("sim_worker"))
        .args(["eval", "--planner", "dwa", "--episodes", "3", "--seed", "1"])
        .arg("--out")
        .arg(&eval)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "sim_worker eval: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = Command::new(&python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(format!("{gym}/tests"))
        .env("PYTHONPATH", dir.join("site"))
        .env("TETHER_EVAL_DIR", &eval)
        .current_dir(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "pytest gym/tests:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains(" passed"), "{stdout}");
    assert!(!stdout.contains("skipped"), "{stdout}");
    // The wheel's packaging: maturin reads the crate and the Python package.
    let maturin = std::path::Path::new(&python).with_file_name("maturin");
    let out = Command::new(&maturin)
        .args(["sdist", "-m"])
        .arg(format!("{gym}/Cargo.toml"))
        .arg("--out")
        .arg(dir.join("sdist"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "maturin sdist: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sdist = std::fs::read_dir(dir.join("sdist"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().ends_with(".tar.gz"))
        .expect("a source distribution");
    let listing = Command::new("tar").arg("tzf").arg(&sdist).output().unwrap();
    let listing = String::from_utf8_lossy(&listing.stdout);
    for want in [
        "python/tether_sim/__init__.py",
        "gym/src/lib.rs",
        "pyproject.toml",
    ] {
        assert!(
            listing.contains(want),
            "{want} not in the sdist:\n{listing}"
        );
    }
}
