//! Helpers for the end-to-end tests: find the workspace's binaries, run them as
//! child processes that die with the test, free loopback ports, bounded waits,
//! and a minimal HTTP GET for the server's /readyz.
//!
//! The binaries are the ones `cargo test --workspace` builds next to the test
//! executables (server, sim_worker and robot_agent all have integration tests,
//! so cargo builds their binaries before running any test).

pub mod netns;

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// `target/<profile>/<name>`, found from this executable's path (a test in
/// `target/<profile>/deps/`, or a binary of this crate beside the others).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    let mut dir = exe.parent().expect("target/<profile>");
    if dir.file_name().is_some_and(|n| n == "deps") {
        dir = dir.parent().expect("target/<profile>");
    }
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is missing: run the tests with `bash scripts/test.sh` (cargo test --workspace builds it)",
        p.display()
    );
    p
}

pub fn ort_dylib() -> String {
    let ort = std::env::var("ORT_DYLIB_PATH").unwrap_or_default();
    assert!(
        std::path::Path::new(&ort).exists(),
        "ORT_DYLIB_PATH must name libonnxruntime.so (use bash scripts/test.sh)"
    );
    ort
}

/// A child process killed (SIGKILL) when dropped; stderr goes to a log file
/// that a failing test prints.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn spawn(name: &str, cmd: &mut Command, dir: &std::path::Path) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let f = std::fs::File::create(&log).expect("log file");
        let child = cmd
            .stdout(Stdio::null())
            .stderr(Stdio::from(f))
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc {
            name: name.into(),
            child,
            log,
        }
    }

    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Sends `sig` ("TERM", "INT", ...) to the process.
    pub fn signal(&self, sig: &str) {
        let status = Command::new("kill")
            .args([&format!("-{sig}"), &self.child.id().to_string()])
            .status()
            .expect("kill(1)");
        assert!(status.success(), "kill -{sig} {}", self.name);
    }

    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Wait (bounded) for the process to exit by itself.
    pub fn wait_exit(&mut self, limit: Duration) -> ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return s;
            }
            if t0.elapsed() > limit {
                panic!(
                    "{} did not exit within {} s; its log:\n{}",
                    self.name,
                    limit.as_secs(),
                    self.log_text()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A fresh directory under the system temp dir.
pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tether-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Poll `f` every 100 ms until it returns Some, at most `limit`.
pub fn wait_for<T>(what: &str, limit: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            t0.elapsed() < limit,
            "timed out after {} s waiting for {what}",
            limit.as_secs()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// GET http://127.0.0.1:port/path: (status, body), or None if nobody answers.
/// Hand-written: a test needs one request, not an HTTP client crate.
pub fn http_get(port: u16, path: &str) -> Option<(u16, String)> {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut buf = String::new();
    s.read_to_string(&mut buf).ok()?;
    let status = buf.split_whitespace().nth(1)?.parse().ok()?;
    let body = buf.split_once("\r\n\r\n").map(|(_, b)| b.to_string())?;
    Some((status, body))
}

/// `server portal` on 127.0.0.1:`port` with its SQLite file and videos in `dir`
/// and the given admin password (add arguments, then spawn).
pub fn portal_command(dir: &std::path::Path, port: u16, password: &str) -> Command {
    portal_command_on(dir, &format!("127.0.0.1:{port}"), password)
}

/// `server portal` listening on `listen` (any address), as [`portal_command`].
pub fn portal_command_on(dir: &std::path::Path, listen: &str, password: &str) -> Command {
    let mut cmd = Command::new(bin("server"));
    cmd.args(["portal", "--listen", listen]);
    portal_data_args(&mut cmd, dir).env("TETHER_ADMIN_PASSWORD", password);
    cmd
}

/// The portal's data in `dir`: its SQLite file, videos, runs and models.
pub fn portal_data_args<'c>(cmd: &'c mut Command, dir: &std::path::Path) -> &'c mut Command {
    cmd.arg("--database")
        .arg(format!("sqlite://{}", dir.join("portal.db").display()))
        .arg("--media")
        .arg(dir.join("media"))
        .arg("--runs")
        .arg(dir.join("runs"))
        .arg("--models-dir")
        .arg(dir.join("models"))
}

/// Waits until the portal on `port` serves its login page.
pub fn wait_for_portal(port: u16) {
    wait_for("the portal", Duration::from_secs(30), || {
        http_get(port, "/admin/login").filter(|(s, _)| *s == 200)
    });
}

/// A JSON file a binary wrote (a report, a summary).
pub fn read_json(path: &std::path::Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Writes `dir/train.toml`: a short run's learner settings (small warm-up,
/// frequent monitoring) for [`hub_args`].
pub fn write_short_run_config(dir: &std::path::Path) {
    std::fs::write(
        dir.join("train.toml"),
        "warmup_steps = 128\nlog_every = 25\n[td3]\nbatch = 64\n",
    )
    .unwrap();
}

/// `serve`'s arguments for a distributed TD3+OE run `dist` against DWA of
/// `updates` updates in `dir` (models in `dir/models`, the run in `dir/run`,
/// an actor version every 40 updates).
pub fn hub_args<'c>(cmd: &'c mut Command, dir: &std::path::Path, updates: u64) -> &'c mut Command {
    cmd.arg("--models")
        .arg(dir.join("models"))
        .args(["--train", "dist", "--method", "td3oe", "--expert", "dwa"])
        .args(["--updates", &updates.to_string(), "--publish-every", "40"])
        .arg("--config")
        .arg(dir.join("train.toml"))
        .arg("--out")
        .arg(dir.join("run"))
}

/// /readyz as JSON (any status), None while the server is not up.
pub fn readyz(port: u16) -> Option<serde_json::Value> {
    let (_, body) = http_get(port, "/readyz")?;
    serde_json::from_str(&body).ok()
}

/// Write an untrained default-size TD3+OE actor as `models/NAME/1/model.onnx`.
pub fn write_model(models: &std::path::Path, name: &str, seed: u64) {
    use learner::agent::{Td3Oe, Td3OeConfig};
    use learner::nets::NetConfig;
    let agent = Td3Oe::new(Td3OeConfig::default(), NetConfig::default(), seed).unwrap();
    artifacts::ModelRepository::new(models)
        .store(name, 1, &agent.export_onnx("td3oe", "dwa", 1).unwrap(), 0)
        .unwrap();
}

/// Transitions a worker's acknowledgement log (`sim_worker train --ack-log`)
/// says the server took (a line cut short by a kill counts nothing).
pub fn acknowledged(log: &std::path::Path) -> u64 {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["accepted"].as_u64())
        .sum()
}
