//! The interface between Tether's agent and a Nav2 robot, defined once for
//! both sides (the agent, and the simulated body that plays the robot):
//!
//! | topic (Nav2's default name) | type | who publishes | QoS of the agent's entity |
//! |---|---|---|---|
//! | `scan` | `sensor_msgs/msg/LaserScan` | the robot's LiDAR driver | best effort, depth 5 (ROS's sensor-data profile) |
//! | `odom` | `nav_msgs/msg/Odometry` | the base | reliable, depth 10 |
//! | `plan` | `nav_msgs/msg/Path` | Nav2's planner server | reliable, depth 1 |
//! | `/tf` | `tf2_msgs/msg/TFMessage` | localisation (map → odom) and the base | reliable, depth 100 (tf2's listener) |
//! | `cmd_vel_nav` | `geometry_msgs/msg/Twist` or `TwistStamped` | Nav2's controller server (remapped from `cmd_vel`): the expert | reliable, depth 1 |
//! | `cmd_vel` | the same type as `cmd_vel_nav` | the agent: the certified command, for the base | reliable, depth 1 |
//! | `/diagnostics` | `diagnostic_msgs/msg/DiagnosticArray` | the agent: its mode and counts | reliable, depth 10 |
//!
//! Relative names go under the namespace; every key is
//! [`crate::keys::topic_key`]'s. The agent subscribes with `*` in place of
//! the type hash ([`any_hash`]) and checks the hash itself
//! ([`check_hash`]), so a publisher of another type version is counted and
//! refused rather than silently unheard.

use crate::keys::{GraphNode, NameError, Qos, fully_qualified, topic_key, topic_key_of};
use crate::msgs::{
    CdrError, DiagnosticArray, Header, LaserScan, Odometry, Path, RosMessage, RosType, TfMessage,
    Time, Twist, TwistStamped, ros_type,
};

/// The topic names, as given (relative or absolute).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    pub scan: String,
    pub odom: String,
    pub plan: String,
    /// The transforms: a plan in another frame than the odometry's is
    /// brought into it through a transform here.
    pub tf: String,
    /// The expert's command: Nav2's controller output, remapped here.
    pub expert: String,
    /// The certified command, for the base.
    pub command: String,
    pub diagnostics: String,
}

impl Default for Topics {
    /// Nav2's names.
    fn default() -> Self {
        Topics {
            scan: "scan".into(),
            odom: "odom".into(),
            plan: "plan".into(),
            tf: "/tf".into(),
            expert: "cmd_vel_nav".into(),
            command: "cmd_vel".into(),
            diagnostics: "/diagnostics".into(),
        }
    }
}

pub const SCAN_QOS: Qos = Qos::sensor_data(5);
pub const ODOM_QOS: Qos = Qos::reliable(10);
pub const PLAN_QOS: Qos = Qos::reliable(1);
pub const TF_QOS: Qos = Qos::reliable(100);
pub const COMMAND_QOS: Qos = Qos::reliable(1);
pub const DIAGNOSTICS_QOS: Qos = Qos::reliable(10);

/// One robot's interface on one ROS domain: fully qualified names and keys.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Interface {
    pub domain: u32,
    /// `/` for the root namespace.
    pub namespace: String,
    /// Fully qualified names.
    pub names: Topics,
    /// Velocity commands as `TwistStamped` (Nav2's `enable_stamped_cmd_vel`)
    /// rather than `Twist`.
    pub stamped: bool,
}

impl Interface {
    pub fn new(
        domain: u32,
        namespace: &str,
        topics: &Topics,
        stamped: bool,
    ) -> Result<Interface, NameError> {
        let fq = |t: &str| fully_qualified(namespace, t);
        let ns = namespace.trim_matches('/');
        Ok(Interface {
            domain,
            namespace: format!("/{ns}"),
            names: Topics {
                scan: fq(&topics.scan)?,
                odom: fq(&topics.odom)?,
                plan: fq(&topics.plan)?,
                tf: fq(&topics.tf)?,
                expert: fq(&topics.expert)?,
                command: fq(&topics.command)?,
                diagnostics: fq(&topics.diagnostics)?,
            },
            stamped,
        })
    }

    pub fn scan_key(&self) -> String {
        topic_key::<LaserScan>(self.domain, &self.names.scan)
    }
    pub fn odom_key(&self) -> String {
        topic_key::<Odometry>(self.domain, &self.names.odom)
    }
    pub fn plan_key(&self) -> String {
        topic_key::<Path>(self.domain, &self.names.plan)
    }
    pub fn tf_key(&self) -> String {
        topic_key::<TfMessage>(self.domain, &self.names.tf)
    }
    pub fn diagnostics_key(&self) -> String {
        topic_key::<DiagnosticArray>(self.domain, &self.names.diagnostics)
    }
    fn velocity_key(&self, fq: &str) -> String {
        topic_key_of(self.domain, fq, self.velocity_type())
    }
    pub fn expert_key(&self) -> String {
        self.velocity_key(&self.names.expert)
    }
    pub fn command_key(&self) -> String {
        self.velocity_key(&self.names.command)
    }
    /// The graph node `name` (node id 0, the default enclave) of the
    /// session `zid` in this interface's domain and namespace.
    pub fn graph_node(&self, zid: String, name: &str) -> GraphNode {
        GraphNode {
            domain: self.domain,
            zid,
            node_id: 0,
            enclave: "/".into(),
            namespace: self.namespace.clone(),
            name: name.into(),
        }
    }

    /// The velocity commands' type: Twist, or TwistStamped when stamped.
    pub fn velocity_type(&self) -> RosType {
        if self.stamped {
            ros_type::<TwistStamped>()
        } else {
            ros_type::<Twist>()
        }
    }

    /// A velocity command in this interface's type; `frame` and `stamp` are
    /// used only when stamped (Nav2 stamps with the robot's base frame).
    pub fn encode_velocity(&self, v: f64, w: f64, stamp: Time, frame: &str) -> Vec<u8> {
        let twist = Twist::planar(v, w);
        if self.stamped {
            TwistStamped {
                header: Header {
                    stamp,
                    frame_id: frame.into(),
                },
                twist,
            }
            .to_cdr()
        } else {
            twist.to_cdr()
        }
    }

    /// (v, w) of a velocity command in this interface's type.
    pub fn decode_velocity(&self, bytes: &[u8]) -> Result<(f64, f64), CdrError> {
        velocity_from_cdr(self.stamped, bytes)
    }
}

/// (v, w) of a Twist, or of a TwistStamped when `stamped`.
pub fn velocity_from_cdr(stamped: bool, bytes: &[u8]) -> Result<(f64, f64), CdrError> {
    let t = if stamped {
        TwistStamped::from_cdr(bytes)?.twist
    } else {
        Twist::from_cdr(bytes)?
    };
    Ok((t.linear.x, t.angular.z))
}

/// The key with `*` for its type hash: every publisher of the topic and
/// type name, whatever its type version.
pub fn any_hash(key: &str) -> String {
    match key.rsplit_once('/') {
        Some((head, _)) => format!("{head}/*"),
        None => key.into(),
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: type hash {got}, expected {want} ({ty})")]
pub struct HashMismatch {
    pub key: String,
    pub got: String,
    pub want: &'static str,
    pub ty: &'static str,
}

/// Whether a sample's key carries `T`'s type hash (its last chunk).
pub fn check_hash<T: RosMessage>(key: &str) -> Result<(), HashMismatch> {
    check_hash_of(key, ros_type::<T>())
}

/// [`check_hash`] for a type chosen at run time.
pub fn check_hash_of(key: &str, ty: RosType) -> Result<(), HashMismatch> {
    let got = key.rsplit('/').next().unwrap_or_default();
    if got == ty.hash {
        return Ok(());
    }
    Err(HashMismatch {
        key: key.into(),
        got: got.into(),
        want: ty.hash,
        ty: ty.name,
    })
}

/// A time as ROS stamps it: seconds and nanoseconds since the epoch.
pub fn time_from_ns(ns: i64) -> Time {
    Time {
        sec: ns.div_euclid(1_000_000_000) as i32,
        nanosec: ns.rem_euclid(1_000_000_000) as u32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nav2_names_under_a_namespace_give_rmw_zenoh_keys() {
        let i = Interface::new(3, "/robot1", &Topics::default(), false).unwrap();
        assert_eq!(i.names.scan, "/robot1/scan");
        assert_eq!(i.names.diagnostics, "/diagnostics");
        assert_eq!(
            i.command_key(),
            format!(
                "3/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{}",
                Twist::HASH
            )
        );
        let s = Interface::new(0, "/", &Topics::default(), true).unwrap();
        assert_eq!(
            s.expert_key(),
            format!(
                "0/cmd_vel_nav/geometry_msgs::msg::dds_::TwistStamped_/{}",
                TwistStamped::HASH
            )
        );
        assert_eq!(
            any_hash(&s.scan_key()),
            "0/scan/sensor_msgs::msg::dds_::LaserScan_/*"
        );
    }

    #[test]
    fn a_wrong_type_hash_is_named() {
        let i = Interface::new(0, "/", &Topics::default(), false).unwrap();
        assert!(check_hash::<LaserScan>(&i.scan_key()).is_ok());
        let bad = any_hash(&i.scan_key()).replace('*', "RIHS01_00");
        let e = check_hash::<LaserScan>(&bad).unwrap_err();
        assert!(e.to_string().contains("RIHS01_00"), "{e}");
        assert!(check_hash::<Odometry>(&i.scan_key()).is_err());
    }

    #[test]
    fn velocities_round_trip_in_either_type() {
        for stamped in [false, true] {
            let i = Interface::new(0, "/", &Topics::default(), stamped).unwrap();
            let b = i.encode_velocity(0.4, -0.3, time_from_ns(1_500_000_000), "base_link");
            assert_eq!(i.decode_velocity(&b).unwrap(), (0.4, -0.3));
        }
        let t = time_from_ns(-1);
        assert_eq!((t.sec, t.nanosec), (-1, 999_999_999));
    }
}
