//! Tether's wire contract (see `protocol/README.md` for the byte layout).
//!
//! Every message is `header | body`, little-endian throughout:
//! `magic "TTHR" (4 bytes) | version u16 | kind u8 | flags u8 (0)`. Decoders
//! reject a wrong magic, version or kind, a length that does not match what the
//! body declares, sizes beyond the limits below, trailing bytes, invalid UTF-8
//! and non-finite numbers, each with its own [`DecodeError`].

mod header;
pub mod keys;
pub mod model_card;
pub mod observation;
pub mod scan;
pub mod waypoint;
mod wire;

pub use header::{Kind, MAGIC, MAX_BATCH, MAX_BLOB, MAX_MESSAGE, MAX_OBS, MAX_STRING, VERSION};
pub use model_card::{ModelCard, PolicyOutput};
pub use observation::{ObservationLayout, ScanWindow};
pub use wire::{DecodeError, Reader, Writer};

/// A robot's velocity limits: v in [low[0], high[0]] m/s, w in [low[1],
/// high[1]] rad/s. The simulated robot, the server's default trust-region box
/// and the robot agent's check start from the same [`VelocityLimits::PAPER`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityLimits {
    pub low: [f64; 2],
    pub high: [f64; 2],
}

impl VelocityLimits {
    /// The paper's robot: v in [-0.2, 1.0] m/s, w in [-1.5, 1.5] rad/s.
    pub const PAPER: VelocityLimits = VelocityLimits {
        low: [-0.2, -1.5],
        high: [1.0, 1.5],
    };

    /// Whether (v, w) is inside, allowing `tolerance` on every side.
    pub fn contains(&self, c: [f64; 2], tolerance: f64) -> bool {
        (0..2).all(|i| c[i] >= self.low[i] - tolerance && c[i] <= self.high[i] + tolerance)
    }

    /// (v, w) moved into the limits.
    pub fn clamp(&self, c: [f64; 2]) -> [f64; 2] {
        [
            c[0].clamp(self.low[0], self.high[0]),
            c[1].clamp(self.low[1], self.high[1]),
        ]
    }

    /// The box inside both (None when they do not overlap).
    pub fn intersect(&self, other: &VelocityLimits) -> Option<VelocityLimits> {
        let v = VelocityLimits {
            low: [self.low[0].max(other.low[0]), self.low[1].max(other.low[1])],
            high: [
                self.high[0].min(other.high[0]),
                self.high[1].min(other.high[1]),
            ],
        };
        v.is_valid().then_some(v)
    }

    /// Non-empty and finite.
    pub fn is_valid(&self) -> bool {
        (0..2).all(|i| {
            self.low[i].is_finite() && self.high[i].is_finite() && self.low[i] < self.high[i]
        })
    }
}

impl Default for VelocityLimits {
    fn default() -> Self {
        VelocityLimits::PAPER
    }
}

/// A robot's circular footprint and acceleration limits: what the safety
/// layer simulates a command with. The simulated robot, the server's and the
/// robot agent's default safety layer start from [`RobotBody::PAPER`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotBody {
    /// Footprint radius (m), about the LiDAR.
    pub radius: f64,
    /// |dv/dt| and |dw/dt| the base holds to while it tracks a command
    /// (m/s², rad/s²).
    pub acc: [f64; 2],
    /// The deceleration it brakes with when told to stop (m/s², rad/s²).
    pub decel: [f64; 2],
}

impl RobotBody {
    /// The paper's Rover-Zero-sized base: radius 0.22 m, 1.5 m/s², 3.0
    /// rad/s², braking as hard as it accelerates.
    pub const PAPER: RobotBody = RobotBody {
        radius: 0.22,
        acc: [1.5, 3.0],
        decel: [1.5, 3.0],
    };

    /// Finite and positive.
    pub fn is_valid(&self) -> bool {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        pos(self.radius) && self.acc.iter().chain(&self.decel).all(|&a| pos(a))
    }
}

impl Default for RobotBody {
    fn default() -> Self {
        RobotBody::PAPER
    }
}

/// How an episode ended (the wire code of each in parentheses).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum Outcome {
    /// Still going (0).
    Running = 0,
    /// The goal was reached (1).
    ReachedGoal = 1,
    /// The global planner found no plan, even after its recovery behaviours (2).
    AbortedNoPlan = 2,
    /// The robot did not move for too long (3): the displacement rule, an option.
    AbortedTrapped = 3,
    /// Step cap reached (4): a truncation, bootstrap, do not treat as terminal.
    Timeout = 4,
    /// The local planner found no valid command, even after the recovery
    /// behaviours (5): move_base's controller patience.
    AbortedNoControl = 5,
    /// A collision hard enough to tip the robot over (6).
    AbortedCollision = 6,
}

impl Outcome {
    pub fn is_aborted(self) -> bool {
        matches!(
            self,
            Outcome::AbortedNoPlan
                | Outcome::AbortedTrapped
                | Outcome::AbortedNoControl
                | Outcome::AbortedCollision
        )
    }

    pub fn code(self) -> u8 {
        self as u8
    }

    pub fn from_code(c: u8) -> Option<Outcome> {
        Some(match c {
            0 => Outcome::Running,
            1 => Outcome::ReachedGoal,
            2 => Outcome::AbortedNoPlan,
            3 => Outcome::AbortedTrapped,
            4 => Outcome::Timeout,
            5 => Outcome::AbortedNoControl,
            6 => Outcome::AbortedCollision,
            _ => return None,
        })
    }
}

/// A robot's (or worker's) request for an action.
#[derive(Debug, Clone, PartialEq)]
pub struct ActRequest {
    pub request_id: u64,
    /// Who asks: a robot's (or sim worker's) name, or empty. The server
    /// counts its answers per robot by it.
    pub robot: String,
    /// The flat observation (scans, v, w, sin, cos, distance).
    pub observation: Vec<f32>,
    /// The expert's command in this state (v, w): the trust region's centre.
    pub expert: [f32; 2],
    /// The robot's current velocity (v, w).
    pub velocity: [f32; 2],
}

/// Why the certified action is what it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ActStatus {
    /// The policy's action, inside the trust region as it was.
    Policy = 0,
    /// The policy's action projected onto the trust region.
    Projected = 1,
    /// The expert's action (non-finite policy output, failed solve, no model...).
    Expert = 2,
    /// The safety layer's: the projection would have brought the robot into
    /// what the scan shows; the safe command within the trust region nearest
    /// the policy's action.
    Shielded = 3,
    /// The safety layer's, outside the trust region: no command within
    /// eps_max of the expert is safe; the safe command nearest the expert's.
    ShieldedOutside = 4,
    /// The safety layer's: no command is safe; maximal braking (zero
    /// velocity, tracked at the base's limits).
    Brake = 5,
}

impl ActStatus {
    /// Every status, in wire order.
    pub const ALL: [ActStatus; 6] = [
        ActStatus::Policy,
        ActStatus::Projected,
        ActStatus::Expert,
        ActStatus::Shielded,
        ActStatus::ShieldedOutside,
        ActStatus::Brake,
    ];

    /// The status's name in logs, metrics and records.
    pub fn name(self) -> &'static str {
        match self {
            ActStatus::Policy => "policy",
            ActStatus::Projected => "projected",
            ActStatus::Expert => "expert",
            ActStatus::Shielded => "shielded",
            ActStatus::ShieldedOutside => "shielded_outside",
            ActStatus::Brake => "brake",
        }
    }

    pub fn from_code(c: u8) -> Option<ActStatus> {
        ActStatus::ALL.get(c as usize).copied()
    }

    /// The safety layer chose the command.
    pub fn is_shield(self) -> bool {
        matches!(
            self,
            ActStatus::Shielded | ActStatus::ShieldedOutside | ActStatus::Brake
        )
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ActReply {
    pub request_id: u64,
    pub status: ActStatus,
    /// Empty unless `status` is `Expert`.
    pub reason: String,
    pub model: String,
    pub model_version: u32,
    /// What the robot must execute: ||certified - expert|| <= eps_max.
    pub certified: [f64; 2],
    /// The policy's own output (NaN when there was none).
    pub raw: [f64; 2],
    /// ||certified - expert||.
    pub deviation: f64,
    pub eps_max: f64,
}

/// One transition as a sim worker publishes it.
#[derive(Debug, Clone, PartialEq)]
pub struct WireTransition {
    pub observation: Vec<f32>,
    pub action: Vec<f32>,
    pub expert: [f32; 2],
    pub next_expert: [f32; 2],
    pub reward: f32,
    pub next_observation: Vec<f32>,
    pub done: bool,
    pub truncated: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TransitionBatch {
    pub worker: String,
    /// The actor version that produced these actions.
    pub actor_version: u32,
    pub transitions: Vec<WireTransition>,
}

/// A message's size checked against the limit and its header read: the
/// kind and a reader at the body, for `Message::decode` and the peeks that
/// read a field without decoding the rest.
fn open_message(bytes: &[u8]) -> Result<(Kind, Reader<'_>), DecodeError> {
    if bytes.len() > MAX_MESSAGE {
        return Err(DecodeError::TooLarge {
            field: "message",
            len: bytes.len(),
            max: MAX_MESSAGE,
        });
    }
    Reader::open(bytes)
}

impl TransitionBatch {
    /// The sending worker's name, read from an encoded batch without its
    /// transitions: what a hub needs to decide whose turn it is before it
    /// pays for decoding the rest. The name is what `decode` would return
    /// (its validity is the caller's check, as after `decode`).
    pub fn peek_worker(bytes: &[u8]) -> Result<String, DecodeError> {
        let (kind, mut r) = open_message(bytes)?;
        if kind != Kind::TransitionBatch {
            return Err(DecodeError::Invalid(format!(
                "expected a TransitionBatch, got {kind:?}"
            )));
        }
        r.string("worker")
    }

    fn check_sizes(&self) -> Result<(), DecodeError> {
        if self.transitions.len() > MAX_BATCH {
            return Err(DecodeError::TooLarge {
                field: "transitions",
                len: self.transitions.len(),
                max: MAX_BATCH,
            });
        }
        let Some(first) = self.transitions.first() else {
            return Ok(());
        };
        let (od, ad) = (first.observation.len(), first.action.len());
        for t in &self.transitions {
            if t.observation.len() != od || t.next_observation.len() != od || t.action.len() != ad {
                return Err(DecodeError::Invalid(format!(
                    "transitions of one batch must share sizes: observation {od} and action {ad}, got {}/{}/{}",
                    t.observation.len(),
                    t.next_observation.len(),
                    t.action.len()
                )));
            }
        }
        Ok(())
    }
}

/// A new actor for the workers: the ONNX model bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorVersion {
    pub run: String,
    pub version: u32,
    pub updates: u64,
    pub onnx: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    pub run: String,
    pub worker: String,
    pub episode: u64,
    pub seed: u64,
    pub outcome: Outcome,
    pub steps: u32,
    pub episode_return: f64,
    pub proximity_pct: f64,
    pub stuck_pct: f64,
    pub collisions: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ErrorReply {
    pub request_id: u64,
    /// 400 malformed, 404 unknown model, 409 wrong size, 422 no certified
    /// action (the expert is farther than eps_max outside the limits), 503 not ready.
    pub code: u16,
    pub message: String,
}

/// The learner's answer to a `TransitionBatch` query: how many transitions it
/// took. `accepted == 0` with `retry_after_ms > 0` is backpressure: the worker
/// keeps the batch and sends it again later.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainAck {
    pub accepted: u32,
    /// Transitions in the replay buffer, and its capacity.
    pub buffered: u64,
    pub capacity: u64,
    pub updates: u64,
    /// The newest published actor version (0: none yet, act with the noisy expert).
    pub actor_version: u32,
    pub retry_after_ms: u32,
    /// Why nothing was accepted (empty on success).
    pub reason: String,
}

/// One LiDAR sweep of a robot: ranges in metres, no return = `range_max`.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub seq: u64,
    /// Sender's clock, microseconds (informational: receivers judge staleness by
    /// their own arrival time, so clocks need not agree).
    pub stamp_us: u64,
    pub range_max: f32,
    pub ranges: Vec<f32>,
}

/// Pose in the map frame (x, y, theta) and velocity (v, w).
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    pub seq: u64,
    pub stamp_us: u64,
    pub pose: [f64; 3],
    pub velocity: [f64; 2],
}

/// The global path's current waypoint (x, y in metres) in the frame of
/// [`Odometry::pose`]: with the pose it gives the observation's waypoint
/// features ([`observation::waypoint_features`]), computed as the simulator
/// computes them.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoint {
    pub seq: u64,
    pub stamp_us: u64,
    pub position: [f64; 2],
}

/// Where a velocity command came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum CommandSource {
    /// The classical planner's command (the robot's expert input).
    Planner = 0,
    /// The server's certified policy action, as the policy gave it.
    Policy = 1,
    /// The server's certified action, projected onto the trust region.
    Projected = 2,
    /// The expert's command, because the server did not answer in time, failed or
    /// fell back itself (the reason says which).
    Fallback = 3,
    /// Zero velocity: the sensors are stale.
    Stop = 4,
    /// The safety layer's command (the server's, or the agent's own when it
    /// falls back): the certified or expert command would have reached what
    /// the scan shows.
    Shielded = 5,
    /// Maximal braking by the safety layer: no command was safe.
    Brake = 6,
}

impl CommandSource {
    /// The source's name in logs, metrics and the live view.
    pub fn name(self) -> &'static str {
        match self {
            CommandSource::Planner => "planner",
            CommandSource::Policy => "policy",
            CommandSource::Projected => "projected",
            CommandSource::Fallback => "fallback",
            CommandSource::Stop => "stop",
            CommandSource::Shielded => "shielded",
            CommandSource::Brake => "brake",
        }
    }
}

/// A velocity command (v m/s, w rad/s).
#[derive(Debug, Clone, PartialEq)]
pub struct Twist {
    pub seq: u64,
    pub stamp_us: u64,
    pub v: f64,
    pub w: f64,
    pub source: CommandSource,
    pub reason: String,
}

/// Any message.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    ActRequest(ActRequest),
    ActReply(ActReply),
    TransitionBatch(TransitionBatch),
    ActorVersion(ActorVersion),
    EpisodeRecord(EpisodeRecord),
    ErrorReply(ErrorReply),
    TrainAck(TrainAck),
    Scan(Scan),
    Odometry(Odometry),
    Waypoint(Waypoint),
    Twist(Twist),
}

impl Message {
    pub fn kind(&self) -> Kind {
        match self {
            Message::ActRequest(_) => Kind::ActRequest,
            Message::ActReply(_) => Kind::ActReply,
            Message::TransitionBatch(_) => Kind::TransitionBatch,
            Message::ActorVersion(_) => Kind::ActorVersion,
            Message::EpisodeRecord(_) => Kind::EpisodeRecord,
            Message::ErrorReply(_) => Kind::ErrorReply,
            Message::TrainAck(_) => Kind::TrainAck,
            Message::Scan(_) => Kind::Scan,
            Message::Odometry(_) => Kind::Odometry,
            Message::Waypoint(_) => Kind::Waypoint,
            Message::Twist(_) => Kind::Twist,
        }
    }

    /// Encode; fails only for a batch whose transitions differ in size or one
    /// beyond the limits (which no decoder would accept).
    pub fn encode(&self) -> Result<Vec<u8>, DecodeError> {
        if let Message::TransitionBatch(b) = self {
            b.check_sizes()?;
        }
        let mut w = Writer::new(self.kind());
        match self {
            Message::ActRequest(m) => {
                w.u64(m.request_id);
                w.string(&m.robot);
                w.f32s(&m.observation);
                w.f32x2(m.expert);
                w.f32x2(m.velocity);
            }
            Message::ActReply(m) => {
                w.u64(m.request_id);
                w.u8(m.status as u8);
                w.string(&m.reason);
                w.string(&m.model);
                w.u32(m.model_version);
                w.f64(m.certified[0]);
                w.f64(m.certified[1]);
                w.f64(m.raw[0]);
                w.f64(m.raw[1]);
                w.f64(m.deviation);
                w.f64(m.eps_max);
            }
            Message::TransitionBatch(m) => {
                w.string(&m.worker);
                w.u32(m.actor_version);
                let (od, ad) = m
                    .transitions
                    .first()
                    .map(|t| (t.observation.len(), t.action.len()))
                    .unwrap_or((0, 0));
                w.u32(m.transitions.len() as u32);
                w.u32(od as u32);
                w.u32(ad as u32);
                for t in &m.transitions {
                    w.raw_f32s(&t.observation);
                    w.raw_f32s(&t.action);
                    w.f32x2(t.expert);
                    w.f32x2(t.next_expert);
                    w.f32(t.reward);
                    w.raw_f32s(&t.next_observation);
                    w.u8(t.done as u8 | (t.truncated as u8) << 1);
                }
            }
            Message::ActorVersion(m) => {
                w.string(&m.run);
                w.u32(m.version);
                w.u64(m.updates);
                w.blob(&m.onnx);
            }
            Message::EpisodeRecord(m) => {
                w.string(&m.run);
                w.string(&m.worker);
                w.u64(m.episode);
                w.u64(m.seed);
                w.u8(m.outcome.code());
                w.u32(m.steps);
                w.f64(m.episode_return);
                w.f64(m.proximity_pct);
                w.f64(m.stuck_pct);
                w.u32(m.collisions);
            }
            Message::ErrorReply(m) => {
                w.u64(m.request_id);
                w.u16(m.code);
                w.string(&m.message);
            }
            Message::TrainAck(m) => {
                w.u32(m.accepted);
                w.u64(m.buffered);
                w.u64(m.capacity);
                w.u64(m.updates);
                w.u32(m.actor_version);
                w.u32(m.retry_after_ms);
                w.string(&m.reason);
            }
            Message::Scan(m) => {
                w.u64(m.seq);
                w.u64(m.stamp_us);
                w.f32(m.range_max);
                w.f32s(&m.ranges);
            }
            Message::Odometry(m) => {
                w.u64(m.seq);
                w.u64(m.stamp_us);
                for x in m.pose.iter().chain(&m.velocity) {
                    w.f64(*x);
                }
            }
            Message::Waypoint(m) => {
                w.u64(m.seq);
                w.u64(m.stamp_us);
                w.f64(m.position[0]);
                w.f64(m.position[1]);
            }
            Message::Twist(m) => {
                w.u64(m.seq);
                w.u64(m.stamp_us);
                w.f64(m.v);
                w.f64(m.w);
                w.u8(m.source as u8);
                w.string(&m.reason);
            }
        }
        Ok(w.finish())
    }

    pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
        let (kind, mut r) = open_message(bytes)?;
        let m = match kind {
            Kind::ActRequest => Message::ActRequest(ActRequest {
                request_id: r.u64()?,
                robot: {
                    let robot = r.string("robot")?;
                    if !robot.is_empty() && !keys::valid_name(&robot) {
                        return Err(DecodeError::Invalid(format!(
                            "robot name {robot:?}: 1-64 characters of [A-Za-z0-9_.-], or empty"
                        )));
                    }
                    robot
                },
                observation: r.f32s("observation", MAX_OBS)?,
                expert: r.f32x2("expert")?,
                velocity: r.f32x2("velocity")?,
            }),
            Kind::ActReply => {
                let request_id = r.u64()?;
                let code = r.u8()?;
                let status = ActStatus::from_code(code)
                    .ok_or_else(|| DecodeError::Invalid(format!("act status {code}")))?;
                let reason = r.string("reason")?;
                let model = r.string("model")?;
                let model_version = r.u32()?;
                let certified = [r.f64_finite("certified")?, r.f64_finite("certified")?];
                // raw is NaN when the policy gave nothing: the one non-finite field allowed.
                let raw = [r.f64()?, r.f64()?];
                Message::ActReply(ActReply {
                    request_id,
                    status,
                    reason,
                    model,
                    model_version,
                    certified,
                    raw,
                    deviation: r.f64_finite("deviation")?,
                    eps_max: r.f64_finite("eps_max")?,
                })
            }
            Kind::TransitionBatch => {
                let worker = r.string("worker")?;
                let actor_version = r.u32()?;
                let n = r.len_u32("transitions", MAX_BATCH)?;
                let od = r.len_u32("observation", MAX_OBS)?;
                let ad = r.len_u32("action", 64)?;
                // Check the declared sizes against the bytes before allocating.
                let per = 4 * (2 * od + ad + 5) + 1;
                r.expect_remaining(n * per)?;
                let mut transitions = Vec::with_capacity(n);
                for _ in 0..n {
                    let observation = r.raw_f32s("observation", od)?;
                    let action = r.raw_f32s("action", ad)?;
                    let expert = r.f32x2("expert")?;
                    let next_expert = r.f32x2("next_expert")?;
                    let reward = r.f32_finite("reward")?;
                    let next_observation = r.raw_f32s("next_observation", od)?;
                    let flags = r.u8()?;
                    if flags > 3 {
                        return Err(DecodeError::Invalid(format!("transition flags {flags}")));
                    }
                    transitions.push(WireTransition {
                        observation,
                        action,
                        expert,
                        next_expert,
                        reward,
                        next_observation,
                        done: flags & 1 != 0,
                        truncated: flags & 2 != 0,
                    });
                }
                Message::TransitionBatch(TransitionBatch {
                    worker,
                    actor_version,
                    transitions,
                })
            }
            Kind::ActorVersion => Message::ActorVersion(ActorVersion {
                run: r.string("run")?,
                version: r.u32()?,
                updates: r.u64()?,
                onnx: r.blob("onnx")?,
            }),
            Kind::EpisodeRecord => Message::EpisodeRecord(EpisodeRecord {
                run: r.string("run")?,
                worker: r.string("worker")?,
                episode: r.u64()?,
                seed: r.u64()?,
                outcome: {
                    let o = r.u8()?;
                    Outcome::from_code(o)
                        .ok_or_else(|| DecodeError::Invalid(format!("episode outcome {o}")))?
                },
                steps: r.u32()?,
                episode_return: r.f64_finite("episode_return")?,
                proximity_pct: r.f64_finite("proximity_pct")?,
                stuck_pct: r.f64_finite("stuck_pct")?,
                collisions: r.u32()?,
            }),
            Kind::ErrorReply => Message::ErrorReply(ErrorReply {
                request_id: r.u64()?,
                code: r.u16()?,
                message: r.string("message")?,
            }),
            Kind::TrainAck => Message::TrainAck(TrainAck {
                accepted: r.u32()?,
                buffered: r.u64()?,
                capacity: r.u64()?,
                updates: r.u64()?,
                actor_version: r.u32()?,
                retry_after_ms: r.u32()?,
                reason: r.string("reason")?,
            }),
            Kind::Scan => {
                let seq = r.u64()?;
                let stamp_us = r.u64()?;
                let range_max = r.f32_finite("range_max")?;
                if range_max <= 0.0 {
                    return Err(DecodeError::Invalid(format!(
                        "scan range_max {range_max} must be positive"
                    )));
                }
                let ranges = r.f32s("ranges", MAX_OBS)?;
                if let Some(x) = ranges.iter().find(|x| **x < 0.0) {
                    return Err(DecodeError::Invalid(format!("negative scan range {x}")));
                }
                Message::Scan(Scan {
                    seq,
                    stamp_us,
                    range_max,
                    ranges,
                })
            }
            Kind::Odometry => Message::Odometry(Odometry {
                seq: r.u64()?,
                stamp_us: r.u64()?,
                pose: [
                    r.f64_finite("pose")?,
                    r.f64_finite("pose")?,
                    r.f64_finite("pose")?,
                ],
                velocity: [r.f64_finite("velocity")?, r.f64_finite("velocity")?],
            }),
            Kind::Waypoint => Message::Waypoint(Waypoint {
                seq: r.u64()?,
                stamp_us: r.u64()?,
                position: [r.f64_finite("waypoint")?, r.f64_finite("waypoint")?],
            }),
            Kind::Twist => Message::Twist(Twist {
                seq: r.u64()?,
                stamp_us: r.u64()?,
                v: r.f64_finite("v")?,
                w: r.f64_finite("w")?,
                source: match r.u8()? {
                    0 => CommandSource::Planner,
                    1 => CommandSource::Policy,
                    2 => CommandSource::Projected,
                    3 => CommandSource::Fallback,
                    4 => CommandSource::Stop,
                    5 => CommandSource::Shielded,
                    6 => CommandSource::Brake,
                    s => return Err(DecodeError::Invalid(format!("command source {s}"))),
                },
                reason: r.string("reason")?,
            }),
        };
        r.finish()?;
        Ok(m)
    }
}
