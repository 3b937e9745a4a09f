//! Timed Elastic Band as teb_local_planner builds it: a band of poses
//! (x, y, theta) with the time intervals between them, optimised as a sparse
//! least-squares problem whose soft constraints are teb_local_planner's edges —
//! velocity and acceleration limits, time optimality, differential-drive
//! kinematics (non-holonomic and forward-drive), obstacle clearance
//! (min_obstacle_dist, inflation_dist) and via-points on the global path. The
//! solver is Levenberg–Marquardt over nalgebra (g2o's default for TEB), with
//! teb's outer loop (resize band, re-associate obstacles) around the inner
//! iterations. The command is taken from the first band segment.

use super::banded::BandedSpd;
use super::{LocalPlanner, PlanOutput, PlannerInput};
use crate::geometry::{V2, v2, wrap_angle};
use crate::robot::Twist;
use serde::{Deserialize, Serialize};

/// teb_local_planner parameters (ROS names and defaults from TebLocalPlannerReconfigure.cfg),
/// with two deliberate changes: `global_plan_viapoint_sep` is 0.5 m (the default -1
/// disables via-points), and the footprint is teb's "circular" model with the robot's
/// radius and `min_obstacle_dist` 0.2 m instead of the "point" model with 0.5 m — with the
/// defaults no robot could pass a 0.9 m doorway without violating the clearance.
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
    pub obstacle_association_cutoff_factor: f64,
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
    pub no_inner_iterations: usize,
    pub no_outer_iterations: usize,
    pub feasibility_check_no_poses: usize,
    pub control_look_ahead_poses: usize,
}

impl Default for TebParams {
    fn default() -> Self {
        TebParams {
            dt_ref: 0.3,
            dt_hysteresis: 0.1,
            min_samples: 3,
            max_samples: 100,
            max_global_plan_lookahead_dist: 3.0,
            global_plan_viapoint_sep: 0.5,
            force_reinit_new_goal_dist: 1.0,
            max_vel_x: 0.4,
            max_vel_x_backwards: 0.2,
            max_vel_theta: 0.3,
            acc_lim_x: 0.5,
            acc_lim_theta: 0.5,
            min_obstacle_dist: 0.2,
            inflation_dist: 0.6,
            footprint_radius: None,
            penalty_epsilon: 0.1,
            obstacle_association_cutoff_factor: 5.0,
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
            no_inner_iterations: 5,
            no_outer_iterations: 4,
            feasibility_check_no_poses: 5,
            control_look_ahead_poses: 1,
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

#[derive(Debug, Clone)]
pub struct Teb {
    pub params: TebParams,
    pub band: Band,
    last_goal: Option<V2>,
    /// Final cost of the last optimisation (for tests and diagnostics).
    pub last_cost: f64,
}

/// One soft constraint of the band.
#[derive(Debug, Clone, Copy)]
enum Edge {
    Velocity(usize),
    Acceleration(usize),
    AccelerationStart,
    TimeOptimal(usize),
    Kinematics(usize),
    Obstacle { pose: usize, point: V2 },
    ViaPoint { pose: usize, point: V2 },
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

fn fast_sigmoid(x: f64) -> f64 {
    x / (1.0 + x.abs())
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

    fn edge_vars(&self, e: &Edge, out: &mut Vec<usize>) {
        out.clear();
        let pose = |i: usize, out: &mut Vec<usize>| {
            if let Some(o) = self.pose_vars(i) {
                out.extend([o, o + 1, o + 2]);
            }
        };
        match *e {
            Edge::Velocity(k) | Edge::Kinematics(k) => {
                pose(k, out);
                pose(k + 1, out);
                if matches!(e, Edge::Velocity(_)) {
                    out.push(self.dt_var(k));
                }
            }
            Edge::Acceleration(k) => {
                pose(k, out);
                pose(k + 1, out);
                pose(k + 2, out);
                out.push(self.dt_var(k));
                out.push(self.dt_var(k + 1));
            }
            Edge::AccelerationStart => {
                pose(1, out);
                out.push(self.dt_var(0));
            }
            Edge::TimeOptimal(k) => out.push(self.dt_var(k)),
            Edge::Obstacle { pose: i, .. } | Edge::ViaPoint { pose: i, .. } => pose(i, out),
        }
    }

    /// (cos, sin) of every pose's heading in `x`, start and goal included.
    fn trig(&self, x: &[f64], out: &mut Vec<(f64, f64)>) {
        out.clear();
        out.extend((0..=self.m).map(|i| {
            let th = self.pose(x, i)[2];
            (th.cos(), th.sin())
        }));
    }

    /// The pose whose heading variable `v` is, if it is one.
    fn heading_of(&self, v: usize) -> Option<usize> {
        (v % 4 == 3).then(|| (v - 1) / 4 + 1)
    }

    fn seg_vel(&self, x: &[f64], trig: &[(f64, f64)], k: usize) -> (f64, f64) {
        let a = self.pose(x, k);
        let b = self.pose(x, k + 1);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let dist = (dx * dx + dy * dy).sqrt();
        let dt = self.dt(x, k);
        let (ca, sa) = trig[k];
        let sign = fast_sigmoid(100.0 * (dx * ca + dy * sa));
        (dist / dt * sign, wrap_angle(b[2] - a[2]) / dt)
    }

    /// Weighted residuals (sqrt(weight) * error) of one edge.
    /// `trig` holds the (cos, sin) of each pose's heading in `x`.
    fn residuals(&self, e: &Edge, x: &[f64], trig: &[(f64, f64)], r: &mut [f64; 2]) -> usize {
        let p = self.p;
        match *e {
            Edge::Velocity(k) => {
                let (v, w) = self.seg_vel(x, trig, k);
                r[0] = p.weight_max_vel_x.sqrt()
                    * penalty_interval(v, -p.max_vel_x_backwards, p.max_vel_x, p.penalty_epsilon);
                r[1] = p.weight_max_vel_theta.sqrt()
                    * penalty_interval(w, -p.max_vel_theta, p.max_vel_theta, p.penalty_epsilon);
                2
            }
            Edge::Acceleration(k) => {
                let (v1, w1) = self.seg_vel(x, trig, k);
                let (v2, w2) = self.seg_vel(x, trig, k + 1);
                let t = self.dt(x, k) + self.dt(x, k + 1);
                let acc = 2.0 * (v2 - v1) / t;
                let alpha = 2.0 * (w2 - w1) / t;
                r[0] = p.weight_acc_lim_x.sqrt()
                    * penalty_interval(acc, -p.acc_lim_x, p.acc_lim_x, p.penalty_epsilon);
                r[1] = p.weight_acc_lim_theta.sqrt()
                    * penalty_interval(alpha, -p.acc_lim_theta, p.acc_lim_theta, p.penalty_epsilon);
                2
            }
            Edge::AccelerationStart => {
                let (v1, w1) = self.seg_vel(x, trig, 0);
                let t = self.dt(x, 0);
                let acc = (v1 - self.v0.v) / t;
                let alpha = (w1 - self.v0.w) / t;
                r[0] = p.weight_acc_lim_x.sqrt()
                    * penalty_interval(acc, -p.acc_lim_x, p.acc_lim_x, p.penalty_epsilon);
                r[1] = p.weight_acc_lim_theta.sqrt()
                    * penalty_interval(alpha, -p.acc_lim_theta, p.acc_lim_theta, p.penalty_epsilon);
                2
            }
            Edge::TimeOptimal(k) => {
                r[0] = p.weight_optimaltime.sqrt() * self.dt(x, k);
                1
            }
            Edge::Kinematics(k) => {
                let a = self.pose(x, k);
                let b = self.pose(x, k + 1);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let ((ca, sa), (cb, sb)) = (trig[k], trig[k + 1]);
                // Equal angles to the chord at both ends (a circular arc), signed so LM
                // sees a smooth residual; teb takes its absolute value, same chi^2.
                r[0] = p.weight_kinematics_nh.sqrt() * ((ca + cb) * dy - (sa + sb) * dx);
                r[1] = p.weight_kinematics_forward_drive.sqrt()
                    * penalty_below(dx * ca + dy * sa, 0.0, 0.0);
                2
            }
            Edge::Obstacle { pose, point } => {
                let q = self.pose(x, pose);
                let d = (v2(q[0], q[1]) - point).length() - self.footprint;
                r[0] = p.weight_obstacle.sqrt()
                    * penalty_below(d, p.min_obstacle_dist, p.penalty_epsilon);
                r[1] = p.weight_inflation.sqrt() * penalty_below(d, p.inflation_dist, 0.0);
                2
            }
            Edge::ViaPoint { pose, point } => {
                let q = self.pose(x, pose);
                r[0] = p.weight_viapoint.sqrt() * (v2(q[0], q[1]) - point).length();
                1
            }
        }
    }

    fn cost(&self, x: &[f64], trig: &mut Vec<(f64, f64)>) -> f64 {
        self.trig(x, trig);
        let mut r = [0.0; 2];
        self.edges
            .iter()
            .map(|e| {
                let n = self.residuals(e, x, trig, &mut r);
                r[..n].iter().map(|v| v * v).sum::<f64>()
            })
            .sum()
    }

    /// Gauss–Newton normal equations J^T J and J^T r, with J by central differences
    /// over each edge's own variables (at most 11).
    fn normal_equations(
        &self,
        x: &mut [f64],
        trig: &mut Vec<(f64, f64)>,
        h: &mut BandedSpd,
        g: &mut [f64],
    ) {
        self.trig(x, trig);
        h.fill(0.0);
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut vars = Vec::with_capacity(12);
        let mut jac = [[0.0f64; 2]; 12];
        let (mut r0, mut rp, mut rm) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        for e in &self.edges {
            self.edge_vars(e, &mut vars);
            let nr = self.residuals(e, x, trig, &mut r0);
            if vars.is_empty() {
                continue;
            }
            for (c, &v) in vars.iter().enumerate() {
                let step = 1e-6 * (1.0 + x[v].abs());
                let orig = x[v];
                let heading = self.heading_of(v);
                let saved = heading.map(|i| trig[i]);
                x[v] = orig + step;
                if let Some(i) = heading {
                    trig[i] = (x[v].cos(), x[v].sin());
                }
                self.residuals(e, x, trig, &mut rp);
                x[v] = orig - step;
                if let Some(i) = heading {
                    trig[i] = (x[v].cos(), x[v].sin());
                }
                self.residuals(e, x, trig, &mut rm);
                x[v] = orig;
                if let (Some(i), Some(t)) = (heading, saved) {
                    trig[i] = t;
                }
                for k in 0..nr {
                    jac[c][k] = (rp[k] - rm[k]) / (2.0 * step);
                }
            }
            for (a, &va) in vars.iter().enumerate() {
                g[va] += jac[a][..nr]
                    .iter()
                    .zip(&r0[..nr])
                    .map(|(j, r)| j * r)
                    .sum::<f64>();
                for (b, &vb) in vars.iter().enumerate() {
                    if vb > va {
                        continue; // lower triangle only; the matrix is symmetric
                    }
                    let s: f64 = jac[a][..nr]
                        .iter()
                        .zip(&jac[b][..nr])
                        .map(|(x, y)| x * y)
                        .sum();
                    h.add(va, vb, s);
                }
            }
        }
    }
}

impl Teb {
    pub fn new(params: TebParams) -> Self {
        Teb {
            params,
            band: Band::default(),
            last_goal: None,
            last_cost: 0.0,
        }
    }

    /// Time to cover a step at the velocity limits (teb's estimateDeltaT).
    fn estimate_dt(&self, a: &[f64; 3], b: &[f64; 3]) -> f64 {
        let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let ang = wrap_angle(b[2] - a[2]).abs();
        (d / self.params.max_vel_x)
            .max(ang / self.params.max_vel_theta)
            .max(0.05)
    }

    /// The global plan up to the lookahead distance, the local goal with its
    /// orientation along the path, and via-points every `global_plan_viapoint_sep`.
    fn local_goal(&self, input: &PlannerInput) -> (Vec<V2>, [f64; 3], Vec<V2>) {
        let p = &self.params;
        let path = input.path;
        let mut pts = vec![input.pose.pos()];
        let mut acc = 0.0;
        for q in path.iter().skip(1) {
            let step = (*q - *pts.last().unwrap()).length();
            if acc + step > p.max_global_plan_lookahead_dist {
                break;
            }
            acc += step;
            pts.push(*q);
        }
        if pts.len() == 1 {
            pts.push(*path.get(1).or(path.first()).unwrap_or(&input.goal));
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
        (pts, goal, vias)
    }

    fn init_band(&mut self, start: [f64; 3], plan: &[V2], goal: [f64; 3]) {
        let ds = self.params.max_vel_x * self.params.dt_ref;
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
        while poses.len() < self.params.min_samples {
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
            .map(|w| self.estimate_dt(&w[0], &w[1]))
            .collect();
        self.band = Band { poses, dts };
    }

    /// teb's updateAndPruneTEB: drop poses the robot has passed, pin the start
    /// to the robot and the end to the new local goal.
    fn update_band(&mut self, start: [f64; 3], goal: [f64; 3]) {
        let band = &mut self.band;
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
        let keep_min = self.params.min_samples;
        if nearest > 0 && band.poses.len() - nearest >= keep_min {
            band.poses.drain(0..nearest);
            band.dts.drain(0..nearest);
        }
        band.poses[0] = start;
        let last = band.poses.len() - 1;
        band.poses[last] = goal;
        let a = self.band.poses[last - 1];
        let min_dt = self.estimate_dt(&a, &goal);
        if let Some(dt) = self.band.dts.last_mut() {
            *dt = dt.max(min_dt);
        }
    }

    /// teb's autoResize: split intervals longer than dt_ref + hysteresis, merge
    /// those shorter than dt_ref - hysteresis.
    fn auto_resize(&mut self) {
        let p = &self.params;
        let band = &mut self.band;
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

    fn footprint(&self, input: &PlannerInput) -> f64 {
        self.params.footprint_radius.unwrap_or(input.robot.radius)
    }

    fn build_edges(&self, input: &PlannerInput, vias: &[V2]) -> Vec<Edge> {
        let p = &self.params;
        let m = self.band.dts.len();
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
        let cutoff =
            self.footprint(input) + p.min_obstacle_dist * p.obstacle_association_cutoff_factor;
        for i in 1..m {
            let q = self.band.poses[i];
            let pos = v2(q[0], q[1]);
            // teb associates each pose with the closest obstacle on its left and on its
            // right, so a band in a corridor is held between both walls (or a person
            // and a wall) instead of being pushed from one side only.
            let (left, right) =
                input
                    .costmap
                    .nearest_left_right(pos, v2(q[2].cos(), q[2].sin()), cutoff);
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
                let q = self.band.poses[i];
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
        edges
    }

    /// Levenberg–Marquardt on the current band (one outer iteration).
    fn optimize(&mut self, input: &PlannerInput, vias: &[V2]) {
        let m = self.band.dts.len();
        if m < 2 {
            return;
        }
        let edges = self.build_edges(input, vias);
        let prob = Problem {
            p: &self.params,
            start: self.band.poses[0],
            goal: self.band.poses[m],
            m,
            v0: input.vel,
            footprint: self.footprint(input),
            edges,
        };
        let n = prob.n_vars();
        let mut x = vec![0.0; n];
        for k in 0..m {
            x[prob.dt_var(k)] = self.band.dts[k];
            if let Some(o) = prob.pose_vars(k + 1) {
                x[o..o + 3].copy_from_slice(&self.band.poses[k + 1]);
            }
        }
        let mut h = BandedSpd::zeros(n, prob.bandwidth());
        let mut g = vec![0.0; n];
        let mut trig = Vec::with_capacity(m + 1);
        let mut cost = prob.cost(&x, &mut trig);
        let mut lambda = 1e-3;
        for _ in 0..self.params.no_inner_iterations {
            prob.normal_equations(&mut x, &mut trig, &mut h, &mut g);
            let mut improved = false;
            for _ in 0..6 {
                let mut a = h.clone();
                for i in 0..n {
                    let d = a.get(i, i);
                    a.add(i, i, lambda * (d + 1e-6));
                }
                let Some(chol) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let neg_g: Vec<f64> = g.iter().map(|v| -v).collect();
                let delta = chol.solve(&neg_g);
                let mut cand = x.clone();
                for i in 0..n {
                    cand[i] += delta[i];
                }
                for k in 0..m {
                    let v = prob.dt_var(k);
                    cand[v] = cand[v].max(0.01);
                    if let Some(o) = prob.pose_vars(k + 1) {
                        cand[o + 2] = wrap_angle(cand[o + 2]);
                    }
                }
                let c = prob.cost(&cand, &mut trig);
                if c.is_finite() && c < cost {
                    x = cand;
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
            self.band.dts[k] = x[prob.dt_var(k)];
            if let Some(o) = prob.pose_vars(k + 1) {
                self.band.poses[k + 1].copy_from_slice(&x[o..o + 3]);
            }
        }
        self.last_cost = cost;
    }

    /// teb's isTrajectoryFeasible: the first poses must be collision-free.
    fn feasible(&self, input: &PlannerInput) -> bool {
        let r = input.robot.radius;
        self.band
            .poses
            .iter()
            .take(self.params.feasibility_check_no_poses)
            .skip(1)
            .all(|q| {
                input
                    .costmap
                    .obstacle_distance(input.static_map, v2(q[0], q[1]), r + 0.01)
                    > r
            })
    }

    /// teb's getVelocityCommand from the first segment, saturated to the limits.
    fn command(&self) -> Twist {
        let p = &self.params;
        // teb's control_look_ahead_poses: the command spans poses 0..k.
        let k = p.control_look_ahead_poses.clamp(1, self.band.dts.len());
        let (a, b) = (self.band.poses[0], self.band.poses[k]);
        let dt = self.band.dts[..k].iter().sum::<f64>().max(1e-3);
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
}

impl LocalPlanner for Teb {
    fn name(&self) -> &'static str {
        "teb"
    }

    fn plan(&mut self, input: &PlannerInput) -> PlanOutput {
        let start = [input.pose.x, input.pose.y, input.pose.theta];
        let (plan, goal, vias) = self.local_goal(input);
        let reinit = self.band.poses.len() < 2
            || self.last_goal.is_none_or(|g| {
                (g - v2(goal[0], goal[1])).length() > self.params.force_reinit_new_goal_dist
            })
            || {
                let q = self.band.poses[0];
                (v2(q[0], q[1]) - input.pose.pos()).length() > 1.0
            };
        if reinit {
            self.init_band(start, &plan, goal);
        } else {
            self.update_band(start, goal);
        }
        self.last_goal = Some(v2(goal[0], goal[1]));
        for _ in 0..self.params.no_outer_iterations {
            self.auto_resize();
            self.optimize(input, &vias);
        }
        if !self.feasible(input) || self.band.poses.len() < 2 {
            self.reset();
            return PlanOutput {
                cmd: Twist::ZERO,
                ok: false,
            };
        }
        let cmd = self.command();
        if !cmd.is_finite() {
            self.reset();
            return PlanOutput {
                cmd: Twist::ZERO,
                ok: false,
            };
        }
        PlanOutput { cmd, ok: true }
    }

    fn reset(&mut self) {
        self.band = Band::default();
        self.last_goal = None;
    }
}
