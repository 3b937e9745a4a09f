//! The safety layer: whether a velocity command keeps the robot's footprint
//! off every point of the newest scan, and the safe command nearest a target.
//!
//! # The model
//!
//! A command `c = (v, w)` is *safe* in a situation (the newest scan, the
//! robot's velocity `v0`) when the robot, tracking `c` from `v0` for one
//! control period and then braking to a stop, keeps its footprint (a disc of
//! the body's radius plus the margin) off every point the scan returned,
//! with the world held still. The motion is the base's zero-order hold, the
//! one the simulator integrates: every `dt` each velocity component moves
//! towards its target by at most `acc · dt` (while tracking) or `decel · dt`
//! (while braking), and the robot then drives the exact arc of the new
//! velocity for `dt`. After the period the robot brakes: v at its
//! deceleration limit, w either braked too or held (turning on while it
//! stops); the command is safe when either braking keeps clear. Either
//! way the next step has a safe command, in a still world: the braking it
//! was certified with (the stop, or braking on its turn), which the search
//! tries first, allowing it half the floor less clearance: the new scan
//! samples the same surfaces elsewhere, and a command the search put on the
//! safe set's boundary may find its braking a millimetre short of it. The
//! horizon ends when v is zero (turning in place moves nothing).
//!
//! A base that executes commands late (actuation latency: the command given
//! now is executed after those still queued) is told so by the situation's
//! `pending` commands, oldest first, each held for one period: the horizon
//! tracks them first, then the new command for its period, then brakes. A
//! command certified that way keeps the guarantee above: at the next step
//! the queue has moved on by one, ends with this command, and the braking
//! that follows it was part of this check. Without it, a base one period
//! late drives the certified command's braking a whole period after it was
//! planned, and touches what the check kept it off.
//!
//! While it drives each arc at speed |v|, the footprint's centre must stay
//! at least `keep(v, q) = min(radius + max(floor, margin · min(1, |v| /
//! margin_speed)), d0(q))` from every point `q` of the scan (robot frame),
//! `d0(q)` being that point's distance now. The margin grows with speed, as
//! Nav2's collision monitor selects larger polygons at higher speeds: at
//! rest the footprint and `floor` (what a corner between two beams can hide),
//! the whole margin from `margin_speed` on, so a robot may creep past a door
//! frame but not rush it. The cap `d0(q)` is what the robot already
//! has from that point: it never comes nearer anything than it already is
//! (pushed by a person, or squeezed through a door), so it may drive along a
//! wall it is closer to than the margin, turn in place or move away, but not
//! close in. The cap is each point's own: a person pressing on the robot's
//! back does not let it drive nearer the wall ahead, and every other point
//! keeps the footprint and margin, so a command found safe touches nothing
//! it was not already touching, in a static world. The footprint must also
//! stay inside the disc the scan saw (`range_max`): beyond it nothing is
//! known.
//!
//! # Reading a scan
//!
//! Ranges are read as ROS's REP 117 defines them: a finite range below
//! `range_max` is a point; `range_max` or more (+inf included) is "no
//! return within range"; -inf is "too close to measure" and reads as a
//! point at the footprint's edge along its beam, so the robot may not move
//! towards that side at all (it may turn in place or move away). A range
//! that is not a distance (NaN, negative: an invalid return) is never free
//! space either. A run of at most [`MAX_INVALID_RUN`] of them between two
//! readings (a dark or glancing surface, a dropped return) reads as the
//! nearer of those two, as if the surface went on between them, the same
//! assumption the edges below make about neighbouring beams; a longer run
//! (a blinded sensor, a sector the scan did not cover) reads at the
//! footprint's edge. Without that, one invalid beam ahead, which a real
//! LiDAR returns every few scans, would stop the robot for good.
//!
//! What the scan did not see is not free either: the region a scan shows
//! free is bounded by its readings and the edges between neighbouring
//! readings (a depth jump behind a door frame, a wall seen edge-on, the
//! range limit). Points are put along every such edge longer than 5 cm, so
//! the footprint must stay inside what was seen. Without them a robot
//! turning round a corner could be certified into a wall the corner hid,
//! and then find no safe command at the next step.
//!
//! # Checking one command, in closed form
//!
//! Each `dt` of the horizon is an arc (a segment when it does not turn).
//! The distance from a point to an arc is the distance to its circle when
//! the point's direction from the circle's centre lies within the arc's
//! span, else the distance to the nearer end ([`distance_to_arc`]). The check
//! is exact for the model; bounding discs of each arc and bounding boxes of
//! its parts skip the points that cannot be near it, and with the points
//! sorted nearest first (as a search sorts them) the pass over them ends at
//! the first point beyond the farthest the horizon reaches. parry2d (the
//! distance from a point to a densely sampled polyline of the same arcs) is
//! the reference it is tested against.
//!
//! A horizon is built and checked in parts: the queued commands' track,
//! the command's held period, and a braking from where the period ends.
//! Both brakings share the first two, so a command that fails while it is
//! held (most unsafe ones do) is not braked the second way, and neither
//! braking copies the arcs before it. A horizon keeps clear exactly when
//! each of its parts does, so the answer is the whole horizon's (a proptest
//! holds the two equal, points sorted or not).
//!
//! # Searching the safe set
//!
//! The safe set is not convex (a wall ahead rules out a band of speeds, a
//! door frame one side of the turn rates), so the nearest safe command is
//! searched, not solved for ([`Shield::nearest_safe`]):
//! 1. the projection of the target onto the region (ball ∩ box, or the box):
//!    when safe, it is the exact answer;
//! 2. rays from it towards the same turn at rest, the stop and the ball's
//!    centre: each safe end is bisected to the safe set's boundary;
//! 3. a coarse set of candidates (rings around the centre, the outermost
//!    of 64 points on the ball's boundary, where a target outside it has
//!    its nearest points; a grid of the box; points on the rays), only
//!    those nearer the target than step 2's best, checked nearest first:
//!    the first safe one replaces it (the rays cannot see round an
//!    obstacle). With 16 points on the boundary the proptest below found
//!    a safe set that only grazes the ball slipping between them: braking
//!    from 0.6 m/s beside a disc was safe only on a lens 0.06 wide and 0.03
//!    high on the ball's edge, and the search found nothing; elsewhere
//!    islands on the edge 0.23 nearer the target than the answer (the
//!    regression file keeps both);
//! 4. when steps 2 and 3 found nothing in a ball: its inside sampled on an
//!    11 × 11 grid of its square, nearest first (an island inside the ball
//!    between the rings);
//! 5. a pattern search in shrinking steps (0.04, 0.012) around the best,
//!    and a bisection towards the projection.
//!
//! Every command returned has been checked safe and lies in the region: the
//! certificate is exact. The optimality is the search's: on random scenes of
//! discs its answer is at most 0.021 (in (v, w)) farther from the target
//! than the best of a 61 × 61 grid of the region in 99% of searches, 0.118
//! in all, with balls of radius 1 (0.008 and 0.045 with radius 0.5; 0.063
//! and 0.152, 0.030 and 0.055 with 16 points on the boundary); in
//! none of 7700 scenes did it find nothing where the grid found a safe
//! command (`examples/shield_timing.rs`; the proptest holds the gap to 0.2
//! and allows no such miss). An island of the safe set narrower than the
//! candidates' spacing may still be missed when a safe command was found
//! elsewhere: the proptest found one of a single point of its 0.02 × 0.05
//! grid, and holds the gap only to grid points with a safe neighbour. A
//! search checks the nearest points first, so an unsafe command fails at
//! its first points.

use crate::trust_region::TrustRegion;
use protocol::{RobotBody, VelocityLimits};

/// Tolerance of the clearance check (m): rounding, not a margin.
const TOL: f64 = 1e-7;

/// What may be configured of the safety layer; the body and the period come
/// from the robot and its control loop.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShieldConfig {
    /// Kept free beyond the footprint at `margin_speed` and above (m).
    pub margin: f64,
    /// The speed from which the whole margin is kept (m/s); below it, the
    /// margin shrinks in proportion to the speed, down to `floor`.
    pub margin_speed: f64,
    /// The least margin, at any speed (m).
    pub floor: f64,
    /// The model's time step (s): the base's zero-order hold.
    pub dt: f64,
}

impl Default for ShieldConfig {
    fn default() -> Self {
        ShieldConfig {
            margin: DEFAULT_MARGIN,
            margin_speed: DEFAULT_MARGIN_SPEED,
            floor: DEFAULT_FLOOR,
            dt: DEFAULT_DT,
        }
    }
}

/// The safety layer's flags, the same in every binary that certifies.
#[cfg(feature = "cli")]
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct ShieldArgs {
    /// Without the safety layer: the trust region (or the velocity box) alone,
    /// as before the layer existed.
    #[arg(long)]
    pub no_shield: bool,
    /// Free space the safety layer keeps beyond the footprint at
    /// --shield-margin-speed and above (m); in proportion to the speed below.
    #[arg(long, default_value_t = DEFAULT_MARGIN)]
    pub shield_margin: f64,
    /// The speed from which the whole margin is kept (m/s).
    #[arg(long, default_value_t = DEFAULT_MARGIN_SPEED)]
    pub shield_margin_speed: f64,
    /// The least margin, at any speed (m).
    #[arg(long, default_value_t = DEFAULT_FLOOR)]
    pub shield_floor: f64,
    /// The safety layer's model step (s): the base's zero-order hold.
    #[arg(long, default_value_t = DEFAULT_DT)]
    pub shield_dt: f64,
}

#[cfg(feature = "cli")]
impl ShieldArgs {
    /// The settings asked for (None: off).
    pub fn config(&self) -> Option<ShieldConfig> {
        (!self.no_shield).then_some(ShieldConfig {
            margin: self.shield_margin,
            margin_speed: self.shield_margin_speed,
            floor: self.shield_floor,
            dt: self.shield_dt,
        })
    }
}

/// The default margin beyond the footprint at full speed (m): more than a
/// 0.5° beam's gap where it matters (9 mm at 1 m), well inside the 0.23 m a
/// 0.9 m door leaves each side of a 0.44 m robot. DWA, as ROS ships it,
/// passes door frames 1–3 cm off its footprint, slowly: a margin kept at
/// every speed would stop it there; a larger one at speed slows the learned
/// policies, which drive close at speed (docs/RESULTS.md has both measured).
pub const DEFAULT_MARGIN: f64 = 0.02;
/// The speed of the whole margin (m/s): the paper robot's top speed.
pub const DEFAULT_MARGIN_SPEED: f64 = 1.0;
/// The default least margin (m): a convex corner between two beams 0.5°
/// apart at 0.5 m hides up to ~4 mm; DWA keeps at least 1 cm.
pub const DEFAULT_FLOOR: f64 = 0.005;
/// The default model step (s): the simulator's physics step.
pub const DEFAULT_DT: f64 = 0.05;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShieldError {
    #[error("the robot body {0:?} must have a positive radius and positive limits")]
    Body(RobotBody),
    #[error("the shield's margin must be >= 0 and finite, got {0}")]
    Margin(f64),
    #[error("the shield's margin_speed must be > 0 and finite, got {0}")]
    MarginSpeed(f64),
    #[error("the shield's floor must be >= 0 and at most its margin, got {0}")]
    Floor(f64),
    #[error("the shield's dt must be > 0 and finite, got {0}")]
    Dt(f64),
    #[error("the control period must be >= dt ({dt}) and finite, got {period}")]
    Period { period: f64, dt: f64 },
    #[error("range_max must be > 0 and finite, got {0}")]
    RangeMax(f64),
    #[error("a scan of {got} ranges, the safety layer reads {want}")]
    ScanSize { got: usize, want: usize },
    #[error("the robot's velocity ({0}, {1}) is not finite")]
    Velocity(f64, f64),
    #[error("the scan pose {0:?} is not finite")]
    ScanPose([f64; 3]),
    #[error("the pending command {0:?} is not finite")]
    Pending([f64; 2]),
}

/// What the safety layer knows of the robot's situation when a command is
/// chosen.
#[derive(Debug, Clone, Copy)]
pub struct Situation<'a> {
    /// The newest scan: ranges in metres, beam `i` at
    /// [`protocol::observation::beam_angle`]`(i, n)` from the sensor's x axis.
    pub ranges: &'a [f32],
    /// The robot's velocity now (v, w).
    pub velocity: [f64; 2],
    /// Where the sensor was when it took the scan, in the robot's frame now
    /// (x, y, theta): zero when the scan is this instant's.
    pub scan_pose: [f64; 3],
    /// Commands already given that the base has yet to execute, oldest
    /// first, each for one period (a late base; see the module doc): empty
    /// when the base executes each command at once.
    pub pending: &'a [[f64; 2]],
}

impl<'a> Situation<'a> {
    pub fn new(ranges: &'a [f32], velocity: [f64; 2]) -> Self {
        Situation {
            ranges,
            velocity,
            scan_pose: [0.0; 3],
            pending: &[],
        }
    }
}

/// The safety layer of one robot and control loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Shield {
    pub body: RobotBody,
    pub cfg: ShieldConfig,
    /// How long a command is held before the robot would brake (s).
    pub period: f64,
    /// The scans' range (m) and beam count.
    pub range_max: f64,
    beams: usize,
    /// Each beam's direction (cos, sin).
    directions: Vec<[f64; 2]>,
}

/// How the robot brakes after the control period: v always at its
/// deceleration limit; w braked as well, or held until v is zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Braking {
    Both,
    TurnHeld,
}

/// One arc of the horizon, driven at speed `v` (signed), with what the
/// distance to it needs precomputed: from `p0` to `p1`, on the circle about
/// `centre` of `radius` when it turns (`turning`), else the chord; `mid` and
/// `reach` bound it by a disc.
#[derive(Debug, Clone, Copy)]
struct Arc {
    p0: [f64; 2],
    p1: [f64; 2],
    /// Its speed: the tests' replay derives the clearance from it anew.
    #[cfg_attr(not(test), allow(dead_code))]
    v: f64,
    /// The clearance kept from a point while driving it ([`Shield::keep_at`]
    /// of `v`, before the point's own cap): set by the horizon.
    keep: f64,
    /// The turn of the radial vector from `p0` to `p1` (rad, signed).
    turn: f64,
    turning: bool,
    centre: [f64; 2],
    radius: f64,
    mid: [f64; 2],
    reach: f64,
}

impl Arc {
    /// The arc driven from `p0` with heading (cos, sin) `dir` at (v, w) for
    /// `dt`, ending at `p1`.
    fn new(p0: [f64; 2], dir: [f64; 2], v: f64, w: f64, dt: f64, p1: [f64; 2]) -> Arc {
        let turn = w * dt;
        let len = v.abs() * dt;
        let turning = turn.abs() >= 1e-6 && v != 0.0;
        let (centre, radius) = if turning {
            let rho = v / w;
            ([p0[0] - rho * dir[1], p0[1] + rho * dir[0]], rho.abs())
        } else {
            ([0.0; 2], 0.0)
        };
        // The arc lies within len/2 of its chord's midpoint, plus its
        // sagitta (len·|turn|/8).
        let reach = len / 2.0 + len * turn.abs() / 8.0 + 1e-12;
        Arc {
            p0,
            p1,
            v,
            keep: 0.0,
            turn,
            turning,
            centre,
            radius,
            mid: [(p0[0] + p1[0]) / 2.0, (p0[1] + p1[1]) / 2.0],
            reach,
        }
    }

    /// The exact distance from `q`: to the circle where `q`'s direction from
    /// its centre lies within the arc's span, else to the nearer end; an arc
    /// that turns by less than 1e-6 rad is its chord (the two differ by under
    /// ℓ·1e-6/8, far below the check's tolerance).
    fn distance(&self, q: [f64; 2]) -> f64 {
        if !self.turning {
            return distance_to_segment(q, self.p0, self.p1);
        }
        let c = self.centre;
        let (a, b, d) = (sub(self.p0, c), sub(self.p1, c), sub(q, c));
        let ends = hypot(sub(q, self.p0)).min(hypot(sub(q, self.p1)));
        let dn = hypot(d);
        if dn == 0.0 {
            return self.radius;
        }
        let within = if self.turn.abs() < std::f64::consts::PI {
            // Between a and b on the short way round: cross products only.
            let s = cross(a, b).signum();
            cross(a, d) * s >= 0.0
                && cross(d, b) * s >= 0.0
                && dot(d, [a[0] + b[0], a[1] + b[1]]) > 0.0
        } else {
            // The radial vector turns by `turn` from a: d's angle from a, that way.
            let phi = (cross(a, d).atan2(dot(a, d)) * self.turn.signum())
                .rem_euclid(std::f64::consts::TAU);
            phi <= self.turn.abs()
        };
        if within {
            (dn - self.radius).abs().min(ends)
        } else {
            ends
        }
    }
}

/// A command's whole horizon.
#[derive(Debug, Clone)]
pub struct Horizon {
    arcs: Vec<Arc>,
    /// The bounding box of each [`GROUP`] consecutive arcs.
    groups: Vec<[f64; 4]>,
    /// Bounding box of every arc (min x, min y, max x, max y).
    bounds: [f64; 4],
    /// The farthest the centre gets from where it starts.
    farthest: f64,
}

impl Horizon {
    /// No arcs yet, room for `arcs`. The bounding box starts at the origin
    /// (where the robot is), which only widens it.
    fn with_capacity(arcs: usize) -> Horizon {
        Horizon {
            arcs: Vec::with_capacity(arcs),
            groups: Vec::with_capacity(arcs.div_ceil(GROUP)),
            bounds: [0.0; 4],
            farthest: 0.0,
        }
    }

    /// Where the centre ends up (robot frame now).
    pub fn end(&self) -> [f64; 2] {
        self.arcs.last().map_or([0.0; 2], |a| a.p1)
    }

    /// Time the horizon lasts (s), at `dt` per arc.
    pub fn len(&self) -> usize {
        self.arcs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.arcs.is_empty()
    }
}

/// The points a scan returned, in the robot's frame now.
#[derive(Debug, Clone, Default)]
pub struct Obstacles {
    points: Vec<[f64; 2]>,
    /// Each beam's reading (m), reused between scans.
    readings: Vec<f64>,
    /// The situation's pending commands, which every horizon tracks first.
    pending: Vec<[f64; 2]>,
    /// Their track from the situation's velocity (built once: every check
    /// of the situation starts from it), and that velocity.
    prefix: Option<([f64; 2], Track)>,
    /// Whether `points` are sorted nearest first ([`Obstacles::nearest_first`]).
    nearest_first: bool,
}

/// A horizon being built: its arcs so far, and where the centre is, which
/// way it heads (cos, sin) and how fast it goes after them.
#[derive(Debug, Clone)]
struct Track {
    h: Horizon,
    p: [f64; 2],
    dir: [f64; 2],
    vel: [f64; 2],
    /// The last arc's turn and its (sin, 1 - cos): a turn rate held (braking
    /// on its turn, a command reached) turns every arc alike.
    turned: (f64, [f64; 2]),
}

impl Track {
    /// A track with no arcs yet, starting where this one ends (its position,
    /// heading and velocity), with room for `arcs`.
    fn after(&self, arcs: usize) -> Track {
        Track {
            h: Horizon::with_capacity(arcs),
            p: self.p,
            dir: self.dir,
            vel: self.vel,
            turned: self.turned,
        }
    }

    /// The length of the path its arcs drive the centre along, at `dt` each.
    fn length(&self, dt: f64) -> f64 {
        self.h.arcs.iter().fold(0.0, |len, a| len + a.v.abs() * dt)
    }
}

impl Obstacles {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    /// The points (robot frame now).
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }
    /// Put the nearest points first: a search checks many unsafe commands,
    /// and each then fails at its first points (a single check gains
    /// nothing from the order, and does not pay for it).
    pub fn nearest_first(&mut self) {
        self.points
            .sort_unstable_by(|a, b| dot(*a, *a).total_cmp(&dot(*b, *b)));
        self.nearest_first = true;
    }

    /// The commands every horizon tracks before the one checked.
    pub fn pending(&self) -> &[[f64; 2]] {
        &self.pending
    }

    /// The pending commands' track, when built for velocity `v0`.
    fn prefix_from(&self, v0: [f64; 2]) -> Option<&Track> {
        self.prefix
            .as_ref()
            .and_then(|(from, t)| (*from == v0).then_some(t))
    }

    /// The nearest point's distance now (m; infinite without a point).
    pub fn nearest(&self) -> f64 {
        self.points
            .iter()
            .map(|q| hypot(*q))
            .fold(f64::INFINITY, f64::min)
    }
}

/// The length of `a` (not `f64::hypot`, whose overflow care costs several
/// times more here, for lengths of metres).
pub(crate) fn hypot(a: [f64; 2]) -> f64 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

pub(crate) fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

pub(crate) fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

pub(crate) fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// One zero-order-hold step of a velocity component towards `target` at
/// `rate`: the simulator's base.
fn approach(x: f64, target: f64, step: f64) -> f64 {
    x + (target - x).clamp(-step, step)
}

/// Distance from `q` to the segment `a`–`b`.
fn distance_to_segment(q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    let t = if l2 > 0.0 {
        (dot(sub(q, a), ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    hypot(sub(q, [a[0] + ab[0] * t, a[1] + ab[1] * t]))
}

/// The exact distance from `q` to the arc driven from `p0` (heading `th0`)
/// at (v, w) for `dt`, ending at `p1`: the distance to its circle where
/// `q`'s direction from the circle's centre lies within the arc's span, else
/// to the nearer end; an arc turning by under 1e-6 rad is its chord.
pub fn distance_to_arc(
    q: [f64; 2],
    p0: [f64; 2],
    th0: f64,
    v: f64,
    w: f64,
    dt: f64,
    p1: [f64; 2],
) -> f64 {
    let (s, c) = th0.sin_cos();
    Arc::new(p0, [c, s], v, w, dt, p1).distance(q)
}

impl Shield {
    /// The safety layer `config` asks for (None: off), for `body` commanded
    /// every `period` s, over scans of `layout`: how the server and the
    /// robot agent build theirs from their settings.
    pub fn from_settings(
        config: Option<ShieldConfig>,
        body: RobotBody,
        period: f64,
        layout: &protocol::ObservationLayout,
    ) -> Result<Option<Shield>, ShieldError> {
        config
            .map(|c| Shield::new(body, c, period, layout.beams, layout.range_max as f64))
            .transpose()
    }

    /// The safety layer of `body`, holding each command for `period`, over
    /// scans of `beams` ranges up to `range_max`.
    pub fn new(
        body: RobotBody,
        cfg: ShieldConfig,
        period: f64,
        beams: usize,
        range_max: f64,
    ) -> Result<Shield, ShieldError> {
        if !body.is_valid() {
            return Err(ShieldError::Body(body));
        }
        if !(cfg.margin.is_finite() && cfg.margin >= 0.0) {
            return Err(ShieldError::Margin(cfg.margin));
        }
        if !(cfg.margin_speed.is_finite() && cfg.margin_speed > 0.0) {
            return Err(ShieldError::MarginSpeed(cfg.margin_speed));
        }
        if !(cfg.floor.is_finite() && cfg.floor >= 0.0 && cfg.floor <= cfg.margin) {
            return Err(ShieldError::Floor(cfg.floor));
        }
        if !(cfg.dt.is_finite() && cfg.dt > 0.0) {
            return Err(ShieldError::Dt(cfg.dt));
        }
        if !(period.is_finite() && period >= cfg.dt) {
            return Err(ShieldError::Period { period, dt: cfg.dt });
        }
        if !(range_max.is_finite() && range_max > 0.0) {
            return Err(ShieldError::RangeMax(range_max));
        }
        let directions = (0..beams)
            .map(|i| {
                let (s, c) = protocol::observation::beam_angle(i, beams).sin_cos();
                [c, s]
            })
            .collect();
        Ok(Shield {
            body,
            cfg,
            period,
            range_max,
            beams,
            directions,
        })
    }

    /// The same shield holding commands for another period (a planner's
    /// controller tick).
    pub fn with_period(&self, period: f64) -> Result<Shield, ShieldError> {
        if !(period.is_finite() && period >= self.cfg.dt) {
            return Err(ShieldError::Period {
                period,
                dt: self.cfg.dt,
            });
        }
        Ok(Shield {
            period,
            ..self.clone()
        })
    }

    /// The footprint with its whole margin (m): the most any point is kept off.
    pub fn keep_out(&self) -> f64 {
        self.body.radius + self.cfg.margin
    }

    /// The clearance kept from a point while driving at speed `v`, before the
    /// point's own cap (its distance now: [`Shield::keep_from`]).
    pub fn keep_at(&self, v: f64) -> f64 {
        let scale = (v.abs() / self.cfg.margin_speed).min(1.0);
        let margin = (self.cfg.margin * scale).max(self.cfg.floor);
        self.body.radius + margin
    }

    /// The clearance kept from point `q` (robot frame now) at speed `v`.
    pub fn keep_from(&self, v: f64, q: [f64; 2]) -> f64 {
        self.keep_at(v).min(hypot(q))
    }

    /// Arcs the command is held for.
    fn hold_steps(&self) -> usize {
        ((self.period / self.cfg.dt).round() as usize).max(1)
    }

    /// The farthest any horizon from speed `v0` can take the centre, for
    /// commands inside `limits`: step by step, the larger speed of the two
    /// extreme profiles (the box's top speed forwards and backwards, held,
    /// then braked). The base's step is monotone in the command and in the
    /// speed, so every command's speed lies between theirs at every step.
    fn reach(&self, v0: f64, limits: &VelocityLimits) -> f64 {
        let dt = self.cfg.dt;
        let (mut hi, mut lo, mut len) = (v0, v0, 0.0);
        for _ in 0..self.hold_steps() {
            hi = approach(hi, limits.high[0], self.body.acc[0] * dt);
            lo = approach(lo, limits.low[0], self.body.acc[0] * dt);
            len += hi.abs().max(lo.abs()) * dt;
        }
        for _ in 0..100_000 {
            if hi == 0.0 && lo == 0.0 {
                break;
            }
            hi = approach(hi, 0.0, self.body.decel[0] * dt);
            lo = approach(lo, 0.0, self.body.decel[0] * dt);
            len += hi.abs().max(lo.abs()) * dt;
        }
        len
    }

    /// The track of the `pending` commands from `v0`, each held a period.
    fn track_of(&self, pending: &[[f64; 2]], v0: [f64; 2]) -> Track {
        let mut t = Track {
            // Only the queue's arcs: a check holds and brakes on tracks of
            // their own, so without a queue nothing is allocated here.
            h: Horizon::with_capacity(pending.len() * self.hold_steps()),
            p: [0.0, 0.0],
            dir: [1.0, 0.0],
            vel: v0,
            turned: (0.0, [0.0, 0.0]),
        };
        for c in pending {
            self.hold(&mut t, *c);
        }
        t
    }

    /// `c` tracked for the period: the base's zero-order hold, arc by arc.
    fn hold(&self, t: &mut Track, c: [f64; 2]) {
        let (dt, acc) = (self.cfg.dt, self.body.acc);
        for _ in 0..self.hold_steps() {
            t.vel = [
                approach(t.vel[0], c[0], acc[0] * dt),
                approach(t.vel[1], c[1], acc[1] * dt),
            ];
            self.push(t);
        }
    }

    /// The arc of the track's velocity for `dt`, appended.
    fn push(&self, t: &mut Track) {
        let dt = self.cfg.dt;
        let (v, w) = (t.vel[0], t.vel[1]);
        let (p, dir) = (t.p, t.dir);
        let h = &mut t.h;
        let phi = w * dt;
        // Position and heading turned arc by arc: one sin_cos of the half
        // turn per arc.
        let (p1, dir1) = if phi.abs() > 1e-12 {
            // (sin phi, 1 - cos phi) from the half angle: no cancellation.
            if t.turned.0 != phi {
                let (sh, ch) = (phi / 2.0).sin_cos();
                t.turned = (phi, [2.0 * sh * ch, 2.0 * sh * sh]);
            }
            let [sin, one_minus_cos] = t.turned.1;
            let k = v / w;
            (
                [
                    p[0] + k * (dir[0] * sin - dir[1] * one_minus_cos),
                    p[1] + k * (dir[1] * sin + dir[0] * one_minus_cos),
                ],
                [
                    dir[0] * (1.0 - one_minus_cos) - dir[1] * sin,
                    dir[1] * (1.0 - one_minus_cos) + dir[0] * sin,
                ],
            )
        } else {
            ([p[0] + v * dir[0] * dt, p[1] + v * dir[1] * dt], dir)
        };
        let arc = Arc {
            keep: self.keep_at(v),
            ..Arc::new(p, dir, v, w, dt, p1)
        };
        let (m, r) = (arc.mid, arc.reach);
        let grow = |b: &mut [f64; 4]| {
            b[0] = b[0].min(m[0] - r);
            b[1] = b[1].min(m[1] - r);
            b[2] = b[2].max(m[0] + r);
            b[3] = b[3].max(m[1] + r);
        };
        grow(&mut h.bounds);
        h.farthest = h.farthest.max(hypot(m) + r);
        if h.arcs.len().is_multiple_of(GROUP) {
            h.groups.push([
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            ]);
        }
        grow(h.groups.last_mut().expect("a group"));
        h.arcs.push(arc);
        t.p = p1;
        t.dir = dir1;
    }

    /// The track braked to a stop as `braking` says.
    fn brake(&self, mut t: Track, braking: Braking) -> Horizon {
        let (dt, dec) = (self.cfg.dt, self.body.decel);
        // Braking: at most this many steps bring both components to zero
        // (once v is zero, turning in place moves nothing).
        let vel = t.vel;
        let steps = (vel[0].abs() / (dec[0] * dt)).max(vel[1].abs() / (dec[1] * dt));
        for _ in 0..(steps.ceil() as usize).min(100_000) {
            if t.vel[0] == 0.0 {
                break;
            }
            let w = match braking {
                Braking::Both => approach(t.vel[1], 0.0, dec[1] * dt),
                Braking::TurnHeld => t.vel[1],
            };
            t.vel = [approach(t.vel[0], 0.0, dec[0] * dt), w];
            if t.vel[0] != 0.0 {
                self.push(&mut t);
            }
        }
        t.h
    }

    /// The horizon of command `c` from velocity `v0`: held for the period,
    /// then braked to a stop (see the module doc).
    pub fn horizon(&self, v0: [f64; 2], c: [f64; 2]) -> Horizon {
        self.horizon_braking(v0, c, Braking::Both)
    }

    /// The horizon of command `c` from `v0`, braking as `braking` says.
    pub fn horizon_braking(&self, v0: [f64; 2], c: [f64; 2], braking: Braking) -> Horizon {
        self.horizon_after(&[], v0, c, braking)
    }

    /// The horizon of command `c` from `v0` on a base that executes the
    /// `pending` commands first, each for one period; braking as `braking`
    /// says.
    pub fn horizon_after(
        &self,
        pending: &[[f64; 2]],
        v0: [f64; 2],
        c: [f64; 2],
        braking: Braking,
    ) -> Horizon {
        let mut t = self.track_of(pending, v0);
        self.hold(&mut t, c);
        self.brake(t, braking)
    }

    /// The scan's points in the robot's frame now, each with the clearance
    /// it needs, read as the module doc says; only those the footprint could
    /// reach within any horizon from this velocity inside `limits` are kept.
    pub fn obstacles(
        &self,
        situation: &Situation,
        limits: &VelocityLimits,
    ) -> Result<Obstacles, ShieldError> {
        let mut out = Obstacles::default();
        self.obstacles_into(situation, limits, &mut out)?;
        Ok(out)
    }

    /// [`Shield::obstacles`] into a buffer that is reused.
    pub fn obstacles_into(
        &self,
        situation: &Situation,
        limits: &VelocityLimits,
        out: &mut Obstacles,
    ) -> Result<(), ShieldError> {
        let Situation {
            ranges,
            velocity: v0,
            scan_pose,
            pending,
        } = *situation;
        if ranges.len() != self.beams {
            return Err(ShieldError::ScanSize {
                got: ranges.len(),
                want: self.beams,
            });
        }
        if !(v0[0].is_finite() && v0[1].is_finite()) {
            return Err(ShieldError::Velocity(v0[0], v0[1]));
        }
        if !scan_pose.iter().all(|x| x.is_finite()) {
            return Err(ShieldError::ScanPose(scan_pose));
        }
        if let Some(c) = pending
            .iter()
            .find(|c| !(c[0].is_finite() && c[1].is_finite()))
        {
            return Err(ShieldError::Pending(*c));
        }
        out.points.clear();
        out.nearest_first = false;
        out.pending.clear();
        out.pending.extend_from_slice(pending);
        let (after, before) = if pending.is_empty() {
            out.prefix = None;
            (v0, 0.0)
        } else {
            let t = self.track_of(pending, v0);
            let moved = (t.vel, t.length(self.cfg.dt));
            out.prefix = Some((v0, t));
            moved
        };
        let r = self.body.radius;
        let keep = self.keep_out();
        let reach = before + self.reach(after[0], limits);
        let far = reach + keep;
        let (ps, pc) = scan_pose[2].sin_cos();
        let moved = scan_pose != [0.0; 3];
        let beyond = far + hypot([scan_pose[0], scan_pose[1]]);
        let max = self.range_max;
        read_ranges(ranges, r, max, &mut out.readings);
        let readings = std::mem::take(&mut out.readings);
        let add = |q: [f64; 2], out: &mut Obstacles| {
            let p = if moved {
                [
                    scan_pose[0] + pc * q[0] - ps * q[1],
                    scan_pose[1] + ps * q[0] + pc * q[1],
                ]
            } else {
                q
            };
            if hypot(p) <= far {
                out.points.push(p);
            }
        };
        let n = ranges.len();
        let point = |i: usize, d: f64| {
            let [c, s] = self.directions[i];
            [d * c, d * s]
        };
        for i in 0..n {
            let d = readings[i];
            if d < max && d <= beyond {
                add(point(i, d), out);
            }
            // The edge to the next beam's reading, where they are far apart:
            // a depth jump (what lies behind it was not seen) or a surface
            // seen edge-on. Points along it close the visible region, so the
            // footprint cannot slip into what the scan could not see.
            let j = (i + 1) % n;
            let dj = readings[j];
            if d.min(dj) > beyond {
                continue;
            }
            let (a, b) = (point(i, d), point(j, dj));
            let gap = sub(b, a);
            let len2 = dot(gap, gap);
            if len2 > EDGE_STEP * EDGE_STEP {
                let k = (len2.sqrt() / EDGE_STEP).ceil() as usize;
                for m in 1..k {
                    let t = m as f64 / k as f64;
                    add([a[0] + gap[0] * t, a[1] + gap[1] * t], out);
                }
            }
        }
        out.readings = readings;
        Ok(())
    }

    /// Whether command `c` from velocity `v0` is safe among `obstacles`.
    pub fn is_safe(&self, obstacles: &Obstacles, v0: [f64; 2], c: [f64; 2]) -> bool {
        self.keeps(obstacles, v0, c, 0.0)
    }

    /// [`Shield::is_safe`] with every clearance less `slack`: a braking the
    /// search returns is safe with [`EMERGENCY_SLACK`].
    pub fn keeps(&self, obstacles: &Obstacles, v0: [f64; 2], c: [f64; 2], slack: f64) -> bool {
        // The pending commands' track, when the situation's (the same for
        // every command checked), else from this velocity; then `c` held for
        // its period, the same for both brakings. A horizon keeps clear when
        // each of its parts does, so the parts are built and checked apart:
        // the pending commands', the held period, and a braking from where
        // the period ends. When the queue's track or the held period fails
        // (most unsafe commands fail while held), the other braking is not
        // tried. The answer is the whole horizons', arc for arc.
        let built;
        let pending = match obstacles.prefix_from(v0) {
            Some(t) => t,
            None => {
                built = self.track_of(&obstacles.pending, v0);
                &built
            }
        };
        let mut held = pending.after(self.hold_steps());
        self.hold(&mut held, c);
        let braked = |braking| self.brake(held.after(BRAKING_ARCS), braking);
        let both = braked(Braking::Both);
        match self.parts_keep(obstacles, &[&pending.h, &held.h, &both], slack) {
            Ok(()) => true,
            Err(part) if part < 2 => false,
            Err(_) => {
                let turning = braked(Braking::TurnHeld);
                self.parts_keep(obstacles, &[&pending.h, &held.h, &turning], slack)
                    .is_ok()
            }
        }
    }

    /// Whether the footprint's centre keeps every point's clearance over `h`
    /// and the footprint stays inside the scanned disc.
    pub fn horizon_is_safe(&self, obstacles: &Obstacles, h: &Horizon) -> bool {
        self.horizon_keeps(obstacles, h, 0.0)
    }

    /// [`Shield::horizon_is_safe`] with every clearance less `slack` (m).
    fn horizon_keeps(&self, obstacles: &Obstacles, h: &Horizon, slack: f64) -> bool {
        self.parts_keep(obstacles, &[h], slack).is_ok()
    }

    /// Whether every part of a horizon (consecutive runs of its arcs) keeps
    /// every point's clearance, less `slack`, in one pass over the points;
    /// else the index of a part that does not.
    fn parts_keep(
        &self,
        obstacles: &Obstacles,
        parts: &[&Horizon],
        slack: f64,
    ) -> Result<(), usize> {
        let mut farthest: f64 = 0.0;
        for (k, h) in parts.iter().enumerate() {
            if h.farthest + self.keep_out() > self.range_max {
                return Err(k);
            }
            farthest = farthest.max(h.farthest);
        }
        // The largest clearance any arc keeps bounds the boxes' tests.
        let need = self.keep_at(self.cfg.margin_speed);
        let out = |b: &[f64; 4], q: &[f64; 2]| {
            q[0] < b[0] - need || q[0] > b[2] + need || q[1] < b[1] - need || q[1] > b[3] + need
        };
        // Points nearest first: none past the farthest the horizon gets,
        // plus that clearance, can be near it, nor can any after it.
        let last = if obstacles.nearest_first {
            (farthest + need) * (farthest + need)
        } else {
            f64::INFINITY
        };
        for q in &obstacles.points {
            // The point's own cap: its distance now, when nearer than the
            // footprint and margin (squared, so the root is taken only then).
            let d02 = dot(*q, *q);
            if d02 > last {
                break;
            }
            for (k, h) in parts.iter().enumerate() {
                if h.arcs.is_empty() || out(&h.bounds, q) {
                    continue;
                }
                for (g, group) in h.groups.iter().enumerate() {
                    if out(group, q) {
                        continue;
                    }
                    for a in &h.arcs[g * GROUP..((g + 1) * GROUP).min(h.arcs.len())] {
                        let keep = if d02 < a.keep * a.keep {
                            d02.sqrt()
                        } else {
                            a.keep
                        };
                        let limit = keep - slack - TOL;
                        let d = sub(*q, a.mid);
                        let far = a.reach + limit;
                        if dot(d, d) >= far * far {
                            continue;
                        }
                        if a.distance(*q) < limit {
                            return Err(k);
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// The safe command inside `region` nearest `target`, or None when no
    /// candidate there is safe (see the module doc for the search).
    pub fn nearest_safe(
        &self,
        obstacles: &Obstacles,
        v0: [f64; 2],
        target: [f64; 2],
        region: &Region,
    ) -> Option<[f64; 2]> {
        let safe = |c: [f64; 2]| self.is_safe(obstacles, v0, c);
        // 1. The target's projection onto the region.
        let start = region.project(target);
        if safe(start) {
            return Some(start);
        }
        let dist = |c: &[f64; 2]| hypot(sub(*c, target));
        // 2. Rays from the projection: slower on the same turn, the stop,
        //    the region's centre; each safe end bisected to the safe set's
        //    boundary nearest the projection.
        let mut found: Option<[f64; 2]> = None;
        // The turn held is the one the robot has when this command begins.
        let w0 = obstacles.prefix_from(v0).map_or(v0[1], |t| t.vel[1]);
        for (k, end) in region.rays(start, w0).into_iter().enumerate() {
            // The two brakings first, checked with the slack a new scan's
            // sampling needs (what was certified last step must stay so).
            let ok = if k < 2 {
                self.keeps(obstacles, v0, end, EMERGENCY_SLACK)
            } else {
                safe(end)
            };
            if region.contains(end) && ok {
                let c = boundary_between(end, start, &safe);
                if found.is_none_or(|f| dist(&c) < dist(&f)) {
                    found = Some(c);
                }
            }
        }
        // 3. The coarse candidates nearer than that, nearest first: the
        //    first safe one is nearer (the rays miss the other side of an
        //    obstacle).
        let mut candidates = region.candidates(start);
        if let Some(f) = found {
            let d = dist(&f);
            candidates.retain(|c| dist(c) < d);
        }
        candidates.sort_by(|a, b| dist(a).total_cmp(&dist(b)));
        if let Some(c) = candidates.into_iter().take(CANDIDATES).find(|c| safe(*c)) {
            found = Some(c);
        }
        // 4. Nothing yet: a ball's inside sampled densely, nearest first (an
        //    island of the safe set between the coarse candidates).
        if found.is_none() {
            let mut dense = region.dense();
            dense.sort_by(|a, b| dist(a).total_cmp(&dist(b)));
            found = dense.into_iter().find(|c| safe(*c));
        }
        let mut found = found?;
        // 5. Closer in around it, in shrinking steps, while that gains,
        for step in REFINE {
            for _ in 0..REFINE_MOVES {
                let before = found;
                let mut best = dist(&found);
                for k in 0..8 {
                    let (s, c) = (k as f64 * std::f64::consts::FRAC_PI_4).sin_cos();
                    let x = region.project([before[0] + step * c, before[1] + step * s]);
                    let d = dist(&x);
                    if d < best && safe(x) {
                        (found, best) = (x, d);
                    }
                }
                if found == before {
                    break;
                }
            }
        }
        //    then towards the projection, to the safe set's boundary.
        Some(boundary_between(found, start, &safe))
    }
}

/// The safe point nearest `bad` on the segment from `ok` (safe), by
/// bisection.
fn boundary_between(
    mut ok: [f64; 2],
    mut bad: [f64; 2],
    safe: &dyn Fn([f64; 2]) -> bool,
) -> [f64; 2] {
    for _ in 0..BISECTIONS {
        let mid = [(ok[0] + bad[0]) / 2.0, (ok[1] + bad[1]) / 2.0];
        if safe(mid) {
            ok = mid;
        } else {
            bad = mid;
        }
    }
    ok
}

/// The refinement's steps (in (v, w) units), and its moves per step at most.
const REFINE: [f64; 2] = [0.04, 0.012];
const REFINE_MOVES: usize = 2;

/// How much nearer than its clearance a braking may bring the footprint
/// (m): the last step's command was certified on another sampling of the
/// same surfaces, whose nearest points may be a millimetre or so apart;
/// half the floor, so no braking comes within the footprint.
pub const EMERGENCY_SLACK: f64 = DEFAULT_FLOOR / 2.0;

/// Spacing of the points put along an edge between two beams' readings
/// (m): a footprint of 0.225 m slips at most 1.4 mm between two of them.
const EDGE_STEP: f64 = 0.05;

/// The longest run of invalid returns (NaN, negative) read as the nearer of
/// the readings around it (beams; 1.5° at 720): longer runs read at the
/// footprint's edge.
pub const MAX_INVALID_RUN: usize = 3;

/// Every beam's reading into `out` (m, at most `range_max`): REP 117's
/// meanings, and invalid returns as the module doc says.
fn read_ranges(ranges: &[f32], radius: f64, range_max: f64, out: &mut Vec<f64>) {
    let invalid = |x: f32| x.is_nan() || (x < 0.0 && x != f32::NEG_INFINITY);
    let mut any_invalid = false;
    out.clear();
    out.extend(ranges.iter().map(|&x| {
        if x == f32::NEG_INFINITY {
            radius
        } else if invalid(x) {
            any_invalid = true;
            f64::NAN
        } else {
            (x as f64).min(range_max)
        }
    }));
    if !any_invalid {
        return;
    }
    let n = out.len();
    // Each run of invalid beams (the scan wraps round), from a valid one.
    let Some(start) = (0..n).find(|&i| !out[i].is_nan()) else {
        // Nothing valid: nothing is known.
        out.iter_mut().for_each(|d| *d = radius);
        return;
    };
    let mut k = 1;
    while k <= n {
        let i = (start + k) % n;
        if !out[i].is_nan() {
            k += 1;
            continue;
        }
        let run = (k..n)
            .take_while(|&m| out[(start + m) % n].is_nan())
            .count();
        let before = out[(start + k - 1) % n];
        let after = out[(start + k + run) % n];
        let d = if run <= MAX_INVALID_RUN {
            before.min(after)
        } else {
            radius
        };
        for m in k..k + run {
            out[(start + m) % n] = d;
        }
        k += run;
    }
}

/// Arcs per bounding box of a horizon.
const GROUP: usize = 4;

/// Room reserved for a braking's arcs (the paper base stops from 1 m/s at
/// 1.5 m/s² in 14 steps of 0.05 s; a longer stop grows the buffer).
const BRAKING_ARCS: usize = 16;

/// Halvings of a segment to the safe set's boundary: 1/64 of its length.
const BISECTIONS: usize = 6;

/// Coarse candidates a search checks at most (nearest the target first):
/// all of them (a cap keeps a search bounded; at 24 the answer was 0.27
/// farther than the grid's best in 1% of random scenes, against 0.08 with
/// all, for a third less time: `examples/shield_timing.rs`).
const CANDIDATES: usize = 224;

/// Where a command may lie: the trust region (a ball around the expert's
/// command, inside the velocity box) or the box alone.
#[derive(Debug, Clone, PartialEq)]
pub enum Region {
    Ball {
        region: TrustRegion,
        centre: [f64; 2],
    },
    Box(VelocityLimits),
}

impl Region {
    fn limits(&self) -> VelocityLimits {
        match self {
            Region::Ball { region, .. } => VelocityLimits {
                low: region.low,
                high: region.high,
            },
            Region::Box(b) => *b,
        }
    }

    /// The nearest point of the region (the centre must be inside the box).
    pub fn project(&self, p: [f64; 2]) -> [f64; 2] {
        match self {
            Region::Ball { region, centre } => region.project(p, *centre).action,
            Region::Box(b) => b.clamp(p),
        }
    }

    pub fn contains(&self, p: [f64; 2]) -> bool {
        match self {
            Region::Ball { region, centre } => {
                hypot(sub(p, *centre)) <= region.eps_max + 1e-12
                    && (0..2).all(|i| p[i] >= region.low[i] && p[i] <= region.high[i])
            }
            Region::Box(b) => b.contains(p, 0.0),
        }
    }

    /// The ends of the search's rays from `start`: the two emergency
    /// manoeuvres from turn rate `w0` (the stop; braking on the turn the
    /// robot has), slower on the same turn, and the centre of a ball. The
    /// manoeuvres come first: when the last command was certified in a
    /// still world, one of them is safe now (it is that command's braking),
    /// so the search always finds a safe command then.
    fn rays(&self, start: [f64; 2], w0: f64) -> Vec<[f64; 2]> {
        let b = self.limits();
        let mut out = vec![
            b.clamp([0.0, 0.0]),
            b.clamp([0.0, w0]),
            b.clamp([0.0, start[1]]),
        ];
        if let Region::Ball { centre, .. } = self {
            out.push(b.clamp(*centre));
        }
        out
    }

    /// The search's candidates for a target whose projection is `start`.
    fn candidates(&self, start: [f64; 2]) -> Vec<[f64; 2]> {
        let b = self.limits();
        let stop = b.clamp([0.0, 0.0]);
        let mut out = Vec::with_capacity(CANDIDATES);
        let mut segment = |from: [f64; 2], to: [f64; 2], n: usize| {
            for k in 1..=n {
                let t = k as f64 / n as f64;
                out.push([
                    from[0] + (to[0] - from[0]) * t,
                    from[1] + (to[1] - from[1]) * t,
                ]);
            }
        };
        // Slower along the same turn, then towards the stop and the centre.
        segment(start, [0.0, start[1]], 8);
        segment(start, stop, 8);
        if let Region::Ball { centre, .. } = self {
            segment(start, *centre, 8);
        }
        match self {
            Region::Ball { region, centre } => {
                // Rings around the centre, pulled into the box; the
                // boundary's densest, as the target's nearest points are
                // there when it lies outside (an island of the safe set on
                // the edge slips between 16 points).
                for (ring, n) in [(1.0 / 3.0, 16), (2.0 / 3.0, 16), (1.0, BOUNDARY_RING)] {
                    let r = region.eps_max * ring;
                    for k in 0..n {
                        let (s, c) = (k as f64 * std::f64::consts::TAU / n as f64).sin_cos();
                        out.push(b.clamp([centre[0] + r * c, centre[1] + r * s]));
                    }
                }
            }
            Region::Box(_) => {}
        }
        // A grid of the box.
        for i in 0..=8 {
            for j in 0..=8 {
                out.push([
                    b.low[0] + (b.high[0] - b.low[0]) * i as f64 / 8.0,
                    b.low[1] + (b.high[1] - b.low[1]) * j as f64 / 8.0,
                ]);
            }
        }
        out.retain(|c| self.contains(*c));
        out
    }

    /// A ball's inside sampled densely, for a search the coarse candidates
    /// left empty-handed: a grid of its bounding square at a fifth of its
    /// radius (its boundary's points are among the candidates). A box has
    /// none: its coarse grid is already the box's own, and the search in it
    /// is the last before braking, whose cost matters most when nothing is
    /// safe.
    fn dense(&self) -> Vec<[f64; 2]> {
        let Region::Ball { region, centre } = self else {
            return Vec::new();
        };
        let b = self.limits();
        let r = region.eps_max;
        let mut out = Vec::with_capacity(121);
        for i in -5..=5 {
            for j in -5..=5 {
                out.push(b.clamp([
                    centre[0] + r * i as f64 / 5.0,
                    centre[1] + r * j as f64 / 5.0,
                ]));
            }
        }
        out.retain(|c| self.contains(*c));
        out
    }
}

/// Candidates on a ball's boundary: 4.9 cm apart at `eps_max` 0.5, 9.8 cm
/// at the paper preset's 1.0.
const BOUNDARY_RING: usize = 64;

#[cfg(test)]
mod tests {
    use super::*;
    use parry2d_f64::math::{Pose, Vector};
    use parry2d_f64::query::PointQuery;
    use parry2d_f64::shape::Polyline;
    use proptest::prelude::*;

    const BEAMS: usize = 720;
    const RANGE_MAX: f64 = 3.5;

    fn shield() -> Shield {
        Shield::new(
            RobotBody::PAPER,
            ShieldConfig::default(),
            0.5,
            BEAMS,
            RANGE_MAX,
        )
        .unwrap()
    }

    fn limits() -> VelocityLimits {
        VelocityLimits::PAPER
    }

    use crate::scenes::scan;

    fn safe(sh: &Shield, ranges: &[f32], v0: [f64; 2], c: [f64; 2]) -> bool {
        let obs = sh
            .obstacles(&Situation::new(ranges, v0), &limits())
            .unwrap();
        sh.is_safe(&obs, v0, c)
    }

    #[test]
    fn a_wall_ahead_at_speed_leaves_only_braking_or_turning_away() {
        let sh = shield();
        // A wall across the path 0.8 m ahead, the robot at 0.8 m/s: held
        // for 0.5 s then braked it would go 0.59 m, 0.04 m too far.
        let wall = scan(&[([0.8, -3.0], [0.8, 3.0])], &[]);
        let v0 = [0.8, 0.0];
        assert!(!safe(&sh, &wall, v0, [1.0, 0.0]), "full speed into it");
        assert!(!safe(&sh, &wall, v0, [0.8, 0.0]), "holding speed");
        assert!(safe(&sh, &wall, v0, [0.0, 0.0]), "braking now stops short");
        // A wall 0.3 m ahead at 0.5 m/s: braking stops 0.23 m off it, which
        // at the last arcs' low speed is enough; 0.26 m ahead it is not.
        let close = scan(&[([0.3, -3.0], [0.3, 3.0])], &[]);
        assert!(safe(&sh, &close, [0.5, 0.0], [0.0, 0.0]));
        assert!(!safe(&sh, &close, [0.5, 0.0], [0.3, 0.0]));
        let closer = scan(&[([0.26, -3.0], [0.26, 3.0])], &[]);
        assert!(!safe(&sh, &closer, [0.5, 0.0], [0.0, 0.0]));
        // Stopped, backing away is safe, going on is not.
        assert!(safe(&sh, &close, [0.0, 0.0], [-0.2, 0.0]));
        assert!(!safe(&sh, &close, [0.0, 0.0], [0.3, 0.0]));
        assert!(
            safe(&sh, &close, [0.0, 0.0], [0.0, 1.5]),
            "turning in place"
        );
    }

    #[test]
    fn a_late_base_is_checked_after_the_commands_it_still_holds() {
        let sh = shield();
        // The wall 0.8 m ahead at 0.8 m/s: braking now stops short (above),
        // but not when the base will first hold full speed for a period.
        let wall = scan(&[([0.8, -3.0], [0.8, 3.0])], &[]);
        let v0 = [0.8, 0.0];
        let late = |pending: &[[f64; 2]], c: [f64; 2]| {
            let sit = Situation {
                pending,
                ..Situation::new(&wall, v0)
            };
            let obs = sh.obstacles(&sit, &limits()).unwrap();
            assert_eq!(obs.pending(), pending);
            sh.is_safe(&obs, v0, c)
        };
        assert!(late(&[], [0.0, 0.0]));
        assert!(
            !late(&[[1.0, 0.0]], [0.0, 0.0]),
            "a period at full speed first"
        );
        assert!(late(&[[0.0, 0.0]], [0.0, 0.0]), "a stop already queued");
        assert!(
            !late(&[[0.0, 0.0]], [1.0, 0.0]),
            "full speed after a queued stop"
        );
        // The pending commands come first, a period each, then the command.
        let h = sh.horizon_after(&[[1.0, 0.5]], v0, [0.0, 0.0], Braking::Both);
        let first = sh.horizon_braking(v0, [1.0, 0.5], Braking::Both);
        let n = sh.hold_steps();
        for (a, b) in h.arcs[..n].iter().zip(&first.arcs[..n]) {
            assert_eq!((a.p0, a.p1, a.v), (b.p0, b.p1, b.v));
        }
        // Then the command from the velocity the queue leaves, as a prompt
        // base would drive it from there.
        let v1 = sh.track_of(&[[1.0, 0.5]], v0).vel;
        let rest = sh.horizon_braking(v1, [0.0, 0.0], Braking::Both);
        assert_eq!(h.len(), n + rest.len());
        for (a, b) in h.arcs[n..].iter().zip(&rest.arcs) {
            assert_eq!(a.v, b.v);
        }
        // The certifier brakes when the queue already drives into the wall,
        // and says so; a non-finite pending command is refused by name.
        let certifier =
            crate::Certifier::new(limits(), None, Some(sh.clone())).expect("a certifier");
        let sit = Situation {
            pending: &[[1.0, 0.0]],
            ..Situation::new(&wall, v0)
        };
        let c = certifier
            .certify([1.0, 0.0], [0.5, 0.0], Some(&sit))
            .unwrap();
        assert_eq!(c.status, crate::ActStatus::Brake, "{c:?}");
        let sit = Situation {
            pending: &[[f64::NAN, 0.0]],
            ..Situation::new(&wall, v0)
        };
        assert!(matches!(
            sh.obstacles(&sit, &limits()),
            Err(ShieldError::Pending(_))
        ));
    }

    #[test]
    fn a_person_pressing_on_the_back_does_not_let_the_robot_into_the_wall_ahead() {
        let sh = shield();
        // A wall 0.4 m ahead, and a person's side 0.15 m behind the robot's
        // centre: inside the footprint, pressing on it.
        let pressed = scan(
            &[([0.4, -3.0], [0.4, 3.0]), ([-0.15, -0.2], [-0.15, 0.2])],
            &[],
        );
        let obs = sh
            .obstacles(&Situation::new(&pressed, [0.0, 0.0]), &limits())
            .unwrap();
        assert!(obs.nearest() < 0.16, "{}", obs.nearest());
        // 0.5 m/s for 0.5 s, then braked, would put the centre about 0.15 m
        // from the wall: the footprint in it. Only the person's own
        // clearance is what it is now.
        assert!(
            !safe(&sh, &pressed, [0.0, 0.0], [0.5, 0.0]),
            "into the wall"
        );
        assert!(
            safe(&sh, &pressed, [0.0, 0.0], [0.05, 0.0]),
            "away from the person, short of the wall"
        );
        assert!(
            !safe(&sh, &pressed, [0.0, 0.0], [-0.1, 0.0]),
            "into the person"
        );
    }

    #[test]
    fn a_corridor_the_robot_fits_is_safe_at_full_speed() {
        let sh = shield();
        for width in [1.8, 1.4, 0.9] {
            let h = width / 2.0;
            let corridor = scan(&[([-3.0, h], [3.5, h]), ([-3.0, -h], [3.5, -h])], &[]);
            // Centred, heading down it, already at full speed.
            assert!(
                safe(&sh, &corridor, [1.0, 0.0], [1.0, 0.0]),
                "a {width} m corridor"
            );
        }
        // A 0.9 m door frame straight ahead (posts either side of the gap).
        let door = scan(
            &[([0.8, 0.45], [0.8, 2.0]), ([0.8, -0.45], [0.8, -2.0])],
            &[],
        );
        assert!(safe(&sh, &door, [0.6, 0.0], [0.6, 0.0]));
        // A door whose right post ends on the robot's path: straight on
        // clips it, braking does not.
        let off = scan(
            &[([0.55, 0.0], [0.55, -2.0]), ([0.55, 0.9], [0.55, 2.0])],
            &[],
        );
        assert!(!safe(&sh, &off, [0.6, 0.0], [0.6, 0.0]));
        assert!(safe(&sh, &off, [0.6, 0.0], [0.0, 0.0]));
    }

    #[test]
    fn a_person_beside_a_door_is_avoided_and_the_door_stays_open() {
        let sh = shield();
        // A door 1.2 m ahead, a person 0.6 m ahead to the left (0.3 m body).
        let scene = scan(
            &[([1.2, 0.5], [1.2, 3.0]), ([1.2, -0.5], [1.2, -3.0])],
            &[([0.6, 0.45], 0.3)],
        );
        let v0 = [0.5, 0.0];
        assert!(
            !safe(&sh, &scene, v0, [0.6, 1.0]),
            "turning into the person"
        );
        assert!(safe(&sh, &scene, v0, [0.3, -0.3]), "slowing, bearing right");
        // The nearest safe command to "straight on, left" is not into them.
        let obs = sh
            .obstacles(&Situation::new(&scene, v0), &limits())
            .unwrap();
        let c = sh
            .nearest_safe(&obs, v0, [0.6, 1.0], &Region::Box(limits()))
            .unwrap();
        assert!(sh.is_safe(&obs, v0, c));
        let d = |a: [f64; 2]| hypot(sub(a, [0.6, 1.0]));
        assert!(d(c) > 0.0 && d(c) <= d([0.3, -0.3]), "{c:?}");
    }

    #[test]
    fn unreadable_ranges_block_their_direction_and_no_return_is_free() {
        let sh = shield();
        let free = vec![RANGE_MAX as f32; BEAMS];
        assert!(safe(&sh, &free, [0.5, 0.0], [1.0, 0.0]));
        let mut inf = free.clone();
        inf.iter_mut().for_each(|r| *r = f32::INFINITY);
        assert!(safe(&sh, &inf, [0.5, 0.0], [1.0, 0.0]), "+inf is no return");
        // Beam 360 points straight ahead. -inf (too close to measure) and a
        // run of invalid returns longer than MAX_INVALID_RUN block it.
        let ahead = BEAMS / 2;
        let blocked = |bad: f32, run: usize| {
            let mut s = free.clone();
            s[ahead - run / 2..ahead - run / 2 + run].fill(bad);
            s
        };
        for s in [
            blocked(f32::NEG_INFINITY, 1),
            blocked(f32::NAN, MAX_INVALID_RUN + 1),
            blocked(-1.0, MAX_INVALID_RUN + 1),
        ] {
            assert!(!safe(&sh, &s, [0.0, 0.0], [0.5, 0.0]), "ahead blocked");
            assert!(safe(&sh, &s, [0.0, 0.0], [-0.2, 0.0]), "backing away");
            assert!(safe(&sh, &s, [0.0, 0.0], [0.0, 1.0]), "turning in place");
        }
        // A short run of invalid returns reads as the nearer reading around
        // it: free among free beams, a wall within a wall.
        for bad in [f32::NAN, -1.0] {
            let s = blocked(bad, MAX_INVALID_RUN);
            assert!(safe(&sh, &s, [0.0, 0.0], [0.5, 0.0]), "{bad} among free");
            let mut wall = vec![0.4f32; BEAMS];
            wall[ahead - 1..ahead + 2].fill(bad);
            let mut at = Obstacles::default();
            read_ranges(&wall, 0.22, RANGE_MAX, &mut at.readings);
            assert!(at.readings.iter().all(|&d| d == 0.4f32 as f64), "{bad}");
        }
        // Every beam invalid: nothing is known, so nothing but turning.
        let blind = vec![f32::NAN; BEAMS];
        assert!(!safe(&sh, &blind, [0.0, 0.0], [0.2, 0.0]));
        assert!(!safe(&sh, &blind, [0.0, 0.0], [-0.2, 0.0]));
        assert!(safe(&sh, &blind, [0.0, 0.0], [0.0, 1.0]));
        // A run across the scan's seam is one run.
        let mut seam = free.clone();
        seam[0] = f32::NAN;
        seam[BEAMS - 1] = f32::NAN;
        let mut at = Obstacles::default();
        read_ranges(&seam, 0.22, RANGE_MAX, &mut at.readings);
        assert_eq!(at.readings[0], RANGE_MAX);
        assert_eq!(at.readings[BEAMS - 1], RANGE_MAX);
    }

    #[test]
    fn bad_input_is_an_error_naming_it() {
        let sh = shield();
        let s = vec![1.0f32; BEAMS - 1];
        assert_eq!(
            sh.obstacles(&Situation::new(&s, [0.0, 0.0]), &limits())
                .unwrap_err(),
            ShieldError::ScanSize {
                got: BEAMS - 1,
                want: BEAMS
            }
        );
        let s = vec![1.0f32; BEAMS];
        assert!(matches!(
            sh.obstacles(&Situation::new(&s, [f64::NAN, 0.0]), &limits()),
            Err(ShieldError::Velocity(..))
        ));
        let mut sit = Situation::new(&s, [0.0, 0.0]);
        sit.scan_pose = [0.0, f64::INFINITY, 0.0];
        assert!(matches!(
            sh.obstacles(&sit, &limits()),
            Err(ShieldError::ScanPose(_))
        ));
        let cfg = ShieldConfig::default();
        let body = RobotBody::PAPER;
        assert!(
            Shield::new(body, cfg, 0.01, BEAMS, 3.5).is_err(),
            "period < dt"
        );
        assert!(
            Shield::new(
                body,
                ShieldConfig {
                    margin: -0.1,
                    ..cfg
                },
                0.5,
                BEAMS,
                3.5
            )
            .is_err()
        );
        assert!(
            Shield::new(
                RobotBody {
                    radius: 0.0,
                    ..body
                },
                cfg,
                0.5,
                BEAMS,
                3.5
            )
            .is_err()
        );
        assert!(Shield::new(body, cfg, 0.5, BEAMS, f64::NAN).is_err());
    }

    /// The exact arc the centre drives from `p` with heading `th` at (v, w) for
    /// `dt`: the simulator's integration.
    fn drive(p: [f64; 2], th: f64, v: f64, w: f64, dt: f64) -> ([f64; 2], f64) {
        if w.abs() > 1e-9 {
            let th2 = th + w * dt;
            (
                [
                    p[0] + v / w * (th2.sin() - th.sin()),
                    p[1] - v / w * (th2.cos() - th.cos()),
                ],
                th2,
            )
        } else {
            ([p[0] + v * th.cos() * dt, p[1] + v * th.sin() * dt], th)
        }
    }

    /// The arc's points, densely: the simulator's integration at dt / n.
    fn dense(p0: [f64; 2], th0: f64, v: f64, w: f64, dt: f64, n: usize) -> Vec<Vector> {
        (0..=n)
            .map(|k| {
                let (p, _) = drive(p0, th0, v, w, dt * k as f64 / n as f64);
                Vector::new(p[0], p[1])
            })
            .collect()
    }

    proptest! {
        /// The closed form is parry2d's distance to a polyline of 2000
        /// points along the same arc (which is within its chords' sagitta,
        /// under 1e-9 m here).
        #[test]
        fn the_arc_distance_is_parry2ds(
            q in (-2.0f64..2.0, -2.0f64..2.0),
            th0 in -3.2f64..3.2,
            v in -1.0f64..1.5,
            w in prop_oneof![Just(0.0), Just(1e-8), -3.0f64..3.0],
            dt in prop_oneof![Just(0.05), 0.01f64..1.5],
        ) {
            let p0 = [0.1, -0.2];
            let (p1, _) = drive(p0, th0, v, w, dt);
            let ours = distance_to_arc([q.0, q.1], p0, th0, v, w, dt, p1);
            let line = Polyline::new(dense(p0, th0, v, w, dt, 2000), None);
            let theirs = line.distance_to_point(&Pose::IDENTITY, Vector::new(q.0, q.1), true);
            prop_assert!((ours - theirs).abs() < 1e-6, "ours {} parry2d {}", ours, theirs);
        }

        /// A horizon is safe exactly when no densely sampled position of it
        /// comes nearer a point than that point's clearance (parry2d's
        /// polyline distance), up to the sampling's resolution.
        #[test]
        fn the_check_is_the_dense_replays(
            pts in prop::collection::vec((-1.5f64..1.5, -1.5f64..1.5), 1..12),
            v0 in (-0.2f64..1.0, -1.5f64..1.5),
            c in (-0.2f64..1.0, -1.5f64..1.5),
        ) {
            let sh = shield();
            let mut ranges = vec![RANGE_MAX as f32; BEAMS];
            for (x, y) in &pts {
                let i = (((y.atan2(*x) + std::f64::consts::PI) / std::f64::consts::TAU
                    * BEAMS as f64).round() as usize) % BEAMS;
                ranges[i] = ranges[i].min(x.hypot(*y) as f32);
            }
            let (v0, c) = ([v0.0, v0.1], [c.0, c.1]);
            let obs = sh.obstacles(&Situation::new(&ranges, v0), &limits()).unwrap();
            let h = sh.horizon(v0, c);
            let mut worst = f64::INFINITY;
            for a in &h.arcs {
                // 200 points along the same arc, from its own geometry.
                let pts: Vec<Vector> = (0..=200)
                    .map(|k| {
                        let t = k as f64 / 200.0;
                        if a.turning {
                            let (s, c) = (a.turn * t).sin_cos();
                            let r = sub(a.p0, a.centre);
                            Vector::new(a.centre[0] + c * r[0] - s * r[1], a.centre[1] + s * r[0] + c * r[1])
                        } else {
                            Vector::new(a.p0[0] + (a.p1[0] - a.p0[0]) * t, a.p0[1] + (a.p1[1] - a.p0[1]) * t)
                        }
                    })
                    .collect();
                let line = Polyline::new(pts, None);
                for q in &obs.points {
                    let d = line.distance_to_point(&Pose::IDENTITY, Vector::new(q[0], q[1]), true);
                    worst = worst.min(d - sh.keep_from(a.v, *q));
                }
            }
            let ours = sh.horizon_is_safe(&obs, &h);
            // Clear cases must agree; within 1e-6 of the boundary either is right.
            if worst > 1e-6 {
                prop_assert!(ours, "dense replay clears by {}", worst);
            }
            if worst < -1e-6 {
                prop_assert!(!ours, "dense replay misses by {}", -worst);
            }
        }

        /// A check part by part (the queue, the held period, each braking
        /// from its end), with the points in the scan's order or nearest
        /// first, answers as the whole horizons checked arc by arc do.
        #[test]
        fn the_check_by_parts_is_the_whole_horizons(
            pts in prop::collection::vec((-1.2f64..1.2, -1.2f64..1.2), 1..24),
            v0 in (-0.2f64..1.0, -1.5f64..1.5),
            c in (-0.2f64..1.0, -1.5f64..1.5),
            queued in prop::collection::vec((-0.2f64..1.0, -1.5f64..1.5), 0..3),
            slack in prop_oneof![Just(0.0), Just(EMERGENCY_SLACK)],
            at_the_stop in any::<bool>(),
        ) {
            let sh = shield();
            let (v0, c) = ([v0.0, v0.1], [c.0, c.1]);
            let pending: Vec<[f64; 2]> = queued.iter().map(|q| [q.0, q.1]).collect();
            // A point where braking both ways stops: that braking fails in
            // its last arcs, and the other decides.
            let mut pts = pts;
            if at_the_stop {
                let end = sh.horizon_after(&pending, v0, c, Braking::Both).end();
                pts.push((end[0] + 0.1, end[1]));
            }
            let mut ranges = vec![RANGE_MAX as f32; BEAMS];
            for (x, y) in &pts {
                let i = (((y.atan2(*x) + std::f64::consts::PI) / std::f64::consts::TAU
                    * BEAMS as f64).round() as usize) % BEAMS;
                ranges[i] = ranges[i].min(x.hypot(*y) as f32);
            }
            let situation = Situation { pending: &pending, ..Situation::new(&ranges, v0) };
            let mut obs = sh.obstacles(&situation, &limits()).unwrap();
            let whole = [Braking::Both, Braking::TurnHeld]
                .into_iter()
                .any(|b| sh.horizon_keeps(&obs, &sh.horizon_after(&pending, v0, c, b), slack));
            prop_assert_eq!(sh.keeps(&obs, v0, c, slack), whole);
            obs.nearest_first();
            prop_assert_eq!(sh.keeps(&obs, v0, c, slack), whole);
        }

        /// The search's answer is safe, inside the region, and no farther
        /// from the target than the best of a dense grid of the region by
        /// more than the candidates' spacing, islands of a single grid
        /// point aside; and it finds a safe command whenever the grid does.
        #[test]
        fn the_nearest_safe_command_is_near_the_dense_grids(
            discs in prop::collection::vec(((-1.2f64..1.5, -1.2f64..1.2), 0.1f64..0.4), 1..4),
            v0 in (0.0f64..1.0, -1.0f64..1.0),
            target in (-0.5f64..2.0, -2.0f64..2.0),
            e in (-0.2f64..1.0, -1.5f64..1.5),
            eps in prop_oneof![Just(1.0), Just(0.5)],
        ) {
            let sh = shield();
            let ds: Vec<([f64; 2], f64)> = discs
                .iter()
                .filter(|((x, y), r)| x.hypot(*y) > r + sh.body.radius + 0.01)
                .map(|((x, y), r)| ([*x, *y], *r))
                .collect();
            let ranges = scan(&[], &ds);
            let v0 = [v0.0, v0.1];
            let obs = sh.obstacles(&Situation::new(&ranges, v0), &limits()).unwrap();
            let region = Region::Ball {
                region: TrustRegion::new(eps, limits()).unwrap(),
                centre: [e.0, e.1],
            };
            let target = [target.0, target.1];
            let ours = sh.nearest_safe(&obs, v0, target, &region);
            let grid = |i: i32, j: i32| {
                [-0.2 + 1.2 * i as f64 / 60.0, -1.5 + 3.0 * j as f64 / 60.0]
            };
            let ok: Vec<Vec<bool>> = (0..=60)
                .map(|i| {
                    (0..=60)
                        .map(|j| region.contains(grid(i, j)) && sh.is_safe(&obs, v0, grid(i, j)))
                        .collect()
                })
                .collect();
            let at = |i: i32, j: i32| {
                (0..=60).contains(&i) && (0..=60).contains(&j) && ok[i as usize][j as usize]
            };
            // The nearest safe grid point, and the nearest with a safe
            // neighbour: an island of the safe set smaller than the grid's
            // cell every way is beneath any sampling's resolution.
            let (mut best, mut best_wide): (Option<f64>, Option<f64>) = (None, None);
            for i in 0..=60 {
                for j in 0..=60 {
                    if !at(i, j) {
                        continue;
                    }
                    let d = hypot(sub(grid(i, j), target));
                    best = Some(best.map_or(d, |b: f64| b.min(d)));
                    let wide = (-1..=1)
                        .any(|di| (-1..=1).any(|dj| (di, dj) != (0, 0) && at(i + di, j + dj)));
                    if wide {
                        best_wide = Some(best_wide.map_or(d, |b: f64| b.min(d)));
                    }
                }
            }
            // Safe, or a braking safe but for the slack.
            let certified = |c: [f64; 2]| {
                sh.is_safe(&obs, v0, c) || (c[0] == 0.0 && sh.keeps(&obs, v0, c, EMERGENCY_SLACK))
            };
            match (ours, best) {
                (Some(c), Some(_)) => {
                    prop_assert!(certified(c));
                    prop_assert!(region.contains(c), "{:?}", c);
                    let d = hypot(sub(c, target));
                    if let Some(b) = best_wide {
                        prop_assert!(d <= b + 0.2, "ours {} from the target, the grid's best {}", d, b);
                    }
                }
                (Some(c), None) => {
                    prop_assert!(certified(c) && region.contains(c));
                }
                (None, Some(b)) => prop_assert!(false, "the grid found a safe command {} away", b),
                (None, None) => {}
            }
        }
    }
}
