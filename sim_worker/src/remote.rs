//! The simulator on the zenoh network (protocol/README.md):
//! - [`RemotePolicy`]: an evaluation controller whose commands come from the
//!   server's `act` queryable (the production path, certified there);
//! - [`TrainWorker`]: a sim worker of a server-hosted training run, the one
//!   episode collector ([`crate::collector`]) with the newest published actor
//!   plus exploration noise as its behaviour (the noisy expert until the first
//!   actor), sending transitions and honouring the learner's backpressure;
//! - [`Body`]: a simulated robot in real time: it publishes scan, odometry,
//!   waypoint and the expert's command, and executes the velocity command it
//!   receives (zero when none comes in time, as a robot's watchdog would).

use crate::collector::{
    Action, Behaviour, CollectError, Collected, Collector, CollectorConfig, Flow, Noise, Phase,
    Sink, StepState,
};
use crate::controller::Controller;
use crate::map::Map;
use crate::policy::{OnnxPolicy, PolicyOutput, PolicySession};
use crate::robot::Twist;
use crate::scenario::EpisodeSpec;
use crate::world::{Observation, Outcome, SimError, World, WorldConfig};
use planners::PlannerKind;
use protocol::{
    ActRequest, ActStatus, CommandSource, EpisodeRecord, Message, TransitionBatch, WireTransition,
    keys,
};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Why a remote action could not be used.
#[derive(Debug, thiserror::Error)]
pub enum AskError {
    #[error(transparent)]
    Query(#[from] node::QueryError),
    #[error("malformed reply: {0}")]
    Malformed(#[from] protocol::DecodeError),
    #[error("server error {code}: {message}")]
    Server { code: u16, message: String },
    #[error("unexpected {0:?} reply")]
    Unexpected(protocol::Kind),
}

/// Counters of a [`RemotePolicy`] (shared by all its episode controllers).
#[derive(Debug, Default)]
pub struct RemoteStats {
    pub policy: AtomicU64,
    pub projected: AtomicU64,
    pub server_expert: AtomicU64,
    /// The server's safety layer chose the command.
    pub shielded: AtomicU64,
    pub fallback: AtomicU64,
}

/// Evaluation through the server: every command is the server's certified action
/// for this state; a missing or bad reply executes the expert's command.
pub struct RemotePolicy {
    pub name: String,
    pub session: zenoh::Session,
    pub deadline: Duration,
    pub stats: Arc<RemoteStats>,
    /// The robot's name its requests carry (empty: none).
    pub robot: String,
    next_id: u64,
}

impl RemotePolicy {
    pub fn new(
        name: &str,
        session: zenoh::Session,
        deadline: Duration,
        stats: Arc<RemoteStats>,
    ) -> Self {
        RemotePolicy {
            name: name.to_string(),
            session,
            deadline,
            stats,
            robot: String::new(),
            next_id: 1,
        }
    }

    /// The same, asking as robot `robot`.
    pub fn as_robot(self, robot: &str) -> Self {
        RemotePolicy {
            robot: robot.to_string(),
            ..self
        }
    }

    /// Ask the server; Err(why) when the expert's command must be used.
    pub fn ask(&mut self, obs: &[f32], expert: Twist, velocity: Twist) -> Result<Twist, AskError> {
        self.next_id += 1;
        let req = Message::ActRequest(ActRequest {
            request_id: self.next_id,
            robot: self.robot.clone(),
            observation: obs.to_vec(),
            expert: [expert.v as f32, expert.w as f32],
            velocity: [velocity.v as f32, velocity.w as f32],
        })
        .encode()?;
        let bytes = node::query(&self.session, &keys::act(&self.name), req, self.deadline)?;
        match Message::decode(&bytes)? {
            Message::ActReply(r) => {
                match r.status {
                    ActStatus::Policy => &self.stats.policy,
                    ActStatus::Projected => &self.stats.projected,
                    ActStatus::Expert => &self.stats.server_expert,
                    ActStatus::Shielded | ActStatus::ShieldedOutside | ActStatus::Brake => {
                        &self.stats.shielded
                    }
                }
                .fetch_add(1, Ordering::Relaxed);
                Ok(Twist::new(r.certified[0], r.certified[1]))
            }
            Message::ErrorReply(e) => Err(AskError::Server {
                code: e.code,
                message: e.message,
            }),
            other => Err(AskError::Unexpected(other.kind())),
        }
    }
}

impl Controller for RemotePolicy {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn reset(&mut self) {}
    fn act(&mut self, world: &World, obs: &Observation, expert: Twist) -> Twist {
        match self.ask(obs.as_slice(), expert, world.robot.vel) {
            Ok(t) => t,
            Err(_) => {
                self.stats.fallback.fetch_add(1, Ordering::Relaxed);
                expert
            }
        }
    }
}

/// A sim worker of a server-hosted training run.
#[derive(Debug, Clone)]
pub struct TrainWorkerConfig {
    pub run: String,
    pub worker: String,
    pub endpoints: node::Endpoints,
    pub expert: PlannerKind,
    pub world: WorldConfig,
    /// Seed, noise levels and step limit (`end_step`: stop after this many
    /// steps; None: until the run finishes). A worker has no warm-up of its
    /// own: it acts with the noisy expert until the first actor arrives.
    pub collector: CollectorConfig,
    /// Transitions per batch sent to the learner.
    pub batch: usize,
    /// How long to keep trying when the server does not answer.
    pub server_timeout: Duration,
    /// Append a JSON line per acknowledged batch (Unix ms, transitions, the
    /// learner's updates) here, written as each acknowledgement arrives: a
    /// record of what the server took that survives the worker being killed.
    pub ack_log: Option<std::path::PathBuf>,
}

impl TrainWorkerConfig {
    pub fn new(run: &str, worker: &str, endpoints: node::Endpoints) -> Self {
        TrainWorkerConfig {
            run: run.into(),
            worker: worker.into(),
            endpoints,
            expert: PlannerKind::Dwa,
            world: WorldConfig::default(),
            collector: CollectorConfig::new(1),
            batch: 64,
            server_timeout: Duration::from_secs(120),
            ack_log: None,
        }
    }
}

/// What a training worker did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TrainWorkerReport {
    pub env_steps: u64,
    pub episodes: u64,
    pub transitions_acked: u64,
    /// Times the learner said "busy" and a batch was sent again.
    pub deferred: u64,
    pub actor_versions_seen: u32,
    pub last_actor_version: u32,
    pub finished_by_server: bool,
    /// The learner's update count at the last acknowledgement.
    pub server_updates: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("{0:?}: names are 1-64 characters of [A-Za-z0-9_.-]")]
    Name(String),
    #[error("batch must be 1..={}", protocol::MAX_BATCH)]
    Batch,
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Node(#[from] node::NodeError),
    #[error(transparent)]
    Collect(#[from] CollectError),
    #[error("the acknowledgement log {path}: {source}")]
    AckLog {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// Why a batch could not be delivered.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    #[error("the learner refused a batch ({code}): {message}")]
    Refused { code: u16, message: String },
    #[error("unexpected {0:?} reply")]
    Unexpected(protocol::Kind),
    #[error("malformed ack: {0}")]
    Malformed(#[from] protocol::DecodeError),
    #[error("writing the acknowledgement log: {0}")]
    AckLog(#[source] std::io::Error),
    #[error("no learner answered for {} s: {last}", .after.as_secs())]
    Silent {
        after: Duration,
        #[source]
        last: node::QueryError,
    },
}

pub struct TrainWorker {
    cfg: TrainWorkerConfig,
    map: Arc<Map>,
}

impl TrainWorker {
    pub fn new(cfg: TrainWorkerConfig, map: Arc<Map>) -> Result<Self, WorkerError> {
        for n in [&cfg.run, &cfg.worker] {
            if !keys::valid_name(n) {
                return Err(WorkerError::Name(n.clone()));
            }
        }
        if cfg.batch == 0 || cfg.batch > protocol::MAX_BATCH {
            return Err(WorkerError::Batch);
        }
        cfg.world.validate()?;
        cfg.collector
            .validate()
            .map_err(|e| SimError::Config(e.to_string()))?;
        Ok(TrainWorker { cfg, map })
    }

    /// Run until the server says the run is finished, the step limit, or `stop()`.
    pub fn run(&self, stop: &dyn Fn() -> bool) -> Result<TrainWorkerReport, WorkerError> {
        let cfg = &self.cfg;
        let session = node::open(&cfg.endpoints)?;
        let _token = node::alive(&session, "worker", &cfg.worker)?;
        let latest = newest_actor(&session, &cfg.run)?;
        let low = cfg.world.robot.action_low();
        let high = cfg.world.robot.action_high();
        let mut collector = Collector::new(
            self.map.clone(),
            cfg.world.clone(),
            cfg.expert,
            cfg.collector.clone(),
            vec![low.v as f32, low.w as f32],
            vec![high.v as f32, high.w as f32],
        )?;
        // The version acting now, which each batch names.
        let acting = std::cell::Cell::new(0u32);
        let mut behaviour = ActorBehaviour {
            run: cfg.run.clone(),
            worker: cfg.worker.clone(),
            layout: cfg.world.observation_layout(),
            latest: latest.actor.clone(),
            actor: None,
            acting: &acting,
            seen: 0,
            stop,
        };
        let ack_log = match &cfg.ack_log {
            Some(path) => Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)
                    .map_err(|source| WorkerError::AckLog {
                        path: path.clone(),
                        source,
                    })?,
            ),
            None => None,
        };
        let mut sink = BatchSink {
            cfg,
            ack_log,
            session: &session,
            pending: Vec::with_capacity(cfg.batch),
            report: TrainWorkerReport::default(),
            acting: &acting,
            stop,
        };
        let r = collector.run(&mut behaviour, &mut sink);
        drop(latest);
        let c = r?;
        let mut report = sink.report;
        report.env_steps = c.steps;
        report.episodes = c.episodes;
        report.actor_versions_seen = behaviour.seen;
        report.last_actor_version = behaviour.actor.as_ref().map_or(0, |(v, _)| *v);
        Ok(report)
    }
}

/// The newest `ActorVersion` of a run, from its publisher or (joining late)
/// a get; the subscriber lives as long as this does.
struct NewestActor {
    actor: Arc<Mutex<Option<protocol::ActorVersion>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

fn newest_actor(session: &zenoh::Session, run: &str) -> Result<NewestActor, node::NodeError> {
    let actor: Arc<Mutex<Option<protocol::ActorVersion>>> = Arc::new(Mutex::new(None));
    let offer = {
        let actor = actor.clone();
        move |m: protocol::ActorVersion| {
            let mut g = actor.lock().expect("actor lock");
            if g.as_ref().is_none_or(|a| a.version < m.version) {
                *g = Some(m);
            }
        }
    };
    let key = keys::actor(run);
    let on_put = offer.clone();
    let sub = session
        .declare_subscriber(key.clone())
        .callback(move |s| {
            if let Ok(Message::ActorVersion(m)) = Message::decode(&s.payload().to_bytes()) {
                on_put(m);
            }
        })
        .wait()
        .map_err(|source| node::NodeError::Declare {
            what: "the actor subscriber",
            key: key.clone(),
            source,
        })?;
    if let Ok(bytes) = node::query(session, &key, Vec::new(), Duration::from_secs(1))
        && let Ok(Message::ActorVersion(m)) = Message::decode(&bytes)
    {
        offer(m);
    }
    Ok(NewestActor { actor, _sub: sub })
}

/// A worker's behaviour: the newest published actor (ONNX, run here) plus
/// exploration noise; the noisy expert before the first one.
struct ActorBehaviour<'s> {
    run: String,
    worker: String,
    layout: protocol::ObservationLayout,
    latest: Arc<Mutex<Option<protocol::ActorVersion>>>,
    actor: Option<(u32, PolicySession)>,
    acting: &'s std::cell::Cell<u32>,
    seen: u32,
    stop: &'s dyn Fn() -> bool,
}

impl Behaviour for ActorBehaviour<'_> {
    fn prepare(&mut self, _step: u64) -> Result<Flow, CollectError> {
        if (self.stop)() {
            return Ok(Flow::Stop);
        }
        let newer = self
            .latest
            .lock()
            .expect("actor lock")
            .as_ref()
            .filter(|m| self.actor.as_ref().is_none_or(|(v, _)| *v < m.version))
            .cloned();
        if let Some(m) = newer {
            let origin = format!("actor version {}", m.version);
            match OnnxPolicy::from_bytes(&self.run, &origin, m.onnx, self.layout).and_then(|p| {
                if p.card.output != PolicyOutput::Command || p.wants_expert {
                    return Err(crate::policy::PolicyError::Model {
                        path: origin.clone(),
                        message: "not a command actor taking obs only".into(),
                    });
                }
                p.session()
            }) {
                Ok(s) => {
                    self.seen += 1;
                    self.acting.set(m.version);
                    self.actor = Some((m.version, s));
                }
                Err(e) => {
                    tracing::warn!("worker {}: ignoring actor {}: {e}", self.worker, m.version);
                    // Do not retry the same broken version.
                    let mut g = self.latest.lock().expect("actor lock");
                    if g.as_ref().is_some_and(|a| a.version == m.version) {
                        *g = None;
                    }
                }
            }
        }
        Ok(Flow::Continue)
    }

    fn has_policy(&self) -> bool {
        self.actor.is_some()
    }

    fn act(
        &mut self,
        s: &StepState<'_>,
        phase: Phase,
        noise: &mut Noise,
    ) -> Result<Action, CollectError> {
        let ae = [s.expert.v as f32, s.expert.w as f32];
        let a = match (phase, self.actor.as_mut()) {
            (Phase::Explore, Some((_, session))) => match session.infer(s.observation, ae) {
                Ok(v) if v.len() == 2 && v.iter().all(|x| x.is_finite()) => {
                    noise.gaussian(&v, Phase::Explore)
                }
                _ => noise.gaussian(&ae, Phase::Warmup),
            },
            _ => noise.gaussian(&ae, Phase::Warmup),
        };
        Ok(Action::command(a))
    }
}

/// A worker's sink: transitions in batches to the learner (honouring its
/// backpressure), episode records published as they end.
struct BatchSink<'a> {
    cfg: &'a TrainWorkerConfig,
    ack_log: Option<std::fs::File>,
    session: &'a zenoh::Session,
    pending: Vec<WireTransition>,
    report: TrainWorkerReport,
    acting: &'a std::cell::Cell<u32>,
    stop: &'a dyn Fn() -> bool,
}

enum Sent {
    Accepted(protocol::TrainAck),
    Finished,
    Stopped,
}

impl Sink for BatchSink<'_> {
    fn push(&mut self, c: Collected) -> Result<Flow, CollectError> {
        self.pending.push(c.transition);
        if self.pending.len() >= self.cfg.batch {
            match self.send().map_err(CollectError::sink)? {
                Sent::Finished => {
                    self.report.finished_by_server = true;
                    return Ok(Flow::Stop);
                }
                Sent::Accepted(a) => self.report.server_updates = a.updates,
                Sent::Stopped => return Ok(Flow::Stop),
            }
        }
        if let Some(e) = c.episode_end {
            let rec = Message::EpisodeRecord(EpisodeRecord {
                run: self.cfg.run.clone(),
                worker: self.cfg.worker.clone(),
                episode: e.episode,
                seed: e.seed,
                outcome: e.outcome,
                steps: e.steps as u32,
                episode_return: e.episode_return,
                proximity_pct: e.proximity_pct,
                stuck_pct: e.stuck_pct,
                collisions: e.collisions as u32,
            })
            .encode()
            .map_err(CollectError::sink)?;
            if let Err(err) = self.session.put(keys::episodes(&self.cfg.run), rec).wait() {
                tracing::warn!("worker {}: episode record not sent: {err}", self.cfg.worker);
            }
        }
        Ok(Flow::Continue)
    }
}

impl BatchSink<'_> {
    /// Send the pending batch until the learner takes it (waiting when told
    /// to), the run finishes, the server stays silent for `server_timeout`, or
    /// `stop()`.
    fn send(&mut self) -> Result<Sent, SendError> {
        let cfg = self.cfg;
        let bytes = Message::TransitionBatch(TransitionBatch {
            worker: cfg.worker.clone(),
            actor_version: self.acting.get(),
            transitions: std::mem::take(&mut self.pending),
        })
        .encode()?;
        let silent_since = Instant::now();
        loop {
            if (self.stop)() {
                return Ok(Sent::Stopped);
            }
            match node::query(
                self.session,
                &keys::transitions(&cfg.run),
                bytes.clone(),
                Duration::from_secs(5),
            ) {
                Ok(reply) => match Message::decode(&reply)? {
                    Message::TrainAck(a) if a.accepted > 0 => {
                        self.report.transitions_acked += a.accepted as u64;
                        if let Some(f) = &mut self.ack_log {
                            use std::io::Write;
                            let line = serde_json::json!({
                                "unix_ms": now_us() / 1000,
                                "accepted": a.accepted,
                                "updates": a.updates,
                            });
                            // One write per line: a kill leaves whole lines.
                            f.write_all(format!("{line}\n").as_bytes())
                                .map_err(SendError::AckLog)?;
                        }
                        return Ok(Sent::Accepted(a));
                    }
                    Message::TrainAck(a) if a.retry_after_ms > 0 => {
                        self.report.deferred += 1;
                        std::thread::sleep(Duration::from_millis(a.retry_after_ms as u64));
                    }
                    Message::TrainAck(a) => {
                        tracing::info!("worker {}: {}", cfg.worker, a.reason);
                        return Ok(Sent::Finished);
                    }
                    // An invalid batch would be refused forever: report it, drop it.
                    Message::ErrorReply(e) => {
                        return Err(SendError::Refused {
                            code: e.code,
                            message: e.message,
                        });
                    }
                    other => return Err(SendError::Unexpected(other.kind())),
                },
                Err(last) => {
                    if silent_since.elapsed() > cfg.server_timeout {
                        return Err(SendError::Silent {
                            after: cfg.server_timeout,
                            last,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    }
}

/// A simulated robot on the network, stepping in real time.
#[derive(Debug, Clone)]
pub struct BodyConfig {
    pub robot: String,
    pub endpoints: node::Endpoints,
    pub expert: PlannerKind,
    pub world: WorldConfig,
    pub seed: u64,
    pub episodes: u64,
    /// Wall-clock length of one control step (the simulated step stays
    /// `world.episode.control_period`).
    pub period: Duration,
    /// Stop after this many control steps in all (None: after `episodes`).
    pub max_steps: Option<u64>,
    /// Play a ROS 2 robot under Nav2 (rmw_zenoh's keys and CDR) rather than
    /// Tether's robot keys.
    pub ros: Option<RosBody>,
}

/// The body as a ROS 2 robot: what it publishes is `ros2_wire::nav2`'s
/// interface, as a Nav2 robot's LiDAR driver, base and navigation stack
/// would: `scan`, `odom`, the global `plan` (the path ahead of the robot, in
/// the odometry frame) and the expert's command on `cmd_vel_nav`; it
/// executes `cmd_vel`.
#[derive(Debug, Clone)]
pub struct RosBody {
    pub interface: ros2_wire::nav2::Interface,
    pub node: String,
}

/// What the body executed, step by step and in total.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BodyReport {
    pub steps: u64,
    pub episodes: u64,
    pub reached: u64,
    pub collisions: u64,
    /// Commands executed by source; `none` = no command in time (zero velocity).
    pub policy: u64,
    pub projected: u64,
    pub fallback: u64,
    pub stop: u64,
    /// The safety layer's commands (the server's or the agent's own).
    pub shielded: u64,
    pub brake: u64,
    pub planner: u64,
    pub none: u64,
    /// Per step: the source executed ("policy", ..., "none"), in order.
    pub sources: Vec<String>,
    /// Per step: when it started (Unix time, ms), to line steps up with events
    /// outside (a server killed, restarted).
    pub step_unix_ms: Vec<u64>,
    /// Largest ||cmd - expert|| among policy/projected commands.
    pub max_deviation: f64,
    /// Commands received outside the robot's velocity limits (the body
    /// clamps them before executing).
    pub outside_limits: u64,
    /// ROS mode: commands received on cmd_vel (a ROS Twist says nothing of
    /// its source), malformed ones, and the largest ||cmd - expert|| of
    /// those not zero (a stop is the agent's own choice).
    pub ros: u64,
    pub ros_malformed: u64,
    /// Per step answered: from the end of the step's publication (the
    /// expert's command last) to its command's arrival, in µs.
    pub command_latency_us: Vec<u64>,
    /// ROS mode: the agent's last `/diagnostics` values.
    pub agent_diagnostics: std::collections::BTreeMap<String, String>,
}

pub struct Body {
    cfg: BodyConfig,
    map: Arc<Map>,
}

fn now_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

#[derive(Debug, thiserror::Error)]
pub enum BodyError {
    #[error("robot name {0:?}: 1-64 characters of [A-Za-z0-9_.-]")]
    Name(String),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Node(#[from] node::NodeError),
    #[error("publishing: {0}")]
    Publish(#[source] zenoh::Error),
    #[error(transparent)]
    Encode(#[from] protocol::DecodeError),
}

impl Body {
    pub fn new(cfg: BodyConfig, map: Arc<Map>) -> Result<Self, BodyError> {
        if !keys::valid_name(&cfg.robot) {
            return Err(BodyError::Name(cfg.robot.clone()));
        }
        cfg.world.validate()?;
        Ok(Body { cfg, map })
    }

    pub fn run(&self, stop: &dyn Fn() -> bool) -> Result<BodyReport, BodyError> {
        let cfg = &self.cfg;
        let session = node::open(&cfg.endpoints)?;
        // Each command with its arrival time.
        let (tx, rx) = std::sync::mpsc::channel::<(Command, Instant)>();
        let diagnostics = Arc::new(Mutex::new(std::collections::BTreeMap::new()));
        let mut link = match &cfg.ros {
            None => Link::tether(&session, &cfg.robot, tx)?,
            Some(ros) => Link::ros(
                &session,
                ros,
                cfg.world.lidar.max_range as f32,
                tx,
                diagnostics.clone(),
            )?,
        };
        let mut world = World::new(self.map.clone(), cfg.world.clone())?;
        let mut expert = cfg.expert.build_with(&cfg.world.planners);
        let mut report = BodyReport::default();
        let mut seq = 0u64;
        let mut previous_step: Option<Instant> = None;
        let mut ep = 0u64;
        'episodes: while report.episodes < cfg.episodes {
            let seed = cfg.seed + ep;
            ep += 1;
            let Ok(spec) = EpisodeSpec::random(
                &self.map,
                seed,
                cfg.world.crowd.count,
                cfg.world.robot.radius,
            ) else {
                continue;
            };
            world.reset(&spec)?;
            expert.reset();
            loop {
                if stop() || cfg.max_steps.is_some_and(|m| report.steps >= m) {
                    break 'episodes;
                }
                let t0 = Instant::now();
                report.step_unix_ms.push(now_us() / 1000);
                seq += 1;
                let expert_out = world.expert(expert.as_mut());
                let a_e = expert_out.cmd;
                let stamp_us = now_us();
                // Commands that came after the previous step's period are
                // not this step's (a stop among them, in Tether's keys, is).
                let late: Vec<_> = rx.try_iter().collect();
                link.publish_step(&world, seq, stamp_us, a_e)?;
                let sent = Instant::now();
                // The command for this step: the one carrying this seq, before
                // the period ends; or an unsequenced stop (seq 0: the agent
                // lost its planner, or is shutting down) that came since the
                // previous step began, which holds now.
                let mut cmd: Option<Command> = None;
                let until = t0 + cfg.period;
                let since = previous_step.unwrap_or(t0);
                previous_step = Some(t0);
                for (t, at) in late {
                    if t.seq == Some(0) && t.source == Some(CommandSource::Stop) && at >= since {
                        cmd = Some(t);
                    }
                }
                while cmd.is_none() {
                    let left = until.saturating_duration_since(Instant::now());
                    match rx.recv_timeout(left) {
                        // ROS: the first command after the expert's.
                        Ok((t, at)) if t.seq.is_none() || t.seq == Some(seq) => {
                            report
                                .command_latency_us
                                .push(at.saturating_duration_since(sent).as_micros() as u64);
                            cmd = Some(t)
                        }
                        Ok((t, at))
                            if t.seq == Some(0)
                                && t.source == Some(CommandSource::Stop)
                                && at >= since =>
                        {
                            cmd = Some(t)
                        }
                        Ok(_) => {} // a late answer to an earlier step
                        Err(_) => break,
                    }
                }
                let (twist, source) = match &cmd {
                    Some(t) => (
                        Twist::new(t.v, t.w),
                        t.source.map_or("ros", CommandSource::name),
                    ),
                    None => (Twist::ZERO, "none"),
                };
                match source {
                    "policy" => report.policy += 1,
                    "projected" => report.projected += 1,
                    "fallback" => report.fallback += 1,
                    "stop" => report.stop += 1,
                    "shielded" => report.shielded += 1,
                    "brake" => report.brake += 1,
                    "planner" => report.planner += 1,
                    "ros" => report.ros += 1,
                    _ => report.none += 1,
                }
                if !cfg.world.robot.limits().contains([twist.v, twist.w], 1e-9) {
                    report.outside_limits += 1;
                }
                let is_zero = twist.v == 0.0 && twist.w == 0.0;
                if matches!(source, "policy" | "projected") || (source == "ros" && !is_zero) {
                    let d = ((twist.v - a_e.v).powi(2) + (twist.w - a_e.w).powi(2)).sqrt();
                    report.max_deviation = report.max_deviation.max(d);
                }
                report.sources.push(source.to_string());
                let r = world.step_reporting(cfg.world.robot.clamp(twist), expert_out.ok)?;
                report.steps += 1;
                report.collisions += r.collision as u64;
                // Real time: wait out the rest of the period.
                std::thread::sleep(until.saturating_duration_since(Instant::now()));
                if r.outcome != Outcome::Running {
                    report.episodes += 1;
                    report.reached += (r.outcome == Outcome::ReachedGoal) as u64;
                    continue 'episodes;
                }
            }
        }
        report.ros_malformed = link.malformed();
        report.agent_diagnostics = diagnostics.lock().map(|d| d.clone()).unwrap_or_default();
        Ok(report)
    }
}

/// How often the body, as a Nav2 robot, publishes its plan (s, simulated).
const PLAN_PERIOD_S: f64 = 1.0;

/// A command the body received: Tether's carry a step and a source, ROS's
/// neither.
#[derive(Debug, Clone)]
struct Command {
    seq: Option<u64>,
    source: Option<CommandSource>,
    v: f64,
    w: f64,
}

/// How the body talks to its agent.
enum Link {
    Tether(Box<TetherLink>),
    Ros(Box<RosLink>),
}

struct TetherLink {
    scan: zenoh::pubsub::Publisher<'static>,
    odom: zenoh::pubsub::Publisher<'static>,
    waypoint: zenoh::pubsub::Publisher<'static>,
    expert: zenoh::pubsub::Publisher<'static>,
    _cmd: zenoh::pubsub::Subscriber<()>,
}

struct RosLink {
    interface: ros2_wire::nav2::Interface,
    /// The LiDAR's range (the LaserScan's range_max).
    range_max: f32,
    /// When (simulated time) the last plan was published.
    plan_at: Option<f64>,
    scan: node::ros2::RosPublisher,
    odom: node::ros2::RosPublisher,
    plan: node::ros2::RosPublisher,
    expert: node::ros2::RosPublisher,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
    _node: zenoh::liveliness::LivelinessToken,
    malformed: Arc<AtomicU64>,
}

fn declare_err(what: &'static str, key: String) -> impl FnOnce(zenoh::Error) -> node::NodeError {
    move |source| node::NodeError::Declare { what, key, source }
}

impl Link {
    fn tether(
        session: &zenoh::Session,
        robot: &str,
        tx: std::sync::mpsc::Sender<(Command, Instant)>,
    ) -> Result<Link, BodyError> {
        let publisher = |t: &str| {
            let key = keys::robot(robot, t);
            session
                .declare_publisher(key.clone())
                .wait()
                .map_err(declare_err("a publisher", key))
        };
        let [scan, odom, waypoint, expert] = keys::ROBOT_SENSORS;
        let key = keys::robot(robot, keys::ROBOT_COMMAND);
        let cmd = session
            .declare_subscriber(key.clone())
            .callback(move |s| match Message::decode(&s.payload().to_bytes()) {
                Ok(Message::Twist(t)) => {
                    let c = Command {
                        seq: Some(t.seq),
                        source: Some(t.source),
                        v: t.v,
                        w: t.w,
                    };
                    let _ = tx.send((c, Instant::now()));
                }
                Ok(other) => tracing::warn!("ignoring a {:?} on cmd_vel", other.kind()),
                Err(e) => tracing::warn!("malformed cmd_vel: {e}"),
            })
            .wait()
            .map_err(declare_err("the cmd_vel subscriber", key))?;
        Ok(Link::Tether(Box::new(TetherLink {
            scan: publisher(scan)?,
            odom: publisher(odom)?,
            waypoint: publisher(waypoint)?,
            expert: publisher(expert)?,
            _cmd: cmd,
        })))
    }

    fn ros(
        session: &zenoh::Session,
        ros: &RosBody,
        range_max: f32,
        tx: std::sync::mpsc::Sender<(Command, Instant)>,
        diagnostics: Arc<Mutex<std::collections::BTreeMap<String, String>>>,
    ) -> Result<Link, BodyError> {
        use ros2_wire::msgs::{DiagnosticArray, LaserScan, Odometry, Path, RosMessage, ros_type};
        use ros2_wire::nav2::{COMMAND_QOS, ODOM_QOS, PLAN_QOS, SCAN_QOS};
        let i = ros.interface.clone();
        let graph = i.graph_node(session.zid().to_string(), &ros.node);
        let n = &i.names;
        let declare = |id, fq: &str, key, ty, qos| {
            node::ros2::RosPublisher::declare(session, &graph, id, fq, key, ty, qos)
        };
        let pubs = (
            declare(1, &n.scan, i.scan_key(), ros_type::<LaserScan>(), SCAN_QOS)?,
            declare(2, &n.odom, i.odom_key(), ros_type::<Odometry>(), ODOM_QOS)?,
            declare(3, &n.plan, i.plan_key(), ros_type::<Path>(), PLAN_QOS)?,
            declare(4, &n.expert, i.expert_key(), i.velocity_type(), COMMAND_QOS)?,
        );
        let malformed = Arc::new(AtomicU64::new(0));
        let mut subs = Vec::new();
        let (iface, bad) = (i.clone(), malformed.clone());
        let key = i.command_key();
        subs.push(
            session
                .declare_subscriber(key.clone())
                .callback(move |s| {
                    let ok = s
                        .attachment()
                        .map(|a| ros2_wire::keys::Attachment::decode(&a.to_bytes()).is_ok())
                        .unwrap_or(false);
                    match iface.decode_velocity(&s.payload().to_bytes()) {
                        Ok((v, w)) if ok => {
                            let c = Command {
                                seq: None,
                                source: None,
                                v,
                                w,
                            };
                            let _ = tx.send((c, Instant::now()));
                        }
                        Ok(_) => {
                            bad.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("cmd_vel without rmw_zenoh's attachment");
                        }
                        Err(e) => {
                            bad.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("malformed cmd_vel: {e}");
                        }
                    }
                })
                .wait()
                .map_err(declare_err("the cmd_vel subscriber", key))?,
        );
        {
            // The agent's state, for the report.
            let key = i.diagnostics_key();
            subs.push(
                session
                    .declare_subscriber(key.clone())
                    .callback(move |s| {
                        if let Ok(d) = DiagnosticArray::from_cdr(&s.payload().to_bytes())
                            && let Some(st) = d.status.first()
                            && let Ok(mut m) = diagnostics.lock()
                        {
                            *m = st
                                .values
                                .iter()
                                .map(|kv| (kv.key.clone(), kv.value.clone()))
                                .collect();
                            m.insert("message".into(), st.message.clone());
                        }
                    })
                    .wait()
                    .map_err(declare_err("the diagnostics subscriber", key))?,
            );
        }
        let node_token = node::ros2::declare_token(session, &graph.token())?;
        Ok(Link::Ros(Box::new(RosLink {
            interface: i,
            range_max,
            plan_at: None,
            scan: pubs.0,
            odom: pubs.1,
            plan: pubs.2,
            expert: pubs.3,
            _subs: subs,
            _node: node_token,
            malformed,
        })))
    }

    fn malformed(&self) -> u64 {
        match self {
            Link::Tether(_) => 0,
            Link::Ros(r) => r.malformed.load(Ordering::Relaxed),
        }
    }

    /// This step's sensors, then the expert's command last: the agent acts
    /// when it arrives.
    fn publish_step(
        &mut self,
        world: &World,
        seq: u64,
        stamp_us: u64,
        a_e: Twist,
    ) -> Result<(), BodyError> {
        match self {
            Link::Tether(t) => {
                let put = |p: &zenoh::pubsub::Publisher<'_>, m: Message| -> Result<(), BodyError> {
                    p.put(m.encode()?).wait().map_err(BodyError::Publish)
                };
                let [s, o, w] = world.sensor_messages(seq, stamp_us);
                put(&t.scan, s)?;
                put(&t.odom, o)?;
                put(&t.waypoint, w)?;
                put(
                    &t.expert,
                    Message::Twist(protocol::Twist {
                        seq,
                        stamp_us,
                        v: a_e.v,
                        w: a_e.w,
                        source: CommandSource::Planner,
                        reason: String::new(),
                    }),
                )
            }
            Link::Ros(r) => {
                let stamp = ros2_wire::nav2::time_from_ns(stamp_us as i64 * 1000);
                let [s, o] = ros_messages(world, r.range_max, stamp);
                r.scan.put(s).map_err(BodyError::Publish)?;
                r.odom.put(o).map_err(BodyError::Publish)?;
                // The plan at Nav2's rate (its default behaviour tree replans
                // at 1 Hz), in simulated time; again at each episode's start.
                let t = world.time();
                if r.plan_at
                    .is_none_or(|at| t < at || t - at >= PLAN_PERIOD_S - 1e-9)
                {
                    r.plan
                        .put(plan_message(world, stamp))
                        .map_err(BodyError::Publish)?;
                    r.plan_at = Some(t);
                }
                let expert = r
                    .interface
                    .encode_velocity(a_e.v, a_e.w, stamp, "base_link");
                r.expert.put(expert).map_err(BodyError::Publish)
            }
        }
    }
}

/// The world's sensors as a Nav2 robot publishes them: its LiDAR as a
/// LaserScan ([`ros_laser_scan`]) and odometry in the `odom` frame (the
/// robot's believed pose: map and odom coincide).
fn ros_messages(world: &World, range_max: f32, stamp: ros2_wire::msgs::Time) -> [Vec<u8>; 2] {
    use ros2_wire::msgs::{Header, Odometry, Quaternion, RosMessage, Twist as RosTwist};
    let header = |frame: &str| Header {
        stamp,
        frame_id: frame.into(),
    };
    let laser = ros_laser_scan(world, range_max, stamp);
    let robot = world.planner_input();
    let mut o = Odometry {
        header: header("odom"),
        child_frame_id: "base_link".into(),
        ..Default::default()
    };
    o.pose.pose.position.x = robot.pose.x;
    o.pose.pose.position.y = robot.pose.y;
    o.pose.pose.orientation = Quaternion::yaw(robot.pose.theta);
    o.twist.twist = RosTwist::planar(robot.vel.v, robot.vel.w);
    [laser.to_cdr(), o.to_cdr()]
}

/// The world's LiDAR as its driver publishes it: another scanner's own fan
/// (`[lidar.scanner]`: its angles, its ranges before resampling, so the
/// robot agent resamples it as on a real robot), else the observation's
/// beams over 360° from -pi, as protocol's observation lays them out.
pub fn ros_laser_scan(
    world: &World,
    range_max: f32,
    stamp: ros2_wire::msgs::Time,
) -> ros2_wire::msgs::LaserScan {
    use ros2_wire::msgs::{Header, LaserScan};
    let header = Header {
        stamp,
        frame_id: "base_scan".into(),
    };
    if let Some((fan, ranges)) = world.scanner_scan() {
        return LaserScan {
            header,
            angle_min: fan.angle_min,
            angle_max: fan.angle_max,
            angle_increment: fan.angle_increment,
            time_increment: 0.0,
            scan_time: 0.0,
            range_min: fan.range_min,
            range_max: fan.range_max,
            ranges: ranges.to_vec(),
            intensities: vec![],
        };
    }
    let ranges = world.scan();
    let n = ranges.len();
    LaserScan {
        header,
        angle_min: protocol::observation::beam_angle(0, n) as f32,
        angle_max: protocol::observation::beam_angle(n - 1, n) as f32,
        angle_increment: (std::f64::consts::TAU / n as f64) as f32,
        time_increment: 0.0,
        scan_time: 0.0,
        range_min: 0.0,
        range_max,
        ranges: ranges.to_vec(),
        intensities: vec![],
    }
}

/// The global path from the robot's closest point on, in `odom`, as Nav2's
/// planner publishes a plan from the robot's pose.
fn plan_message(world: &World, stamp: ros2_wire::msgs::Time) -> Vec<u8> {
    use ros2_wire::msgs::{Header, Path, PoseStamped, RosMessage};
    let header = Header {
        stamp,
        frame_id: "odom".into(),
    };
    Path {
        header: header.clone(),
        poses: world
            .planner_input()
            .path
            .iter()
            .map(|p| {
                let mut s = PoseStamped {
                    header: header.clone(),
                    ..Default::default()
                };
                s.pose.position.x = p.x;
                s.pose.position.y = p.y;
                s
            })
            .collect(),
    }
    .to_cdr()
}
