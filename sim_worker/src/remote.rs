//! The simulator on the zenoh network (protocol/README.md):
//! - [`RemotePolicy`]: an evaluation controller whose commands come from the
//!   server's `act` queryable (the production path, certified there);
//! - [`TrainWorker`]: a sim worker of a server-hosted training run: it acts with
//!   the newest published actor plus exploration noise (the noisy expert until
//!   the first actor), sends transitions and honours the learner's backpressure;
//! - [`Body`]: a simulated robot in real time: it publishes scan, odometry,
//!   waypoint and the expert's command, and executes the velocity command it
//!   receives (zero when none comes in time, as a robot's watchdog would).

use crate::eval::Controller;
use crate::map::Map;
use crate::planner::PlannerKind;
use crate::policy::{OnnxPolicy, PolicyOutput, PolicySession};
use crate::robot::Twist;
use crate::scenario::EpisodeSpec;
use crate::world::{Observation, Outcome, World, WorldConfig};
use protocol::{
    ActRequest, ActStatus, CommandSource, EpisodeRecord, Message, TransitionBatch, WireTransition,
    keys,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Open a zenoh session on these endpoints (one per process: controllers share it).
pub fn open(endpoints: &protocol::net::Endpoints) -> Result<zenoh::Session, String> {
    let cfg = protocol::net::zenoh_config(endpoints)?;
    zenoh::open(cfg)
        .wait()
        .map_err(|e| format!("zenoh open: {e}"))
}

pub fn outcome_code(o: Outcome) -> u8 {
    match o {
        Outcome::Running => 0,
        Outcome::ReachedGoal => 1,
        Outcome::AbortedNoPlan => 2,
        Outcome::AbortedTrapped => 3,
        Outcome::Timeout => 4,
    }
}

use protocol::net::query;

/// Counters of a [`RemotePolicy`] (shared by all its episode controllers).
#[derive(Debug, Default)]
pub struct RemoteStats {
    pub policy: AtomicU64,
    pub projected: AtomicU64,
    pub server_expert: AtomicU64,
    pub fallback: AtomicU64,
}

/// Evaluation through the server: every command is the server's certified action
/// for this state; a missing or bad reply executes the expert's command.
pub struct RemotePolicy {
    pub name: String,
    pub session: zenoh::Session,
    pub deadline: Duration,
    pub stats: Arc<RemoteStats>,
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
            next_id: 1,
        }
    }

    /// Ask the server; Err(reason) when the expert's command must be used.
    pub fn ask(&mut self, obs: &[f32], expert: Twist, velocity: Twist) -> Result<Twist, String> {
        self.next_id += 1;
        let req = Message::ActRequest(ActRequest {
            request_id: self.next_id,
            observation: obs.to_vec(),
            expert: [expert.v as f32, expert.w as f32],
            velocity: [velocity.v as f32, velocity.w as f32],
        })
        .encode()
        .map_err(|e| e.to_string())?;
        let bytes = query(&self.session, &keys::act(&self.name), req, self.deadline)?;
        match Message::decode(&bytes) {
            Ok(Message::ActReply(r)) => {
                match r.status {
                    ActStatus::Policy => &self.stats.policy,
                    ActStatus::Projected => &self.stats.projected,
                    ActStatus::Expert => &self.stats.server_expert,
                }
                .fetch_add(1, Ordering::Relaxed);
                Ok(Twist::new(r.certified[0], r.certified[1]))
            }
            Ok(Message::ErrorReply(e)) => Err(format!("server error {}: {}", e.code, e.message)),
            Ok(other) => Err(format!("unexpected {:?} reply", other.kind())),
            Err(e) => Err(format!("malformed reply: {e}")),
        }
    }
}

impl Controller for RemotePolicy {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn reset(&mut self) {}
    fn act(&mut self, world: &World, obs: &Observation, expert: Twist) -> Twist {
        match self.ask(&obs.to_vec(), expert, world.robot.vel) {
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
    pub endpoints: protocol::net::Endpoints,
    pub seed: u64,
    pub expert: PlannerKind,
    pub world: WorldConfig,
    /// Transitions per batch sent to the learner.
    pub batch: usize,
    /// Exploration noise (fraction of the half action span) around the actor,
    /// and around the expert before the first actor arrives.
    pub exploration_noise: f64,
    pub warmup_noise: f64,
    /// Stop after this many environment steps (None: until the run finishes).
    pub max_steps: Option<u64>,
    /// How long to keep trying when the server does not answer.
    pub server_timeout: Duration,
}

impl TrainWorkerConfig {
    pub fn new(run: &str, worker: &str, endpoints: protocol::net::Endpoints) -> Self {
        TrainWorkerConfig {
            run: run.into(),
            worker: worker.into(),
            endpoints,
            seed: 1,
            expert: PlannerKind::Dwa,
            world: WorldConfig::default(),
            batch: 64,
            exploration_noise: 0.1,
            warmup_noise: 0.1,
            max_steps: None,
            server_timeout: Duration::from_secs(120),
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

/// Episode seeds of distributed workers: disjoint per worker seed.
pub const REMOTE_TRAIN_SEED_BASE: u64 = 5_000_000;

pub struct TrainWorker {
    cfg: TrainWorkerConfig,
    map: Arc<Map>,
}

enum Sent {
    Accepted(protocol::TrainAck),
    Finished,
}

impl TrainWorker {
    pub fn new(cfg: TrainWorkerConfig, map: Arc<Map>) -> Result<Self, String> {
        for n in [&cfg.run, &cfg.worker] {
            if !keys::valid_name(n) {
                return Err(format!(
                    "{n:?}: names are 1-64 characters of [A-Za-z0-9_.-]"
                ));
            }
        }
        if cfg.batch == 0 || cfg.batch > protocol::MAX_BATCH {
            return Err(format!("batch must be 1..={}", protocol::MAX_BATCH));
        }
        cfg.world.validate().map_err(|e| e.to_string())?;
        Ok(TrainWorker { cfg, map })
    }

    /// Run until the server says the run is finished, `max_steps`, or `stop()`.
    pub fn run(&self, stop: &dyn Fn() -> bool) -> Result<TrainWorkerReport, String> {
        let cfg = &self.cfg;
        let session = open(&cfg.endpoints)?;
        let _token = session
            .liveliness()
            .declare_token(keys::alive("worker", &cfg.worker))
            .wait()
            .map_err(|e| format!("liveliness: {e}"))?;
        // The newest actor, from the publisher or (joining late) a get.
        let latest: Arc<Mutex<Option<protocol::ActorVersion>>> = Arc::new(Mutex::new(None));
        let l2 = latest.clone();
        let offer = move |m: protocol::ActorVersion| {
            let mut g = l2.lock().expect("actor lock");
            if g.as_ref().is_none_or(|a| a.version < m.version) {
                *g = Some(m);
            }
        };
        let offer2 = offer.clone();
        let _sub = session
            .declare_subscriber(keys::actor(&cfg.run))
            .callback(move |s| {
                if let Ok(Message::ActorVersion(m)) = Message::decode(&s.payload().to_bytes()) {
                    offer2(m);
                }
            })
            .wait()
            .map_err(|e| format!("actor subscriber: {e}"))?;
        if let Ok(bytes) = query(
            &session,
            &keys::actor(&cfg.run),
            Vec::new(),
            Duration::from_secs(1),
        ) && let Ok(Message::ActorVersion(m)) = Message::decode(&bytes)
        {
            offer(m);
        }

        let obs_dim = cfg.world.observation_dim();
        let low = cfg.world.robot.action_low();
        let high = cfg.world.robot.action_high();
        let half = [(high.v - low.v) / 2.0, (high.w - low.w) / 2.0];
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0077_0e4e);
        let noisy = |a: [f64; 2], frac: f64, rng: &mut ChaCha8Rng| -> [f64; 2] {
            let mut out = a;
            for i in 0..2 {
                if frac > 0.0 {
                    out[i] += Normal::new(0.0, frac * half[i])
                        .expect("std > 0")
                        .sample(rng);
                }
            }
            [out[0].clamp(low.v, high.v), out[1].clamp(low.w, high.w)]
        };
        let mut world =
            World::new(self.map.clone(), cfg.world.clone()).map_err(|e| e.to_string())?;
        let mut expert = cfg.expert.build_with(&cfg.world.planners);
        let mut actor: Option<(u32, PolicySession)> = None;
        let mut report = TrainWorkerReport::default();
        let mut pending: Vec<WireTransition> = Vec::with_capacity(cfg.batch);
        let mut episode = 0u64;
        'episodes: loop {
            let ep_seed = REMOTE_TRAIN_SEED_BASE + cfg.seed * 100_000 + episode;
            episode += 1;
            let Ok(spec) = EpisodeSpec::random(
                &self.map,
                ep_seed,
                cfg.world.crowd.count,
                cfg.world.robot.radius,
            ) else {
                continue;
            };
            let Ok(first) = world.reset(&spec) else {
                continue;
            };
            expert.reset();
            let mut obs = first.to_vec();
            let mut a_e = expert.plan(&world.planner_input()).cmd;
            let (mut ret, mut len, mut close, mut stuck) = (0.0f64, 0u32, 0u32, 0u32);
            loop {
                if stop() || cfg.max_steps.is_some_and(|m| report.env_steps >= m) {
                    break 'episodes;
                }
                // Switch to a newer actor if one arrived.
                let newer = latest
                    .lock()
                    .expect("actor lock")
                    .as_ref()
                    .filter(|m| actor.as_ref().is_none_or(|(v, _)| *v < m.version))
                    .cloned();
                if let Some(m) = newer {
                    match OnnxPolicy::from_bytes(
                        &cfg.run,
                        &format!("actor version {}", m.version),
                        m.onnx,
                        obs_dim,
                    )
                    .and_then(|p| {
                        if p.output != PolicyOutput::Command || p.wants_expert {
                            return Err(crate::policy::PolicyError::Model {
                                path: format!("actor version {}", m.version),
                                message: "not a command actor taking obs only".into(),
                            });
                        }
                        p.session()
                    }) {
                        Ok(s) => {
                            report.actor_versions_seen += 1;
                            report.last_actor_version = m.version;
                            actor = Some((m.version, s));
                        }
                        Err(e) => {
                            eprintln!("worker {}: ignoring actor {}: {e}", cfg.worker, m.version);
                            // Do not retry the same broken version.
                            let mut g = latest.lock().expect("actor lock");
                            if g.as_ref().is_some_and(|a| a.version == m.version) {
                                *g = None;
                            }
                        }
                    }
                }
                let ae = [a_e.v, a_e.w];
                let action = match actor.as_mut() {
                    Some((_, s)) => match s.infer(&obs, [a_e.v as f32, a_e.w as f32]) {
                        Ok(v) if v.len() == 2 && v.iter().all(|x| x.is_finite()) => {
                            noisy([v[0] as f64, v[1] as f64], cfg.exploration_noise, &mut rng)
                        }
                        _ => noisy(ae, cfg.warmup_noise, &mut rng),
                    },
                    None => noisy(ae, cfg.warmup_noise, &mut rng),
                };
                let r = match world.step(Twist::new(action[0], action[1])) {
                    Ok(r) => r,
                    Err(e) => {
                        eprintln!(
                            "worker {}: episode {ep_seed}: {e}; next episode",
                            cfg.worker
                        );
                        continue 'episodes;
                    }
                };
                report.env_steps += 1;
                len += 1;
                ret += r.reward;
                close += (r.clearance < crate::eval::PROXIMITY_THRESHOLD) as u32;
                stuck += r.stuck as u32;
                let next = world.observation().to_vec();
                let next_ae = expert.plan(&world.planner_input()).cmd;
                pending.push(WireTransition {
                    observation: std::mem::take(&mut obs),
                    action: vec![action[0] as f32, action[1] as f32],
                    expert: [a_e.v as f32, a_e.w as f32],
                    next_expert: [next_ae.v as f32, next_ae.w as f32],
                    reward: r.reward as f32,
                    next_observation: next.clone(),
                    done: r.done,
                    truncated: r.truncated,
                });
                if pending.len() >= cfg.batch {
                    match self.send(
                        &session,
                        &mut pending,
                        actor.as_ref().map_or(0, |a| a.0),
                        &mut report,
                        stop,
                    )? {
                        Some(Sent::Finished) => {
                            report.finished_by_server = true;
                            break 'episodes;
                        }
                        Some(Sent::Accepted(a)) => report.server_updates = a.updates,
                        None => {}
                    }
                }
                if r.done || r.truncated {
                    report.episodes += 1;
                    let rec = Message::EpisodeRecord(EpisodeRecord {
                        run: cfg.run.clone(),
                        worker: cfg.worker.clone(),
                        episode: episode - 1,
                        seed: ep_seed,
                        outcome: outcome_code(r.outcome),
                        steps: len,
                        episode_return: ret,
                        proximity_pct: 100.0 * close as f64 / len as f64,
                        stuck_pct: 100.0 * stuck as f64 / len as f64,
                        collisions: world.collisions as u32,
                    })
                    .encode()
                    .map_err(|e| e.to_string())?;
                    if let Err(e) = session.put(keys::episodes(&cfg.run), rec).wait() {
                        eprintln!("worker {}: episode record not sent: {e}", cfg.worker);
                    }
                    continue 'episodes;
                }
                obs = next;
                a_e = next_ae;
            }
        }
        Ok(report)
    }

    /// Send `pending` until the learner takes it (waiting when told to), the run
    /// finishes, the server stays silent for `server_timeout`, or `stop()`.
    fn send(
        &self,
        session: &zenoh::Session,
        pending: &mut Vec<WireTransition>,
        actor_version: u32,
        report: &mut TrainWorkerReport,
        stop: &dyn Fn() -> bool,
    ) -> Result<Option<Sent>, String> {
        let cfg = &self.cfg;
        let bytes = Message::TransitionBatch(TransitionBatch {
            worker: cfg.worker.clone(),
            actor_version,
            transitions: std::mem::take(pending),
        })
        .encode()
        .map_err(|e| e.to_string())?;
        let silent_since = Instant::now();
        loop {
            if stop() {
                return Ok(None);
            }
            match query(
                session,
                &keys::transitions(&cfg.run),
                bytes.clone(),
                Duration::from_secs(5),
            ) {
                Ok(reply) => match Message::decode(&reply) {
                    Ok(Message::TrainAck(a)) if a.accepted > 0 => {
                        report.transitions_acked += a.accepted as u64;
                        return Ok(Some(Sent::Accepted(a)));
                    }
                    Ok(Message::TrainAck(a)) if a.retry_after_ms > 0 => {
                        report.deferred += 1;
                        std::thread::sleep(Duration::from_millis(a.retry_after_ms as u64));
                    }
                    Ok(Message::TrainAck(a)) => {
                        eprintln!("worker {}: {}", cfg.worker, a.reason);
                        return Ok(Some(Sent::Finished));
                    }
                    Ok(Message::ErrorReply(e)) => {
                        // An invalid batch would be refused forever: report it, drop it.
                        return Err(format!(
                            "the learner refused a batch ({}): {}",
                            e.code, e.message
                        ));
                    }
                    Ok(other) => return Err(format!("unexpected {:?} reply", other.kind())),
                    Err(e) => return Err(format!("malformed ack: {e}")),
                },
                Err(e) => {
                    if silent_since.elapsed() > cfg.server_timeout {
                        return Err(format!(
                            "no learner answered for {} s: {e}",
                            cfg.server_timeout.as_secs()
                        ));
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
    pub endpoints: protocol::net::Endpoints,
    pub expert: PlannerKind,
    pub world: WorldConfig,
    pub seed: u64,
    pub episodes: u64,
    /// Wall-clock length of one control step (the simulated step stays
    /// `world.episode.control_period`).
    pub period: Duration,
    /// Stop after this many control steps in all (None: after `episodes`).
    pub max_steps: Option<u64>,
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
    pub planner: u64,
    pub none: u64,
    /// Per step: the source executed ("policy", ..., "none"), in order.
    pub sources: Vec<String>,
    /// Per step: when it started (Unix time, ms), to line steps up with events
    /// outside (a server killed, restarted).
    pub step_unix_ms: Vec<u64>,
    /// Largest ||cmd - expert|| among policy/projected commands.
    pub max_deviation: f64,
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

impl Body {
    pub fn new(cfg: BodyConfig, map: Arc<Map>) -> Result<Self, String> {
        if !keys::valid_name(&cfg.robot) {
            return Err(format!(
                "robot name {:?}: 1-64 characters of [A-Za-z0-9_.-]",
                cfg.robot
            ));
        }
        cfg.world.validate().map_err(|e| e.to_string())?;
        Ok(Body { cfg, map })
    }

    pub fn run(&self, stop: &dyn Fn() -> bool) -> Result<BodyReport, String> {
        let cfg = &self.cfg;
        let session = open(&cfg.endpoints)?;
        let k = |t: &str| keys::robot(&cfg.robot, t);
        let publisher = |t: &str| {
            session
                .declare_publisher(k(t))
                .wait()
                .map_err(|e| format!("publisher {t}: {e}"))
        };
        let (scan_p, odom_p, wp_p, expert_p) = (
            publisher("scan")?,
            publisher("odom")?,
            publisher("waypoint")?,
            publisher("expert_cmd")?,
        );
        let (tx, rx) = std::sync::mpsc::channel::<protocol::Twist>();
        let _cmd = session
            .declare_subscriber(k("cmd_vel"))
            .callback(move |s| match Message::decode(&s.payload().to_bytes()) {
                Ok(Message::Twist(t)) => {
                    let _ = tx.send(t);
                }
                Ok(other) => eprintln!("body: ignoring a {:?} on cmd_vel", other.kind()),
                Err(e) => eprintln!("body: malformed cmd_vel: {e}"),
            })
            .wait()
            .map_err(|e| format!("cmd_vel subscriber: {e}"))?;
        let mut world =
            World::new(self.map.clone(), cfg.world.clone()).map_err(|e| e.to_string())?;
        let mut expert = cfg.expert.build_with(&cfg.world.planners);
        let mut report = BodyReport::default();
        let mut seq = 0u64;
        let put = |p: &zenoh::pubsub::Publisher<'_>, m: Message| -> Result<(), String> {
            p.put(m.encode().map_err(|e| e.to_string())?)
                .wait()
                .map_err(|e| format!("publish: {e}"))
        };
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
            world.reset(&spec).map_err(|e| e.to_string())?;
            expert.reset();
            loop {
                if stop() || cfg.max_steps.is_some_and(|m| report.steps >= m) {
                    break 'episodes;
                }
                let t0 = Instant::now();
                report.step_unix_ms.push(now_us() / 1000);
                seq += 1;
                let a_e = expert.plan(&world.planner_input()).cmd;
                let pose = world.robot.pose;
                let rel = world.waypoint() - pose.pos();
                let (c, s) = (pose.theta.cos(), pose.theta.sin());
                let stamp_us = now_us();
                put(
                    &scan_p,
                    Message::Scan(protocol::Scan {
                        seq,
                        stamp_us,
                        range_max: cfg.world.lidar.max_range as f32,
                        ranges: world.scan().to_vec(),
                    }),
                )?;
                put(
                    &odom_p,
                    Message::Odometry(protocol::Odometry {
                        seq,
                        stamp_us,
                        pose: [pose.x, pose.y, pose.theta],
                        velocity: [world.robot.vel.v, world.robot.vel.w],
                    }),
                )?;
                put(
                    &wp_p,
                    Message::Waypoint(protocol::Waypoint {
                        seq,
                        stamp_us,
                        relative: [c * rel.x + s * rel.y, -s * rel.x + c * rel.y],
                    }),
                )?;
                // The expert's command last: the agent acts when it arrives.
                put(
                    &expert_p,
                    Message::Twist(protocol::Twist {
                        seq,
                        stamp_us,
                        v: a_e.v,
                        w: a_e.w,
                        source: CommandSource::Planner,
                        reason: String::new(),
                    }),
                )?;
                // The command for this step: the one carrying this seq, before the period ends.
                let mut cmd: Option<protocol::Twist> = None;
                let until = t0 + cfg.period;
                while cmd.is_none() {
                    let left = until.saturating_duration_since(Instant::now());
                    match rx.recv_timeout(left) {
                        Ok(t) if t.seq == seq => cmd = Some(t),
                        Ok(_) => {} // a late answer to an earlier step
                        Err(_) => break,
                    }
                }
                let (twist, source) = match &cmd {
                    Some(t) => (
                        Twist::new(t.v, t.w),
                        match t.source {
                            CommandSource::Policy => "policy",
                            CommandSource::Projected => "projected",
                            CommandSource::Fallback => "fallback",
                            CommandSource::Stop => "stop",
                            CommandSource::Planner => "planner",
                        },
                    ),
                    None => (Twist::ZERO, "none"),
                };
                match source {
                    "policy" => report.policy += 1,
                    "projected" => report.projected += 1,
                    "fallback" => report.fallback += 1,
                    "stop" => report.stop += 1,
                    "planner" => report.planner += 1,
                    _ => report.none += 1,
                }
                if matches!(source, "policy" | "projected") {
                    let d = ((twist.v - a_e.v).powi(2) + (twist.w - a_e.w).powi(2)).sqrt();
                    report.max_deviation = report.max_deviation.max(d);
                }
                report.sources.push(source.to_string());
                let r = world
                    .step(cfg.world.robot.clamp(twist))
                    .map_err(|e| e.to_string())?;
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
        Ok(report)
    }
}
