//! Tether's simulated world, driven by the classical experts of the
//! `planners` crate (DWA, TEB, the costmap, A*, move_base's supervision).
//!
//! - [`map`]: hospital floor plans (TOML) and ROS map_server maps;
//! - [`robot`]: differential drive and LiDAR; [`pedestrians`]: social force;
//! - [`world`]: episodes with the paper's observation, reward and termination;
//!   [`config`]: its settings and their presets (`paper`, `tether-v1`);
//! - [`collector`]: the one episode collector of training (behaviour, noise,
//!   sink); [`controller`]: what drives the robot in an episode;
//! - [`eval`]: paired evaluation and the paper's Table I metrics;
//! - [`policy`]: learned policies (ONNX through onnxruntime) as controllers;
//! - [`remote`] (feature `remote`): the simulator on the zenoh network
//!   (remote evaluation, training worker, simulated body);
//! - [`bench`]: throughput figures.

pub mod bench;
pub mod collector;
pub mod config;
pub mod controller;
pub mod eval;
pub mod map;
pub mod paired;
pub mod pedestrians;
pub mod policy;
#[cfg(feature = "remote")]
pub mod remote;
pub mod render;
pub mod robot;
pub mod scenario;
pub mod seeds;
pub mod suite;
pub mod transfer;
pub mod world;

pub use map::Map;
pub use robot::{Pose2, Twist};
pub use scenario::EpisodeSpec;
pub use world::{Observation, Outcome, World, WorldConfig};
