//! A ROS LaserScan as the model's scan: its angle and range fields are the
//! scan's geometry, and [`protocol::scan::resample`] does the rest (any beam
//! count, field of view, direction and range limits onto the observation's
//! directions; the rules are in its module doc, beside their tests).

pub use protocol::scan::ScanError;
use protocol::scan::ScanGeometry;
use ros2_wire::msgs::LaserScan;

/// The scan's ranges on `beams` directions over 360°, no return = `range_max`.
pub fn resample(scan: &LaserScan, beams: usize, range_max: f32) -> Result<Vec<f32>, ScanError> {
    let geometry = ScanGeometry {
        angle_min: scan.angle_min,
        angle_max: scan.angle_max,
        angle_increment: scan.angle_increment,
        range_min: scan.range_min,
        range_max: scan.range_max,
    };
    protocol::scan::resample(&geometry, &scan.ranges, beams, range_max)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each field of the message is the geometry's field of the same name:
    /// a front-facing 270° scanner with its own range limits comes out as the
    /// protocol's resampling of that geometry.
    #[test]
    fn a_laser_scans_fields_are_its_geometry() {
        let n = 271;
        let mut ranges = vec![1.2f32; n];
        ranges[0] = 0.05; // below this scanner's range_min: not a distance
        ranges[1] = 9.0; // beyond its range_max: no return
        let s = LaserScan {
            angle_min: -135f32.to_radians(),
            angle_max: 135f32.to_radians(),
            angle_increment: 1f32.to_radians(),
            range_min: 0.1,
            range_max: 8.0,
            ranges: ranges.clone(),
            ..Default::default()
        };
        let g = ScanGeometry {
            angle_min: s.angle_min,
            angle_max: s.angle_max,
            angle_increment: s.angle_increment,
            range_min: 0.1,
            range_max: 8.0,
        };
        let ours = resample(&s, 720, 3.5).unwrap();
        let theirs = protocol::scan::resample(&g, &ranges, 720, 3.5).unwrap();
        let same = |a: f32, b: f32| a == b || (a.is_nan() && b.is_nan());
        assert!(ours.iter().zip(&theirs).all(|(a, b)| same(*a, *b)));
        assert!(ours[90].is_nan(), "the first beam read below range_min");
        assert_eq!(ours[92], 3.5, "the second beam read beyond range_max");
        assert_eq!(ours[360], 1.2);
        let empty = LaserScan::default();
        assert_eq!(resample(&empty, 720, 3.5), Err(ScanError::Empty));
    }
}
