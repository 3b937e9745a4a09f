//! Tether's classical experts, alone: DWA and TEB behind one trait
//! ([`LocalPlanner`]), TEB's homotopy classes, the local costmap, the static
//! map's distance field and A*, move_base's supervision of a goal, and APPLR's
//! mapping from a policy's output to a planner's parameters.
//!
//! A planner sees only what a robot has: the local costmap built from its own
//! scan, the static map, the global path and its odometry ([`PlannerInput`]),
//! and answers a velocity command ([`PlanOutput`]). Nothing here does I/O or
//! knows the simulator: the simulator, the learner and a robot agent drive
//! these through that interface, and each planner is tested and benchmarked
//! on hand-made inputs.
//!
//! - [`geometry`]: the static scene (parry2d shapes), rays and nearest points;
//! - [`grid`]: the occupancy grid's distance field and A*;
//! - [`costmap`]: the rolling local costmap from a scan, with inflation;
//! - [`kinematics`]: pose, velocity, footprint and limits, the LiDAR's layout;
//! - [`dwa`], [`teb`] (with [`homotopy`] and the [`banded`] solver): the
//!   planners, with ROS's defaults;
//! - [`move_base`]: patience, recoveries and aborts around a local planner;
//! - [`applr`]: APPLR's parameter policy's output as DWA or TEB parameters;
//! - [`corridor`]: a hand-made corridor and a closed loop through it, on which
//!   the planners are tested and timed alone (`tests/alone.rs`,
//!   `examples/plan_timing.rs`).

pub mod applr;
pub mod banded;
pub mod corridor;
pub mod costmap;
pub mod dwa;
pub mod geometry;
pub mod grid;
pub mod homotopy;
pub mod kinematics;
pub mod move_base;
pub mod teb;

use crate::costmap::LocalCostmap;
use crate::geometry::{StaticScene, V2};
use crate::grid::Grid;
use crate::kinematics::{Pose2, RobotConfig, Twist};

pub use dwa::{Dwa, DwaParams};
pub use teb::{Teb, TebParams};

/// Everything a local planner may look at in one control step.
pub struct PlannerInput<'a> {
    pub pose: Pose2,
    pub vel: Twist,
    pub costmap: &'a LocalCostmap,
    /// The static map as a distance field (static layer).
    pub static_map: &'a Grid,
    /// The static map's geometry (for exact nearest-wall points).
    pub scene: &'a StaticScene,
    /// The global path from the point closest to the robot onwards.
    pub path: &'a [V2],
    pub goal: V2,
    pub robot: &'a RobotConfig,
    /// Control period (s): the horizon of the dynamic window.
    pub control_period: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanOutput {
    pub cmd: Twist,
    /// false when the planner found no valid command (it then asks to stop).
    pub ok: bool,
}

pub trait LocalPlanner: Send {
    fn name(&self) -> &'static str;
    /// Compute the velocity command for this control step.
    fn plan(&mut self, input: &PlannerInput) -> PlanOutput;
    /// Forget any warm-start state (new episode).
    fn reset(&mut self);
}

/// A planner's (or move_base's) parameter its ROS package would not
/// accept, or with which it could not plan: the key as a world
/// configuration names it, what it must be, what it was.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} {rule}, got {got}")]
pub struct ParamError {
    /// `planners.teb.dt_ref`, `move_base.planner_patience`, ...
    pub key: String,
    /// What it must be ("must be > 0").
    pub rule: String,
    /// What it was.
    pub got: String,
}

impl ParamError {
    pub fn new(key: impl Into<String>, rule: impl Into<String>, got: impl ToString) -> Self {
        ParamError {
            key: key.into(),
            rule: rule.into(),
            got: got.to_string(),
        }
    }
}

/// Which classical planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum PlannerKind {
    Dwa,
    Teb,
}

/// Parameters of both planners (the `[dwa]` and `[teb]` tables of a world config).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerParams {
    pub dwa: DwaParams,
    pub teb: TebParams,
}

impl PlannerParams {
    /// The planners of the tether-v1 world.
    pub fn tether_v1() -> PlannerParams {
        PlannerParams {
            dwa: DwaParams::tether_v1(),
            teb: TebParams::tether_v1(),
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        self.dwa.validate()?;
        self.teb.validate()
    }
}

impl PlannerKind {
    /// The planner with default (ROS) parameters.
    pub fn build(self) -> Box<dyn LocalPlanner> {
        self.build_with(&PlannerParams::default())
    }

    pub fn build_with(self, p: &PlannerParams) -> Box<dyn LocalPlanner> {
        match self {
            PlannerKind::Dwa => Box::new(Dwa::new(p.dwa.clone())),
            PlannerKind::Teb => Box::new(Teb::new(p.teb.clone())),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            PlannerKind::Dwa => "dwa",
            PlannerKind::Teb => "teb",
        }
    }
}

/// A planner name that is none of them.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown planner {0:?}: the planners are dwa, teb")]
pub struct UnknownPlanner(pub String);

impl std::str::FromStr for PlannerKind {
    type Err = UnknownPlanner;
    fn from_str(s: &str) -> Result<PlannerKind, UnknownPlanner> {
        [PlannerKind::Dwa, PlannerKind::Teb]
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| UnknownPlanner(s.into()))
    }
}

impl std::fmt::Display for PlannerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The part of the global path inside a window of `radius` around the robot
/// (the local plan ROS planners receive), and its last point (the local goal).
pub fn local_plan(path: &[V2], center: V2, radius: f64) -> &[V2] {
    let mut end = 0;
    for (i, p) in path.iter().enumerate() {
        if (*p - center).length() > radius {
            break;
        }
        end = i + 1;
    }
    &path[..end.max(1.min(path.len()))]
}
