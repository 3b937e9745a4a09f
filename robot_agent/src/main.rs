//! `robot_agent`: a plain loop over events. Sensor messages update the agent;
//! each expert command is a control step: ask the server (with the deadline),
//! publish the certified command, or the expert's, or zero velocity, and log
//! every change of mode with its reason. Every decision is the sans-IO
//! [`Agent`]'s; this file only moves bytes and reads the clock.

mod ros2_node;

use anyhow::{Context, Result, anyhow};
use clap::Parser;
use protocol::{Message, ObservationLayout, VelocityLimits, keys};
use robot_agent::{Agent, AgentConfig, Mode};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{RecvTimeoutError, TrySendError, sync_channel};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Parser)]
#[command(
    name = "robot_agent",
    version,
    about = "Tether's robot agent: certified commands from the server, the expert's when it cannot answer"
)]
struct Cli {
    /// The robot's name: topics under tether/robot/ROBOT/.
    #[arg(long, default_value = "sim1")]
    robot: String,
    /// The model served by the server (tether/policy/MODEL/act).
    #[arg(long)]
    model: String,
    #[command(flatten)]
    zenoh: node::ZenohArgs,
    /// How long to wait for the server, per control step.
    #[arg(long, default_value_t = 100)]
    deadline_ms: u64,
    /// Sensors older than this publish zero velocity.
    #[arg(long, default_value_t = 1500)]
    stale_ms: u64,
    #[arg(long, default_value_t = ObservationLayout::PAPER.beams)]
    beams: usize,
    #[arg(long, default_value_t = ObservationLayout::PAPER.history)]
    history: usize,
    #[arg(long, default_value_t = ObservationLayout::PAPER.range_max)]
    range_max: f32,
    /// Refuse certified actions farther than this from the expert, whatever
    /// eps_max the server's reply claims (the smaller binds); default: the
    /// paper preset's certified radius.
    #[arg(long, default_value_t = robot_agent::DEFAULT_MAX_DEVIATION)]
    max_deviation: f64,
    /// The robot's velocity limits, v_min,w_min and v_max,w_max: commands
    /// outside them are refused.
    #[arg(long, value_delimiter = ',', default_values_t = VelocityLimits::PAPER.low)]
    low: Vec<f64>,
    #[arg(long, value_delimiter = ',', default_values_t = VelocityLimits::PAPER.high)]
    high: Vec<f64>,
    /// Stop after this many seconds (tests); default: run until killed.
    #[arg(long)]
    duration_s: Option<f64>,
    /// The safety layer the agent checks every command with.
    #[command(flatten)]
    shield: certificate::ShieldArgs,
    /// How long the robot holds a command (s): the period of the expert's
    /// commands (the paper's control step, 0.5; Nav2's controller at 20 Hz,
    /// 0.05).
    #[arg(long, default_value_t = robot_agent::DEFAULT_CONTROL_PERIOD)]
    control_period_s: f64,
    /// Control periods the base executes each command late (its actuation
    /// latency): the safety layer checks a command after those still queued.
    #[arg(long, default_value_t = 0)]
    command_delay_periods: usize,
    /// The footprint's radius (m) and the base's acceleration limits
    /// (m/s², rad/s²; it is taken to brake as hard).
    #[arg(long, default_value_t = protocol::RobotBody::PAPER.radius)]
    radius: f64,
    #[arg(long, value_delimiter = ',', default_values_t = protocol::RobotBody::PAPER.acc)]
    acc: Vec<f64>,
    #[command(flatten)]
    ros: ros2_node::RosArgs,
}

enum Event {
    /// Topic, payload, and when it arrived (staleness is judged by arrival,
    /// not by when the loop gets to it).
    Sensor(&'static str, Vec<u8>, Instant),
}

/// Sensor messages queued for the decision loop at most.
const EVENT_QUEUE: usize = 256;

fn main() {
    node::set_zenoh_runtime();
    node::init_logging();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("robot_agent: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    for n in [&cli.robot, &cli.model] {
        if !keys::valid_name(n) {
            return Err(anyhow!(
                "{n:?}: names are 1-64 characters of [A-Za-z0-9_.-]"
            ));
        }
    }
    let mut cfg = AgentConfig::new(&cli.robot, &cli.model);
    cfg.deadline = Duration::from_millis(cli.deadline_ms);
    cfg.stale_after = Duration::from_millis(cli.stale_ms);
    cfg.layout = ObservationLayout {
        history: cli.history,
        beams: cli.beams,
        range_max: cli.range_max,
    };
    if !(cli.max_deviation.is_finite() && cli.max_deviation > 0.0) {
        return Err(anyhow!("--max-deviation must be positive"));
    }
    let [acc_v, acc_w] = cli.acc[..] else {
        return Err(anyhow!(
            "--acc takes two limits, v and w: got {:?}",
            cli.acc
        ));
    };
    cfg.shield = cli.shield.config();
    cfg.control_period = cli.control_period_s;
    cfg.command_delay_periods = cli.command_delay_periods;
    cfg.body = protocol::RobotBody {
        radius: cli.radius,
        acc: [acc_v, acc_w],
        decel: [acc_v, acc_w],
    };
    cfg.make_shield()
        .context("the safety layer's settings (--shield-*, --radius, --acc, --control-period-s)")?;
    cfg.max_deviation = cli.max_deviation;
    let pair = |v: &[f64], name: &str| -> Result<[f64; 2]> {
        match v {
            [a, b] if a.is_finite() && b.is_finite() => Ok([*a, *b]),
            _ => Err(anyhow!("--{name} takes two finite numbers: v,w")),
        }
    };
    cfg.limits = VelocityLimits {
        low: pair(&cli.low, "low")?,
        high: pair(&cli.high, "high")?,
    };
    if !cfg.limits.is_valid() {
        return Err(anyhow!("--low must be below --high"));
    }
    if cli.ros.ros2 {
        return ros2_node::run(
            cfg,
            cli.ros,
            cli.zenoh.endpoints(node::Side::Connect),
            cli.duration_s,
        );
    }
    let session = node::open(&cli.zenoh.endpoints(node::Side::Connect))?;
    let _token = node::alive(&session, "robot", &cli.robot)?;
    // Bounded: under a flood (or a stalled loop) sensor messages are dropped
    // and counted; the newest keep coming, and stale ones would only be
    // judged stale anyway.
    let (tx, rx) = sync_channel::<Event>(EVENT_QUEUE);
    let dropped = Arc::new(AtomicU64::new(0));
    let mut subs = Vec::new();
    for topic in keys::ROBOT_SENSORS {
        let tx = tx.clone();
        let dropped = dropped.clone();
        subs.push(
            session
                .declare_subscriber(keys::robot(&cli.robot, topic))
                .callback(move |s| {
                    let ev = Event::Sensor(topic, s.payload().to_bytes().to_vec(), Instant::now());
                    if let Err(TrySendError::Full(_)) = tx.try_send(ev) {
                        dropped.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .wait()
                .map_err(|e| anyhow!("subscriber {topic}: {e}"))?,
        );
    }
    let cmd_pub = session
        .declare_publisher(keys::robot(&cli.robot, keys::ROBOT_COMMAND))
        .wait()
        .map_err(|e| anyhow!("publisher: {e}"))?;
    let act_key = keys::act(&cli.model);
    tracing::info!(
        "robot {} asking {act_key} (deadline {} ms, sensors stale after {} ms)",
        cli.robot,
        cli.deadline_ms,
        cli.stale_ms
    );
    let mut agent = Agent::new(cfg.clone());
    let start = Instant::now();
    let mut last_summary = start;
    let mut last_mode = Mode::Starting;
    let publish = |t: protocol::Twist| {
        let m = Message::Twist(protocol::Twist {
            stamp_us: start.elapsed().as_micros() as u64,
            ..t
        });
        match m.encode() {
            Ok(b) => {
                if let Err(e) = cmd_pub.put(b).wait() {
                    tracing::warn!("publishing cmd_vel failed: {e}");
                }
            }
            Err(e) => tracing::error!("cmd_vel not encodable: {e}"),
        }
    };
    let signals = node::shutdown::stop_on_signals()?;
    loop {
        if signals.stopped() {
            // Leave the robot still, not on its last command.
            publish(agent.shutdown());
            break;
        }
        if cli
            .duration_s
            .is_some_and(|d| start.elapsed().as_secs_f64() >= d)
        {
            break;
        }
        let ev = match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(ev) => Some(ev),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        match ev {
            Some(Event::Sensor(topic, bytes, arrived)) => {
                let now = arrived.saturating_duration_since(start);
                match (topic, Message::decode(&bytes)) {
                    ("scan", Ok(Message::Scan(s))) => {
                        if let Err(e) = agent.on_scan(s, now) {
                            tracing::warn!("ignoring scan: {e}");
                        }
                    }
                    ("odom", Ok(Message::Odometry(o))) => agent.on_odometry(o, now),
                    ("waypoint", Ok(Message::Waypoint(w))) => agent.on_waypoint(w.position, now),
                    ("expert_cmd", Ok(Message::Twist(expert))) => {
                        // Sensor ages are judged now, when the decision is made.
                        let cmd = match agent.begin_step(&expert, start.elapsed()) {
                            Err(stop) => stop,
                            Ok(req) => {
                                let answer = ask(&session, &act_key, &req, cfg.deadline);
                                agent.finish_step(&expert, &req, answer)
                            }
                        };
                        publish(cmd);
                    }
                    (_, Ok(other)) => {
                        agent.on_bad_message();
                        tracing::warn!("ignoring a {:?} on {topic}", other.kind());
                    }
                    (_, Err(e)) => {
                        agent.on_bad_message();
                        tracing::warn!("malformed {topic} message ignored: {e}");
                    }
                }
            }
            None => {}
        }
        // No expert command for too long: the planner is gone; hold the robot.
        if let Some(stop) = agent.tick(start.elapsed()) {
            publish(stop);
        }
        if agent.mode != last_mode {
            log_mode(&agent.mode);
            last_mode = agent.mode.clone();
        }
        if last_summary.elapsed() > Duration::from_secs(10) {
            log_counts("so far", &agent.counts, dropped.load(Ordering::Relaxed));
            last_summary = Instant::now();
        }
    }
    log_counts("stopping", &agent.counts, dropped.load(Ordering::Relaxed));
    drop(subs);
    drop(cmd_pub);
    // Closing flushes what is queued, the last stop command included.
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}

/// A change of mode, with its reason.
fn log_mode(mode: &Mode) {
    match mode {
        Mode::Policy => tracing::info!("using the policy's certified commands"),
        Mode::Fallback(r) => tracing::warn!("falling back to the expert's command: {r}"),
        Mode::Stop(r) => tracing::warn!("zero velocity: {r}"),
        Mode::Starting => {}
    }
}

fn log_counts(when: &str, c: &robot_agent::Counts, dropped: u64) {
    tracing::info!(
        "{when}: {} policy, {} projected, {} fallback, {} stop, {} shielded, {} braked, {} bad sensor messages, {} dropped (queue full)",
        c.policy,
        c.projected,
        c.fallback,
        c.stop,
        c.shielded,
        c.brake,
        c.bad_sensor_messages,
        dropped
    );
}

/// One act query with the deadline: the first reply's payload.
fn ask(
    session: &zenoh::Session,
    key: &str,
    req: &protocol::ActRequest,
    deadline: Duration,
) -> Result<Vec<u8>> {
    let payload = Message::ActRequest(req.clone()).encode()?;
    Ok(node::query(session, key, payload, deadline)?)
}
