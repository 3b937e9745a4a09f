//! What a planner knows of the robot: its pose and velocity, its footprint
//! and limits, and its LiDAR's layout.

use crate::geometry::{V2, v2, wrap_angle};
use serde::{Deserialize, Serialize};

/// A velocity command or measured velocity: linear (m/s), angular (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub v: f64,
    pub w: f64,
}

impl Twist {
    pub const ZERO: Twist = Twist { v: 0.0, w: 0.0 };
    pub fn new(v: f64, w: f64) -> Self {
        Twist { v, w }
    }
    pub fn is_finite(&self) -> bool {
        self.v.is_finite() && self.w.is_finite()
    }
    pub fn as_array(&self) -> [f64; 2] {
        [self.v, self.w]
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Pose2 {
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Pose2 { x, y, theta }
    }
    pub fn pos(&self) -> V2 {
        v2(self.x, self.y)
    }

    /// The pose after `dt` seconds at speed `v` and turn rate `w`: along
    /// their exact arc (the straight line for a tiny turn rate).
    pub fn advance(&mut self, v: f64, w: f64, dt: f64) {
        let th = self.theta;
        if w.abs() > 1e-9 {
            let th2 = th + w * dt;
            self.x += v / w * (th2.sin() - th.sin());
            self.y -= v / w * (th2.cos() - th.cos());
            self.theta = wrap_angle(th2);
        } else {
            self.x += v * th.cos() * dt;
            self.y += v * th.sin() * dt;
        }
    }
}

/// Footprint and limits of a Rover-Zero-sized differential-drive base.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Circular footprint radius (m).
    pub radius: f64,
    pub max_v: f64,
    pub min_v: f64,
    pub max_w: f64,
    /// Acceleration limits the base enforces while tracking a command (m/s^2, rad/s^2).
    pub acc_v: f64,
    pub acc_w: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        let limits = protocol::VelocityLimits::PAPER;
        let body = protocol::RobotBody::PAPER;
        RobotConfig {
            radius: body.radius,
            max_v: limits.high[0],
            min_v: limits.low[0],
            max_w: limits.high[1],
            acc_v: body.acc[0],
            acc_w: body.acc[1],
        }
    }
}

impl RobotConfig {
    /// The velocity box as the server and the robot agent take it.
    pub fn limits(&self) -> protocol::VelocityLimits {
        protocol::VelocityLimits {
            low: [self.min_v, -self.max_w],
            high: [self.max_v, self.max_w],
        }
    }

    /// The footprint and acceleration limits as the safety layer takes them:
    /// this base brakes as hard as it accelerates (one limit both ways).
    pub fn body(&self) -> protocol::RobotBody {
        protocol::RobotBody {
            radius: self.radius,
            acc: [self.acc_v, self.acc_w],
            decel: [self.acc_v, self.acc_w],
        }
    }

    /// The action box [min, max] for (v, w).
    pub fn action_low(&self) -> Twist {
        Twist::new(self.min_v, -self.max_w)
    }
    pub fn action_high(&self) -> Twist {
        Twist::new(self.max_v, self.max_w)
    }
    /// The base's zero-order hold for `dt`: the velocity tracks `cmd`
    /// under the acceleration limits (and within the box), then the pose
    /// moves along the exact arc of the new velocity (the straight line for
    /// a tiny turn rate). The simulator's robot and the corridor drive this.
    pub fn drive(&self, pose: &mut Pose2, vel: &mut Twist, cmd: Twist, dt: f64) {
        let dv = (cmd.v - vel.v).clamp(-self.acc_v * dt, self.acc_v * dt);
        let dw = (cmd.w - vel.w).clamp(-self.acc_w * dt, self.acc_w * dt);
        *vel = self.clamp(Twist::new(vel.v + dv, vel.w + dw));
        pose.advance(vel.v, vel.w, dt);
    }

    pub fn clamp(&self, t: Twist) -> Twist {
        Twist::new(
            t.v.clamp(self.min_v, self.max_v),
            t.w.clamp(-self.max_w, self.max_w),
        )
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    pub beams: usize,
    pub max_range: f64,
    /// Standard deviation of additive Gaussian range noise (m); 0 disables it.
    pub noise_std: f64,
    /// Probability that a beam returns nothing (read as `max_range`, as a
    /// beam that hit nothing); 0 disables it.
    pub dropout_prob: f64,
    /// Probability that a beam returns a spurious short range, uniform in
    /// [0, `spurious_max_range`) (dust, a reflection); 0 disables it.
    pub spurious_prob: f64,
    pub spurious_max_range: f64,
    /// The physical scanner, when it is not one of `beams` beams over 360°
    /// (absent: it is). Its fan is cast, perturbed as above, and resampled
    /// onto the observation's `beams` directions as the robot agent
    /// resamples a LaserScan ([`protocol::scan::resample`]): outside its
    /// field of view a beam is NaN (nothing seen, not free).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scanner: Option<ScannerConfig>,
}

/// A scanner's fan: `beams` beams evenly over `fov_deg` degrees centred on
/// the robot's heading, both ends included (a 270° scanner of 1440 beams).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScannerConfig {
    pub fov_deg: f64,
    pub beams: usize,
}

impl ScannerConfig {
    /// The fan as a scan's geometry, measuring up to `range_max` (every
    /// return from 0 is a distance).
    pub fn geometry(&self, range_max: f64) -> protocol::scan::ScanGeometry {
        protocol::scan::ScanGeometry::fan(
            self.fov_deg.to_radians(),
            self.beams,
            0.0,
            range_max as f32,
        )
    }
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            beams: 720,
            max_range: 3.5,
            noise_std: 0.0,
            dropout_prob: 0.0,
            spurious_prob: 0.0,
            spurious_max_range: 0.3,
            scanner: None,
        }
    }
}

impl LidarConfig {
    /// Whether its scans depart from a perfect 360° scanner's of `beams`
    /// beams (noise, dropouts, spurious returns, another scanner).
    pub fn perturbed(&self) -> bool {
        self.noise_std > 0.0
            || self.dropout_prob > 0.0
            || self.spurious_prob > 0.0
            || self.scanner.is_some()
    }

    /// Beam i points at heading + the observation's beam angle (ROS angle_min = -pi).
    pub fn beam_angle(&self, i: usize) -> f64 {
        protocol::observation::beam_angle(i, self.beams)
    }
}
