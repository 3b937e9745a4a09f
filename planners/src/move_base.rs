//! move_base's supervision of a navigation goal, as ROS's navigation stack
//! (noetic) runs it: when the global planner has found no plan for
//! `planner_patience`, or the local planner has given no valid command for
//! `controller_patience`, move_base runs its recovery behaviours one by one
//! (conservative costmap reset, in-place rotation, aggressive reset, rotation);
//! when the last one has run and the failure persists, it aborts the goal.
//! A component that works again resets the recovery sequence it had started.
//! `oscillation_timeout` is 0 (off) in ROS's defaults and here.
//!
//! This module is the state machine alone, with time passed in: the world
//! feeds it each control step whether a plan and a valid command exist, and
//! carries out the recovery it asks for (clearing its costmap, or the expert
//! commanding an in-place turn).

use serde::{Deserialize, Serialize};

/// move_base's parameters (ROS names and defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MoveBaseParams {
    /// Supervise as move_base does; false: the world's own rules
    /// (`episode.max_no_plan_steps`, the displacement rule).
    pub enabled: bool,
    /// How often move_base runs the local planner (Hz) while a planner
    /// drives; a learner acts once per control step whatever this is.
    pub controller_frequency: f64,
    /// How often the local costmap takes in the latest scan (Hz): costmap_2d's
    /// `update_frequency`, between the local planner's calls.
    pub costmap_update_frequency: f64,
    /// Seconds without a valid global plan before the recovery behaviours run.
    pub planner_patience: f64,
    /// Seconds without a valid command from the local planner before they run.
    pub controller_patience: f64,
    pub recovery_behavior_enabled: bool,
    /// Whether the rotate recoveries are among them.
    pub clearing_rotation_allowed: bool,
    /// The conservative reset clears obstacles farther than this (m).
    pub conservative_reset_dist: f64,
    /// The aggressive reset clears obstacles farther than this many
    /// circumscribed radii (ROS: 4).
    pub aggressive_reset_factor: f64,
    /// 0: oscillation is not a failure (ROS's default).
    pub oscillation_timeout: f64,
}

impl Default for MoveBaseParams {
    fn default() -> Self {
        MoveBaseParams {
            enabled: true,
            controller_frequency: 20.0,
            costmap_update_frequency: 5.0,
            planner_patience: 5.0,
            controller_patience: 15.0,
            recovery_behavior_enabled: true,
            clearing_rotation_allowed: true,
            conservative_reset_dist: 3.0,
            aggressive_reset_factor: 4.0,
            oscillation_timeout: 0.0,
        }
    }
}

impl MoveBaseParams {
    /// The recovery behaviours in the order move_base loads its defaults.
    pub fn recoveries(&self, circumscribed_radius: f64) -> Vec<Recovery> {
        if !self.recovery_behavior_enabled {
            return Vec::new();
        }
        let aggressive = self.aggressive_reset_factor * circumscribed_radius;
        let mut r = vec![Recovery::ClearCostmap {
            beyond: self.conservative_reset_dist,
        }];
        if self.clearing_rotation_allowed {
            r.push(Recovery::Rotate);
        }
        r.push(Recovery::ClearCostmap { beyond: aggressive });
        if self.clearing_rotation_allowed {
            r.push(Recovery::Rotate);
        }
        r
    }

    pub fn validate(&self) -> Result<(), crate::ParamError> {
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(crate::ParamError::new(
                    format!("move_base.{name}"),
                    "must be > 0",
                    v,
                ))
            }
        };
        positive("controller_frequency", self.controller_frequency)?;
        positive("costmap_update_frequency", self.costmap_update_frequency)?;
        positive("planner_patience", self.planner_patience)?;
        positive("controller_patience", self.controller_patience)?;
        positive("conservative_reset_dist", self.conservative_reset_dist)?;
        positive("aggressive_reset_factor", self.aggressive_reset_factor)
    }
}

/// A recovery behaviour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Recovery {
    /// Clear the costmaps' obstacles farther than this from the robot (m),
    /// then plan again.
    ClearCostmap { beyond: f64 },
    /// Turn in place once around (rotate_recovery).
    Rotate,
}

/// What failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    /// No valid global plan for `planner_patience`.
    Planning,
    /// No valid command for `controller_patience`.
    Controlling,
}

/// What move_base does after a control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    Continue,
    Recover(Recovery),
    /// Every recovery has run and this still fails: the goal is aborted.
    Abort(Trigger),
}

/// The supervision state of one goal.
#[derive(Debug, Clone, PartialEq)]
pub struct MoveBase {
    params: MoveBaseParams,
    recoveries: Vec<Recovery>,
    without_plan: f64,
    without_control: f64,
    next_recovery: usize,
    trigger: Option<Trigger>,
}

impl MoveBase {
    pub fn new(params: MoveBaseParams, circumscribed_radius: f64) -> MoveBase {
        MoveBase {
            recoveries: params.recoveries(circumscribed_radius),
            params,
            without_plan: 0.0,
            without_control: 0.0,
            next_recovery: 0,
            trigger: None,
        }
    }

    /// A new goal.
    pub fn reset(&mut self) {
        self.without_plan = 0.0;
        self.without_control = 0.0;
        self.next_recovery = 0;
        self.trigger = None;
    }

    /// The component that started the recovery sequence works again: the
    /// sequence starts over next time.
    fn works_again(&mut self, component: Trigger) {
        if self.trigger == Some(component) {
            self.next_recovery = 0;
            self.trigger = None;
        }
    }

    /// After `dt` seconds of control: whether a global plan exists now, and
    /// whether the local planner gave a valid command (ignored while there
    /// is no plan: move_base does not control without one).
    pub fn step(&mut self, dt: f64, plan: bool, control: bool) -> Decision {
        if plan {
            self.without_plan = 0.0;
            self.works_again(Trigger::Planning);
        } else {
            self.without_plan += dt;
        }
        if !plan {
            // Controlling waits for a plan.
        } else if control {
            self.without_control = 0.0;
            self.works_again(Trigger::Controlling);
        } else {
            self.without_control += dt;
        }
        let failed = if self.without_plan > self.params.planner_patience {
            Trigger::Planning
        } else if self.without_control > self.params.controller_patience {
            Trigger::Controlling
        } else {
            return Decision::Continue;
        };
        match self.recoveries.get(self.next_recovery) {
            Some(r) => {
                self.next_recovery += 1;
                self.trigger = Some(failed);
                // After a recovery move_base plans and controls afresh.
                self.without_plan = 0.0;
                self.without_control = 0.0;
                Decision::Recover(*r)
            }
            None => Decision::Abort(failed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mb() -> MoveBase {
        MoveBase::new(MoveBaseParams::default(), 0.22)
    }

    #[test]
    fn the_default_recoveries_are_move_bases() {
        let r = MoveBaseParams::default().recoveries(0.25);
        assert_eq!(
            r,
            vec![
                Recovery::ClearCostmap { beyond: 3.0 },
                Recovery::Rotate,
                Recovery::ClearCostmap { beyond: 1.0 },
                Recovery::Rotate
            ]
        );
        let p = MoveBaseParams {
            clearing_rotation_allowed: false,
            ..Default::default()
        };
        assert_eq!(p.recoveries(0.25).len(), 2);
    }

    #[test]
    fn no_plan_runs_every_recovery_then_aborts() {
        let mut m = mb();
        let mut decisions = Vec::new();
        for _ in 0..200 {
            match m.step(0.5, false, true) {
                Decision::Continue => {}
                d => decisions.push(d),
            }
            if matches!(decisions.last(), Some(Decision::Abort(_))) {
                break;
            }
        }
        // Each recovery after more than planner_patience (5 s = 11 half-second steps).
        assert_eq!(decisions.len(), 5);
        assert!(matches!(
            decisions[0],
            Decision::Recover(Recovery::ClearCostmap { .. })
        ));
        assert_eq!(decisions[1], Decision::Recover(Recovery::Rotate));
        assert_eq!(decisions[4], Decision::Abort(Trigger::Planning));
    }

    #[test]
    fn patience_counts_seconds_and_a_recovered_component_resets_the_sequence() {
        let mut m = mb();
        for _ in 0..10 {
            assert_eq!(
                m.step(0.5, false, true),
                Decision::Continue,
                "5 s is patience"
            );
        }
        assert!(matches!(m.step(0.5, false, true), Decision::Recover(_)));
        // The plan is back: the next failure starts from the first recovery again.
        assert_eq!(m.step(0.5, true, true), Decision::Continue);
        for _ in 0..10 {
            m.step(0.5, false, true);
        }
        assert_eq!(
            m.step(0.5, false, true),
            Decision::Recover(Recovery::ClearCostmap { beyond: 3.0 })
        );
    }

    #[test]
    fn no_valid_command_for_controller_patience_recovers_then_aborts() {
        let mut m = mb();
        for _ in 0..30 {
            assert_eq!(m.step(0.5, true, false), Decision::Continue);
        }
        assert!(matches!(m.step(0.5, true, false), Decision::Recover(_)));
        let mut last = Decision::Continue;
        for _ in 0..200 {
            last = m.step(0.5, true, false);
            if matches!(last, Decision::Abort(_)) {
                break;
            }
        }
        assert_eq!(last, Decision::Abort(Trigger::Controlling));
        // Without a plan there is no controlling, hence no controller failure.
        let mut m = mb();
        for _ in 0..8 {
            assert_eq!(m.step(0.5, false, false), Decision::Continue);
        }
    }

    #[test]
    fn without_recoveries_the_first_failure_aborts() {
        let p = MoveBaseParams {
            recovery_behavior_enabled: false,
            ..Default::default()
        };
        let mut m = MoveBase::new(p, 0.22);
        for _ in 0..10 {
            m.step(0.5, false, true);
        }
        assert_eq!(m.step(0.5, false, true), Decision::Abort(Trigger::Planning));
    }
}
