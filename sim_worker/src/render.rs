//! Top-down pictures of episodes: the map, the global path, the robot's track and
//! the pedestrians' tracks, as PNG (for debugging, reports and, frame by frame,
//! the study's videos).

use crate::map::Map;
use crate::world::World;
use planners::geometry::V2;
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
#[derive(Clone)]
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

    /// The part of the canvas over the world box `[min, max]` (clamped to
    /// the canvas).
    pub fn crop(&self, min: V2, max: V2) -> Canvas {
        let x0 = (((min.x - self.origin.x) / self.px).floor().max(0.0) as usize).min(self.width);
        let x1 = (((max.x - self.origin.x) / self.px).ceil().max(0.0) as usize).min(self.width);
        let top = self.height as f64 - (max.y - self.origin.y) / self.px;
        let bottom = self.height as f64 - (min.y - self.origin.y) / self.px;
        let y0 = (top.floor().max(0.0) as usize).min(self.height);
        let y1 = (bottom.ceil().max(0.0) as usize).min(self.height);
        let (width, height) = (x1.saturating_sub(x0), y1.saturating_sub(y0));
        let mut rgb = Vec::with_capacity(width * height * 3);
        for y in y0..y1 {
            let row = (y * self.width + x0) * 3;
            rgb.extend_from_slice(&self.rgb[row..row + width * 3]);
        }
        Canvas {
            width,
            height,
            rgb,
            origin: V2::new(
                self.origin.x + x0 as f64 * self.px,
                self.origin.y + (self.height - y1) as f64 * self.px,
            ),
            px: self.px,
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

/// A frame of the episode at time `t` (in control steps, fractional: positions
/// are interpolated between the captured steps so the video is smooth).
pub fn render_frame(background: &Canvas, trace: &Trace, t: f64) -> Canvas {
    let mut c = background.clone();
    let n = trace.robot.len();
    if n == 0 {
        return c;
    }
    let k = (t.floor() as usize).min(n - 1);
    let f = if k + 1 < n { t - k as f64 } else { 0.0 };
    let lerp = |a: V2, b: V2| a + (b - a) * f;
    for path in trace.paths.last().into_iter() {
        for s in path.windows(2) {
            c.line(s[0], s[1], [170, 200, 255]);
        }
    }
    // The robot's track so far.
    for s in trace.robot[..=k].windows(2) {
        c.line(s[0].0, s[1].0, [120, 150, 230]);
    }
    c.dot(trace.goal, 0.2, [200, 0, 0]);
    let peds_now = &trace.peds[k.min(trace.peds.len() - 1)];
    let peds_next = &trace.peds[(k + 1).min(trace.peds.len() - 1)];
    for (i, (p, r)) in peds_now.iter().enumerate() {
        let q = peds_next.get(i).map_or(*p, |(q, _)| *q);
        c.dot(lerp(*p, q), *r, [230, 120, 0]);
    }
    let (p0, th0) = trace.robot[k];
    let (p1, th1) = trace.robot[(k + 1).min(n - 1)];
    let p = lerp(p0, p1);
    let dth = (th1 - th0 + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
        - std::f64::consts::PI;
    let th = th0 + dth * f;
    c.dot(p, 0.22, [0, 60, 220]);
    c.line(p, p + V2::new(th.cos(), th.sin()) * 0.4, [255, 255, 255]);
    c
}

/// How much of the map around the episode a video shows.
pub const VIDEO_MARGIN_M: f64 = 3.0;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("ffmpeg not found ({0}); install Debian's ffmpeg (scripts/services.sh does)")]
    NoFfmpeg(std::io::Error),
    #[error("writing frames to ffmpeg: {0}")]
    Pipe(std::io::Error),
    #[error("ffmpeg failed ({status}): {stderr}")]
    Ffmpeg { status: String, stderr: String },
    #[error("the episode has no steps to render")]
    Empty,
    #[error("{0:?}: the video must end in .webm (VP9) or .mp4 (H.264)")]
    Extension(std::path::PathBuf),
}

/// Renders the episode to a video browsers play: WebM/VP9 or MP4/H.264
/// (yuv420p, faststart), encoded by ffmpeg (Debian's package; a
/// well-kept encoder rather than one of our own) from raw RGB frames on its
/// stdin. `fps` frames per second of simulated time; `step_s` the control period.
pub fn write_video(
    map: &Map,
    trace: &Trace,
    px: f64,
    step_s: f64,
    fps: u32,
    out: &Path,
) -> Result<usize, VideoError> {
    use std::io::Write;
    use std::process::{Command, Stdio};
    if trace.robot.is_empty() {
        return Err(VideoError::Empty);
    }
    let codec: &[&str] = match out.extension().and_then(|e| e.to_str()) {
        Some("webm") => &[
            "-c:v",
            "libvpx-vp9",
            "-b:v",
            "0",
            "-crf",
            "38",
            "-deadline",
            "realtime",
            "-cpu-used",
            "8",
            "-row-mt",
            "1",
        ],
        Some("mp4") => &[
            "-c:v",
            "libx264",
            "-preset",
            "veryfast",
            "-crf",
            "26",
            "-movflags",
            "+faststart",
        ],
        _ => return Err(VideoError::Extension(out.to_path_buf())),
    };
    // The view: everything the episode touches, with a margin.
    let (mut lo, mut hi) = (trace.goal, trace.goal);
    let points = trace.robot.iter().map(|(p, _)| *p);
    let peds = trace.peds.iter().flatten().map(|(p, _)| *p);
    for p in points.chain(peds) {
        lo = V2::new(lo.x.min(p.x), lo.y.min(p.y));
        hi = V2::new(hi.x.max(p.x), hi.y.max(p.y));
    }
    let margin = V2::new(VIDEO_MARGIN_M, VIDEO_MARGIN_M);
    let mut background = Canvas::of_map(map, px).crop(lo - margin, hi + margin);
    // yuv420p needs even sizes: crop a pixel if needed.
    let (w, h) = (background.width & !1, background.height & !1);
    let frames_per_step = (fps as f64 * step_s).max(1.0);
    let total = ((trace.robot.len() - 1) as f64 * frames_per_step).round() as usize + 1;
    let size = format!("{w}x{h}");
    let rate = fps.to_string();
    let mut child = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo"])
        .args(["-pix_fmt", "rgb24", "-s", &size, "-r", &rate, "-i", "-"])
        .args(codec)
        .args(["-pix_fmt", "yuv420p"])
        .arg(out)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(VideoError::NoFfmpeg)?;
    {
        let mut stdin = child.stdin.take().expect("piped");
        background
            .rgb
            .truncate(background.width * background.height * 3);
        let mut row = Vec::with_capacity(w * h * 3);
        for i in 0..total {
            let frame = render_frame(&background, trace, i as f64 / frames_per_step);
            row.clear();
            for y in 0..h {
                let start = y * frame.width * 3;
                row.extend_from_slice(&frame.rgb[start..start + w * 3]);
            }
            if let Err(e) = stdin.write_all(&row) {
                drop(stdin);
                let out = child.wait_with_output().map_err(VideoError::Pipe)?;
                return Err(VideoError::Ffmpeg {
                    status: format!("{} after a write error: {e}", out.status),
                    stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
                });
            }
        }
    }
    let res = child.wait_with_output().map_err(VideoError::Pipe)?;
    if !res.status.success() {
        return Err(VideoError::Ffmpeg {
            status: res.status.to_string(),
            stderr: String::from_utf8_lossy(&res.stderr).into_owned(),
        });
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_crop_keeps_world_coordinates() {
        let mut c = Canvas {
            width: 100,
            height: 50,
            rgb: vec![255; 100 * 50 * 3],
            origin: V2::new(-5.0, -2.0),
            px: 0.1,
        };
        let p = V2::new(1.0, 0.5);
        c.dot(p, 0.05, [1, 2, 3]);
        let crop = c.crop(V2::new(0.0, 0.0), V2::new(2.0, 1.0));
        assert_eq!((crop.width, crop.height), (20, 10));
        // The same world point is the same colour in both.
        let (x, y) = crop.to_px(p);
        let i = (y as usize * crop.width + x as usize) * 3;
        assert_eq!(&crop.rgb[i..i + 3], &[1, 2, 3]);
        let (x, y) = c.to_px(p);
        let j = (y as usize * c.width + x as usize) * 3;
        assert_eq!(&c.rgb[j..j + 3], &[1, 2, 3]);
    }
}
