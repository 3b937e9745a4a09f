//! ROS 2 on zenoh as rmw_zenoh puts it on the wire, without I/O: the
//! messages in CDR with their type hashes ([`msgs`]); the key expressions,
//! attachments and liveliness tokens around them ([`keys`]). The spec is
//! `ROS2.md` beside this crate; the robot agent speaks it to a robot, the
//! simulated body speaks it as one.

pub mod keys;
pub mod msgs;
pub mod nav2;
