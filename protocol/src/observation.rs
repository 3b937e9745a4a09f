//! The policy's observation, assembled in one place for the simulator and the
//! robot agent (a model trained on one is served to the other: their
//! observations must agree bit for bit).
//!
//! Layout (`float32[history * beams + 5]`): the last `history` scans, oldest
//! first, each `beams` ranges in metres with no return (and anything beyond
//! `range_max`, infinite or NaN) as `range_max`; then v (m/s), w (rad/s); then
//! sin and cos of the waypoint's bearing in the robot frame and its distance
//! (m). While the window fills (an episode's start) the oldest scan is
//! repeated. Beam i of a scan of n beams points at heading + [`beam_angle`]
//! (i, n) = -pi + i 2pi/n: counter-clockwise from straight behind, ROS's
//! `angle_min = -pi`.

use std::collections::VecDeque;

/// The observation's shape: scans in the window, beams per scan, no-return range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationLayout {
    pub history: usize,
    pub beams: usize,
    pub range_max: f32,
}

/// The scalars after the scans: v, w, sin, cos, distance.
pub const SCALARS: usize = 5;

impl ObservationLayout {
    /// The paper's: 4 scans of a 720-beam 360° LiDAR to 3.5 m.
    pub const PAPER: ObservationLayout = ObservationLayout {
        history: 4,
        beams: 720,
        range_max: 3.5,
    };

    /// Length of the flat observation.
    pub fn dim(&self) -> usize {
        self.history * self.beams + SCALARS
    }

    /// The sentence every exported model carries (its card's
    /// `observation_layout`); [`ObservationLayout::from_description`] reads it back.
    pub fn describe(&self) -> String {
        format!(
            "float32[N, {}]: {} scans x {} beams (oldest first, range m, no return = {} m), then v (m/s), w (rad/s), sin(bearing), cos(bearing), distance (m) of the waypoint",
            self.dim(),
            self.history,
            self.beams,
            self.range_max
        )
    }

    /// The layout a [`ObservationLayout::describe`] sentence states, if it is one.
    pub fn from_description(s: &str) -> Option<ObservationLayout> {
        let rest = s.split_once("]: ")?.1;
        let (history, rest) = rest.split_once(" scans x ")?;
        let (beams, rest) = rest.split_once(" beams (oldest first, range m, no return = ")?;
        let (range, _) = rest.split_once(" m)")?;
        let layout = ObservationLayout {
            history: history.parse().ok()?,
            beams: beams.parse().ok()?,
            range_max: range.parse().ok()?,
        };
        (layout.describe() == s).then_some(layout)
    }

    /// Each element's bounds (low, high): the ranges in [0, range_max], v and
    /// w unbounded (the odometry's, which may read beyond the velocity box),
    /// sin and cos in [-1, 1], the distance non-negative: the box a
    /// Gymnasium observation space states.
    pub fn bounds(&self) -> (Vec<f32>, Vec<f32>) {
        let n = self.history * self.beams;
        let mut low = vec![0.0; n];
        let mut high = vec![self.range_max; n];
        low.extend([f32::NEG_INFINITY, f32::NEG_INFINITY, -1.0, -1.0, 0.0]);
        high.extend([f32::INFINITY, f32::INFINITY, 1.0, 1.0, f32::INFINITY]);
        (low, high)
    }

    /// A range as the observation holds it: at most `range_max`, no return
    /// (infinite, NaN, beyond the range) as `range_max`.
    pub fn clip_range(&self, r: f32) -> f32 {
        if r.is_nan() {
            self.range_max
        } else {
            r.min(self.range_max)
        }
    }
}

/// (sin, cos) of the waypoint's bearing in the robot frame and its distance,
/// from the robot's pose (x, y, theta) and the waypoint, both in one frame
/// (the map's, or the odometry's).
pub fn waypoint_features(pose: [f64; 3], waypoint: [f64; 2]) -> [f32; 3] {
    let (dx, dy) = (waypoint[0] - pose[0], waypoint[1] - pose[1]);
    let bearing = wrap_angle(dy.atan2(dx) - pose[2]);
    [
        bearing.sin() as f32,
        bearing.cos() as f32,
        (dx * dx + dy * dy).sqrt() as f32,
    ]
}

/// The direction of beam `i` of a `beams`-beam 360° scan, relative to the
/// robot's heading (counter-clockwise, from -pi).
pub fn beam_angle(i: usize, beams: usize) -> f64 {
    -std::f64::consts::PI + i as f64 * std::f64::consts::TAU / beams as f64
}

/// An angle wrapped into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// The last `history` scans.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanWindow {
    pub layout: ObservationLayout,
    scans: VecDeque<Vec<f32>>,
}

/// A scan that does not fit the layout.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("a scan of {got} beams, the observation takes {want}")]
pub struct BeamCount {
    pub got: usize,
    pub want: usize,
}

impl ScanWindow {
    pub fn new(layout: ObservationLayout) -> ScanWindow {
        ScanWindow {
            layout,
            scans: VecDeque::with_capacity(layout.history + 1),
        }
    }

    /// Adds the newest scan (ranges clipped as the layout says), dropping the
    /// oldest beyond `history`.
    pub fn push(&mut self, ranges: &[f32]) -> Result<(), BeamCount> {
        if ranges.len() != self.layout.beams {
            return Err(BeamCount {
                got: ranges.len(),
                want: self.layout.beams,
            });
        }
        let mut s = if self.scans.len() == self.layout.history {
            self.scans.pop_front().expect("a full window")
        } else {
            Vec::with_capacity(ranges.len())
        };
        s.clear();
        s.extend(ranges.iter().map(|&r| self.layout.clip_range(r)));
        self.scans.push_back(s);
        Ok(())
    }

    /// Starts a new window with this one scan (an episode's first).
    pub fn start(&mut self, ranges: &[f32]) -> Result<(), BeamCount> {
        self.scans.clear();
        self.push(ranges)
    }

    /// Starts over from the newest scan (a new episode, a relocalisation):
    /// the window must not mix two of them.
    pub fn restart(&mut self) {
        while self.scans.len() > 1 {
            self.scans.pop_front();
        }
    }

    pub fn len(&self) -> usize {
        self.scans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    /// The newest scan.
    pub fn latest(&self) -> Option<&[f32]> {
        self.scans.back().map(Vec::as_slice)
    }

    /// The flat observation with this velocity (v, w) and these waypoint
    /// features; None before the first scan.
    pub fn observation(&self, velocity: [f64; 2], waypoint: [f32; 3]) -> Option<Vec<f32>> {
        let oldest = self.scans.front()?;
        let mut v = Vec::with_capacity(self.layout.dim());
        for _ in self.scans.len()..self.layout.history {
            v.extend_from_slice(oldest);
        }
        for s in &self.scans {
            v.extend_from_slice(s);
        }
        v.extend_from_slice(&[velocity[0] as f32, velocity[1] as f32]);
        v.extend_from_slice(&waypoint);
        Some(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: ObservationLayout = ObservationLayout {
        history: 3,
        beams: 4,
        range_max: 3.5,
    };

    #[test]
    fn the_window_pads_with_the_oldest_scan_and_clips_ranges() {
        let mut w = ScanWindow::new(SMALL);
        assert!(w.observation([0.0; 2], [0.0; 3]).is_none());
        w.push(&[1.0, f32::INFINITY, 9.0, f32::NAN]).unwrap();
        w.push(&[2.0; 4]).unwrap();
        let o = w.observation([0.5, 0.1], [0.6, 0.8, 5.0]).unwrap();
        assert_eq!(o.len(), SMALL.dim());
        assert_eq!(&o[..4], &[1.0, 3.5, 3.5, 3.5]);
        assert_eq!(&o[4..8], &o[..4]);
        assert_eq!(&o[8..12], &[2.0; 4]);
        assert_eq!(&o[12..], &[0.5, 0.1, 0.6, 0.8, 5.0]);
        for k in 3..6 {
            w.push(&[k as f32; 4]).unwrap();
        }
        assert_eq!(w.len(), 3);
        let o = w.observation([0.0; 2], [0.0; 3]).unwrap();
        assert_eq!((o[0], o[4], o[8]), (3.0, 3.5, 3.5));
        w.restart();
        let o = w.observation([0.0; 2], [0.0; 3]).unwrap();
        assert!(o[..12].iter().all(|&r| r == 3.5), "{o:?}");
        assert_eq!(w.push(&[1.0; 5]), Err(BeamCount { got: 5, want: 4 }));
    }

    #[test]
    fn every_observation_lies_within_the_layouts_bounds() {
        let (low, high) = SMALL.bounds();
        assert_eq!((low.len(), high.len()), (SMALL.dim(), SMALL.dim()));
        let mut w = ScanWindow::new(SMALL);
        w.push(&[0.0, f32::INFINITY, 9.0, f32::NAN]).unwrap();
        let o = w
            .observation([-0.2, 1.5], waypoint_features([0.0; 3], [-3.0, 0.0]))
            .unwrap();
        for (i, x) in o.iter().enumerate() {
            assert!(low[i] <= *x && *x <= high[i], "{i}: {x}");
        }
        assert_eq!(high[..12], [3.5; 12]);
    }

    #[test]
    fn waypoint_features_are_bearing_and_distance_in_the_robot_frame() {
        // Robot at (1, 1) facing +y; waypoint 3 m ahead and 4 m to its right.
        let f = waypoint_features([1.0, 1.0, std::f64::consts::FRAC_PI_2], [5.0, 4.0]);
        let b = (-4f64).atan2(3.0);
        assert!((f[0] - b.sin() as f32).abs() < 1e-6, "{f:?}");
        assert!((f[1] - b.cos() as f32).abs() < 1e-6, "{f:?}");
        assert_eq!(f[2], 5.0);
        for a in [-10.0, -3.2, 0.0, 3.2, 7.0, std::f64::consts::PI] {
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI && w <= std::f64::consts::PI);
        }
    }

    #[test]
    fn the_description_round_trips() {
        for l in [ObservationLayout::PAPER, SMALL] {
            assert_eq!(ObservationLayout::from_description(&l.describe()), Some(l));
        }
        assert_eq!(ObservationLayout::PAPER.dim(), 2885);
        assert!(ObservationLayout::from_description("float32[N, 9]: nonsense").is_none());
        let wrong_dim = ObservationLayout::PAPER.describe().replace("2885", "2886");
        assert!(ObservationLayout::from_description(&wrong_dim).is_none());
    }
}
