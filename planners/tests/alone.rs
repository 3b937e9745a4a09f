//! Each planner, with ROS's defaults, drives the hand-made corridor round
//! its box to the goal in a closed loop, with nothing but this crate.

use planners::corridor::Corridor;
use planners::{DwaParams, LocalPlanner, PlannerKind, TebParams};

fn drives_round_the_box(kind: PlannerKind, max_vel_x: f64) {
    let corridor = Corridor::new();
    let mut planner: Box<dyn LocalPlanner> = kind.build();
    let drive = corridor.drive(planner.as_mut(), 1200);
    let steps = drive
        .reached
        .unwrap_or_else(|| panic!("{kind} did not reach the goal: {drive:?}"));
    // The footprint never touched a surface.
    assert!(
        drive.min_clearance > corridor.robot.radius,
        "{kind} came within {:.3} m of a surface",
        drive.min_clearance
    );
    // The straight line at the planner's top speed is the least it can
    // take; a planner that dithers in front of the box takes far longer
    // than twice that.
    let straight = (corridor.goal - corridor.start.pos()).length() - 0.3;
    let least = (straight / max_vel_x / corridor.period).floor() as usize;
    assert!(
        (least..2 * least).contains(&steps),
        "{kind} took {steps} steps (at least {least})"
    );
    assert_eq!(drive.plan_times.len(), steps);
}

#[test]
fn dwa_drives_round_the_box_to_the_goal() {
    drives_round_the_box(PlannerKind::Dwa, DwaParams::default().max_vel_x);
}

#[test]
fn teb_drives_round_the_box_to_the_goal() {
    drives_round_the_box(PlannerKind::Teb, TebParams::default().max_vel_x);
}
