//! Timed Elastic Band as teb_local_planner builds it: a band of poses
//! (x, y, theta) with the time intervals between them, optimised as a sparse
//! least-squares problem whose soft constraints are teb_local_planner's edges —
//! velocity and acceleration limits, time optimality, differential-drive
//! kinematics (non-holonomic and forward-drive), obstacle clearance
//! (min_obstacle_dist, inflation_dist), via-points on the global path and the
//! preferred turning direction of its oscillation recovery. The solver is
//! Levenberg–Marquardt over nalgebra (g2o's default for TEB), with teb's outer
//! loop (resize band, re-associate obstacles, grow the obstacle weight by
//! `weight_adapt_factor`) around the inner iterations.
//!
//! Around one band, the rest of TebLocalPlannerROS and its HomotopyClassPlanner:
//! - homotopy classes (`enable_homotopy_class_planning`): the bands of earlier
//!   calls renewed (duplicates of a class and detours dropped), the initial plan's
//!   band injected, new bands from the distinct paths of a probabilistic roadmap
//!   (`super::homotopy`) up to `max_number_classes`, each optimised, the cheapest
//!   selected with `selection_cost_hysteresis` for the last best and
//!   `selection_prefer_initial_plan` for the initial plan's class;
//! - the feasibility check from pose 0 through `feasibility_check_no_poses`, with
//!   interpolation where poses are far apart; an infeasible best band is dropped
//!   and the next tried, unless it was last call's best (then: zero command);
//! - `shrink_horizon_backup` (half the plan after infeasible bands) and
//!   `oscillation_recovery` (a preferred turning direction while the commands
//!   oscillate), on a clock advanced by each call's control period.
//!
//! The command is taken from the first `control_look_ahead_poses` of the best band.

use super::banded::{BandedSpd, solve_factored};
use super::homotopy::{self, RoadmapParams, Signature};
use super::{LocalPlanner, ParamError, PlanOutput, PlannerInput};
use crate::geometry::{V2, v2, wrap_angle};
use crate::kinematics::Twist;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// teb_local_planner parameters under their ROS names, with the defaults
/// TebLocalPlannerReconfigure.cfg ships on noetic (dynamic_reconfigure applies them
/// over teb_config.h's). Deliberate changes and Tether's own keys:
/// - the footprint is teb's "circular" model with the robot's radius (0.22 m) and
///   `min_obstacle_dist` 0.15 m instead of the "point" model with 0.5 m, so a
///   0.9 m doorway (0.45 m half width) leaves 0.45 - 0.22 - 0.15 = 0.08 m more than
///   `penalty_epsilon` 0.05 — with the point model no robot could pass it;
/// - `feasibility_check_from_start` (true: ROS's check of poses 0..=N with
///   interpolation; false: poses 1..N-1, the tether-v1 check);
/// - `roadmap_exploration_budget`: vertices the roadmap's depth-first search may
///   expand per call (ROS has no bound; the number of simple paths grows
///   exponentially with the samples);
/// - `homotopy_obstacle_cell`: the scan's obstacle points are thinned to one per
///   cell of this size for the roadmap and the signatures (ROS takes every costmap
///   cell, 0.05 m);
/// - `lm_max_trials`: damped steps Levenberg–Marquardt tries before an inner
///   iteration gives up (g2o's `maxTrialsAfterFailure`, 10; tether-v1: 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TebParams {
    pub dt_ref: f64,
    pub dt_hysteresis: f64,
    pub min_samples: usize,
    pub max_samples: usize,
    pub max_global_plan_lookahead_dist: f64,
    pub global_plan_viapoint_sep: f64,
    pub force_reinit_new_goal_dist: f64,
    pub force_reinit_new_goal_angular: f64,
    pub max_vel_x: f64,
    pub max_vel_x_backwards: f64,
    pub max_vel_theta: f64,
    pub acc_lim_x: f64,
    pub acc_lim_theta: f64,
    pub min_obstacle_dist: f64,
    pub inflation_dist: f64,
    /// Radius of teb's circular footprint model; None = the robot's own radius
    /// (0 would be teb's point model).
    pub footprint_radius: Option<f64>,
    pub penalty_epsilon: f64,
    /// Obstacles whose clearance from a pose's footprint is below this times
    /// `min_obstacle_dist` are all attached to the pose; beyond
    /// `obstacle_association_cutoff_factor` times it none are; between, the nearest
    /// on each side. Clearances, as in ROS's default point model (ROS measures from
    /// the centre for a circular footprint, which would put the forced inclusion
    /// inside the robot).
    pub obstacle_association_force_inclusion_factor: f64,
    pub obstacle_association_cutoff_factor: f64,
    pub costmap_obstacles_behind_robot_dist: f64,
    pub weight_max_vel_x: f64,
    pub weight_max_vel_theta: f64,
    pub weight_acc_lim_x: f64,
    pub weight_acc_lim_theta: f64,
    pub weight_kinematics_nh: f64,
    pub weight_kinematics_forward_drive: f64,
    pub weight_optimaltime: f64,
    pub weight_obstacle: f64,
    pub weight_inflation: f64,
    pub weight_viapoint: f64,
    pub weight_adapt_factor: f64,
    pub weight_prefer_rotdir: f64,
    pub no_inner_iterations: usize,
    pub no_outer_iterations: usize,
    pub feasibility_check_no_poses: usize,
    pub feasibility_check_from_start: bool,
    pub control_look_ahead_poses: usize,
    pub shrink_horizon_backup: bool,
    pub shrink_horizon_min_duration: f64,
    pub oscillation_recovery: bool,
    pub oscillation_v_eps: f64,
    pub oscillation_omega_eps: f64,
    pub oscillation_recovery_min_duration: f64,
    pub oscillation_filter_duration: f64,
    pub enable_homotopy_class_planning: bool,
    /// Optimise the bands of the homotopy classes in parallel (rayon's pool).
    pub enable_multithreading: bool,
    pub max_number_classes: usize,
    pub max_number_plans_in_current_class: usize,
    pub selection_cost_hysteresis: f64,
    pub selection_prefer_initial_plan: f64,
    pub selection_obst_cost_scale: f64,
    pub selection_viapoint_cost_scale: f64,
    pub roadmap_graph_no_samples: usize,
    pub roadmap_graph_area_width: f64,
    pub roadmap_graph_area_length_scale: f64,
    pub obstacle_heading_threshold: f64,
    pub delete_detours_backwards: bool,
    pub detours_orientation_tolerance: f64,
    pub length_start_orientation_vector: f64,
    pub max_ratio_detours_duration_best_duration: f64,
    pub xy_goal_tolerance: f64,
    pub roadmap_exploration_budget: usize,
    pub homotopy_obstacle_cell: f64,
    pub lm_max_trials: usize,
}

impl Default for TebParams {
    fn default() -> Self {
        TebParams {
            dt_ref: 0.3,
            dt_hysteresis: 0.1,
            min_samples: 3,
            max_samples: 500,
            max_global_plan_lookahead_dist: 3.0,
            global_plan_viapoint_sep: -0.1,
            force_reinit_new_goal_dist: 1.0,
            force_reinit_new_goal_angular: 0.78,
            max_vel_x: 0.4,
            max_vel_x_backwards: 0.2,
            max_vel_theta: 0.3,
            acc_lim_x: 0.5,
            acc_lim_theta: 0.5,
            min_obstacle_dist: 0.15,
            inflation_dist: 0.6,
            footprint_radius: None,
            penalty_epsilon: 0.05,
            obstacle_association_force_inclusion_factor: 1.5,
            obstacle_association_cutoff_factor: 5.0,
            costmap_obstacles_behind_robot_dist: 1.5,
            weight_max_vel_x: 2.0,
            weight_max_vel_theta: 1.0,
            weight_acc_lim_x: 1.0,
            weight_acc_lim_theta: 1.0,
            weight_kinematics_nh: 1000.0,
            weight_kinematics_forward_drive: 1.0,
            weight_optimaltime: 1.0,
            weight_obstacle: 50.0,
            weight_inflation: 0.1,
            weight_viapoint: 1.0,
            weight_adapt_factor: 2.0,
            weight_prefer_rotdir: 50.0,
            no_inner_iterations: 5,
            no_outer_iterations: 4,
            feasibility_check_no_poses: 5,
            feasibility_check_from_start: true,
            control_look_ahead_poses: 1,
            shrink_horizon_backup: true,
            shrink_horizon_min_duration: 10.0,
            oscillation_recovery: true,
            oscillation_v_eps: 0.1,
            oscillation_omega_eps: 0.1,
            oscillation_recovery_min_duration: 10.0,
            oscillation_filter_duration: 10.0,
            enable_homotopy_class_planning: true,
            enable_multithreading: true,
            max_number_classes: 5,
            max_number_plans_in_current_class: 1,
            selection_cost_hysteresis: 1.0,
            selection_prefer_initial_plan: 0.95,
            selection_obst_cost_scale: 2.0,
            selection_viapoint_cost_scale: 1.0,
            roadmap_graph_no_samples: 15,
            roadmap_graph_area_width: 5.0,
            roadmap_graph_area_length_scale: 1.0,
            obstacle_heading_threshold: 0.45,
            delete_detours_backwards: true,
            detours_orientation_tolerance: std::f64::consts::FRAC_PI_2,
            length_start_orientation_vector: 0.4,
            max_ratio_detours_duration_best_duration: 3.0,
            xy_goal_tolerance: 0.2,
            roadmap_exploration_budget: 2000,
            homotopy_obstacle_cell: 0.25,
            lm_max_trials: 10,
        }
    }
}

impl TebParams {
    /// The TEB of the tether-v1 world: via-points every 0.5 m, `min_obstacle_dist`
    /// 0.2 m, `penalty_epsilon`
    /// 0.1, a constant obstacle weight, one band, no recoveries, the feasibility of
    /// poses 1..4.
    pub fn tether_v1() -> TebParams {
        TebParams {
            max_samples: 100,
            global_plan_viapoint_sep: 0.5,
            // Never: |wrap(angle)| <= pi.
            force_reinit_new_goal_angular: std::f64::consts::TAU,
            min_obstacle_dist: 0.2,
            penalty_epsilon: 0.1,
            obstacle_association_force_inclusion_factor: 0.0,
            costmap_obstacles_behind_robot_dist: f64::INFINITY,
            weight_adapt_factor: 1.0,
            feasibility_check_from_start: false,
            shrink_horizon_backup: false,
            oscillation_recovery: false,
            enable_homotopy_class_planning: false,
            lm_max_trials: 6,
            ..TebParams::default()
        }
    }

    /// Values teb_local_planner would not accept (or that cannot plan), named.
    pub fn validate(&self) -> Result<(), ParamError> {
        // (name, value, whether 0 is allowed)
        let bounds = [
            ("dt_ref", self.dt_ref, false),
            ("max_vel_x", self.max_vel_x, false),
            ("max_vel_theta", self.max_vel_theta, false),
            ("acc_lim_x", self.acc_lim_x, false),
            ("acc_lim_theta", self.acc_lim_theta, false),
            (
                "max_global_plan_lookahead_dist",
                self.max_global_plan_lookahead_dist,
                false,
            ),
            ("homotopy_obstacle_cell", self.homotopy_obstacle_cell, false),
            ("min_obstacle_dist", self.min_obstacle_dist, true),
            ("penalty_epsilon", self.penalty_epsilon, true),
            ("weight_adapt_factor", self.weight_adapt_factor, true),
            ("max_vel_x_backwards", self.max_vel_x_backwards, true),
            (
                "selection_cost_hysteresis",
                self.selection_cost_hysteresis,
                true,
            ),
            (
                "selection_prefer_initial_plan",
                self.selection_prefer_initial_plan,
                true,
            ),
        ];
        for (name, v, zero_ok) in bounds {
            if v.is_nan() || v < 0.0 || (v == 0.0 && !zero_ok) {
                let bound = if zero_ok {
                    "must be >= 0"
                } else {
                    "must be > 0"
                };
                return Err(ParamError::new(format!("planners.teb.{name}"), bound, v));
            }
        }
        if let Some(r) = self.footprint_radius
            && (r.is_nan() || r < 0.0)
        {
            return Err(ParamError::new(
                "planners.teb.footprint_radius",
                "must be >= 0",
                r,
            ));
        }
        if self.min_samples < 2 || self.max_samples < self.min_samples {
            return Err(ParamError::new(
                "planners.teb.min_samples, max_samples",
                "must be 2 <= min_samples <= max_samples",
                format!("{}, {}", self.min_samples, self.max_samples),
            ));
        }
        if self.max_number_classes == 0 || self.lm_max_trials == 0 {
            return Err(ParamError::new(
                "planners.teb.max_number_classes, lm_max_trials",
                "must be >= 1",
                format!("{}, {}", self.max_number_classes, self.lm_max_trials),
            ));
        }
        Ok(())
    }

    /// Radius of the footprint TEB plans with, for a robot of `robot_radius`.
    pub fn footprint(&self, robot_radius: f64) -> f64 {
        self.footprint_radius.unwrap_or(robot_radius)
    }

    /// The roadmap's parameters; an edge must clear obstacles by the footprint plus
    /// `min_obstacle_dist` (ROS: `min_obstacle_dist`, its default footprint being a point).
    fn roadmap(&self, footprint: f64) -> RoadmapParams {
        RoadmapParams {
            no_samples: self.roadmap_graph_no_samples,
            area_width: self.roadmap_graph_area_width,
            area_length_scale: self.roadmap_graph_area_length_scale,
            obstacle_heading_threshold: self.obstacle_heading_threshold,
            clearance: footprint + self.min_obstacle_dist,
            min_start_goal_dist: self.xy_goal_tolerance,
            exploration_budget: self.roadmap_exploration_budget,
        }
    }
}

/// The band: poses[0] is the robot, poses[last] the local goal (both fixed);
/// dts[k] is the time between poses k and k+1.
#[derive(Debug, Clone, Default)]
pub struct Band {
    pub poses: Vec<[f64; 3]>,
    pub dts: Vec<f64>,
}

impl Band {
    fn positions(&self) -> Vec<V2> {
        self.poses.iter().map(|q| v2(q[0], q[1])).collect()
    }
    fn duration(&self) -> f64 {
        self.dts.iter().sum()
    }
}

/// teb's RotType: the turning direction its oscillation recovery prefers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RotDir {
    Left,
    Right,
}

/// One band of the homotopy-class planner (teb's TebOptimalPlanner).
#[derive(Debug, Clone)]
struct Candidate {
    id: u64,
    band: Band,
    /// Selection cost of its last optimisation; None before the first one.
    cost: Option<f64>,
    signature: Signature,
}

/// TebLocalPlannerROS's recovery state, on the planner's own clock.
#[derive(Debug, Clone)]
struct Recovery {
    clock: f64,
    no_infeasible_plans: usize,
    time_last_infeasible_plan: f64,
    time_last_oscillation: f64,
    last_cmd: Twist,
    /// teb's FailureDetector: the last commands, normalised to the limits.
    commands: VecDeque<(f64, f64)>,
    preferred: Option<RotDir>,
}

impl Default for Recovery {
    fn default() -> Self {
        Recovery {
            clock: 0.0,
            no_infeasible_plans: 0,
            time_last_infeasible_plan: f64::NEG_INFINITY,
            time_last_oscillation: f64::NEG_INFINITY,
            last_cmd: Twist::ZERO,
            commands: VecDeque::new(),
            preferred: None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Teb {
    pub params: TebParams,
    candidates: Vec<Candidate>,
    best: Option<u64>,
    initial_plan: Option<u64>,
    next_id: u64,
    rng: ChaCha8Rng,
    recovery: Recovery,
    /// How many homotopy classes the last call optimised (for tests and benchmarks).
    pub last_classes: usize,
}

/// One soft constraint of the band.
#[derive(Debug, Clone, Copy)]
enum Edge {
    Velocity(usize),
    Acceleration(usize),
    AccelerationStart,
    TimeOptimal(usize),
    Kinematics(usize),
    Obstacle {
        pose: usize,
        point: V2,
    },
    ViaPoint {
        pose: usize,
        point: V2,
    },
    /// teb's EdgePreferRotDir on segment k: +1 prefers left turns, -1 right.
    PreferRotDir {
        seg: usize,
        sign: f64,
    },
}

fn penalty_interval(var: f64, lo: f64, hi: f64, eps: f64) -> f64 {
    if var < lo + eps {
        lo + eps - var
    } else if var <= hi - eps {
        0.0
    } else {
        var - (hi - eps)
    }
}

fn penalty_below(var: f64, a: f64, eps: f64) -> f64 {
    if var >= a + eps { 0.0 } else { a + eps - var }
}

/// The slope of [`penalty_interval`] by `var`. On a kink itself (a band's
/// poses that coincide, headings that are equal: exact values TEB's bands
/// take) the mean of the slopes either side, as central differences (and
/// g2o's numerical Jacobians in teb_local_planner) see it.
fn interval_slope(var: f64, lo: f64, hi: f64, eps: f64) -> f64 {
    let (lo, hi) = (lo + eps, hi - eps);
    if var < lo {
        -1.0
    } else if var == lo {
        -0.5
    } else if var < hi {
        0.0
    } else if var == hi {
        0.5
    } else {
        1.0
    }
}

/// The slope of [`penalty_below`] by `var`, on its kink the mean of the
/// slopes either side (see [`interval_slope`]).
fn below_slope(var: f64, a: f64, eps: f64) -> f64 {
    let a = a + eps;
    if var > a {
        0.0
    } else if var == a {
        -0.5
    } else {
        -1.0
    }
}

fn fast_sigmoid(x: f64) -> f64 {
    x / (1.0 + x.abs())
}

/// The derivative of one residual of an edge: by the (x, y, theta) of up to
/// three consecutive poses and by up to two consecutive time intervals,
/// slot 0 being the edge's first (see [`Problem::layout`]).
#[derive(Debug, Clone, Copy, Default)]
struct Row {
    pose: [[f64; 3]; 3],
    dt: [f64; 2],
}

/// A segment's velocities and their derivatives ([`Problem::seg_vel`]).
#[derive(Debug, Clone, Copy)]
struct Seg {
    v: f64,
    w: f64,
    gv: Row,
    gw: Row,
}

/// What every edge reads of one point ([`Problem::at`]).
#[derive(Debug, Default)]
struct At {
    trig: Vec<(f64, f64)>,
    segs: Vec<Seg>,
}

impl At {
    fn with_capacity(segments: usize) -> At {
        At {
            trig: Vec::with_capacity(segments + 1),
            segs: Vec::with_capacity(segments),
        }
    }
}

impl Row {
    fn scaled(&self, s: f64) -> Row {
        let mut out = *self;
        out.pose.iter_mut().flatten().for_each(|v| *v *= s);
        out.dt.iter_mut().for_each(|v| *v *= s);
        out
    }

    /// self += s * other.
    fn axpy(&mut self, s: f64, other: &Row) {
        for (a, b) in self
            .pose
            .iter_mut()
            .flatten()
            .zip(other.pose.iter().flatten())
        {
            *a += s * b;
        }
        for (a, b) in self.dt.iter_mut().zip(&other.dt) {
            *a += s * b;
        }
    }

    /// The same derivative with every slot one later: segment k+1's rows
    /// within an edge that starts at segment k.
    fn shifted(&self) -> Row {
        Row {
            pose: [[0.0; 3], self.pose[0], self.pose[1]],
            dt: [0.0, self.dt[0]],
        }
    }
}

/// The optimisation problem of one outer iteration.
struct Problem<'a> {
    p: &'a TebParams,
    start: [f64; 3],
    goal: [f64; 3],
    /// Number of segments (band poses - 1).
    m: usize,
    v0: Twist,
    footprint: f64,
    /// weight_obstacle times this outer iteration's weight multiplier.
    weight_obstacle: f64,
    edges: Vec<Edge>,
}

impl Problem<'_> {
    fn n_vars(&self) -> usize {
        4 * self.m - 3
    }
    /// Widest coupling between two variables of one edge (the normal matrix's bandwidth).
    fn bandwidth(&self) -> usize {
        let mut vars = Vec::with_capacity(12);
        let mut b = 0;
        for e in &self.edges {
            self.edge_vars(e, &mut vars);
            if let (Some(lo), Some(hi)) = (vars.iter().min(), vars.iter().max()) {
                b = b.max(hi - lo);
            }
        }
        b
    }
    /// Variable layout, interleaved so the normal matrix is banded:
    /// [dt_0, x_1, y_1, th_1, dt_1, x_2, ..., th_{m-1}, dt_{m-1}].
    fn pose_vars(&self, i: usize) -> Option<usize> {
        if i == 0 || i >= self.m {
            None
        } else {
            Some(4 * (i - 1) + 1)
        }
    }
    fn dt_var(&self, k: usize) -> usize {
        4 * k
    }
    fn pose(&self, x: &[f64], i: usize) -> [f64; 3] {
        match self.pose_vars(i) {
            Some(o) => [x[o], x[o + 1], x[o + 2]],
            None if i == 0 => self.start,
            None => self.goal,
        }
    }
    fn dt(&self, x: &[f64], k: usize) -> f64 {
        x[self.dt_var(k)].max(1e-3)
    }

    /// An edge's variables, in the order of its Jacobian's columns: the
    /// variables of the poses [`Problem::layout`] names (fixed poses have
    /// none), then its intervals.
    fn edge_vars(&self, e: &Edge, out: &mut Vec<usize>) {
        out.clear();
        let (first_pose, poses, first_dt, dts) = Self::layout(e);
        for i in first_pose..first_pose + poses {
            if let Some(o) = self.pose_vars(i) {
                out.extend([o, o + 1, o + 2]);
            }
        }
        out.extend((first_dt..first_dt + dts).map(|k| self.dt_var(k)));
    }

    /// What every edge reads of `x`, computed once per point: each pose's
    /// (cos, sin), start and goal included, and each segment's velocities
    /// (with `JAC`, their derivatives). A segment's velocities enter its
    /// velocity edge and the two acceleration edges around it: computed here
    /// once, not three times, with the same arithmetic.
    fn at<const JAC: bool>(&self, x: &[f64], out: &mut At) {
        out.trig.clear();
        out.trig.extend((0..=self.m).map(|i| {
            let th = self.pose(x, i)[2];
            (th.cos(), th.sin())
        }));
        out.segs.clear();
        for k in 0..self.m {
            let seg = self.seg_vel::<JAC>(x, &out.trig, k);
            out.segs.push(seg);
        }
    }

    /// The derivative of `dt(x, k)` by its variable: 1, or 0 where the
    /// floor holds it.
    fn dt_slope(&self, x: &[f64], k: usize) -> f64 {
        if x[self.dt_var(k)] > 1e-3 { 1.0 } else { 0.0 }
    }

    /// Segment k's velocities (v, w) and their derivatives (rows over pose k
    /// in slot 0, pose k+1 in slot 1 and the segment's interval in dt slot 0).
    /// v = |b - a| / dt · s(100 (b - a)·(cos θa, sin θa)), s the fast sigmoid
    /// x / (1 + |x|) whose derivative is 1 / (1 + |x|)²; w = wrap(θb - θa) / dt.
    /// Without `JAC` the rows are left zero.
    fn seg_vel<const JAC: bool>(&self, x: &[f64], trig: &[(f64, f64)], k: usize) -> Seg {
        let a = self.pose(x, k);
        let b = self.pose(x, k + 1);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let dist = (dx * dx + dy * dy).sqrt();
        let dt = self.dt(x, k);
        let (ca, sa) = trig[k];
        let arg = 100.0 * (dx * ca + dy * sa);
        let sign = fast_sigmoid(arg);
        let v = dist / dt * sign;
        let w = wrap_angle(b[2] - a[2]) / dt;
        if !JAC {
            return Seg {
                v,
                w,
                gv: Row::default(),
                gw: Row::default(),
            };
        }
        let slope = 1.0 / ((1.0 + arg.abs()) * (1.0 + arg.abs()));
        let (ux, uy) = if dist > 0.0 {
            (dx / dist, dy / dist)
        } else {
            (0.0, 0.0)
        };
        let gx = (ux * sign + dist * slope * 100.0 * ca) / dt;
        let gy = (uy * sign + dist * slope * 100.0 * sa) / dt;
        let g_th = dist * slope * 100.0 * (dy * ca - dx * sa) / dt;
        let ddt = self.dt_slope(x, k);
        let mut gv = Row::default();
        gv.pose[0] = [-gx, -gy, g_th];
        gv.pose[1] = [gx, gy, 0.0];
        gv.dt[0] = -v / dt * ddt;
        let mut gw = Row::default();
        gw.pose[0][2] = -1.0 / dt;
        gw.pose[1][2] = 1.0 / dt;
        gw.dt[0] = -w / dt * ddt;
        Seg { v, w, gv, gw }
    }

    /// Weighted residuals (sqrt(weight) * error) of one edge; `at` is
    /// [`Problem::at`] of `x`.
    fn residuals(&self, e: &Edge, x: &[f64], at: &At, r: &mut [f64; 2]) -> usize {
        self.evaluate::<false>(e, x, at, r, &mut [[0.0; 2]; 12])
    }

    /// Where an edge's rows ([`Row`]) sit among the variables: its first
    /// pose and how many pose slots it has, its first interval and how many
    /// dt slots ([`Problem::edge_vars`] lists them).
    fn layout(e: &Edge) -> (usize, usize, usize, usize) {
        match *e {
            Edge::Velocity(k) => (k, 2, k, 1),
            Edge::Kinematics(k) | Edge::PreferRotDir { seg: k, .. } => (k, 2, 0, 0),
            Edge::Acceleration(k) => (k, 3, k, 2),
            Edge::AccelerationStart => (0, 2, 0, 1),
            Edge::TimeOptimal(k) => (0, 0, k, 1),
            Edge::Obstacle { pose, .. } | Edge::ViaPoint { pose, .. } => (pose, 1, 0, 0),
        }
    }

    /// One edge's residuals into `r` and, with `JAC`, their Jacobian into
    /// `jac` (`jac[c][row]`, c over [`Problem::edge_vars`]' variables):
    /// each edge's derivatives in closed form, the penalties' as their
    /// slopes (-1, 0 or 1: teb's penalties are piecewise linear). Without
    /// `JAC` (the cost of a trial step) the derivatives are not computed:
    /// the compiler drops them from that instance.
    fn evaluate<const JAC: bool>(
        &self,
        e: &Edge,
        x: &[f64],
        at: &At,
        r: &mut [f64; 2],
        jac: &mut [[f64; 2]; 12],
    ) -> usize {
        let p = self.p;
        let trig = &at.trig;
        let mut rows = [Row::default(); 2];
        let nr = match *e {
            Edge::Velocity(k) => {
                let Seg { v, w, gv, gw } = at.segs[k];
                let (cv, cw) = (p.weight_max_vel_x.sqrt(), p.weight_max_vel_theta.sqrt());
                let (lv, hv) = (-p.max_vel_x_backwards, p.max_vel_x);
                let (lw, hw) = (-p.max_vel_theta, p.max_vel_theta);
                let eps = p.penalty_epsilon;
                r[0] = cv * penalty_interval(v, lv, hv, eps);
                r[1] = cw * penalty_interval(w, lw, hw, eps);
                rows[0] = gv.scaled(cv * interval_slope(v, lv, hv, eps));
                rows[1] = gw.scaled(cw * interval_slope(w, lw, hw, eps));
                2
            }
            Edge::Acceleration(k) => {
                let Seg {
                    v: v1,
                    w: w1,
                    gv: gv1,
                    gw: gw1,
                } = at.segs[k];
                let Seg {
                    v: v2,
                    w: w2,
                    gv: gv2,
                    gw: gw2,
                } = at.segs[k + 1];
                let t = self.dt(x, k) + self.dt(x, k + 1);
                let gt = Row {
                    dt: [self.dt_slope(x, k), self.dt_slope(x, k + 1)],
                    ..Row::default()
                };
                let acc = 2.0 * (v2 - v1) / t;
                let alpha = 2.0 * (w2 - w1) / t;
                // d(2 (u2 - u1) / t) = 2 (du2 - du1) / t - (value / t) dt.
                let rate = |value: f64, g1: &Row, g2: &Row| {
                    let mut g = g2.shifted().scaled(2.0 / t);
                    g.axpy(-2.0 / t, g1);
                    g.axpy(-value / t, &gt);
                    g
                };
                let (ca, cw) = (p.weight_acc_lim_x.sqrt(), p.weight_acc_lim_theta.sqrt());
                let eps = p.penalty_epsilon;
                r[0] = ca * penalty_interval(acc, -p.acc_lim_x, p.acc_lim_x, eps);
                r[1] = cw * penalty_interval(alpha, -p.acc_lim_theta, p.acc_lim_theta, eps);
                rows[0] = rate(acc, &gv1, &gv2)
                    .scaled(ca * interval_slope(acc, -p.acc_lim_x, p.acc_lim_x, eps));
                rows[1] = rate(alpha, &gw1, &gw2)
                    .scaled(cw * interval_slope(alpha, -p.acc_lim_theta, p.acc_lim_theta, eps));
                2
            }
            Edge::AccelerationStart => {
                let Seg {
                    v: v1,
                    w: w1,
                    gv: gv1,
                    gw: gw1,
                } = at.segs[0];
                let t = self.dt(x, 0);
                let acc = (v1 - self.v0.v) / t;
                let alpha = (w1 - self.v0.w) / t;
                let ddt = self.dt_slope(x, 0);
                // d((u - u0) / t) = du / t - (value / t) dt.
                let rate = |value: f64, g: &Row| {
                    let mut out = g.scaled(1.0 / t);
                    out.dt[0] -= value / t * ddt;
                    out
                };
                let (ca, cw) = (p.weight_acc_lim_x.sqrt(), p.weight_acc_lim_theta.sqrt());
                let eps = p.penalty_epsilon;
                r[0] = ca * penalty_interval(acc, -p.acc_lim_x, p.acc_lim_x, eps);
                r[1] = cw * penalty_interval(alpha, -p.acc_lim_theta, p.acc_lim_theta, eps);
                rows[0] = rate(acc, &gv1)
                    .scaled(ca * interval_slope(acc, -p.acc_lim_x, p.acc_lim_x, eps));
                rows[1] = rate(alpha, &gw1)
                    .scaled(cw * interval_slope(alpha, -p.acc_lim_theta, p.acc_lim_theta, eps));
                2
            }
            Edge::TimeOptimal(k) => {
                let c = p.weight_optimaltime.sqrt();
                r[0] = c * self.dt(x, k);
                rows[0].dt[0] = c * self.dt_slope(x, k);
                1
            }
            Edge::Kinematics(k) => {
                let a = self.pose(x, k);
                let b = self.pose(x, k + 1);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let ((ca, sa), (cb, sb)) = (trig[k], trig[k + 1]);
                let (cn, cf) = (
                    p.weight_kinematics_nh.sqrt(),
                    p.weight_kinematics_forward_drive.sqrt(),
                );
                // Equal angles to the chord at both ends (a circular arc), signed so LM
                // sees a smooth residual; teb takes its absolute value, same chi^2.
                r[0] = cn * ((ca + cb) * dy - (sa + sb) * dx);
                rows[0].pose[0] = [cn * (sa + sb), -cn * (ca + cb), cn * (-sa * dy - ca * dx)];
                rows[0].pose[1] = [-cn * (sa + sb), cn * (ca + cb), cn * (-sb * dy - cb * dx)];
                let ahead = dx * ca + dy * sa;
                r[1] = cf * penalty_below(ahead, 0.0, 0.0);
                let s = cf * below_slope(ahead, 0.0, 0.0);
                rows[1].pose[0] = [-s * ca, -s * sa, s * (dy * ca - dx * sa)];
                rows[1].pose[1] = [s * ca, s * sa, 0.0];
                2
            }
            Edge::Obstacle { pose, point } => {
                let q = self.pose(x, pose);
                let diff = v2(q[0], q[1]) - point;
                let n = diff.length();
                let d = n - self.footprint;
                let u = if n > 0.0 { diff / n } else { v2(0.0, 0.0) };
                let (co, ci) = (self.weight_obstacle.sqrt(), p.weight_inflation.sqrt());
                r[0] = co * penalty_below(d, p.min_obstacle_dist, p.penalty_epsilon);
                r[1] = ci * penalty_below(d, p.inflation_dist, 0.0);
                let s0 = co * below_slope(d, p.min_obstacle_dist, p.penalty_epsilon);
                let s1 = ci * below_slope(d, p.inflation_dist, 0.0);
                rows[0].pose[0] = [s0 * u.x, s0 * u.y, 0.0];
                rows[1].pose[0] = [s1 * u.x, s1 * u.y, 0.0];
                2
            }
            Edge::ViaPoint { pose, point } => {
                let q = self.pose(x, pose);
                let diff = v2(q[0], q[1]) - point;
                let n = diff.length();
                let c = p.weight_viapoint.sqrt();
                r[0] = c * n;
                let u = if n > 0.0 { diff / n } else { v2(0.0, 0.0) };
                rows[0].pose[0] = [c * u.x, c * u.y, 0.0];
                1
            }
            Edge::PreferRotDir { seg, sign } => {
                let (a, b) = (self.pose(x, seg), self.pose(x, seg + 1));
                let turn = sign * wrap_angle(b[2] - a[2]);
                let c = p.weight_prefer_rotdir.sqrt();
                r[0] = c * penalty_below(turn, 0.0, 0.0);
                let s = c * below_slope(turn, 0.0, 0.0) * sign;
                rows[0].pose[0][2] = -s;
                rows[0].pose[1][2] = s;
                1
            }
        };
        if JAC {
            let (first_pose, poses, first_dt, dts) = Self::layout(e);
            let mut c = 0;
            for slot in 0..poses {
                if self.pose_vars(first_pose + slot).is_some() {
                    for d in 0..3 {
                        for (row, g) in rows.iter().enumerate().take(nr) {
                            jac[c][row] = g.pose[slot][d];
                        }
                        c += 1;
                    }
                }
            }
            for slot in 0..dts {
                debug_assert!(first_dt + slot < self.m);
                for (row, g) in rows.iter().enumerate().take(nr) {
                    jac[c][row] = g.dt[slot];
                }
                c += 1;
            }
        }
        nr
    }

    /// teb's computeCurrentCost: the sum of every edge's chi^2, obstacle terms
    /// scaled by `selection_obst_cost_scale`, via-points by
    /// `selection_viapoint_cost_scale`.
    fn selection_cost(&self, x: &[f64], at: &mut At) -> f64 {
        self.at::<false>(x, at);
        let mut r = [0.0; 2];
        self.edges
            .iter()
            .map(|e| {
                let n = self.residuals(e, x, at, &mut r);
                let chi2 = r[..n].iter().map(|v| v * v).sum::<f64>();
                chi2 * match e {
                    Edge::Obstacle { .. } => self.p.selection_obst_cost_scale,
                    Edge::ViaPoint { .. } => self.p.selection_viapoint_cost_scale,
                    _ => 1.0,
                }
            })
            .sum()
    }

    fn cost(&self, x: &[f64], at: &mut At) -> f64 {
        self.at::<false>(x, at);
        let mut r = [0.0; 2];
        self.edges
            .iter()
            .map(|e| {
                let n = self.residuals(e, x, at, &mut r);
                r[..n].iter().map(|v| v * v).sum::<f64>()
            })
            .sum()
    }

    /// Gauss–Newton normal equations J^T J and J^T r, with each edge's
    /// Jacobian over its own variables (at most 11) in closed form
    /// ([`Problem::evaluate`]; tested against central differences).
    fn normal_equations(&self, x: &[f64], at: &mut At, h: &mut BandedSpd, g: &mut [f64]) {
        self.at::<true>(x, at);
        h.fill(0.0);
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut vars = Vec::with_capacity(12);
        let mut jac = [[0.0f64; 2]; 12];
        let mut active = Vec::with_capacity(12);
        let mut r0 = [0.0; 2];
        for e in &self.edges {
            self.edge_vars(e, &mut vars);
            if vars.is_empty() {
                continue;
            }
            let nr = self.evaluate::<true>(e, x, at, &mut r0, &mut jac);
            // Only the variables the edge moves: an inactive penalty (a
            // velocity within its limits, an obstacle beyond the inflation
            // distance) has a zero Jacobian and adds nothing.
            active.clear();
            active.extend((0..vars.len()).filter(|&c| jac[c][..nr].iter().any(|&j| j != 0.0)));
            for (i, &a) in active.iter().enumerate() {
                let va = vars[a];
                g[va] += jac[a][..nr]
                    .iter()
                    .zip(&r0[..nr])
                    .map(|(j, r)| j * r)
                    .sum::<f64>();
                for &b in &active[..=i] {
                    let s: f64 = jac[a][..nr]
                        .iter()
                        .zip(&jac[b][..nr])
                        .map(|(x, y)| x * y)
                        .sum();
                    h.add(va, vars[b], s);
                }
            }
        }
    }
}

/// teb's estimateDeltaT: time to cover a step at the velocity limits.
fn estimate_dt(p: &TebParams, a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let ang = wrap_angle(b[2] - a[2]).abs();
    (d / p.max_vel_x).max(ang / p.max_vel_theta).max(0.05)
}

/// What one call plans along: the global plan up to the lookahead distance (its
/// first point the robot), the local goal with its orientation along the path, and
/// the via-points every `global_plan_viapoint_sep`.
struct LocalPlan {
    points: Vec<V2>,
    goal: [f64; 3],
    vias: Vec<V2>,
}

/// The local plan; `shrink` is the number of infeasible plans in a row when
/// teb's reduced-horizon backup mode is on (the plan is then cut to half its
/// points, a quarter after ten infeasible plans, unless it ends at the goal).
fn local_plan(p: &TebParams, input: &PlannerInput, shrink: Option<usize>) -> LocalPlan {
    let path = input.path;
    let mut pts = vec![input.pose.pos()];
    let mut acc = 0.0;
    let mut cut = false;
    for q in path.iter().skip(1) {
        let step = (*q - *pts.last().unwrap()).length();
        if acc + step > p.max_global_plan_lookahead_dist {
            cut = true;
            break;
        }
        acc += step;
        pts.push(*q);
    }
    if pts.len() == 1 {
        pts.push(*path.get(1).or(path.first()).unwrap_or(&input.goal));
    }
    if let Some(infeasible) = shrink
        && cut
    {
        let goal_idx = pts.len() - 1;
        let mut reduction = goal_idx / 2;
        if infeasible > 9 {
            reduction /= 2;
        }
        pts.truncate((goal_idx - reduction + 1).max(2));
    }
    let n = pts.len();
    let dir = pts[n - 1] - pts[n.saturating_sub(3).min(n - 2)];
    let goal = [pts[n - 1].x, pts[n - 1].y, dir.y.atan2(dir.x)];
    let mut vias = Vec::new();
    if p.global_plan_viapoint_sep > 0.0 {
        let mut last = pts[0];
        for q in &pts[1..n - 1] {
            if (*q - last).length() >= p.global_plan_viapoint_sep {
                vias.push(*q);
                last = *q;
            }
        }
    }
    LocalPlan {
        points: pts,
        goal,
        vias,
    }
}

/// teb's initTrajectoryToGoal: poses every max_vel_x * dt_ref along `plan`, the
/// goal last, at least `min_samples` poses.
fn init_band(p: &TebParams, start: [f64; 3], plan: &[V2], goal: [f64; 3]) -> Band {
    let ds = p.max_vel_x * p.dt_ref;
    let mut poses = vec![start];
    let mut carry = 0.0;
    for s in plan.windows(2) {
        let (a, b) = (s[0], s[1]);
        let len = (b - a).length();
        let th = (b - a).y.atan2((b - a).x);
        let mut t = ds - carry;
        while t < len {
            let q = a + (b - a) * (t / len);
            poses.push([q.x, q.y, th]);
            t += ds;
        }
        carry = (len - (t - ds)).max(0.0);
    }
    // Drop a last sample too close to the goal, then append the goal.
    if poses.len() > 1 {
        let l = poses[poses.len() - 1];
        if ((l[0] - goal[0]).powi(2) + (l[1] - goal[1]).powi(2)).sqrt() < ds * 0.5 {
            poses.pop();
        }
    }
    poses.push(goal);
    while poses.len() < p.min_samples {
        let a = poses[poses.len() - 2];
        let b = poses[poses.len() - 1];
        let mid = [
            (a[0] + b[0]) / 2.0,
            (a[1] + b[1]) / 2.0,
            a[2] + wrap_angle(b[2] - a[2]) / 2.0,
        ];
        poses.insert(poses.len() - 1, mid);
    }
    let dts = poses
        .windows(2)
        .map(|w| estimate_dt(p, &w[0], &w[1]))
        .collect();
    Band { poses, dts }
}

/// teb's updateAndPruneTEB: drop poses the robot has passed, pin the start
/// to the robot and the end to the new local goal.
fn update_band(p: &TebParams, band: &mut Band, start: [f64; 3], goal: [f64; 3]) {
    let look = band.poses.len().min(10);
    let mut nearest = 0;
    let mut best = f64::INFINITY;
    for (i, q) in band.poses[..look].iter().enumerate() {
        let d = (q[0] - start[0]).powi(2) + (q[1] - start[1]).powi(2);
        if d < best {
            best = d;
            nearest = i;
        }
    }
    if nearest > 0 && band.poses.len() - nearest >= p.min_samples {
        band.poses.drain(0..nearest);
        band.dts.drain(0..nearest);
    }
    band.poses[0] = start;
    let last = band.poses.len() - 1;
    band.poses[last] = goal;
    let a = band.poses[last - 1];
    let min_dt = estimate_dt(p, &a, &goal);
    if let Some(dt) = band.dts.last_mut() {
        *dt = dt.max(min_dt);
    }
}

/// teb's autoResize: split intervals longer than dt_ref + hysteresis, merge
/// those shorter than dt_ref - hysteresis.
fn auto_resize(p: &TebParams, band: &mut Band) {
    let mut k = 0;
    while k < band.dts.len() {
        let n = band.poses.len();
        if band.dts[k] > p.dt_ref + p.dt_hysteresis && n < p.max_samples {
            let (a, b) = (band.poses[k], band.poses[k + 1]);
            let mid = [
                (a[0] + b[0]) / 2.0,
                (a[1] + b[1]) / 2.0,
                a[2] + wrap_angle(b[2] - a[2]) / 2.0,
            ];
            let half = band.dts[k] / 2.0;
            band.poses.insert(k + 1, mid);
            band.dts[k] = half;
            band.dts.insert(k + 1, half);
            k += 2;
        } else if band.dts[k] < p.dt_ref - p.dt_hysteresis
            && n > p.min_samples
            && k + 1 < band.dts.len()
        {
            // Remove pose k+1, merging its two intervals.
            let merged = band.dts[k] + band.dts[k + 1];
            band.poses.remove(k + 1);
            band.dts.remove(k + 1);
            band.dts[k] = merged;
            k += 1;
        } else {
            k += 1;
        }
    }
}

/// teb's buildGraph: the edges of one outer iteration.
fn build_edges(
    p: &TebParams,
    band: &Band,
    input: &PlannerInput,
    vias: &[V2],
    preferred: Option<RotDir>,
) -> Vec<Edge> {
    let m = band.dts.len();
    let mut edges = Vec::with_capacity(8 * m);
    for k in 0..m {
        edges.push(Edge::Velocity(k));
        edges.push(Edge::TimeOptimal(k));
        edges.push(Edge::Kinematics(k));
        if k + 1 < m {
            edges.push(Edge::Acceleration(k));
        }
    }
    edges.push(Edge::AccelerationStart);
    let fp = p.footprint(input.robot.radius);
    let cutoff = fp + p.min_obstacle_dist * p.obstacle_association_cutoff_factor;
    let inclusion = if p.obstacle_association_force_inclusion_factor > 0.0 {
        fp + p.min_obstacle_dist * p.obstacle_association_force_inclusion_factor
    } else {
        0.0
    };
    for i in 1..m {
        let q = band.poses[i];
        let pos = v2(q[0], q[1]);
        // Every obstacle within the forced-inclusion radius...
        if inclusion > 0.0 {
            input.costmap.for_each_point_within(pos, inclusion, |pt| {
                edges.push(Edge::Obstacle { pose: i, point: pt });
            });
        }
        // ...and beyond it the closest obstacle on the pose's left and on its right,
        // so a band in a corridor is held between both walls (or a person and a
        // wall) instead of being pushed from one side only.
        let (left, right) =
            input
                .costmap
                .nearest_left_right(pos, v2(q[2].cos(), q[2].sin()), inclusion, cutoff);
        for pt in [left, right].into_iter().flatten() {
            edges.push(Edge::Obstacle { pose: i, point: pt });
        }
        // The static map covers what the scan cannot see (behind people).
        if let Some((_, pt)) = input.scene.nearest(pos, cutoff) {
            let seen = [left, right]
                .into_iter()
                .flatten()
                .any(|s| (s - pt).length() < 0.15);
            if !seen {
                edges.push(Edge::Obstacle { pose: i, point: pt });
            }
        }
    }
    for via in vias {
        let mut best = (f64::INFINITY, 0);
        for i in 1..m {
            let q = band.poses[i];
            let d = (v2(q[0], q[1]) - *via).length_squared();
            if d < best.0 {
                best = (d, i);
            }
        }
        if best.1 > 0 {
            edges.push(Edge::ViaPoint {
                pose: best.1,
                point: *via,
            });
        }
    }
    if let Some(dir) = preferred
        && p.weight_prefer_rotdir > 0.0
    {
        let sign = match dir {
            RotDir::Left => 1.0,
            RotDir::Right => -1.0,
        };
        for seg in 0..m.min(3) {
            edges.push(Edge::PreferRotDir { seg, sign });
        }
    }
    edges
}

/// Levenberg–Marquardt on the band with the edges of one outer iteration; returns,
/// when asked, the selection cost (teb's computeCurrentCost).
fn optimize_once(
    p: &TebParams,
    band: &mut Band,
    input: &PlannerInput,
    vias: &[V2],
    preferred: Option<RotDir>,
    weight_multiplier: f64,
    selection: bool,
) -> Option<f64> {
    let m = band.dts.len();
    if m < 2 {
        return selection.then_some(0.0);
    }
    let edges = build_edges(p, band, input, vias, preferred);
    let prob = Problem {
        p,
        start: band.poses[0],
        goal: band.poses[m],
        m,
        v0: input.vel,
        footprint: p.footprint(input.robot.radius),
        weight_obstacle: p.weight_obstacle * weight_multiplier,
        edges,
    };
    let n = prob.n_vars();
    let mut x = vec![0.0; n];
    for k in 0..m {
        x[prob.dt_var(k)] = band.dts[k];
        if let Some(o) = prob.pose_vars(k + 1) {
            x[o..o + 3].copy_from_slice(&band.poses[k + 1]);
        }
    }
    let bandwidth = prob.bandwidth();
    let mut h = BandedSpd::zeros(n, bandwidth);
    // The damped matrix of each trial, its step and the candidate: buffers
    // reused across the iterations.
    let mut a = BandedSpd::zeros(n, bandwidth);
    let mut delta = vec![0.0; n];
    let mut cand = vec![0.0; n];
    let mut g = vec![0.0; n];
    let mut at = At::with_capacity(m);
    let mut cost = prob.cost(&x, &mut at);
    let mut lambda = 1e-3;
    for _ in 0..p.no_inner_iterations {
        prob.normal_equations(&x, &mut at, &mut h, &mut g);
        let mut improved = false;
        for _ in 0..p.lm_max_trials {
            h.copy_into(&mut a);
            for i in 0..n {
                let d = a.get(i, i);
                a.add(i, i, lambda * (d + 1e-6));
            }
            if !a.factor() {
                lambda *= 10.0;
                continue;
            }
            for (d, v) in delta.iter_mut().zip(&g) {
                *d = -v;
            }
            solve_factored(&a, &mut delta);
            for i in 0..n {
                cand[i] = x[i] + delta[i];
            }
            for k in 0..m {
                let v = prob.dt_var(k);
                cand[v] = cand[v].max(0.01);
                if let Some(o) = prob.pose_vars(k + 1) {
                    cand[o + 2] = wrap_angle(cand[o + 2]);
                }
            }
            let c = prob.cost(&cand, &mut at);
            if c.is_finite() && c < cost {
                std::mem::swap(&mut x, &mut cand);
                cost = c;
                lambda = (lambda / 3.0).max(1e-9);
                improved = true;
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    for k in 0..m {
        band.dts[k] = x[prob.dt_var(k)];
        if let Some(o) = prob.pose_vars(k + 1) {
            band.poses[k + 1].copy_from_slice(&x[o..o + 3]);
        }
    }
    selection.then(|| prob.selection_cost(&x, &mut at))
}

/// teb's optimizeTEB: the outer iterations, each resizing the band, rebuilding
/// its edges and multiplying the obstacle weight by `weight_adapt_factor`.
/// Returns the selection cost at the last outer iteration.
fn optimize(
    p: &TebParams,
    band: &mut Band,
    input: &PlannerInput,
    vias: &[V2],
    preferred: Option<RotDir>,
) -> f64 {
    let mut multiplier = 1.0;
    let mut selection = 0.0;
    for i in 0..p.no_outer_iterations {
        auto_resize(p, band);
        let last = i + 1 == p.no_outer_iterations;
        if let Some(s) = optimize_once(p, band, input, vias, preferred, multiplier, last) {
            selection = s;
        }
        multiplier *= p.weight_adapt_factor;
    }
    selection
}

/// teb's isTrajectoryFeasible: the footprint is free at the first poses. From
/// pose 0 through `feasibility_check_no_poses`, with poses interpolated where two
/// are more than the inscribed radius or pi apart (ROS); or poses 1..N-1 alone
/// (tether-v1).
fn feasible(p: &TebParams, band: &Band, input: &PlannerInput) -> bool {
    let r = input.robot.radius;
    let free = |x: f64, y: f64| {
        input
            .costmap
            .obstacle_distance(input.static_map, v2(x, y), r + 0.01)
            > r
    };
    if !p.feasibility_check_from_start {
        return band
            .poses
            .iter()
            .take(p.feasibility_check_no_poses)
            .skip(1)
            .all(|q| free(q[0], q[1]));
    }
    let last = p.feasibility_check_no_poses.min(band.poses.len() - 1);
    for i in 0..=last {
        let q = band.poses[i];
        if !free(q[0], q[1]) {
            return false;
        }
        if i < last {
            let b = band.poses[i + 1];
            let rot = wrap_angle(wrap_angle(b[2]) - wrap_angle(q[2]));
            let (dx, dy) = (b[0] - q[0], b[1] - q[1]);
            let dist = (dx * dx + dy * dy).sqrt();
            if rot.abs() > std::f64::consts::PI || dist > r {
                let extra =
                    ((rot.abs() / std::f64::consts::PI).ceil()).max((dist / r).ceil()) as usize - 1;
                for s in 1..=extra {
                    let t = s as f64 / (extra as f64 + 1.0);
                    if !free(q[0] + dx * t, q[1] + dy * t) {
                        return false;
                    }
                }
            }
        }
    }
    true
}

/// teb's getVelocityCommand over the first `control_look_ahead_poses`, saturated.
fn command(p: &TebParams, band: &Band) -> Twist {
    let k = p.control_look_ahead_poses.clamp(1, band.dts.len());
    let (a, b) = (band.poses[0], band.poses[k]);
    let dt = band.dts[..k].iter().sum::<f64>().max(1e-3);
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let dist = (dx * dx + dy * dy).sqrt();
    let sign = if dx * a[2].cos() + dy * a[2].sin() >= 0.0 {
        1.0
    } else {
        -1.0
    };
    let v = (sign * dist / dt).clamp(-p.max_vel_x_backwards, p.max_vel_x);
    let w = (wrap_angle(b[2] - a[2]) / dt).clamp(-p.max_vel_theta, p.max_vel_theta);
    Twist::new(v, w)
}

/// Direction of the band's start over `len` m (teb's computeStartOrientation).
fn start_orientation(band: &Band, len: f64) -> Option<f64> {
    let s = band.poses.first()?;
    band.poses.iter().find_map(|q| {
        let (dx, dy) = (s[0] - q[0], s[1] - q[1]);
        ((dx * dx + dy * dy).sqrt() > len).then(|| dy.atan2(dx))
    })
}

/// Whether no band of `candidates` is in the class of `signature`.
fn class_is_new(candidates: &[Candidate], signature: &Signature) -> bool {
    !candidates.iter().any(|c| c.signature.same_class(signature))
}

/// The seed of the roadmap's samples at every reset.
const ROADMAP_SEED: u64 = 0x7eb;

impl Teb {
    pub fn new(params: TebParams) -> Self {
        Teb {
            params,
            candidates: Vec::new(),
            best: None,
            initial_plan: None,
            next_id: 0,
            rng: ChaCha8Rng::seed_from_u64(ROADMAP_SEED),
            recovery: Recovery::default(),
            last_classes: 0,
        }
    }

    /// Every band of the last call with its selection cost, and whether it was
    /// the one commanded from.
    pub fn classes(&self) -> Vec<(&Band, f64, bool)> {
        self.candidates
            .iter()
            .map(|c| (&c.band, c.cost.unwrap_or(f64::NAN), Some(c.id) == self.best))
            .collect()
    }

    /// The band last commanded from, if any.
    pub fn band(&self) -> Option<&Band> {
        let id = self.best?;
        self.candidates.iter().find(|c| c.id == id).map(|c| &c.band)
    }

    fn add(&mut self, band: Band, signature: Signature) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        self.candidates.push(Candidate {
            id,
            band,
            cost: None,
            signature,
        });
        id
    }

    /// teb's clearPlanner: every band forgotten (the next call starts afresh).
    fn clear_planner(&mut self) {
        self.candidates.clear();
        self.best = None;
        self.initial_plan = None;
    }

    /// teb's configureBackupModes: the reduced horizon while plans were recently
    /// infeasible, and the oscillation detector fed with the last command.
    /// `control_period`: this call's period; `robot_w`: the robot's turn rate now.
    fn backup_modes(&mut self, control_period: f64, robot_w: f64) -> Option<usize> {
        let p = &self.params;
        let rec = &mut self.recovery;
        let now = rec.clock;
        let shrink = (p.shrink_horizon_backup
            && (rec.no_infeasible_plans > 0
                || now - rec.time_last_infeasible_plan < p.shrink_horizon_min_duration))
            .then_some(rec.no_infeasible_plans);
        if p.oscillation_recovery {
            let capacity = (p.oscillation_filter_duration / control_period).round() as usize;
            let c = rec.last_cmd;
            let v = if c.v > 0.0 && p.max_vel_x > 0.0 {
                c.v / p.max_vel_x
            } else if c.v < 0.0 && p.max_vel_x_backwards > 0.0 {
                c.v / p.max_vel_x_backwards
            } else {
                c.v
            };
            let w = if p.max_vel_theta > 0.0 {
                c.w / p.max_vel_theta
            } else {
                c.w
            };
            if capacity > 0 {
                rec.commands.push_back((v, w));
                while rec.commands.len() > capacity {
                    rec.commands.pop_front();
                }
            }
            let oscillating = capacity > 0 && rec.commands.len() >= capacity / 2 && {
                let n = rec.commands.len() as f64;
                let v_mean = rec.commands.iter().map(|c| c.0).sum::<f64>() / n;
                let w_mean = rec.commands.iter().map(|c| c.1).sum::<f64>() / n;
                let sign = |x: f64| (x > 0.0) as i8 - (x < 0.0) as i8;
                let crossings = rec
                    .commands
                    .iter()
                    .zip(rec.commands.iter().skip(1))
                    .filter(|(a, b)| sign(a.1) != sign(b.1))
                    .count();
                v_mean.abs() < p.oscillation_v_eps
                    && w_mean.abs() < p.oscillation_omega_eps
                    && crossings > 1
            };
            let recently = now - rec.time_last_oscillation < p.oscillation_recovery_min_duration;
            if oscillating {
                if !recently {
                    rec.preferred = Some(if robot_w > 0.0 {
                        RotDir::Left
                    } else {
                        RotDir::Right
                    });
                }
                rec.time_last_oscillation = now;
            } else if !recently {
                rec.preferred = None;
            }
        }
        shrink
    }

    /// Warm start or restart every band for this call's start and local goal
    /// (teb's updateAllTEBs / TebOptimalPlanner::plan).
    fn update_bands(&mut self, input: &PlannerInput, start: [f64; 3], goal: [f64; 3]) {
        let p = &self.params;
        let restart = self.candidates.first().is_none_or(|c| {
            let end = c.band.poses[c.band.poses.len() - 1];
            let q = c.band.poses[0];
            c.band.poses.len() < 2
                || (v2(end[0], end[1]) - v2(goal[0], goal[1])).length()
                    > p.force_reinit_new_goal_dist
                || wrap_angle(goal[2] - end[2]).abs() >= p.force_reinit_new_goal_angular
                || (v2(q[0], q[1]) - input.pose.pos()).length() > 1.0
        });
        if restart {
            self.clear_planner();
        } else {
            for c in &mut self.candidates {
                update_band(p, &mut c.band, start, goal);
            }
        }
    }

    /// teb's renewAndAnalyzeOldTebs: the classes of last call's bands against
    /// today's obstacles, the best first; a band whose class is taken is dropped;
    /// then (delete_detours_backwards) bands that start off in another direction
    /// than the best or take more than `max_ratio_detours_duration_best_duration`
    /// times as long.
    fn renew_classes(&mut self, obstacles: &[V2]) {
        let p = &self.params;
        if let Some(i) = self
            .best
            .and_then(|id| self.candidates.iter().position(|c| c.id == id))
        {
            self.candidates.swap(0, i);
        } else {
            self.best = None;
        }
        let mut kept: Vec<Candidate> = Vec::with_capacity(self.candidates.len());
        let mut best_class_count = 0;
        for mut c in std::mem::take(&mut self.candidates) {
            c.signature = Signature::of(&c.band.positions(), obstacles);
            let is_best = Some(c.id) == self.best;
            let taken = kept.iter().any(|k| k.signature.same_class(&c.signature));
            let in_best_class = kept
                .first()
                .is_some_and(|b| Some(b.id) == self.best && b.signature.same_class(&c.signature));
            if is_best || !taken {
                if is_best {
                    best_class_count = 1;
                }
                kept.push(c);
            } else if in_best_class && best_class_count < p.max_number_plans_in_current_class {
                best_class_count += 1;
                kept.push(c);
            }
        }
        self.candidates = kept;
        if !p.delete_detours_backwards || self.candidates.len() < 2 {
            return;
        }
        let Some(best) = self
            .best
            .and_then(|id| self.candidates.iter().find(|c| c.id == id))
        else {
            return;
        };
        if best.band.poses.len() < 2 {
            return;
        }
        let best_id = best.id;
        let best_duration = best.band.duration().max(1.0);
        let Some(heading) = start_orientation(&best.band, p.length_start_orientation_vector) else {
            return;
        };
        self.candidates.retain(|c| {
            if c.id == best_id {
                return true;
            }
            if c.band.poses.len() < 2 {
                return false;
            }
            let Some(o) = start_orientation(&c.band, p.length_start_orientation_vector) else {
                return true;
            };
            if wrap_angle(o - heading).abs() > p.detours_orientation_tolerance {
                return false;
            }
            c.cost.is_none()
                || c.band.duration() / best_duration <= p.max_ratio_detours_duration_best_duration
        });
    }

    /// Whether a band of `signature` may join (teb's addEquivalenceClassIfNew).
    fn class_is_new(&self, signature: &Signature) -> bool {
        class_is_new(&self.candidates, signature)
    }

    /// The scan's obstacle points the roadmap and the signatures see: one per
    /// cell, none far behind the robot.
    fn homotopy_obstacles(&self, input: &PlannerInput) -> Vec<V2> {
        let p = &self.params;
        let (pos, heading) = (
            input.pose.pos(),
            v2(input.pose.theta.cos(), input.pose.theta.sin()),
        );
        input
            .costmap
            .thinned(p.homotopy_obstacle_cell)
            .into_iter()
            .filter(|&o| {
                let d = o - pos;
                !(d.dot(heading) < 0.0 && d.length() > p.costmap_obstacles_behind_robot_dist)
            })
            .collect()
    }

    /// teb's selectBestTeb: the cheapest band, last call's best at its cost times
    /// `selection_cost_hysteresis`, the initial plan's at its cost times
    /// `selection_prefer_initial_plan`. Returns (best, last best still present).
    fn select_best(&mut self, initial: Option<u64>) -> (Option<u64>, Option<u64>) {
        let p = &self.params;
        let last_best = self
            .best
            .filter(|id| self.candidates.iter().any(|c| c.id == *id));
        let mut best = None;
        let mut min_cost = f64::INFINITY;
        for c in &self.candidates {
            let cost = c.cost.unwrap_or(f64::INFINITY)
                * if Some(c.id) == last_best {
                    p.selection_cost_hysteresis
                } else if Some(c.id) == initial {
                    p.selection_prefer_initial_plan
                } else {
                    1.0
                };
            if cost < min_cost || best.is_none() {
                best = Some(c.id);
                min_cost = cost;
            }
        }
        self.best = best;
        (best, last_best)
    }

    /// One call of the homotopy-class planner: renew, inject the initial plan,
    /// explore the roadmap, optimise every band, select, check feasibility.
    /// Returns the feasible best band's id.
    fn plan_classes(&mut self, input: &PlannerInput, plan: &LocalPlan) -> Option<u64> {
        let start = [input.pose.x, input.pose.y, input.pose.theta];
        let obstacles = self.homotopy_obstacles(input);
        self.renew_classes(&obstacles);
        let max = self.params.max_number_classes;
        let initial_band = init_band(&self.params, start, &plan.points, plan.goal);
        let initial_signature = Signature::of(&initial_band.positions(), &obstacles);
        if self
            .initial_plan
            .is_some_and(|id| !self.candidates.iter().any(|c| c.id == id))
        {
            self.initial_plan = None;
        }
        if self.candidates.len() < max && self.class_is_new(&initial_signature) {
            self.initial_plan = Some(self.add(initial_band, initial_signature.clone()));
        }
        if self.candidates.len() < max {
            let roadmap = self
                .params
                .roadmap(self.params.footprint(input.robot.radius));
            let goal = v2(plan.goal[0], plan.goal[1]);
            let mut found: Vec<(Vec<V2>, Signature)> = Vec::new();
            let room = max - self.candidates.len();
            homotopy::explore(
                input.pose.pos(),
                goal,
                &obstacles,
                &roadmap,
                &mut self.rng,
                |path| {
                    let s = Signature::of(path, &obstacles);
                    if class_is_new(&self.candidates, &s)
                        && !found.iter().any(|(_, f)| f.same_class(&s))
                    {
                        found.push((path.to_vec(), s));
                    }
                    found.len() < room
                },
            );
            for (path, s) in found {
                let band = init_band(&self.params, start, &path, plan.goal);
                self.add(band, s);
            }
        }
        // The initial plan's band: the one injected, or the one in its class.
        let initial = self.initial_plan.or_else(|| {
            self.candidates
                .iter()
                .find(|c| c.signature.same_class(&initial_signature))
                .map(|c| c.id)
        });
        let preferred = self.recovery.preferred;
        let params = &self.params;
        let optimise = |c: &mut Candidate| {
            c.cost = Some(optimize(params, &mut c.band, input, &plan.vias, preferred));
        };
        // Each band's optimisation is independent of the others: the result is
        // the same on one thread or several.
        if params.enable_multithreading && self.candidates.len() > 1 {
            use rayon::prelude::*;
            self.candidates.par_iter_mut().for_each(optimise);
        } else {
            self.candidates.iter_mut().for_each(optimise);
        }
        self.last_classes = self.candidates.len();
        let (mut best, last_best) = self.select_best(initial);
        loop {
            let id = best?;
            let c = self.candidates.iter().find(|c| c.id == id)?;
            if feasible(&self.params, &c.band, input) {
                return Some(id);
            }
            self.candidates.retain(|c| c.id != id);
            self.best = None;
            if Some(id) == last_best {
                return None;
            }
            best = self.select_best(initial).0;
        }
    }

    /// One band, as TebOptimalPlanner plans: returns its id when feasible.
    fn plan_single(&mut self, input: &PlannerInput, plan: &LocalPlan) -> Option<u64> {
        let start = [input.pose.x, input.pose.y, input.pose.theta];
        if self.candidates.is_empty() {
            let band = init_band(&self.params, start, &plan.points, plan.goal);
            let id = self.add(band, Signature(Vec::new()));
            self.best = Some(id);
        }
        let preferred = self.recovery.preferred;
        let c = &mut self.candidates[0];
        c.cost = Some(optimize(
            &self.params,
            &mut c.band,
            input,
            &plan.vias,
            preferred,
        ));
        self.last_classes = 1;
        (c.band.poses.len() >= 2 && feasible(&self.params, &c.band, input)).then_some(c.id)
    }

    /// TebLocalPlannerROS's answer to a failed call: zero, everything cleared.
    fn fail(&mut self) -> PlanOutput {
        self.clear_planner();
        self.recovery.no_infeasible_plans += 1;
        self.recovery.time_last_infeasible_plan = self.recovery.clock;
        self.recovery.last_cmd = Twist::ZERO;
        PlanOutput {
            cmd: Twist::ZERO,
            ok: false,
        }
    }
}

impl LocalPlanner for Teb {
    fn name(&self) -> &'static str {
        "teb"
    }

    fn plan(&mut self, input: &PlannerInput) -> PlanOutput {
        self.recovery.clock += input.control_period;
        let shrink = self.backup_modes(input.control_period, input.vel.w);
        let plan = local_plan(&self.params, input, shrink);
        let start = [input.pose.x, input.pose.y, input.pose.theta];
        self.update_bands(input, start, plan.goal);
        let best = if self.params.enable_homotopy_class_planning {
            self.plan_classes(input, &plan)
        } else {
            self.plan_single(input, &plan)
        };
        let Some(band) = best
            .and_then(|id| self.candidates.iter().find(|c| c.id == id))
            .map(|c| &c.band)
        else {
            return self.fail();
        };
        if band.poses.len() < 2 {
            return self.fail();
        }
        let cmd = command(&self.params, band);
        if !cmd.is_finite() {
            return self.fail();
        }
        self.recovery.no_infeasible_plans = 0;
        self.recovery.last_cmd = cmd;
        PlanOutput { cmd, ok: true }
    }

    fn reset(&mut self) {
        self.clear_planner();
        self.next_id = 0;
        self.rng = ChaCha8Rng::seed_from_u64(ROADMAP_SEED);
        self.recovery = Recovery::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    impl Problem<'_> {
        /// One edge's Jacobian by central differences with steps of
        /// `step_scale` (1 + |x|) (`jac[c][row]`, c over
        /// [`Problem::edge_vars`]): the reference the closed forms are
        /// tested against (TEB used them before, with 1e-6).
        fn jacobian_by_differences(
            &self,
            e: &Edge,
            x: &mut [f64],
            jac: &mut [[f64; 2]; 12],
            step_scale: f64,
        ) -> usize {
            let mut vars = Vec::with_capacity(12);
            self.edge_vars(e, &mut vars);
            let (mut r0, mut rp, mut rm) = ([0.0; 2], [0.0; 2], [0.0; 2]);
            let mut at = At::default();
            self.at::<false>(x, &mut at);
            let nr = self.residuals(e, x, &at, &mut r0);
            for (c, &v) in vars.iter().enumerate() {
                let step = step_scale * (1.0 + x[v].abs());
                let orig = x[v];
                x[v] = orig + step;
                self.at::<false>(x, &mut at);
                self.residuals(e, x, &at, &mut rp);
                x[v] = orig - step;
                self.at::<false>(x, &mut at);
                self.residuals(e, x, &at, &mut rm);
                x[v] = orig;
                for k in 0..nr {
                    jac[c][k] = (rp[k] - rm[k]) / (2.0 * step);
                }
            }
            nr
        }
    }

    /// Every edge's closed-form Jacobian is its central differences', on
    /// random bands (poses, headings and intervals) with obstacles and
    /// via-points near them, where the penalties are active and where
    /// they are not; the goal pose fixed as in a plan.
    #[test]
    fn every_edges_jacobian_is_its_central_differences() {
        let params = TebParams::default();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut compared = [0usize; 8];
        let mut nonzero = [0usize; 8];
        for _ in 0..300 {
            let m = rng.random_range(3..9);
            let mut poses: Vec<[f64; 3]> = (0..=m)
                .map(|i| {
                    [
                        0.3 * i as f64 + rng.random_range(-0.1..0.1),
                        rng.random_range(-0.2..0.2),
                        rng.random_range(-3.0..3.0),
                    ]
                })
                .collect();
            // Some bands nearly straight, where the forward-drive and turn
            // penalties sit on either side of their kinks; some with poses
            // on their kinks exactly, as TEB's bands have them: a turn in
            // place (two poses at one position) and equal headings.
            if rng.random_bool(0.5) {
                for q in poses.iter_mut() {
                    q[2] = rng.random_range(-0.3..0.3);
                }
            }
            let on_kinks = rng.random_bool(0.4);
            if on_kinks {
                let i = rng.random_range(1..m);
                poses[i + 1][0] = poses[i][0];
                poses[i + 1][1] = poses[i][1];
                let j = rng.random_range(0..m);
                poses[j + 1][2] = poses[j][2];
            }
            // Where two poses coincide, the speed's sign (the fast sigmoid of
            // 100 times the forward component) bends sharply and central
            // differences err by ~100 h / dt: there the closed form must lie
            // within their own error, estimated from a step ten times
            // smaller.
            let mut edges = vec![Edge::AccelerationStart];
            for k in 0..m {
                edges.extend([Edge::Velocity(k), Edge::TimeOptimal(k), Edge::Kinematics(k)]);
                edges.push(Edge::PreferRotDir {
                    seg: k,
                    sign: if rng.random_bool(0.5) { 1.0 } else { -1.0 },
                });
                if k + 1 < m {
                    edges.push(Edge::Acceleration(k));
                }
            }
            for (i, q) in poses.iter().enumerate().take(m).skip(1) {
                let near = |rng: &mut ChaCha8Rng| {
                    let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    let d: f64 = rng.random_range(0.1..0.9);
                    v2(q[0] + d * a.cos(), q[1] + d * a.sin())
                };
                edges.push(Edge::Obstacle {
                    pose: i,
                    point: near(&mut rng),
                });
                edges.push(Edge::ViaPoint {
                    pose: i,
                    point: near(&mut rng),
                });
            }
            let prob = Problem {
                p: &params,
                start: poses[0],
                goal: poses[m],
                m,
                v0: Twist::new(rng.random_range(-0.1..0.4), rng.random_range(-0.5..0.5)),
                footprint: params.footprint(0.225),
                weight_obstacle: params.weight_obstacle,
                edges,
            };
            let mut x = vec![0.0; prob.n_vars()];
            for k in 0..m {
                x[prob.dt_var(k)] = rng.random_range(0.05..0.6);
                if let Some(o) = prob.pose_vars(k + 1) {
                    x[o..o + 3].copy_from_slice(&poses[k + 1]);
                }
            }
            let mut at = At::default();
            prob.at::<true>(&x, &mut at);
            let mut vars = Vec::new();
            for e in &prob.edges {
                let kind = match e {
                    Edge::Velocity(_) => 0,
                    Edge::Acceleration(_) => 1,
                    Edge::AccelerationStart => 2,
                    Edge::TimeOptimal(_) => 3,
                    Edge::Kinematics(_) => 4,
                    Edge::Obstacle { .. } => 5,
                    Edge::ViaPoint { .. } => 6,
                    Edge::PreferRotDir { .. } => 7,
                };
                prob.edge_vars(e, &mut vars);
                let (mut closed, mut numeric) = ([[0.0; 2]; 12], [[0.0; 2]; 12]);
                let (mut r, mut r_ref) = ([0.0; 2], [0.0; 2]);
                let nr = prob.evaluate::<true>(e, &x, &at, &mut r, &mut closed);
                prob.residuals(e, &x, &at, &mut r_ref);
                assert_eq!(r, r_ref, "{e:?}: the residuals are the same either way");
                let mut finer = [[0.0; 2]; 12];
                prob.jacobian_by_differences(e, &mut x, &mut numeric, 1e-6);
                prob.jacobian_by_differences(e, &mut x, &mut finer, 1e-7);
                for c in 0..vars.len() {
                    for row in 0..nr {
                        let (a, b) = (closed[c][row], finer[c][row]);
                        let own_error = if on_kinks {
                            2.0 * (numeric[c][row] - b).abs()
                        } else {
                            0.0
                        };
                        assert!(
                            (a - b).abs() <= 1e-5 * (1.0 + b.abs()) + own_error,
                            "{e:?}, variable {} (column {c}), residual {row}: closed form {a}, central differences {b}",
                            vars[c]
                        );
                        compared[kind] += 1;
                        nonzero[kind] += usize::from(a != 0.0);
                    }
                }
            }
        }
        // Every kind was compared, and not only where its penalty is flat.
        for kind in 0..8 {
            assert!(
                nonzero[kind] * 20 > compared[kind],
                "edge kind {kind}: {} of {} entries nonzero",
                nonzero[kind],
                compared[kind]
            );
        }
    }

    /// teb's FailureDetector: commands that alternate their turn with little mean
    /// motion set a preferred turning direction (the robot's current one) once the
    /// buffer is half full; it is kept for `oscillation_recovery_min_duration`
    /// after the last oscillation, then dropped.
    #[test]
    fn oscillating_commands_set_a_preferred_turning_direction_for_a_while() {
        let mut teb = Teb::new(TebParams::default());
        let period = 0.5; // buffer of 10 s / 0.5 s = 20 commands
        let step = |teb: &mut Teb, cmd: Twist, w_now: f64| {
            teb.recovery.clock += period;
            teb.recovery.last_cmd = cmd;
            teb.backup_modes(period, w_now);
        };
        for i in 0..9 {
            let w = if i % 2 == 0 { 0.2 } else { -0.2 };
            step(&mut teb, Twist::new(0.0, w), -0.1);
            assert_eq!(teb.recovery.preferred, None, "buffer not half full at {i}");
        }
        step(&mut teb, Twist::new(0.0, -0.2), -0.1);
        assert_eq!(teb.recovery.preferred, Some(RotDir::Right));
        // Moving on steadily: the direction stays for 10 s after the last
        // oscillation, then goes.
        let mut kept = 0;
        while teb.recovery.preferred.is_some() {
            step(&mut teb, Twist::new(0.4, 0.0), 0.0);
            kept += 1;
            assert!(kept < 100);
        }
        assert!(kept as f64 * period >= 10.0 - 1e-9, "kept {kept} calls");
        // Steady driving never oscillates.
        let mut calm = Teb::new(TebParams::default());
        for _ in 0..40 {
            step(&mut calm, Twist::new(0.3, 0.1), 0.1);
        }
        assert_eq!(calm.recovery.preferred, None);
    }

    #[test]
    fn shrink_horizon_starts_after_an_infeasible_plan_and_lasts_its_duration() {
        let mut teb = Teb::new(TebParams::default());
        assert_eq!(teb.backup_modes(0.05, 0.0), None, "nothing infeasible yet");
        teb.recovery.no_infeasible_plans = 1;
        teb.recovery.time_last_infeasible_plan = teb.recovery.clock;
        assert_eq!(teb.backup_modes(0.05, 0.0), Some(1));
        teb.recovery.no_infeasible_plans = 0;
        teb.recovery.clock += 9.9;
        assert_eq!(teb.backup_modes(0.05, 0.0), Some(0), "within 10 s of it");
        teb.recovery.clock += 0.2;
        assert_eq!(teb.backup_modes(0.05, 0.0), None);
    }
}
