//! Static geometry of a map: parry2d shapes in a uniform bucket grid.
//!
//! parry2d does the exact per-shape work (ray casts, point projections, contacts).
//! The bucket grid around it is written here because the queries the simulator makes
//! are all short-range (LiDAR max range 3.5 m, contact radius < 1 m): walking a
//! 0.5 m grid with a DDA visits ~10 buckets per beam, which is several times cheaper
//! than descending a general BVH for each of the 720 beams of every scan.

use parry2d_f64::math::Pose;
use parry2d_f64::query::{PointQuery, Ray, RayCast};
use parry2d_f64::shape::{Ball, Cuboid};

/// 2D vector (glam's DVec2, as re-exported by parry2d-f64).
pub type V2 = parry2d_f64::math::Vector;

pub fn v2(x: f64, y: f64) -> V2 {
    V2::new(x, y)
}

/// Wrap an angle to (-pi, pi].
pub use protocol::observation::wrap_angle;

/// One static obstacle: a rotated box or a disc.
#[derive(Debug, Clone)]
pub enum StaticShape {
    Box { shape: Cuboid, pose: Pose },
    Disc { shape: Ball, pose: Pose },
}

impl StaticShape {
    pub fn rect(center: V2, half: V2, angle: f64) -> Self {
        StaticShape::Box {
            shape: Cuboid::new(half),
            pose: Pose::new(center, angle),
        }
    }

    pub fn disc(center: V2, radius: f64) -> Self {
        StaticShape::Disc {
            shape: Ball::new(radius),
            pose: Pose::new(center, 0.0),
        }
    }

    /// Axis-aligned bounds (min, max).
    pub fn aabb(&self) -> (V2, V2) {
        match self {
            StaticShape::Box { shape, pose } => {
                let h = shape.half_extents;
                let (s, c) = pose.rotation.angle().sin_cos();
                let ex = (c * h.x).abs() + (s * h.y).abs();
                let ey = (s * h.x).abs() + (c * h.y).abs();
                let t = pose.translation;
                (v2(t.x - ex, t.y - ey), v2(t.x + ex, t.y + ey))
            }
            StaticShape::Disc { shape, pose } => {
                let r = shape.radius;
                let t = pose.translation;
                (v2(t.x - r, t.y - r), v2(t.x + r, t.y + r))
            }
        }
    }

    /// Time of impact of a unit-direction ray, if below `max`.
    pub fn cast_ray(&self, ray: &Ray, max: f64) -> Option<f64> {
        match self {
            StaticShape::Box { shape, pose } => shape.cast_ray(pose, ray, max, true),
            StaticShape::Disc { shape, pose } => shape.cast_ray(pose, ray, max, true),
        }
    }

    /// Signed distance from `p` to the shape (negative inside) and the closest boundary point.
    pub fn signed_distance(&self, p: V2) -> (f64, V2) {
        let proj = match self {
            StaticShape::Box { shape, pose } => shape.project_point(pose, p, false),
            StaticShape::Disc { shape, pose } => shape.project_point(pose, p, false),
        };
        let d = (proj.point - p).length();
        if proj.is_inside {
            (-d, proj.point)
        } else {
            (d, proj.point)
        }
    }

    pub fn contains(&self, p: V2) -> bool {
        match self {
            StaticShape::Box { shape, pose } => shape.contains_point(pose, p),
            StaticShape::Disc { shape, pose } => shape.contains_point(pose, p),
        }
    }
}

/// All static shapes of a map, indexed by a uniform bucket grid.
#[derive(Debug, Clone)]
pub struct StaticScene {
    pub shapes: Vec<StaticShape>,
    origin: V2,
    cell: f64,
    nx: usize,
    ny: usize,
    /// CSR layout: shapes overlapping bucket b are `items[starts[b]..starts[b+1]]`.
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl StaticScene {
    pub const BUCKET: f64 = 0.5;

    pub fn new(shapes: Vec<StaticShape>, min: V2, max: V2) -> Self {
        let cell = Self::BUCKET;
        let origin = min - v2(cell, cell);
        let nx = (((max.x - origin.x) / cell).ceil() as usize + 2).max(1);
        let ny = (((max.y - origin.y) / cell).ceil() as usize + 2).max(1);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        for (i, s) in shapes.iter().enumerate() {
            let (lo, hi) = s.aabb();
            let (x0, y0) = Self::clamp_cell(origin, cell, nx, ny, lo);
            let (x1, y1) = Self::clamp_cell(origin, cell, nx, ny, hi);
            for y in y0..=y1 {
                for x in x0..=x1 {
                    lists[y * nx + x].push(i as u32);
                }
            }
        }
        let mut starts = Vec::with_capacity(nx * ny + 1);
        let mut items = Vec::new();
        starts.push(0);
        for l in &lists {
            items.extend_from_slice(l);
            starts.push(items.len() as u32);
        }
        StaticScene {
            shapes,
            origin,
            cell,
            nx,
            ny,
            starts,
            items,
        }
    }

    fn clamp_cell(origin: V2, cell: f64, nx: usize, ny: usize, p: V2) -> (usize, usize) {
        let x = ((p.x - origin.x) / cell)
            .floor()
            .clamp(0.0, (nx - 1) as f64) as usize;
        let y = ((p.y - origin.y) / cell)
            .floor()
            .clamp(0.0, (ny - 1) as f64) as usize;
        (x, y)
    }

    fn bucket(&self, x: usize, y: usize) -> &[u32] {
        let b = y * self.nx + x;
        &self.items[self.starts[b] as usize..self.starts[b + 1] as usize]
    }

    /// Distance along a unit direction to the first static surface, capped at `max`.
    /// Amanatides–Woo traversal of the bucket grid; stops as soon as the best hit
    /// lies inside the bucket being visited.
    pub fn cast_ray(&self, origin: V2, dir: V2, max: f64) -> f64 {
        let ray = Ray::new(origin, dir);
        let local = (origin - self.origin) / self.cell;
        let mut cx = local.x.floor() as i64;
        let mut cy = local.y.floor() as i64;
        let step_x: i64 = if dir.x >= 0.0 { 1 } else { -1 };
        let step_y: i64 = if dir.y >= 0.0 { 1 } else { -1 };
        let next_bx = if dir.x >= 0.0 { cx + 1 } else { cx } as f64;
        let next_by = if dir.y >= 0.0 { cy + 1 } else { cy } as f64;
        let inv_x = if dir.x != 0.0 {
            1.0 / dir.x
        } else {
            f64::INFINITY
        };
        let inv_y = if dir.y != 0.0 {
            1.0 / dir.y
        } else {
            f64::INFINITY
        };
        let mut t_max_x = if dir.x != 0.0 {
            (next_bx - local.x) * self.cell * inv_x
        } else {
            f64::INFINITY
        };
        let mut t_max_y = if dir.y != 0.0 {
            (next_by - local.y) * self.cell * inv_y
        } else {
            f64::INFINITY
        };
        let t_delta_x = (self.cell * inv_x).abs();
        let t_delta_y = (self.cell * inv_y).abs();
        let mut best = max;
        loop {
            if cx >= 0 && cy >= 0 && (cx as usize) < self.nx && (cy as usize) < self.ny {
                for &i in self.bucket(cx as usize, cy as usize) {
                    if let Some(t) = self.shapes[i as usize].cast_ray(&ray, best)
                        && t < best
                    {
                        best = t;
                    }
                }
            } else {
                break;
            }
            let t_exit = t_max_x.min(t_max_y);
            if best <= t_exit || t_exit > max {
                break;
            }
            if t_max_x < t_max_y {
                cx += step_x;
                t_max_x += t_delta_x;
            } else {
                cy += step_y;
                t_max_y += t_delta_y;
            }
        }
        best
    }

    /// Visit each shape whose bucket lies within `radius` of `p` (a shape may be
    /// visited more than once when it spans several buckets).
    pub fn for_each_near(&self, p: V2, radius: f64, mut f: impl FnMut(usize, &StaticShape)) {
        let (x0, y0) = Self::clamp_cell(
            self.origin,
            self.cell,
            self.nx,
            self.ny,
            p - V2::splat(radius),
        );
        let (x1, y1) = Self::clamp_cell(
            self.origin,
            self.cell,
            self.nx,
            self.ny,
            p + V2::splat(radius),
        );
        for y in y0..=y1 {
            for x in x0..=x1 {
                for &i in self.bucket(x, y) {
                    f(i as usize, &self.shapes[i as usize]);
                }
            }
        }
    }

    /// Closest static surface point within `radius` of `p`: (signed distance, point).
    pub fn nearest(&self, p: V2, radius: f64) -> Option<(f64, V2)> {
        let mut best: Option<(f64, V2)> = None;
        self.for_each_near(p, radius, |_, s| {
            let (d, q) = s.signed_distance(p);
            if d <= radius && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, q));
            }
        });
        best
    }

    /// Whether a disc of `radius` at `p` overlaps any static shape.
    pub fn disc_collides(&self, p: V2, radius: f64) -> bool {
        let mut hit = false;
        self.for_each_near(p, radius, |_, s| {
            if !hit && s.signed_distance(p).0 < radius {
                hit = true;
            }
        });
        hit
    }

    /// Push a disc out of every static shape it penetrates. Returns the corrected
    /// centre and whether any contact was resolved.
    pub fn resolve_disc(&self, mut p: V2, radius: f64) -> (V2, bool) {
        let mut touched = false;
        // A few Gauss–Seidel passes settle corners where two shapes meet.
        for _ in 0..4 {
            let mut moved = false;
            let mut push = V2::ZERO;
            self.for_each_near(p, radius, |_, s| {
                let q = p + push;
                let (d, closest) = s.signed_distance(q);
                if d < radius {
                    let n = if d > 1e-9 {
                        (q - closest) / d
                    } else if d < -1e-9 {
                        (closest - q) / (-d)
                    } else {
                        V2::X
                    };
                    push += n * (radius - d);
                    moved = true;
                }
            });
            if !moved {
                break;
            }
            p += push;
            touched = true;
        }
        (p, touched)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> StaticScene {
        StaticScene::new(
            vec![
                StaticShape::rect(v2(5.0, 0.0), v2(0.5, 5.0), 0.0),
                StaticShape::disc(v2(0.0, 3.0), 0.5),
            ],
            v2(-10.0, -10.0),
            v2(10.0, 10.0),
        )
    }

    #[test]
    fn ray_hits_box_face_and_disc() {
        let s = scene();
        assert!((s.cast_ray(V2::ZERO, V2::X, 10.0) - 4.5).abs() < 1e-12);
        assert!((s.cast_ray(V2::ZERO, V2::Y, 10.0) - 2.5).abs() < 1e-12);
        assert_eq!(s.cast_ray(V2::ZERO, -V2::X, 3.5), 3.5);
        // 45 degrees towards the box face: x = 4.5 at t = 4.5*sqrt(2).
        let d = v2(1.0, 1.0).normalize();
        assert!((s.cast_ray(V2::ZERO, d, 10.0) - 4.5 * 2f64.sqrt()).abs() < 1e-9);
    }

    #[test]
    fn resolve_pushes_disc_out_of_box() {
        let s = scene();
        let (p, hit) = s.resolve_disc(v2(4.3, 0.0), 0.3);
        assert!(hit);
        assert!((p.x - 4.2).abs() < 1e-9, "{p:?}");
        assert!(!s.disc_collides(p + v2(-1e-6, 0.0), 0.3));
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -3.2, 0.0, 3.2, 7.0, std::f64::consts::PI] {
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI && w <= std::f64::consts::PI);
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }
}
