//! Tether's simulated world and classical experts.
//!
//! - [`map`]: hospital floor plans (TOML) and ROS map_server maps;
//! - [`geometry`], [`grid`]: parry2d scene, distance field, A*;
//! - [`robot`]: differential drive and LiDAR; [`pedestrians`]: social force;
//! - [`world`]: episodes with the paper's observation, reward and termination;
//! - [`planner`]: DWA and TEB behind [`planner::LocalPlanner`];
//! - [`eval`]: paired evaluation and the paper's Table I metrics;
//! - [`policy`]: learned policies (ONNX through onnxruntime) as controllers;
//! - [`remote`]: the simulator on the zenoh network (remote eval, training worker, body);
//! - [`bench`]: throughput figures.

pub mod bench;
pub mod costmap;
pub mod eval;
pub mod geometry;
pub mod grid;
pub mod map;
pub mod pedestrians;
pub mod planner;
pub mod policy;
pub mod remote;
pub mod render;
pub mod robot;
pub mod scenario;
pub mod world;

pub use map::Map;
pub use robot::{Pose2, Twist};
pub use scenario::EpisodeSpec;
pub use world::{Observation, Outcome, World, WorldConfig};
