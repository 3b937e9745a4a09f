//! The binary refuses bad arguments with a clear message, and runs (and stops
//! by itself) with no server and no robot around: it then holds the robot.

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
fn without_a_robot_it_publishes_stop_and_exits_when_asked() {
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
    assert!(err.contains("zero velocity: no expert command"), "{err}");
    assert!(err.contains("stopping:"), "{err}");
}
