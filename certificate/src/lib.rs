//! Tether's certificate, in one sans-IO place that the server, the robot
//! agent and the evaluation call: what a robot may execute given a
//! learned policy's action, the expert's command and what the robot sees.
//!
//! Two bounds compose ([`Certifier::certify`]):
//! 1. **The trust region** ([`trust_region`]): the action is projected onto
//!    `{a : ||a - a_e|| <= eps_max} ∩ velocity box` (Theorem 1 made hard);
//!    without a radius (a method that certifies none) onto the box alone.
//! 2. **The safety layer** ([`shield`]): the command must be *safe*: held for
//!    one control period from the robot's velocity, then braked, the
//!    footprint stays off every point of the newest scan. When the
//!    projection is not safe, the served command is the safe point of
//!    {ball} ∩ box nearest the policy's action ([`ActStatus::Shielded`]); if
//!    the ball holds no safe command, the safe command of the box nearest
//!    a_e ([`ActStatus::ShieldedOutside`]: the safety bound wins over the
//!    distance bound, and says so); if nothing is safe, maximal braking
//!    ([`ActStatus::Brake`]). One exception to "nearest": when the nearest
//!    safe command would not drive on ([`STILL`]) where the policy asked to,
//!    and the expert's command moves the robot (drives or turns) safely, the
//!    expert's is served (a policy pressing into a wall would otherwise be
//!    held there for good, or turned back and forth in front of it).
//!
//! Every answer says which bound acted (its status) and why (its reason).
//! Without a shield the answer is the projection's, bit for bit.

pub mod shield;
pub mod trust_region;

pub use protocol::ActStatus;
#[cfg(feature = "cli")]
pub use shield::ShieldArgs;
pub use shield::{Obstacles, Region, Shield, ShieldConfig, ShieldError, Situation};
pub use trust_region::{Projection, ProjectionKind, RegionError, TrustRegion};

use protocol::VelocityLimits;

/// What the robot may execute, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Certified {
    pub action: [f64; 2],
    pub status: ActStatus,
    /// Empty for the policy's own or projected action; otherwise why.
    pub reason: String,
    /// ||action - a_e||.
    pub deviation: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CertifyError {
    /// No action is both executable and certified (the expert's command is
    /// farther than eps_max outside the velocity box).
    #[error("{0}")]
    Infeasible(String),
    #[error(transparent)]
    Shield(#[from] ShieldError),
    #[error("the safety layer is on but the request carries no scan")]
    NoSituation,
}

/// The certificate of one robot and model.
#[derive(Debug, Clone, PartialEq)]
pub struct Certifier {
    pub limits: VelocityLimits,
    /// The trust region, when the model certifies a radius.
    pub region: Option<TrustRegion>,
    pub shield: Option<Shield>,
}

/// Slower than this in both v (m/s) and w (rad/s), a command leaves the
/// robot where it is.
pub const STILL: [f64; 2] = [0.02, 0.1];

const UNPIN: &str = "the nearest safe command would not drive on, the expert's moves the robot safely: the expert's";

fn norm(a: [f64; 2], b: [f64; 2]) -> f64 {
    shield::hypot([a[0] - b[0], a[1] - b[1]])
}

impl Certifier {
    /// Inside `limits`, within `eps_max` of the expert when a radius is
    /// given, and safe when a shield is.
    pub fn new(
        limits: VelocityLimits,
        eps_max: Option<f64>,
        shield: Option<Shield>,
    ) -> Result<Certifier, RegionError> {
        if !limits.is_valid() {
            return Err(RegionError::EmptyBox {
                low: limits.low,
                high: limits.high,
            });
        }
        let region = eps_max.map(|e| TrustRegion::new(e, limits)).transpose()?;
        Ok(Certifier {
            limits,
            region,
            shield,
        })
    }

    /// The trust region's answer alone (the shield not consulted).
    pub fn project(&self, raw: [f64; 2], e: [f64; 2]) -> Result<Certified, CertifyError> {
        let finite = |a: [f64; 2]| a[0].is_finite() && a[1].is_finite();
        let Some(region) = &self.region else {
            // The box alone: a robot base's clipping.
            if !finite(e) && !finite(raw) {
                return Ok(Certified {
                    action: [0.0, 0.0],
                    status: ActStatus::Expert,
                    reason: "neither the policy's nor the expert's command is finite: stop".into(),
                    deviation: f64::NAN,
                });
            }
            let (from, status, reason) = if finite(raw) {
                (raw, ActStatus::Policy, String::new())
            } else {
                (
                    e,
                    ActStatus::Expert,
                    "the policy output is not finite".to_string(),
                )
            };
            let action = self.limits.clamp(from);
            let status = if status == ActStatus::Policy && action != raw {
                ActStatus::Projected
            } else {
                status
            };
            return Ok(Certified {
                action,
                status,
                reason,
                deviation: norm(action, e),
            });
        };
        let p = region.project(raw, e);
        let (status, reason) = match p.kind {
            ProjectionKind::Inside => (ActStatus::Policy, String::new()),
            ProjectionKind::Ball | ProjectionKind::BallAndBox => {
                (ActStatus::Projected, String::new())
            }
            ProjectionKind::Expert(r) => (ActStatus::Expert, r),
            ProjectionKind::Infeasible(r) => return Err(CertifyError::Infeasible(r)),
        };
        Ok(Certified {
            action: p.action,
            status,
            reason,
            deviation: p.deviation,
        })
    }

    /// The certified command for the policy's `raw` action and the expert's
    /// `e`, in `situation` (required when the shield is on): see the crate
    /// doc.
    pub fn certify(
        &self,
        raw: [f64; 2],
        e: [f64; 2],
        situation: Option<&Situation>,
    ) -> Result<Certified, CertifyError> {
        let mut obstacles = Obstacles::default();
        self.certify_with(raw, e, situation, &mut obstacles)
    }

    /// [`Certifier::certify`] with a buffer for the scan's points that is
    /// reused between calls.
    pub fn certify_with(
        &self,
        raw: [f64; 2],
        e: [f64; 2],
        situation: Option<&Situation>,
        obstacles: &mut Obstacles,
    ) -> Result<Certified, CertifyError> {
        let projected = self.project(raw, e)?;
        let Some(shield) = &self.shield else {
            return Ok(projected);
        };
        let situation = situation.ok_or(CertifyError::NoSituation)?;
        shield.obstacles_into(situation, &self.limits, obstacles)?;
        let v0 = situation.velocity;
        if projected.deviation.is_nan() {
            // Nothing finite to start from: the stop, safe or not.
            return Ok(self.brake(e, projected.reason));
        }
        if shield.is_safe(obstacles, v0, projected.action) {
            return Ok(projected);
        }
        obstacles.nearest_first();
        let obstacles = &*obstacles;
        let finite = raw[0].is_finite() && raw[1].is_finite();
        let target = if finite && projected.status != ActStatus::Expert {
            raw
        } else {
            projected.action
        };
        let why = |what: &str| {
            let before = if projected.reason.is_empty() {
                String::new()
            } else {
                format!("{}; ", projected.reason)
            };
            format!(
                "{before}({:.3}, {:.3}) would not keep the footprint and its margin (up to {} m) off the scan: {what}",
                projected.action[0], projected.action[1], shield.cfg.margin
            )
        };
        let done = |action: [f64; 2], status: ActStatus, reason: String| Certified {
            action,
            status,
            reason,
            deviation: norm(action, e),
        };
        let in_box = self.limits.clamp(e);
        // The nearest safe command would not drive on where the policy asked
        // to, and the expert's moves the robot (drives or turns) safely: the
        // expert's. A policy pressing on into a wall is otherwise held in
        // front of it for good, or turned back and forth there (move_base
        // hands a stuck controller to its recoveries likewise).
        let still = |a: [f64; 2]| a[0].abs() < STILL[0] && a[1].abs() < STILL[1];
        let pinned = |a: [f64; 2]| {
            a[0].abs() < STILL[0]
                && target[0].abs() >= STILL[0]
                && !still(in_box)
                && shield.is_safe(obstacles, v0, in_box)
        };
        if let Some(region) = &self.region {
            let ball = Region::Ball {
                region: region.clone(),
                centre: e,
            };
            if let Some(a) = shield.nearest_safe(obstacles, v0, target, &ball) {
                if pinned(a) {
                    return Ok(done(in_box, ActStatus::Shielded, why(UNPIN)));
                }
                return Ok(done(
                    a,
                    ActStatus::Shielded,
                    why("the nearest safe command within eps_max"),
                ));
            }
            if let Some(a) = shield.nearest_safe(obstacles, v0, in_box, &Region::Box(self.limits)) {
                return Ok(done(
                    a,
                    ActStatus::ShieldedOutside,
                    why(
                        "no command within eps_max of the expert is safe: the safe command nearest the expert's",
                    ),
                ));
            }
        } else if let Some(a) =
            shield.nearest_safe(obstacles, v0, target, &Region::Box(self.limits))
        {
            if pinned(a) {
                return Ok(done(in_box, ActStatus::Shielded, why(UNPIN)));
            }
            return Ok(done(
                a,
                ActStatus::Shielded,
                why("the nearest safe command"),
            ));
        }
        Ok(self.brake(e, why("no command is safe: braking")))
    }

    /// Maximal braking: the stop command, which the base tracks at its limits.
    fn brake(&self, e: [f64; 2], reason: String) -> Certified {
        let action = self.limits.clamp([0.0, 0.0]);
        Certified {
            action,
            status: ActStatus::Brake,
            reason,
            deviation: norm(action, e),
        }
    }
}

/// Hand-made scans for the tests.
#[cfg(test)]
pub(crate) mod scenes {
    use crate::shield::{cross, dot, sub};

    const BEAMS: usize = 720;
    const RANGE_MAX: f64 = 3.5;

    /// The scan a sensor at the origin (facing +x) takes of segments and
    /// discs: exact ray casts, no return = RANGE_MAX.
    pub fn scan(segments: &[([f64; 2], [f64; 2])], discs: &[([f64; 2], f64)]) -> Vec<f32> {
        (0..BEAMS)
            .map(|i| {
                let (s, c) = protocol::observation::beam_angle(i, BEAMS).sin_cos();
                let d = [c, s];
                let mut best = RANGE_MAX;
                for &(a, b) in segments {
                    // o + t d = a + u (b - a)
                    let e = sub(b, a);
                    let den = cross(d, e);
                    if den.abs() < 1e-12 {
                        continue;
                    }
                    let t = cross(a, e) / den;
                    let u = cross(a, d) / den;
                    if t >= 0.0 && (0.0..=1.0).contains(&u) {
                        best = best.min(t);
                    }
                }
                for &(c0, r) in discs {
                    let b = dot(c0, d);
                    let disc = b * b - (dot(c0, c0) - r * r);
                    if disc >= 0.0 {
                        let t = b - disc.sqrt();
                        if t >= 0.0 {
                            best = best.min(t);
                        }
                    }
                }
                best as f32
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenes::scan;
    use proptest::prelude::*;

    fn shield() -> Shield {
        Shield::new(
            protocol::RobotBody::PAPER,
            ShieldConfig::default(),
            0.5,
            720,
            3.5,
        )
        .unwrap()
    }

    fn certifier(shield: Option<Shield>) -> Certifier {
        Certifier::new(VelocityLimits::PAPER, Some(1.0), shield).unwrap()
    }

    #[test]
    fn a_policy_pushing_into_a_wall_is_braked_with_the_status_saying_so() {
        let c = certifier(Some(shield()));
        // A wall 0.3 m ahead at 0.5 m/s; the expert turns in place, the
        // policy pushes on at full speed: the nearest safe command is all
        // but the stop.
        let wall = scan(&[([0.3, -3.0], [0.3, 3.0])], &[]);
        let s = Situation::new(&wall, [0.5, 0.0]);
        let r = c.certify([1.0, 0.0], [0.0, 1.0], Some(&s)).unwrap();
        assert_eq!(r.status, ActStatus::Shielded, "{r:?}");
        assert!(r.action[0] < 0.05, "{r:?}");
        assert!(r.reason.contains("nearest safe"), "{}", r.reason);
        // 0.26 m ahead not even braking is safe: the brake, said so.
        let wall = scan(&[([0.26, -3.0], [0.26, 3.0])], &[]);
        let s = Situation::new(&wall, [0.5, 0.0]);
        let r = c.certify([1.0, 0.0], [0.0, 1.0], Some(&s)).unwrap();
        assert_eq!(r.status, ActStatus::Brake, "{r:?}");
        assert_eq!(r.action, [0.0, 0.0]);
        assert!(r.reason.contains("braking"), "{}", r.reason);
        // Without the layer, the trust region alone lets it through.
        let r = certifier(None)
            .certify([1.0, 0.0], [0.5, 0.0], Some(&s))
            .unwrap();
        assert_eq!((r.status, r.action), (ActStatus::Policy, [1.0, 0.0]));
    }

    #[test]
    fn the_ball_without_a_safe_command_gives_the_safe_command_nearest_the_expert() {
        let c = Certifier::new(VelocityLimits::PAPER, Some(0.2), Some(shield())).unwrap();
        // Stopped 0.5 m from a wall ahead; expert and policy both drive on
        // at 0.9 m/s: every command within 0.2 of it reaches the wall.
        let wall = scan(&[([0.5, -3.0], [0.5, 3.0])], &[]);
        let s = Situation::new(&wall, [0.0, 0.0]);
        let r = c.certify([1.0, 0.0], [0.9, 0.0], Some(&s)).unwrap();
        assert_eq!(r.status, ActStatus::ShieldedOutside, "{r:?}");
        assert!(r.deviation > 0.2);
        let sh = shield();
        let obs = sh.obstacles(&s, &VelocityLimits::PAPER).unwrap();
        assert!(sh.is_safe(&obs, [0.0, 0.0], r.action));
        // Slower, not turned away: the nearest safe command to (0.9, 0).
        assert!(r.action[0] > 0.0 && r.action[0] < 0.7, "{:?}", r.action);
    }

    #[test]
    fn a_policy_pinning_the_robot_to_a_wall_gives_way_to_the_expert() {
        // Stopped 0.23 m from a wall ahead; the policy presses on, the
        // expert backs away.
        let wall = scan(&[([0.23, -3.0], [0.23, 3.0])], &[]);
        let s = Situation::new(&wall, [0.0, 0.0]);
        let sh = shield();
        let obs = sh.obstacles(&s, &VelocityLimits::PAPER).unwrap();
        let expert = [-0.2, 0.0];
        assert!(sh.is_safe(&obs, [0.0, 0.0], expert));
        assert!(!sh.is_safe(&obs, [0.0, 0.0], [0.5, 0.0]));
        for c in [
            certifier(Some(sh.clone())),
            Certifier::new(VelocityLimits::PAPER, None, Some(sh.clone())).unwrap(),
        ] {
            let r = c.certify([0.5, 0.0], expert, Some(&s)).unwrap();
            assert_eq!((r.status, r.action), (ActStatus::Shielded, expert), "{r:?}");
            assert!(r.reason.contains("not drive on"), "{}", r.reason);
        }
        // An expert turning in place moves the robot on too; one that
        // stands still does not: then the nearest safe command.
        let r = certifier(Some(sh.clone()))
            .certify([0.5, 0.0], [0.0, 0.5], Some(&s))
            .unwrap();
        assert_eq!((r.status, r.action), (ActStatus::Shielded, [0.0, 0.5]));
        let r = certifier(Some(sh))
            .certify([0.5, 0.0], [0.0, 0.05], Some(&s))
            .unwrap();
        assert_eq!(r.status, ActStatus::Shielded);
        assert!(
            r.action[0].abs() < STILL[0] && !r.reason.contains("not drive on"),
            "{r:?}"
        );
    }

    #[test]
    fn a_safe_projection_is_the_trust_regions_answer() {
        let free = vec![3.5f32; 720];
        let s = Situation::new(&free, [0.5, 0.0]);
        let on = certifier(Some(shield()));
        let off = certifier(None);
        for (raw, e) in [([0.9, 0.2], [0.5, 0.0]), ([3.0, 2.0], [0.6, 0.1])] {
            assert_eq!(
                on.certify(raw, e, Some(&s)).unwrap(),
                off.certify(raw, e, None).unwrap()
            );
        }
        assert_eq!(
            on.certify([0.5, 0.0], [0.5, 0.0], None),
            Err(CertifyError::NoSituation)
        );
        let short = vec![3.5f32; 719];
        assert!(matches!(
            on.certify(
                [0.5, 0.0],
                [0.5, 0.0],
                Some(&Situation::new(&short, [0.0, 0.0]))
            ),
            Err(CertifyError::Shield(ShieldError::ScanSize { got: 719, .. }))
        ));
    }

    fn value() -> impl Strategy<Value = f64> {
        prop_oneof![
            8 => -2.0f64..2.0,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(1e300),
        ]
    }

    proptest! {
        /// Without the layer, the certificate is the projection, bit for bit.
        #[test]
        fn without_the_layer_the_answer_is_the_projections(
            raw in (value(), value()),
            e in (-0.2f64..=1.0, -1.5f64..=1.5),
        ) {
            let c = certifier(None);
            let tr = TrustRegion::new(1.0, VelocityLimits::PAPER).unwrap();
            let (raw, e) = ([raw.0, raw.1], [e.0, e.1]);
            let p = tr.project(raw, e);
            let r = c.certify(raw, e, None).unwrap();
            prop_assert_eq!(r.action, p.action);
            prop_assert!(r.deviation == p.deviation || (r.deviation.is_nan() && p.deviation.is_nan()));
        }

        /// Whatever the policy says and whatever the scan holds, the answer
        /// is in the box, safe unless it is the brake, and within eps_max of
        /// the expert unless the layer says it had to leave.
        #[test]
        fn every_answer_is_safe_or_braking(
            discs in prop::collection::vec(((-1.5f64..1.5, -1.5f64..1.5), 0.05f64..0.5), 0..5),
            v0 in (-0.2f64..1.0, -1.5f64..1.5),
            raw in (value(), value()),
            e in (-0.2f64..=1.0, -1.5f64..=1.5),
        ) {
            let sh = shield();
            let c = certifier(Some(sh.clone()));
            let ds: Vec<([f64; 2], f64)> = discs.iter().map(|((x, y), r)| ([*x, *y], *r)).collect();
            let ranges = scan(&[], &ds);
            let v0 = [v0.0, v0.1];
            let s = Situation::new(&ranges, v0);
            let (raw, e) = ([raw.0, raw.1], [e.0, e.1]);
            let r = c.certify(raw, e, Some(&s)).unwrap();
            prop_assert!(VelocityLimits::PAPER.contains(r.action, 0.0), "{:?}", r);
            let obs = sh.obstacles(&s, &VelocityLimits::PAPER).unwrap();
            // Safe, or a braking (v = 0) safe but for the slack a new scan's
            // sampling is allowed; the brake itself when nothing is.
            if r.status != ActStatus::Brake {
                let braking = r.action[0] == 0.0
                    && sh.keeps(&obs, v0, r.action, shield::EMERGENCY_SLACK);
                prop_assert!(sh.is_safe(&obs, v0, r.action) || braking, "{:?}", r);
            }
            if !matches!(r.status, ActStatus::ShieldedOutside | ActStatus::Brake) {
                prop_assert!(r.deviation <= 1.0 + 1e-9, "{:?}", r);
            }
        }
    }
}
