//! What drives the robot in an episode: a classical planner, a learned
//! policy ([`crate::policy`]) or a model served over the network
//! ([`crate::remote`]), all behind [`Controller`].

use crate::robot::Twist;
use crate::world::{Observation, World};
use planners::{LocalPlanner, PlannerKind};

/// Anything that turns an observation into a velocity command.
pub trait Controller: Send {
    fn name(&self) -> String;
    fn reset(&mut self);
    /// `expert` is the reference planner's command in this same state.
    fn act(&mut self, world: &World, obs: &Observation, expert: Twist) -> Twist;
    /// The planner this controller is, if it is one (its command is then the expert's
    /// when it is also the reference, and need not be computed twice).
    fn planner_kind(&self) -> Option<PlannerKind> {
        None
    }
    /// The local planner, if this controller is one: the world then runs it
    /// as move_base does, at the controller frequency within each step.
    fn local_planner(&mut self) -> Option<&mut dyn LocalPlanner> {
        None
    }
}

/// A classical planner driving the robot, as move_base runs it (its recovery
/// behaviours' commands while they run).
pub struct PlannerController {
    pub kind: PlannerKind,
    pub planner: Box<dyn LocalPlanner>,
}

impl PlannerController {
    pub fn new(kind: PlannerKind) -> Self {
        PlannerController {
            kind,
            planner: kind.build(),
        }
    }

    pub fn with_params(kind: PlannerKind, params: &planners::PlannerParams) -> Self {
        PlannerController {
            kind,
            planner: kind.build_with(params),
        }
    }
}

impl Controller for PlannerController {
    fn name(&self) -> String {
        self.kind.name().to_string()
    }
    fn reset(&mut self) {
        self.planner.reset();
    }
    fn act(&mut self, world: &World, _obs: &Observation, _expert: Twist) -> Twist {
        world.expert(self.planner.as_mut()).cmd
    }
    fn planner_kind(&self) -> Option<PlannerKind> {
        Some(self.kind)
    }
    fn local_planner(&mut self) -> Option<&mut dyn LocalPlanner> {
        Some(self.planner.as_mut())
    }
}
