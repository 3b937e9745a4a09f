//! ROS 2 on zenoh as rmw_zenoh puts it on the wire: the messages in CDR
//! ([`msgs`]); the key expressions, attachments, liveliness tokens and type
//! hashes around them ([`keys`]); a LaserScan of any scanner as the model's
//! scan ([`scan`]).

pub mod keys;
pub mod msgs;
pub mod scan;
