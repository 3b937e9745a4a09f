//! `robot_agent --ros2`: the agent on a ROS 2 robot through rmw_zenoh. Two
//! sessions: the robot's ROS network (rmw_zenoh's default: a peer connecting
//! to the router on tcp/localhost:7447) and Tether's (the server). A plain
//! loop over events; every decision is the sans-IO [`RosAgent`]'s.

use anyhow::{Context, Result, anyhow};
use node::ros2::{RosPublisher, declare_token, unix_ns};
use robot_agent::ros2::adapter::{Input, RosAgent, RosConfig};
use robot_agent::{Agent, AgentConfig};
use ros2_wire::keys::EntityKind;
use ros2_wire::msgs::{
    DiagnosticArray, LaserScan, Odometry, Path, RosMessage, TfMessage, ros_type,
};
use ros2_wire::nav2::{
    COMMAND_QOS, DIAGNOSTICS_QOS, Interface, ODOM_QOS, PLAN_QOS, SCAN_QOS, TF_QOS, Topics,
    any_hash, time_from_ns,
};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{RecvTimeoutError, TrySendError, sync_channel};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// rmw_zenoh's default: its router, on this machine.
pub const ROS_ROUTER: &str = "tcp/localhost:7447";

/// The ROS 2 side of the agent.
#[derive(Debug, Clone, clap::Args)]
pub struct RosArgs {
    /// Speak ROS 2 (rmw_zenoh) to the robot instead of Tether's robot keys.
    #[arg(long)]
    pub ros2: bool,
    /// The ROS domain (the first chunk of every key and token).
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0)]
    pub ros_domain: u32,
    /// The node's namespace: relative topic names go under it.
    #[arg(long, default_value = "/")]
    pub ros_namespace: String,
    #[arg(long, default_value = "tether_agent")]
    pub ros_node: String,
    /// The robot's zenoh endpoints to connect to (default, when neither
    /// this nor --ros-listen is given: rmw_zenoh's router, tcp/localhost:7447).
    #[arg(long)]
    pub ros_connect: Vec<String>,
    /// Endpoints the ROS session listens on (default: none).
    #[arg(long)]
    pub ros_listen: Vec<String>,
    /// Allow plain ROS links off loopback (rmw_zenoh's links are unencrypted).
    #[arg(long)]
    pub ros_insecure_network: bool,
    #[arg(long, default_value = "scan")]
    pub scan_topic: String,
    #[arg(long, default_value = "odom")]
    pub odom_topic: String,
    #[arg(long, default_value = "plan")]
    pub plan_topic: String,
    /// Transforms: a plan in another frame than the odometry's (Nav2's
    /// map) is brought into it with the newest transform between the two.
    #[arg(long, default_value = "/tf")]
    pub tf_topic: String,
    /// The expert: Nav2's controller output, remapped from cmd_vel.
    #[arg(long, default_value = "cmd_vel_nav")]
    pub expert_topic: String,
    /// The certified command, for the base.
    #[arg(long, default_value = "cmd_vel")]
    pub cmd_topic: String,
    #[arg(long, default_value = "/diagnostics")]
    pub diagnostics_topic: String,
    /// Velocity commands as geometry_msgs/TwistStamped (Nav2's
    /// enable_stamped_cmd_vel), not Twist.
    #[arg(long)]
    pub stamped: bool,
    /// The frame of stamped commands (Nav2's robot_base_frame).
    #[arg(long, default_value = "base_link")]
    pub base_frame: String,
    /// A plan older than this gives no waypoint (Nav2 replans at 1 Hz).
    #[arg(long, default_value_t = 3000)]
    pub plan_stale_ms: u64,
    /// The waypoint: the first plan point farther than this (m)...
    #[arg(long, default_value_t = protocol::waypoint::WaypointRule::PAPER.lookahead)]
    pub waypoint_lookahead: f64,
    /// ...without the authors' sharp-turn rule (the paper world uses it).
    #[arg(long)]
    pub no_waypoint_turn: bool,
}

enum Event {
    Sensor(Input, String, Vec<u8>, Option<Vec<u8>>, Instant),
    Expert(String, Vec<u8>, Option<Vec<u8>>, Instant),
}

pub fn run(
    cfg: AgentConfig,
    ros: RosArgs,
    tether: node::Endpoints,
    duration_s: Option<f64>,
) -> Result<()> {
    let topics = Topics {
        scan: ros.scan_topic.clone(),
        odom: ros.odom_topic.clone(),
        plan: ros.plan_topic.clone(),
        tf: ros.tf_topic.clone(),
        expert: ros.expert_topic.clone(),
        command: ros.cmd_topic.clone(),
        diagnostics: ros.diagnostics_topic.clone(),
    };
    let iface = Interface::new(ros.ros_domain, &ros.ros_namespace, &topics, ros.stamped)
        .context("the ROS topic names")?;
    if !ros2_wire::keys::valid_node_name(&ros.ros_node) {
        return Err(anyhow!(
            "--ros-node {:?}: a ROS node name is [A-Za-z_][A-Za-z0-9_]*",
            ros.ros_node
        ));
    }
    if !(ros.waypoint_lookahead.is_finite() && ros.waypoint_lookahead > 0.0) {
        return Err(anyhow!("--waypoint-lookahead must be positive"));
    }
    let session = node::open(&tether).context("the Tether session")?;
    let _alive = node::alive(&session, "robot", &cfg.robot)?;
    let ros_session = node::open(&node::Endpoints {
        config_file: None,
        listen: ros.ros_listen.clone(),
        connect: if ros.ros_connect.is_empty() && ros.ros_listen.is_empty() {
            vec![ROS_ROUTER.to_string()]
        } else {
            ros.ros_connect.clone()
        },
        insecure_network: ros.ros_insecure_network,
    })
    .context("the ROS session")?;

    // The graph: the node, its five subscriptions and two publishers.
    let graph = iface.graph_node(ros_session.zid().to_string(), &ros.ros_node);
    let n = &iface.names;
    let sub = EntityKind::Subscription;
    let velocity = iface.velocity_type();
    let tokens = [
        graph.token(),
        graph.entity_token::<LaserScan>(1, sub, &n.scan, SCAN_QOS),
        graph.entity_token::<Odometry>(2, sub, &n.odom, ODOM_QOS),
        graph.entity_token::<Path>(3, sub, &n.plan, PLAN_QOS),
        graph.entity_token::<TfMessage>(7, sub, &n.tf, TF_QOS),
        graph.entity_token_of(4, sub, &n.expert, velocity, COMMAND_QOS),
    ];

    let (tx, rx) = sync_channel::<Event>(crate::EVENT_QUEUE);
    let dropped = Arc::new(AtomicU64::new(0));
    let mut subs = Vec::new();
    let mut subscribe = |key: String, input: Option<Input>| -> Result<()> {
        let tx = tx.clone();
        let dropped = dropped.clone();
        // Any type hash: a publisher of another type version is refused
        // and counted, not silently unheard.
        let sub = ros_session
            .declare_subscriber(any_hash(&key))
            .callback(move |s| {
                let key = s.key_expr().as_str().to_string();
                let payload = s.payload().to_bytes().to_vec();
                let att = s.attachment().map(|a| a.to_bytes().to_vec());
                let at = Instant::now();
                let ev = match input {
                    Some(i) => Event::Sensor(i, key, payload, att, at),
                    None => Event::Expert(key, payload, att, at),
                };
                if let Err(TrySendError::Full(_)) = tx.try_send(ev) {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscribing to {key}: {e}"))?;
        subs.push(sub);
        Ok(())
    };
    subscribe(iface.scan_key(), Some(Input::Scan))?;
    subscribe(iface.odom_key(), Some(Input::Odometry))?;
    subscribe(iface.plan_key(), Some(Input::Plan))?;
    subscribe(iface.tf_key(), Some(Input::Tf))?;
    subscribe(iface.expert_key(), None)?;
    let mut cmd_pub = RosPublisher::declare(
        &ros_session,
        &graph,
        5,
        &n.command,
        iface.command_key(),
        velocity,
        COMMAND_QOS,
    )?;
    let mut diag_pub = RosPublisher::declare(
        &ros_session,
        &graph,
        6,
        &n.diagnostics,
        iface.diagnostics_key(),
        ros_type::<DiagnosticArray>(),
        DIAGNOSTICS_QOS,
    )?;
    // Tokens after their entities, as rmw_zenoh declares them.
    let live = tokens
        .iter()
        .map(|t| declare_token(&ros_session, t))
        .collect::<Result<Vec<_>, _>>()?;
    let act_key = protocol::keys::act(&cfg.model);
    tracing::info!(
        "ROS 2 node {} (domain {}, namespace {}): {} and {} in, {} out; asking {act_key}",
        ros.ros_node,
        iface.domain,
        iface.namespace,
        n.scan,
        n.expert,
        n.command
    );

    let deadline = cfg.deadline;
    let hardware_id = cfg.robot.clone();
    let mut r = RosAgent::new(
        Agent::new(cfg),
        RosConfig {
            interface: iface.clone(),
            rule: protocol::waypoint::WaypointRule {
                lookahead: ros.waypoint_lookahead,
                turn: !ros.no_waypoint_turn,
            },
            plan_stale_after: Duration::from_millis(ros.plan_stale_ms),
            base_frame: ros.base_frame.clone(),
            hardware_id,
        },
    );
    let start = Instant::now();
    let mut last_mode = r.agent.mode.clone();
    let mut last_diag = start;
    let mut last_summary = start;
    let signals = node::shutdown::stop_on_signals()?;
    let mut publish = |r: &RosAgent, t: &protocol::Twist| {
        if let Err(e) = cmd_pub.put(r.command(t, time_from_ns(unix_ns()))) {
            tracing::warn!("publishing the command: {e}");
        }
    };
    loop {
        if signals.stopped() {
            let stop = r.agent.shutdown();
            publish(&r, &stop);
            break;
        }
        if duration_s.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
            break;
        }
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(Event::Sensor(input, key, payload, att, at)) => {
                let now = at.saturating_duration_since(start);
                if let Err(e) = r.on_sensor(input, &key, &payload, att.as_deref(), now) {
                    tracing::warn!("ignoring a {} sample: {e}", input.name());
                }
            }
            Ok(Event::Expert(key, payload, att, at)) => {
                let now = at.saturating_duration_since(start);
                match r.on_expert(&key, &payload, att.as_deref(), now) {
                    Err(e) => tracing::warn!("ignoring an expert command: {e}"),
                    Ok(expert) => {
                        let cmd = match r.agent.begin_step(&expert, start.elapsed()) {
                            Err(stop) => stop,
                            Ok(req) => {
                                let answer = crate::ask(&session, &act_key, &req, deadline);
                                r.agent.finish_step(&expert, &req, answer)
                            }
                        };
                        publish(&r, &cmd);
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if let Some(stop) = r.agent.tick(start.elapsed()) {
            publish(&r, &stop);
        }
        let changed = r.agent.mode != last_mode;
        if changed {
            crate::log_mode(&r.agent.mode);
            last_mode = r.agent.mode.clone();
        }
        if changed || last_diag.elapsed() >= Duration::from_secs(1) {
            if let Err(e) = diag_pub.put(r.diagnostics(time_from_ns(unix_ns())).to_cdr()) {
                tracing::warn!("publishing diagnostics: {e}");
            }
            last_diag = Instant::now();
        }
        if last_summary.elapsed() > Duration::from_secs(10) {
            crate::log_counts("so far", &r.agent.counts, dropped.load(Ordering::Relaxed));
            tracing::info!("refused ROS samples: {:?}", r.counts);
            last_summary = Instant::now();
        }
    }
    crate::log_counts("stopping", &r.agent.counts, dropped.load(Ordering::Relaxed));
    tracing::info!("refused ROS samples: {:?}", r.counts);
    drop(live);
    drop(subs);
    drop(cmd_pub);
    drop(diag_pub);
    ros_session
        .close()
        .wait()
        .map_err(|e| anyhow!("closing the ROS session: {e}"))?;
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}
