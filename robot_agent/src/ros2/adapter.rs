//! The agent on a Nav2 robot, free of I/O: ROS 2 samples in (key, CDR
//! payload, attachment), the [`Agent`]'s decisions, ROS 2 commands out. The
//! clock is passed in, as the agent's.
//!
//! The rules, each with its test below:
//! - every sample needs rmw_zenoh's attachment and its type's hash on its
//!   key; a sample without, with another hash, or whose CDR does not decode
//!   is refused, logged by the caller, and counted by reason
//!   ([`RosCounts`]) and as the agent's bad sensor message;
//! - a LaserScan of any scanner becomes the model's scan through
//!   [`super::scan::resample`] (the scanner's x axis taken as the robot's
//!   heading: no tf); one the resampling refuses is refused;
//! - odometry gives the pose (x, y, yaw) and (v, w) = (twist.linear.x,
//!   twist.angular.z); a non-finite one is refused;
//! - a plan in the odometry's frame is taken as it is; a plan in another
//!   frame (Nav2's `map`) is brought into the odometry's through the newest
//!   transform between the two on `/tf` (a direct edge, either way round:
//!   Nav2's localisation publishes map → odom), in the plane (x, y, yaw); a
//!   plan with no such transform, or with a non-finite point, is refused;
//!   an empty plan clears the plan held;
//! - at each expert command (`cmd_vel_nav`) the waypoint is chosen from the
//!   plan held, with the odometry's position, by protocol's one rule (the
//!   simulator's): the closest point tracked forward from the previous one
//!   (from the start of each new plan), then [`waypoint::choose`]; a plan
//!   older than `plan_stale_after` gives no waypoint, so the agent's own
//!   staleness rule stops the robot;
//! - a refused expert command is no step (there is no trust region without
//!   its centre): the last command stands until the agent's silent-planner
//!   rule stops the robot;
//! - the expert command and the agent's answer go through [`Agent`]
//!   unchanged: its deadline, fallback and stop rules hold as they are;
//! - the command goes out in the interface's velocity type on `cmd_vel`; the
//!   diagnostics carry the agent's mode (OK: policy; WARN: fallback; ERROR:
//!   stop; STALE: starting) and every count.

use super::scan::{ScanError, resample};
use crate::{Agent, Mode};
use protocol::observation::BeamCount;
use protocol::waypoint::{self, WaypointRule};
use protocol::{CommandSource, Odometry as TetherOdometry, Scan, Twist as TetherTwist};
use ros2_wire::keys::{Attachment, AttachmentError};
use ros2_wire::msgs::{
    CdrError, DiagnosticArray, DiagnosticStatus, Header, KeyValue, LaserScan, Odometry, Path,
    RosMessage, RosType, TfMessage, Time, ros_type,
};
use ros2_wire::nav2::{HashMismatch, Interface, check_hash_of, velocity_from_cdr};
use std::time::Duration;

/// Which of the agent's sensor subscriptions a sample came on (the
/// expert's command is a step of its own: [`RosAgent::on_expert`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    Scan,
    Odometry,
    Plan,
    Tf,
}

impl Input {
    pub fn name(self) -> &'static str {
        match self {
            Input::Scan => "scan",
            Input::Odometry => "odom",
            Input::Plan => "plan",
            Input::Tf => "tf",
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RosInputError {
    #[error("{0}")]
    Attachment(#[from] AttachmentError),
    #[error("{0}")]
    TypeHash(#[from] HashMismatch),
    #[error("{0}")]
    Cdr(#[from] CdrError),
    #[error("{0}")]
    Scan(#[from] ScanError),
    #[error("{0}")]
    Beams(#[from] BeamCount),
    #[error("{0} is not finite")]
    NotFinite(&'static str),
    #[error(
        "plan in frame {plan:?} but odometry in {odom:?}, and no transform between the two on /tf yet (a direct edge either way round)"
    )]
    PlanFrame { plan: String, odom: String },
}

/// Refused samples, by reason.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct RosCounts {
    pub no_attachment: u64,
    pub wrong_type_hash: u64,
    pub bad_cdr: u64,
    pub bad_scan: u64,
    pub not_finite: u64,
    pub plan_frame: u64,
}

/// What the adapter needs besides the agent's own configuration.
#[derive(Debug, Clone)]
pub struct RosConfig {
    pub interface: Interface,
    pub rule: WaypointRule,
    /// A plan older than this gives no waypoint (Nav2 replans at 1 Hz).
    pub plan_stale_after: Duration,
    /// The frame of stamped commands (Nav2's `robot_base_frame`).
    pub base_frame: String,
    /// The diagnostics' `hardware_id`.
    pub hardware_id: String,
}

struct HeldPlan {
    points: Vec<[f64; 2]>,
    /// The closest point so far.
    index: usize,
    at: Duration,
}

/// The agent between Nav2's controller and the base.
pub struct RosAgent {
    pub agent: Agent,
    pub cfg: RosConfig,
    pub counts: RosCounts,
    odom_frame: Option<String>,
    position: Option<[f64; 2]>,
    plan: Option<HeldPlan>,
    /// The newest planar transform (x, y, yaw) of each (parent, child) pair
    /// seen on /tf: the child's pose in the parent.
    transforms: std::collections::HashMap<(String, String), [f64; 3]>,
    seq: u64,
}

/// `p` in the child frame of `t` (the child's pose in the parent), given `p`
/// in the parent.
fn into_child(t: [f64; 3], p: [f64; 2]) -> [f64; 2] {
    let (s, c) = t[2].sin_cos();
    let (dx, dy) = (p[0] - t[0], p[1] - t[1]);
    [c * dx + s * dy, -s * dx + c * dy]
}

/// `p` in the parent frame of `t`, given `p` in the child.
fn into_parent(t: [f64; 3], p: [f64; 2]) -> [f64; 2] {
    let (s, c) = t[2].sin_cos();
    [t[0] + c * p[0] - s * p[1], t[1] + s * p[0] + c * p[1]]
}

impl RosAgent {
    pub fn new(agent: Agent, cfg: RosConfig) -> RosAgent {
        RosAgent {
            agent,
            cfg,
            counts: RosCounts::default(),
            odom_frame: None,
            position: None,
            plan: None,
            transforms: std::collections::HashMap::new(),
            seq: 0,
        }
    }

    fn refuse(&mut self, e: RosInputError) -> RosInputError {
        let c = &mut self.counts;
        match &e {
            RosInputError::Attachment(_) => c.no_attachment += 1,
            RosInputError::TypeHash(_) => c.wrong_type_hash += 1,
            RosInputError::Cdr(_) => c.bad_cdr += 1,
            RosInputError::Scan(_) | RosInputError::Beams(_) => c.bad_scan += 1,
            RosInputError::NotFinite(_) => c.not_finite += 1,
            RosInputError::PlanFrame { .. } => c.plan_frame += 1,
        }
        self.agent.on_bad_message();
        e
    }

    fn check<T: RosMessage>(
        &mut self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<T, RosInputError> {
        self.check_as(key, payload, attachment, ros_type::<T>(), T::from_cdr)
    }

    /// The attachment, `ty`'s hash on the key, then `decode`; refused (and
    /// counted) at the first that fails.
    fn check_as<R>(
        &mut self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        ty: RosType,
        decode: impl FnOnce(&[u8]) -> Result<R, CdrError>,
    ) -> Result<R, RosInputError> {
        let checked = (|| {
            Attachment::decode(attachment.ok_or(AttachmentError::Missing)?)?;
            check_hash_of(key, ty)?;
            Ok(decode(payload)?)
        })();
        checked.map_err(|e| self.refuse(e))
    }

    /// A sample on one of the sensor subscriptions.
    pub fn on_sensor(
        &mut self,
        input: Input,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        now: Duration,
    ) -> Result<(), RosInputError> {
        match input {
            Input::Scan => {
                let s: LaserScan = self.check(key, payload, attachment)?;
                let layout = self.agent.cfg.layout;
                let ranges = resample(&s, layout.beams, layout.range_max)
                    .map_err(|e| self.refuse(e.into()))?;
                self.agent
                    .on_scan(
                        Scan {
                            seq: 0,
                            stamp_us: 0,
                            range_max: layout.range_max,
                            ranges,
                        },
                        now,
                    )
                    .map_err(|e| {
                        // The agent counted it already.
                        self.counts.bad_scan += 1;
                        RosInputError::Beams(e)
                    })
            }
            Input::Odometry => {
                let o: Odometry = self.check(key, payload, attachment)?;
                let p = &o.pose.pose;
                let t = &o.twist.twist;
                let pose = [p.position.x, p.position.y, p.orientation.to_yaw()];
                let velocity = [t.linear.x, t.angular.z];
                if !pose.iter().chain(&velocity).all(|x| x.is_finite()) {
                    return Err(self.refuse(RosInputError::NotFinite("odometry")));
                }
                self.odom_frame = Some(o.header.frame_id.clone());
                self.position = Some([pose[0], pose[1]]);
                self.agent.on_odometry(
                    TetherOdometry {
                        seq: 0,
                        stamp_us: 0,
                        pose,
                        velocity,
                    },
                    now,
                );
                Ok(())
            }
            Input::Tf => {
                let tf: TfMessage = self.check(key, payload, attachment)?;
                for t in &tf.transforms {
                    let (tr, q) = (t.transform.translation, t.transform.rotation);
                    let planar = [tr.x, tr.y, q.to_yaw()];
                    if !planar.iter().all(|x| x.is_finite()) {
                        return Err(self.refuse(RosInputError::NotFinite("a transform")));
                    }
                    self.transforms.insert(
                        (t.header.frame_id.clone(), t.child_frame_id.clone()),
                        planar,
                    );
                }
                Ok(())
            }
            Input::Plan => {
                let path: Path = self.check(key, payload, attachment)?;
                if path.poses.is_empty() {
                    self.plan = None;
                    return Ok(());
                }
                let points: Vec<[f64; 2]> = path
                    .poses
                    .iter()
                    .map(|p| [p.pose.position.x, p.pose.position.y])
                    .collect();
                if !points.iter().flatten().all(|x| x.is_finite()) {
                    return Err(self.refuse(RosInputError::NotFinite("a plan point")));
                }
                let frame = &path.header.frame_id;
                let points = match &self.odom_frame {
                    Some(odom) if odom != frame => {
                        let down = self.transforms.get(&(frame.clone(), odom.clone()));
                        let up = self.transforms.get(&(odom.clone(), frame.clone()));
                        match (down, up) {
                            (Some(t), _) => points.iter().map(|p| into_child(*t, *p)).collect(),
                            (None, Some(t)) => points.iter().map(|p| into_parent(*t, *p)).collect(),
                            (None, None) => {
                                let e = RosInputError::PlanFrame {
                                    plan: frame.clone(),
                                    odom: odom.clone(),
                                };
                                return Err(self.refuse(e));
                            }
                        }
                    }
                    _ => points,
                };
                self.plan = Some(HeldPlan {
                    points,
                    index: 0,
                    at: now,
                });
                Ok(())
            }
        }
    }

    /// The waypoint now, from the plan held and the odometry's position
    /// (None: no plan, a stale one, or no odometry yet).
    pub fn waypoint(&mut self, now: Duration) -> Option<[f64; 2]> {
        let position = self.position?;
        let plan = self.plan.as_mut()?;
        if now.saturating_sub(plan.at) > self.cfg.plan_stale_after {
            return None;
        }
        plan.index = waypoint::track(&plan.points, plan.index, position).0;
        let end = *plan.points.last()?;
        Some(waypoint::choose(
            &plan.points[plan.index..],
            position,
            self.cfg.rule,
            end,
        ))
    }

    /// An expert command arrived: the expert as Tether's twist (to start the
    /// agent's step with), after the waypoint is brought up to date. Err: the
    /// sample is refused and there is no step; without a good expert command
    /// for `stale_after` the agent's silent-planner rule stops the robot.
    pub fn on_expert(
        &mut self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        now: Duration,
    ) -> Result<TetherTwist, RosInputError> {
        let (stamped, ty) = (
            self.cfg.interface.stamped,
            self.cfg.interface.velocity_type(),
        );
        let (v, w) = self.check_as(key, payload, attachment, ty, |b| {
            velocity_from_cdr(stamped, b)
        })?;
        if let Some(wp) = self.waypoint(now) {
            self.agent.on_waypoint(wp, now);
        }
        self.seq += 1;
        Ok(TetherTwist {
            seq: self.seq,
            stamp_us: 0,
            v,
            w,
            source: CommandSource::Planner,
            reason: String::new(),
        })
    }

    /// The command for the base in the interface's type, stamped `stamp`.
    pub fn command(&self, t: &TetherTwist, stamp: Time) -> Vec<u8> {
        self.cfg
            .interface
            .encode_velocity(t.v, t.w, stamp, &self.cfg.base_frame)
    }

    /// The agent's state as `/diagnostics` carries it.
    pub fn diagnostics(&self, stamp: Time) -> DiagnosticArray {
        let (level, mode, message) = match &self.agent.mode {
            Mode::Policy => (
                DiagnosticStatus::OK,
                "policy",
                "certified commands".to_string(),
            ),
            Mode::Fallback(r) => (DiagnosticStatus::WARN, "fallback", r.clone()),
            Mode::Stop(r) => (DiagnosticStatus::ERROR, "stop", r.clone()),
            Mode::Starting => (DiagnosticStatus::STALE, "starting", "no command yet".into()),
        };
        let a = &self.agent.counts;
        let r = &self.counts;
        let values = [
            ("mode", mode.to_string()),
            ("policy", a.policy.to_string()),
            ("projected", a.projected.to_string()),
            ("fallback", a.fallback.to_string()),
            ("stop", a.stop.to_string()),
            ("bad_sensor_messages", a.bad_sensor_messages.to_string()),
            ("no_attachment", r.no_attachment.to_string()),
            ("wrong_type_hash", r.wrong_type_hash.to_string()),
            ("bad_cdr", r.bad_cdr.to_string()),
            ("bad_scan", r.bad_scan.to_string()),
            ("not_finite", r.not_finite.to_string()),
            ("plan_frame", r.plan_frame.to_string()),
        ]
        .map(|(key, value)| KeyValue {
            key: key.into(),
            value,
        })
        .to_vec();
        DiagnosticArray {
            header: Header {
                stamp,
                frame_id: String::new(),
            },
            status: vec![DiagnosticStatus {
                level,
                name: "tether: robot_agent".into(),
                message,
                hardware_id: self.cfg.hardware_id.clone(),
                values,
            }],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::AgentConfig;
    use protocol::observation::ObservationLayout;
    use protocol::{ActReply, ActStatus, Message};
    use ros2_wire::msgs::{PoseStamped, Quaternion, Twist, TwistStamped};
    use ros2_wire::nav2::{Topics, any_hash};

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    fn ros_agent(stamped: bool) -> RosAgent {
        let mut c = AgentConfig::new("r1", "m");
        c.layout = ObservationLayout {
            history: 2,
            beams: 8,
            range_max: 3.5,
        };
        c.stale_after = ms(300);
        RosAgent::new(
            Agent::new(c),
            RosConfig {
                interface: Interface::new(0, "/", &Topics::default(), stamped).unwrap(),
                rule: WaypointRule::PAPER,
                plan_stale_after: ms(1000),
                base_frame: "base_link".into(),
                hardware_id: "r1".into(),
            },
        )
    }

    /// A sample on `key` with a good attachment, at `now`.
    fn send(
        r: &mut RosAgent,
        input: Input,
        key: &str,
        cdr: Vec<u8>,
        now: Duration,
    ) -> Result<(), RosInputError> {
        r.on_sensor(input, key, &cdr, Some(&att()), now)
    }

    fn att() -> Vec<u8> {
        Attachment {
            sequence: 1,
            timestamp_ns: 0,
            gid: [7; 16],
        }
        .encode()
    }

    fn header(frame: &str) -> Header {
        Header {
            stamp: Time::default(),
            frame_id: frame.into(),
        }
    }

    fn laser(n: usize) -> LaserScan {
        let inc = std::f32::consts::TAU / n as f32;
        LaserScan {
            header: header("laser"),
            angle_min: -std::f32::consts::PI,
            angle_max: -std::f32::consts::PI + (n as f32 - 1.0) * inc,
            angle_increment: inc,
            range_min: 0.1,
            range_max: 10.0,
            ranges: vec![2.0; n],
            ..Default::default()
        }
    }

    fn odom(x: f64, y: f64, yaw: f64) -> Odometry {
        let mut o = Odometry {
            header: header("odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        o.pose.pose.position.x = x;
        o.pose.pose.position.y = y;
        o.pose.pose.orientation = Quaternion::yaw(yaw);
        o.twist.twist = Twist::planar(0.4, 0.1);
        o
    }

    fn plan(frame: &str, points: &[[f64; 2]]) -> Path {
        Path {
            header: header(frame),
            poses: points
                .iter()
                .map(|p| {
                    let mut s = PoseStamped::default();
                    s.pose.position.x = p[0];
                    s.pose.position.y = p[1];
                    s
                })
                .collect(),
        }
    }

    /// A straight plan east along y = 0, 0.1 m apart, to x = 10.
    fn straight() -> Vec<[f64; 2]> {
        (0..=100).map(|i| [i as f64 * 0.1, 0.0]).collect()
    }

    fn feed(r: &mut RosAgent, now: Duration) {
        let i = r.cfg.interface.clone();
        send(r, Input::Scan, &i.scan_key(), laser(720).to_cdr(), now).unwrap();
        send(
            r,
            Input::Odometry,
            &i.odom_key(),
            odom(0.0, 0.0, 0.0).to_cdr(),
            now,
        )
        .unwrap();
        send(
            r,
            Input::Plan,
            &i.plan_key(),
            plan("odom", &straight()).to_cdr(),
            now,
        )
        .unwrap();
    }

    #[test]
    fn ros_samples_make_the_agents_observation_and_step() {
        let mut r = ros_agent(false);
        feed(&mut r, ms(0));
        let i = r.cfg.interface.clone();
        let e = r
            .on_expert(
                &i.expert_key(),
                &Twist::planar(0.5, 0.2).to_cdr(),
                Some(&att()),
                ms(10),
            )
            .unwrap();
        assert_eq!((e.v, e.w, e.seq), (0.5, 0.2, 1));
        let req = r.agent.begin_step(&e, ms(10)).unwrap();
        let o = &req.observation;
        assert_eq!(o.len(), 2 * 8 + 5);
        assert!(o[..16].iter().all(|&x| x == 2.0), "{o:?}");
        // v, w from the odometry's twist; the waypoint 3.1 m straight ahead
        // (protocol's rule: the first point past the 3 m lookahead).
        assert_eq!(&o[16..18], &[0.4, 0.1]);
        assert_eq!(o[18], 0.0);
        assert_eq!(o[19], 1.0);
        assert!((o[20] - 3.1).abs() < 1e-5, "{o:?}");
        // The server's answer goes out as a ROS Twist on cmd_vel.
        let answer = Message::ActReply(ActReply {
            request_id: req.request_id,
            status: ActStatus::Policy,
            reason: String::new(),
            model: "m".into(),
            model_version: 1,
            certified: [0.7, 0.0],
            raw: [0.7, 0.0],
            deviation: 0.28,
            eps_max: 1.0,
        })
        .encode()
        .unwrap();
        let t = r.agent.finish_step(&e, &req, Ok::<_, &str>(answer));
        let out = Twist::from_cdr(&r.command(&t, Time::default())).unwrap();
        assert_eq!((out.linear.x, out.angular.z), (0.7, 0.0));
        let d = r.diagnostics(Time::default());
        assert_eq!(d.status[0].level, DiagnosticStatus::OK);
        assert!(
            d.status[0]
                .values
                .iter()
                .any(|kv| kv.key == "policy" && kv.value == "1")
        );
    }

    #[test]
    fn the_waypoint_follows_the_robot_along_the_plan_and_a_stale_plan_gives_none() {
        let mut r = ros_agent(false);
        feed(&mut r, ms(0));
        let i = r.cfg.interface.clone();
        assert!((r.waypoint(ms(0)).unwrap()[0] - 3.1).abs() < 1e-9);
        send(
            &mut r,
            Input::Odometry,
            &i.odom_key(),
            odom(2.0, 0.1, 0.0).to_cdr(),
            ms(100),
        )
        .unwrap();
        // (5.0, 0) is already 3.0017 m from (2.0, 0.1).
        assert!((r.waypoint(ms(100)).unwrap()[0] - 5.0).abs() < 1e-9);
        // Near the end: the plan's last point.
        send(
            &mut r,
            Input::Odometry,
            &i.odom_key(),
            odom(8.0, 0.0, 0.0).to_cdr(),
            ms(200),
        )
        .unwrap();
        assert!((r.waypoint(ms(200)).unwrap()[0] - 10.0).abs() < 1e-9);
        assert_eq!(r.waypoint(ms(1001)), None, "older than plan_stale_after");
        // An empty plan clears it.
        send(
            &mut r,
            Input::Plan,
            &i.plan_key(),
            plan("odom", &straight()).to_cdr(),
            ms(1100),
        )
        .unwrap();
        assert!(r.waypoint(ms(1100)).is_some());
        send(
            &mut r,
            Input::Plan,
            &i.plan_key(),
            plan("odom", &[]).to_cdr(),
            ms(1200),
        )
        .unwrap();
        assert_eq!(r.waypoint(ms(1200)), None);
    }

    #[test]
    fn bad_samples_are_refused_and_counted_by_reason() {
        let mut r = ros_agent(false);
        feed(&mut r, ms(0));
        let i = r.cfg.interface.clone();
        let scan = laser(720).to_cdr();
        // No attachment.
        let e = r
            .on_sensor(Input::Scan, &i.scan_key(), &scan, None, ms(1))
            .unwrap_err();
        assert!(matches!(e, RosInputError::Attachment(_)), "{e}");
        // Another type version's hash.
        let wrong = any_hash(&i.scan_key()).replace('*', "RIHS01_0000");
        let e = r
            .on_sensor(Input::Scan, &wrong, &scan, Some(&att()), ms(1))
            .unwrap_err();
        assert!(e.to_string().contains("RIHS01_0000"), "{e}");
        // Truncated CDR.
        let e = r
            .on_sensor(
                Input::Scan,
                &i.scan_key(),
                &scan[..scan.len() / 2],
                Some(&att()),
                ms(1),
            )
            .unwrap_err();
        assert!(matches!(e, RosInputError::Cdr(_)), "{e}");
        // Zero beams; angle fields that do not describe the beams.
        let e = send(&mut r, Input::Scan, &i.scan_key(), laser(0).to_cdr(), ms(1)).unwrap_err();
        assert!(matches!(e, RosInputError::Scan(ScanError::Empty)), "{e}");
        let mut m = laser(720);
        m.angle_increment *= 2.0;
        let e = send(&mut r, Input::Scan, &i.scan_key(), m.to_cdr(), ms(1)).unwrap_err();
        assert!(
            matches!(e, RosInputError::Scan(ScanError::Mismatch { .. })),
            "{e}"
        );
        // NaN odometry; a plan in the map frame.
        let e = send(
            &mut r,
            Input::Odometry,
            &i.odom_key(),
            odom(f64::NAN, 0.0, 0.0).to_cdr(),
            ms(1),
        )
        .unwrap_err();
        assert_eq!(e, RosInputError::NotFinite("odometry"));
        let e = send(
            &mut r,
            Input::Plan,
            &i.plan_key(),
            plan("map", &straight()).to_cdr(),
            ms(1),
        )
        .unwrap_err();
        assert!(e.to_string().contains("no transform"), "{e}");
        // A TwistStamped's hash where Twist is configured.
        let e = r
            .on_expert(
                &any_hash(&i.expert_key()).replace('*', TwistStamped::HASH),
                &Twist::planar(0.1, 0.0).to_cdr(),
                Some(&att()),
                ms(1),
            )
            .unwrap_err();
        assert!(matches!(e, RosInputError::TypeHash(_)), "{e}");
        assert_eq!(
            r.counts,
            RosCounts {
                no_attachment: 1,
                wrong_type_hash: 2,
                bad_cdr: 1,
                bad_scan: 2,
                not_finite: 1,
                plan_frame: 1,
            }
        );
        assert_eq!(r.agent.counts.bad_sensor_messages, 8);
        // The good sensors still stand: the next step is a normal one.
        let e = r
            .on_expert(
                &i.expert_key(),
                &Twist::planar(0.5, 0.0).to_cdr(),
                Some(&att()),
                ms(2),
            )
            .unwrap();
        assert!(r.agent.begin_step(&e, ms(2)).is_ok());
    }

    #[test]
    fn a_plan_in_the_map_frame_comes_through_the_newest_transform() {
        let mut r = ros_agent(false);
        feed(&mut r, ms(0));
        let i = r.cfg.interface.clone();
        // The odometry frame's origin at (1, 2) in the map, turned by 90°:
        // map (1, 3) is odom (1, 0).
        let tf = |x: f64, y: f64, yaw: f64, parent: &str, child: &str| {
            let mut t = ros2_wire::msgs::TransformStamped {
                header: header(parent),
                child_frame_id: child.into(),
                ..Default::default()
            };
            t.transform.translation.x = x;
            t.transform.translation.y = y;
            t.transform.rotation = Quaternion::yaw(yaw);
            TfMessage {
                transforms: vec![t],
            }
            .to_cdr()
        };
        let half_pi = std::f64::consts::FRAC_PI_2;
        r.on_sensor(
            Input::Tf,
            &i.tf_key(),
            &tf(1.0, 2.0, half_pi, "map", "odom"),
            Some(&att()),
            ms(1),
        )
        .unwrap();
        // Straight "north" in the map from the odom origin: straight ahead (+x) in odom.
        let north: Vec<[f64; 2]> = (0..=100).map(|k| [1.0, 2.0 + 0.1 * k as f64]).collect();
        send(
            &mut r,
            Input::Plan,
            &i.plan_key(),
            plan("map", &north).to_cdr(),
            ms(2),
        )
        .unwrap();
        let w = r.waypoint(ms(2)).unwrap();
        assert!((w[0] - 3.1).abs() < 1e-9 && w[1].abs() < 1e-9, "{w:?}");
        // The edge given the other way round (map's pose in odom) works too.
        let mut r = ros_agent(false);
        feed(&mut r, ms(0));
        r.on_sensor(
            Input::Tf,
            &i.tf_key(),
            &tf(-2.0, 1.0, -half_pi, "odom", "map"),
            Some(&att()),
            ms(1),
        )
        .unwrap();
        send(
            &mut r,
            Input::Plan,
            &i.plan_key(),
            plan("map", &north).to_cdr(),
            ms(2),
        )
        .unwrap();
        let w = r.waypoint(ms(2)).unwrap();
        assert!((w[0] - 3.1).abs() < 1e-9 && w[1].abs() < 1e-9, "{w:?}");
        // A non-finite transform is refused.
        let e = r
            .on_sensor(
                Input::Tf,
                &i.tf_key(),
                &tf(f64::NAN, 0.0, 0.0, "map", "odom"),
                Some(&att()),
                ms(3),
            )
            .unwrap_err();
        assert_eq!(e, RosInputError::NotFinite("a transform"));
    }

    #[test]
    fn stamped_commands_when_configured() {
        let mut r = ros_agent(true);
        feed(&mut r, ms(0));
        let i = r.cfg.interface.clone();
        let ts = TwistStamped {
            header: header("base_link"),
            twist: Twist::planar(0.3, -0.1),
        };
        let e = r
            .on_expert(&i.expert_key(), &ts.to_cdr(), Some(&att()), ms(5))
            .unwrap();
        assert_eq!((e.v, e.w), (0.3, -0.1));
        let stop = r.agent.shutdown();
        let out = TwistStamped::from_cdr(&r.command(&stop, Time { sec: 3, nanosec: 0 })).unwrap();
        assert_eq!(out.header.frame_id, "base_link");
        assert_eq!(out.header.stamp.sec, 3);
        assert_eq!((out.twist.linear.x, out.twist.angular.z), (0.0, 0.0));
        assert_eq!(
            r.diagnostics(Time::default()).status[0].level,
            DiagnosticStatus::ERROR
        );
    }
}
