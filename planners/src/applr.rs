//! APPLR's action space (Xu et al., "APPLR: Adaptive Planner Parameter Learning
//! from Reinforcement", ICRA 2021): the eight DWA parameters its policy sets every
//! step, with its ranges. Two ranges are cut at this robot's velocity limits
//! (APPLR's Jackal reaches 2 m/s and 3.14 rad/s; ours 1.0 m/s and 1.5 rad/s).
//! pdist_scale and gdist_scale are dwa_local_planner's path_distance_bias and
//! goal_distance_bias (costs per metre, as ROS scales them by the resolution).
//!
//! The paper runs APPLR on TEB too (Table I, bottom) without naming what it
//! tunes; APPLR's paper tunes only DWA. [`TEB_PARAMETERS`] is TEB's
//! counterpart of the same eight roles: the two speed limits, the clearance
//! (`min_obstacle_dist`, kept below 0.23 m so the map's 0.9 m doors stay
//! passable for the 0.22 m robot, see `TebParams::validate`), the inflation
//! distance, and the weights that trade obstacles, time, inflation and
//! forward driving, each range around teb_local_planner's default.
//!
//! [`TunedPlanner`] is the planner APPLR drives, either kind, keeping its state
//! (TEB's bands, DWA's oscillation flags) while its parameters change.

use super::dwa::DwaParams;
use super::teb::TebParams;
use super::{Dwa, LocalPlanner, PlanOutput, PlannerInput, PlannerKind, PlannerParams, Teb};
use protocol::model_card::PolicyOutput;

/// (name, low, high) in the order of the policy's output vector.
pub const APPLR_PARAMETERS: [(&str, f64, f64); 8] = [
    ("max_vel_x", 0.2, 1.0),
    ("max_vel_theta", 0.314, 1.5),
    ("vx_samples", 4.0, 12.0),
    ("vtheta_samples", 8.0, 40.0),
    ("occdist_scale", 0.1, 1.5),
    ("pdist_scale", 0.1, 1.5),
    ("gdist_scale", 0.1, 1.5),
    ("inflation_radius", 0.1, 0.6),
];

/// TEB's eight, in the order of the policy's output vector (ROS defaults:
/// 0.4, 0.3, see `TebParams::default` for the rest).
pub const TEB_PARAMETERS: [(&str, f64, f64); 8] = [
    ("max_vel_x", 0.2, 1.0),
    ("max_vel_theta", 0.3, 1.5),
    ("min_obstacle_dist", 0.05, 0.2),
    ("inflation_dist", 0.2, 0.6),
    ("weight_obstacle", 10.0, 100.0),
    ("weight_optimaltime", 0.5, 5.0),
    ("weight_inflation", 0.05, 0.5),
    ("weight_kinematics_forward_drive", 1.0, 100.0),
];

/// The parameters APPLR sets on `planner`, with their ranges.
pub fn parameters(planner: PlannerKind) -> &'static [(&'static str, f64, f64); 8] {
    match planner {
        PlannerKind::Dwa => &APPLR_PARAMETERS,
        PlannerKind::Teb => &TEB_PARAMETERS,
    }
}

/// What the model card of an APPLR policy tuning `planner` says it outputs.
pub fn output_for(planner: PlannerKind) -> PolicyOutput {
    match planner {
        PlannerKind::Dwa => PolicyOutput::DwaParameters,
        PlannerKind::Teb => PolicyOutput::TebParameters,
    }
}

/// The planner a policy with this output tunes (None: it outputs a command).
pub fn tuned_planner(output: PolicyOutput) -> Option<PlannerKind> {
    match output {
        PolicyOutput::Command => None,
        PolicyOutput::DwaParameters => Some(PlannerKind::Dwa),
        PolicyOutput::TebParameters => Some(PlannerKind::Teb),
    }
}

pub fn applr_low(planner: PlannerKind) -> Vec<f32> {
    parameters(planner).iter().map(|p| p.1 as f32).collect()
}

pub fn applr_high(planner: PlannerKind) -> Vec<f32> {
    parameters(planner).iter().map(|p| p.2 as f32).collect()
}

/// Entry `i` of `v`, clamped to `table`'s range; None when missing or not finite.
fn entry(table: &[(&str, f64, f64); 8], v: &[f32], i: usize) -> Option<f64> {
    let (_, lo, hi) = table[i];
    v.get(i)
        .filter(|x| x.is_finite())
        .map(|x| (*x as f64).clamp(lo, hi))
}

/// `base` with TEB's eight parameters set from `v` (clamped to their ranges).
/// Non-finite entries keep `base`'s value.
pub fn teb_params_from(v: &[f32], base: &TebParams) -> TebParams {
    let mut p = base.clone();
    let get = |i| entry(&TEB_PARAMETERS, v, i);
    let fields: [&mut f64; 8] = [
        &mut p.max_vel_x,
        &mut p.max_vel_theta,
        &mut p.min_obstacle_dist,
        &mut p.inflation_dist,
        &mut p.weight_obstacle,
        &mut p.weight_optimaltime,
        &mut p.weight_inflation,
        &mut p.weight_kinematics_forward_drive,
    ];
    for (i, f) in fields.into_iter().enumerate() {
        if let Some(x) = get(i) {
            *f = x;
        }
    }
    p
}

/// The planner an APPLR policy drives: its parameters are set from the
/// policy's output before every plan, from the same base each time.
pub enum TunedPlanner {
    Dwa { planner: Dwa, base: DwaParams },
    Teb { planner: Box<Teb>, base: TebParams },
}

impl TunedPlanner {
    pub fn new(kind: PlannerKind, params: &PlannerParams) -> TunedPlanner {
        match kind {
            PlannerKind::Dwa => TunedPlanner::Dwa {
                planner: Dwa::new(params.dwa.clone()),
                base: params.dwa.clone(),
            },
            PlannerKind::Teb => TunedPlanner::Teb {
                planner: Box::new(Teb::new(params.teb.clone())),
                base: params.teb.clone(),
            },
        }
    }

    pub fn reset(&mut self) {
        match self {
            TunedPlanner::Dwa { planner, .. } => planner.reset(),
            TunedPlanner::Teb { planner, .. } => planner.reset(),
        }
    }

    /// Plan with the parameters `v` (APPLR's action).
    pub fn plan_with(&mut self, v: &[f32], input: &PlannerInput) -> PlanOutput {
        match self {
            TunedPlanner::Dwa { planner, base } => {
                planner.params = dwa_params_from(v, base);
                planner.plan(input)
            }
            TunedPlanner::Teb { planner, base } => {
                planner.params = teb_params_from(v, base);
                planner.plan(input)
            }
        }
    }
}

/// `base` with the eight parameters set from `v` (clamped to APPLR's ranges;
/// sample counts rounded). Non-finite entries keep `base`'s value.
pub fn dwa_params_from(v: &[f32], base: &DwaParams) -> DwaParams {
    let mut p = base.clone();
    let get = |i| entry(&APPLR_PARAMETERS, v, i);
    if let Some(x) = get(0) {
        // noetic also bounds |v| by max_vel_trans: APPLR's speed is both.
        p.max_vel_x = x;
        p.max_vel_trans = x;
    }
    if let Some(x) = get(1) {
        p.max_vel_theta = x;
    }
    if let Some(x) = get(2) {
        p.vx_samples = x.round() as usize;
    }
    if let Some(x) = get(3) {
        p.vth_samples = x.round() as usize;
    }
    if let Some(x) = get(4) {
        p.occdist_scale = x;
    }
    if let Some(x) = get(5) {
        p.path_distance_bias = x;
    }
    if let Some(x) = get(6) {
        p.goal_distance_bias = x;
    }
    if let Some(x) = get(7) {
        p.inflation_radius = x;
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameters_are_clamped_and_rounded() {
        let base = DwaParams::default();
        let p = dwa_params_from(&[5.0, 0.0, 7.4, 100.0, 0.5, 1.0, 1.2, f32::NAN], &base);
        assert_eq!(p.max_vel_x, 1.0);
        assert!((p.max_vel_theta - 0.314).abs() < 1e-12);
        assert_eq!(p.vx_samples, 7);
        assert_eq!(p.vth_samples, 40);
        assert_eq!(p.occdist_scale, 0.5);
        assert_eq!(p.path_distance_bias, 1.0);
        assert!((p.goal_distance_bias - 1.2).abs() < 1e-6);
        assert_eq!(p.inflation_radius, base.inflation_radius);
    }

    #[test]
    fn teb_parameters_are_clamped_and_keep_the_base_where_not_finite() {
        let base = TebParams::default();
        let v = [5.0, 0.0, 0.1, f32::NAN, 50.0, 1.0, 0.1, 1000.0];
        let p = teb_params_from(&v, &base);
        assert_eq!(p.max_vel_x, 1.0);
        assert_eq!(p.max_vel_theta, 0.3);
        assert!((p.min_obstacle_dist - 0.1).abs() < 1e-6);
        assert_eq!(p.inflation_dist, base.inflation_dist);
        assert_eq!(p.weight_obstacle, 50.0);
        assert_eq!(p.weight_kinematics_forward_drive, 100.0);
        // Everything APPLR does not tune stays the base's.
        assert_eq!(p.dt_ref, base.dt_ref);
        assert_eq!(p.max_number_classes, base.max_number_classes);
    }

    #[test]
    fn every_teb_range_is_valid_and_keeps_the_doors_passable() {
        // The widest setting of every range is a valid TEB configuration.
        let low: Vec<f32> = applr_low(PlannerKind::Teb);
        let high: Vec<f32> = applr_high(PlannerKind::Teb);
        for v in [&low, &high] {
            let p = teb_params_from(v, &TebParams::default());
            p.validate().expect("a valid TEB");
        }
        // The largest clearance still leaves room in a 0.9 m door.
        let max_clearance = TEB_PARAMETERS[2].2;
        assert!(0.45 - 0.22 - max_clearance > 0.0);
    }
}
