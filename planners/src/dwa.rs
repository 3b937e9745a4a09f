//! The Dynamic Window Approach as ROS's dwa_local_planner runs it for a
//! differential-drive base: sample (v, w) inside the window reachable within one
//! control period, roll each out at constant velocity for `sim_time`, score the
//! rollouts with the path, goal, alignment and obstacle terms, and send the best.
//! Parameter names and defaults are dwa_local_planner's.

use super::{LocalPlanner, ParamError, PlanOutput, PlannerInput, local_plan};
use crate::costmap::{DistanceWindow, INSCRIBED, Inflation};
use crate::geometry::{V2, v2};
use crate::kinematics::Twist;
use serde::{Deserialize, Serialize};

/// dwa_local_planner parameters under their noetic names and meanings, defaults
/// from its DWAPlanner.cfg, so a ROS YAML pasted into a world config means what it
/// meant in ROS. A plain struct so that APPLR can set it every step.
///
/// As in noetic's SimpleTrajectoryGenerator: the rotational window is
/// [-max_vel_theta, max_vel_theta] (there is no signed lower bound);
/// `min_vel_trans` and `min_vel_theta` are magnitudes, and a rollout slower than
/// both is not considered (a negative value switches its half of the test off);
/// a rollout faster than `max_vel_trans` is not considered. The kinetic names
/// `min_trans_vel`, `max_trans_vel`, `min_rot_vel` and `max_rot_vel` are read as
/// their noetic successors (by the world config's reader).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DwaParams {
    pub max_vel_trans: f64,
    pub min_vel_trans: f64,
    pub max_vel_x: f64,
    pub min_vel_x: f64,
    pub max_vel_theta: f64,
    pub min_vel_theta: f64,
    pub acc_lim_x: f64,
    pub acc_lim_theta: f64,
    pub sim_time: f64,
    pub sim_granularity: f64,
    pub angular_sim_granularity: f64,
    pub vx_samples: usize,
    pub vth_samples: usize,
    pub path_distance_bias: f64,
    pub goal_distance_bias: f64,
    pub occdist_scale: f64,
    pub forward_point_distance: f64,
    /// costmap_2d inflation layer.
    pub inflation_radius: f64,
    pub cost_scaling_factor: f64,
    /// Local costmap half-size (m): the part of the global plan the planner follows.
    pub local_window: f64,
    /// Distance the robot must travel before the oscillation flags reset (m).
    pub oscillation_reset_dist: f64,
    /// Not a dwa_local_planner parameter: when the robot already sits within its
    /// inscribed radius of an obstacle, allow rollouts that increase clearance
    /// (standing in for move_base's recovery behaviours).
    pub escape_when_inscribed: bool,
}

impl Default for DwaParams {
    fn default() -> Self {
        DwaParams {
            max_vel_trans: 0.55,
            min_vel_trans: 0.1,
            max_vel_x: 0.55,
            min_vel_x: 0.0,
            max_vel_theta: 1.0,
            min_vel_theta: 0.4,
            acc_lim_x: 2.5,
            acc_lim_theta: 3.2,
            sim_time: 1.7,
            sim_granularity: 0.025,
            angular_sim_granularity: 0.1,
            vx_samples: 3,
            vth_samples: 20,
            path_distance_bias: 32.0,
            goal_distance_bias: 24.0,
            occdist_scale: 0.01,
            forward_point_distance: 0.325,
            inflation_radius: 0.55,
            cost_scaling_factor: 10.0,
            // A 4 m x 4 m rolling local costmap, as in common move_base set-ups.
            local_window: 2.0,
            oscillation_reset_dist: 0.05,
            // move_base's recovery behaviours run in the paper's world.
            escape_when_inscribed: false,
        }
    }
}

impl DwaParams {
    /// The DWA of the tether-v1 world: it stood in for move_base's recoveries by
    /// escaping when inscribed.
    pub fn tether_v1() -> DwaParams {
        DwaParams {
            escape_when_inscribed: true,
            ..DwaParams::default()
        }
    }

    /// Values dwa_local_planner would not accept, named.
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.max_vel_theta.is_nan() || self.max_vel_theta <= 0.0 {
            return Err(ParamError::new(
                "planners.dwa.max_vel_theta",
                "must be > 0 (the window is [-max_vel_theta, max_vel_theta])",
                self.max_vel_theta,
            ));
        }
        if self.max_vel_x.is_nan() || self.min_vel_x.is_nan() || self.max_vel_x < self.min_vel_x {
            return Err(ParamError::new(
                "planners.dwa.max_vel_x",
                format!("must be >= min_vel_x ({})", self.min_vel_x),
                self.max_vel_x,
            ));
        }
        let (a, b, c) = (self.min_vel_theta, self.min_vel_trans, self.max_vel_trans);
        if a.is_nan() || b.is_nan() || c.is_nan() {
            return Err(ParamError::new(
                "planners.dwa.min_vel_theta, min_vel_trans, max_vel_trans",
                "must be numbers",
                format!("{a}, {b}, {c}"),
            ));
        }
        if self.vx_samples == 0 || self.vth_samples == 0 {
            return Err(ParamError::new(
                "planners.dwa.vx_samples, vth_samples",
                "must be >= 1",
                format!("{}, {}", self.vx_samples, self.vth_samples),
            ));
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct Dwa {
    pub params: DwaParams,
    oscillation: Oscillation,
}

/// dwa_local_planner's OscillationCostFunction for a differential drive: once the
/// robot turns in place one way, turning in place the other way is refused until
/// it has moved `oscillation_reset_dist`. ROS also resets after
/// oscillation_reset_angle (0.2 rad), but at a 0.5 s control period a single step
/// turns further than that, which would make the flags useless; we reset on
/// distance only.
#[derive(Debug, Clone, Default)]
struct Oscillation {
    rot_pos_only: bool,
    rot_neg_only: bool,
    anchor: Option<V2>,
}

/// Score of one rollout (lower is better), with its parts for inspection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutScore {
    pub cmd: Twist,
    pub path: f64,
    pub goal: f64,
    pub obstacle: f64,
    pub total: f64,
}

impl Dwa {
    pub fn new(params: DwaParams) -> Self {
        Dwa {
            params,
            oscillation: Oscillation::default(),
        }
    }

    fn oscillation_allows(&self, cmd: Twist) -> bool {
        let in_place = cmd.v.abs() < self.params.min_vel_trans;
        let o = &self.oscillation;
        !(in_place && ((o.rot_pos_only && cmd.w < 0.0) || (o.rot_neg_only && cmd.w > 0.0)))
    }

    fn update_oscillation(&mut self, pos: V2, chosen: Twist) {
        let reset = self.params.oscillation_reset_dist;
        let o = &mut self.oscillation;
        if let Some(a) = o.anchor
            && (pos - a).length() > reset
        {
            *o = Oscillation::default();
        }
        if chosen.v.abs() < self.params.min_vel_trans
            && chosen.w != 0.0
            && !o.rot_pos_only
            && !o.rot_neg_only
        {
            o.rot_pos_only = chosen.w > 0.0;
            o.rot_neg_only = chosen.w < 0.0;
            o.anchor = Some(pos);
        }
    }

    /// The dynamic window: velocities reachable within `period` under the
    /// acceleration limits, intersected with the velocity limits.
    pub fn window(&self, vel: Twist, period: f64) -> (f64, f64, f64, f64) {
        let p = &self.params;
        let v_lo = p.min_vel_x.max(vel.v - p.acc_lim_x * period);
        let v_hi = p.max_vel_x.min(vel.v + p.acc_lim_x * period);
        let w_lo = (-p.max_vel_theta).max(vel.w - p.acc_lim_theta * period);
        let w_hi = p.max_vel_theta.min(vel.w + p.acc_lim_theta * period);
        (v_lo, v_hi.max(v_lo), w_lo, w_hi.max(w_lo))
    }

    /// Score every sampled rollout; invalid ones (footprint in an inscribed or
    /// lethal cell) are left out.
    pub fn score_all(&self, input: &PlannerInput) -> Vec<RolloutScore> {
        let p = &self.params;
        let inflation = Inflation {
            inscribed_radius: input.robot.radius,
            inflation_radius: p.inflation_radius.max(input.robot.radius),
            cost_scaling_factor: p.cost_scaling_factor,
        };
        let plan = local_plan(input.path, input.pose.pos(), p.local_window);
        let grids = MapGrids::build(input, plan, p.local_window);
        let (v_lo, v_hi, w_lo, w_hi) = self.window(input.vel, input.control_period);
        let reach = v_hi.abs().max(v_lo.abs()) * p.sim_time + 0.1;
        let window = input.costmap.distance_window(
            input.static_map,
            input.pose.pos(),
            reach,
            inflation.inflation_radius + 0.05,
        );
        // Already inside the inscribed radius (a person walked into the robot, or it
        // was pushed against a wall): every ROS rollout would be refused and
        // move_base would fall back on its recovery behaviours. Stand in for them:
        // accept only rollouts that move away from the obstacle.
        let here = window.distance(input.pose.pos()).unwrap_or(f64::INFINITY);
        let escape_from = (p.escape_when_inscribed && here <= input.robot.radius).then_some(here);
        let lin = |lo: f64, hi: f64, n: usize, i: usize| {
            if n <= 1 {
                hi
            } else {
                lo + (hi - lo) * i as f64 / (n - 1) as f64
            }
        };
        let mut out = Vec::with_capacity(p.vx_samples * p.vth_samples);
        for i in 0..p.vx_samples.max(1) {
            let v = lin(v_lo, v_hi, p.vx_samples, i);
            for j in 0..p.vth_samples.max(1) {
                let w = lin(w_lo, w_hi, p.vth_samples, j);
                // noetic's SimpleTrajectoryGenerator::generateTrajectory, eps included.
                const EPS: f64 = 1e-4;
                if (p.min_vel_trans >= 0.0 && v.abs() + EPS < p.min_vel_trans)
                    && (p.min_vel_theta >= 0.0 && w.abs() + EPS < p.min_vel_theta)
                {
                    continue;
                }
                if p.max_vel_trans >= 0.0 && v.abs() - EPS > p.max_vel_trans {
                    continue;
                }
                if !self.oscillation_allows(Twist::new(v, w)) {
                    continue;
                }
                if let Some(s) = self.score_rollout(
                    input,
                    &window,
                    &grids,
                    plan,
                    &inflation,
                    escape_from,
                    Twist::new(v, w),
                ) {
                    out.push(s);
                }
            }
        }
        out
    }

    #[allow(clippy::too_many_arguments)]
    fn score_rollout(
        &self,
        input: &PlannerInput,
        window: &DistanceWindow,
        grids: &MapGrids,
        plan: &[V2],
        inflation: &Inflation,
        escape_from: Option<f64>,
        cmd: Twist,
    ) -> Option<RolloutScore> {
        let p = &self.params;
        let dist = cmd.v.abs() * p.sim_time;
        let ang = cmd.w.abs() * p.sim_time;
        let steps = ((dist / p.sim_granularity)
            .ceil()
            .max((ang / p.angular_sim_granularity).ceil()) as usize)
            .max(1);
        let dt = p.sim_time / steps as f64;
        let (mut x, mut y, mut th) = (input.pose.x, input.pose.y, input.pose.theta);
        let mut worst = 0.0f64;
        let mut last_d = f64::INFINITY;
        // Heading as a unit complex number, rotated by a constant step: no sin/cos per point.
        let (mut s, mut c) = th.sin_cos();
        let (ds, dc) = (cmd.w * dt).sin_cos();
        for _ in 0..steps {
            x += cmd.v * c * dt;
            y += cmd.v * s * dt;
            th += cmd.w * dt;
            (s, c) = (s * dc + c * ds, c * dc - s * ds);
            let q = v2(x, y);
            let d = window.distance(q).unwrap_or_else(|| {
                input.costmap.obstacle_distance(
                    input.static_map,
                    q,
                    inflation.inflation_radius + 0.01,
                )
            });
            let cost = inflation.cost(d);
            match escape_from {
                None if cost >= INSCRIBED => return None,
                Some(d0) if d < d0 - 0.01 => return None,
                _ => {}
            }
            worst = worst.max(cost);
            last_d = d;
        }
        if escape_from.is_some_and(|d0| last_d <= d0 + 0.02) {
            return None;
        }
        let end = v2(x, y);
        let front = end + v2(th.cos(), th.sin()) * p.forward_point_distance;
        // ROS scales both map-grid terms by 0.5 and adds the alignment (forward
        // point) variants with the same weights; an end point the wavefront does not
        // reach (inside an obstacle, off the window) rejects the rollout, except
        // when escaping, where straight-line distances stand in.
        let local_goal = *plan.last().unwrap_or(&input.goal);
        let (pe, pf, ge, gf) = match (
            grids.path_distance(end),
            grids.path_distance(front),
            grids.goal_distance(end),
            grids.goal_distance(front),
        ) {
            (Some(a), Some(b), Some(c), Some(d)) => (a, b, c, d),
            _ if escape_from.is_some() => (
                distance_to_polyline(plan, end),
                distance_to_polyline(plan, front),
                (end - local_goal).length(),
                (front - local_goal).length(),
            ),
            _ => return None,
        };
        let path = 0.5 * (pe + pf);
        let goal = 0.5 * (ge + gf);
        let total =
            p.path_distance_bias * path + p.goal_distance_bias * goal + p.occdist_scale * worst;
        Some(RolloutScore {
            cmd,
            path,
            goal,
            obstacle: worst,
            total,
        })
    }
}

/// dwa_local_planner's MapGridCostFunction: wavefront distances (4-connected,
/// around obstacles) from the local plan's cells and from the local goal's cell,
/// over a window of the costmap. Obstacles are the static map's and the scan's
/// cells within the robot radius.
pub struct MapGrids {
    origin: V2,
    res: f64,
    n: usize,
    path: Vec<u32>,
    goal: Vec<u32>,
}

impl MapGrids {
    pub const RESOLUTION: f64 = 0.1;

    pub fn build(input: &PlannerInput, plan: &[V2], half: f64) -> MapGrids {
        let res = Self::RESOLUTION;
        let n = (2.0 * half / res).ceil() as usize + 2;
        let sm = input.static_map;
        // Cells aligned with the static grid (which is finer by an integer factor when
        // its resolution divides ours), so the static layer is read by index.
        let step = (res / sm.resolution).round().max(1.0) as i64;
        let res = sm.resolution * step as f64;
        let corner = input.pose.pos() - V2::splat(n as f64 * res / 2.0);
        let ox = ((corner.x - sm.origin.x) / sm.resolution).floor() as i64;
        let oy = ((corner.y - sm.origin.y) / sm.resolution).floor() as i64;
        let origin = sm.origin + v2(ox as f64 * sm.resolution, oy as f64 * sm.resolution);
        let r = input.robot.radius;
        let mut blocked = vec![false; n * n];
        let (sw, sh) = (sm.width as i64, sm.height as i64);
        for y in 0..n {
            // Centre of the coarse cell, in static-grid cells.
            let gy = oy + y as i64 * step + step / 2;
            for x in 0..n {
                let gx = ox + x as i64 * step + step / 2;
                blocked[y * n + x] = gx < 0
                    || gy < 0
                    || gx >= sw
                    || gy >= sh
                    || (sm.distance[(gy * sw + gx) as usize] as f64) < r;
            }
        }
        let k = (r / res).ceil() as i64;
        // Each scan cell is dilated once; returns from mapped walls add nothing the
        // static layer does not already block.
        let mut hit = vec![false; n * n];
        for q in &input.costmap.points {
            let cx = ((q.x - origin.x) / res).floor() as i64;
            let cy = ((q.y - origin.y) / res).floor() as i64;
            if cx < -k || cy < -k || cx >= n as i64 + k || cy >= n as i64 + k {
                continue;
            }
            if input.static_map.distance_at(*q) < 0.5 * res {
                continue;
            }
            if cx >= 0 && cy >= 0 && cx < n as i64 && cy < n as i64 {
                let i = cy as usize * n + cx as usize;
                if hit[i] {
                    continue;
                }
                hit[i] = true;
            }
            for dy in -k..=k {
                for dx in -k..=k {
                    let (x, y) = (cx + dx, cy + dy);
                    if x < 0 || y < 0 || x >= n as i64 || y >= n as i64 {
                        continue;
                    }
                    let c = origin + v2((x as f64 + 0.5) * res, (y as f64 + 0.5) * res);
                    if (c - *q).length() < r {
                        blocked[y as usize * n + x as usize] = true;
                    }
                }
            }
        }
        let cell = |p: V2| -> Option<usize> {
            let x = ((p.x - origin.x) / res).floor();
            let y = ((p.y - origin.y) / res).floor();
            (x >= 0.0 && y >= 0.0 && x < n as f64 && y < n as f64)
                .then(|| y as usize * n + x as usize)
        };
        let mut path_seeds = Vec::new();
        for s in plan.windows(2) {
            let steps = ((s[1] - s[0]).length() / (res * 0.5)).ceil().max(1.0) as usize;
            for i in 0..=steps {
                if let Some(c) = cell(s[0] + (s[1] - s[0]) * (i as f64 / steps as f64)) {
                    path_seeds.push(c);
                }
            }
        }
        if plan.len() == 1 {
            path_seeds.extend(cell(plan[0]));
        }
        let goal_seed: Vec<usize> = plan.last().and_then(|g| cell(*g)).into_iter().collect();
        MapGrids {
            origin,
            res,
            n,
            path: wavefront(&blocked, n, &path_seeds),
            goal: wavefront(&blocked, n, &goal_seed),
        }
    }

    fn lookup(&self, grid: &[u32], p: V2) -> Option<f64> {
        let x = ((p.x - self.origin.x) / self.res).floor();
        let y = ((p.y - self.origin.y) / self.res).floor();
        if x < 0.0 || y < 0.0 || x >= self.n as f64 || y >= self.n as f64 {
            return None;
        }
        let d = grid[y as usize * self.n + x as usize];
        (d != u32::MAX).then_some(d as f64 * self.res)
    }

    pub fn path_distance(&self, p: V2) -> Option<f64> {
        self.lookup(&self.path, p)
    }

    pub fn goal_distance(&self, p: V2) -> Option<f64> {
        self.lookup(&self.goal, p)
    }
}

/// Breadth-first distances (in cells, 4-connected) from the seeds through free cells.
fn wavefront(blocked: &[bool], n: usize, seeds: &[usize]) -> Vec<u32> {
    let mut dist = vec![u32::MAX; n * n];
    let mut queue = Vec::with_capacity(n * n);
    for &s in seeds {
        if dist[s] != 0 {
            dist[s] = 0;
            queue.push(s);
        }
    }
    let mut head = 0;
    while head < queue.len() {
        let i = queue[head];
        head += 1;
        let (x, y) = (i % n, i / n);
        let d = dist[i] + 1;
        let mut visit = |j: usize| {
            if !blocked[j] && dist[j] == u32::MAX {
                dist[j] = d;
                queue.push(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < n {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - n);
        }
        if y + 1 < n {
            visit(i + n);
        }
    }
    dist
}

/// Euclidean distance from `p` to a polyline (a point if it has one vertex).
pub fn distance_to_polyline(line: &[V2], p: V2) -> f64 {
    match line.len() {
        0 => f64::INFINITY,
        1 => (line[0] - p).length(),
        _ => line
            .windows(2)
            .map(|s| {
                let (a, b) = (s[0], s[1]);
                let ab = b - a;
                let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
                (a + ab * t - p).length()
            })
            .fold(f64::INFINITY, f64::min),
    }
}

impl LocalPlanner for Dwa {
    fn name(&self) -> &'static str {
        "dwa"
    }

    fn plan(&mut self, input: &PlannerInput) -> PlanOutput {
        let best = self
            .score_all(input)
            .into_iter()
            .min_by(|a, b| a.total.total_cmp(&b.total));
        match best {
            Some(s) => {
                self.update_oscillation(input.pose.pos(), s.cmd);
                PlanOutput {
                    cmd: s.cmd,
                    ok: true,
                }
            }
            None => PlanOutput {
                cmd: Twist::ZERO,
                ok: false,
            },
        }
    }

    fn reset(&mut self) {
        self.oscillation = Oscillation::default();
    }
}
