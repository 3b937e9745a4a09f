//! rmw_zenoh's conventions for what surrounds a ROS 2 message on zenoh (read
//! from ros2/rmw_zenoh's `docs/design.md` and `rmw_zenoh_cpp/src/detail/`:
//! `liveliness_utils.cpp`, `attachment_helpers.cpp`, `qos.cpp`):
//!
//! - A topic's key: `<domain>/<topic, without its leading slash>/<DDS type
//!   name>/<RIHS01 type hash>`, e.g.
//!   `0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45…8d2a`; a
//!   namespace's slashes stay (`0/robot1/cmd_vel/…`).
//! - Every publication carries an attachment, without which rmw_zenoh drops
//!   the sample: since Jazzy 0.2.5 (Kilted, Rolling) 33 bytes, i64 sequence
//!   number (from 1), i64 source time in ns since the epoch (both
//!   little-endian), the byte 16 and the publisher's 16-byte GID. Jazzy
//!   0.2.0–0.2.3 wrote the same values after their names (`"sequence_number"`,
//!   …, 77 bytes): read, never written.
//! - The graph: liveliness tokens `@ros2_lv/<domain>/<zid>/<node id>/<entity
//!   id>/<NN|MP|MS>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`,
//!   every `/` inside a field written `%`; the QoS as `reliability:durability:
//!   history,depth:deadline:lifespan:liveliness`, each field empty where it is
//!   rmw_zenoh's default (reliable, volatile, keep-last 42, infinite times).
//! - A publisher's GID is the XXH3-128 of its liveliness token, low half first.

use crate::msgs::{RosMessage, RosType, ros_type};

/// `pkg/msg/Name` as DDS names it: `pkg::msg::dds_::Name_`.
pub fn dds_type_name(ros_type: &str) -> String {
    let mut parts: Vec<&str> = ros_type.split('/').collect();
    let name = parts.pop().unwrap_or_default();
    format!("{}::dds_::{name}_", parts.join("::"))
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("ROS name {0:?}: empty, or a character outside [A-Za-z0-9_/], or an empty segment")]
    Invalid(String),
    #[error("ROS name {0:?}: private names (~) are not supported")]
    Private(String),
}

fn valid_segments(name: &str) -> bool {
    !name.is_empty()
        && name.split('/').all(|s| {
            !s.is_empty()
                && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && !s.starts_with(|c: char| c.is_ascii_digit())
        })
}

/// A ROS node name: `[A-Za-z_][A-Za-z0-9_]*`.
pub fn valid_node_name(name: &str) -> bool {
    name.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// A topic's fully qualified name: absolute names stay, relative ones go
/// under the namespace (`cmd_vel` in `/robot1` is `/robot1/cmd_vel`).
pub fn fully_qualified(namespace: &str, topic: &str) -> Result<String, NameError> {
    if topic.starts_with('~') {
        return Err(NameError::Private(topic.into()));
    }
    let ns = namespace.trim_matches('/');
    if !ns.is_empty() && !valid_segments(ns) {
        return Err(NameError::Invalid(namespace.into()));
    }
    let fq = if let Some(abs) = topic.strip_prefix('/') {
        abs.to_string()
    } else if ns.is_empty() {
        topic.to_string()
    } else {
        format!("{ns}/{topic}")
    };
    if !valid_segments(&fq) {
        return Err(NameError::Invalid(topic.into()));
    }
    Ok(format!("/{fq}"))
}

/// The zenoh key of a topic of type `T` (its fully qualified name).
pub fn topic_key<T: RosMessage>(domain: u32, fq_topic: &str) -> String {
    topic_key_of(domain, fq_topic, ros_type::<T>())
}

/// [`topic_key`] for a type chosen at run time.
pub fn topic_key_of(domain: u32, fq_topic: &str, ty: RosType) -> String {
    format!(
        "{domain}/{}/{}/{}",
        fq_topic.trim_matches('/'),
        dds_type_name(ty.name),
        ty.hash
    )
}

/// A publication's attachment (what rmw_zenoh writes and checks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    pub sequence: i64,
    pub timestamp_ns: i64,
    pub gid: [u8; 16],
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AttachmentError {
    #[error("no attachment (rmw_zenoh publishers always send one)")]
    Missing,
    #[error(
        "attachment of {0} bytes: neither rmw_zenoh's 33-byte layout nor Jazzy 0.2.0-0.2.3's 77-byte one"
    )]
    Layout(usize),
}

const V1_KEYS: [&[u8]; 3] = [b"sequence_number", b"source_timestamp", b"source_gid"];

impl Attachment {
    /// The 33 bytes of rmw_zenoh since Jazzy 0.2.5.
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(33);
        b.extend_from_slice(&self.sequence.to_le_bytes());
        b.extend_from_slice(&self.timestamp_ns.to_le_bytes());
        b.push(16);
        b.extend_from_slice(&self.gid);
        b
    }

    /// Either layout; anything else is refused.
    pub fn decode(b: &[u8]) -> Result<Attachment, AttachmentError> {
        let i64_at = |at: usize| i64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"));
        let gid_at = |at: usize| -> [u8; 16] { b[at..at + 16].try_into().expect("16 bytes") };
        if b.len() == 33 && b[16] == 16 {
            return Ok(Attachment {
                sequence: i64_at(0),
                timestamp_ns: i64_at(8),
                gid: gid_at(17),
            });
        }
        // Jazzy 0.2.0-0.2.3: each value after its name (a LEB128 length, here one byte).
        let key = |at: usize, k: &[u8]| {
            b.get(at) == Some(&(k.len() as u8)) && b.get(at + 1..at + 1 + k.len()) == Some(k)
        };
        let (s, t, g) = (16usize, 16 + 8 + 17, 16 + 8 + 17 + 8 + 11);
        if b.len() == 77
            && key(0, V1_KEYS[0])
            && key(s + 8, V1_KEYS[1])
            && key(t + 8, V1_KEYS[2])
            && b[g] == 16
        {
            return Ok(Attachment {
                sequence: i64_at(s),
                timestamp_ns: i64_at(t),
                gid: gid_at(g + 1),
            });
        }
        Err(AttachmentError::Layout(b.len()))
    }
}

/// `/` inside a liveliness token's field, as rmw_zenoh writes it.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// What a liveliness token declares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Node,
    Publisher,
    Subscription,
}

impl EntityKind {
    fn code(self) -> &'static str {
        match self {
            EntityKind::Node => "NN",
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// The QoS of the agent's topics, in the token's notation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub best_effort: bool,
    pub depth: u32,
}

impl Qos {
    /// Reliable, volatile, keep-last `depth` (Nav2's commands and plans).
    pub const fn reliable(depth: u32) -> Qos {
        Qos {
            best_effort: false,
            depth,
        }
    }
    /// Best effort (ROS's sensor-data profile, as Nav2 subscribes to scans).
    pub const fn sensor_data(depth: u32) -> Qos {
        Qos {
            best_effort: true,
            depth,
        }
    }

    /// Fields equal to rmw_zenoh's defaults are left empty.
    pub fn token(&self) -> String {
        let reliability = if self.best_effort { "2" } else { "" };
        let depth = if self.depth == 42 || self.depth == 0 {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!("{reliability}::,{depth}:,:,:,,")
    }
}

/// A node of the ROS graph, as its liveliness tokens name it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GraphNode {
    pub domain: u32,
    /// The zenoh session's id (`session.zid()`), lowercase hex.
    pub zid: String,
    pub node_id: u32,
    /// `/` for the default enclave and the root namespace.
    pub enclave: String,
    pub namespace: String,
    pub name: String,
}

impl GraphNode {
    fn prefix(&self, entity_id: u32, kind: EntityKind) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity_id}/{}/{}/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            kind.code(),
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's own token.
    pub fn token(&self) -> String {
        self.prefix(self.node_id, EntityKind::Node)
    }

    /// A publisher's or subscription's token on `fq_topic`.
    pub fn entity_token<T: RosMessage>(
        &self,
        entity_id: u32,
        kind: EntityKind,
        fq_topic: &str,
        qos: Qos,
    ) -> String {
        self.entity_token_of(entity_id, kind, fq_topic, ros_type::<T>(), qos)
    }

    /// [`GraphNode::entity_token`] for a type chosen at run time.
    pub fn entity_token_of(
        &self,
        entity_id: u32,
        kind: EntityKind,
        fq_topic: &str,
        ty: RosType,
        qos: Qos,
    ) -> String {
        format!(
            "{}/{}/{}/{}/{}",
            self.prefix(entity_id, kind),
            mangle(fq_topic),
            mangle(&dds_type_name(ty.name)),
            mangle(ty.hash),
            qos.token()
        )
    }
}

/// A publisher's GID: the XXH3-128 of its liveliness token, low half first.
pub fn gid_of(token: &str) -> [u8; 16] {
    xxhash_rust::xxh3::xxh3_128(token.as_bytes()).to_le_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{LaserScan, Twist};

    const ZID: &str = "8b20917502ee955ac4476e0266340d5c";

    #[test]
    fn topic_keys_are_rmw_zenohs() {
        assert_eq!(
            topic_key::<Twist>(0, "/cmd_vel"),
            "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
        );
        let fq = fully_qualified("/robot1", "cmd_vel").unwrap();
        assert_eq!(fq, "/robot1/cmd_vel");
        assert!(topic_key::<Twist>(3, &fq).starts_with("3/robot1/cmd_vel/geometry_msgs::"));
        assert_eq!(fully_qualified("/robot1", "/scan").unwrap(), "/scan");
        assert_eq!(fully_qualified("/", "scan").unwrap(), "/scan");
        for bad in ["", "a//b", "sp ace", "1abc", "a/"] {
            assert!(fully_qualified("/", bad).is_err(), "{bad:?}");
        }
        assert!(matches!(
            fully_qualified("/", "~/x"),
            Err(NameError::Private(_))
        ));
        assert_eq!(
            dds_type_name("sensor_msgs/msg/LaserScan"),
            "sensor_msgs::msg::dds_::LaserScan_"
        );
    }

    #[test]
    fn the_attachment_is_33_bytes_and_the_old_layout_is_read() {
        let a = Attachment {
            sequence: 1,
            timestamp_ns: 1_700_000_000_123_456_789,
            gid: *b"0123456789abcdef",
        };
        let b = a.encode();
        assert_eq!(b.len(), 33);
        assert_eq!(&b[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&b[8..16], &[0x15, 0xcd, 0x85, 0x3d, 0xfe, 0x9c, 0x97, 0x17]);
        assert_eq!(b[16], 0x10);
        assert_eq!(Attachment::decode(&b).unwrap(), a);
        // Jazzy 0.2.0-0.2.3's named layout.
        let mut v1 = Vec::new();
        v1.push(15);
        v1.extend_from_slice(b"sequence_number");
        v1.extend_from_slice(&1i64.to_le_bytes());
        v1.push(16);
        v1.extend_from_slice(b"source_timestamp");
        v1.extend_from_slice(&a.timestamp_ns.to_le_bytes());
        v1.push(10);
        v1.extend_from_slice(b"source_gid");
        v1.push(16);
        v1.extend_from_slice(&a.gid);
        assert_eq!(v1.len(), 77);
        assert_eq!(Attachment::decode(&v1).unwrap(), a);
        for bad in [&b[..32], &v1[..76], &[0u8; 33][..], &[][..]] {
            assert!(Attachment::decode(bad).is_err());
        }
    }

    #[test]
    fn liveliness_tokens_are_rmw_zenohs() {
        let node = GraphNode {
            domain: 0,
            zid: ZID.into(),
            node_id: 0,
            enclave: "/".into(),
            namespace: "/".into(),
            name: "teleop".into(),
        };
        assert_eq!(node.token(), format!("@ros2_lv/0/{ZID}/0/0/NN/%/%/teleop"));
        assert_eq!(
            node.entity_token::<Twist>(1, EntityKind::Publisher, "/cmd_vel", Qos::reliable(10)),
            format!(
                "@ros2_lv/0/{ZID}/0/1/MP/%/%/teleop/%cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a/::,10:,:,:,,"
            )
        );
        assert_eq!(
            node.entity_token::<LaserScan>(
                2,
                EntityKind::Subscription,
                "/scan",
                Qos::sensor_data(5)
            ),
            format!(
                "@ros2_lv/0/{ZID}/0/2/MS/%/%/teleop/%scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828/2::,5:,:,:,,"
            )
        );
        let ns = GraphNode {
            namespace: "/robot1".into(),
            ..node
        };
        assert_eq!(
            ns.token(),
            format!("@ros2_lv/0/{ZID}/0/0/NN/%/%robot1/teleop")
        );
        assert_eq!(Qos::reliable(42).token(), "::,:,:,:,,");
    }

    #[test]
    fn a_gid_is_the_xxh3_128_of_its_token_low_half_first() {
        // XXH3-128 of the empty input, the reference implementation's value.
        let empty = 0x99aa_06d3_0147_98d8_6001_c324_468d_497f_u128;
        assert_eq!(gid_of(""), empty.to_le_bytes());
        assert_eq!(gid_of("")[..8], 0x6001_c324_468d_497f_u64.to_le_bytes());
    }
}
