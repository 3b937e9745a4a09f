//! Top-down pictures of episodes: the map, the global path, the robot's track and
//! the pedestrians' tracks, as PNG (for debugging, reports and, frame by frame,
//! the study's videos).

use crate::geometry::V2;
use crate::map::Map;
use crate::world::World;
use std::path::Path;

/// Positions captured every control step.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    pub robot: Vec<(V2, f64)>,
    pub peds: Vec<Vec<(V2, f64)>>,
    pub paths: Vec<Vec<V2>>,
    pub goal: V2,
}

impl Trace {
    pub fn capture(&mut self, world: &World) {
        self.robot
            .push((world.robot.pose.pos(), world.robot.pose.theta));
        self.peds
            .push(world.peds.iter().map(|p| (p.pos, p.radius)).collect());
        if self
            .paths
            .last()
            .is_none_or(|p| p.last() != world.path.last() || p.len() != world.path.len())
        {
            self.paths.push(world.path.clone());
        }
        self.goal = world.goal;
    }
}

/// An RGB canvas over the map at the fine grid's resolution (or coarser by `scale`).
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    origin: V2,
    px: f64,
}

impl Canvas {
    pub fn of_map(map: &Map, px: f64) -> Canvas {
        let width = ((map.max.x - map.min.x) / px).ceil() as usize;
        let height = ((map.max.y - map.min.y) / px).ceil() as usize;
        let mut rgb = vec![255u8; width * height * 3];
        for y in 0..height {
            for x in 0..width {
                let p = map.min
                    + V2::new(
                        (x as f64 + 0.5) * px,
                        (map.max.y - map.min.y) - (y as f64 + 0.5) * px,
                    );
                if let Some((cx, cy)) = map.fine.cell_of(p)
                    && map.fine.occupied[cy * map.fine.width + cx]
                {
                    let i = (y * width + x) * 3;
                    rgb[i..i + 3].copy_from_slice(&[40, 40, 40]);
                }
            }
        }
        Canvas {
            width,
            height,
            rgb,
            origin: map.min,
            px,
        }
    }

    fn to_px(&self, p: V2) -> (f64, f64) {
        (
            (p.x - self.origin.x) / self.px,
            self.height as f64 - (p.y - self.origin.y) / self.px,
        )
    }

    pub fn dot(&mut self, p: V2, radius_m: f64, color: [u8; 3]) {
        let (cx, cy) = self.to_px(p);
        let r = (radius_m / self.px).max(1.0);
        for y in (cy - r).floor() as i64..=(cy + r).ceil() as i64 {
            for x in (cx - r).floor() as i64..=(cx + r).ceil() as i64 {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    self.set(x, y, color);
                }
            }
        }
    }

    pub fn line(&mut self, a: V2, b: V2, color: [u8; 3]) {
        let (ax, ay) = self.to_px(a);
        let (bx, by) = self.to_px(b);
        let n = ((bx - ax).abs().max((by - ay).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.set(
                (ax + (bx - ax) * t) as i64,
                (ay + (by - ay) * t) as i64,
                color,
            );
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        let file = std::fs::File::create(path)?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(file),
            self.width as u32,
            self.height as u32,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        w.write_image_data(&self.rgb)
            .map_err(std::io::Error::other)?;
        Ok(())
    }
}

/// The whole episode in one picture.
pub fn render_trace(map: &Map, trace: &Trace, px: f64) -> Canvas {
    let mut c = Canvas::of_map(map, px);
    for path in &trace.paths {
        for s in path.windows(2) {
            c.line(s[0], s[1], [170, 200, 255]);
        }
    }
    let n = trace.peds.len().max(1);
    for (k, peds) in trace.peds.iter().enumerate() {
        let fade = (230.0 - 130.0 * k as f64 / n as f64) as u8;
        for (p, _) in peds {
            c.dot(*p, 0.04, [255, fade, 60]);
        }
    }
    if let Some(last) = trace.peds.last() {
        for (p, r) in last {
            c.dot(*p, *r, [230, 120, 0]);
        }
    }
    for s in trace.robot.windows(2) {
        c.line(s[0].0, s[1].0, [0, 60, 220]);
    }
    if let Some((p, _)) = trace.robot.first() {
        c.dot(*p, 0.15, [0, 160, 0]);
    }
    if let Some((p, _)) = trace.robot.last() {
        c.dot(*p, 0.22, [0, 60, 220]);
    }
    c.dot(trace.goal, 0.2, [200, 0, 0]);
    c
}
