//! Maps: Tether's TOML floor-plan format and ROS map_server maps (YAML + PGM).
//!
//! The TOML format (documented in `maps/README.md`) describes walls with door
//! openings, furniture as boxes and discs, rooms, pedestrian goals and named
//! scenarios. A ROS map is an occupancy image; its occupied cells become boxes
//! (merged row runs) so that both formats feed the same parry2d scene.

pub use crate::pedestrians::PedKind;
use crate::pedestrians::ped_query;
use planners::geometry::{StaticScene, StaticShape, V2, v2};
use planners::grid::Grid;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum MapError {
    #[error("cannot read map file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("map file {path} is not valid TOML for a Tether map: {message}")]
    Toml { path: PathBuf, message: String },
    #[error("ROS map YAML {path} is invalid: {message}")]
    Yaml { path: PathBuf, message: String },
    #[error("PGM image {path} is invalid: {message}")]
    Pgm { path: PathBuf, message: String },
    #[error("map {map}: {message}")]
    Invalid { map: String, message: String },
}

fn invalid(map: &str, message: impl Into<String>) -> MapError {
    MapError::Invalid {
        map: map.to_string(),
        message: message.into(),
    }
}

/// A straight wall from `from` to `to`, with door openings along it.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    pub from: [f64; 2],
    pub to: [f64; 2],
    /// Each door is (distance from `from` to the opening's centre, opening width), metres.
    #[serde(default)]
    pub doors: Vec<[f64; 2]>,
    pub thickness: Option<f64>,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    #[serde(default)]
    pub name: String,
    pub center: [f64; 2],
    pub size: [f64; 2],
    /// Degrees, counter-clockwise.
    #[serde(default)]
    pub angle: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DiscSpec {
    #[serde(default)]
    pub name: String,
    pub center: [f64; 2],
    pub radius: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RoomSpec {
    pub name: String,
    pub min: [f64; 2],
    pub max: [f64; 2],
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioPedSpec {
    pub start: [f64; 2],
    pub goal: [f64; 2],
    #[serde(default = "default_kind")]
    pub kind: PedKind,
    /// Desired walking speed, m/s (default by kind).
    pub speed: Option<f64>,
    /// Seconds the pedestrian waits before walking.
    #[serde(default)]
    pub delay: f64,
}

fn default_kind() -> PedKind {
    PedKind::Walker
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// x, y (m), heading (degrees).
    pub start: [f64; 3],
    pub goal: [f64; 2],
    pub max_steps: Option<usize>,
    #[serde(default)]
    pub pedestrian: Vec<ScenarioPedSpec>,
}

/// The TOML map file, as written.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MapSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// min_x, min_y, max_x, max_y.
    pub bounds: [f64; 4],
    #[serde(default = "default_thickness")]
    pub wall_thickness: f64,
    #[serde(default)]
    pub wall: Vec<WallSpec>,
    #[serde(default, rename = "box")]
    pub boxes: Vec<BoxSpec>,
    #[serde(default, rename = "disc")]
    pub discs: Vec<DiscSpec>,
    #[serde(default, rename = "room")]
    pub rooms: Vec<RoomSpec>,
    #[serde(default)]
    pub pedestrian_goals: Vec<[f64; 2]>,
    #[serde(default, rename = "scenario")]
    pub scenarios: Vec<ScenarioSpec>,
}

fn default_thickness() -> f64 {
    0.15
}

#[derive(Debug, Clone)]
pub struct Room {
    pub name: String,
    pub min: V2,
    pub max: V2,
}

impl Room {
    pub fn contains(&self, p: V2) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

/// A loaded map, ready for simulation.
#[derive(Debug, Clone)]
pub struct Map {
    pub name: String,
    pub min: V2,
    pub max: V2,
    pub scene: StaticScene,
    /// 0.05 m distance field: costmap static layer, pedestrian obstacle force.
    pub fine: Grid,
    /// 0.1 m grid for A* (global planner and pedestrian routes).
    pub plan: Grid,
    pub rooms: Vec<Room>,
    pub pedestrian_goals: Vec<V2>,
    pub scenarios: Vec<ScenarioSpec>,
    /// Width of every door opening the map declares (m); empty for maps without
    /// declared doors (e.g. a ROS occupancy grid).
    pub door_widths: Vec<f64>,
    /// Pedestrian routes between goals, computed on first use and shared by every
    /// world on this map (A* results are deterministic, so sharing changes nothing).
    pub routes: Arc<RouteCache>,
}

/// A pedestrian route, shared between worlds.
pub type Route = Arc<Vec<V2>>;

#[derive(Debug, Default)]
pub struct RouteCache {
    costs: Mutex<HashMap<[u64; 5], Arc<Vec<f32>>>>,
    routes: Mutex<HashMap<(usize, usize), Option<Route>>>,
}

impl Map {
    /// The planning grid's cost field for `q`, computed once per distinct query.
    pub fn cost_field(&self, q: &planners::grid::PlanQuery) -> Arc<Vec<f32>> {
        let key = [
            q.clearance,
            q.inflation_radius,
            q.cost_scaling,
            q.cost_weight,
            q.escape_radius,
        ]
        .map(f64::to_bits);
        let mut costs = self.routes.costs.lock().expect("cost cache lock");
        costs
            .entry(key)
            .or_insert_with(|| Arc::new(self.plan.cost_field(q)))
            .clone()
    }

    /// A* on the planning grid with a cached cost field.
    pub fn plan_path(&self, a: V2, b: V2, q: &planners::grid::PlanQuery) -> Option<Vec<V2>> {
        let cost = self.cost_field(q);
        thread_local! {
            static SCRATCH: std::cell::RefCell<planners::grid::AstarScratch> = Default::default();
        }
        SCRATCH.with(|s| {
            self.plan.astar_with(
                &cost,
                a,
                b,
                q.escape_radius,
                None,
                None,
                &mut s.borrow_mut(),
            )
        })
    }

    /// Compute every pedestrian route now (on all cores).
    pub fn warm_routes(&self, radius: f64) {
        use rayon::prelude::*;
        let n = self.pedestrian_goals.len();
        (0..n * n)
            .into_par_iter()
            .filter(|k| k / n != k % n)
            .for_each(|k| {
                self.pedestrian_route(k / n, k % n, radius);
            });
    }

    /// Route between pedestrian goals `from` and `to` for bodies up to `radius`.
    pub fn pedestrian_route(&self, from: usize, to: usize, radius: f64) -> Option<Arc<Vec<V2>>> {
        if let Some(r) = self
            .routes
            .routes
            .lock()
            .expect("route cache lock")
            .get(&(from, to))
        {
            return r.clone();
        }
        let q = ped_query(radius);
        let (a, b) = (
            *self.pedestrian_goals.get(from)?,
            *self.pedestrian_goals.get(to)?,
        );
        let r = self.plan_path(a, b, &q).map(Arc::new);
        self.routes
            .routes
            .lock()
            .expect("route cache lock")
            .insert((from, to), r.clone());
        r
    }
}

pub const FINE_RESOLUTION: f64 = 0.05;
pub const PLAN_RESOLUTION: f64 = 0.1;

impl Map {
    /// Load a map by extension: `.toml` (Tether) or `.yaml`/`.yml` (ROS map_server).
    pub fn load(path: &Path) -> Result<Map, MapError> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("yaml") | Some("yml") => Self::load_ros(path),
            _ => Self::load_toml(path),
        }
    }

    pub fn load_toml(path: &Path) -> Result<Map, MapError> {
        let text = std::fs::read_to_string(path).map_err(|source| MapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let spec: MapSpec = toml::from_str(&text).map_err(|e| MapError::Toml {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_spec(&spec)
    }

    /// The hospital floor shipped with Tether (compiled in, so tests and the quick
    /// start need no path).
    pub fn hospital() -> Map {
        let spec: MapSpec = toml::from_str(include_str!("../../maps/hospital.toml"))
            .expect("the shipped hospital map parses");
        Self::from_spec(&spec).expect("the shipped hospital map is valid")
    }

    pub fn from_spec(spec: &MapSpec) -> Result<Map, MapError> {
        let name = spec.name.as_str();
        let [x0, y0, x1, y1] = spec.bounds;
        if !spec.bounds.iter().all(|v| v.is_finite()) || x1 <= x0 || y1 <= y0 {
            return Err(invalid(
                name,
                format!("bounds {:?} must be finite with min < max", spec.bounds),
            ));
        }
        if (x1 - x0) * (y1 - y0) > 1.0e6 {
            return Err(invalid(name, "bounds larger than 1 km^2 are not supported"));
        }
        if !(spec.wall_thickness > 0.0 && spec.wall_thickness < 2.0) {
            return Err(invalid(
                name,
                format!("wall_thickness {} must be in (0, 2) m", spec.wall_thickness),
            ));
        }
        let mut shapes = Vec::new();
        for (i, w) in spec.wall.iter().enumerate() {
            wall_shapes(name, i, w, spec.wall_thickness, &mut shapes)?;
        }
        for (i, b) in spec.boxes.iter().enumerate() {
            let ok = b.center.iter().chain(&b.size).all(|v| v.is_finite())
                && b.size[0] > 0.0
                && b.size[1] > 0.0
                && b.angle.is_finite();
            if !ok {
                return Err(invalid(
                    name,
                    format!(
                        "box #{i} ({}) needs finite centre and positive size",
                        b.name
                    ),
                ));
            }
            shapes.push(StaticShape::rect(
                v2(b.center[0], b.center[1]),
                v2(b.size[0] / 2.0, b.size[1] / 2.0),
                b.angle.to_radians(),
            ));
        }
        for (i, d) in spec.discs.iter().enumerate() {
            if !(d.center.iter().all(|v| v.is_finite()) && d.radius > 0.0 && d.radius.is_finite()) {
                return Err(invalid(
                    name,
                    format!(
                        "disc #{i} ({}) needs finite centre and positive radius",
                        d.name
                    ),
                ));
            }
            shapes.push(StaticShape::disc(v2(d.center[0], d.center[1]), d.radius));
        }
        let min = v2(x0, y0);
        let max = v2(x1, y1);
        let rooms = spec
            .rooms
            .iter()
            .map(|r| Room {
                name: r.name.clone(),
                min: v2(r.min[0], r.min[1]),
                max: v2(r.max[0], r.max[1]),
            })
            .collect();
        let goals = spec
            .pedestrian_goals
            .iter()
            .map(|g| v2(g[0], g[1]))
            .collect();
        let mut map = Self::assemble(
            spec.name.clone(),
            shapes,
            min,
            max,
            rooms,
            goals,
            spec.scenarios.clone(),
        );
        for g in &map.pedestrian_goals {
            if map.fine.distance_at(*g) < 0.3 {
                return Err(invalid(
                    name,
                    format!(
                        "pedestrian goal ({:.2}, {:.2}) is inside or touching an obstacle",
                        g.x, g.y
                    ),
                ));
            }
        }
        for s in &map.scenarios {
            for (what, p) in [
                ("start", v2(s.start[0], s.start[1])),
                ("goal", v2(s.goal[0], s.goal[1])),
            ] {
                if !p.x.is_finite() || !p.y.is_finite() || map.fine.distance_at(p) < 0.25 {
                    return Err(invalid(
                        name,
                        format!(
                            "scenario {}: {what} ({:.2}, {:.2}) is inside an obstacle or off the map",
                            s.name, p.x, p.y
                        ),
                    ));
                }
            }
        }
        map.door_widths = spec
            .wall
            .iter()
            .flat_map(|w| w.doors.iter().map(|d| d[1]))
            .collect();
        Ok(map)
    }

    fn assemble(
        name: String,
        shapes: Vec<StaticShape>,
        min: V2,
        max: V2,
        rooms: Vec<Room>,
        pedestrian_goals: Vec<V2>,
        scenarios: Vec<ScenarioSpec>,
    ) -> Map {
        let scene = StaticScene::new(shapes, min, max);
        let fine = Grid::rasterize(&scene, min, max, FINE_RESOLUTION);
        let plan = Grid::rasterize(&scene, min, max, PLAN_RESOLUTION);
        Map {
            name,
            min,
            max,
            scene,
            fine,
            plan,
            rooms,
            pedestrian_goals,
            scenarios,
            door_widths: Vec::new(),
            routes: Arc::new(RouteCache::default()),
        }
    }

    pub fn scenario(&self, name: &str) -> Option<&ScenarioSpec> {
        self.scenarios.iter().find(|s| s.name == name)
    }

    pub fn room_of(&self, p: V2) -> Option<usize> {
        self.rooms.iter().position(|r| r.contains(p))
    }

    /// Load a ROS map_server map: a YAML file naming a PGM image.
    pub fn load_ros(yaml_path: &Path) -> Result<Map, MapError> {
        let text = std::fs::read_to_string(yaml_path).map_err(|source| MapError::Io {
            path: yaml_path.to_path_buf(),
            source,
        })?;
        let meta: RosMapYaml = serde_yaml_ng::from_str(&text).map_err(|e| MapError::Yaml {
            path: yaml_path.to_path_buf(),
            message: e.to_string(),
        })?;
        let yerr = |m: String| MapError::Yaml {
            path: yaml_path.to_path_buf(),
            message: m,
        };
        if !(meta.resolution > 0.0 && meta.resolution.is_finite()) {
            return Err(yerr(format!(
                "resolution {} must be positive",
                meta.resolution
            )));
        }
        if meta.origin.len() < 2 || !meta.origin.iter().all(|v| v.is_finite()) {
            return Err(yerr("origin must be [x, y, yaw] with finite values".into()));
        }
        if meta.origin.get(2).is_some_and(|yaw| *yaw != 0.0) {
            return Err(yerr(
                "rotated map origins (yaw != 0) are not supported".into(),
            ));
        }
        if !(0.0..=1.0).contains(&meta.occupied_thresh)
            || !(0.0..=1.0).contains(&meta.free_thresh)
            || meta.free_thresh > meta.occupied_thresh
        {
            return Err(yerr(format!(
                "thresholds free {} / occupied {} must satisfy 0 <= free <= occupied <= 1",
                meta.free_thresh, meta.occupied_thresh
            )));
        }
        let image_path = yaml_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(&meta.image);
        let bytes = std::fs::read(&image_path).map_err(|source| MapError::Io {
            path: image_path.clone(),
            source,
        })?;
        let pgm = parse_pgm(&bytes).map_err(|e| MapError::Pgm {
            path: image_path.clone(),
            message: e.0,
        })?;
        let (w, h) = (pgm.width, pgm.height);
        // map_server trinary mode: occupied above occupied_thresh, unknown between the
        // thresholds. Unknown space is treated as an obstacle: the robot cannot drive there.
        let blocked: Vec<bool> = (0..w * h)
            .map(|i| {
                let raw = pgm.pixels[i] as f64 / pgm.max_value as f64;
                let occ = if meta.negate != 0 { raw } else { 1.0 - raw };
                occ > meta.free_thresh
            })
            .collect();
        let res = meta.resolution;
        let origin = v2(meta.origin[0], meta.origin[1]);
        // Merge each row's runs of blocked pixels into one box; image row 0 is the top.
        let mut shapes = Vec::new();
        for row in 0..h {
            let y = origin.y + (h - 1 - row) as f64 * res;
            let mut x = 0;
            while x < w {
                if blocked[row * w + x] {
                    let start = x;
                    while x < w && blocked[row * w + x] {
                        x += 1;
                    }
                    let len = (x - start) as f64 * res;
                    shapes.push(StaticShape::rect(
                        v2(origin.x + start as f64 * res + len / 2.0, y + res / 2.0),
                        v2(len / 2.0, res / 2.0),
                        0.0,
                    ));
                } else {
                    x += 1;
                }
            }
        }
        let min = origin;
        let max = origin + v2(w as f64 * res, h as f64 * res);
        let name = yaml_path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "ros_map".into());
        let mut map = Self::assemble(name, shapes, min, max, Vec::new(), Vec::new(), Vec::new());
        map.pedestrian_goals = sample_free_points(&map, 20, 0.6, 0x5eed);
        Ok(map)
    }
}

/// A map as ROS map_server's files: the YAML and the binary PGM it names.
#[derive(Debug, Clone, PartialEq)]
pub struct RosMapFiles {
    pub yaml: String,
    pub pgm: Vec<u8>,
}

/// What map_saver writes: occupied 0, free 254, read back in trinary mode
/// with its default thresholds.
const ROS_OCCUPIED: u8 = 0;
const ROS_FREE: u8 = 254;

impl Map {
    /// The map rasterised for ROS map_server at `resolution` m per pixel, the
    /// YAML naming `image`. Conservative: a pixel is occupied when any shape
    /// reaches into its square (tested by the disc through its corners), so
    /// nothing solid reads as free; a map loaded back from these files
    /// ([`Map::load_ros`]) has every obstacle, thin walls a pixel thicker.
    pub fn to_ros(&self, image: &str, resolution: f64) -> Result<RosMapFiles, MapError> {
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(invalid(
                &self.name,
                format!("the export's resolution {resolution} must be positive"),
            ));
        }
        let size = self.max - self.min;
        let (w, h) = (
            (size.x / resolution).ceil() as usize,
            (size.y / resolution).ceil() as usize,
        );
        let corner = resolution * std::f64::consts::FRAC_1_SQRT_2;
        let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
        // Image row 0 is the top of the map (map_server's convention).
        for row in 0..h {
            let y = self.min.y + ((h - 1 - row) as f64 + 0.5) * resolution;
            pgm.extend((0..w).map(|col| {
                let x = self.min.x + (col as f64 + 0.5) * resolution;
                if self.scene.disc_collides(v2(x, y), corner) {
                    ROS_OCCUPIED
                } else {
                    ROS_FREE
                }
            }));
        }
        let yaml = format!(
            "image: {image}\nresolution: {resolution}\norigin: [{}, {}, 0.0]\nnegate: 0\noccupied_thresh: {}\nfree_thresh: {}\nmode: trinary\n",
            self.min.x,
            self.min.y,
            default_occ(),
            default_free()
        );
        Ok(RosMapFiles { yaml, pgm })
    }
}

fn wall_shapes(
    map: &str,
    index: usize,
    w: &WallSpec,
    default_t: f64,
    out: &mut Vec<StaticShape>,
) -> Result<(), MapError> {
    let a = v2(w.from[0], w.from[1]);
    let b = v2(w.to[0], w.to[1]);
    let t = w.thickness.unwrap_or(default_t);
    let len = (b - a).length();
    if !(a.is_finite() && b.is_finite()) || len < 1e-6 {
        return Err(invalid(
            map,
            format!(
                "wall #{index} from {:?} to {:?} has zero length or non-finite ends",
                w.from, w.to
            ),
        ));
    }
    if !(t > 0.0 && t.is_finite()) {
        return Err(invalid(
            map,
            format!("wall #{index} thickness {t} must be positive"),
        ));
    }
    let dir = (b - a) / len;
    let angle = dir.y.atan2(dir.x);
    let mut doors: Vec<(f64, f64)> = w
        .doors
        .iter()
        .map(|d| (d[0] - d[1] / 2.0, d[0] + d[1] / 2.0))
        .collect();
    doors.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut cursor = 0.0;
    for (i, &(s, e)) in doors.iter().enumerate() {
        if !(s.is_finite() && e.is_finite()) || s < cursor - 1e-9 || e > len + 1e-9 || e <= s {
            return Err(invalid(
                map,
                format!(
                    "wall #{index}: door {i} [{s:.2}, {e:.2}] overlaps another door or leaves the wall (length {len:.2})"
                ),
            ));
        }
        push_segment(a, dir, angle, cursor, s, t, out);
        cursor = e;
    }
    push_segment(a, dir, angle, cursor, len, t, out);
    Ok(())
}

fn push_segment(a: V2, dir: V2, angle: f64, s: f64, e: f64, t: f64, out: &mut Vec<StaticShape>) {
    // Extend each piece by half the thickness at both ends so corners close.
    let (s, e) = (s - t / 2.0, e + t / 2.0);
    if e - s <= 1e-6 {
        return;
    }
    let c = a + dir * ((s + e) / 2.0);
    out.push(StaticShape::rect(c, v2((e - s) / 2.0, t / 2.0), angle));
}

/// Deterministic sample of free points with at least `clearance` to obstacles.
pub fn sample_free_points(map: &Map, n: usize, clearance: f64, seed: u64) -> Vec<V2> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for _ in 0..n * 200 {
        if out.len() >= n {
            break;
        }
        let p = v2(
            rng.random_range(map.min.x..map.max.x),
            rng.random_range(map.min.y..map.max.y),
        );
        if map.fine.distance_at(p) >= clearance {
            out.push(p);
        }
    }
    out
}

#[derive(Debug, Deserialize)]
struct RosMapYaml {
    image: String,
    resolution: f64,
    origin: Vec<f64>,
    #[serde(default)]
    negate: i64,
    #[serde(default = "default_occ")]
    occupied_thresh: f64,
    #[serde(default = "default_free")]
    free_thresh: f64,
    #[serde(default)]
    #[allow(dead_code)]
    mode: Option<String>,
}

fn default_occ() -> f64 {
    0.65
}
fn default_free() -> f64 {
    0.196
}

#[derive(Debug)]
pub struct Pgm {
    pub width: usize,
    pub height: usize,
    pub max_value: u32,
    pub pixels: Vec<u16>,
}

/// Why a PGM image could not be read.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{0}")]
pub struct PgmError(pub String);

impl From<String> for PgmError {
    fn from(s: String) -> PgmError {
        PgmError(s)
    }
}

impl From<&str> for PgmError {
    fn from(s: &str) -> PgmError {
        PgmError(s.to_string())
    }
}

/// Parse a binary (P5) or ASCII (P2) PGM image. Written by hand: it is a
/// thirty-line format, and the image crates pull in a dozen codecs for it.
pub fn parse_pgm(bytes: &[u8]) -> Result<Pgm, PgmError> {
    let mut pos = 0usize;
    let token = |pos: &mut usize| -> Result<String, PgmError> {
        loop {
            while *pos < bytes.len() && bytes[*pos].is_ascii_whitespace() {
                *pos += 1;
            }
            if *pos < bytes.len() && bytes[*pos] == b'#' {
                while *pos < bytes.len() && bytes[*pos] != b'\n' {
                    *pos += 1;
                }
                continue;
            }
            break;
        }
        let start = *pos;
        while *pos < bytes.len() && !bytes[*pos].is_ascii_whitespace() {
            *pos += 1;
        }
        if start == *pos {
            return Err(PgmError::from("unexpected end of header"));
        }
        Ok(String::from_utf8_lossy(&bytes[start..*pos]).into_owned())
    };
    let magic = token(&mut pos)?;
    if magic != "P5" && magic != "P2" {
        return Err(PgmError::from(format!(
            "magic number {magic:?}: expected P5 (binary) or P2 (ASCII) greyscale"
        )));
    }
    let num = |s: String, what: &str| {
        s.parse::<usize>()
            .map_err(|_| PgmError(format!("{what} {s:?} is not a number")))
    };
    let width = num(token(&mut pos)?, "width")?;
    let height = num(token(&mut pos)?, "height")?;
    let max_value = num(token(&mut pos)?, "maxval")? as u32;
    if width == 0 || height == 0 || width * height > 100_000_000 {
        return Err(PgmError::from(format!(
            "image size {width}x{height} out of range"
        )));
    }
    if max_value == 0 || max_value > 65535 {
        return Err(PgmError::from(format!(
            "maxval {max_value} out of range 1..=65535"
        )));
    }
    let n = width * height;
    let mut pixels = Vec::with_capacity(n);
    if magic == "P5" {
        pos += 1; // single whitespace after maxval
        let bpp = if max_value < 256 { 1 } else { 2 };
        let data = bytes.get(pos..pos + n * bpp).ok_or_else(|| {
            PgmError::from(format!(
                "pixel data truncated: {} bytes for {width}x{height}, need {}",
                bytes.len().saturating_sub(pos),
                n * bpp
            ))
        })?;
        if bpp == 1 {
            pixels.extend(data.iter().map(|&b| b as u16));
        } else {
            pixels.extend(data.chunks(2).map(|c| u16::from_be_bytes([c[0], c[1]])));
        }
    } else {
        for i in 0..n {
            let v = num(
                token(&mut pos)
                    .map_err(|_| PgmError(format!("pixel data truncated at pixel {i} of {n}")))?,
                "pixel",
            )?;
            pixels.push(v as u16);
        }
    }
    if pixels.iter().any(|&p| p as u32 > max_value) {
        return Err(PgmError::from("a pixel exceeds maxval"));
    }
    Ok(Pgm {
        width,
        height,
        max_value,
        pixels,
    })
}
