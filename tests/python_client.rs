//! The protocol is language-neutral: examples/act_client.py (eclipse-zenoh from
//! PyPI, the struct module, no Tether code) gets a certified action from the
//! real server.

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
