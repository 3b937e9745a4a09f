//! ROS 2 on zenoh as rmw_zenoh puts it on the wire: the messages in CDR,
//! with their type hashes ([`msgs`]); the key expressions, attachments and
//! liveliness tokens around them ([`keys`]); a LaserScan of any scanner as the model's
//! scan ([`scan`]).

pub mod keys;
pub mod msgs;
pub mod scan;
