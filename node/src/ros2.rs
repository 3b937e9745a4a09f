//! A ROS 2 entity on a zenoh session as rmw_zenoh declares it: a publisher
//! that puts rmw_zenoh's attachment on every sample, with its liveliness
//! token (so `ros2 topic info` sees it) and the GID hashed from that token.
//! The bytes are `ros2_wire`'s; this is the I/O around them.

use crate::NodeError;
use ros2_wire::keys::{Attachment, EntityKind, GraphNode, Qos, gid_of};
use ros2_wire::msgs::RosType;
use zenoh::Wait;

/// Nanoseconds since the Unix epoch (the attachment's source time).
pub fn unix_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

pub struct RosPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    gid: [u8; 16],
    sequence: i64,
}

impl RosPublisher {
    /// A publisher of `ty` on `key` (the topic's rmw_zenoh key), entity
    /// `entity_id` of `node`, then its token.
    pub fn declare(
        session: &zenoh::Session,
        node: &GraphNode,
        entity_id: u32,
        fq_topic: &str,
        key: String,
        ty: RosType,
        qos: Qos,
    ) -> Result<RosPublisher, NodeError> {
        let token = node.entity_token_of(entity_id, EntityKind::Publisher, fq_topic, ty, qos);
        let publisher = session
            .declare_publisher(key.clone())
            .wait()
            .map_err(|source| NodeError::Declare {
                what: "a ROS publisher",
                key,
                source,
            })?;
        let live = declare_token(session, &token)?;
        Ok(RosPublisher {
            publisher,
            _token: live,
            gid: gid_of(&token),
            sequence: 1,
        })
    }

    /// One sample with its attachment (sequence from 1, source time now).
    pub fn put(&mut self, payload: Vec<u8>) -> Result<(), zenoh::Error> {
        let attachment = Attachment {
            sequence: self.sequence,
            timestamp_ns: unix_ns(),
            gid: self.gid,
        };
        self.sequence += 1;
        self.publisher
            .put(payload)
            .attachment(attachment.encode())
            .wait()
    }

    pub fn key(&self) -> &str {
        self.publisher.key_expr().as_str()
    }
}

/// A graph token (a node's or a subscription's): alive until dropped.
pub fn declare_token(
    session: &zenoh::Session,
    token: &str,
) -> Result<zenoh::liveliness::LivelinessToken, NodeError> {
    session
        .liveliness()
        .declare_token(token.to_string())
        .wait()
        .map_err(|source| NodeError::Declare {
            what: "a ROS graph token",
            key: token.to_string(),
            source,
        })
}
