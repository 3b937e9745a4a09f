//! The binary refuses bad arguments with a clear message, and runs (and stops
//! by itself) with no server and no robot around: it then has nothing to
//! stop, and publishes no command before its robot's first message.

use std::process::Command;

#[test]
fn bad_names_are_refused() {
    let out = Command::new(env!("CARGO_BIN_EXE_robot_agent"))
        .args(["--model", "a/b"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("names are 1-64 characters"), "{err}");
}

#[test]
fn without_a_robot_it_commands_nothing_and_exits_when_asked() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let out = Command::new(env!("CARGO_BIN_EXE_robot_agent"))
        .args([
            "--model",
            "m",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
        ])
        .args(["--stale-ms", "200", "--duration-s", "1.5"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    // Seven stale periods without a robot: no watchdog stop (the unit tests
    // have the robot that speaks and then loses its planner).
    assert!(!err.contains("zero velocity"), "{err}");
    assert!(
        err.contains("stopping: 0 policy, 0 projected, 0 fallback, 0 stop"),
        "{err}"
    );
}

#[test]
fn bad_ros_arguments_are_refused_before_anything_starts() {
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_robot_agent"))
            .args(["--model", "m", "--ros2", "--duration-s", "0.1"])
            .args(args)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let err = run(&["--ros-namespace", "/robot 1"]);
    assert!(err.contains("ROS name"), "{err}");
    let err = run(&["--cmd-topic", "~/cmd_vel"]);
    assert!(err.contains("private names"), "{err}");
    let err = run(&["--ros-node", "1agent"]);
    assert!(err.contains("--ros-node"), "{err}");
    // rmw_zenoh's links are plain TCP: off loopback only when asked.
    let err = run(&["--ros-connect", "tcp/192.0.2.1:7447"]);
    assert!(err.contains("ROS session"), "{err}");
}
