//! Differential-drive robot and its LiDAR.

use planners::geometry::{StaticScene, V2, v2};
pub use planners::kinematics::{LidarConfig, Pose2, RobotConfig, Twist};

#[derive(Debug, Clone)]
pub struct Robot {
    pub pose: Pose2,
    pub vel: Twist,
}

impl Robot {
    /// Track `cmd` under the acceleration limits for `dt`, then move along the arc.
    pub fn integrate(&mut self, cfg: &RobotConfig, cmd: Twist, dt: f64) {
        cfg.drive(&mut self.pose, &mut self.vel, cmd, dt);
    }
}

/// The scanner's imperfections on a cast scan, in this order: Gaussian range
/// noise on each return (`noise_std`, clamped to [0, max_range]), dropouts
/// (`dropout_prob`: the beam reads max_range, as one that hit nothing) and
/// spurious short returns (`spurious_prob`: uniform in [0,
/// spurious_max_range)). Each draws from `rng` only when it is on, so a
/// scanner without them casts exactly the scan it always did.
pub fn perturb_scan(cfg: &LidarConfig, scan: &mut [f32], rng: &mut impl rand::Rng) {
    use rand_distr::Distribution;
    let max = cfg.max_range as f32;
    if cfg.noise_std > 0.0 {
        let noise = rand_distr::Normal::new(0.0, cfg.noise_std).expect("noise_std > 0");
        for r in scan.iter_mut() {
            if *r < max {
                *r = (*r + noise.sample(rng) as f32).clamp(0.0, max);
            }
        }
    }
    if cfg.dropout_prob > 0.0 {
        for r in scan.iter_mut() {
            if rng.random_bool(cfg.dropout_prob) {
                *r = max;
            }
        }
    }
    if cfg.spurious_prob > 0.0 {
        let top = cfg.spurious_max_range.min(cfg.max_range);
        for r in scan.iter_mut() {
            if rng.random_bool(cfg.spurious_prob) {
                *r = rng.random_range(0.0..top) as f32;
            }
        }
    }
}

/// A disc the LiDAR sees besides the static scene (a pedestrian).
#[derive(Debug, Clone, Copy)]
pub struct Disc {
    pub center: V2,
    pub radius: f64,
}

/// Cast the scan from `pose` into `out` (ranges, no hit = max_range).
pub fn cast_scan(
    cfg: &LidarConfig,
    scene: &StaticScene,
    discs: &[Disc],
    pose: &Pose2,
    out: &mut [f32],
) {
    let origin = pose.pos();
    let n = cfg.beams;
    let max = cfg.max_range;
    // Beam directions by rotating the first one by a constant step (one sin/cos per scan).
    let (ds, dc) = (std::f64::consts::TAU / n as f64).sin_cos();
    let (mut s, mut c) = (pose.theta + cfg.beam_angle(0)).sin_cos();
    for (i, r) in out.iter_mut().enumerate().take(n) {
        if i % 90 == 0 {
            // Re-anchor now and then so rounding cannot accumulate.
            (s, c) = (pose.theta + cfg.beam_angle(i)).sin_cos();
        }
        *r = scene.cast_ray(origin, v2(c, s), max) as f32;
        (s, c) = (s * dc + c * ds, c * dc - s * ds);
    }
    // Discs: only the beams inside each disc's angular span are tested.
    let step = std::f64::consts::TAU / n as f64;
    for d in discs {
        let rel = d.center - origin;
        let dist = rel.length();
        if dist - d.radius >= max {
            continue;
        }
        let bearing = rel.y.atan2(rel.x) - pose.theta;
        let half = if dist > d.radius {
            (d.radius / dist).asin()
        } else {
            std::f64::consts::PI
        };
        let lo = ((bearing - half + std::f64::consts::PI) / step).floor() as i64;
        let hi = ((bearing + half + std::f64::consts::PI) / step).ceil() as i64;
        let (lo, hi) = if hi - lo >= n as i64 {
            (0, n as i64 - 1)
        } else {
            (lo, hi)
        };
        for k in lo..=hi {
            let i = k.rem_euclid(n as i64) as usize;
            let a = pose.theta + cfg.beam_angle(i);
            let dir = v2(a.cos(), a.sin());
            if let Some(t) = ray_disc(origin, dir, d.center, d.radius)
                && (t as f32) < out[i]
            {
                out[i] = t as f32;
            }
        }
    }
}

/// Cast a scanner's fan from `pose` into `out` (one range per beam of
/// `fan`, no hit = `max_range`): beam j points at `pose.theta +
/// fan.angle(j)`. The observation's own 360° scan is [`cast_scan`]'s.
pub fn cast_fan(
    fan: &protocol::scan::ScanGeometry,
    max_range: f64,
    scene: &StaticScene,
    discs: &[Disc],
    pose: &Pose2,
    out: &mut [f32],
) {
    use std::f64::consts::TAU;
    let origin = pose.pos();
    let dir = |j: usize| {
        let a = pose.theta + fan.angle(j);
        v2(a.cos(), a.sin())
    };
    for (j, r) in out.iter_mut().enumerate() {
        *r = scene.cast_ray(origin, dir(j), max_range) as f32;
    }
    let n = out.len() as i64;
    let step = fan.angle_increment as f64;
    if step == 0.0 {
        for d in discs {
            if let Some(t) = ray_disc(origin, dir(0), d.center, d.radius)
                && (t as f32) < out[0]
            {
                out[0] = t as f32;
            }
        }
        return;
    }
    // Discs: only the beams inside each disc's angular span are tested. The
    // span is measured from the first beam, as it is and a turn either way,
    // so a disc across the fan's start (from either side) is found.
    for d in discs {
        let rel = d.center - origin;
        let dist = rel.length();
        if dist - d.radius >= max_range {
            continue;
        }
        let bearing = (rel.y.atan2(rel.x) - pose.theta - fan.angle_min as f64).rem_euclid(TAU);
        let half = if dist > d.radius {
            (d.radius / dist).asin()
        } else {
            std::f64::consts::PI
        };
        for centre in [bearing - TAU, bearing, bearing + TAU] {
            let (a, b) = ((centre - half) / step, (centre + half) / step);
            let (lo, hi) = (a.min(b).floor() as i64, a.max(b).ceil() as i64);
            for j in lo.max(0)..=hi.min(n - 1) {
                let j = j as usize;
                if let Some(t) = ray_disc(origin, dir(j), d.center, d.radius)
                    && (t as f32) < out[j]
                {
                    out[j] = t as f32;
                }
            }
        }
    }
}

/// First intersection of a unit ray with a disc (0 if the origin is inside).
pub fn ray_disc(o: V2, dir: V2, c: V2, r: f64) -> Option<f64> {
    let oc = o - c;
    let b = oc.dot(dir);
    let cc = oc.length_squared() - r * r;
    if cc <= 0.0 {
        return Some(0.0);
    }
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    if t >= 0.0 { Some(t) } else { None }
}

#[cfg(test)]
mod tests {
    use super::*;
    use planners::geometry::StaticShape;

    /// A 4 m x 4 m box room centred on the origin, walls 0.1 m thick.
    fn square_room() -> StaticScene {
        let t = 0.1;
        let shapes = vec![
            StaticShape::rect(v2(0.0, 2.0 + t / 2.0), v2(3.0, t / 2.0), 0.0),
            StaticShape::rect(v2(0.0, -2.0 - t / 2.0), v2(3.0, t / 2.0), 0.0),
            StaticShape::rect(v2(2.0 + t / 2.0, 0.0), v2(t / 2.0, 3.0), 0.0),
            StaticShape::rect(v2(-2.0 - t / 2.0, 0.0), v2(t / 2.0, 3.0), 0.0),
        ];
        StaticScene::new(shapes, v2(-4.0, -4.0), v2(4.0, 4.0))
    }

    /// A 4 m x 4 m box room centred on the robot: each beam's range is the
    /// distance to the inner wall face along that beam, max range where it is beyond.
    #[test]
    fn lidar_in_a_square_room_matches_geometry() {
        let scene = square_room();
        let cfg = LidarConfig::default();
        let pose = Pose2::new(0.0, 0.0, 0.3);
        let person = Disc {
            center: v2(1.0, 0.0),
            radius: 0.3,
        };
        let mut out = vec![0f32; cfg.beams];
        cast_scan(&cfg, &scene, &[person], &pose, &mut out);
        for (i, r) in out.iter().enumerate() {
            let a = pose.theta + cfg.beam_angle(i);
            let (c, s) = (a.cos(), a.sin());
            let wall = (2.0 / c.abs().max(1e-12)).min(2.0 / s.abs().max(1e-12));
            let mut expect = wall.min(cfg.max_range);
            if let Some(tp) = ray_disc(V2::ZERO, v2(c, s), person.center, person.radius) {
                expect = expect.min(tp);
            }
            assert!(
                (*r as f64 - expect).abs() < 1e-5,
                "beam {i}: {r} vs {expect}"
            );
        }
        // The beam pointing straight at the person (world angle 0) reads 0.7 m.
        let i0 = ((0.0 - pose.theta + std::f64::consts::PI) / (std::f64::consts::TAU / 720.0))
            .round() as usize;
        assert!((out[i0] - 0.7).abs() < 0.01, "{}", out[i0]);
    }

    /// A fan's ranges are each beam's own ray against the walls and every
    /// person, wherever the person stands relative to the fan's start.
    #[test]
    fn a_fan_casts_each_beam_against_walls_and_people() {
        let scene = square_room();
        let pose = Pose2::new(0.1, -0.2, 2.5);
        // People ahead, beside, behind (outside a 270° fan), across the
        // fan's start from either side (the start is straight behind, world
        // angle 2.5 - pi), and, alone, one the LiDAR is inside of.
        let disc = |x: f64, y: f64| Disc {
            center: v2(x, y),
            radius: 0.25,
        };
        let behind = 2.5 - std::f64::consts::PI;
        let across = |offset: f64| {
            let a = behind + offset;
            disc(0.1 + 0.8 * a.cos(), -0.2 + 0.8 * a.sin())
        };
        let crowds = [
            vec![
                disc(1.2, -0.1),
                disc(-0.3, 1.1),
                disc(-1.0, -1.2),
                disc(0.4, 0.3),
                across(0.1),
                across(-0.1),
            ],
            vec![disc(0.2, -0.1)],
        ];
        for people in &crowds {
            for (fov, beams) in [(270f64, 1440), (360.0, 721), (359.0, 720), (90.0, 3)] {
                let fan = protocol::scan::ScanGeometry::fan(fov.to_radians(), beams, 0.0, 3.5);
                let mut out = vec![0f32; beams];
                cast_fan(&fan, 3.5, &scene, people, &pose, &mut out);
                for (j, r) in out.iter().enumerate() {
                    let a = pose.theta + fan.angle(j);
                    let dir = v2(a.cos(), a.sin());
                    let mut want = scene.cast_ray(pose.pos(), dir, 3.5);
                    for p in people {
                        if let Some(tp) = ray_disc(pose.pos(), dir, p.center, p.radius) {
                            want = want.min(tp);
                        }
                    }
                    assert_eq!(*r, want as f32, "fov {fov}, beam {j}");
                }
            }
        }
    }

    /// The simulated robot is the one the server's box and safety layer and
    /// the agent assume by default.
    #[test]
    fn the_default_robot_is_the_protocols() {
        let r = RobotConfig::default();
        assert_eq!(r.limits(), protocol::VelocityLimits::PAPER);
        assert_eq!(r.body(), protocol::RobotBody::PAPER);
    }

    #[test]
    fn integrate_respects_acceleration_and_limits() {
        let cfg = RobotConfig::default();
        let mut r = Robot {
            pose: Pose2::default(),
            vel: Twist::ZERO,
        };
        r.integrate(&cfg, Twist::new(5.0, 0.0), 0.05);
        assert!((r.vel.v - cfg.acc_v * 0.05).abs() < 1e-12);
        for _ in 0..100 {
            r.integrate(&cfg, Twist::new(5.0, 9.0), 0.05);
        }
        assert_eq!(r.vel.v, cfg.max_v);
        assert_eq!(r.vel.w, cfg.max_w);
    }
}
