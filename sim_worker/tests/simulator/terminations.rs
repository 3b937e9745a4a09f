//! The paper preset's terminations, each with its reward, and the episode
//! metrics on a hand-made episode.

use planners::geometry::v2;
use sim_worker::eval::EpisodeTally;
use sim_worker::map::{Map, PedKind};
use sim_worker::scenario::{Crowd, EpisodeSpec, ScriptedPed};
use sim_worker::world::{MetricsConfig, Outcome, StepResult, World, WorldConfig};
use sim_worker::{Pose2, Twist};
use std::sync::Arc;

use crate::common;

/// Two 6 m x 6 m rooms joined by one 0.9 m door at x = 6, y = 2.55..3.45.
fn two_rooms() -> Arc<Map> {
    common::walled_room(
        "two_rooms",
        12.0,
        6.0,
        "[[wall]]\nfrom = [6.0, 0.0]\nto = [6.0, 2.55]\n[[wall]]\nfrom = [6.0, 3.45]\nto = [6.0, 6.0]\n",
    )
}

fn episode(start: Pose2, goal: [f64; 2], crowd: Vec<ScriptedPed>) -> EpisodeSpec {
    EpisodeSpec {
        name: "terminations".into(),
        seed: 7,
        start,
        goal: v2(goal[0], goal[1]),
        crowd: Crowd::Scripted(crowd),
        max_steps: None,
    }
}

/// Step with `cmd` (and the expert's validity) until the episode ends or
/// `limit` steps have passed; the last result.
fn run(w: &mut World, limit: usize, cmd: Twist, valid: bool) -> StepResult {
    loop {
        let r = w.step_reporting(cmd, valid).unwrap();
        if r.outcome != Outcome::Running || w.steps >= limit {
            return r;
        }
    }
}

#[test]
fn reaching_the_goal_is_terminal_and_pays_ten() {
    let mut w = World::new(two_rooms(), WorldConfig::default()).unwrap();
    w.reset(&episode(Pose2::new(2.0, 3.0, 0.0), [3.2, 3.0], vec![]))
        .unwrap();
    let r = run(&mut w, 10, Twist::new(0.6, 0.0), true);
    assert_eq!(r.outcome, Outcome::ReachedGoal);
    assert!(w.steps > 1, "the steps before paid the four terms");
    assert!(r.done && !r.truncated);
    assert_eq!(r.reward, 10.0);
}

#[test]
fn the_step_cap_is_a_truncation_and_costs_one() {
    let mut w = World::new(two_rooms(), WorldConfig::default()).unwrap();
    let mut spec = episode(Pose2::new(2.0, 3.0, 0.0), [10.0, 3.0], vec![]);
    spec.max_steps = Some(5);
    w.reset(&spec).unwrap();
    let first = w.step(Twist::ZERO).unwrap();
    assert_eq!(first.outcome, Outcome::Running);
    assert!(
        (first.reward - (-0.1 + first.progress)).abs() < 1e-12,
        "{first:?}"
    );
    let r = run(&mut w, 100, Twist::ZERO, true);
    assert_eq!((r.outcome, w.steps), (Outcome::Timeout, 5));
    assert!(r.truncated && !r.done);
    assert_eq!(r.reward, -1.0);
}

#[test]
fn no_valid_command_for_controller_patience_aborts_after_the_recoveries() {
    let cfg = WorldConfig::default();
    let patience = cfg.move_base.controller_patience;
    let mut w = World::new(two_rooms(), cfg).unwrap();
    w.reset(&episode(Pose2::new(2.0, 3.0, 0.0), [10.0, 3.0], vec![]))
        .unwrap();
    let mut steps_at_abort = 0;
    let mut recovered_turning = false;
    let r = loop {
        // The expert has no valid command; the robot does what the recovery
        // behaviour commands, if one runs, else stands.
        let cmd = w.recovery_command().unwrap_or(Twist::ZERO);
        recovered_turning |= cmd.w > 0.0;
        let r = w.step_reporting(cmd, false).unwrap();
        steps_at_abort += 1;
        if r.outcome != Outcome::Running || steps_at_abort > 800 {
            break r;
        }
    };
    assert_eq!(r.outcome, Outcome::AbortedNoControl);
    assert!(r.done && !r.truncated);
    assert_eq!(r.reward, -1.0);
    assert!(recovered_turning, "rotate_recovery ran before the abort");
    // Five failures of more than controller_patience each: four recoveries
    // and the abort.
    let t = steps_at_abort as f64 * 0.5;
    assert!(t > 5.0 * patience, "aborted after {t} s");
    // With valid commands the same standing robot is not aborted.
    w.reset(&episode(Pose2::new(2.0, 3.0, 0.0), [10.0, 3.0], vec![]))
        .unwrap();
    let r = run(&mut w, 150, Twist::ZERO, true);
    assert_eq!(r.outcome, Outcome::Running);
}

#[test]
fn a_door_blocked_for_good_is_no_plan_after_the_recoveries() {
    let map = two_rooms();
    let cfg = WorldConfig::default();
    let patience = cfg.move_base.planner_patience;
    let mut w = World::new(map, cfg).unwrap();
    // A wheelchair parked in the only door, the robot in front of it.
    let parked = ScriptedPed {
        start: v2(6.0, 3.0),
        goal: v2(6.0, 3.0),
        kind: PedKind::Wheelchair,
        speed: Some(0.0),
        delay: 0.0,
    };
    w.reset(&episode(
        Pose2::new(5.0, 3.0, 0.0),
        [10.0, 3.0],
        vec![parked],
    ))
    .unwrap();
    let mut n = 0;
    let r = loop {
        let cmd = w.recovery_command().unwrap_or(Twist::ZERO);
        let r = w.step_reporting(cmd, true).unwrap();
        n += 1;
        if r.outcome != Outcome::Running || n > 800 {
            break r;
        }
    };
    assert_eq!(r.outcome, Outcome::AbortedNoPlan, "after {n} steps");
    assert!(r.done && !r.truncated);
    assert_eq!(r.reward, -1.0);
    assert!(n as f64 * 0.5 > 5.0 * patience, "aborted after {n} steps");
    // The open door: the standing robot keeps its plan as long.
    w.reset(&episode(Pose2::new(5.0, 3.0, 0.0), [10.0, 3.0], vec![]))
        .unwrap();
    let r = run(&mut w, n, Twist::ZERO, true);
    assert_eq!(r.outcome, Outcome::Running);
}

#[test]
fn a_fast_contact_is_a_severe_collision_and_a_slow_one_is_counted() {
    let cfg = WorldConfig::default();
    let severe = cfg.episode.severe_collision_speed;
    assert_eq!(severe, 0.5);
    let mut w = World::new(two_rooms(), cfg).unwrap();
    // Facing the dividing wall 1.5 m away, the goal behind it.
    let towards_wall = episode(Pose2::new(4.2, 1.0, 0.0), [10.0, 1.0], vec![]);
    w.reset(&towards_wall).unwrap();
    let r = run(&mut w, 40, Twist::new(1.0, 0.0), true);
    assert_eq!(r.outcome, Outcome::AbortedCollision);
    assert!(r.collision && r.approach_speed >= severe, "{r:?}");
    assert!(r.done && !r.truncated);
    assert_eq!(r.reward, -1.0);
    assert_eq!(w.collisions, 1);

    // Creeping into it: one collision, counted, and the episode goes on.
    w.reset(&towards_wall).unwrap();
    let mut collisions = 0;
    for _ in 0..40 {
        let r = w.step(Twist::new(0.2, 0.0)).unwrap();
        collisions += r.collision as usize;
        assert_eq!(r.outcome, Outcome::Running, "{r:?}");
        if r.collision {
            assert!(r.approach_speed < severe, "{r:?}");
        }
    }
    assert_eq!((collisions, w.collisions), (1, 1));
}

fn hand_step(min_range: f64, progress: f64, stuck: bool, reward: f64) -> StepResult {
    StepResult {
        reward,
        done: false,
        truncated: false,
        outcome: Outcome::Running,
        min_range,
        true_min_range: min_range,
        clearance: min_range - 0.22,
        progress,
        stuck,
        true_stuck: stuck,
        collision: false,
        approach_speed: 0.0,
        contacts: Vec::new(),
        command: Twist::ZERO,
        requested: Twist::ZERO,
        shield: Default::default(),
    }
}

#[test]
fn episode_metrics_on_a_hand_made_episode() {
    let m = MetricsConfig::default();
    let mut t = EpisodeTally::default();
    // min_range 0.40, 0.60, 0.30, 1.00, 0.70: below 0.5 m twice (40%);
    // clearance 0.18, 0.38, 0.08, 0.78, 0.48: below 0.5 m four times (80%).
    // Stuck (R_s's condition, given) once: 20%. tether-v1's stuck (signed
    // progress < 0.01 and clearance < 0.15): only the third step (20%).
    let steps = [
        (hand_step(0.40, 0.20, false, -0.1), [0.5, 0.0], [0.4, 0.0]),
        (hand_step(0.60, 0.10, false, 0.0), [0.5, 0.3], [0.5, 0.0]),
        (hand_step(0.30, -0.005, true, -2.2), [0.0, 0.0], [0.0, 0.4]),
        (hand_step(1.00, 0.25, false, 0.15), [0.5, 0.0], [0.5, 0.0]),
        (hand_step(0.70, 0.25, false, 10.0), [0.3, -0.2], [0.3, -0.2]),
    ];
    for (r, c, e) in &steps {
        t.add(&m, r, Twist::new(c[0], c[1]), Twist::new(e[0], e[1]));
    }
    let s = t.shares();
    assert_eq!(t.steps, 5);
    assert!((s.proximity_pct - 40.0).abs() < 1e-12);
    assert!((s.stuck_pct - 20.0).abs() < 1e-12);
    assert!((s.proximity_clearance_pct - 80.0).abs() < 1e-12);
    assert!((s.stuck_clearance_pct - 20.0).abs() < 1e-12);
    // Squared errors 0.01, 0.09, 0.16, 0, 0: sqrt(0.26 / 5).
    assert!(
        (s.rmse - (0.26f64 / 5.0).sqrt()).abs() < 1e-12,
        "{}",
        s.rmse
    );
    assert!((t.episode_return - 7.85).abs() < 1e-12);
}
