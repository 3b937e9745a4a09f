//! What the ROS 2 path costs, against Tether's own robot messages, measured
//! in one run side by side:
//!
//! 1. **End to end**: the simulated body at `--period-ms` (10 Hz by default)
//!    drives the agent and the policy server (the shipped RL+OE actor), once
//!    on Tether's robot keys and once as a Nav2 robot (`--ros2`: LaserScan,
//!    Odometry, Path and Twist in CDR on rmw_zenoh's keys), in alternating
//!    rounds. The figure is the time from the body's last publication of a
//!    step (the expert's command) to the command's arrival, percentiles
//!    over every step, beside the control period.
//! 2. **The agent's own work per step**, in this process, through the
//!    agent's code: Tether's binary messages into its decision core, against
//!    the ROS ones through the ROS adapter (attachment and hash checks, CDR
//!    decoding, the LaserScan resampled to 720 beams, the waypoint chosen
//!    from a 60-point plan, the Twist encoded).
//!
//! A command, not a test: `cargo build -p server -p sim_worker -p
//! robot_agent -p system_tests --bins`, `source scripts/venv.sh`, then
//! `target/debug/bench_ros2` (a `--release` build of all four works the same
//! way). Processes are on loopback and stop with it.

use clap::Parser;
use protocol::waypoint::WaypointRule;
use protocol::{CommandSource, Message};
use robot_agent::ros2::adapter::{Input, RosAgent, RosConfig};
use robot_agent::{Agent, AgentConfig};
use ros2_wire::keys::Attachment;
use ros2_wire::msgs::{LaserScan, Odometry, Path, PoseStamped, Quaternion, RosMessage, Twist};
use ros2_wire::nav2::{Interface, Topics};
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};
use system_tests::*;

#[derive(Parser)]
#[command(about = "The ROS 2 path's cost against Tether's robot messages")]
struct Args {
    #[arg(long, default_value_t = 100)]
    period_ms: u64,
    /// Steps per round and mode.
    #[arg(long, default_value_t = 300)]
    steps: u64,
    #[arg(long, default_value_t = 2)]
    rounds: usize,
    /// In-process iterations of the per-step work.
    #[arg(long, default_value_t = 20000)]
    iterations: usize,
    #[arg(long, default_value = server::quickstart::SHIPPED_ACTOR)]
    model: PathBuf,
}

fn pct(v: &mut [u64], p: f64) -> f64 {
    v.sort_unstable();
    if v.is_empty() {
        return f64::NAN;
    }
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i] as f64
}

fn round(dir: &std::path::Path, server_ep: &str, ros: bool, a: &Args, tag: &str) -> Vec<u64> {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut agent_cmd = Command::new(bin("robot_agent"));
    agent_cmd
        .args(["--robot", "r1", "--model", "pilot", "--connect", server_ep])
        .args(["--deadline-ms", &(a.period_ms * 6 / 10).to_string()]);
    if ros {
        agent_cmd.args(["--ros2", "--ros-listen", &ep]);
    } else {
        agent_cmd.args(["--listen", &ep]);
    }
    let _agent = Proc::spawn(&format!("agent_{tag}"), &mut agent_cmd, dir);
    std::thread::sleep(Duration::from_secs(2));
    let report = dir.join(format!("body_{tag}.json"));
    let mut body_cmd = Command::new(bin("sim_worker"));
    body_cmd
        .args([
            "body",
            "--robot",
            "r1",
            "--connect",
            &ep,
            "--period-ms",
            &a.period_ms.to_string(),
        ])
        .args(["--max-steps", &a.steps.to_string(), "--episodes", "100"])
        .arg("--report")
        .arg(&report);
    if ros {
        body_cmd.arg("--ros2");
    }
    let mut body = Proc::spawn(&format!("body_{tag}"), &mut body_cmd, dir);
    let st = body.wait_exit(Duration::from_millis(a.steps * a.period_ms * 3 + 30_000));
    assert!(st.success(), "{}", body.log_text());
    let r = read_json(&report);
    let none = r["none"].as_u64().unwrap();
    eprintln!("{tag}: {} steps, {} without a command", r["steps"], none);
    r["command_latency_us"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

/// One step's messages as a robot publishes them (a 720-beam scan,
/// odometry, a waypoint or a 60-point plan, the expert's command) through
/// the agent's own code: Tether's messages decoded into [`Agent`], the ROS
/// ones through [`RosAgent`] (attachment and hash checks, CDR, the scan
/// resampled, the waypoint chosen), then the command encoded. The plan comes
/// every step here (Nav2 sends it at 1 Hz): an upper bound.
fn per_step_work(iterations: usize) -> (f64, f64) {
    let ranges: Vec<f32> = (0..720).map(|i| 0.5 + (i % 37) as f32 * 0.1).collect();
    let encode = |m: Message| m.encode().expect("a valid message");
    let expert = protocol::Twist {
        seq: 1,
        stamp_us: 0,
        v: 0.5,
        w: 0.1,
        source: CommandSource::Planner,
        reason: String::new(),
    };
    let tether_msgs = [
        encode(Message::Scan(protocol::Scan {
            seq: 1,
            stamp_us: 0,
            range_max: 3.5,
            ranges: ranges.clone(),
        })),
        encode(Message::Odometry(protocol::Odometry {
            seq: 1,
            stamp_us: 0,
            pose: [1.0, 0.0, 0.3],
            velocity: [0.5, 0.1],
        })),
        encode(Message::Waypoint(protocol::Waypoint {
            seq: 1,
            stamp_us: 0,
            position: [4.0, 2.0],
        })),
        encode(Message::Twist(expert.clone())),
    ];
    let n = ranges.len();
    let inc = std::f32::consts::TAU / n as f32;
    let scan = LaserScan {
        angle_min: -std::f32::consts::PI,
        angle_max: -std::f32::consts::PI + (n as f32 - 1.0) * inc,
        angle_increment: inc,
        range_max: 3.5,
        ranges,
        ..Default::default()
    }
    .to_cdr();
    let mut odom = Odometry::default();
    odom.pose.pose.position.x = 1.0;
    odom.pose.pose.orientation = Quaternion::yaw(0.3);
    let odom = odom.to_cdr();
    let plan = Path {
        poses: (0..60)
            .map(|i| {
                let mut p = PoseStamped::default();
                p.pose.position.x = 1.0 + 0.1 * i as f64;
                p
            })
            .collect(),
        ..Default::default()
    }
    .to_cdr();
    let twist = Twist::planar(0.5, 0.1).to_cdr();
    let att = Attachment {
        sequence: 1,
        timestamp_ns: 0,
        gid: [1; 16],
    }
    .encode();
    let now = Duration::from_millis(1);

    let mut agent = Agent::new(AgentConfig::new("r1", "m"));
    let t = Instant::now();
    let mut sink = 0usize;
    for _ in 0..iterations {
        for m in &tether_msgs {
            match Message::decode(m) {
                Ok(Message::Scan(s)) => agent.on_scan(s, now).expect("720 beams"),
                Ok(Message::Odometry(o)) => agent.on_odometry(o, now),
                Ok(Message::Waypoint(w)) => agent.on_waypoint(w.position, now),
                Ok(Message::Twist(e)) => sink += e.seq as usize,
                other => panic!("the benchmark's own messages decode: {other:?}"),
            }
        }
        sink += encode(Message::Twist(expert.clone())).len();
    }
    let tether = t.elapsed().as_secs_f64() * 1e6 / iterations as f64;

    let iface = Interface::new(0, "/", &Topics::default(), false).expect("Nav2's names");
    let mut ros = RosAgent::new(
        Agent::new(AgentConfig::new("r1", "m")),
        RosConfig {
            interface: iface.clone(),
            rule: WaypointRule::PAPER,
            plan_stale_after: Duration::from_secs(3),
            base_frame: "base_link".into(),
            hardware_id: "r1".into(),
        },
    );
    let keys = [
        (Input::Scan, iface.scan_key(), &scan),
        (Input::Odometry, iface.odom_key(), &odom),
        (Input::Plan, iface.plan_key(), &plan),
    ];
    let expert_key = iface.expert_key();
    let t = Instant::now();
    for _ in 0..iterations {
        for (input, key, payload) in &keys {
            ros.on_sensor(*input, key, payload, Some(&att), now)
                .expect("the benchmark's own samples are good");
        }
        let e = ros
            .on_expert(&expert_key, &twist, Some(&att), now)
            .expect("a good expert command");
        sink += ros.command(&e, ros2_wire::msgs::Time::default()).len();
    }
    let ros_us = t.elapsed().as_secs_f64() * 1e6 / iterations as f64;
    std::hint::black_box(sink);
    (tether, ros_us)
}

fn main() {
    let a = Args::parse();
    let dir = temp_dir("bench_ros2");
    let models = dir.join("models/pilot/1");
    std::fs::create_dir_all(&models).expect("models");
    std::fs::copy(&a.model, models.join("model.onnx")).expect("the model");
    let server_ep = format!("tcp/127.0.0.1:{}", free_port());
    let hport = free_port();
    let _server = Proc::spawn(
        "server",
        Command::new(bin("server"))
            .env("ORT_DYLIB_PATH", ort_dylib())
            .args(["serve", "--listen", &server_ep])
            .args(["--http", &format!("127.0.0.1:{hport}")])
            .arg("--models")
            .arg(dir.join("models")),
        &dir,
    );
    wait_for(
        "the server to load the model",
        Duration::from_secs(60),
        || readyz(hport).filter(|r| r["models"]["pilot"]["version"] == 1),
    );
    let (mut tether, mut ros) = (Vec::new(), Vec::new());
    for k in 0..a.rounds {
        tether.extend(round(&dir, &server_ep, false, &a, &format!("tether{k}")));
        ros.extend(round(&dir, &server_ep, true, &a, &format!("ros{k}")));
    }
    let (tw, rw) = per_step_work(a.iterations);
    println!(
        "command latency, body's last publication to the command's arrival (µs), {} steps per mode at a {} ms period:",
        tether.len().min(ros.len()),
        a.period_ms
    );
    println!("| path | p50 | p90 | p99 | max |");
    println!("|---|---|---|---|---|");
    let row = |name: &str, v: &mut Vec<u64>| -> [f64; 4] {
        let q = [pct(v, 0.5), pct(v, 0.9), pct(v, 0.99), pct(v, 1.0)];
        println!(
            "| {name} | {:.0} | {:.0} | {:.0} | {:.0} |",
            q[0], q[1], q[2], q[3]
        );
        q
    };
    let t = row("Tether's robot keys", &mut tether);
    let r = row("ROS 2 (rmw_zenoh CDR)", &mut ros);
    println!(
        "| ROS − Tether | {:+.0} | {:+.0} | {:+.0} | |",
        r[0] - t[0],
        r[1] - t[1],
        r[2] - t[2]
    );
    println!(
        "the agent's per-step work in one process (its own code: decode, checks, resample, waypoint, encode), {} iterations: Tether {tw:.1} µs, ROS {rw:.1} µs, ROS − Tether {:+.1} µs",
        a.iterations,
        rw - tw
    );
    println!(
        "p99 within the {} ms period: Tether {}, ROS {}",
        a.period_ms,
        t[2] < (a.period_ms * 1000) as f64,
        r[2] < (a.period_ms * 1000) as f64
    );
    let _ = std::fs::remove_dir_all(&dir);
}
