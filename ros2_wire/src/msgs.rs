//! The ROS 2 messages the agent reads and writes, as plain structs whose
//! field order is the `.msg` definition's (Jazzy), and their CDR form as
//! rmw_zenoh carries it: a 4-byte encapsulation header (`00 01 00 00`:
//! CDR, little-endian, XCDR1 alignment: 8-byte primitives on 8-byte
//! boundaries counted from after the header), then the message.
//!
//! | type | fields |
//! |---|---|
//! | `builtin_interfaces/msg/Time` | `int32 sec, uint32 nanosec` |
//! | `std_msgs/msg/Header` | `Time stamp, string frame_id` |
//! | `sensor_msgs/msg/LaserScan` | `Header header, float32 angle_min, angle_max, angle_increment, time_increment, scan_time, range_min, range_max, float32[] ranges, float32[] intensities` |
//! | `geometry_msgs/msg/Twist` | `Vector3 linear, Vector3 angular` (`float64 x, y, z`) |
//! | `geometry_msgs/msg/TwistStamped` | `Header header, Twist twist` |
//! | `nav_msgs/msg/Odometry` | `Header header, string child_frame_id, PoseWithCovariance pose, TwistWithCovariance twist` (each `float64[36] covariance` after its pose or twist) |
//! | `nav_msgs/msg/Path` | `Header header, PoseStamped[] poses` (`Header, Pose{Point position, Quaternion orientation}`) |
//! | `tf2_msgs/msg/TFMessage` | `TransformStamped[] transforms` (`Header header, string child_frame_id, Transform{Vector3 translation, Quaternion rotation}`) |
//! | `diagnostic_msgs/msg/DiagnosticArray` | `Header header, DiagnosticStatus[] status` (`byte level, string name, message, hardware_id, KeyValue[] values`; `string key, value`) |
//!
//! The encoding is `cdr-encoding`'s (serde, plain CDR, RustDDS's); this
//! module adds the encapsulation header and refuses what a robot must not
//! act on: another encapsulation, trailing bytes, a buffer cut short.

use serde::{Deserialize, Serialize};
use serde_big_array::BigArray;

/// CDR, little-endian (the encapsulation rmw_zenoh's publishers write).
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("CDR buffer of {0} bytes: shorter than its 4-byte encapsulation header")]
    NoHeader(usize),
    #[error("CDR encapsulation {0:02x?}: this agent reads little-endian CDR (00 01 00 00)")]
    Encapsulation([u8; 4]),
    #[error("malformed {kind}: {message}")]
    Malformed { kind: &'static str, message: String },
    #[error("{kind}: {extra} bytes after the message")]
    Trailing { kind: &'static str, extra: usize },
}

/// A message type's name and hash, for what is chosen at run time (Twist or
/// TwistStamped): keys, tokens and hash checks take it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RosType {
    /// `package/msg/Name`.
    pub name: &'static str,
    pub hash: &'static str,
}

/// `T`'s name and hash.
pub fn ros_type<T: RosMessage>() -> RosType {
    RosType {
        name: T::TYPE,
        hash: T::HASH,
    }
}

/// A message type: its ROS name and how it is encoded.
pub trait RosMessage: Serialize + for<'de> Deserialize<'de> {
    /// `package/msg/Name`.
    const TYPE: &'static str;
    /// Its RIHS01 hash (REP 2011), as ROS 2 Jazzy's typesupport computes it.
    /// Constants rather than computed: the hash is SHA-256 over the type's
    /// whole nested description in canonical JSON, which would need every
    /// dependency's `.msg` here. `tests/against_rosbags.rs` holds each to an
    /// independent computation.
    const HASH: &'static str;

    /// The CDR bytes rmw_zenoh publishes: header, then the message.
    fn to_cdr(&self) -> Vec<u8> {
        let mut out = CDR_LE.to_vec();
        let body = cdr_encoding::to_vec::<Self, byteorder::LittleEndian>(self)
            .expect("these message types always serialise");
        out.extend_from_slice(&body);
        out
    }

    /// Decodes rmw_zenoh's CDR bytes; anything else is an error, never a panic.
    fn from_cdr(bytes: &[u8]) -> Result<Self, CdrError> {
        let Some(header) = bytes.get(..4) else {
            return Err(CdrError::NoHeader(bytes.len()));
        };
        let header: [u8; 4] = header.try_into().expect("4 bytes");
        // The last two bytes are options (padding of the last element):
        // only the representation identifier decides.
        if header[..2] != CDR_LE[..2] {
            return Err(CdrError::Encapsulation(header));
        }
        let body = &bytes[4..];
        let (m, used) =
            cdr_encoding::from_bytes::<Self, byteorder::LittleEndian>(body).map_err(|e| {
                CdrError::Malformed {
                    kind: Self::TYPE,
                    message: e.to_string(),
                }
            })?;
        // The writer may pad the end to a multiple of 4 (options say how much).
        let extra = body.len() - used;
        if extra > 3 {
            return Err(CdrError::Trailing {
                kind: Self::TYPE,
                extra,
            });
        }
        Ok(m)
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

impl RosMessage for LaserScan {
    const TYPE: &'static str = "sensor_msgs/msg/LaserScan";
    const HASH: &'static str =
        "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828";
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

impl RosMessage for Twist {
    const TYPE: &'static str = "geometry_msgs/msg/Twist";
    const HASH: &'static str =
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a";
}

impl Twist {
    /// A planar robot's command: forward speed v, turn rate w.
    pub fn planar(v: f64, w: f64) -> Twist {
        Twist {
            linear: Vector3 {
                x: v,
                y: 0.0,
                z: 0.0,
            },
            angular: Vector3 {
                x: 0.0,
                y: 0.0,
                z: w,
            },
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

impl RosMessage for TwistStamped {
    const TYPE: &'static str = "geometry_msgs/msg/TwistStamped";
    const HASH: &'static str =
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64";
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion::yaw(0.0)
    }
}

impl Quaternion {
    /// A rotation about z by `theta`.
    pub fn yaw(theta: f64) -> Quaternion {
        let h = 0.5 * theta;
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: h.sin(),
            w: h.cos(),
        }
    }

    /// The heading about z (the usual ZYX yaw).
    pub fn to_yaw(&self) -> f64 {
        (2.0 * (self.w * self.z + self.x * self.y))
            .atan2(1.0 - 2.0 * (self.y * self.y + self.z * self.z))
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    #[serde(with = "BigArray")]
    pub covariance: [f64; 36],
}

impl Default for PoseWithCovariance {
    fn default() -> Self {
        PoseWithCovariance {
            pose: Pose::default(),
            covariance: [0.0; 36],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    #[serde(with = "BigArray")]
    pub covariance: [f64; 36],
}

impl Default for TwistWithCovariance {
    fn default() -> Self {
        TwistWithCovariance {
            twist: Twist::default(),
            covariance: [0.0; 36],
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

impl RosMessage for Odometry {
    const TYPE: &'static str = "nav_msgs/msg/Odometry";
    const HASH: &'static str =
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0";
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Path {
    pub header: Header,
    pub poses: Vec<PoseStamped>,
}

impl RosMessage for Path {
    const TYPE: &'static str = "nav_msgs/msg/Path";
    const HASH: &'static str =
        "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b";
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// The pose of `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// What `/tf` and `/tf_static` carry.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

impl RosMessage for TfMessage {
    const TYPE: &'static str = "tf2_msgs/msg/TFMessage";
    const HASH: &'static str =
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087";
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// One component's state: `level` is [`DiagnosticStatus::OK`] .. `STALE`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// What `/diagnostics` carries (rqt_robot_monitor, diagnostic_aggregator).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

impl RosMessage for DiagnosticArray {
    const TYPE: &'static str = "diagnostic_msgs/msg/DiagnosticArray";
    const HASH: &'static str =
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e";
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 12,
                nanosec: 500_000_000,
            },
            frame_id: "odom".into(),
        }
    }

    #[test]
    fn a_twist_is_its_header_and_six_doubles() {
        let b = Twist::planar(0.5, 0.25).to_cdr();
        assert_eq!(&b[..4], &CDR_LE);
        assert_eq!(b.len(), 4 + 48);
        assert_eq!(&b[4..12], &0.5f64.to_le_bytes());
        assert_eq!(&b[44..52], &0.25f64.to_le_bytes());
        assert_eq!(Twist::from_cdr(&b).unwrap(), Twist::planar(0.5, 0.25));
    }

    #[test]
    fn every_message_comes_back_as_it_went() {
        let scan = LaserScan {
            header: header(),
            angle_min: -3.1,
            angle_max: 3.1,
            angle_increment: 0.01,
            range_min: 0.1,
            range_max: 3.5,
            ranges: vec![1.0, f32::INFINITY, 2.5],
            ..Default::default()
        };
        let back = LaserScan::from_cdr(&scan.to_cdr()).unwrap();
        assert_eq!(back, scan);
        let mut odom = Odometry {
            header: header(),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        odom.pose.pose.position.x = 1.5;
        odom.pose.pose.orientation = Quaternion::yaw(0.7);
        odom.pose.covariance[35] = 0.01;
        odom.twist.twist = Twist::planar(0.3, -0.2);
        assert_eq!(Odometry::from_cdr(&odom.to_cdr()).unwrap(), odom);
        let path = Path {
            header: header(),
            poses: vec![PoseStamped::default(); 3],
        };
        assert_eq!(Path::from_cdr(&path.to_cdr()).unwrap(), path);
        let ts = TwistStamped {
            header: header(),
            twist: Twist::planar(0.1, 0.2),
        };
        assert_eq!(TwistStamped::from_cdr(&ts.to_cdr()).unwrap(), ts);
        assert!((Quaternion::yaw(0.7).to_yaw() - 0.7).abs() < 1e-12);
    }

    #[test]
    fn bad_buffers_are_errors_not_panics() {
        let b = Odometry::default().to_cdr();
        for cut in [0, 3, 4, 10, b.len() - 1] {
            assert!(Odometry::from_cdr(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut be = b.clone();
        be[1] = 0;
        assert!(matches!(
            Odometry::from_cdr(&be),
            Err(CdrError::Encapsulation(_))
        ));
        let mut long = Twist::default().to_cdr();
        long.extend_from_slice(&[0; 8]);
        assert!(matches!(
            Twist::from_cdr(&long),
            Err(CdrError::Trailing { .. })
        ));
        // A sequence length far beyond the buffer.
        let mut scan = LaserScan::default().to_cdr();
        let at = scan.len() - 8; // the ranges length
        scan[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(LaserScan::from_cdr(&scan).is_err());
    }
}
