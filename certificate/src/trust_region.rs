//! The certified trust region enforced at inference (Theorem 1 made hard):
//! the served action is the Euclidean projection of the policy's action onto
//! `{a : ||a - a_e||_2 <= eps_max} ∩ [low, high]`.
//!
//! The projection onto the ball alone, `a_e + (a - a_e) min(1, eps / ||a - a_e||)`,
//! is the answer whenever it lies in the box (it is then feasible and no
//! feasible point of the smaller set can be closer). Otherwise the box binds
//! and the problem is a small SOCP. In two dimensions its solution is one of
//! a few points, found in closed form ([`TrustRegion::ball_and_box`]): the
//! optimum has a box side active (else it would be the ball's projection), so
//! it is the projection onto that side's line, a point where the circle meets
//! the line, or a corner; the nearest feasible candidate is the optimum. This
//! is hand-written because the conic solver, clarabel
//! ([`TrustRegion::solve`]), takes ~50 µs for it on the act path, against well
//! under 1 µs here; clarabel stays the reference it is tested against (the
//! same point to 1e-4, clarabel's tolerance, on random problems) and timed
//! beside it (`server bench-projection`). Whatever
//! either returns is pulled back into the ball and the box (when a_e is inside
//! the box, clamping never leaves the ball), so the bound holds exactly, not
//! to a tolerance.
//!
//! An expert action outside the velocity box is answered with that action
//! clamped into the box (what the robot can execute), marked as the
//! expert's, with its reason, when the clamped action is within eps_max of
//! it; farther out no action is certified and executable, and the projection
//! says so (`Infeasible`: the server replies with an error). A non-finite
//! expert action is a stop.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use protocol::VelocityLimits;

#[derive(Debug, Clone, PartialEq)]
pub struct TrustRegion {
    pub eps_max: f64,
    pub low: [f64; 2],
    pub high: [f64; 2],
}

#[derive(Debug, Clone, PartialEq)]
pub enum ProjectionKind {
    /// The policy's action was already inside.
    Inside,
    /// Projected onto the ball (the box did not bind).
    Ball,
    /// Projected onto ball ∩ box: the box binds.
    BallAndBox,
    /// The expert's action, with the reason.
    Expert(String),
    /// No action is both executable and certified: the expert's action is
    /// farther than eps_max outside the velocity box. The caller answers
    /// with an error (the robot falls back to its own clamped expert).
    Infeasible(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    pub action: [f64; 2],
    pub kind: ProjectionKind,
    /// ||action - a_e||
    pub deviation: f64,
}

impl Projection {
    pub fn active(&self) -> bool {
        !matches!(self.kind, ProjectionKind::Inside)
    }
}

fn norm(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A trust region that certifies nothing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegionError {
    #[error("eps_max must be > 0, got {0}")]
    Radius(f64),
    #[error("empty velocity box {low:?}..{high:?}")]
    EmptyBox { low: [f64; 2], high: [f64; 2] },
}

impl TrustRegion {
    /// The ball of radius `eps_max` around each expert action, inside `limits`.
    pub fn new(eps_max: f64, limits: VelocityLimits) -> Result<Self, RegionError> {
        if !(eps_max.is_finite() && eps_max > 0.0) {
            return Err(RegionError::Radius(eps_max));
        }
        let VelocityLimits { low, high } = limits;
        if !limits.is_valid() {
            return Err(RegionError::EmptyBox { low, high });
        }
        Ok(TrustRegion { eps_max, low, high })
    }

    fn in_box(&self, a: [f64; 2]) -> bool {
        (0..2).all(|i| a[i] >= self.low[i] && a[i] <= self.high[i])
    }

    fn clamp(&self, a: [f64; 2]) -> [f64; 2] {
        [
            a[0].clamp(self.low[0], self.high[0]),
            a[1].clamp(self.low[1], self.high[1]),
        ]
    }

    fn expert(&self, e: [f64; 2], why: &str) -> Projection {
        Projection {
            action: e,
            kind: ProjectionKind::Expert(why.to_string()),
            deviation: 0.0,
        }
    }

    /// The certified action for policy output `raw` and expert action `e`.
    pub fn project(&self, raw: [f64; 2], e: [f64; 2]) -> Projection {
        if !(e[0].is_finite() && e[1].is_finite()) {
            // No certificate without a centre; the caller must not execute this.
            return Projection {
                action: [0.0, 0.0],
                kind: ProjectionKind::Expert("the expert action is not finite: stop".into()),
                deviation: f64::NAN,
            };
        }
        if !self.in_box(e) {
            // The robot cannot execute it: the nearest command it can, when
            // that is still within eps_max of the expert.
            let c = self.clamp(e);
            let d = norm(c, e);
            let what = format!(
                "the expert action ({:.3}, {:.3}) is outside the velocity limits",
                e[0], e[1]
            );
            return Projection {
                action: c,
                deviation: d,
                kind: if d <= self.eps_max {
                    ProjectionKind::Expert(format!("{what}: clamped"))
                } else {
                    ProjectionKind::Infeasible(format!(
                        "{what} by {d:.3}, more than eps_max {}: no certified action exists",
                        self.eps_max
                    ))
                },
            };
        }
        if !(raw[0].is_finite() && raw[1].is_finite()) {
            return self.expert(e, "the policy output is not finite");
        }
        let d = norm(raw, e);
        if d <= self.eps_max && self.in_box(raw) {
            return Projection {
                action: raw,
                kind: ProjectionKind::Inside,
                deviation: d,
            };
        }
        let s = if d > self.eps_max {
            self.eps_max / d
        } else {
            1.0
        };
        let ball = [e[0] + (raw[0] - e[0]) * s, e[1] + (raw[1] - e[1]) * s];
        if self.in_box(ball) {
            return Projection {
                action: ball,
                deviation: norm(ball, e),
                kind: ProjectionKind::Ball,
            };
        }
        match self.ball_and_box(raw, e) {
            Some(x) => {
                let x = self.certify(x, e);
                Projection {
                    action: x,
                    deviation: norm(x, e),
                    kind: ProjectionKind::BallAndBox,
                }
            }
            None => self.expert(e, "no point of the trust region was found"),
        }
    }

    /// argmin ||x - p|| over ||x - e|| <= eps, low <= x <= high, for `e` in
    /// the box and finite `p` outside the region: the nearest feasible point
    /// among the candidates where a box side is active (see the module doc).
    /// The region is non-empty (it holds `e`), so its projection exists and is
    /// a candidate; a feasibility slack of 1e-12 absorbs rounding, and None
    /// would mean a broken invariant, answered with the expert's action.
    pub fn ball_and_box(&self, p: [f64; 2], e: [f64; 2]) -> Option<[f64; 2]> {
        let eps = self.eps_max;
        let slack = 1e-12 * (1.0 + eps);
        let feasible = |x: [f64; 2]| {
            norm(x, e) <= eps + slack
                && (0..2).all(|i| x[i] >= self.low[i] - slack && x[i] <= self.high[i] + slack)
        };
        let mut best: Option<([f64; 2], f64)> = None;
        let mut consider = |x: [f64; 2]| {
            let d = norm(x, p);
            if feasible(x) && best.is_none_or(|(_, b)| d < b) {
                best = Some((x, d));
            }
        };
        for i in 0..2 {
            let j = 1 - i;
            for c in [self.low[i], self.high[i]] {
                let at = |xj: f64| {
                    let mut x = [0.0; 2];
                    x[i] = c;
                    x[j] = xj;
                    x
                };
                // Only this side active: the projection onto its line.
                consider(at(p[j]));
                // This side and the circle: where the circle meets the line.
                let r2 = eps * eps - (c - e[i]) * (c - e[i]);
                if r2 >= 0.0 {
                    let r = r2.sqrt();
                    consider(at(e[j] - r));
                    consider(at(e[j] + r));
                }
                // Two sides: the corners, each once (from the first axis).
                if i == 0 {
                    consider(at(self.low[j]));
                    consider(at(self.high[j]));
                }
            }
        }
        best.map(|(x, _)| x)
    }

    /// Pull a near-feasible point into the ball, then into the box (e is in the box).
    fn certify(&self, x: [f64; 2], e: [f64; 2]) -> [f64; 2] {
        let d = norm(x, e);
        let x = if d > self.eps_max {
            let s = self.eps_max / d * (1.0 - 1e-12);
            [e[0] + (x[0] - e[0]) * s, e[1] + (x[1] - e[1]) * s]
        } else {
            x
        };
        self.clamp(x)
    }

    /// The same problem as [`TrustRegion::ball_and_box`] handed to clarabel,
    /// the closed form's reference:
    /// min ||x - p||^2 s.t. ||x - e|| <= eps, low <= x <= high:
    /// P = 2I, q = -2p; rows [I; -I] x <= [high; -low] (nonnegative cone of 4) and
    /// (eps, x - e) in the second-order cone of 3 (s = b - A x).
    pub fn solve(&self, p: [f64; 2], e: [f64; 2]) -> Option<[f64; 2]> {
        let pm = CscMatrix::new(2, 2, vec![0, 1, 2], vec![0, 1], vec![2.0, 2.0]);
        let q = [-2.0 * p[0], -2.0 * p[1]];
        // A (7 x 2), column-major: column 0 has rows 0 (1), 2 (-1), 5 (-1);
        // column 1 has rows 1 (1), 3 (-1), 6 (-1).
        let a = CscMatrix::new(
            7,
            2,
            vec![0, 3, 6],
            vec![0, 2, 5, 1, 3, 6],
            vec![1.0, -1.0, -1.0, 1.0, -1.0, -1.0],
        );
        let b = [
            self.high[0],
            self.high[1],
            -self.low[0],
            -self.low[1],
            self.eps_max,
            -e[0],
            -e[1],
        ];
        let cones = [
            SupportedConeT::NonnegativeConeT(4),
            SupportedConeT::SecondOrderConeT(3),
        ];
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .build()
            .ok()?;
        let mut solver = DefaultSolver::new(&pm, &q, &a, &b, &cones, settings).ok()?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                let x = [solver.solution.x[0], solver.solution.x[1]];
                (x[0].is_finite() && x[1].is_finite()).then_some(x)
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn region() -> TrustRegion {
        TrustRegion::new(0.5, VelocityLimits::PAPER).unwrap()
    }

    #[test]
    fn closed_form_matches_clarabel_where_the_box_is_inactive() {
        let tr = region();
        for (raw, e) in [
            ([0.9, 1.0], [0.3, 0.0]),
            ([0.0, -1.4], [0.4, -0.5]),
            ([-0.1, 0.9], [0.2, 0.2]),
        ] {
            let p = tr.project(raw, e);
            assert_eq!(p.kind, ProjectionKind::Ball, "{raw:?} {e:?}");
            let s = tr.solve(raw, e).unwrap();
            assert!(norm(p.action, s) < 1e-4, "{:?} vs clarabel {s:?}", p.action);
            assert!((p.deviation - 0.5).abs() < 1e-12);
        }
    }

    #[test]
    fn the_box_binds_and_the_closed_form_answers() {
        let tr = region();
        // Expert near the top speed, policy far beyond it: v is capped at 1.0.
        let p = tr.project([3.0, 0.2], [0.9, 0.0]);
        assert_eq!(p.kind, ProjectionKind::BallAndBox);
        assert!(p.action[0] <= 1.0 && p.deviation <= 0.5);
        assert!((p.action[0] - 1.0).abs() < 1e-4, "{:?}", p.action);
        // The true projection onto {v <= 1} ∩ ball: w as close to 0.2 as possible.
        assert!((p.action[1] - 0.2).abs() < 1e-3, "{:?}", p.action);
        // A corner: both limits bind and the corner is within the ball.
        let p = tr.project([3.0, 3.0], [0.9, 1.3]);
        assert_eq!(p.action, [1.0, 1.5]);
        // The circle meets a side: v capped at 1.0, w as far as the ball allows.
        let p = tr.project([3.0, -3.0], [0.9, 0.0]);
        assert_eq!(p.kind, ProjectionKind::BallAndBox);
        assert_eq!(p.action[0], 1.0);
        assert!(
            (p.action[1] + (0.25f64 - 0.01).sqrt()).abs() < 1e-12,
            "{p:?}"
        );
    }

    #[test]
    fn bad_inputs_fall_back_with_a_reason() {
        let tr = region();
        let p = tr.project([f64::NAN, 0.0], [0.3, 0.1]);
        assert_eq!(p.action, [0.3, 0.1]);
        assert!(matches!(p.kind, ProjectionKind::Expert(ref r) if r.contains("not finite")));
        // An expert the robot cannot execute comes back clamped into its
        // limits while that stays certified, and is refused beyond.
        let p = tr.project([0.3, 0.0], [1.2, -1.8]);
        assert!(matches!(p.kind, ProjectionKind::Expert(ref r) if r.contains("clamped")));
        assert_eq!(p.action, [tr.high[0], tr.low[1]]);
        assert!(p.deviation <= tr.eps_max);
        let p = tr.project([0.3, 0.0], [5.0, -2.0]);
        assert!(matches!(p.kind, ProjectionKind::Infeasible(ref r) if r.contains("no certified")));
        let p = tr.project([0.3, 0.0], [f64::NAN, 0.0]);
        assert_eq!(p.action, [0.0, 0.0]);
        assert!(TrustRegion::new(0.0, VelocityLimits::PAPER).is_err());
        assert!(
            TrustRegion::new(
                0.5,
                VelocityLimits {
                    low: [1.0, -1.5],
                    high: [1.0, 1.5]
                }
            )
            .is_err()
        );
    }

    fn value() -> impl Strategy<Value = f64> {
        prop_oneof![
            -5.0f64..5.0,
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(1e300),
            Just(-1e300),
            Just(1.0),
            Just(-0.2),
        ]
    }

    proptest! {
        /// The projection is clarabel's optimum, wherever the policy's
        /// action is (inside, the ball binds, the box binds).
        #[test]
        fn the_projection_is_clarabels_optimum(
            p in (-3.0f64..3.0, -4.0f64..4.0),
            e in (-0.2f64..=1.0, -1.5f64..=1.5),
            eps in prop_oneof![Just(0.5), 0.01f64..2.0],
        ) {
            let tr = TrustRegion::new(eps, VelocityLimits::PAPER).unwrap();
            let (p, e) = ([p.0, p.1], [e.0, e.1]);
            let ours = tr.project(p, e).action;
            let theirs = tr.solve(p, e).expect("clarabel solves it");
            // The projection is unique (a strictly convex objective): the
            // same point to clarabel's tolerance, and no farther from p.
            prop_assert!(norm(ours, theirs) < 1e-4, "ours {:?} clarabel {:?}", ours, theirs);
            prop_assert!(norm(ours, p) <= norm(theirs, p) + 1e-7, "ours {:?} clarabel {:?}", ours, theirs);
        }

        /// Whatever the policy says, the served action is within eps_max of an
        /// in-limits expert action, and inside the limits.
        #[test]
        fn every_projection_is_certified(
            raw in (value(), value()),
            e in (-0.2f64..=1.0, -1.5f64..=1.5),
            eps in prop_oneof![Just(0.5), 0.01f64..2.0],
        ) {
            let tr = TrustRegion::new(eps, VelocityLimits::PAPER).unwrap();
            let e = [e.0, e.1];
            let p = tr.project([raw.0, raw.1], e);
            prop_assert!(norm(p.action, e) <= eps + 1e-9, "{:?} {:?} {:?}", raw, e, p);
            prop_assert!(tr.in_box(p.action), "{:?}", p);
            prop_assert!(p.action[0].is_finite() && p.action[1].is_finite());
        }
    }
}
