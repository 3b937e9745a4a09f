//! DWA and TEB on a known map, and the Table I metrics on fixture episodes.

use planners::geometry::v2;
use planners::{Dwa, DwaParams, LocalPlanner, PlannerKind, Teb, TebParams};
use sim_worker::eval::{self, EpisodeMetrics};
use sim_worker::map::Map;
use sim_worker::scenario::{Crowd, EpisodeSpec};
use sim_worker::world::{Outcome, World, WorldConfig};
use sim_worker::{Pose2, Twist};
use std::sync::Arc;

use crate::common;

/// A 12 m x 6 m room with a 1.6 m x 1.6 m box on the straight line from start to goal.
fn room_with_box() -> Arc<Map> {
    common::walled_room(
        "box_room",
        12.0,
        6.0,
        "[[box]]\nname = \"crate\"\ncenter = [6.0, 3.0]\nsize = [1.6, 1.6]\n",
    )
}

fn drive(kind: PlannerKind, max_steps: usize) -> (Outcome, usize, usize, f64, f64) {
    let map = room_with_box();
    let mut cfg = WorldConfig::default();
    cfg.episode.max_steps = max_steps;
    let mut w = World::new(map.clone(), cfg).unwrap();
    let spec = EpisodeSpec {
        name: "around_the_box".into(),
        seed: 1,
        start: Pose2::new(1.5, 3.0, 0.0),
        goal: v2(10.5, 3.0),
        crowd: Crowd::Scripted(vec![]),
        max_steps: None,
    };
    let (m, signals) = common::planner_episode(&mut w, &spec, kind);
    // The straight line is blocked: the robot must have left it by more than the box's half-width.
    let max_offset = signals
        .iter()
        .map(|s| (s.y - 3.0).abs())
        .fold(0.0, f64::max);
    let min_clear = signals
        .iter()
        .map(|s| s.clearance)
        .fold(f64::INFINITY, f64::min);
    (m.outcome, m.steps, m.collisions, max_offset, min_clear)
}

#[test]
fn dwa_reaches_the_goal_around_an_obstacle() {
    let (outcome, steps, collisions, offset, clear) = drive(PlannerKind::Dwa, 200);
    assert_eq!(outcome, Outcome::ReachedGoal, "after {steps} steps");
    assert_eq!(collisions, 0);
    assert!(offset > 0.8 + 0.22, "went around: max offset {offset}");
    assert!(clear > 0.0, "never touched anything: {clear}");
    // 8 m at DWA's 0.55 m/s is at least 30 steps of 0.5 s.
    assert!(steps >= 28, "{steps}");
}

#[test]
fn teb_reaches_the_goal_around_an_obstacle() {
    let (outcome, steps, collisions, offset, clear) = drive(PlannerKind::Teb, 300);
    assert_eq!(outcome, Outcome::ReachedGoal, "after {steps} steps");
    assert_eq!(collisions, 0);
    assert!(offset > 0.8 + 0.22, "went around: max offset {offset}");
    assert!(clear > 0.0, "{clear}");
    // TEB's max_vel_x is 0.4 m/s: slower than DWA.
    assert!(steps >= 40, "{steps}");
}

#[test]
fn planners_respect_their_velocity_limits_and_see_only_the_scan() {
    let map = room_with_box();
    let mut w = World::new(map.clone(), WorldConfig::default()).unwrap();
    let spec = EpisodeSpec {
        name: "limits".into(),
        seed: 1,
        start: Pose2::new(1.5, 3.0, 0.0),
        goal: v2(10.5, 3.0),
        crowd: Crowd::Scripted(vec![]),
        max_steps: None,
    };
    w.reset(&spec).unwrap();
    let dp = DwaParams::default();
    let tp = TebParams::default();
    let mut dwa = Dwa::new(dp.clone());
    let mut teb = Teb::new(tp.clone());
    for _ in 0..40 {
        let d = dwa.plan(&w.planner_input());
        let t = teb.plan(&w.planner_input());
        assert!(d.ok && t.ok);
        assert!(d.cmd.v >= dp.min_vel_x - 1e-12 && d.cmd.v <= dp.max_vel_x + 1e-12);
        assert!(d.cmd.w.abs() <= dp.max_vel_theta + 1e-12);
        assert!(t.cmd.v >= -tp.max_vel_x_backwards - 1e-12 && t.cmd.v <= tp.max_vel_x + 1e-12);
        assert!(t.cmd.w.abs() <= tp.max_vel_theta + 1e-12);
        // TEB's band stays time-feasible: every interval positive, consecutive
        // poses about dt_ref apart in time.
        let band = teb.band().expect("a band after a feasible plan");
        assert!(band.dts.iter().all(|dt| *dt > 0.0));
        assert_eq!(band.poses.len(), band.dts.len() + 1);
        if w.step(d.cmd).unwrap().outcome != Outcome::Running {
            break;
        }
    }
    // The dynamic window: from rest with acc_lim_x 2.5 over 0.5 s, DWA may pick any
    // speed up to max_vel_x; from 0.55 m/s it cannot command below 0.
    let (lo, hi, _, _) = dwa.window(Twist::new(0.0, 0.0), 0.5);
    assert_eq!((lo, hi), (0.0, 0.55));
    let small = Dwa::new(DwaParams {
        acc_lim_x: 0.2,
        ..DwaParams::default()
    });
    let (lo, hi, _, _) = small.window(Twist::new(0.3, 0.0), 0.5);
    assert!((lo - 0.2).abs() < 1e-12 && (hi - 0.4).abs() < 1e-12);
}

fn ep(
    method: &str,
    outcome: Outcome,
    steps: usize,
    prox: f64,
    stuck: usize,
    rmse: f64,
) -> EpisodeMetrics {
    EpisodeMetrics {
        method: method.into(),
        episode: 0,
        seed: 0,
        name: String::new(),
        outcome,
        steps,
        proximity_pct: prox,
        stuck_steps: stuck,
        stuck_pct: 100.0 * stuck as f64 / steps as f64,
        rmse,
        collisions: 0,
        replans: 0,
        episode_return: 0.0,
        path_length: 0.0,
        proximity_clearance_pct: None,
        stuck_clearance_pct: None,
        contacts_walker: None,
        contacts_wheelchair: None,
        contacts_static: None,
        at_fault_contacts: None,
        at_fault_people: None,
        shield_commands: None,
        shield_shielded: None,
        shield_brakes: None,
        shield_steps: None,
    }
}

/// Table I rows from fixture episodes; expected values computed by hand /
/// with scipy (stats/reference/make_reference.py uses the same formulas).
#[test]
fn table_rows_from_fixture_episodes() {
    use Outcome::*;
    let base = vec![
        ep("dwa", ReachedGoal, 100, 40.0, 1, 0.0),
        ep("dwa", ReachedGoal, 120, 50.0, 0, 0.0),
        ep("dwa", AbortedTrapped, 60, 30.0, 9, 0.0),
        ep("dwa", ReachedGoal, 110, 45.0, 0, 0.0),
    ];
    let other = vec![
        ep("teb", ReachedGoal, 200, 20.0, 2, 0.5),
        ep("teb", Timeout, 800, 25.0, 8, 0.4),
        ep("teb", ReachedGoal, 220, 30.0, 0, 0.6),
        ep("teb", AbortedNoPlan, 90, 35.0, 0, 0.5),
    ];
    let b = eval::summarize_method(&base, None);
    assert_eq!((b.reached, b.aborted, b.timeouts), (3, 1, 0));
    let s = b.steps.unwrap();
    assert_eq!(s.n, 3);
    assert!((s.mean - 110.0).abs() < 1e-12);
    // t_{0.975, 2} = 4.302652729749462; sd = 10: half width 4.3027 * 10 / sqrt(3).
    assert!((s.half_width() - 4.302652729749462 * 10.0 / 3f64.sqrt()).abs() < 1e-9);
    assert!((b.stuck_pct - 100.0 * 10.0 / 390.0).abs() < 1e-12);
    let o = eval::summarize_method(&other, Some(&base));
    assert_eq!((o.reached, o.aborted, o.timeouts), (2, 1, 1));
    assert!((o.steps.unwrap().mean - 210.0).abs() < 1e-12);
    assert!((o.steps_delta_pct.unwrap() - 100.0 * (210.0 - 110.0) / 110.0).abs() < 1e-9);
    // scipy.stats.ttest_ind([20,25,30,35],[40,50,30,45], equal_var=False).pvalue
    assert!(
        (o.proximity_p.unwrap() - 0.045_224_646_059_66).abs() < 1e-9,
        "{:?}",
        o.proximity_p
    );
    assert!((o.rmse.unwrap().mean - 0.5).abs() < 1e-12);
    let table = eval::format_table(&[b, o], PlannerKind::Dwa);
    assert!(
        table.contains("dwa") && table.contains("teb") && table.contains("+91%"),
        "{table}"
    );
}

/// A pillar straight ahead: TEB's roadmap finds a band on each side of it, each
/// is optimised, and the one commanded from is the cheaper.
#[test]
fn teb_homotopy_classes_go_both_ways_round_an_obstacle_and_keep_the_cheaper() {
    let map = common::walled_room(
        "pillar_room",
        10.0,
        6.0,
        "[[box]]\nname = \"pillar\"\ncenter = [3.0, 3.0]\nsize = [0.3, 0.3]\n",
    );
    let mut w = World::new(map, WorldConfig::default()).unwrap();
    w.reset(&EpisodeSpec {
        name: "pillar".into(),
        seed: 1,
        start: Pose2::new(1.5, 3.0, 0.0),
        goal: v2(8.5, 3.0),
        crowd: Crowd::Scripted(vec![]),
        max_steps: None,
    })
    .unwrap();
    let params = TebParams {
        // Pure cost comparison: no bonus for the initial plan's class.
        selection_prefer_initial_plan: 1.0,
        ..TebParams::default()
    };
    assert!(params.enable_homotopy_class_planning);
    let mut teb = Teb::new(params);
    // The roadmap is random (seeded): a few calls from the same state.
    let mut out = teb.plan(&w.planner_input());

    for _ in 0..9 {
        if teb.classes().len() >= 2 {
            break;
        }
        out = teb.plan(&w.planner_input());
    }
    assert!(out.ok);
    let classes = teb.classes();
    assert!(classes.len() >= 2, "{} classes", classes.len());
    // Where each band crosses the pillar's x: above or below it.
    let side = |b: &planners::teb::Band| {
        let q = b
            .poses
            .iter()
            .min_by(|a, c| (a[0] - 3.0).abs().total_cmp(&(c[0] - 3.0).abs()))
            .unwrap();
        q[1] > 3.0
    };
    assert!(classes.iter().any(|(b, _, _)| side(b)));
    assert!(classes.iter().any(|(b, _, _)| !side(b)));
    let selected: Vec<_> = classes.iter().filter(|c| c.2).collect();
    assert_eq!(selected.len(), 1);
    let best = selected[0].1;
    assert!(best.is_finite());
    assert!(classes.iter().all(|c| best <= c.1), "{classes:?}");
    // The command follows the selected band: it turns towards its side.
    let up = side(selected[0].0);
    assert_eq!(out.cmd.w > 0.0, up, "w {}", out.cmd.w);
}

/// The study's three named scenarios (Figure 3) in the paper's world, each
/// planner driving at move_base's controller frequency: both reach the goal.
#[test]
fn dwa_and_teb_reach_the_goal_in_the_named_scenarios() {
    let map = Arc::new(Map::hospital());
    for name in [
        "hallway_trash_can_person",
        "corridor_person",
        "doorway_crossing",
    ] {
        for kind in [PlannerKind::Dwa, PlannerKind::Teb] {
            let spec = EpisodeSpec::scenario(&map, name, 1).unwrap();
            let mut w = World::new(map.clone(), WorldConfig::default()).unwrap();
            let (m, _) = common::planner_episode(&mut w, &spec, kind);
            assert_eq!(
                m.outcome,
                Outcome::ReachedGoal,
                "{kind} in {name} after {} steps",
                m.steps
            );
        }
    }
}

/// A robot wider than every door of a map with doors is refused by name.
#[test]
fn a_footprint_that_cannot_pass_any_door_is_refused() {
    let map = Arc::new(Map::hospital());
    let widest = map.door_widths.iter().copied().fold(0.0, f64::max);
    let mut cfg = WorldConfig::default();
    cfg.robot.radius = widest / 2.0 + 0.01;
    let e = World::new(map.clone(), cfg)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("cannot pass any door of map hospital"), "{e}");
    // The default robot passes the narrowest 0.9 m doors.
    let narrowest = map
        .door_widths
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    assert!((narrowest - 0.9).abs() < 1e-9);
    assert!(World::new(map, WorldConfig::default()).is_ok());
}

/// TEB's bands optimised in parallel (ROS's enable_multithreading) give the same
/// commands, bit for bit, as optimised one after another.
#[test]
fn teb_multithreading_changes_no_command() {
    let map = Arc::new(Map::hospital());
    let spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    let drive = |threads: bool| {
        let mut w = World::new(map.clone(), WorldConfig::default()).unwrap();
        w.reset(&spec).unwrap();
        let mut teb = Teb::new(TebParams {
            enable_multithreading: threads,
            ..TebParams::default()
        });
        let mut trace = Vec::new();
        let mut most_bands = 0;
        for _ in 0..120 {
            let r = w
                .step_with(sim_worker::world::Driver::Planner(&mut teb))
                .unwrap();
            most_bands = most_bands.max(teb.last_classes);
            trace.push((r.command.v.to_bits(), r.command.w.to_bits()));
            if r.outcome != Outcome::Running {
                break;
            }
        }
        (trace, most_bands)
    };
    let (parallel, bands) = drive(true);
    let (serial, _) = drive(false);
    assert!(bands >= 2, "the scenario has more than one class: {bands}");
    assert_eq!(parallel, serial);
}

/// APPLR's tuned TEB in the hospital world: the policy's limits in force for
/// the step, the base kept for the next.
#[test]
fn the_tuned_teb_plans_with_the_policys_parameters_over_its_base() {
    use planners::applr::{TunedPlanner, applr_high};
    let map = std::sync::Arc::new(Map::hospital());
    let cfg = WorldConfig::default();
    let mut world = World::new(map.clone(), cfg.clone()).expect("a world");
    let spec = EpisodeSpec::random(&map, 7, 0, cfg.robot.radius).expect("an episode");
    world.reset(&spec).expect("reset");
    let mut t = TunedPlanner::new(PlannerKind::Teb, &cfg.planners);
    assert!(matches!(t, TunedPlanner::Teb { .. }));
    let fast = applr_high(PlannerKind::Teb);
    let a = t.plan_with(&fast, &world.planner_input());
    let TunedPlanner::Teb { planner, base } = &t else {
        unreachable!("built as TEB")
    };
    // The policy's limits are in force, the base's are kept for the next step.
    assert_eq!(planner.params.max_vel_x, 1.0);
    assert_eq!(base.max_vel_x, cfg.planners.teb.max_vel_x);
    assert!(a.cmd.v.is_finite() && a.cmd.w.is_finite(), "{a:?}");
    assert!(a.cmd.v <= 1.0 + 1e-9);
}
