//! Pedestrians by the social force model (Helbing & Molnár 1995; the interaction
//! term of Moussaïd et al. 2009), with the terms and defaults of PySocialForce /
//! libpedsim: desired force with relaxation time 0.5 s, social force with
//! lambda = 2.0, gamma = 0.35, n = 2, n' = 3, obstacle force with sigma = 0.2.
//! The robot is one of the agents a pedestrian reacts to.

use planners::geometry::{V2, v2};
use planners::grid::{Grid, PlanQuery};
use serde::{Deserialize, Serialize};

/// Who walks: a person on foot or in a wheelchair (sizes and speeds differ).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PedKind {
    Walker,
    Wheelchair,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SocialForceConfig {
    /// Desired force: (v0 e - v) / relaxation_time.
    pub relaxation_time: f64,
    pub social_factor: f64,
    pub lambda_importance: f64,
    pub gamma: f64,
    pub n: f64,
    pub n_prime: f64,
    pub obstacle_factor: f64,
    pub obstacle_sigma: f64,
    /// Obstacle force cut-off beyond the body (m).
    pub obstacle_threshold: f64,
    /// Speed cap as a multiple of the desired speed.
    pub max_speed_multiplier: f64,
    /// Interaction range for the social force (m); beyond it the term is < 1e-6.
    pub interaction_range: f64,
    /// Helbing, Farkas & Vicsek (2000) body term A exp(-gap / B) between bodies
    /// (m/s^2 and m; 2000 N and 0.08 m for an 80 kg person). PySocialForce leaves it
    /// out; without it nothing keeps a hurried walker from brushing the robot.
    pub body_strength: f64,
    pub body_range: f64,
}

impl Default for SocialForceConfig {
    fn default() -> Self {
        SocialForceConfig {
            relaxation_time: 0.5,
            social_factor: 5.1,
            lambda_importance: 2.0,
            gamma: 0.35,
            n: 2.0,
            n_prime: 3.0,
            obstacle_factor: 10.0,
            obstacle_sigma: 0.2,
            obstacle_threshold: 3.0,
            max_speed_multiplier: 1.3,
            interaction_range: 6.0,
            body_strength: 25.0,
            body_range: 0.08,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CrowdConfig {
    /// Pedestrians in random episodes (the paper's hospital has about 14).
    pub count: usize,
    /// Share of them in wheelchairs.
    pub wheelchair_fraction: f64,
    pub walker_radius: f64,
    pub wheelchair_radius: f64,
    /// Desired speed ranges (m/s), sampled uniformly.
    pub walker_speed: [f64; 2],
    pub wheelchair_speed: [f64; 2],
    /// Pause at each goal (s), sampled uniformly.
    pub dwell: [f64; 2],
    pub social: SocialForceConfig,
}

impl CrowdConfig {
    /// The clearance pedestrian routes are planned for: the widest body (a
    /// wheelchair), so one route cache serves every pedestrian.
    pub fn route_radius(&self) -> f64 {
        self.wheelchair_radius.max(self.walker_radius)
    }
}

impl Default for CrowdConfig {
    fn default() -> Self {
        CrowdConfig {
            count: 14,
            wheelchair_fraction: 0.2,
            walker_radius: 0.25,
            wheelchair_radius: 0.35,
            walker_speed: [0.7, 1.0],
            wheelchair_speed: [0.55, 0.75],
            dwell: [0.0, 4.0],
            social: SocialForceConfig::default(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Pedestrian {
    pub pos: V2,
    pub vel: V2,
    pub radius: f64,
    pub kind: PedKind,
    pub desired_speed: f64,
    /// Route to the current goal (A* on the planning grid) and progress along it.
    pub route: Vec<V2>,
    pub route_index: usize,
    /// Index of the current goal in the map's pedestrian goals (None: scripted goal).
    pub goal: Option<usize>,
    /// Seconds left to stand still (dwelling at a goal, or a scripted delay).
    pub wait: f64,
    /// Scripted pedestrians stop at their goal instead of picking a new one.
    pub scripted: bool,
    /// Seconds spent barely moving while wanting to walk (a jam).
    pub stalled: f64,
}

impl Pedestrian {
    pub fn target(&self) -> V2 {
        *self.route.last().unwrap_or(&self.pos)
    }

    pub fn at_goal(&self) -> bool {
        (self.target() - self.pos).length() < 0.4
    }

    /// The point about 1.2 m ahead along the route: walking towards it smooths the
    /// grid path's corners.
    fn carrot(&mut self) -> V2 {
        // Advance past route points already within reach (the first point is only
        // passed once actually reached, so a retreat point is walked to).
        while self.route_index + 1 < self.route.len()
            && (self.route[self.route_index] - self.pos).length()
                < if self.route_index == 0 { 0.3 } else { 1.2 }
        {
            self.route_index += 1;
        }
        self.route
            .get(self.route_index)
            .copied()
            .unwrap_or(self.pos)
    }
}

/// Another agent a pedestrian reacts to: a pedestrian or the robot.
#[derive(Debug, Clone, Copy)]
pub struct Agent {
    pub pos: V2,
    pub vel: V2,
}

/// The desired force (v0 e - v) / tau, towards the next route point.
pub fn desired_force(cfg: &SocialForceConfig, p: &mut Pedestrian) -> V2 {
    let carrot = p.carrot();
    let to = carrot - p.pos;
    let dist = to.length();
    // PySocialForce aims at max_speeds = max_speed_multiplier * initial speed.
    let speed = if p.wait > 0.0 || (p.route_index + 1 >= p.route.len() && dist < 0.3) {
        0.0
    } else {
        p.desired_speed * cfg.max_speed_multiplier
    };
    let e = if dist > 1e-9 { to / dist } else { V2::ZERO };
    (e * speed - p.vel) / cfg.relaxation_time
}

/// Moussaïd's social force of agent `other` on pedestrian `p` (PySocialForce's
/// `SocialForce`): an interaction direction mixing relative velocity and position,
/// a deceleration term along it and an evasion term normal to it.
pub fn social_force(cfg: &SocialForceConfig, p_pos: V2, p_vel: V2, other: &Agent) -> V2 {
    let diff = p_pos - other.pos;
    let dist = diff.length();
    if dist < 1e-9 || dist > cfg.interaction_range {
        return V2::ZERO;
    }
    let e = diff / dist;
    let interaction = (other.vel - p_vel) * cfg.lambda_importance + e;
    let ilen = interaction.length();
    if ilen < 1e-9 {
        return V2::ZERO;
    }
    let t = interaction / ilen;
    // Signed angle from the position direction e to the interaction direction t.
    let mut theta = (e.x * t.y - e.y * t.x).atan2(e.dot(t));
    // Head-on, theta is 0 and sign(0) = 0 leaves no evasion at all: two agents
    // walking straight at each other (or at a robot waiting for them) would stop
    // nose to nose for ever. Break the tie towards the right, as people do.
    if theta.abs() < 1e-3 {
        theta = 1e-3;
    }
    let b = cfg.gamma * ilen;
    let f_v = (-dist / b - (cfg.n_prime * b * theta).powi(2)).exp();
    let f_a = -theta.signum() * (-dist / b - (cfg.n * b * theta).powi(2)).exp();
    let left = v2(-t.y, t.x);
    (t * f_v + left * f_a) * cfg.social_factor
}

/// Helbing's short-range body repulsion from a body at `other` (`gap` = distance
/// between the bodies' surfaces).
pub fn body_force(cfg: &SocialForceConfig, p_pos: V2, other: V2, gap: f64) -> V2 {
    let d = p_pos - other;
    let len = d.length();
    if len < 1e-9 || gap > 5.0 * cfg.body_range {
        return V2::ZERO;
    }
    d / len * cfg.body_strength * (-gap.max(0.0) / cfg.body_range).exp()
}

/// Obstacle force from the static distance field: exp(-(d - r)/sigma) away from
/// the nearest obstacle (PySocialForce's `ObstacleForce`, nearest point only).
/// `heading` is the direction the pedestrian wants to walk: the part of the force
/// opposing it is halved. Near a doorway the nearest points are the jambs, whose
/// repulsion points partly backwards and would otherwise hold a slow walker (a
/// wheelchair) in front of every door.
pub fn obstacle_force(
    cfg: &SocialForceConfig,
    grid: &Grid,
    pos: V2,
    radius: f64,
    heading: V2,
) -> V2 {
    let d = grid.distance_at(pos) - radius;
    if d >= cfg.obstacle_threshold {
        return V2::ZERO;
    }
    let g = grid.distance_gradient(pos);
    let gl = g.length();
    if gl < 1e-9 {
        return V2::ZERO;
    }
    let f = g / gl * (-d.max(0.0) / cfg.obstacle_sigma).exp() * cfg.obstacle_factor;
    let back = f.dot(heading);
    if back < 0.0 {
        f - heading * (0.5 * back)
    } else {
        f
    }
}

/// Planning query for a pedestrian of this radius.
pub fn ped_query(radius: f64) -> PlanQuery {
    PlanQuery {
        clearance: radius,
        inflation_radius: radius + 0.6,
        cost_scaling: 3.0,
        cost_weight: 2.0,
        escape_radius: 0.5,
    }
}

/// One social-force step for every pedestrian, with the robot as an extra agent.
/// Forces use the state at the start of the step (a synchronous update), so the
/// result does not depend on the order of the pedestrians.
pub fn step_crowd(
    cfg: &SocialForceConfig,
    grid: &Grid,
    peds: &mut [Pedestrian],
    robot: Agent,
    robot_radius: f64,
    dt: f64,
) {
    let agents: Vec<Agent> = peds
        .iter()
        .map(|p| Agent {
            pos: p.pos,
            vel: p.vel,
        })
        .collect();
    let radii: Vec<f64> = peds.iter().map(|p| p.radius).collect();
    let mut forces = vec![V2::ZERO; peds.len()];
    for (i, p) in peds.iter_mut().enumerate() {
        let mut f = desired_force(cfg, p);
        for (j, a) in agents.iter().enumerate() {
            if j != i {
                f += social_force(cfg, agents[i].pos, agents[i].vel, a);
                let gap = (a.pos - agents[i].pos).length() - radii[i] - radii[j];
                f += body_force(cfg, agents[i].pos, a.pos, gap);
            }
        }
        f += social_force(cfg, agents[i].pos, agents[i].vel, &robot);
        let gap = (robot.pos - agents[i].pos).length() - radii[i] - robot_radius;
        f += body_force(cfg, agents[i].pos, robot.pos, gap);
        let heading =
            (p.route.get(p.route_index).copied().unwrap_or(p.pos) - p.pos).normalize_or_zero();
        f += obstacle_force(cfg, grid, p.pos, p.radius, heading);
        forces[i] = f;
    }
    for (p, f) in peds.iter_mut().zip(forces) {
        if p.wait > 0.0 {
            p.wait -= dt;
        }
        let mut v = p.vel + f * dt;
        let cap = p.desired_speed * cfg.max_speed_multiplier;
        let s = v.length();
        if s > cap {
            v *= cap / s;
        }
        p.vel = v;
        p.pos += v * dt;
        if p.wait <= 0.0 && !p.at_goal() && v.length() < 0.15 {
            p.stalled += dt;
        } else {
            p.stalled = 0.0;
        }
        // Bodies do not pass through walls: push out along the distance gradient.
        let d = grid.distance_at(p.pos);
        if d < p.radius {
            let g = grid.distance_gradient(p.pos);
            if g.length() > 1e-9 {
                p.pos += g.normalize() * (p.radius - d);
            }
        }
    }
    // Overlapping pedestrians are separated (each moves half the overlap).
    for i in 0..peds.len() {
        for j in i + 1..peds.len() {
            let d = peds[i].pos - peds[j].pos;
            let dist = d.length();
            let min = peds[i].radius + peds[j].radius;
            if dist < min && dist > 1e-9 {
                let push = d / dist * ((min - dist) / 2.0);
                peds[i].pos += push;
                peds[j].pos -= push;
            }
        }
    }
}
