//! APPLR's action space (Xu et al., "APPLR: Adaptive Planner Parameter Learning
//! from Reinforcement", ICRA 2021): the eight DWA parameters its policy sets every
//! step, with its ranges. Two ranges are cut at this robot's velocity limits
//! (APPLR's Jackal reaches 2 m/s and 3.14 rad/s; ours 1.0 m/s and 1.5 rad/s).
//! pdist_scale and gdist_scale are dwa_local_planner's path_distance_bias and
//! goal_distance_bias (costs per metre, as ROS scales them by the resolution).

use super::dwa::DwaParams;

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

pub fn applr_low() -> Vec<f32> {
    APPLR_PARAMETERS.iter().map(|p| p.1 as f32).collect()
}

pub fn applr_high() -> Vec<f32> {
    APPLR_PARAMETERS.iter().map(|p| p.2 as f32).collect()
}

/// `base` with the eight parameters set from `v` (clamped to APPLR's ranges;
/// sample counts rounded). Non-finite entries keep `base`'s value.
pub fn dwa_params_from(v: &[f32], base: &DwaParams) -> DwaParams {
    let mut p = base.clone();
    let get = |i: usize| -> Option<f64> {
        let (_, lo, hi) = APPLR_PARAMETERS[i];
        v.get(i)
            .filter(|x| x.is_finite())
            .map(|x| (*x as f64).clamp(lo, hi))
    };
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
}
