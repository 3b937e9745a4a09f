//! The robot agent's decisions, free of I/O so they can be tested with a mock
//! clock: what it knows of the sensors, when they are stale, the observation it
//! sends, and which command it publishes for a reply (or its absence). The
//! clock is passed in: `now` is the time since the agent started.
//!
//! The rules, each with its test below:
//! - every expert command starts a control step; the agent asks the server for
//!   the certified action of that state (`begin_step`);
//! - the server's certified action is published when it arrives within the
//!   deadline, is well-formed, answers this request, lies within eps_max of
//!   this expert command and inside the robot's velocity limits (checked again
//!   here: defence in depth) (`finish_step`);
//! - otherwise the expert's command is published (always inside the trust
//!   region), with the reason, until the server answers again; an expert
//!   command outside the robot's velocity limits is clamped into them first,
//!   the reason saying so (`fallback`);
//! - with the safety layer on (the default, [`certificate::shield`]), every
//!   command the agent publishes is checked against the newest scan and the
//!   odometry's velocity by the same code the server runs: a certified
//!   action the check finds unsafe is refused (fallback); a fallback that is
//!   not safe is replaced by the safe command nearest it
//!   ([`CommandSource::Shielded`]) or, when none is, by braking
//!   ([`CommandSource::Brake`]) (`fallback`);
//! - on a base that executes commands late (`command_delay_periods`), the
//!   check runs after the commands the base still holds: the agent's last
//!   `command_delay_periods` published commands, the stop standing in for
//!   any before the first (`fallback`, `finish_step`);
//! - a reply outside the trust region is accepted only when the server says
//!   its safety layer chose it (`shielded_outside`, `brake`) and the agent's
//!   own check agrees: the command is safe (or is the stop) and the expert's
//!   is not (`finish_step`);
//! - the scan the check reads is the newest as received: a beam that is not a
//!   distance (NaN) is never free space (a lone one reads as the readings
//!   around it, a run of them as blocked: [`certificate::shield`]);
//! - an expert command that is not finite stops the robot: there is no trust
//!   region without its centre (`begin_step`);
//! - a scan, odometry or waypoint older than `stale_after` (or never received)
//!   publishes zero velocity instead;
//! - no expert command for `stale_after` (the planner is gone) publishes zero
//!   velocity, once per `stale_after` while it lasts (`tick`); the silence
//!   counts from the robot's first message, not the agent's start: an agent
//!   up before its robot has nothing to stop, and a stop it sent then would
//!   be taken for the robot's first command (`tick`);
//! - an agent asked to stop publishes zero velocity last (`shutdown`);
//! - the observation is assembled by protocol's one function, the simulator's
//!   too ([`protocol::observation`]); a pose jump larger than `reset_jump`
//!   restarts the scan window (a new episode, a relocalisation).

pub mod ros2;

use certificate::{Certifier, Obstacles, Shield, Situation};
use protocol::observation::{BeamCount, ObservationLayout, ScanWindow, waypoint_features};
use protocol::{
    ActReply, ActRequest, ActStatus, CommandSource, Message, Odometry, Scan, Twist, VelocityLimits,
};
use std::time::Duration;

#[derive(Debug, Clone)]
pub struct AgentConfig {
    pub robot: String,
    pub model: String,
    /// How long to wait for the server's answer (well inside the control period).
    pub deadline: Duration,
    /// Sensors (and the expert's command) older than this stop the robot.
    pub stale_after: Duration,
    /// The observation the model takes.
    pub layout: ObservationLayout,
    /// A pose jump larger than this (m) between odometry messages is a new
    /// episode (or a relocalisation): the scan window restarts.
    pub reset_jump: f64,
    /// Refuse a certified action farther than this from the expert, whatever
    /// eps_max the server claims (the smaller of the two binds). Default 1.0,
    /// the radius the paper preset's learner certifies (and its model card
    /// states): a peer answering the act key cannot widen it.
    pub max_deviation: f64,
    /// The robot's velocity limits: (v, w) outside them is refused too.
    pub limits: VelocityLimits,
    /// The safety layer the agent checks every command with (None: off),
    /// over the layout's scans.
    pub shield: Option<certificate::ShieldConfig>,
    /// The robot's footprint and acceleration limits, for the safety layer.
    pub body: protocol::RobotBody,
    /// How long the robot holds a command before the next (s).
    pub control_period: f64,
    /// Control periods the base executes each command late (actuation
    /// latency): the safety layer checks a command after those still queued.
    pub command_delay_periods: usize,
}

/// The default of [`AgentConfig::max_deviation`]: the paper preset's
/// certified radius (`system_tests` holds the two equal).
pub const DEFAULT_MAX_DEVIATION: f64 = 1.0;

/// The paper's control period (s).
pub const DEFAULT_CONTROL_PERIOD: f64 = 0.5;

impl AgentConfig {
    pub fn new(robot: &str, model: &str) -> Self {
        AgentConfig {
            shield: Some(certificate::ShieldConfig::default()),
            body: protocol::RobotBody::PAPER,
            control_period: DEFAULT_CONTROL_PERIOD,
            command_delay_periods: 0,
            robot: robot.into(),
            model: model.into(),
            deadline: Duration::from_millis(100),
            stale_after: Duration::from_millis(1500),
            layout: ObservationLayout::PAPER,
            reset_jump: 1.0,
            max_deviation: DEFAULT_MAX_DEVIATION,
            limits: VelocityLimits::PAPER,
        }
    }

    /// The safety layer these settings make (None: off).
    pub fn make_shield(&self) -> Result<Option<Shield>, certificate::ShieldError> {
        Shield::from_settings(self.shield, self.body, self.control_period, &self.layout)
    }
}

/// What the agent is doing, for the log: a change is logged with its reason.
#[derive(Debug, Clone, PartialEq)]
pub enum Mode {
    Starting,
    Policy,
    Fallback(String),
    Stop(String),
}

#[derive(Debug, Default, Clone)]
pub struct Counts {
    pub policy: u64,
    pub projected: u64,
    pub fallback: u64,
    pub stop: u64,
    /// Commands the safety layer chose: the server's (shielded, outside the
    /// trust region) or the agent's own on a fallback.
    pub shielded: u64,
    /// Maximal braking by the safety layer.
    pub brake: u64,
    pub bad_sensor_messages: u64,
}

pub struct Agent {
    pub cfg: AgentConfig,
    scans: ScanWindow,
    /// The newest scan as received (the safety layer's reading).
    newest: Vec<f32>,
    obstacles: Obstacles,
    /// Over the velocity box with the safety layer; Err: the layer's
    /// settings are invalid, and every fallback brakes.
    certifier: Option<Result<Certifier, String>>,
    scan_at: Option<Duration>,
    odom: Option<(Odometry, Duration)>,
    /// The waypoint in the odometry's frame, and when it came.
    waypoint: Option<([f64; 2], Duration)>,
    /// Since when the planner has been silent: the last expert command, or
    /// before the first the robot's first message (None: nothing heard yet).
    silent_since: Option<Duration>,
    pub mode: Mode,
    pub counts: Counts,
    next_request: u64,
    /// The last `command_delay_periods` commands published, oldest first:
    /// what a late base executes before the next.
    queued: std::collections::VecDeque<[f64; 2]>,
}

impl Agent {
    pub fn new(cfg: AgentConfig) -> Self {
        let certifier = match cfg.make_shield() {
            Ok(None) => None,
            Ok(Some(s)) => {
                Some(Certifier::new(cfg.limits, None, Some(s)).map_err(|e| e.to_string()))
            }
            Err(e) => Some(Err(e.to_string())),
        };
        Agent {
            scans: ScanWindow::new(cfg.layout),
            newest: Vec::new(),
            obstacles: Obstacles::default(),
            certifier,
            cfg,
            scan_at: None,
            odom: None,
            waypoint: None,
            silent_since: None,
            mode: Mode::Starting,
            counts: Counts::default(),
            next_request: 0,
            queued: std::collections::VecDeque::new(),
        }
    }

    /// A scan arrived at `now`; Err when it cannot be used (it is then ignored,
    /// and the scan goes stale if no good one follows).
    pub fn on_scan(&mut self, s: Scan, now: Duration) -> Result<(), BeamCount> {
        self.heard_robot(now);
        if let Err(e) = self.scans.push(&s.ranges) {
            self.counts.bad_sensor_messages += 1;
            return Err(e);
        }
        self.newest = s.ranges;
        self.scan_at = Some(now);
        Ok(())
    }

    pub fn on_odometry(&mut self, o: Odometry, now: Duration) {
        self.heard_robot(now);
        if let Some((prev, _)) = &self.odom {
            let jump = (o.pose[0] - prev.pose[0]).hypot(o.pose[1] - prev.pose[1]);
            if jump > self.cfg.reset_jump {
                // A new episode: the window must not mix two of them.
                self.scans.restart();
            }
        }
        self.odom = Some((o, now));
    }

    /// A message that is not what its topic carries, or not a message.
    pub fn on_bad_message(&mut self) {
        self.counts.bad_sensor_messages += 1;
    }

    /// The waypoint, in the frame of the odometry's pose.
    pub fn on_waypoint(&mut self, position: [f64; 2], now: Duration) {
        self.heard_robot(now);
        self.waypoint = Some((position, now));
    }

    /// The robot is there: the planner's silence counts from its first message.
    fn heard_robot(&mut self, now: Duration) {
        self.silent_since.get_or_insert(now);
    }

    /// Why the sensors cannot be used at `now`, if they cannot.
    pub fn stale(&self, now: Duration) -> Option<String> {
        let limit = self.cfg.stale_after;
        let check = |name: &str, at: Option<Duration>| match at {
            None => Some(format!("no {name} received yet")),
            Some(t) if now.saturating_sub(t) > limit => Some(format!(
                "{name} is {} ms old (limit {} ms)",
                now.saturating_sub(t).as_millis(),
                limit.as_millis()
            )),
            _ => None,
        };
        check("scan", self.scan_at)
            .or_else(|| check("odometry", self.odom.as_ref().map(|o| o.1)))
            .or_else(|| check("waypoint", self.waypoint.as_ref().map(|w| w.1)))
    }

    /// The observation in protocol's layout, assembled by its one function
    /// (the simulator's too): the scan window, v and w from the odometry, the
    /// waypoint's bearing and distance from the odometry's pose.
    pub fn observation(&self) -> Option<Vec<f32>> {
        let (odom, _) = self.odom.as_ref()?;
        let (wp, _) = self.waypoint.as_ref()?;
        self.scans
            .observation(odom.velocity, waypoint_features(odom.pose, *wp))
    }

    /// The request for this control step, or the stop command when the
    /// sensors are stale.
    pub fn begin_step(&mut self, expert: &Twist, now: Duration) -> Result<ActRequest, Twist> {
        self.silent_since = Some(now);
        if !(expert.v.is_finite() && expert.w.is_finite()) {
            return Err(self.stop(
                expert.seq,
                format!(
                    "the expert command ({}, {}) is not finite",
                    expert.v, expert.w
                ),
            ));
        }
        if let Some(reason) = self.stale(now) {
            return Err(self.stop(expert.seq, reason));
        }
        let Some(observation) = self.observation() else {
            return Err(self.stop(expert.seq, "no observation yet".into()));
        };
        self.next_request += 1;
        Ok(ActRequest {
            request_id: self.next_request,
            robot: self.cfg.robot.clone(),
            observation,
            expert: [expert.v as f32, expert.w as f32],
            velocity: self
                .odom
                .as_ref()
                .map(|(o, _)| [o.velocity[0] as f32, o.velocity[1] as f32])
                .unwrap_or([0.0; 2]),
        })
    }

    /// Called on every turn of the event loop: the stop command when no
    /// expert command has come for `stale_after` (the planner is gone), then
    /// again after each further `stale_after` while none comes; nothing
    /// before the robot's first message.
    pub fn tick(&mut self, now: Duration) -> Option<Twist> {
        let silent = now.saturating_sub(self.silent_since?);
        if silent <= self.cfg.stale_after {
            return None;
        }
        self.silent_since = Some(now);
        Some(self.stop(
            0,
            format!("no expert command for {} ms", silent.as_millis()),
        ))
    }

    /// The last command of an agent that is asked to stop (SIGINT, SIGTERM):
    /// zero velocity, so the robot does not go on with its last command.
    pub fn shutdown(&mut self) -> Twist {
        self.stop(0, "the robot agent is stopping".into())
    }

    /// `c` is published: a late base queues it.
    fn publishing(&mut self, c: [f64; 2]) {
        let n = self.cfg.command_delay_periods;
        if n == 0 {
            return;
        }
        self.queued.push_back(c);
        while self.queued.len() > n {
            self.queued.pop_front();
        }
    }

    fn stop(&mut self, seq: u64, reason: String) -> Twist {
        self.counts.stop += 1;
        self.mode = Mode::Stop(reason.clone());
        self.publishing([0.0; 2]);
        Twist {
            seq,
            stamp_us: 0,
            v: 0.0,
            w: 0.0,
            source: CommandSource::Stop,
            reason,
        }
    }

    /// The safety layer's answer for `c` (a command inside the limits) in
    /// the newest situation; None when the layer is off.
    fn shielded(&mut self, c: [f64; 2]) -> Option<Result<certificate::Certified, String>> {
        let certifier = match self.certifier.as_ref()? {
            Ok(c) => c,
            Err(e) => return Some(Err(format!("the safety layer's settings: {e}"))),
        };
        let velocity = self
            .odom
            .as_ref()
            .map(|(o, _)| o.velocity)
            .unwrap_or([0.0; 2]);
        let n = self.cfg.command_delay_periods;
        // The last n published, the stop before the first.
        let held = self.queued.len();
        let pending: Vec<[f64; 2]> = std::iter::repeat_n([0.0; 2], n.saturating_sub(held))
            .chain(self.queued.iter().skip(held.saturating_sub(n)).copied())
            .collect();
        let situation = Situation {
            pending: &pending,
            ..Situation::new(&self.newest, velocity)
        };
        Some(
            certifier
                .certify_with(c, c, Some(&situation), &mut self.obstacles)
                .map_err(|e| e.to_string()),
        )
    }

    fn fallback(&mut self, expert: &Twist, mut reason: String) -> Twist {
        let e = [expert.v, expert.w];
        if !(e[0].is_finite() && e[1].is_finite()) {
            return self.stop(
                expert.seq,
                format!("{reason}; the expert command is not finite"),
            );
        }
        let [v, w] = self.cfg.limits.clamp(e);
        if [v, w] != e {
            reason = format!(
                "{reason}; the expert command ({:.3}, {:.3}) was clamped into the velocity limits",
                e[0], e[1]
            );
        }
        let (mut cmd, mut source) = ([v, w], CommandSource::Fallback);
        match self.shielded([v, w]) {
            None => {}
            Some(Ok(c)) => match c.status {
                ActStatus::Shielded | ActStatus::ShieldedOutside => {
                    (cmd, source) = (c.action, CommandSource::Shielded);
                    reason = format!("{reason}; {}", c.reason);
                }
                ActStatus::Brake => {
                    (cmd, source) = (c.action, CommandSource::Brake);
                    reason = format!("{reason}; {}", c.reason);
                }
                _ => {}
            },
            Some(Err(why)) => {
                (cmd, source) = (self.cfg.limits.clamp([0.0, 0.0]), CommandSource::Brake);
                reason = format!(
                    "{reason}; the safety layer cannot read the situation ({why}): braking"
                );
            }
        }
        match source {
            CommandSource::Shielded => self.counts.shielded += 1,
            CommandSource::Brake => self.counts.brake += 1,
            _ => self.counts.fallback += 1,
        }
        self.mode = Mode::Fallback(reason.clone());
        self.publishing(cmd);
        Twist {
            seq: expert.seq,
            stamp_us: 0,
            v: cmd[0],
            w: cmd[1],
            source,
            reason,
        }
    }

    /// The command for `request` given what the server answered (`Err`: no
    /// answer in time, or a transport error).
    pub fn finish_step<E: std::fmt::Display>(
        &mut self,
        expert: &Twist,
        request: &ActRequest,
        answer: Result<Vec<u8>, E>,
    ) -> Twist {
        let bytes = match answer {
            Ok(b) => b,
            Err(e) => return self.fallback(expert, format!("server: {e}")),
        };
        let r: ActReply = match Message::decode(&bytes) {
            Ok(Message::ActReply(r)) => r,
            Ok(Message::ErrorReply(e)) => {
                return self.fallback(expert, format!("server error {}: {}", e.code, e.message));
            }
            Ok(other) => {
                return self.fallback(expert, format!("unexpected {:?} reply", other.kind()));
            }
            Err(e) => return self.fallback(expert, format!("malformed reply: {e}")),
        };
        if r.request_id != request.request_id {
            return self.fallback(
                expert,
                format!(
                    "reply to request {} while waiting for {}",
                    r.request_id, request.request_id
                ),
            );
        }
        let d = (r.certified[0] - expert.v).hypot(r.certified[1] - expert.w);
        let bound = self.cfg.max_deviation.min(r.eps_max);
        // f32 transport of the expert: allow its rounding. NaN fails too.
        let within = d.partial_cmp(&(bound + 1e-6)).is_some_and(|o| o.is_le());
        if !within {
            let outside = matches!(r.status, ActStatus::ShieldedOutside | ActStatus::Brake)
                && self.cfg.limits.contains(r.certified, 1e-9);
            if !(outside && self.agrees_outside(expert, &r)) {
                return self.fallback(
                    expert,
                    format!("certified action {d:.4} from the expert, beyond {bound}"),
                );
            }
        }
        if !self.cfg.limits.contains(r.certified, 1e-9) {
            return self.fallback(
                expert,
                format!(
                    "certified action ({:.3}, {:.3}) is outside the velocity limits",
                    r.certified[0], r.certified[1]
                ),
            );
        }
        if r.status == ActStatus::Expert {
            return self.fallback(expert, format!("server fell back: {}", r.reason));
        }
        // Defence in depth: the agent's own safety check of what it publishes.
        if r.status != ActStatus::Brake
            && let Some(Ok(c)) = self.shielded(r.certified)
            && c.status.is_shield()
        {
            return self.fallback(
                expert,
                format!(
                    "the server's command ({:.3}, {:.3}) is not safe by the agent's check: {}",
                    r.certified[0], r.certified[1], c.reason
                ),
            );
        }
        let source = match r.status {
            ActStatus::Projected => {
                self.counts.projected += 1;
                CommandSource::Projected
            }
            ActStatus::Shielded | ActStatus::ShieldedOutside => {
                self.counts.shielded += 1;
                CommandSource::Shielded
            }
            ActStatus::Brake => {
                self.counts.brake += 1;
                CommandSource::Brake
            }
            ActStatus::Policy | ActStatus::Expert => {
                self.counts.policy += 1;
                CommandSource::Policy
            }
        };
        self.mode = Mode::Policy;
        self.publishing(r.certified);
        Twist {
            seq: expert.seq,
            stamp_us: 0,
            v: r.certified[0],
            w: r.certified[1],
            source,
            reason: r.reason,
        }
    }

    /// Whether the agent's own safety layer agrees that no command near the
    /// expert is safe, so that a reply outside the trust region may be
    /// executed: the expert's command is not safe, and the reply is (or is
    /// the stop).
    fn agrees_outside(&mut self, expert: &Twist, r: &ActReply) -> bool {
        let e = self.cfg.limits.clamp([expert.v, expert.w]);
        let expert_unsafe = matches!(self.shielded(e), Some(Ok(c)) if c.status.is_shield());
        let stop = self.cfg.limits.clamp([0.0, 0.0]);
        let reply_ok = match self.shielded(r.certified) {
            Some(Ok(c)) => {
                !c.status.is_shield() || (r.status == ActStatus::Brake && r.certified == stop)
            }
            _ => false,
        };
        expert_unsafe && reply_ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    fn cfg() -> AgentConfig {
        let mut c = AgentConfig::new("r1", "m");
        c.layout = ObservationLayout {
            history: 3,
            beams: 4,
            range_max: 3.5,
        };
        c.stale_after = ms(300);
        c
    }

    fn scan(seq: u64, r: f32) -> Scan {
        Scan {
            seq,
            stamp_us: 0,
            range_max: 3.5,
            ranges: vec![r, r, 9.0, r],
        }
    }

    fn odom(x: f64) -> Odometry {
        Odometry {
            seq: 1,
            stamp_us: 0,
            pose: [x, 0.0, 0.0],
            velocity: [0.5, 0.1],
        }
    }

    fn expert(seq: u64) -> Twist {
        Twist {
            seq,
            stamp_us: 0,
            v: 0.6,
            w: 0.0,
            source: CommandSource::Planner,
            reason: String::new(),
        }
    }

    fn reply(id: u64, certified: [f64; 2], status: ActStatus) -> Vec<u8> {
        Message::ActReply(ActReply {
            request_id: id,
            status,
            reason: if status == ActStatus::Expert {
                "non-finite output".into()
            } else {
                String::new()
            },
            model: "m".into(),
            model_version: 1,
            certified,
            raw: certified,
            deviation: 0.0,
            eps_max: 0.5,
        })
        .encode()
        .unwrap()
    }

    fn ready(a: &mut Agent, now: Duration) {
        a.on_scan(scan(1, 1.0), now).unwrap();
        a.on_odometry(odom(0.0), now);
        a.on_waypoint([3.0, 4.0], now);
    }

    #[test]
    fn observation_layout_pads_the_window_and_clips_ranges() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        a.on_scan(scan(2, 2.0), ms(10)).unwrap();
        let o = a.observation().unwrap();
        assert_eq!(o.len(), 3 * 4 + 5);
        // oldest repeated, then the two scans; 9.0 clipped to 3.5.
        assert_eq!(&o[..4], &[1.0, 1.0, 3.5, 1.0]);
        assert_eq!(&o[4..8], &[1.0, 1.0, 3.5, 1.0]);
        assert_eq!(&o[8..12], &[2.0, 2.0, 3.5, 2.0]);
        // The robot at the origin facing +x: the waypoint (3, 4) is at atan2(4, 3).
        let b = 4f64.atan2(3.0);
        assert_eq!(&o[12..], &[0.5, 0.1, b.sin() as f32, b.cos() as f32, 5.0]);
    }

    #[test]
    fn a_silent_planner_stops_the_robot_once_per_period() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        assert!(a.tick(ms(300)).is_none(), "300 ms is not yet stale");
        let t = a.tick(ms(301)).unwrap();
        assert_eq!((t.v, t.w, t.source), (0.0, 0.0, CommandSource::Stop));
        assert!(
            t.reason.contains("no expert command for 301 ms"),
            "{}",
            t.reason
        );
        assert!(matches!(a.mode, Mode::Stop(_)));
        assert!(a.tick(ms(400)).is_none(), "not again within the period");
        assert!(a.tick(ms(602)).is_some(), "again after another period");
        // An expert command (with fresh sensors) resets the clock.
        ready(&mut a, ms(700));
        assert!(a.begin_step(&expert(1), ms(700)).is_ok());
        assert!(a.tick(ms(1000)).is_none());
        assert!(a.tick(ms(1001)).is_some());
        assert_eq!(a.counts.stop, 3);
    }

    #[test]
    fn an_agent_up_before_its_robot_stops_nothing_until_the_robot_speaks() {
        let mut a = Agent::new(cfg());
        assert!(
            a.tick(ms(5000)).is_none(),
            "no robot heard: nothing to stop"
        );
        assert_eq!(a.counts.stop, 0);
        // The robot's first message starts the count, whatever it is.
        a.on_odometry(odom(0.0), ms(6000));
        assert!(a.tick(ms(6300)).is_none());
        assert!(a.tick(ms(6301)).is_some(), "a robot without its planner");
        let mut a = Agent::new(cfg());
        a.on_scan(scan(1, 1.0), ms(9000)).unwrap();
        assert!(a.tick(ms(9301)).is_some());
    }

    #[test]
    fn a_pose_jump_restarts_the_window() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        a.on_scan(scan(2, 2.0), ms(10)).unwrap();
        a.on_scan(scan(3, 3.0), ms(20)).unwrap();
        a.on_odometry(odom(5.0), ms(20));
        let o = a.observation().unwrap();
        assert!(o[..12].chunks(4).all(|s| s[0] == 3.0), "{o:?}");
    }

    #[test]
    fn stale_or_missing_sensors_stop_the_robot() {
        let mut a = Agent::new(cfg());
        let e = expert(7);
        let t = a.begin_step(&e, ms(0)).unwrap_err();
        assert_eq!(
            (t.v, t.w, t.source, t.seq),
            (0.0, 0.0, CommandSource::Stop, 7)
        );
        assert!(t.reason.contains("no scan"), "{}", t.reason);
        ready(&mut a, ms(0));
        assert!(a.begin_step(&e, ms(300)).is_ok());
        let t = a.begin_step(&e, ms(301)).unwrap_err();
        assert!(t.reason.contains("scan is 301 ms old"), "{}", t.reason);
        assert_eq!(a.counts.stop, 2);
    }

    #[test]
    fn a_scan_of_the_wrong_size_is_refused() {
        let mut a = Agent::new(cfg());
        let mut s = scan(1, 1.0);
        s.ranges.push(1.0);
        assert!(
            a.on_scan(s, ms(0))
                .unwrap_err()
                .to_string()
                .contains("5 beams")
        );
        assert_eq!(a.counts.bad_sensor_messages, 1);
    }

    #[test]
    fn replies_are_checked_and_anything_wrong_falls_back_to_the_expert() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        let e = expert(3);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let id = req.request_id;
        // A good projected reply goes out as it is.
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, &str>(reply(id, [0.9, 0.2], ActStatus::Projected)),
        );
        assert_eq!((t.v, t.w, t.source), (0.9, 0.2, CommandSource::Projected));
        assert_eq!(a.mode, Mode::Policy);
        let cases: Vec<(Result<Vec<u8>, &str>, &str)> = vec![
            (Err("no reply within 100 ms"), "no reply"),
            (
                Ok(reply(id + 1, [0.6, 0.0], ActStatus::Policy)),
                "reply to request",
            ),
            (Ok(reply(id, [1.2, 0.0], ActStatus::Policy)), "beyond 0.5"),
            (
                Ok(reply(id, [0.6, 0.0], ActStatus::Expert)),
                "server fell back",
            ),
            (Ok(b"garbage".to_vec()), "malformed"),
            (
                Ok(Message::ErrorReply(protocol::ErrorReply {
                    request_id: id,
                    code: 404,
                    message: "no model".into(),
                })
                .encode()
                .unwrap()),
                "server error 404",
            ),
        ];
        for (answer, why) in cases {
            let t = a.finish_step(&e, &req, answer);
            assert_eq!(
                (t.v, t.w, t.source, t.seq),
                (0.6, 0.0, CommandSource::Fallback, 3)
            );
            assert!(t.reason.contains(why), "{} vs {why}", t.reason);
            assert!(matches!(a.mode, Mode::Fallback(_)));
        }
        // And back to the policy as soon as a good answer comes.
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, &str>(reply(id, [0.7, 0.1], ActStatus::Policy)),
        );
        assert_eq!(t.source, CommandSource::Policy);
        assert_eq!(a.counts.fallback, 6);
    }

    #[test]
    fn commands_outside_the_velocity_limits_are_refused() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        let mut e = expert(1);
        e.v = 0.9;
        let req = a.begin_step(&e, ms(1)).unwrap();
        // Within eps_max of the expert, but faster than the robot may go.
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, &str>(reply(req.request_id, [1.2, 0.0], ActStatus::Policy)),
        );
        assert_eq!(t.source, CommandSource::Fallback);
        assert!(t.reason.contains("velocity limits"), "{}", t.reason);
    }

    #[test]
    fn the_agent_bound_overrides_a_generous_server() {
        let mut c = cfg();
        c.max_deviation = 0.1;
        let mut a = Agent::new(c);
        ready(&mut a, ms(0));
        let e = expert(1);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, &str>(reply(req.request_id, [0.9, 0.0], ActStatus::Policy)),
        );
        assert_eq!(t.source, CommandSource::Fallback);
    }

    #[test]
    fn an_expert_outside_the_limits_is_clamped_when_it_is_executed() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        let mut e = expert(1);
        (e.v, e.w) = (1.4, -2.0);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert_eq!((t.v, t.w, t.source), (1.0, -1.5, CommandSource::Fallback));
        assert!(t.reason.contains("clamped"), "{}", t.reason);
        // The server's own expert answer is executed clamped too.
        let req = a.begin_step(&e, ms(2)).unwrap();
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, &str>(reply(req.request_id, [1.0, -1.5], ActStatus::Expert)),
        );
        assert_eq!((t.v, t.w, t.source), (1.0, -1.5, CommandSource::Fallback));
        // Inside the limits nothing changes.
        let e = expert(2);
        let req = a.begin_step(&e, ms(3)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert_eq!((t.v, t.w), (e.v, e.w));
        assert!(!t.reason.contains("clamped"), "{}", t.reason);
    }

    #[test]
    fn a_non_finite_expert_stops_the_robot() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        let mut e = expert(1);
        e.w = f64::NAN;
        let t = a.begin_step(&e, ms(1)).unwrap_err();
        assert_eq!((t.v, t.w, t.source), (0.0, 0.0, CommandSource::Stop));
        assert!(t.reason.contains("not finite"), "{}", t.reason);
    }

    #[test]
    fn a_stopping_agent_leaves_the_robot_still() {
        let mut a = Agent::new(cfg());
        ready(&mut a, ms(0));
        let t = a.shutdown();
        assert_eq!((t.v, t.w, t.source), (0.0, 0.0, CommandSource::Stop));
    }

    /// An agent whose newest scan shows a wall `d` m straight ahead (beam 2
    /// of the test layout's 4), its robot moving at `v` m/s.
    fn facing_a_wall(d: f32, v: f64) -> Agent {
        situated(vec![3.5, 3.5, d, 3.5], v)
    }

    fn situated(ranges: Vec<f32>, v: f64) -> Agent {
        let mut a = Agent::new(cfg());
        a.on_scan(
            Scan {
                seq: 1,
                stamp_us: 0,
                range_max: 3.5,
                ranges,
            },
            ms(0),
        )
        .unwrap();
        a.on_odometry(
            Odometry {
                seq: 1,
                stamp_us: 0,
                pose: [0.0, 0.0, 0.0],
                velocity: [v, 0.0],
            },
            ms(0),
        );
        a.on_waypoint([3.0, 0.0], ms(0));
        a
    }

    #[test]
    fn a_fallback_into_a_wall_is_shielded_or_braked() {
        // No answer; the expert drives on at 0.6 m/s into a wall 0.4 m ahead.
        let mut a = facing_a_wall(0.4, 0.5);
        let e = expert(3);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert!(
            matches!(t.source, CommandSource::Shielded | CommandSource::Brake),
            "{t:?}"
        );
        assert!(t.v < 0.6, "{t:?}");
        assert!(t.reason.contains("timeout"), "{}", t.reason);
        assert_eq!(a.counts.shielded + a.counts.brake, 1);
        // The same with the safety layer off: the expert as it is.
        let mut c = cfg();
        c.shield = None;
        let mut a = Agent::new(c);
        ready(&mut a, ms(0));
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert_eq!((t.v, t.source), (0.6, CommandSource::Fallback));
    }

    #[test]
    fn a_late_base_is_checked_after_the_command_it_still_holds() {
        // A wall 1 m ahead at 0.5 m/s: (0.8, 0) held for a period and then
        // braked stops short of it, but not after a period of the same.
        let run = |delay: usize| {
            let mut a = facing_a_wall(1.0, 0.5);
            a.cfg.command_delay_periods = delay;
            let mut sources = Vec::new();
            for (k, at) in [(5, 1), (6, 2)] {
                let e = expert(k);
                let req = a.begin_step(&e, ms(at)).unwrap();
                let answer = reply(req.request_id, [0.8, 0.0], ActStatus::Policy);
                let t = a.finish_step(&e, &req, Ok::<_, String>(answer));
                sources.push((t.source, t.v));
            }
            sources
        };
        assert_eq!(
            run(0),
            vec![(CommandSource::Policy, 0.8), (CommandSource::Policy, 0.8)]
        );
        let late = run(1);
        assert_eq!(late[0], (CommandSource::Policy, 0.8), "{late:?}");
        assert!(
            matches!(late[1].0, CommandSource::Shielded | CommandSource::Brake) && late[1].1 < 0.8,
            "{late:?}"
        );
    }

    #[test]
    fn an_unsafe_certified_action_is_refused_by_the_agents_own_check() {
        let mut a = facing_a_wall(0.35, 0.5);
        let e = expert(4);
        let req = a.begin_step(&e, ms(1)).unwrap();
        // Within eps_max of the expert and the limits, but into the wall.
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, String>(reply(req.request_id, [0.8, 0.0], ActStatus::Policy)),
        );
        assert_ne!(t.source, CommandSource::Policy, "{t:?}");
        assert!(
            t.reason.contains("not safe by the agent's check"),
            "{}",
            t.reason
        );
    }

    #[test]
    fn a_reply_outside_the_trust_region_needs_the_agents_agreement() {
        let e = expert(5);
        // The wall is 0.3 m ahead at 0.5 m/s: nothing near the expert is
        // safe, the server brakes (1.0 from an expert at 0.6: beyond 0.5).
        let mut a = facing_a_wall(0.3, 0.5);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, String>(reply(req.request_id, [0.0, 0.0], ActStatus::Brake)),
        );
        assert_eq!(
            (t.v, t.w, t.source),
            (0.0, 0.0, CommandSource::Brake),
            "{t:?}"
        );
        // A clear road: the agent's check finds the expert safe, so a
        // "shielded outside" reply far from it is refused.
        let mut a = facing_a_wall(3.4, 0.5);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(
            &e,
            &req,
            Ok::<_, String>(reply(
                req.request_id,
                [-0.2, 1.5],
                ActStatus::ShieldedOutside,
            )),
        );
        assert_eq!(t.source, CommandSource::Fallback, "{t:?}");
        assert_eq!((t.v, t.w), (0.6, 0.0));
    }

    #[test]
    fn a_beam_that_is_not_a_distance_is_never_free_space() {
        // A lone NaN among a wall's readings reads as the wall; the window
        // reads it as no return, as the observation layout says.
        let mut a = situated(vec![3.5, 0.3, f32::NAN, 0.3], 0.0);
        let o = a.observation().unwrap();
        assert_eq!(o[2], 3.5);
        let e = expert(6);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert!(
            matches!(t.source, CommandSource::Shielded | CommandSource::Brake),
            "NaN within a wall is not free space: {t:?}"
        );
        // Among free beams it reads as them (a dropped return): the expert.
        let mut a = situated(vec![3.5, 3.5, f32::NAN, 3.5], 0.0);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert_eq!(t.source, CommandSource::Fallback, "{t:?}");
        // A blind scan blocks every direction.
        let mut a = situated(vec![f32::NAN; 4], 0.0);
        let req = a.begin_step(&e, ms(1)).unwrap();
        let t = a.finish_step(&e, &req, Err::<Vec<u8>, _>("timeout"));
        assert!(
            matches!(t.source, CommandSource::Shielded | CommandSource::Brake),
            "a blind scan is not free space: {t:?}"
        );
        assert!(t.v.abs() < 1e-9, "{t:?}");
    }
}
