//! The waypoint the policy steers to, chosen from the global path in one
//! place for the simulator and the robot agent (its bearing and distance are
//! part of the observation: both sides must pick the same point).
//!
//! - [`track`]: the path point closest to the robot, searched forward from
//!   the previous one over [`TRACK_WINDOW`] points, so the index only moves
//!   ahead and a path that loops back near itself is not short-cut;
//! - [`choose`]: from that point on, the first point farther than the
//!   lookahead; with the authors' turn rule also the first point more than
//!   [`TURN_MIN_DIST`] away where the path turns by 30°–150° (the angle
//!   between the way from the robot to the halfway point and on from there);
//!   else, with the turn rule, the path's last point; else (and for an empty
//!   path) `end`, the goal the path was planned to.

/// Points searched ahead of the previous closest point.
pub const TRACK_WINDOW: usize = 60;
/// The authors' turn rule: a turn between these angles (degrees)...
pub const TURN_DEGREES: [f64; 2] = [30.0, 150.0];
/// ...at points farther than this (m).
pub const TURN_MIN_DIST: f64 = 0.5;

/// How the waypoint is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaypointRule {
    /// The first path point farther than this (m)...
    pub lookahead: f64,
    /// ...or, with this on, the first sharp turn (the authors' rule).
    pub turn: bool,
}

impl WaypointRule {
    /// The paper world's: 3 m, with the turn rule.
    pub const PAPER: WaypointRule = WaypointRule {
        lookahead: 3.0,
        turn: true,
    };
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}

/// The index of the path point closest to `position` among `from` and the
/// [`TRACK_WINDOW`] - 1 points after it, and its distance (`(from, inf)` when
/// `from` is past the end).
pub fn track<P: Copy + Into<[f64; 2]>>(
    path: &[P],
    from: usize,
    position: [f64; 2],
) -> (usize, f64) {
    let end = (from + TRACK_WINDOW).min(path.len());
    let mut best = (from, f64::INFINITY);
    for (i, q) in path.iter().enumerate().take(end).skip(from) {
        let d = norm(sub((*q).into(), position));
        if d < best.1 {
            best = (i, d);
        }
    }
    best
}

/// The waypoint among `ahead` (the path from the robot's closest point on)
/// for a robot at `position`, `end` when no point qualifies.
pub fn choose<P: Copy + Into<[f64; 2]>>(
    ahead: &[P],
    position: [f64; 2],
    rule: WaypointRule,
    end: [f64; 2],
) -> [f64; 2] {
    let point = |i: usize| -> [f64; 2] { ahead[i].into() };
    if !rule.turn {
        return ahead
            .iter()
            .map(|q| (*q).into())
            .find(|q| norm(sub(*q, position)) >= rule.lookahead)
            .unwrap_or(end);
    }
    for i in 0..ahead.len() {
        let q = point(i);
        let dist = norm(sub(q, position));
        if dist > rule.lookahead {
            return q;
        }
        if dist > TURN_MIN_DIST {
            // The authors index the halfway point of the first i + 1 points.
            let mid = point(i.div_ceil(2));
            let (a, b) = (sub(mid, position), sub(q, mid));
            let m = norm(a) * norm(b);
            if m > 0.0 {
                let cos = (a[0] * b[0] + a[1] * b[1]) / m;
                let angle = cos.clamp(-1.0, 1.0).acos().to_degrees();
                if TURN_DEGREES[0] < angle && angle < TURN_DEGREES[1] {
                    return q;
                }
            }
        }
    }
    ahead.last().map(|q| (*q).into()).unwrap_or(end)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOAL: [f64; 2] = [9.0, 9.0];

    fn line(n: usize, step: f64) -> Vec<[f64; 2]> {
        (0..n).map(|i| [i as f64 * step, 0.0]).collect()
    }

    #[test]
    fn a_straight_path_gives_the_first_point_past_the_lookahead() {
        let p = line(100, 0.1);
        let w = choose(&p, [0.0, 0.0], WaypointRule::PAPER, GOAL);
        assert!((w[0] - 3.1).abs() < 1e-9, "{w:?}");
        let plain = WaypointRule {
            lookahead: 3.0,
            turn: false,
        };
        // Without the turn rule the lookahead is inclusive (the simulator's
        // historical rule): 3.0 m itself qualifies.
        let w = choose(&p, [0.0, 0.0], plain, GOAL);
        assert!((w[0] - 3.0).abs() < 1e-9, "{w:?}");
    }

    #[test]
    fn a_sharp_turn_inside_the_lookahead_is_the_waypoint() {
        // 1 m east then north: the corner's successors turn by 90°.
        let mut p = line(11, 0.1);
        p.extend((1..=20).map(|i| [1.0, i as f64 * 0.1]));
        let w = choose(&p, [0.0, 0.0], WaypointRule::PAPER, GOAL);
        assert!(w[1] > 0.0 && w[0] == 1.0 && norm(w) < 3.0, "{w:?}");
        // Without the rule, nothing past the lookahead: the goal.
        let plain = WaypointRule {
            lookahead: 3.0,
            turn: false,
        };
        assert_eq!(choose(&p, [0.0, 0.0], plain, GOAL), GOAL);
    }

    #[test]
    fn a_short_path_ends_at_its_last_point_and_an_empty_one_at_the_goal() {
        let p = line(5, 0.1);
        assert_eq!(
            choose(&p, [0.0, 0.0], WaypointRule::PAPER, GOAL),
            [0.4, 0.0]
        );
        assert_eq!(
            choose::<[f64; 2]>(&[], [0.0, 0.0], WaypointRule::PAPER, GOAL),
            GOAL
        );
    }

    #[test]
    fn tracking_moves_forward_within_its_window() {
        let p = line(200, 0.1);
        assert_eq!(track(&p, 0, [2.02, 0.3]).0, 20);
        // Far ahead of the window: the window's last point, not the true closest.
        assert_eq!(track(&p, 0, [15.0, 0.0]).0, TRACK_WINDOW - 1);
        // Behind the index: it does not move back.
        assert_eq!(track(&p, 50, [0.0, 0.0]).0, 50);
        assert_eq!(track(&p, 500, [0.0, 0.0]), (500, f64::INFINITY));
    }
}
