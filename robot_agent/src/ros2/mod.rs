//! The agent on a ROS 2 robot: the wire is `ros2_wire`'s (CDR messages,
//! rmw_zenoh's keys, attachments and graph tokens); here, a LaserScan of any
//! scanner as the model's scan ([`scan`]); the agent between Nav2 and the
//! base, sans-IO ([`adapter`]).

pub mod adapter;
pub mod scan;
