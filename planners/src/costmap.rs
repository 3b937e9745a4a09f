//! What the experts perceive: the static map's distance field (ROS's static layer)
//! plus the obstacle points of the latest LiDAR scan (the obstacle layer), never the
//! simulator's ground-truth pedestrians.

use crate::geometry::{V2, v2};
use crate::grid::Grid;
use crate::kinematics::{LidarConfig, Pose2};

/// Obstacle points of one scan, bucketed for nearest-point queries.
#[derive(Debug, Clone)]
pub struct LocalCostmap {
    pub center: V2,
    pub points: Vec<V2>,
    origin: V2,
    cell: f64,
    n: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl LocalCostmap {
    const CELL: f64 = 0.25;

    /// Points of beams that hit something before max range, in world coordinates.
    pub fn from_scan(cfg: &LidarConfig, scan: &[f32], pose: &Pose2) -> Self {
        let center = pose.pos();
        let mut points = Vec::with_capacity(scan.len());
        for (i, &r) in scan.iter().enumerate() {
            let r = r as f64;
            if r.is_finite() && r < cfg.max_range - 1e-6 {
                let a = pose.theta + cfg.beam_angle(i);
                points.push(center + v2(a.cos(), a.sin()) * r);
            }
        }
        let half = cfg.max_range + 1.0;
        let cell = Self::CELL;
        let n = (2.0 * half / cell).ceil() as usize;
        let origin = center - V2::splat(half);
        let mut counts = vec![0u32; n * n + 1];
        let idx = |p: V2| -> usize {
            let x = (((p.x - origin.x) / cell) as usize).min(n - 1);
            let y = (((p.y - origin.y) / cell) as usize).min(n - 1);
            y * n + x
        };
        for p in &points {
            counts[idx(*p) + 1] += 1;
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; points.len()];
        for (k, p) in points.iter().enumerate() {
            let b = idx(*p);
            items[fill[b] as usize] = k as u32;
            fill[b] += 1;
        }
        LocalCostmap {
            center,
            points,
            origin,
            cell,
            n,
            starts,
            items,
        }
    }

    /// Visit every scan point in the buckets that cover the disc of `radius` around `p`.
    fn for_each_point_near(&self, p: V2, radius: f64, mut f: impl FnMut(V2)) {
        let rel = p - self.origin;
        let r = (radius / self.cell).ceil() as i64;
        let cx = (rel.x / self.cell).floor() as i64;
        let cy = (rel.y / self.cell).floor() as i64;
        for y in (cy - r).max(0)..=(cy + r).min(self.n as i64 - 1) {
            for x in (cx - r).max(0)..=(cx + r).min(self.n as i64 - 1) {
                let b = y as usize * self.n + x as usize;
                for &k in &self.items[self.starts[b] as usize..self.starts[b + 1] as usize] {
                    f(self.points[k as usize]);
                }
            }
        }
    }

    /// Nearest scan point within `radius` of `p`: (distance, point).
    pub fn nearest_point(&self, p: V2, radius: f64) -> Option<(f64, V2)> {
        let mut best: Option<(f64, V2)> = None;
        let mut best_d2 = radius * radius;
        self.for_each_point_near(p, radius, |q| {
            let d2 = (q - p).length_squared();
            if d2 <= best_d2 {
                best_d2 = d2;
                best = Some((d2.sqrt(), q));
            }
        });
        best
    }

    /// Every scan point within `radius` of `p`.
    pub fn for_each_point_within(&self, p: V2, radius: f64, mut f: impl FnMut(V2)) {
        let r2 = radius * radius;
        self.for_each_point_near(p, radius, |q| {
            if (q - p).length_squared() < r2 {
                f(q)
            }
        });
    }

    /// The nearest scan point on each side of the line through `p` along `dir`
    /// (left, right), at least `inner` and less than `radius` from `p`, as
    /// teb_local_planner associates obstacles with a pose.
    pub fn nearest_left_right(
        &self,
        p: V2,
        dir: V2,
        inner: f64,
        radius: f64,
    ) -> (Option<V2>, Option<V2>) {
        let (mut left, mut right) = ((radius * radius, None), (radius * radius, None));
        let inner2 = inner * inner;
        self.for_each_point_near(p, radius, |q| {
            let d = q - p;
            let d2 = d.length_squared();
            if d2 < inner2 {
                return;
            }
            let side = if dir.x * d.y - dir.y * d.x >= 0.0 {
                &mut left
            } else {
                &mut right
            };
            if d2 < side.0 {
                *side = (d2, Some(q));
            }
        });
        (left.1, right.1)
    }

    /// The scan's points thinned to the first in each square cell of `cell` m,
    /// in scan order.
    pub fn thinned(&self, cell: f64) -> Vec<V2> {
        let mut seen = std::collections::HashSet::new();
        self.points
            .iter()
            .copied()
            .filter(|q| seen.insert(((q.x / cell).floor() as i64, (q.y / cell).floor() as i64)))
            .collect()
    }

    /// Distance from `p` to the nearest obstacle the robot knows of (static map or
    /// scan), capped at `radius`.
    pub fn obstacle_distance(&self, static_map: &Grid, p: V2, radius: f64) -> f64 {
        let s = static_map.distance_at(p).min(radius);
        match self.nearest_point(p, s) {
            Some((d, _)) => d.min(s),
            None => s,
        }
    }
}

/// ROS costmap_2d inflation: lethal at the obstacle, inscribed within the robot
/// radius, exponential decay out to the inflation radius, free beyond.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct Inflation {
    pub inscribed_radius: f64,
    pub inflation_radius: f64,
    pub cost_scaling_factor: f64,
}

pub const LETHAL: f64 = 254.0;
pub const INSCRIBED: f64 = 253.0;

impl Inflation {
    pub fn cost(&self, distance: f64) -> f64 {
        if distance <= 1e-9 {
            LETHAL
        } else if distance <= self.inscribed_radius {
            INSCRIBED
        } else if distance <= self.inflation_radius {
            (INSCRIBED - 1.0)
                * (-self.cost_scaling_factor * (distance - self.inscribed_radius)).exp()
        } else {
            0.0
        }
    }
}

/// A rolling window of obstacle distances (static map and scan), rasterised at
/// the static map's resolution: ROS's local costmap, for planners that query
/// thousands of points per call.
#[derive(Debug, Clone)]
pub struct DistanceWindow {
    origin: V2,
    res: f64,
    n: usize,
    dist: Vec<f32>,
}

impl LocalCostmap {
    /// Distances inside the square of half-size `half` around `center`; scan points
    /// up to `margin` outside it are included so that distances near the border are exact.
    pub fn distance_window(
        &self,
        static_map: &Grid,
        center: V2,
        half: f64,
        margin: f64,
    ) -> DistanceWindow {
        let res = static_map.resolution;
        let total = half + margin;
        let n = ((2.0 * total) / res).ceil() as usize;
        // Align the window with the static grid so its distances are read by index.
        let ox = ((center.x - total - static_map.origin.x) / res).floor() as i64;
        let oy = ((center.y - total - static_map.origin.y) / res).floor() as i64;
        let origin = static_map.origin + v2(ox as f64 * res, oy as f64 * res);
        let mut occ = vec![false; n * n];
        let mut any = false;
        for p in &self.points {
            let x = ((p.x - origin.x) / res).floor();
            let y = ((p.y - origin.y) / res).floor();
            if x >= 0.0 && y >= 0.0 && x < n as f64 && y < n as f64 {
                occ[y as usize * n + x as usize] = true;
                any = true;
            }
        }
        let d2 = if any {
            crate::grid::edt(&occ, n, n)
        } else {
            vec![f64::INFINITY; n * n]
        };
        let (sw, sh) = (static_map.width as i64, static_map.height as i64);
        let mut dist = Vec::with_capacity(n * n);
        for y in 0..n as i64 {
            let gy = oy + y;
            for x in 0..n as i64 {
                let gx = ox + x;
                let stat = if gx >= 0 && gy >= 0 && gx < sw && gy < sh {
                    static_map.distance[(gy * sw + gx) as usize]
                } else {
                    0.0
                };
                let k = (y as usize) * n + x as usize;
                let scan = if d2[k] >= 1e19 {
                    f32::INFINITY
                } else {
                    (d2[k].sqrt() * res) as f32
                };
                dist.push(scan.min(stat));
            }
        }
        DistanceWindow {
            origin,
            res,
            n,
            dist,
        }
    }
}

impl DistanceWindow {
    /// Distance to the nearest obstacle at `p`, or None outside the window.
    pub fn distance(&self, p: V2) -> Option<f64> {
        let x = ((p.x - self.origin.x) / self.res).floor();
        let y = ((p.y - self.origin.y) / self.res).floor();
        if x < 0.0 || y < 0.0 || x >= self.n as f64 || y >= self.n as f64 {
            return None;
        }
        Some(self.dist[y as usize * self.n + x as usize] as f64)
    }
}
