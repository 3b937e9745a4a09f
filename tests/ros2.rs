//! The agent on a ROS 2 robot, with real processes on loopback:
//! - a Python process plays the robot as rmw_zenoh puts it on zenoh
//!   (tests/ros2_robot.py: eclipse-zenoh and rosbags, no Tether code); the
//!   agent's certified Twists on cmd_vel stay within eps_max of Nav2's
//!   cmd_vel_nav (its plan in the map frame, brought into odom through /tf),
//!   become cmd_vel_nav itself when the server is killed, and
//!   the robot's bad inputs are refused and counted without a panic; the ROS
//!   graph shows the agent's node and publisher;
//! - the simulated body plays a Nav2 robot (`sim_worker body --ros2`) and the
//!   agent drives it on the policy.

use std::process::Command;
use std::time::Duration;
use system_tests::*;

fn start_server(dir: &std::path::Path, ep: &str, hport: u16) -> Proc {
    let p = Proc::spawn(
        "server",
        Command::new(bin("server"))
            .env("ORT_DYLIB_PATH", ort_dylib())
            .args(["serve", "--listen", ep])
            .args(["--http", &format!("127.0.0.1:{hport}")])
            .arg("--models")
            .arg(dir.join("models")),
        dir,
    );
    wait_for(
        "the server to load the model",
        Duration::from_secs(60),
        || readyz(hport).filter(|r| r["models"]["pilot"]["version"] == 1),
    );
    p
}

fn ros_agent(dir: &std::path::Path, server_ep: &str, ros: &[&str]) -> Proc {
    Proc::spawn(
        "agent",
        Command::new(bin("robot_agent"))
            .args(["--robot", "r1", "--model", "pilot", "--ros2"])
            .args(["--connect", server_ep])
            .args(["--deadline-ms", "60", "--stale-ms", "1000"])
            .args(ros),
        dir,
    )
}

fn hypot(a: &serde_json::Value, b: &serde_json::Value) -> f64 {
    let f = |v: &serde_json::Value, i: usize| v[i].as_f64().unwrap();
    (f(a, 0) - f(b, 0)).hypot(f(a, 1) - f(b, 1))
}

#[test]
fn a_python_ros2_robot_gets_certified_twists_and_the_expert_when_the_server_dies() {
    let python = std::env::var("TETHER_PYTHON").expect("TETHER_PYTHON (use bash scripts/test.sh)");
    let dir = temp_dir("ros2_python");
    write_model(&dir.join("models"), "pilot", 3);
    let server_ep = format!("tcp/127.0.0.1:{}", free_port());
    let robot_ep = format!("tcp/127.0.0.1:{}", free_port());
    let hport = free_port();
    let mut server = start_server(&dir, &server_ep, hport);
    let seconds = 14.0;
    let mut robot = Proc::spawn(
        "robot",
        Command::new(&python)
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/ros2_robot.py"))
            .args(["--listen", &robot_ep, "--seconds", &seconds.to_string()])
            .arg("--out")
            .arg(dir.join("robot.json")),
        &dir,
    );
    let _agent = ros_agent(&dir, &server_ep, &["--ros-connect", &robot_ep]);
    std::thread::sleep(Duration::from_secs(8));
    server.kill();
    let killed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64;
    let status = robot.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "robot: {}", robot.log_text());
    let r = read_json(&dir.join("robot.json"));
    let steps = r["steps"].as_array().unwrap();
    let line: String = steps
        .iter()
        .map(|s| {
            if s["cmd"].is_null() {
                '.'
            } else if hypot(&s["cmd"], &serde_json::json!([0.0, 0.0])) == 0.0 {
                's'
            } else if hypot(&s["cmd"], &s["expert"]) < 1e-9 {
                'e'
            } else {
                'p'
            }
        })
        .collect();
    eprintln!("per step (. none, s stop, e expert, p policy): {line}");
    let first = line.find(|c| c != '.').expect("a command at all");
    assert!(first < 30, "the agent took {first} steps to answer: {line}");
    // From the first answer on, every step got its command within the period.
    let missed = line[first..].matches('.').count();
    assert!(missed <= 3, "{missed} steps without a command: {line}");
    // Every command within eps_max of its expert (or the agent's stop), with
    // rmw_zenoh's attachment.
    for s in steps.iter().filter(|s| !s["cmd"].is_null()) {
        let zero = hypot(&s["cmd"], &serde_json::json!([0.0, 0.0])) == 0.0;
        assert!(zero || hypot(&s["cmd"], &s["expert"]) <= 1.0 + 1e-6, "{s}");
        assert_eq!(s["attachment"], true, "{s}");
    }
    let at = |s: &serde_json::Value| s["unix_ms"].as_u64().unwrap();
    let before: String = steps
        .iter()
        .zip(line.chars())
        .filter(|(s, _)| at(s) < killed)
        .map(|(_, c)| c)
        .collect();
    assert!(
        before.matches('p').count() >= 20,
        "policy before the kill: {line}"
    );
    let after: String = steps
        .iter()
        .zip(line.chars())
        .filter(|(s, _)| at(s) > killed + 200)
        .map(|(_, c)| c)
        .collect();
    assert!(after.len() >= 20, "{line}");
    assert!(
        after.chars().all(|c| c == 'e' || c == '.'),
        "after the kill only the expert: {after}"
    );
    // The bad inputs were refused and counted; the agent's diagnostics show
    // the fallback, and, once the robot's planner went quiet at its end, the
    // stop.
    let d = &r["diagnostics"];
    let n = |k: &str| d[k].as_str().unwrap_or("0").parse::<u64>().unwrap();
    eprintln!("diagnostics: {d}");
    assert!(n("bad_scan") >= 2, "{d}");
    assert!(n("bad_cdr") >= 1, "{d}");
    assert!(n("wrong_type_hash") >= 1, "{d}");
    assert!(n("no_attachment") >= 1, "{d}");
    // Every plan (in the map frame) came through the map -> odom transform.
    assert_eq!(n("plan_frame"), 0, "{d}");
    assert!(n("fallback") >= 20, "{d}");
    assert_eq!(d["mode"], "stop", "{d}");
    assert_eq!(d["level"], 2, "{d}");
    assert!(
        d["message"].as_str().unwrap().contains("no expert command"),
        "{d}"
    );
    // The ROS graph has the agent's node, its subscription and publisher.
    let graph: Vec<&str> = r["graph"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g.as_str().unwrap())
        .collect();
    let has = |frag: &str| graph.iter().any(|g| g.contains(frag));
    assert!(has("/NN/%/%/tether_agent"), "{graph:?}");
    assert!(
        has("/MP/%/%/tether_agent/%cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45"),
        "{graph:?}"
    );
    assert!(
        has("/MS/%/%/tether_agent/%scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1"),
        "{graph:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_simulated_body_plays_a_nav2_robot_and_the_agent_drives_it() {
    let dir = temp_dir("ros2_body");
    write_model(&dir.join("models"), "pilot", 3);
    let server_ep = format!("tcp/127.0.0.1:{}", free_port());
    let ros_ep = format!("tcp/127.0.0.1:{}", free_port());
    let hport = free_port();
    let _server = start_server(&dir, &server_ep, hport);
    let _agent = ros_agent(
        &dir,
        &server_ep,
        &["--ros-listen", &ros_ep, "--ros-namespace", "/robot1"],
    );
    wait_for("the robot to be alive", Duration::from_secs(30), || {
        readyz(hport).filter(|r| r["alive"]["robot"][0] == "r1")
    });
    let steps = 40u64;
    let mut body = Proc::spawn(
        "body",
        Command::new(bin("sim_worker"))
            .args(["body", "--ros2", "--ros-namespace", "/robot1"])
            .args(["--connect", &ros_ep, "--period-ms", "200"])
            .args(["--max-steps", &steps.to_string(), "--episodes", "5"])
            .arg("--report")
            .arg(dir.join("body.json")),
        &dir,
    );
    let status = body.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "body: {}", body.log_text());
    let r = read_json(&dir.join("body.json"));
    eprintln!("{}", r["agent_diagnostics"]);
    assert_eq!(r["steps"], steps);
    // A command for every step but the first (before the agent's session
    // reached the body's), each inside the trust region and the limits.
    assert!(r["none"].as_u64().unwrap() <= 1, "{r}");
    assert_eq!(
        r["ros"].as_u64().unwrap() + r["none"].as_u64().unwrap(),
        steps
    );
    assert_eq!(r["ros_malformed"], 0);
    assert_eq!(r["outside_limits"], 0);
    assert!(r["max_deviation"].as_f64().unwrap() <= 1.0 + 1e-6, "{r}");
    // And the agent's own count (its diagnostics come once a second, so
    // the last few steps are not in it): the policy's certified commands
    // drove the robot, never the fallback.
    let d = &r["agent_diagnostics"];
    let n = |k: &str| d[k].as_str().unwrap().parse::<u64>().unwrap();
    assert!(n("policy") + n("projected") >= steps - 7, "{d}");
    assert_eq!(n("fallback") + n("stop"), 0, "{d}");
    assert_eq!(n("bad_sensor_messages"), 0, "{d}");
    let _ = std::fs::remove_dir_all(&dir);
}
