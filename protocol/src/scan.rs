//! Any scanner's scan as the model's: a fan of beams (any count, field of
//! view, direction, range limits, as a ROS LaserScan describes it) onto the
//! observation's `beams` directions over 360°
//! ([`crate::observation::beam_angle`]), at the observation's `range_max`.
//! The robot agent reads a ROS LaserScan through it, and the simulator's
//! other scanners go through it the same way.
//!
//! - A return is valid when it is finite and within the scanner's own
//!   `[range_min, range_max]`. +inf or beyond `range_max` is no return
//!   (REP 117: nothing in range), written as the observation's `range_max`.
//!   NaN, -inf or below `range_min` is not a distance (an error, or too close
//!   to measure): a model beam with only such returns is NaN, which the
//!   observation reads as no return and the safety layer never as free
//!   space: a run of a few such beams as the nearer reading around it, a
//!   longer run as blocked ([`certificate::shield`]; an object too close to
//!   measure covers many beams at that distance).
//! - Each source beam falls in the model beam nearest its direction; a model
//!   beam with several takes the nearest obstacle (the conservative choice for
//!   a denser scanner).
//! - A model beam with no source beam of its own (a sparser scanner) takes
//!   the nearest source beam's value if that beam is within one source
//!   increment; outside the scanner's field of view nothing was seen, and it
//!   is NaN as well.
//! - A scan whose angle fields do not describe its beams (zero beams, a zero
//!   or non-finite increment, `angle_max` not `angle_min + (n-1) increment`
//!   within half an increment, a field of view over 360°) is refused with the
//!   reason: the robot then falls back, it does not act on a guess.

use crate::observation::{beam_angle, wrap_angle};

/// Where a scan's beams point and what it can measure (a ROS LaserScan's
/// fields): beam j points at `angle_min + j * angle_increment` from the
/// scanner's x axis, and `angle_max` is the last beam's direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanGeometry {
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub range_min: f32,
    pub range_max: f32,
}

impl ScanGeometry {
    /// `beams` beams evenly over `fov` radians centred on the x axis, both
    /// ends included (a 270° scanner of 1440 beams), up to `range_max`.
    pub fn fan(fov: f64, beams: usize, range_min: f32, range_max: f32) -> ScanGeometry {
        let inc = if beams > 1 {
            fov / (beams - 1) as f64
        } else {
            0.0
        };
        ScanGeometry {
            angle_min: (-fov / 2.0) as f32,
            angle_max: (-fov / 2.0 + inc * (beams.max(1) - 1) as f64) as f32,
            angle_increment: inc as f32,
            range_min,
            range_max,
        }
    }

    /// Beam j's direction from the scanner's x axis.
    pub fn angle(&self, j: usize) -> f64 {
        self.angle_min as f64 + j as f64 * self.angle_increment as f64
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScanError {
    #[error("a scan with no beams")]
    Empty,
    #[error("scan {field} is {value}: not a usable angle")]
    Angle { field: &'static str, value: f32 },
    #[error(
        "scan angle fields describe {described:.1} beams (angle_min {min}, angle_max {max}, angle_increment {inc}) but it has {n}"
    )]
    Mismatch {
        described: f64,
        n: usize,
        min: f32,
        max: f32,
        inc: f32,
    },
    #[error("scan covers {0:.3} rad, more than a full turn")]
    TooWide(f64),
}

/// The scan's ranges on `beams` directions over 360°, no return = `range_max`.
pub fn resample(
    scan: &ScanGeometry,
    ranges: &[f32],
    beams: usize,
    range_max: f32,
) -> Result<Vec<f32>, ScanError> {
    let n = ranges.len();
    if n == 0 {
        return Err(ScanError::Empty);
    }
    for (field, value) in [
        ("angle_min", scan.angle_min),
        ("angle_max", scan.angle_max),
        ("angle_increment", scan.angle_increment),
    ] {
        if !value.is_finite() {
            return Err(ScanError::Angle { field, value });
        }
    }
    let inc = scan.angle_increment as f64;
    if inc == 0.0 && n > 1 {
        return Err(ScanError::Angle {
            field: "angle_increment",
            value: scan.angle_increment,
        });
    }
    if n > 1 {
        let described = (scan.angle_max as f64 - scan.angle_min as f64) / inc + 1.0;
        if (described - n as f64).abs() > 0.5 {
            return Err(ScanError::Mismatch {
                described,
                n,
                min: scan.angle_min,
                max: scan.angle_max,
                inc: scan.angle_increment,
            });
        }
        let span = inc.abs() * (n - 1) as f64;
        if span > std::f64::consts::TAU + inc.abs() * 0.5 {
            return Err(ScanError::TooWide(span));
        }
    }
    let step = std::f64::consts::TAU / beams as f64;
    // The model beam nearest a direction.
    let nearest = |a: f64| -> usize {
        let k = ((wrap_angle(a) + std::f64::consts::PI) / step).round() as usize;
        k % beams
    };
    // A valid return, no return (range_max), or not a distance (NaN).
    let value = |r: f32| -> f32 {
        if r.is_finite() && r >= scan.range_min && r <= scan.range_max {
            r.min(range_max)
        } else if r == f32::INFINITY || r > scan.range_max {
            range_max
        } else {
            f32::NAN
        }
    };
    // A beam's values merged: the nearest return if any; else NaN if any
    // is not a distance (unknown is not free); else no return.
    let merge = |a: f32, b: f32| {
        let hit = |x: f32| x < range_max;
        match (hit(a), hit(b)) {
            (true, true) => a.min(b),
            (true, false) => a,
            (false, true) => b,
            _ if a.is_nan() || b.is_nan() => f32::NAN,
            _ => range_max,
        }
    };
    let mut out: Vec<Option<f32>> = vec![None; beams];
    for (j, &r) in ranges.iter().enumerate() {
        let k = nearest(scan.angle_min as f64 + j as f64 * inc);
        let v = value(r);
        out[k] = Some(out[k].map_or(v, |o| merge(o, v)));
    }
    // Model beams no source beam fell in: the nearest source beam, if the
    // scanner looks that way (within half an increment of its first or last).
    let out = out.into_iter().enumerate().map(|(k, o)| {
        if let Some(o) = o {
            return o;
        }
        let offset = wrap_angle(beam_angle(k, beams) - scan.angle_min as f64);
        // Offsets along the scan's direction, in source increments.
        let along = if inc != 0.0 {
            let mut t = offset / inc;
            if t < -0.5 {
                t += std::f64::consts::TAU / inc.abs();
            }
            t
        } else {
            // A single beam: only its own direction.
            offset / step
        };
        let j = along.round();
        let within = j >= 0.0 && (j as usize) < n;
        if within {
            value(ranges[j as usize])
        } else {
            f32::NAN
        }
    });
    Ok(out.collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scan: its geometry and its ranges.
    #[derive(Clone)]
    struct Scan {
        geometry: ScanGeometry,
        ranges: Vec<f32>,
    }

    fn scan(angle_min: f32, inc: f32, ranges: Vec<f32>) -> Scan {
        Scan {
            geometry: ScanGeometry {
                angle_min,
                angle_max: angle_min + inc * (ranges.len() as f32 - 1.0),
                angle_increment: inc,
                range_min: 0.1,
                range_max: 10.0,
            },
            ranges,
        }
    }

    fn resample(s: &Scan, beams: usize, range_max: f32) -> Result<Vec<f32>, ScanError> {
        super::resample(&s.geometry, &s.ranges, beams, range_max)
    }

    const PI: f32 = std::f32::consts::PI;

    #[test]
    fn a_scan_in_the_models_own_layout_comes_through_unchanged() {
        let ranges: Vec<f32> = (0..720).map(|i| 0.5 + (i % 7) as f32 * 0.4).collect();
        let s = scan(-PI, std::f32::consts::TAU / 720.0, ranges.clone());
        let want: Vec<f32> = ranges.iter().map(|r| r.min(3.5)).collect();
        assert_eq!(resample(&s, 720, 3.5).unwrap(), want);
    }

    #[test]
    fn a_denser_scanner_keeps_the_nearest_obstacle_and_invalid_returns_are_no_return() {
        // 1440 beams, a quarter increment past -pi: model beam k gets source
        // beams 2k-1 and 2k, away from any rounding tie. Odd ones are far.
        let inc = std::f32::consts::TAU / 1440.0;
        let mut ranges: Vec<f32> = (0..1440)
            .map(|i| if i % 2 == 0 { 1.0 } else { 2.0 })
            .collect();
        ranges[1] = 0.3;
        ranges[199] = f32::INFINITY;
        ranges[200] = f32::NAN;
        ranges[399] = 0.05; // below range_min
        ranges[400] = 12.0; // beyond range_max
        ranges[499] = 12.0;
        ranges[500] = f32::INFINITY;
        ranges[599] = f32::NAN;
        let s = scan(-PI + inc / 4.0, inc, ranges);
        let out = resample(&s, 720, 3.5).unwrap();
        assert_eq!(out.len(), 720);
        assert_eq!(out[0], 1.0);
        assert_eq!(out[1], 0.3);
        // No return beside "not a distance": unknown, not free.
        assert!(out[100].is_nan());
        // Too close to measure beside beyond range: unknown too.
        assert!(out[200].is_nan());
        // Beyond range and +inf: no return.
        assert_eq!(out[250], 3.5);
        // NaN beside a return: the return.
        assert_eq!(out[300], 1.0);
        // A beam with only a NaN, only a -inf, only a too-close return: NaN,
        // which the observation reads as no return and the safety layer as
        // blocked; a beam with only +inf: no return.
        let mut ranges = vec![1.0f32; 720];
        ranges[10] = f32::NAN;
        ranges[11] = f32::NEG_INFINITY;
        ranges[12] = 0.01;
        ranges[13] = f32::INFINITY;
        let s = scan(-PI, std::f32::consts::TAU / 720.0, ranges);
        let out = resample(&s, 720, 3.5).unwrap();
        assert!(out[10].is_nan() && out[11].is_nan() && out[12].is_nan());
        assert_eq!(out[13], 3.5);
    }

    #[test]
    fn a_front_facing_scanner_fills_only_its_field_of_view() {
        // 270° in front, 1° steps, everything at 1.2 m (a Hokuyo's view).
        let n = 271;
        let s = scan(-135f32.to_radians(), 1f32.to_radians(), vec![1.2; n]);
        let out = resample(&s, 720, 3.5).unwrap();
        // Model beam 360 points straight ahead, 0 straight behind.
        assert_eq!(out[360], 1.2);
        assert!(out[0].is_nan(), "behind it, nothing was seen");
        assert_eq!(out[90], 1.2); // -135°: the first beam
        assert!(out[88].is_nan()); // -136°: outside the view
        let seen = out.iter().filter(|&&r| r == 1.2).count();
        assert!((541..=543).contains(&seen), "{seen}");
        // A clockwise scanner (negative increment) is the same scan.
        let cw = Scan {
            geometry: ScanGeometry {
                angle_min: 135f32.to_radians(),
                angle_max: -135f32.to_radians(),
                angle_increment: -1f32.to_radians(),
                ..s.geometry
            },
            ..s.clone()
        };
        // The same scan but for a tie half an increment past either edge.
        let cw_out = resample(&cw, 720, 3.5).unwrap();
        let same = |a: f32, b: f32| a == b || (a.is_nan() && b.is_nan());
        let differ: Vec<usize> = (0..720).filter(|&k| !same(cw_out[k], out[k])).collect();
        assert!(differ.iter().all(|k| [89, 631].contains(k)), "{differ:?}");
    }

    #[test]
    fn scans_whose_angles_do_not_describe_their_beams_are_refused() {
        let ok = scan(-PI, 0.01, vec![1.0; 100]);
        assert!(resample(&ok, 720, 3.5).is_ok());
        let empty = scan(-PI, 0.01, vec![]);
        assert_eq!(resample(&empty, 720, 3.5), Err(ScanError::Empty));
        let mut zero = ok.clone();
        zero.geometry.angle_increment = 0.0;
        assert!(matches!(
            resample(&zero, 720, 3.5),
            Err(ScanError::Angle { .. })
        ));
        let mut nan = ok.clone();
        nan.geometry.angle_min = f32::NAN;
        assert!(matches!(
            resample(&nan, 720, 3.5),
            Err(ScanError::Angle { .. })
        ));
        let mut mismatched = ok.clone();
        mismatched.geometry.angle_max += 0.5;
        let e = resample(&mismatched, 720, 3.5).unwrap_err();
        assert!(matches!(e, ScanError::Mismatch { n: 100, .. }), "{e}");
        let wide = scan(-PI, 0.1, vec![1.0; 200]);
        assert!(matches!(
            resample(&wide, 720, 3.5),
            Err(ScanError::TooWide(_))
        ));
    }

    #[test]
    fn a_fan_spans_its_field_of_view_with_both_ends_included() {
        let g = ScanGeometry::fan(270f64.to_radians(), 1440, 0.05, 8.0);
        assert!((g.angle(0) + 135f64.to_radians()).abs() < 1e-6);
        assert!((g.angle(1439) - 135f64.to_radians()).abs() < 1e-5);
        assert!((g.angle_max as f64 - g.angle(1439)).abs() < 1e-5);
        // It describes its beams: resample takes it.
        assert!(super::resample(&g, &vec![1.0; 1440], 720, 3.5).is_ok());
    }
}
