//! The simulated episode: robot, pedestrians, LiDAR, global planner, and the
//! paper's observation, reward and termination.

use crate::map::{Map, PedKind};
use crate::pedestrians::{Agent, Pedestrian, ped_query, step_crowd};
use crate::robot::{Disc, Pose2, Robot, Twist, cast_scan};
use crate::scenario::{Crowd, EpisodeSpec};
use planners::costmap::LocalCostmap;
use planners::geometry::wrap_angle;
use planners::geometry::{V2, v2};
use planners::grid::{AstarScratch, PlanQuery};
use planners::move_base::{Decision, MoveBase, Recovery, Trigger};
use planners::{LocalPlanner, PlanOutput, PlannerInput};
use protocol::observation::{ScanWindow, waypoint_features};
use protocol::waypoint::{self, WaypointRule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

pub use crate::config::{
    Distance, EpisodeConfig, MetricsConfig, Preset, RewardConfig, WorldConfig,
};

/// rotate_recovery's rotational speed (rad/s): ROS's `max_rotational_vel`.
pub const ROTATE_RECOVERY_SPEED: f64 = 1.0;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(
        "start ({x:.2}, {y:.2}) is inside an obstacle or off the map (clearance {clearance:.2} m < robot radius)"
    )]
    StartInObstacle { x: f64, y: f64, clearance: f64 },
    #[error(
        "goal ({x:.2}, {y:.2}) is inside an obstacle or off the map (clearance {clearance:.2} m < robot radius)"
    )]
    GoalInObstacle { x: f64, y: f64, clearance: f64 },
    #[error("no global path from start to goal")]
    NoPath,
    #[error("velocity command is not finite: v = {v}, w = {w}")]
    NonFiniteCommand { v: f64, w: f64 },
    #[error("episode already ended ({0:?}); call reset")]
    Ended(Outcome),
    #[error("invalid world configuration: {0}")]
    Config(String),
    #[error("invalid world configuration")]
    Planner(#[from] planners::ParamError),
}

pub use protocol::Outcome;

/// The policy's observation, flat, in protocol's layout
/// ([`protocol::observation`]): the last `history` scans (oldest first,
/// no-return = max range), velocity (v, w), and the waypoint as (sin, cos) of
/// its bearing in the robot frame plus its distance.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation(pub Vec<f32>);

impl Observation {
    pub fn as_slice(&self) -> &[f32] {
        &self.0
    }

    pub fn to_vec(&self) -> Vec<f32> {
        self.0.clone()
    }

    /// The scans, oldest first.
    pub fn scans(&self) -> &[f32] {
        &self.0[..self.0.len() - protocol::observation::SCALARS]
    }

    /// (v, w).
    pub fn velocity(&self) -> [f32; 2] {
        let n = self.0.len();
        [self.0[n - 5], self.0[n - 4]]
    }

    /// sin and cos of the waypoint's bearing, its distance.
    pub fn waypoint(&self) -> [f32; 3] {
        let n = self.0.len();
        [self.0[n - 3], self.0[n - 2], self.0[n - 1]]
    }
}

/// What happened in one control step.
#[derive(Debug, Clone)]
pub struct StepResult {
    pub reward: f64,
    /// Terminal (goal reached or aborted): no bootstrap.
    pub done: bool,
    /// Time limit: bootstrap from the next state.
    pub truncated: bool,
    pub outcome: Outcome,
    /// Distance from the LiDAR (robot centre) to the nearest return.
    pub min_range: f64,
    /// The same as a perfect scanner would read it (the observation's
    /// beams over 360°, no noise): `min_range` itself unless the LiDAR is
    /// perturbed. The evaluation's yardstick measures this truth; the
    /// reward and the policy see the scanner.
    pub true_min_range: f64,
    /// min_range minus the footprint radius: the d_collision of the reward.
    pub clearance: f64,
    pub progress: f64,
    /// R_s's condition, as the reward sees it (the scanner's distance).
    pub stuck: bool,
    /// The same with the true distance (the evaluation's stuck %).
    pub true_stuck: bool,
    /// A new contact began during this step.
    pub collision: bool,
    /// The fastest the robot was closing in on anything it touched (m/s).
    pub approach_speed: f64,
    /// The contacts that began during this step, one per object touched
    /// (a pedestrian, or the static scene) that was not touched the step before.
    pub contacts: Vec<Contact>,
    /// The command the step began with (before the robot's limits): a
    /// driving planner's first call, in the state the step starts from, as
    /// the safety layer passed it on.
    pub command: Twist,
    /// That command as the driver gave it, before the safety layer.
    pub requested: Twist,
    /// What the safety layer did this step (all zero without one).
    pub shield: ShieldCounts,
}

impl StepResult {
    /// The true clearance: [`StepResult::true_min_range`] minus the footprint.
    pub fn true_clearance(&self) -> f64 {
        if self.true_min_range == self.min_range {
            self.clearance
        } else {
            self.true_min_range - (self.min_range - self.clearance)
        }
    }
}

/// Commands the safety layer saw in a step, and what it did with them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ShieldCounts {
    /// Commands checked (one per controller tick).
    pub commands: usize,
    /// Replaced by a safe command (shielded, or outside a trust region).
    pub shielded: usize,
    /// Replaced by maximal braking: nothing was safe.
    pub brakes: usize,
}

impl ShieldCounts {
    pub fn changed(&self) -> usize {
        self.shielded + self.brakes
    }

    pub fn add(&mut self, o: &ShieldCounts) {
        self.commands += o.commands;
        self.shielded += o.shielded;
        self.brakes += o.brakes;
    }
}

/// The robot base's safety layer ([`certificate::shield`]): every command the
/// robot executes passes it first, a policy's held for the control period, a
/// planner's for one controller tick.
#[derive(Debug, Clone)]
pub struct BaseShield {
    /// Over the velocity box (no trust region: the world knows no model's).
    step: certificate::Certifier,
    tick: certificate::Certifier,
    obstacles: certificate::Obstacles,
    /// What a late base will execute before the command being checked.
    pending: Vec<[f64; 2]>,
}

/// What the robot touched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContactKind {
    /// A person on foot.
    Walker,
    /// A person in a wheelchair.
    Wheelchair,
    /// A wall, a door frame, furniture: the static scene.
    Static,
}

impl ContactKind {
    pub fn is_person(self) -> bool {
        !matches!(self, ContactKind::Static)
    }
}

impl From<PedKind> for ContactKind {
    fn from(k: PedKind) -> ContactKind {
        match k {
            PedKind::Walker => ContactKind::Walker,
            PedKind::Wheelchair => ContactKind::Wheelchair,
        }
    }
}

/// One contact, as it began: the first physics substep in which the robot's
/// footprint touched the object.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Contact {
    pub kind: ContactKind,
    /// |v| of the robot then (m/s).
    pub robot_speed: f64,
    /// The robot's velocity along the direction to the contact point (m/s):
    /// positive when it was moving into it.
    pub robot_towards: f64,
    /// How fast the two were closing in (m/s): the robot's velocity minus
    /// the pedestrian's, along the contact normal (the robot's alone for the
    /// static scene).
    pub closing_speed: f64,
    /// The robot was at fault: its velocity had a positive component towards
    /// the contact point ([`AT_FAULT_SPEED`]). Otherwise it was hit while
    /// stopped or moving away.
    pub at_fault: bool,
    /// The contact point, world frame.
    pub x: f64,
    pub y: f64,
}

/// The robot's speed towards a contact point above which the contact is the
/// robot's fault (m/s): positive, up to float noise.
pub const AT_FAULT_SPEED: f64 = 1e-9;

/// What the robot can touch, one identity per pedestrian and one for the
/// whole static scene (sliding along a wall into a door frame is one contact).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Touchable {
    Scene,
    Pedestrian(usize),
}

/// Who commands the robot through one control step.
pub enum Driver<'a> {
    /// One command held for the whole period (a policy's), and whether the
    /// expert move_base supervises had a valid one in the state it starts
    /// from; the expert's command there, when known (the safety layer's
    /// way out when the nearest safe command would stand still).
    Command {
        cmd: Twist,
        expert_valid: bool,
        expert: Option<Twist>,
    },
    /// A local planner as move_base runs it: called at the controller
    /// frequency on the latest local costmap (refreshed at its own update
    /// frequency), a recovery behaviour's command while one runs.
    Planner(&'a mut dyn LocalPlanner),
}

/// Mixed into an episode's seed for its domain-randomisation draws.
const RANDOMIZE_STREAM: u64 = 0x5eed_d0d0_1a2b_3c4d;

pub struct World {
    pub map: Arc<Map>,
    pub cfg: WorldConfig,
    pub robot: Robot,
    pub peds: Vec<Pedestrian>,
    pub goal: V2,
    pub path: Vec<V2>,
    pub path_index: usize,
    pub steps: usize,
    pub max_steps: usize,
    pub collisions: usize,
    /// Global replans (local repairs and full) this episode.
    pub replans: usize,
    pub outcome: Outcome,
    pub costmap: LocalCostmap,
    rng: ChaCha8Rng,
    scans: ScanWindow,
    waypoint: V2,
    no_plan_steps: usize,
    since_replan: usize,
    blocked_streak: usize,
    in_contact: bool,
    /// What the robot touched during the last step.
    touching: Vec<Touchable>,
    positions: Vec<V2>,
    /// Scan layer of the global costmap (extra cost per planning cell).
    scan_cost: Vec<f32>,
    scan_cells: Vec<usize>,
    plan_cost: Arc<Vec<f32>>,
    astar: AstarScratch,
    time: f64,
    move_base: MoveBase,
    /// Seconds left of a rotate recovery.
    rotation_left: f64,
    /// The newest scan cast (the local costmap's too), and where from.
    sensed: Vec<f32>,
    sensed_pose: Pose2,
    shield: Option<BaseShield>,
    /// Commands given and not yet executed by a base with a delay
    /// (`[base] command_delay_periods`), oldest first.
    pending: std::collections::VecDeque<Twist>,
    /// The pose the robot's odometry reports, when it drifts from the true
    /// one (`[base.odometry]`).
    odometry: Option<Pose2>,
    /// The newest cast of another scanner's own fan (`[lidar.scanner]`),
    /// before resampling: what its driver would publish.
    fan_scan: Option<(protocol::scan::ScanGeometry, Vec<f32>)>,
    /// The configuration as given; `cfg` is this episode's draw from it
    /// when it randomises (`[randomize]`), the same otherwise.
    nominal: WorldConfig,
}

impl World {
    pub fn new(map: Arc<Map>, cfg: WorldConfig) -> Result<World, SimError> {
        cfg.validate()?;
        // A robot too wide for every door of a map with doors can only stay in
        // the room it starts in.
        let widest = map
            .door_widths
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let diameter = 2.0 * cfg.robot.radius;
        if !map.door_widths.is_empty() && widest <= diameter {
            return Err(SimError::Config(format!(
                "the robot's footprint (radius {} m, {diameter:.2} m across) cannot pass \
                 any door of map {} (widest door {widest:.2} m)",
                cfg.robot.radius, map.name
            )));
        }
        let teb = &cfg.planners.teb;
        let teb_needs =
            2.0 * (teb.footprint(cfg.robot.radius) + teb.min_obstacle_dist + teb.penalty_epsilon);
        if !map.door_widths.is_empty() && widest < teb_needs {
            tracing::warn!(
                "TEB keeps {teb_needs:.2} m of width (footprint + min_obstacle_dist + \
                 penalty_epsilon on each side) but the widest door of map {} is {widest:.2} m: \
                 TEB will not plan through doors",
                map.name
            );
        }
        let n = map.plan.width * map.plan.height;
        let beams = cfg.lidar.beams;
        let costmap = LocalCostmap::from_scan(&cfg.lidar, &[], &Pose2::default());
        let plan_cost = map.cost_field(&Self::plan_query_for(&cfg));
        let mut scans = ScanWindow::new(cfg.observation_layout());
        scans
            .start(&vec![0.0; beams])
            .expect("the layout's beam count");
        Ok(World {
            plan_cost,
            astar: AstarScratch::default(),
            robot: Robot {
                pose: Pose2::default(),
                vel: Twist::ZERO,
            },
            peds: Vec::new(),
            goal: V2::ZERO,
            path: Vec::new(),
            path_index: 0,
            steps: 0,
            max_steps: cfg.episode.max_steps,
            collisions: 0,
            replans: 0,
            outcome: Outcome::Running,
            costmap,
            rng: ChaCha8Rng::seed_from_u64(0),
            scans,
            waypoint: V2::ZERO,
            no_plan_steps: 0,
            since_replan: 0,
            blocked_streak: 0,
            in_contact: false,
            touching: Vec::new(),
            positions: Vec::new(),
            scan_cost: vec![0.0; n],
            scan_cells: Vec::new(),
            time: 0.0,
            move_base: MoveBase::new(cfg.move_base.clone(), cfg.robot.radius),
            rotation_left: 0.0,
            sensed: vec![0.0; beams],
            sensed_pose: Pose2::default(),
            shield: None,
            pending: std::collections::VecDeque::new(),
            odometry: None,
            fan_scan: None,
            nominal: cfg.clone(),
            map,
            cfg,
        })
    }

    /// The safety layer of this world's robot with these settings, holding
    /// commands for `period` seconds.
    pub fn shield_for(
        cfg: &WorldConfig,
        shield: certificate::ShieldConfig,
        period: f64,
    ) -> Result<certificate::Shield, certificate::ShieldError> {
        certificate::Shield::new(
            cfg.robot.body(),
            shield,
            period,
            cfg.lidar.beams,
            cfg.lidar.max_range,
        )
    }

    /// Put the safety layer between every driver and the base (None: off,
    /// the commands go to the base as given).
    pub fn set_shield(
        &mut self,
        shield: Option<certificate::ShieldConfig>,
    ) -> Result<(), SimError> {
        let bad = |e: certificate::ShieldError| SimError::Config(e.to_string());
        self.shield = match shield {
            None => None,
            Some(c) => {
                let tick = self.cfg.episode.control_period / self.controller_ticks() as f64;
                let make = |period| -> Result<certificate::Certifier, SimError> {
                    let s = Self::shield_for(&self.cfg, c, period).map_err(bad)?;
                    certificate::Certifier::new(self.cfg.robot.limits(), None, Some(s))
                        .map_err(|e| SimError::Config(e.to_string()))
                };
                Some(BaseShield {
                    step: make(self.cfg.episode.control_period)?,
                    tick: make(tick.max(c.dt))?,
                    obstacles: certificate::Obstacles::default(),
                    pending: Vec::new(),
                })
            }
        };
        Ok(())
    }

    /// Whether a safety layer stands between the drivers and the base.
    pub fn shielded(&self) -> bool {
        self.shield.is_some()
    }

    /// `cmd` through the safety layer, held for a whole control step of
    /// `ticks` ticks (one tick: `whole`) or a controller tick, beside the
    /// expert's command when it is known: the command the base gets, and
    /// what the layer did. A late base's queue is the layer's pending
    /// commands: what it executes before this one, at rest before the first
    /// command given.
    fn through_shield(
        &mut self,
        cmd: Twist,
        ticks: usize,
        expert: Option<Twist>,
    ) -> (Twist, ShieldCounts) {
        let whole = ticks == 1;
        let (believed, velocity) = (self.believed_pose(), self.believed_velocity());
        let lag = self.cfg.base.command_delay_periods * ticks;
        let Some(sh) = self.shield.as_mut() else {
            return (cmd, ShieldCounts::default());
        };
        sh.pending.clear();
        sh.pending.extend(std::iter::repeat_n(
            [0.0; 2],
            lag.saturating_sub(self.pending.len()),
        ));
        sh.pending.extend(self.pending.iter().map(|c| c.as_array()));
        // The newest scan, from where it was cast, in the robot's frame now.
        let (p, s) = (believed, self.sensed_pose);
        let (sn, cs) = (-p.theta).sin_cos();
        let (dx, dy) = (s.x - p.x, s.y - p.y);
        let situation = certificate::Situation {
            ranges: &self.sensed,
            velocity: [velocity.v, velocity.w],
            scan_pose: [
                cs * dx - sn * dy,
                sn * dx + cs * dy,
                wrap_angle(s.theta - p.theta),
            ],
            pending: &sh.pending,
        };
        let certifier = if whole { &sh.step } else { &sh.tick };
        let c = certifier
            .certify_with(
                cmd.as_array(),
                expert.map_or(cmd.as_array(), |e| self.cfg.robot.clamp(e).as_array()),
                Some(&situation),
                &mut sh.obstacles,
            )
            .expect("the world's scan has the shield's beams and a finite velocity");
        let mut counts = ShieldCounts {
            commands: 1,
            ..ShieldCounts::default()
        };
        use protocol::ActStatus;
        match c.status {
            ActStatus::Brake => counts.brakes += 1,
            ActStatus::Shielded | ActStatus::ShieldedOutside => counts.shielded += 1,
            _ => {}
        }
        (Twist::new(c.action[0], c.action[1]), counts)
    }

    fn plan_query_for(cfg: &WorldConfig) -> PlanQuery {
        let e = &cfg.episode;
        PlanQuery {
            clearance: cfg.robot.radius,
            inflation_radius: e.global_inflation_radius,
            cost_scaling: e.global_cost_scaling,
            cost_weight: e.global_cost_weight,
            escape_radius: 0.6,
        }
    }

    /// Start an episode. The seed fixes everything that follows, bit for bit.
    pub fn reset(&mut self, spec: &EpisodeSpec) -> Result<Observation, SimError> {
        let r = self.cfg.robot.radius;
        let (s, g) = (spec.start.pos(), spec.goal);
        let cs = self.map.fine.distance_at(s);
        if !s.is_finite()
            || !spec.start.theta.is_finite()
            || cs < r
            || self.map.scene.disc_collides(s, r)
        {
            return Err(SimError::StartInObstacle {
                x: s.x,
                y: s.y,
                clearance: cs,
            });
        }
        let cg = self.map.fine.distance_at(g);
        if !g.is_finite() || cg < r {
            return Err(SimError::GoalInObstacle {
                x: g.x,
                y: g.y,
                clearance: cg,
            });
        }
        self.rng = ChaCha8Rng::seed_from_u64(spec.seed);
        if !self.nominal.randomize.is_empty() {
            // Its own stream, so the episode's other draws are the ones a
            // world with these values fixed would make.
            let mut draw = ChaCha8Rng::seed_from_u64(spec.seed ^ RANDOMIZE_STREAM);
            self.cfg = self.nominal.randomize.draw(&self.nominal, &mut draw);
        }
        self.robot = Robot {
            pose: spec.start,
            vel: Twist::ZERO,
        };
        self.goal = g;
        let escape = Self::plan_query_for(&self.cfg).escape_radius;
        self.path = self
            .map
            .plan
            .astar_with(&self.plan_cost, s, g, escape, None, None, &mut self.astar)
            .ok_or(SimError::NoPath)?;
        self.path_index = 0;
        self.steps = 0;
        self.max_steps = spec.max_steps.unwrap_or(self.cfg.episode.max_steps);
        self.collisions = 0;
        self.replans = 0;
        self.outcome = Outcome::Running;
        self.no_plan_steps = 0;
        self.since_replan = 0;
        self.blocked_streak = 0;
        self.in_contact = false;
        self.touching.clear();
        self.positions = vec![s];
        self.time = 0.0;
        self.move_base.reset();
        self.rotation_left = 0.0;
        self.pending.clear();
        self.odometry = self.cfg.base.drifts().then_some(spec.start);
        self.peds.clear();
        match &spec.crowd {
            Crowd::Random { count } => self.spawn_random_crowd(*count, s),
            Crowd::Scripted(list) => {
                for p in list {
                    let (radius, speed) = self.kind_defaults(p.kind);
                    let route = self
                        .map
                        .plan_path(p.start, p.goal, &ped_query(radius))
                        .unwrap_or_else(|| vec![p.start, p.goal]);
                    self.peds.push(Pedestrian {
                        pos: p.start,
                        vel: V2::ZERO,
                        radius,
                        kind: p.kind,
                        desired_speed: p.speed.unwrap_or(speed),
                        route,
                        route_index: 0,
                        goal: None,
                        wait: p.delay,
                        scripted: true,
                        stalled: 0.0,
                    });
                }
            }
        }
        let scan = self.sense();
        self.scans
            .start(&scan)
            .expect("the LiDAR casts the layout's beams");
        self.waypoint = self.compute_waypoint();
        Ok(self.observation())
    }

    fn kind_defaults(&mut self, kind: PedKind) -> (f64, f64) {
        let c = &self.cfg.crowd;
        match kind {
            PedKind::Walker => (
                c.walker_radius,
                self.rng.random_range(c.walker_speed[0]..=c.walker_speed[1]),
            ),
            PedKind::Wheelchair => (
                c.wheelchair_radius,
                self.rng
                    .random_range(c.wheelchair_speed[0]..=c.wheelchair_speed[1]),
            ),
        }
    }

    fn route(&self, from: usize, to: usize) -> Option<Arc<Vec<V2>>> {
        self.map
            .pedestrian_route(from, to, self.cfg.crowd.route_radius())
    }

    fn spawn_random_crowd(&mut self, count: usize, robot_start: V2) {
        let ng = self.map.pedestrian_goals.len();
        if ng < 2 {
            return;
        }
        let mut attempts = 0;
        while self.peds.len() < count && attempts < count * 50 {
            attempts += 1;
            let kind = if self
                .rng
                .random_bool(self.cfg.crowd.wheelchair_fraction.clamp(0.0, 1.0))
            {
                PedKind::Wheelchair
            } else {
                PedKind::Walker
            };
            let (radius, speed) = self.kind_defaults(kind);
            let from = self.rng.random_range(0..ng);
            let to = self.rng.random_range(0..ng);
            if from == to {
                continue;
            }
            let Some(route) = self.route(from, to) else {
                continue;
            };
            // Start somewhere along the route so the crowd is spread from the start.
            let idx = self.rng.random_range(0..route.len());
            let pos = route[idx];
            let clear_of_robot = (pos - robot_start).length() > 2.5;
            let clear_of_peds = self
                .peds
                .iter()
                .all(|p| (p.pos - pos).length() > p.radius + radius + 0.2);
            if !clear_of_robot || !clear_of_peds {
                continue;
            }
            self.peds.push(Pedestrian {
                pos,
                vel: V2::ZERO,
                radius,
                kind,
                desired_speed: speed,
                route: route.to_vec(),
                route_index: idx,
                goal: Some(to),
                wait: 0.0,
                scripted: false,
                stalled: 0.0,
            });
        }
    }

    /// Pedestrians that reached their goal dwell, then walk to a new random goal.
    /// One stuck in a jam for `JAM_SECONDS` gives up and heads for another goal
    /// from the nearest goal point, as people turn back in a blocked corridor.
    fn update_goals(&mut self) {
        const JAM_SECONDS: f64 = 4.0;
        let ng = self.map.pedestrian_goals.len();
        for i in 0..self.peds.len() {
            let p = &self.peds[i];
            let jammed = p.stalled > JAM_SECONDS;
            if p.scripted && jammed {
                // A scripted walker keeps its goal; in a jam it gives way half the
                // time (seeded): it steps 2 m back along its route, then goes on.
                let yields = self.rng.random_bool(0.5);
                let p = &mut self.peds[i];
                p.stalled = 0.0;
                if yields {
                    let mut k = p.route_index.min(p.route.len().saturating_sub(1));
                    while k > 0 && (p.route[k] - p.pos).length() < 2.0 {
                        k -= 1;
                    }
                    let back = p.route[k];
                    let mut r = vec![back];
                    r.extend_from_slice(&p.route[k..]);
                    p.route = r;
                    p.route_index = 0;
                }
                continue;
            }
            if p.scripted || p.wait > 0.0 || !(p.at_goal() || jammed) {
                continue;
            }
            let Some(mut from) = p.goal else { continue };
            if jammed {
                let pos = p.pos;
                from = (0..ng)
                    .min_by(|&a, &b| {
                        let da = (self.map.pedestrian_goals[a] - pos).length();
                        let db = (self.map.pedestrian_goals[b] - pos).length();
                        da.total_cmp(&db)
                    })
                    .unwrap_or(from);
            }
            for _ in 0..8 {
                let to = self.rng.random_range(0..ng);
                if to == from {
                    continue;
                }
                if let Some(route) = self.route(from, to) {
                    let dwell = self
                        .rng
                        .random_range(self.cfg.crowd.dwell[0]..=self.cfg.crowd.dwell[1]);
                    let p = &mut self.peds[i];
                    let mut r = route.to_vec();
                    if jammed {
                        // Walk from where it stands to the route's start first.
                        r.insert(0, p.pos);
                    }
                    p.route = r;
                    p.route_index = 0;
                    p.goal = Some(to);
                    p.wait = if jammed { 0.0 } else { dwell };
                    p.stalled = 0.0;
                    break;
                }
            }
        }
    }

    fn discs(&self) -> Vec<Disc> {
        self.peds
            .iter()
            .map(|p| Disc {
                center: p.pos,
                radius: p.radius,
            })
            .collect()
    }

    /// A LiDAR scan, taken into the local costmap; the scan.
    fn sense(&mut self) -> Vec<f32> {
        let scan = self.cast();
        let believed = self.believed_pose();
        self.costmap = LocalCostmap::from_scan(&self.cfg.lidar, &scan, &believed);
        self.sensed.clear();
        self.sensed.extend_from_slice(&scan);
        self.sensed_pose = believed;
        scan
    }

    /// The scan on the observation's directions: the scanner's own fan
    /// when it has one, perturbed, then resampled as the robot agent does.
    fn cast(&mut self) -> Vec<f32> {
        let lidar = &self.cfg.lidar;
        let Some(scanner) = lidar.scanner else {
            let mut scan = self.perfect_scan();
            crate::robot::perturb_scan(&self.cfg.lidar, &mut scan, &mut self.rng);
            return scan;
        };
        let discs = self.discs();
        let fan = scanner.geometry(lidar.max_range);
        let mut raw = vec![0f32; scanner.beams];
        crate::robot::cast_fan(
            &fan,
            lidar.max_range,
            &self.map.scene,
            &discs,
            &self.robot.pose,
            &mut raw,
        );
        crate::robot::perturb_scan(lidar, &mut raw, &mut self.rng);
        let scan = protocol::scan::resample(&fan, &raw, lidar.beams, lidar.max_range as f32)
            .expect("a validated scanner's fan describes its beams");
        self.fan_scan = Some((fan, raw));
        scan
    }

    /// What a perfect scanner of the observation's beams over 360° reads
    /// from the true pose now.
    fn perfect_scan(&self) -> Vec<f32> {
        let mut scan = vec![0f32; self.cfg.lidar.beams];
        cast_scan(
            &self.cfg.lidar,
            &self.map.scene,
            &self.discs(),
            &self.robot.pose,
            &mut scan,
        );
        scan
    }

    /// The newest scan as the LiDAR gave it, the local costmap's and the
    /// safety layer's: NaN where a beam measured nothing (outside another
    /// scanner's field of view), where [`World::scan`] reads no return.
    pub fn sensed_scan(&self) -> &[f32] {
        &self.sensed
    }

    /// The newest scan of another scanner (`[lidar.scanner]`) as its
    /// driver gives it, its fan's geometry and ranges, before resampling
    /// (None: the scanner is the observation's own).
    pub fn scanner_scan(&self) -> Option<(&protocol::scan::ScanGeometry, &[f32])> {
        self.cfg.lidar.scanner?;
        self.fan_scan.as_ref().map(|(g, r)| (g, r.as_slice()))
    }

    /// The latest scan of the observation's window (no return: `range_max`).
    pub fn scan(&self) -> &[f32] {
        self.scans
            .latest()
            .expect("a scan since the world was made")
    }

    /// The observation, assembled by protocol's one function (the robot
    /// agent's too).
    pub fn observation(&self) -> Observation {
        let (p, vel) = (self.believed_pose(), self.believed_velocity());
        let features = waypoint_features([p.x, p.y, p.theta], [self.waypoint.x, self.waypoint.y]);
        Observation(
            self.scans
                .observation([vel.v, vel.w], features)
                .expect("a scan since the world was made"),
        )
    }

    pub fn waypoint(&self) -> V2 {
        self.waypoint
    }

    /// What the robot publishes in one control step: its scan, its odometry
    /// and its waypoint (in the odometry's frame), as a real robot's drivers
    /// would; the robot agent assembles the policy's observation from them.
    pub fn sensor_messages(&self, seq: u64, stamp_us: u64) -> [protocol::Message; 3] {
        let (pose, velocity) = (self.believed_pose(), self.believed_velocity());
        [
            protocol::Message::Scan(protocol::Scan {
                seq,
                stamp_us,
                range_max: self.cfg.lidar.max_range as f32,
                ranges: self.scan().to_vec(),
            }),
            protocol::Message::Odometry(protocol::Odometry {
                seq,
                stamp_us,
                pose: [pose.x, pose.y, pose.theta],
                velocity: [velocity.v, velocity.w],
            }),
            protocol::Message::Waypoint(protocol::Waypoint {
                seq,
                stamp_us,
                position: [self.waypoint.x, self.waypoint.y],
            }),
        ]
    }

    /// What the local planners may look at now.
    pub fn planner_input(&self) -> PlannerInput<'_> {
        PlannerInput {
            pose: self.believed_pose(),
            vel: self.believed_velocity(),
            costmap: &self.costmap,
            static_map: &self.map.fine,
            scene: &self.map.scene,
            path: &self.path[self.path_index..],
            goal: self.goal,
            robot: &self.cfg.robot,
            control_period: self.cfg.episode.control_period,
        }
    }

    /// The waypoint by protocol's one rule (the robot agent's too).
    fn compute_waypoint(&self) -> V2 {
        let e = &self.cfg.episode;
        let rule = WaypointRule {
            lookahead: e.waypoint_lookahead,
            turn: e.waypoint_turn,
        };
        let p = self.believed_pose().pos();
        let w = waypoint::choose(
            &self.path[self.path_index..],
            p.into(),
            rule,
            self.goal.into(),
        );
        V2::new(w[0], w[1])
    }

    /// Advance the closest-point index along the path (monotonically, in a window).
    fn track_path(&mut self) -> f64 {
        let (index, distance) = waypoint::track(
            &self.path,
            self.path_index,
            self.believed_pose().pos().into(),
        );
        self.path_index = index;
        distance
    }

    /// Whether scan obstacles sit on the path within the LiDAR's range.
    fn path_blocked(&self) -> bool {
        let r = self.cfg.robot.radius;
        let p = self.believed_pose().pos();
        // Only obstacles on the next 2 m of path matter to the global planner; the
        // local planner handles what lies further ahead as it comes closer.
        let range = 2.0f64.min(self.cfg.lidar.max_range);
        self.path[self.path_index..]
            .iter()
            .step_by(2)
            .take_while(|q| (**q - p).length() < range)
            .any(|q| (*q - p).length() > r + 0.1 && self.costmap.nearest_point(*q, r).is_some())
    }

    /// A* with the current scan's obstacles marked lethal (ROS's global costmap
    /// obstacle layer).
    fn replan(&mut self) -> bool {
        self.replan_marking(f64::INFINITY)
    }

    /// A replan with the scan's obstacles marked only within `within` of the
    /// robot: a costmap-clearing recovery's.
    fn replan_marking(&mut self, within: f64) -> bool {
        let grid = &self.map.plan;
        let r = self.cfg.robot.radius;
        for &i in &self.scan_cells {
            self.scan_cost[i] = 0.0;
        }
        self.scan_cells.clear();
        let far = self.cfg.episode.scan_obstacle_cost as f32;
        let lethal_within = self.cfg.episode.scan_lethal_radius;
        let cells = (r / grid.resolution).ceil() as i64;
        let start = self.believed_pose().pos();
        for q in &self.costmap.points {
            let d = (*q - start).length();
            if d < r + 0.15 || d > within {
                continue; // what the robot touches now must not wall it in
            }
            // Obstacles right around the robot are lethal: boxed in by people or
            // furniture, the global planner finds no plan (the paper's aborts);
            // further away they only cost, so a person in a doorway is waited for.
            let mark = if d <= lethal_within {
                f32::INFINITY
            } else {
                far
            };
            if let Some((cx, cy)) = grid.cell_of(*q) {
                for dy in -cells..=cells {
                    for dx in -cells..=cells {
                        let (x, y) = (cx as i64 + dx, cy as i64 + dy);
                        if x >= 0
                            && y >= 0
                            && (x as usize) < grid.width
                            && (y as usize) < grid.height
                        {
                            let c = grid.center(x as usize, y as usize);
                            let i = y as usize * grid.width + x as usize;
                            if (c - *q).length() <= r && self.scan_cost[i] == 0.0 {
                                self.scan_cost[i] = mark;
                                self.scan_cells.push(i);
                            }
                        }
                    }
                }
            }
        }
        let escape = Self::plan_query_for(&self.cfg).escape_radius;
        // Local repair first: re-route to a path point ~8 m ahead and keep the rest
        // of the plan (a bounded search); a full replan only if that fails.
        let mut along = 0.0;
        let mut target = self.path.len() - 1;
        for i in self.path_index + 1..self.path.len() {
            along += (self.path[i] - self.path[i - 1]).length();
            if along >= 8.0 {
                target = i;
                break;
            }
        }
        if target + 1 < self.path.len() {
            let t = self.path[target];
            let window = (start.min(t) - V2::splat(3.0), start.max(t) + V2::splat(3.0));
            if let Some(mut seg) = grid.astar_with(
                &self.plan_cost,
                start,
                t,
                escape,
                Some(&self.scan_cost),
                Some(window),
                &mut self.astar,
            ) {
                seg.extend_from_slice(&self.path[target + 1..]);
                self.adopt(seg);
                return true;
            }
        }
        match grid.astar_with(
            &self.plan_cost,
            start,
            self.goal,
            escape,
            Some(&self.scan_cost),
            None,
            &mut self.astar,
        ) {
            Some(path) => {
                self.adopt(path);
                true
            }
            None => false,
        }
    }

    /// Cost of a path under the current global costmap (static + scan layers),
    /// summed over the planning cells it crosses; infinite if it crosses a lethal one.
    fn path_cost(&self, path: &[V2]) -> f64 {
        let grid = &self.map.plan;
        let mut total = 0.0;
        for s in path.windows(2) {
            let len = (s[1] - s[0]).length();
            let n = (len / grid.resolution).ceil().max(1.0) as usize;
            for k in 1..=n {
                let p = s[0] + (s[1] - s[0]) * (k as f64 / n as f64);
                let Some((x, y)) = grid.cell_of(p) else {
                    return f64::INFINITY;
                };
                let i = y * grid.width + x;
                let c = self.plan_cost[i].max(1.0) as f64 + self.scan_cost[i] as f64;
                total += c * len / n as f64;
            }
        }
        total
    }

    /// Switch to `candidate` only when it is clearly better than what is left of the
    /// current plan (or the current plan is blocked): without this hysteresis the
    /// plan flips between two routes around a person every few steps.
    fn adopt(&mut self, candidate: Vec<V2>) {
        self.replans += 1;
        let mut current = vec![self.believed_pose().pos()];
        current.extend_from_slice(&self.path[self.path_index..]);
        let (old, new) = (self.path_cost(&current), self.path_cost(&candidate));
        if !old.is_finite() || new < 0.85 * old {
            self.path = candidate;
            self.path_index = 0;
        }
    }

    /// Execute one control period with `cmd` (clamped to the robot's limits),
    /// the expert's command this step being a valid one.
    pub fn step(&mut self, cmd: Twist) -> Result<StepResult, SimError> {
        self.step_reporting(cmd, true)
    }

    /// [`World::step`], told whether the expert (the local planner move_base
    /// runs) gave a valid command in the state this step starts from:
    /// move_base's controller patience counts the steps it did not.
    pub fn step_reporting(
        &mut self,
        cmd: Twist,
        expert_valid: bool,
    ) -> Result<StepResult, SimError> {
        self.step_beside(cmd, None, expert_valid)
    }

    /// [`World::step_reporting`] with the expert's command in this state
    /// when it is known, for the safety layer.
    pub fn step_beside(
        &mut self,
        cmd: Twist,
        expert: Option<Twist>,
        expert_valid: bool,
    ) -> Result<StepResult, SimError> {
        self.step_with(Driver::Command {
            cmd,
            expert_valid,
            expert,
        })
    }

    /// Local-planner calls per control step: move_base's controller frequency
    /// over the control period, at least one.
    pub fn controller_ticks(&self) -> usize {
        let f = self.cfg.move_base.controller_frequency;
        ((self.cfg.episode.control_period * f).round() as usize).max(1)
    }

    /// One control period driven by `driver`.
    pub fn step_with(&mut self, mut driver: Driver<'_>) -> Result<StepResult, SimError> {
        if self.outcome != Outcome::Running {
            return Err(SimError::Ended(self.outcome));
        }
        if let Driver::Command { cmd, .. } = driver
            && !cmd.is_finite()
        {
            return Err(SimError::NonFiniteCommand { v: cmd.v, w: cmd.w });
        }
        let e = self.cfg.episode.clone();
        let substeps = (e.control_period / e.physics_dt).round().max(1.0) as usize;
        let dt = e.control_period / substeps as f64;
        let ticks = match driver {
            Driver::Command { .. } => 1,
            Driver::Planner(_) => self.controller_ticks().min(substeps),
        };
        let tick_period = e.control_period / ticks as f64;
        let costmap_period = 1.0 / self.cfg.move_base.costmap_update_frequency;
        let prev_pos = self.robot.pose.pos();
        let prev_wp = self.waypoint;
        let mut contact_now = false;
        let mut approach: f64 = 0.0;
        // Each object touched this step, with its contact as it began.
        let mut touched: Vec<(Touchable, Contact)> = Vec::new();
        let mut gave_up = None;
        let mut first = None;
        let mut requested = None;
        let mut shield = ShieldCounts::default();
        let mut since_costmap = 0.0;
        for tick in 0..ticks {
            // The command, whether the expert had a valid one, and the
            // expert's command beside a policy's (the safety layer's way out).
            let (cmd, valid, expert) = match &mut driver {
                Driver::Command {
                    cmd,
                    expert_valid,
                    expert,
                } => (*cmd, *expert_valid, *expert),
                Driver::Planner(planner) => {
                    if tick > 0 {
                        // The local costmap at its own update rate, the
                        // local plan pruned to where the robot is.
                        if since_costmap >= costmap_period - 1e-9 {
                            since_costmap = 0.0;
                            self.sense();
                        }
                        self.track_path();
                    }
                    if gave_up.is_some() {
                        // Aborted: move_base publishes zero velocity.
                        (Twist::ZERO, false, None)
                    } else {
                        let out = self.expert_at(&mut **planner, tick_period);
                        if !out.cmd.is_finite() {
                            return Err(SimError::NonFiniteCommand {
                                v: out.cmd.v,
                                w: out.cmd.w,
                            });
                        }
                        (out.cmd, out.ok, None)
                    }
                }
            };
            requested.get_or_insert(cmd);
            let (cmd, counts) = self.through_shield(cmd, ticks, expert);
            shield.add(&counts);
            first.get_or_insert(cmd);
            let cmd = self.cfg.robot.clamp(cmd);
            let cmd = self.executed(cmd, ticks);
            let (from, to) = (tick * substeps / ticks, (tick + 1) * substeps / ticks);
            for _ in from..to {
                let th = self.robot.pose.theta;
                let robot_agent = Agent {
                    pos: self.robot.pose.pos(),
                    vel: v2(th.cos(), th.sin()) * self.robot.vel.v,
                };
                step_crowd(
                    &self.cfg.crowd.social,
                    &self.map.fine,
                    &mut self.peds,
                    robot_agent,
                    self.cfg.robot.radius,
                    dt,
                );
                self.robot.integrate(&self.cfg.robot, cmd, dt);
                self.odometry_moves(dt);
                let (any, closing) = self.resolve_contacts(&mut touched);
                contact_now |= any;
                approach = approach.max(closing);
                self.time += dt;
            }
            since_costmap += tick_period;
            if gave_up.is_none() {
                gave_up = self.supervise(tick_period, valid);
            }
        }
        let command = first.expect("at least one tick");
        let requested = requested.expect("at least one tick");
        self.update_goals();
        let collision = contact_now && !self.in_contact;
        let severe =
            collision && e.severe_collision_speed > 0.0 && approach >= e.severe_collision_speed;
        if collision {
            self.collisions += 1;
        }
        self.in_contact = contact_now;
        let contacts = touched
            .iter()
            .filter(|(what, _)| !self.touching.contains(what))
            .map(|(_, c)| *c)
            .collect();
        self.touching = touched.iter().map(|(what, _)| *what).collect();

        let scan = self.sense();
        self.scans
            .push(&scan)
            .expect("the LiDAR casts the layout's beams");
        let min_range = scan.iter().fold(f32::INFINITY, |a, &b| a.min(b)) as f64;
        let clearance = min_range - self.cfg.robot.radius;
        let true_min_range = if self.cfg.lidar.perturbed() {
            let clean = self.perfect_scan();
            clean.iter().fold(f32::INFINITY, |a, &b| a.min(b)) as f64
        } else {
            min_range
        };

        // Global planner: follow, and replan when off the path or blocked.
        let deviation = self.track_path();
        self.since_replan += 1;
        // A blockage must persist over two consecutive checks before the global
        // planner routes around it: a person crossing the path is gone a second later.
        let blocked = self.path_blocked();
        self.blocked_streak = if blocked { self.blocked_streak + 1 } else { 0 };
        let need = deviation > e.replan_deviation
            || (self.since_replan >= e.replan_interval && self.blocked_streak >= 2);
        if need {
            self.since_replan = 0;
            if self.replan() {
                self.no_plan_steps = 0;
            } else {
                self.no_plan_steps += 1;
            }
        } else if self.no_plan_steps > 0 {
            // Still without a plan until a replan succeeds.
            self.no_plan_steps += 1;
            if self.since_replan >= 2 * e.replan_interval {
                self.since_replan = 0;
                if self.replan() {
                    self.no_plan_steps = 0;
                }
            }
        }
        self.waypoint = self.compute_waypoint();

        let pos = self.robot.pose.pos();
        let progress = (prev_wp - prev_pos).length() - (prev_wp - pos).length();
        let rc = &self.cfg.reward;
        let d_collision = rc.distance.of(min_range, clearance);
        let stuck = rc.stuck(progress, d_collision);
        let true_clearance = true_min_range - self.cfg.robot.radius;
        let true_stuck = rc.stuck(progress, rc.distance.of(true_min_range, true_clearance));
        let mut reward = rc.step_penalty
            + progress
            + (d_collision - rc.collision_offset).min(0.0)
            + if stuck { rc.stuck_penalty } else { 0.0 };

        self.steps += 1;
        self.positions.push(pos);
        let moved_recently = if e.trapped_window > 0 && self.positions.len() > e.trapped_window {
            let old = self.positions[self.positions.len() - 1 - e.trapped_window];
            (pos - old).length() >= e.trapped_distance
        } else {
            true
        };
        self.outcome = if (pos - self.goal).length() < e.goal_tolerance {
            Outcome::ReachedGoal
        } else if severe {
            Outcome::AbortedCollision
        } else if let Some(t) = gave_up {
            match t {
                Trigger::Planning => Outcome::AbortedNoPlan,
                Trigger::Controlling => Outcome::AbortedNoControl,
            }
        } else if !self.cfg.move_base.enabled && self.no_plan_steps >= e.max_no_plan_steps {
            Outcome::AbortedNoPlan
        } else if !moved_recently {
            Outcome::AbortedTrapped
        } else if self.steps >= self.max_steps {
            Outcome::Timeout
        } else {
            Outcome::Running
        };
        if rc.terminal_rewards {
            match self.outcome {
                Outcome::Running => {}
                Outcome::ReachedGoal => reward = rc.goal_reward,
                Outcome::Timeout => reward = rc.timeout_reward,
                _ => reward = rc.abort_reward,
            }
        }
        Ok(StepResult {
            reward,
            done: matches!(self.outcome, Outcome::ReachedGoal) || self.outcome.is_aborted(),
            truncated: self.outcome == Outcome::Timeout,
            outcome: self.outcome,
            min_range,
            true_min_range,
            clearance,
            progress,
            stuck,
            true_stuck,
            collision,
            approach_speed: approach,
            contacts,
            command,
            requested,
            shield,
        })
    }

    /// move_base's supervision after `dt` seconds of control: patience,
    /// recoveries, and the trigger of an abort.
    fn supervise(&mut self, dt: f64, expert_valid: bool) -> Option<Trigger> {
        if !self.cfg.move_base.enabled {
            return None;
        }
        if self.rotation_left > 0.0 {
            // Recovering (move_base is clearing): no supervision meanwhile.
            self.rotation_left = (self.rotation_left - dt).max(0.0);
            return None;
        }
        let plan = self.no_plan_steps == 0;
        match self.move_base.step(dt, plan, expert_valid) {
            Decision::Continue => None,
            Decision::Recover(Recovery::ClearCostmap { beyond }) => {
                self.since_replan = 0;
                if self.replan_marking(beyond) {
                    self.no_plan_steps = 0;
                }
                None
            }
            Decision::Recover(Recovery::Rotate) => {
                self.rotation_left = self.rotation_recovery_duration();
                None
            }
            Decision::Abort(t) => Some(t),
        }
    }

    /// How long rotate_recovery turns the robot once around: at the
    /// rotational speed ROS's rotate recovery uses (1 rad/s, or the robot's
    /// limit if lower), one full turn.
    fn rotation_recovery_duration(&self) -> f64 {
        std::f64::consts::TAU / self.rotation_recovery_speed()
    }

    fn rotation_recovery_speed(&self) -> f64 {
        ROTATE_RECOVERY_SPEED.min(self.cfg.robot.max_w)
    }

    /// The command a recovery behaviour gives now, if one runs (the expert's
    /// command while it lasts).
    pub fn recovery_command(&self) -> Option<Twist> {
        (self.rotation_left > 0.0).then(|| Twist::new(0.0, self.rotation_recovery_speed()))
    }

    /// The expert's command in this state as move_base gives it: the recovery
    /// behaviour's while one runs, else the local planner's.
    pub fn expert(&self, planner: &mut dyn LocalPlanner) -> PlanOutput {
        self.expert_at(planner, self.cfg.episode.control_period)
    }

    /// [`World::expert`] for a planner called every `period` seconds.
    fn expert_at(&self, planner: &mut dyn LocalPlanner, period: f64) -> PlanOutput {
        match self.recovery_command() {
            Some(cmd) => PlanOutput { cmd, ok: true },
            None => {
                let mut input = self.planner_input();
                input.control_period = period;
                planner.plan(&input)
            }
        }
    }

    /// The robot cannot pass through walls or people. A pedestrian overlapping the
    /// robot steps back out of it; only when a wall stops the pedestrian does the
    /// robot give way by the rest of the overlap.
    /// Returns whether anything touched, and the fastest approach: the speed
    /// at which the robot was closing in on what it touched (m/s). Each
    /// object touched for the first time this step is added to `touched`
    /// with its contact.
    fn resolve_contacts(&mut self, touched: &mut Vec<(Touchable, Contact)>) -> (bool, f64) {
        let r = self.cfg.robot.radius;
        let th = self.robot.pose.theta;
        let speed = self.robot.vel.v;
        let u = v2(th.cos(), th.sin()) * speed;
        let mut note = |what: Touchable, kind: ContactKind, n: V2, closing: f64, at: V2| {
            if touched.iter().any(|(w, _)| *w == what) {
                return;
            }
            let towards = u.dot(n);
            touched.push((
                what,
                Contact {
                    kind,
                    robot_speed: speed.abs(),
                    robot_towards: towards,
                    closing_speed: closing,
                    at_fault: towards > AT_FAULT_SPEED,
                    x: at.x,
                    y: at.y,
                },
            ));
        };
        // How fast the robot was closing in on a wall that pushed it back by
        // `push`, and the direction from the robot to the wall.
        let into_wall = |push: V2| {
            let l = push.length();
            if l > 1e-12 {
                (-u.dot(push / l), -push / l)
            } else {
                (0.0, V2::ZERO)
            }
        };
        let start = self.robot.pose.pos();
        let (mut p, mut any) = self.map.scene.resolve_disc(start, r);
        let mut approach: f64 = 0.0;
        if any {
            let (closing, n) = into_wall(p - start);
            approach = approach.max(closing);
            note(Touchable::Scene, ContactKind::Static, n, closing, p + n * r);
        }
        for (i, ped) in self.peds.iter_mut().enumerate() {
            let d = ped.pos - p;
            let dist = d.length();
            let min = r + ped.radius;
            if dist < min {
                any = true;
                let n = if dist > 1e-9 { d / dist } else { V2::X };
                let closing = (u - ped.vel).dot(n);
                approach = approach.max(closing);
                note(
                    Touchable::Pedestrian(i),
                    ped.kind.into(),
                    n,
                    closing,
                    p + n * r,
                );
                ped.pos += n * (min - dist);
                // A body pressed against the robot stops pushing into it.
                let into = ped.vel.dot(n);
                if into < 0.0 {
                    ped.vel -= n * into;
                }
                let (q, _) = self.map.scene.resolve_disc(ped.pos, ped.radius);
                ped.pos = q;
                let left = min - (ped.pos - p).length();
                if left > 0.0 {
                    p -= n * left;
                }
            }
        }
        let (q, t2) = self.map.scene.resolve_disc(p, r);
        if t2 {
            let (closing, n) = into_wall(q - p);
            approach = approach.max(closing);
            note(Touchable::Scene, ContactKind::Static, n, closing, q + n * r);
        }
        any |= t2;
        self.robot.pose.x = q.x;
        self.robot.pose.y = q.y;
        (any, approach)
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    /// The pose the robot's software works from: its odometry's when that
    /// drifts, the true pose otherwise.
    pub fn believed_pose(&self) -> Pose2 {
        self.odometry.unwrap_or(self.robot.pose)
    }

    /// The velocity the robot's software reads: the odometry's (the true
    /// one scaled by its errors) when that drifts, the true one otherwise.
    pub fn believed_velocity(&self) -> Twist {
        if self.odometry.is_none() {
            return self.robot.vel;
        }
        let o = &self.cfg.base.odometry;
        Twist::new(
            self.robot.vel.v * (1.0 + o.v_scale_error),
            self.robot.vel.w * (1.0 + o.w_scale_error),
        )
    }

    /// The command the base executes in a tick where `cmd` was given: the
    /// one given `command_delay_periods` control periods (of `ticks` ticks)
    /// before, at rest before the first.
    fn executed(&mut self, cmd: Twist, ticks: usize) -> Twist {
        let lag = self.cfg.base.command_delay_periods * ticks;
        if lag == 0 {
            return cmd;
        }
        self.pending.push_back(cmd);
        let mut out = Twist::ZERO;
        while self.pending.len() > lag {
            out = self.pending.pop_front().expect("longer than the lag");
        }
        out
    }

    /// The odometry's pose after `dt` of the base's velocity: the measured
    /// speed and turn rate (the true ones scaled by their errors) along
    /// their arc, and the heading's random walk over the distance.
    fn odometry_moves(&mut self, dt: f64) {
        let Some(mut pose) = self.odometry else {
            return;
        };
        let Twist { v, w } = self.believed_velocity();
        pose.advance(v, w, dt);
        let o = &self.cfg.base.odometry;
        let d = (v * dt).abs();
        if o.heading_walk > 0.0 && d > 0.0 {
            use rand_distr::Distribution;
            let walk = rand_distr::Normal::new(0.0, o.heading_walk * d.sqrt())
                .expect("a positive standard deviation");
            pose.theta = wrap_angle(pose.theta + walk.sample(&mut self.rng));
        }
        self.odometry = Some(pose);
    }
}
