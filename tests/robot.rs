//! The robot path with real processes on loopback: a simulated body, the robot
//! agent and the policy server. The agent publishes the server's certified
//! commands; when the server is killed it falls back to the expert's command
//! within one control period (the robot is never left without a command), and
//! returns to the policy when the server is back.

use std::process::Command;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use system_tests::*;

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

#[test]
fn the_agent_falls_back_to_the_expert_while_the_server_is_down() {
    let ort = ort_dylib();
    let dir = temp_dir("robot");
    write_model(&dir.join("models"), "pilot", 3);
    let server_ep = format!("tcp/127.0.0.1:{}", free_port());
    let agent_ep = format!("tcp/127.0.0.1:{}", free_port());
    let hport = free_port();
    let start_server = |name: &str| {
        Proc::spawn(
            name,
            Command::new(bin("server"))
                .env("ORT_DYLIB_PATH", &ort)
                .args(["serve", "--listen", &server_ep])
                .args(["--http", &format!("127.0.0.1:{hport}")])
                .arg("--models")
                .arg(dir.join("models")),
            &dir,
        )
    };
    let mut server = start_server("server1");
    wait_for(
        "the server to load the model",
        Duration::from_secs(60),
        || readyz(hport).filter(|r| r["models"]["pilot"]["version"] == 1),
    );
    let period_ms = 200u64;
    let _agent = Proc::spawn(
        "agent",
        Command::new(bin("robot_agent"))
            .args(["--robot", "r1", "--model", "pilot"])
            .args(["--connect", &server_ep, "--listen", &agent_ep])
            .args(["--deadline-ms", "60", "--stale-ms", "1000"]),
        &dir,
    );
    // The agent holds a liveliness token the server sees.
    wait_for("the robot to be alive", Duration::from_secs(30), || {
        readyz(hport).filter(|r| r["alive"]["robot"][0] == "r1")
    });
    let steps = 75u64;
    let mut body = Proc::spawn(
        "body",
        Command::new(bin("sim_worker"))
            .args(["body", "--robot", "r1", "--connect", &agent_ep])
            .args(["--period-ms", &period_ms.to_string()])
            .args(["--max-steps", &steps.to_string(), "--episodes", "5"])
            .arg("--report")
            .arg(dir.join("body.json")),
        &dir,
    );
    // ~5 s on the policy, ~4 s without a server, then the server again.
    std::thread::sleep(Duration::from_secs(5));
    server.kill();
    let killed = unix_ms();
    std::thread::sleep(Duration::from_secs(4));
    let restarted = unix_ms();
    let _server2 = start_server("server2");
    let status = body.wait_exit(Duration::from_secs(steps * period_ms / 1000 + 30));
    assert!(status.success(), "body: {}", body.log_text());
    let r = read_json(&dir.join("body.json"));
    let sources: Vec<&str> = r["sources"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    let times: Vec<u64> = r["step_unix_ms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_u64().unwrap())
        .collect();
    let line: String = sources.iter().map(|s| &s[..1]).collect();
    eprintln!("executed per step: {line}");
    assert_eq!(sources.len() as u64, steps);
    // Never without a command, never stopped: the sensors were fresh throughout.
    assert!(
        !sources.iter().any(|s| *s == "none" || *s == "stop"),
        "{line}"
    );
    let certified = |s: &&str| *s == "policy" || *s == "projected";
    let phase = |from: u64, to: u64| -> Vec<&str> {
        sources
            .iter()
            .zip(&times)
            .filter(|(_, t)| **t >= from && **t < to)
            .map(|(s, _)| *s)
            .collect()
    };
    let before = phase(0, killed);
    assert!(
        before.iter().filter(|s| certified(s)).count() >= 10,
        "{line}"
    );
    // Every step that started after the kill (one period of slack for the
    // step in flight) until the restart executed the expert's command.
    let down = phase(killed + period_ms, restarted);
    assert!(down.len() >= 10, "{line}");
    assert!(down.iter().all(|s| *s == "fallback"), "{line}");
    // Back on the policy once the server is up again.
    let tail = &sources[sources.len() - 5..];
    assert!(tail.iter().all(certified), "{line}");
    assert!(r["max_deviation"].as_f64().unwrap() <= 1.0 + 1e-6, "{r}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The agent's default guard is the radius the default learner certifies:
/// the robot does not refuse what the paper preset's card promises.
#[test]
fn the_agents_default_guard_is_the_certified_radius() {
    let td3 = learner::agent::Td3OeConfig::default();
    assert_eq!(robot_agent::DEFAULT_MAX_DEVIATION, td3.eps_max);
    assert_eq!(
        robot_agent::AgentConfig::new("r", "m").max_deviation,
        learner::td3oe::deviation_bound(td3.lambda0(), td3.g_max, td3.kappa())
    );
}
