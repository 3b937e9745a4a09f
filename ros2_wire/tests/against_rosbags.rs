//! The ROS 2 messages' CDR bytes and RIHS01 type hashes against an
//! independent implementation: PyPI `rosbags` (pure Python; it serialises ROS 2
//! messages to CDR and computes REP 2011 hashes), run from the project's
//! `.venv` (`TETHER_PYTHON`, set by `scripts/venv.sh`).

use ros2_wire::msgs::*;
use std::collections::BTreeMap;

/// Each message built the same way on both sides.
const SCRIPT: &str = r#"
import json, sys
import numpy as np
from rosbags.typesys import Stores, get_typestore
ts = get_typestore(Stores.ROS2_JAZZY)
T = ts.types
def header(frame):
    return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=12, nanosec=500000000), frame_id=frame)
V = lambda x, y, z: T['geometry_msgs/msg/Vector3'](x=x, y=y, z=z)
twist = T['geometry_msgs/msg/Twist'](linear=V(0.5, 0.0, 0.0), angular=V(0.0, 0.0, 0.25))
pose = lambda x, y, qz, qw: T['geometry_msgs/msg/Pose'](
    position=T['geometry_msgs/msg/Point'](x=x, y=y, z=0.0),
    orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=qz, w=qw))
cov = np.array([0.01 * i for i in range(36)], dtype=np.float64)
msgs = {
  'geometry_msgs/msg/Twist': twist,
  'geometry_msgs/msg/TwistStamped': T['geometry_msgs/msg/TwistStamped'](header=header('base_link'), twist=twist),
  'sensor_msgs/msg/LaserScan': T['sensor_msgs/msg/LaserScan'](
      header=header('laser'), angle_min=-2.356, angle_max=2.356, angle_increment=0.0087,
      time_increment=0.0, scan_time=0.1, range_min=0.12, range_max=3.5,
      ranges=np.array([1.0, float('inf'), 2.5, 0.3, float('nan')], dtype=np.float32),
      intensities=np.array([], dtype=np.float32)),
  'nav_msgs/msg/Odometry': T['nav_msgs/msg/Odometry'](
      header=header('odom'), child_frame_id='base_footprint',
      pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=pose(1.5, -2.0, 0.3428978074554514, 0.9393727128473789), covariance=cov),
      twist=T['geometry_msgs/msg/TwistWithCovariance'](twist=twist, covariance=cov)),
  'nav_msgs/msg/Path': T['nav_msgs/msg/Path'](header=header('map'), poses=[
      T['geometry_msgs/msg/PoseStamped'](header=header('map'), pose=pose(float(i), 0.5 * i, 0.0, 1.0)) for i in range(3)]),
  'tf2_msgs/msg/TFMessage': T['tf2_msgs/msg/TFMessage'](transforms=[
      T['geometry_msgs/msg/TransformStamped'](header=header('map'), child_frame_id='odom',
        transform=T['geometry_msgs/msg/Transform'](translation=V(1.5, -0.5, 0.0),
          rotation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.3428978074554514, w=0.9393727128473789)))]),
  'diagnostic_msgs/msg/DiagnosticArray': T['diagnostic_msgs/msg/DiagnosticArray'](header=header(''), status=[
      T['diagnostic_msgs/msg/DiagnosticStatus'](level=1, name='tether: robot_agent', message='falling back', hardware_id='r1',
        values=[T['diagnostic_msgs/msg/KeyValue'](key='policy', value='12'), T['diagnostic_msgs/msg/KeyValue'](key='mode', value='fallback')])]),
}
out = {name: {'cdr': bytes(ts.serialize_cdr(m, name)).hex(), 'hash': ts.hash_rihs01(name)} for name, m in msgs.items()}
json.dump(out, sys.stdout)
"#;

fn python() -> BTreeMap<String, (String, String)> {
    let py = std::env::var("TETHER_PYTHON").expect(
        "TETHER_PYTHON must name the project's .venv python with rosbags (use bash scripts/test.sh)",
    );
    let out = std::process::Command::new(&py)
        .args(["-c", SCRIPT])
        .output()
        .unwrap_or_else(|e| panic!("running {py}: {e}"));
    assert!(
        out.status.success(),
        "rosbags failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the script's JSON");
    v.as_object()
        .unwrap()
        .iter()
        .map(|(k, e)| {
            let s = |f: &str| e[f].as_str().unwrap().to_string();
            (k.clone(), (s("cdr"), s("hash")))
        })
        .collect()
}

fn header(frame: &str) -> Header {
    Header {
        stamp: Time {
            sec: 12,
            nanosec: 500_000_000,
        },
        frame_id: frame.into(),
    }
}

fn pose(x: f64, y: f64, qz: f64, qw: f64) -> Pose {
    Pose {
        position: Point { x, y, z: 0.0 },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: qz,
            w: qw,
        },
    }
}

fn check<T: RosMessage>(theirs: &BTreeMap<String, (String, String)>, m: &T) {
    let (cdr, hash) = &theirs[T::TYPE];
    let ours = m.to_cdr();
    assert_eq!(&hex(&ours), cdr, "{}: CDR bytes differ", T::TYPE);
    assert_eq!(T::HASH, hash, "{}: type hash differs", T::TYPE);
    // And rosbags' bytes decode to the same message.
    let back = T::from_cdr(&unhex(cdr)).unwrap();
    assert_eq!(hex(&back.to_cdr()), *cdr);
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

#[test]
fn cdr_bytes_and_type_hashes_match_rosbags() {
    let theirs = python();
    let twist = Twist::planar(0.5, 0.25);
    check(&theirs, &twist);
    check(
        &theirs,
        &TwistStamped {
            header: header("base_link"),
            twist,
        },
    );
    check(
        &theirs,
        &LaserScan {
            header: header("laser"),
            angle_min: -2.356,
            angle_max: 2.356,
            angle_increment: 0.0087,
            time_increment: 0.0,
            scan_time: 0.1,
            range_min: 0.12,
            range_max: 3.5,
            ranges: vec![1.0, f32::INFINITY, 2.5, 0.3, f32::NAN],
            intensities: vec![],
        },
    );
    let cov: [f64; 36] = std::array::from_fn(|i| 0.01 * i as f64);
    check(
        &theirs,
        &Odometry {
            header: header("odom"),
            child_frame_id: "base_footprint".into(),
            pose: PoseWithCovariance {
                pose: pose(1.5, -2.0, 0.3428978074554514, 0.9393727128473789),
                covariance: cov,
            },
            twist: TwistWithCovariance {
                twist,
                covariance: cov,
            },
        },
    );
    check(
        &theirs,
        &Path {
            header: header("map"),
            poses: (0..3)
                .map(|i| PoseStamped {
                    header: header("map"),
                    pose: pose(i as f64, 0.5 * i as f64, 0.0, 1.0),
                })
                .collect(),
        },
    );
    check(
        &theirs,
        &DiagnosticArray {
            header: header(""),
            status: vec![DiagnosticStatus {
                level: DiagnosticStatus::WARN,
                name: "tether: robot_agent".into(),
                message: "falling back".into(),
                hardware_id: "r1".into(),
                values: [("policy", "12"), ("mode", "fallback")]
                    .map(|(k, v)| KeyValue {
                        key: k.into(),
                        value: v.into(),
                    })
                    .to_vec(),
            }],
        },
    );
    check(
        &theirs,
        &TfMessage {
            transforms: vec![TransformStamped {
                header: header("map"),
                child_frame_id: "odom".into(),
                transform: Transform {
                    translation: Vector3 {
                        x: 1.5,
                        y: -0.5,
                        z: 0.0,
                    },
                    rotation: Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.3428978074554514,
                        w: 0.9393727128473789,
                    },
                },
            }],
        },
    );
}
