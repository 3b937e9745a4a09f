//! Occupancy grid of the static map, its Euclidean distance transform, and A*.
//!
//! The distance field serves three readers: the global planner (inflation by the
//! robot radius and a cost that keeps paths off the walls), the pedestrians' obstacle
//! force, and the static layer of the experts' costmap — the same split as ROS's
//! static layer + inflation layer.

use crate::geometry::{StaticScene, V2, v2};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

#[derive(Debug, Clone)]
pub struct Grid {
    pub origin: V2,
    pub resolution: f64,
    pub width: usize,
    pub height: usize,
    /// true = occupied by a static obstacle.
    pub occupied: Vec<bool>,
    /// Distance (m) from each cell centre to the nearest occupied cell centre.
    pub distance: Vec<f32>,
}

impl Grid {
    /// Rasterise the scene: a cell is occupied when its centre lies inside a shape
    /// or within half a cell of one (so thin walls stay closed).
    pub fn rasterize(scene: &StaticScene, min: V2, max: V2, resolution: f64) -> Grid {
        let width = ((max.x - min.x) / resolution).ceil() as usize;
        let height = ((max.y - min.y) / resolution).ceil() as usize;
        let mut occupied = vec![false; width * height];
        let half = resolution * 0.5;
        for s in &scene.shapes {
            let (lo, hi) = s.aabb();
            let x0 = (((lo.x - half - min.x) / resolution).floor().max(0.0)) as usize;
            let y0 = (((lo.y - half - min.y) / resolution).floor().max(0.0)) as usize;
            let x1 = ((((hi.x + half - min.x) / resolution).ceil()) as usize).min(width);
            let y1 = ((((hi.y + half - min.y) / resolution).ceil()) as usize).min(height);
            for y in y0..y1 {
                for x in x0..x1 {
                    let c = v2(
                        min.x + (x as f64 + 0.5) * resolution,
                        min.y + (y as f64 + 0.5) * resolution,
                    );
                    if s.signed_distance(c).0 <= half {
                        occupied[y * width + x] = true;
                    }
                }
            }
        }
        Self::from_occupancy(min, resolution, width, height, occupied)
    }

    pub fn from_occupancy(
        origin: V2,
        resolution: f64,
        width: usize,
        height: usize,
        occupied: Vec<bool>,
    ) -> Grid {
        let distance = edt(&occupied, width, height)
            .into_iter()
            .map(|d2| (d2.sqrt() * resolution) as f32)
            .collect();
        Grid {
            origin,
            resolution,
            width,
            height,
            occupied,
            distance,
        }
    }

    pub fn cell_of(&self, p: V2) -> Option<(usize, usize)> {
        let x = ((p.x - self.origin.x) / self.resolution).floor();
        let y = ((p.y - self.origin.y) / self.resolution).floor();
        if x < 0.0 || y < 0.0 || x >= self.width as f64 || y >= self.height as f64 {
            None
        } else {
            Some((x as usize, y as usize))
        }
    }

    pub fn center(&self, x: usize, y: usize) -> V2 {
        v2(
            self.origin.x + (x as f64 + 0.5) * self.resolution,
            self.origin.y + (y as f64 + 0.5) * self.resolution,
        )
    }

    /// Distance to the nearest static obstacle at `p` (0 outside the map).
    pub fn distance_at(&self, p: V2) -> f64 {
        match self.cell_of(p) {
            Some((x, y)) => self.distance[y * self.width + x] as f64,
            None => 0.0,
        }
    }

    /// Gradient of the distance field (points away from the nearest obstacle).
    pub fn distance_gradient(&self, p: V2) -> V2 {
        let h = self.resolution;
        let dx = self.distance_at(p + v2(h, 0.0)) - self.distance_at(p - v2(h, 0.0));
        let dy = self.distance_at(p + v2(0.0, h)) - self.distance_at(p - v2(0.0, h));
        v2(dx, dy) / (2.0 * h)
    }

    /// Per-cell step cost for `q`: `1 + cost_weight * exp(-k (d - clearance))` inside
    /// `inflation_radius`, like navfn over an inflated costmap, so paths keep to the
    /// middle of corridors; infinite where the clearance is below `q.clearance`
    /// (except near the start, see [`PlanQuery::escape_radius`]).
    pub fn cost_field(&self, q: &PlanQuery) -> Vec<f32> {
        self.distance
            .iter()
            .zip(&self.occupied)
            .map(|(&d, &occ)| {
                let d = d as f64;
                if occ {
                    f32::INFINITY
                } else if d < q.clearance {
                    // Finite but marked: only crossable inside the escape radius.
                    -1.0
                } else if d < q.inflation_radius {
                    (1.0 + q.cost_weight * (-q.cost_scaling * (d - q.clearance)).exp()) as f32
                } else {
                    1.0
                }
            })
            .collect()
    }

    /// A* from `start` to `goal` over cells whose clearance is at least `q.clearance`.
    /// `extra` adds a cost per cell (the scan layer); infinity makes a cell lethal.
    pub fn astar(
        &self,
        start: V2,
        goal: V2,
        q: &PlanQuery,
        extra: Option<&[f32]>,
    ) -> Option<Vec<V2>> {
        let cost = self.cost_field(q);
        self.astar_with(
            &cost,
            start,
            goal,
            q.escape_radius,
            extra,
            None,
            &mut AstarScratch::default(),
        )
    }

    /// A* over a precomputed [`Grid::cost_field`], reusing `scratch` between calls.
    /// `window` (min, max corners) confines the search, for bounded local repairs.
    #[allow(clippy::too_many_arguments)]
    pub fn astar_with(
        &self,
        cost: &[f32],
        start: V2,
        goal: V2,
        escape_radius: f64,
        extra: Option<&[f32]>,
        window: Option<(V2, V2)>,
        scratch: &mut AstarScratch,
    ) -> Option<Vec<V2>> {
        let (sx, sy) = self.cell_of(start)?;
        let (gx, gy) = self.cell_of(goal)?;
        let (wx0, wy0, wx1, wy1) = match window {
            Some((lo, hi)) => {
                let c0 = self.cell_of(lo.max(self.origin)).unwrap_or((0, 0));
                let c1 = self
                    .cell_of(hi.min(
                        self.origin
                            + V2::new(self.width as f64, self.height as f64) * self.resolution
                            - V2::splat(1e-9),
                    ))
                    .unwrap_or((self.width - 1, self.height - 1));
                (c0.0 as i64, c0.1 as i64, c1.0 as i64, c1.1 as i64)
            }
            None => (0, 0, self.width as i64 - 1, self.height as i64 - 1),
        };
        let w = self.width;
        let n = w * self.height;
        let escape_cells2 = (escape_radius / self.resolution).powi(2);
        // Step cost of entering cell i, or None when it cannot be entered.
        let enter = |i: usize| -> Option<f64> {
            let add = extra.map_or(0.0, |e| e[i]);
            if !add.is_finite() {
                return None;
            }
            let c = cost[i];
            if c >= 1.0 && c.is_finite() {
                return Some((c + add) as f64);
            }
            if c < 0.0 {
                // A robot pressed against a wall may leave through low-clearance
                // cells near its start, never through an occupied one.
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let d2 = (x - sx as f64).powi(2) + (y - sy as f64).powi(2);
                if d2 <= escape_cells2 {
                    return Some(1.0 + add as f64);
                }
            }
            None
        };
        let s = sy * w + sx;
        let g = gy * w + gx;
        enter(g)?;
        scratch.prepare(n);
        let generation = scratch.generation;
        let h = |i: usize| {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            let (dx, dy) = ((x - gx as f64).abs(), (y - gy as f64).abs());
            // Octile distance: admissible for 8-connected moves with cost >= 1.
            dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy)
        };
        let AstarScratch {
            g: gscore,
            parent,
            stamp,
            closed,
            open,
            ..
        } = scratch;
        let seen = |stamp: &[u32], i: usize| stamp[i] == generation;
        gscore[s] = 0.0;
        stamp[s] = generation;
        closed[s] = false;
        open.clear();
        open.push(Node::new(h(s), h(s), s));
        let mut found = false;
        while let Some(Node { i, .. }) = open.pop() {
            let i = i as usize;
            if closed[i] && seen(stamp, i) {
                continue;
            }
            if i == g {
                found = true;
                break;
            }
            closed[i] = true;
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            for (dx, dy, len) in NEIGHBOURS {
                let (nx, ny) = (x + dx, y + dy);
                if nx < wx0 || ny < wy0 || nx > wx1 || ny > wy1 {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if seen(stamp, j) && closed[j] {
                    continue;
                }
                let Some(c) = enter(j) else { continue };
                let cand = gscore[i] + len * c;
                if !seen(stamp, j) || cand < gscore[j] {
                    if !seen(stamp, j) {
                        stamp[j] = generation;
                        closed[j] = false;
                    }
                    gscore[j] = cand;
                    parent[j] = i as u32;
                    let hj = h(j);
                    open.push(Node::new(cand + hj, hj, j));
                }
            }
        }
        if !found {
            return None;
        }
        let mut cells = vec![g];
        let mut c = g;
        while c != s {
            c = parent[c] as usize;
            cells.push(c);
        }
        cells.reverse();
        let mut path: Vec<V2> = cells.iter().map(|&i| self.center(i % w, i / w)).collect();
        path[0] = start;
        *path.last_mut().unwrap() = goal;
        Some(path)
    }
}

impl Grid {
    /// Geodesic distance (m) from `start` to every cell through enterable cells of
    /// `cost` (8-connected, each move weighted by its length only). Infinite where
    /// unreachable.
    pub fn geodesic_from(&self, cost: &[f32], start: V2) -> Vec<f64> {
        let n = self.width * self.height;
        let mut dist = vec![f64::INFINITY; n];
        let Some((sx, sy)) = self.cell_of(start) else {
            return dist;
        };
        let s = sy * self.width + sx;
        let mut open = BinaryHeap::new();
        dist[s] = 0.0;
        open.push(Node::new(0.0, 0.0, s));
        let w = self.width as i64;
        while let Some(Node { f, i, .. }) = open.pop() {
            let i = i as usize;
            if f > dist[i] {
                continue;
            }
            let (x, y) = ((i as i64 % w), (i as i64 / w));
            for (dx, dy, len) in NEIGHBOURS {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= w || ny >= self.height as i64 {
                    continue;
                }
                let j = (ny * w + nx) as usize;
                if !(cost[j] >= 1.0 && cost[j].is_finite()) {
                    continue;
                }
                let d = f + len * self.resolution;
                if d < dist[j] {
                    dist[j] = d;
                    open.push(Node::new(d, 0.0, j));
                }
            }
        }
        dist
    }
}

/// Reusable A* buffers: a generation stamp marks which entries belong to the
/// current search, so nothing is cleared between searches.
#[derive(Debug, Default)]
pub struct AstarScratch {
    g: Vec<f64>,
    parent: Vec<u32>,
    stamp: Vec<u32>,
    closed: Vec<bool>,
    open: BinaryHeap<Node>,
    generation: u32,
}

impl AstarScratch {
    fn prepare(&mut self, n: usize) {
        if self.stamp.len() != n {
            self.g = vec![0.0; n];
            self.parent = vec![u32::MAX; n];
            self.stamp = vec![0; n];
            self.closed = vec![false; n];
            self.generation = 0;
        }
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            self.stamp.iter_mut().for_each(|s| *s = 0);
            self.generation = 1;
        }
    }
}

/// Parameters of one A* query.
#[derive(Debug, Clone, Copy)]
pub struct PlanQuery {
    /// Minimum distance from a path cell to the nearest obstacle (the agent's radius).
    pub clearance: f64,
    pub inflation_radius: f64,
    pub cost_scaling: f64,
    pub cost_weight: f64,
    /// Radius around the start inside which low-clearance (but free) cells may be crossed.
    pub escape_radius: f64,
}

impl PlanQuery {
    /// Cells at least `clearance` from every obstacle, all of equal cost: the
    /// shortest path a disc of that radius can take.
    pub fn clearance(clearance: f64) -> PlanQuery {
        PlanQuery {
            clearance,
            inflation_radius: 0.0,
            cost_scaling: 1.0,
            cost_weight: 0.0,
            escape_radius: 0.0,
        }
    }
}

const NEIGHBOURS: [(i64, i64, f64); 8] = [
    (1, 0, 1.0),
    (-1, 0, 1.0),
    (0, 1, 1.0),
    (0, -1, 1.0),
    (1, 1, std::f64::consts::SQRT_2),
    (1, -1, std::f64::consts::SQRT_2),
    (-1, 1, std::f64::consts::SQRT_2),
    (-1, -1, std::f64::consts::SQRT_2),
];

/// Open-list entry. `key` packs f (high bits) and h (low 20 bits), both
/// non-negative and quantised, so one integer comparison orders the heap: min f,
/// then min h (prefer nodes nearer the goal on plateaus of equal f), then index.
#[derive(Debug)]
struct Node {
    key: u64,
    i: u32,
    f: f64,
}

impl Node {
    fn new(f: f64, h: f64, i: usize) -> Node {
        let fq = (f * 1024.0) as u64;
        let hq = ((h * 16.0) as u64).min((1 << 20) - 1);
        Node {
            key: (fq << 20) | hq,
            i: i as u32,
            f,
        }
    }
}

impl PartialEq for Node {
    fn eq(&self, o: &Self) -> bool {
        self.key == o.key && self.i == o.i
    }
}
impl Eq for Node {}
impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        o.key.cmp(&self.key).then_with(|| o.i.cmp(&self.i))
    }
}
impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Squared Euclidean distance transform (in cells) of a binary grid,
/// Felzenszwalb & Huttenlocher's separable algorithm (exact, linear time).
pub fn edt(occupied: &[bool], width: usize, height: usize) -> Vec<f64> {
    const INF: f64 = 1e20;
    let mut f = vec![INF; width * height];
    // Pass 1 (columns): for a binary image this is the squared distance to the
    // nearest occupied cell in the column, two linear scans.
    for x in 0..width {
        let mut last: Option<usize> = None;
        for y in 0..height {
            if occupied[y * width + x] {
                last = Some(y);
            }
            if let Some(l) = last {
                f[y * width + x] = ((y - l) * (y - l)) as f64;
            }
        }
        let mut next: Option<usize> = None;
        for y in (0..height).rev() {
            if occupied[y * width + x] {
                next = Some(y);
            }
            if let Some(nx) = next {
                let d = ((nx - y) * (nx - y)) as f64;
                if d < f[y * width + x] {
                    f[y * width + x] = d;
                }
            }
        }
    }
    // Pass 2 (rows): lower envelope of parabolas; rows with no finite value stay infinite.
    let mut out = vec![0.0; width];
    let mut v = vec![0usize; width];
    let mut z = vec![0.0; width + 1];
    for y in 0..height {
        let row = &mut f[y * width..(y + 1) * width];
        if row.iter().all(|&d| d >= INF) {
            continue;
        }
        edt_1d(row, &mut out, &mut v, &mut z);
        row.copy_from_slice(&out);
    }
    f
}

fn edt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        loop {
            let p = v[k];
            let s =
                ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
            if s <= z[k] && k > 0 {
                k -= 1;
            } else if s <= z[k] {
                // k == 0 and the new parabola dominates from -inf.
                v[0] = q;
                z[0] = f64::NEG_INFINITY;
                z[1] = f64::INFINITY;
                break;
            } else {
                k += 1;
                v[k] = q;
                z[k] = s;
                z[k + 1] = f64::INFINITY;
                break;
            }
        }
    }
    k = 0;
    for (q, dq) in d.iter_mut().enumerate().take(n) {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let diff = q as f64 - p as f64;
        *dq = diff * diff + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edt_matches_brute_force() {
        let (w, h) = (17, 11);
        let occ: Vec<bool> = (0..w * h).map(|i| (i * 7919) % 23 == 0).collect();
        let d = edt(&occ, w, h);
        for y in 0..h {
            for x in 0..w {
                let mut best = f64::INFINITY;
                for yy in 0..h {
                    for xx in 0..w {
                        if occ[yy * w + xx] {
                            let dd =
                                ((x as f64 - xx as f64).powi(2)) + ((y as f64 - yy as f64).powi(2));
                            best = best.min(dd);
                        }
                    }
                }
                assert_eq!(d[y * w + x], best, "cell {x},{y}");
            }
        }
    }

    /// A 10 m x 6 m room split by a wall at x = 5 with a 1 m gap at the top:
    /// the path must pass through the gap, and its length is close to the
    /// Euclidean detour through the gap centre.
    #[test]
    fn astar_goes_through_the_gap() {
        let res = 0.1;
        let (w, h) = (100, 60);
        let mut occ = vec![false; w * h];
        for y in 0..h {
            for x in 0..w {
                let border = x == 0 || y == 0 || x == w - 1 || y == h - 1;
                let wall = (49..=50).contains(&x) && y < 45;
                if border || wall {
                    occ[y * w + x] = true;
                }
            }
        }
        let g = Grid::from_occupancy(V2::ZERO, res, w, h, occ);
        let q = PlanQuery {
            clearance: 0.25,
            inflation_radius: 0.0,
            cost_scaling: 3.0,
            cost_weight: 0.0,
            escape_radius: 0.0,
        };
        let path = g.astar(v2(2.0, 1.0), v2(8.0, 1.0), &q, None).expect("path");
        assert!(path.iter().any(|p| p.y > 4.5 && (p.x - 5.0).abs() < 0.2));
        let len: f64 = path.windows(2).map(|s| (s[1] - s[0]).length()).sum();
        let detour = (v2(5.0, 5.0) - v2(2.0, 1.0)).length() * 2.0;
        assert!(
            len >= detour - 0.3 && len < detour + 1.0,
            "len {len} detour {detour}"
        );
        for p in &path[1..path.len() - 1] {
            assert!(g.distance_at(*p) >= 0.25 - 1e-6);
        }
        // Block the gap: no path.
        let mut blocked = vec![0f32; w * h];
        for y in 45..60 {
            for x in 45..55 {
                blocked[y * w + x] = f32::INFINITY;
            }
        }
        assert!(
            g.astar(v2(2.0, 1.0), v2(8.0, 1.0), &q, Some(&blocked))
                .is_none()
        );
    }
}
