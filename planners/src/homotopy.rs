//! Homotopy classes for TEB, as teb_local_planner's HomotopyClassPlanner finds them:
//! a probabilistic roadmap between the robot and the local goal (its
//! `ProbRoadmapGraph`), every simple path through it found depth first, and a
//! signature per path that says which way round each obstacle it goes.
//!
//! The signature: teb_local_planner encodes a path's homology class as the
//! H-signature, a complex line integral whose terms are products over all
//! obstacles. With a few hundred point obstacles those products leave f64's range,
//! so this module keeps the quantity they encode instead: the winding angle of the
//! path around each obstacle. Two paths with the same end points are in the same
//! class exactly when every winding angle agrees (they then differ by a multiple of
//! 2 pi, so the comparison threshold is pi).

use crate::geometry::{V2, v2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Winding angle of a path around each obstacle (rad), in obstacle order.
#[derive(Debug, Clone, PartialEq)]
pub struct Signature(pub Vec<f64>);

impl Signature {
    /// The signature of the polyline `path` with respect to `obstacles`.
    pub fn of(path: &[V2], obstacles: &[V2]) -> Signature {
        Signature(
            obstacles
                .iter()
                .map(|&o| {
                    path.windows(2)
                        .map(|s| {
                            let (a, b) = (s[0] - o, s[1] - o);
                            (a.x * b.y - a.y * b.x).atan2(a.x * b.x + a.y * b.y)
                        })
                        .sum()
                })
                .collect(),
        )
    }

    /// Same homology class: every winding angle within pi of the other's.
    pub fn same_class(&self, other: &Signature) -> bool {
        self.0.len() == other.0.len()
            && self
                .0
                .iter()
                .zip(&other.0)
                .all(|(a, b)| (a - b).abs() < std::f64::consts::PI)
    }
}

/// What the roadmap is built from (teb's `hcp` parameters).
#[derive(Debug, Clone, Copy)]
pub struct RoadmapParams {
    pub no_samples: usize,
    pub area_width: f64,
    pub area_length_scale: f64,
    /// Edges must point forward: unit(edge) . unit(goal - start) > this.
    pub obstacle_heading_threshold: f64,
    /// An edge is blocked when it passes closer than this to an obstacle.
    pub clearance: f64,
    /// No graph when start and goal are closer than this (teb's xy_goal_tolerance).
    pub min_start_goal_dist: f64,
    /// Most vertices the depth-first search may expand in one call.
    pub exploration_budget: usize,
}

fn segment_distance(p: V2, a: V2, b: V2) -> f64 {
    let ab = b - a;
    let l2 = ab.length_squared();
    let t = if l2 > 0.0 {
        ((p - a).dot(ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * t)).length()
}

/// teb's ProbRoadmapGraph: `no_samples` vertices uniform in a rectangle of
/// `area_width` across the line start -> goal (its length the start-goal
/// distance times `area_length_scale`), edges forward and clear of obstacles.
/// Calls `visit` with every simple start-goal path, depth first, in teb's order
/// (at each vertex the direct edge to the goal first, then each neighbour);
/// `visit` returns false to stop the search.
pub fn explore(
    start: V2,
    goal: V2,
    obstacles: &[V2],
    p: &RoadmapParams,
    rng: &mut ChaCha8Rng,
    mut visit: impl FnMut(&[V2]) -> bool,
) {
    let diff = goal - start;
    let dist = diff.length();
    if dist < p.min_start_goal_dist {
        return;
    }
    let dir = diff / dist;
    let normal = v2(-dir.y, dir.x);
    let length = dist * p.area_length_scale;
    let origin =
        start + dir * (0.5 * (1.0 - p.area_length_scale) * dist) - normal * (0.5 * p.area_width);
    let mut pos = Vec::with_capacity(p.no_samples + 2);
    pos.push(start);
    for _ in 0..p.no_samples {
        let (sx, sy): (f64, f64) = (rng.random_range(0.0..1.0), rng.random_range(0.0..1.0));
        pos.push(origin + dir * (sx * length) + normal * (sy * p.area_width));
    }
    pos.push(goal);
    let n = pos.len();
    let goal_idx = n - 1;
    let mut adj: Vec<Vec<usize>> = vec![Vec::new(); n];
    for i in 0..goal_idx {
        for j in 0..n {
            if i == j {
                continue;
            }
            let e = pos[j] - pos[i];
            let len = e.length();
            if len == 0.0 || (e / len).dot(dir) <= p.obstacle_heading_threshold {
                continue;
            }
            if obstacles
                .iter()
                .any(|&o| segment_distance(o, pos[i], pos[j]) <= p.clearance)
            {
                continue;
            }
            adj[i].push(j);
        }
    }
    let mut visited = vec![0usize];
    let mut on_path = vec![false; n];
    on_path[0] = true;
    let mut budget = p.exploration_budget;
    let mut path = Vec::with_capacity(n);
    depth_first(
        &adj,
        &pos,
        goal_idx,
        &mut visited,
        &mut on_path,
        &mut budget,
        &mut path,
        &mut visit,
    );
}

/// Returns false once the search must stop (budget spent or `visit` said so).
#[allow(clippy::too_many_arguments)]
fn depth_first(
    adj: &[Vec<usize>],
    pos: &[V2],
    goal: usize,
    visited: &mut Vec<usize>,
    on_path: &mut [bool],
    budget: &mut usize,
    path: &mut Vec<V2>,
    visit: &mut impl FnMut(&[V2]) -> bool,
) -> bool {
    if *budget == 0 {
        return false;
    }
    *budget -= 1;
    let back = *visited.last().expect("the start is always visited");
    if adj[back].contains(&goal) {
        path.clear();
        path.extend(visited.iter().map(|&i| pos[i]));
        path.push(pos[goal]);
        if !visit(path) {
            return false;
        }
    }
    for &next in &adj[back] {
        if next == goal || on_path[next] {
            continue;
        }
        visited.push(next);
        on_path[next] = true;
        let go_on = depth_first(adj, pos, goal, visited, on_path, budget, path, visit);
        on_path[next] = false;
        visited.pop();
        if !go_on {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn winding_tells_the_two_sides_of_an_obstacle_apart() {
        let obstacle = [v2(1.0, 0.0)];
        let above = [v2(0.0, 0.0), v2(1.0, 1.0), v2(2.0, 0.0)];
        let also_above = [v2(0.0, 0.0), v2(0.5, 0.3), v2(1.5, 2.0), v2(2.0, 0.0)];
        let below = [v2(0.0, 0.0), v2(1.0, -1.0), v2(2.0, 0.0)];
        let (a, a2, b) = (
            Signature::of(&above, &obstacle),
            Signature::of(&also_above, &obstacle),
            Signature::of(&below, &obstacle),
        );
        assert!(a.same_class(&a2));
        assert!(!a.same_class(&b));
        // Above passes clockwise round the point: -pi; below: +pi.
        assert!((a.0[0] + std::f64::consts::PI).abs() < 1e-9);
        assert!((b.0[0] - std::f64::consts::PI).abs() < 1e-9);
    }

    #[test]
    fn the_roadmap_finds_paths_on_both_sides_of_a_wall_segment() {
        // A wall across the straight line, from y = -1 to 1 at x = 2.
        let wall: Vec<V2> = (0..=20).map(|i| v2(2.0, -1.0 + 0.1 * i as f64)).collect();
        let p = RoadmapParams {
            no_samples: 15,
            area_width: 5.0,
            area_length_scale: 1.0,
            obstacle_heading_threshold: 0.45,
            clearance: 0.3,
            min_start_goal_dist: 0.2,
            exploration_budget: 10_000,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut classes: Vec<Signature> = Vec::new();
        let mut paths = 0;
        explore(v2(0.0, 0.0), v2(4.0, 0.0), &wall, &p, &mut rng, |path| {
            paths += 1;
            assert!(
                path.windows(2)
                    .all(|s| wall.iter().all(|&o| segment_distance(o, s[0], s[1]) > 0.3))
            );
            let s = Signature::of(path, &wall);
            if !classes.iter().any(|c| c.same_class(&s)) {
                classes.push(s);
            }
            true
        });
        assert!(paths > 2, "{paths}");
        assert_eq!(classes.len(), 2, "left and right of the wall");
    }
}
