//! Local planners ("experts"): DWA and TEB behind one trait.
//!
//! A planner sees only what a robot has: the local costmap built from its own
//! scan, the static map, the global path and its odometry.

pub mod banded;
pub mod dwa;
pub mod homotopy;
pub mod teb;

use crate::costmap::LocalCostmap;
use crate::geometry::{StaticScene, V2};
use crate::grid::Grid;
use crate::robot::{Pose2, RobotConfig, Twist};

pub mod applr;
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

/// Which classical planner.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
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

    pub fn validate(&self) -> Result<(), String> {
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
