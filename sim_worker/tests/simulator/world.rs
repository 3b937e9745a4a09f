//! The simulated world: determinism, pedestrians, observation/reward/termination,
//! and bad input.

use planners::PlannerKind;
use planners::geometry::v2;
use sim_worker::eval::{self, PlannerController};
use sim_worker::map::{Map, PedKind};
use sim_worker::scenario::{Crowd, EpisodeSpec, ScriptedPed};
use sim_worker::world::{Outcome, SimError, World, WorldConfig};
use sim_worker::{Pose2, Twist};
use std::sync::Arc;

fn hospital() -> Arc<Map> {
    Arc::new(Map::hospital())
}

/// Run `steps` DWA steps of a random episode and fingerprint every state bit.
fn fingerprint(map: &Arc<Map>, seed: u64, steps: usize) -> Vec<u64> {
    let cfg = WorldConfig::default();
    let spec = EpisodeSpec::random(map, seed, 14, cfg.robot.radius).unwrap();
    let mut world = World::new(map.clone(), cfg).unwrap();
    world.reset(&spec).unwrap();
    let mut dwa = PlannerKind::Dwa.build();
    let mut bits = Vec::new();
    for _ in 0..steps {
        let cmd = dwa.plan(&world.planner_input()).cmd;
        let r = world.step(cmd).unwrap();
        let obs = world.observation().to_vec();
        bits.extend(obs.iter().map(|v| v.to_bits() as u64));
        bits.push(world.robot.pose.x.to_bits());
        bits.push(world.robot.pose.theta.to_bits());
        bits.push(r.reward.to_bits());
        for p in &world.peds {
            bits.push(p.pos.x.to_bits());
            bits.push(p.pos.y.to_bits());
        }
        if r.outcome != Outcome::Running {
            break;
        }
    }
    bits
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let map = hospital();
    let a = fingerprint(&map, 7, 60);
    let b = fingerprint(&map, 7, 60);
    assert_eq!(a, b);
    // The route cache is shared through the map: a fresh map gives the same episode.
    let c = fingerprint(&hospital(), 7, 60);
    assert_eq!(a, c);
    let d = fingerprint(&map, 8, 60);
    assert_ne!(a, d);
}

#[test]
fn random_episodes_are_about_30m_across_rooms() {
    let map = hospital();
    for seed in 0..10 {
        let spec = EpisodeSpec::random(&map, seed, 14, 0.22).unwrap();
        let path = map
            .plan
            .astar(
                spec.start.pos(),
                spec.goal,
                &planners::grid::PlanQuery::clearance(0.22),
                None,
            )
            .unwrap();
        let len: f64 = path.windows(2).map(|w| (w[1] - w[0]).length()).sum();
        assert!((24.0..=36.0).contains(&len), "seed {seed}: path {len}");
        assert_ne!(map.room_of(spec.start.pos()), map.room_of(spec.goal));
    }
}

#[test]
fn observation_layout_and_reward_terms() {
    let map = hospital();
    let cfg = WorldConfig::default();
    let spec = EpisodeSpec::scenario(&map, "hallway_trash_can_person", 1).unwrap();
    let mut w = World::new(map.clone(), cfg.clone()).unwrap();
    let obs = w.reset(&spec).unwrap();
    assert_eq!(obs.scans().len(), 4 * 720);
    assert_eq!(obs.to_vec().len(), 4 * 720 + 5);
    assert!(
        obs.scans()
            .iter()
            .all(|r| r.is_finite() && *r >= 0.0 && *r <= 3.5)
    );
    // Waypoint straight ahead (the corridor runs east), at least 3 m away.
    let [s, c, d] = obs.waypoint();
    assert!(c > 0.95 && s.abs() < 0.3, "{s} {c}");
    assert!(d >= 3.0 - 1e-6);
    // Driving forward: progress towards the waypoint is positive, R_t = -0.1 applies.
    let r = w.step(Twist::new(0.5, 0.0)).unwrap();
    assert!(r.progress > 0.05, "{}", r.progress);
    let expected =
        -0.1 + r.progress + (r.clearance - 0.5).min(0.0) + if r.stuck { -2.0 } else { 0.0 };
    assert!((r.reward - expected).abs() < 1e-12);
    assert!(!r.done && !r.truncated);
    // The scans shift: the newest scan is last.
    let obs2 = w.observation();
    assert_eq!(&obs2.scans()[..3 * 720], &obs.scans()[720..]);
}

#[test]
fn timeout_is_a_truncation_and_goal_is_terminal() {
    let map = hospital();
    let mut spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    spec.max_steps = Some(3);
    let mut w = World::new(map.clone(), WorldConfig::default()).unwrap();
    w.reset(&spec).unwrap();
    let mut last = None;
    for _ in 0..3 {
        last = Some(w.step(Twist::ZERO).unwrap());
    }
    let r = last.unwrap();
    assert_eq!(r.outcome, Outcome::Timeout);
    assert!(r.truncated && !r.done);
    assert!(matches!(
        w.step(Twist::ZERO),
        Err(SimError::Ended(Outcome::Timeout))
    ));

    // Start one metre from the goal: the first step forward reaches it.
    let mut spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    spec.start = Pose2::new(14.1, 21.9, 0.0);
    spec.crowd = Crowd::Scripted(vec![]);
    w.reset(&spec).unwrap();
    let r = w.step(Twist::new(1.0, 0.0)).unwrap();
    assert_eq!(r.outcome, Outcome::ReachedGoal);
    assert!(r.done && !r.truncated);
}

#[test]
fn trapped_robot_is_aborted_not_timed_out() {
    let map = hospital();
    let mut cfg = WorldConfig::default();
    cfg.episode.trapped_window = 10;
    let mut spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    spec.crowd = Crowd::Scripted(vec![]);
    let mut w = World::new(map.clone(), cfg).unwrap();
    w.reset(&spec).unwrap();
    let mut outcome = Outcome::Running;
    while outcome == Outcome::Running && w.steps < 100 {
        outcome = w.step(Twist::ZERO).unwrap().outcome;
    }
    assert_eq!(outcome, Outcome::AbortedTrapped);
    assert_eq!(w.steps, 10);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let map = hospital();
    let mut w = World::new(map.clone(), WorldConfig::default()).unwrap();
    let mut spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    // Inside the linen cart.
    spec.start = Pose2::new(26.0, 22.45, 0.0);
    let e = w.reset(&spec).unwrap_err();
    assert!(matches!(e, SimError::StartInObstacle { .. }), "{e}");
    assert!(e.to_string().contains("26.00"), "{e}");
    let mut spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    spec.goal = v2(10.0, 11.15); // the trash can
    assert!(matches!(
        w.reset(&spec),
        Err(SimError::GoalInObstacle { .. })
    ));
    spec.goal = v2(-5.0, 3.0); // off the map
    assert!(matches!(
        w.reset(&spec),
        Err(SimError::GoalInObstacle { .. })
    ));
    let mut spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    spec.start.theta = f64::NAN;
    assert!(matches!(
        w.reset(&spec),
        Err(SimError::StartInObstacle { .. })
    ));

    let spec = EpisodeSpec::scenario(&map, "corridor_person", 1).unwrap();
    w.reset(&spec).unwrap();
    let e = w.step(Twist::new(f64::NAN, 0.0)).unwrap_err();
    assert!(matches!(e, SimError::NonFiniteCommand { .. }), "{e}");
    assert!(w.step(Twist::new(0.1, f64::INFINITY)).is_err());
    // The world is unharmed: a valid command still works.
    assert!(w.step(Twist::new(0.3, 0.0)).is_ok());

    assert!(
        EpisodeSpec::scenario(&map, "no_such_scenario", 1)
            .unwrap_err()
            .to_string()
            .contains("corridor_person")
    );
    let mut cfg = WorldConfig::default();
    cfg.episode.physics_dt = 0.0;
    assert!(matches!(World::new(map, cfg), Err(SimError::Config(_))));
}

#[test]
fn pedestrians_keep_apart_and_out_of_walls() {
    let map = hospital();
    let cfg = WorldConfig::default();
    let spec = EpisodeSpec::random(&map, 3, 14, cfg.robot.radius).unwrap();
    let mut w = World::new(map.clone(), cfg).unwrap();
    w.reset(&spec).unwrap();
    assert_eq!(w.peds.len(), 14);
    assert!(w.peds.iter().any(|p| p.kind == PedKind::Wheelchair));
    let start: Vec<_> = w.peds.iter().map(|p| p.pos).collect();
    let mut min_gap = f64::INFINITY;
    for _ in 0..200 {
        if w.step(Twist::ZERO).unwrap().outcome != Outcome::Running {
            break;
        }
        for (i, a) in w.peds.iter().enumerate() {
            assert!(
                map.fine.distance_at(a.pos) > a.radius - 0.08,
                "pedestrian {i} in a wall at {:?}",
                a.pos
            );
            for b in &w.peds[i + 1..] {
                min_gap = min_gap.min((a.pos - b.pos).length() - a.radius - b.radius);
            }
        }
    }
    assert!(min_gap > -0.05, "bodies overlap by {min_gap}");
    // They walk: the crowd has moved well away from where it started.
    let moved: f64 = w
        .peds
        .iter()
        .zip(&start)
        .map(|(p, s)| (p.pos - *s).length())
        .sum::<f64>()
        / 14.0;
    assert!(moved > 3.0, "mean displacement {moved}");
}

#[test]
fn pedestrian_passes_a_doorway_and_gives_way_to_another() {
    let map = hospital();
    let mut spec = EpisodeSpec::scenario(&map, "doorway_crossing", 1).unwrap();
    // Robot parked out of the way; two people cross the 1.2 m doorway at x = 30.5
    // in opposite directions, one of them in a wheelchair.
    spec.start = Pose2::new(5.0, 12.0, 0.0);
    spec.goal = v2(7.0, 12.0);
    spec.max_steps = Some(200);
    spec.crowd = Crowd::Scripted(vec![
        ScriptedPed {
            start: v2(30.5, 17.0),
            goal: v2(33.0, 12.0),
            kind: PedKind::Walker,
            speed: Some(1.0),
            delay: 0.0,
        },
        ScriptedPed {
            start: v2(28.0, 11.8),
            goal: v2(30.5, 17.5),
            kind: PedKind::Wheelchair,
            speed: Some(0.6),
            delay: 0.0,
        },
    ]);
    let mut cfg = WorldConfig::default();
    cfg.episode.trapped_window = 1000;
    let mut w = World::new(map.clone(), cfg).unwrap();
    w.reset(&spec).unwrap();
    let mut min_gap = f64::INFINITY;
    for _ in 0..120 {
        w.step(Twist::ZERO).unwrap();
        let (a, b) = (&w.peds[0], &w.peds[1]);
        min_gap = min_gap.min((a.pos - b.pos).length() - a.radius - b.radius);
    }
    assert!(
        (w.peds[0].pos - v2(33.0, 12.0)).length() < 1.0,
        "walker at {:?}",
        w.peds[0].pos
    );
    assert!(
        (w.peds[1].pos - v2(30.5, 17.5)).length() < 1.0,
        "wheelchair at {:?}",
        w.peds[1].pos
    );
    assert!(min_gap > -0.05, "{min_gap}");
}

#[test]
fn pedestrians_react_to_the_robot() {
    // A person walking down the corridor towards a stationary robot steps around it.
    let map = hospital();
    let mut spec = EpisodeSpec::scenario(&map, "hallway_trash_can_person", 1).unwrap();
    spec.start = Pose2::new(8.0, 12.0, 0.0);
    spec.crowd = Crowd::Scripted(vec![ScriptedPed {
        start: v2(14.0, 12.0),
        goal: v2(3.0, 12.0),
        kind: PedKind::Walker,
        speed: Some(1.0),
        delay: 0.0,
    }]);
    let mut cfg = WorldConfig::default();
    cfg.episode.trapped_window = 1000;
    let mut w = World::new(map.clone(), cfg).unwrap();
    w.reset(&spec).unwrap();
    let mut closest = f64::INFINITY;
    for _ in 0..40 {
        w.step(Twist::ZERO).unwrap();
        closest = closest.min((w.peds[0].pos - v2(8.0, 12.0)).length());
    }
    assert!(
        w.peds[0].pos.x < 6.0,
        "the person got past the robot: {:?}",
        w.peds[0].pos
    );
    assert!(closest > 0.22 + 0.25 - 0.02, "{closest}");
    assert_eq!(w.collisions, 0);
}

#[test]
fn paired_evaluation_runs_every_method_on_the_same_episodes() {
    let map = hospital();
    let cfg = eval::EvalConfig {
        episodes: 2,
        seed: 11,
        source: eval::EpisodeSource::Scenario("corridor_person".into()),
        reference: PlannerKind::Dwa,
        world: WorldConfig::default(),
        keep_signals: true,
        shield: None,
    };
    let make =
        || -> Box<dyn eval::Controller> { Box::new(PlannerController::new(PlannerKind::Dwa)) };
    let run = eval::evaluate(&map, &cfg, &make, &|| {}).unwrap();
    assert_eq!(run.episodes.len(), 2);
    assert_eq!(run.episodes[0].seed, 11);
    assert_eq!(run.episodes[1].seed, 12);
    // The expert is the driver: similarity to itself is exactly zero.
    assert!(run.episodes.iter().all(|e| e.rmse == 0.0));
    let steps: usize = run.episodes.iter().map(|e| e.steps).sum();
    assert_eq!(run.signals.len(), steps);
    assert!(
        run.signals
            .windows(2)
            .all(|s| s[0].episode < s[1].episode || s[1].step == s[0].step + 1)
    );
}
