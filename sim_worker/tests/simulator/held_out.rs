//! The held-out building (`maps/clinic.toml`): never trained in, narrower
//! than the hospital and laid out otherwise. It loads, has the widths it
//! claims, a path between its named places, passes the robot's footprint
//! check, samples random episodes, exports to ROS map_server and back, and
//! DWA drives its three study scenarios.

use planners::PlannerKind;
use planners::geometry::v2;
use planners::grid::PlanQuery;
use sim_worker::map::Map;
use sim_worker::scenario::EpisodeSpec;
use sim_worker::world::{Outcome, World, WorldConfig};
use std::path::Path;
use std::sync::Arc;

use crate::common;

fn clinic() -> Arc<Map> {
    Arc::new(Map::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/clinic.toml")).unwrap())
}

const SCENARIOS: [&str; 3] = [
    "hallway_trash_can_person",
    "corridor_person",
    "doorway_crossing",
];

#[test]
fn the_clinic_is_narrower_than_the_hospital() {
    let map = clinic();
    assert_eq!(map.name, "clinic");
    assert!(map.door_widths.len() >= 18, "{:?}", map.door_widths);
    assert!(
        map.door_widths.iter().all(|w| (0.8..=0.9).contains(w)),
        "{:?}",
        map.door_widths
    );
    let hospital = Map::hospital();
    let narrowest = |m: &Map| m.door_widths.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(narrowest(&map) < narrowest(&hospital));
    // Free width across each corridor, between wall faces.
    let across = |p: (f64, f64), dir: (f64, f64)| {
        let (p, d) = (v2(p.0, p.1), v2(dir.0, dir.1));
        map.scene.cast_ray(p, d, 10.0) + map.scene.cast_ray(p, -d, 10.0)
    };
    let east_west = across((3.5, 8.85), (0.0, 1.0));
    let north_south = across((14.8, 11.5), (1.0, 0.0));
    for (name, w) in [("east-west", east_west), ("north-south", north_south)] {
        assert!((1.4..=1.8).contains(&w), "{name} corridor: {w}");
    }
    // Clutter narrows both to about a metre.
    assert!(across((5.5, 8.85), (0.0, 1.0)) < 1.2);
    assert!(across((14.8, 15.6), (1.0, 0.0)) < 1.2);
    for s in SCENARIOS {
        assert!(map.scenario(s).is_some(), "scenario {s}");
    }
}

#[test]
fn the_clinic_passes_the_footprint_check_and_joins_its_places() {
    let map = clinic();
    let cfg = WorldConfig::default();
    let r = cfg.robot.radius;
    World::new(map.clone(), cfg.clone()).expect("the robot's footprint passes its doors");
    assert!(map.door_widths.iter().all(|w| *w > 2.0 * r + 0.3));
    let q = PlanQuery::clearance(r);
    // Every scenario's start and goal clear of the footprint and joined.
    for name in SCENARIOS {
        let s = map.scenario(name).unwrap();
        let (start, goal) = (v2(s.start[0], s.start[1]), v2(s.goal[0], s.goal[1]));
        for p in [start, goal] {
            assert!(map.fine.distance_at(p) >= r, "{name}: {p:?}");
        }
        assert!(map.plan_path(start, goal, &q).is_some(), "{name}: no path");
    }
    // Every pedestrian goal is reachable from the first by the robot.
    let first = map.pedestrian_goals[0];
    for g in &map.pedestrian_goals[1..] {
        assert!(map.plan_path(first, *g, &q).is_some(), "no path to {g:?}");
    }
    // Random episodes (start and goal in different rooms, 25-35 m apart).
    for seed in 1..=5 {
        EpisodeSpec::random(&map, seed, 4, r).expect("a random episode");
    }
}

/// Exported for map_server and loaded back: nothing solid reads as free,
/// and space a pixel away from every surface stays free.
#[test]
fn maps_export_to_ros_and_load_back() {
    for map in [clinic(), Arc::new(Map::hospital())] {
        let dir =
            std::env::temp_dir().join(format!("tether-ros-{}-{}", map.name, std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let res = 0.05;
        let files = map.to_ros(&format!("{}.pgm", map.name), res).unwrap();
        std::fs::write(dir.join(format!("{}.pgm", map.name)), &files.pgm).unwrap();
        let yaml = dir.join(format!("{}.yaml", map.name));
        std::fs::write(&yaml, &files.yaml).unwrap();
        let back = Map::load_ros(&yaml).unwrap();
        assert!((back.min - map.min).length() < 1e-9);
        assert!(back.max.x >= map.max.x - 1e-9 && back.max.y >= map.max.y - 1e-9);
        let (mut solid, mut open) = (0, 0);
        let mut x = map.min.x + 0.013;
        while x < map.max.x {
            let mut y = map.min.y + 0.017;
            while y < map.max.y {
                let p = v2(x, y);
                let d = map.scene.nearest(p, 1.0).map_or(1.0, |(d, _)| d);
                let blocked = back.scene.nearest(p, 0.2).is_some_and(|(d, _)| d <= 0.0);
                if d <= 0.0 {
                    assert!(blocked, "{}: solid {p:?} reads free", map.name);
                    solid += 1;
                } else if d > 1.5 * res {
                    assert!(
                        !blocked,
                        "{}: free {p:?} ({d:.3} m clear) reads solid",
                        map.name
                    );
                    open += 1;
                }
                y += 0.11;
            }
            x += 0.11;
        }
        assert!(solid > 1000 && open > 10_000, "{solid} {open}");
        let bad = map.to_ros("x.pgm", 0.0).unwrap_err().to_string();
        assert!(bad.contains("resolution 0"), "{bad}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn dwa_drives_the_study_scenarios_in_the_clinic() {
    let map = clinic();
    for name in SCENARIOS {
        let mut w = World::new(map.clone(), WorldConfig::default()).unwrap();
        let spec = EpisodeSpec::scenario(&map, name, 1).unwrap();
        let (m, _) = common::planner_episode(&mut w, &spec, PlannerKind::Dwa);
        println!(
            "{name}: {:?} in {} steps, {} collisions",
            m.outcome, m.steps, m.collisions
        );
        assert_eq!(m.outcome, Outcome::ReachedGoal, "{name}: {m:?}");
    }
}
