//! Map formats: the shipped hospital, ROS map_server maps, and bad input.

use planners::geometry::v2;
use sim_worker::Map;
use sim_worker::map::{MapError, MapSpec, parse_pgm};
use std::path::Path;

fn data(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

#[test]
fn hospital_has_the_papers_geometry() {
    let map = Map::hospital();
    assert_eq!(map.name, "hospital");
    assert_eq!(map.scenarios.len(), 3);
    for s in [
        "hallway_trash_can_person",
        "corridor_person",
        "doorway_crossing",
    ] {
        assert!(map.scenario(s).is_some(), "scenario {s}");
    }
    let spec: MapSpec = toml::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/hospital.toml"),
        )
        .unwrap(),
    )
    .unwrap();
    // Doorways 0.9-1.2 m (the two lobby openings are 2.8 m passages, not doors).
    let doors: Vec<f64> = spec
        .wall
        .iter()
        .flat_map(|w| w.doors.iter().map(|d| d[1]))
        .filter(|w| *w < 2.0)
        .collect();
    assert!(doors.len() >= 20);
    assert!(doors.iter().all(|w| (0.9..=1.2).contains(w)), "{doors:?}");
    // Corridor widths between wall faces: A 2.4 - 0.15, B 1.8 - 0.15, C 3.0 - 0.15.
    let free_width = |a: (f64, f64), b: (f64, f64)| {
        let p = v2(a.0, a.1);
        let dir = (v2(b.0, b.1) - p).normalize();
        map.scene.cast_ray(p, dir, 10.0) + map.scene.cast_ray(p, -dir, 10.0)
    };
    let a = free_width((3.5, 12.0), (3.5, 13.0));
    let b = free_width((12.5, 21.9), (12.5, 22.5));
    let c = free_width((19.5, 19.5), (20.5, 19.5));
    for (name, w) in [("A", a), ("B", b), ("C", c)] {
        assert!((1.6..=3.0).contains(&w), "corridor {name}: {w}");
    }
    assert!(b < a && a < c);
    // The trash can narrows corridor A.
    assert!(free_width((10.0, 12.0), (10.0, 13.0)) < a - 0.3);
}

#[test]
fn ros_map_server_map_loads_with_origin_and_unknown_space() {
    let map = Map::load(&data("room.yaml")).expect("ROS map loads");
    assert_eq!(map.name, "room");
    assert!((map.min.x + 1.0).abs() < 1e-12 && (map.min.y + 2.0).abs() < 1e-12);
    assert!((map.max.x - 5.0).abs() < 1e-9 && (map.max.y - 2.0).abs() < 1e-9);
    // Pillar: image columns 27..33, rows 17..23 -> x in [1.7, 2.3], y (row 0 at the top) in [-0.3, 0.3].
    let pillar_centre = v2(2.0, 0.0);
    assert!(map.scene.shapes.iter().any(|s| s.contains(pillar_centre)));
    // A ray from the left wall's face towards the pillar hits its left face at x = 1.7.
    let d = map.scene.cast_ray(v2(0.0, 0.0), v2(1.0, 0.0), 5.0);
    assert!((d - 1.7).abs() < 1e-9, "{d}");
    // Unknown (grey, 205) pixels are obstacles; free space is free.
    assert!(map.scene.shapes.iter().any(|s| s.contains(v2(4.25, 1.55))));
    assert!(map.fine.distance_at(v2(0.0, 0.0)) > 0.5);
    assert!(!map.pedestrian_goals.is_empty());
}

#[test]
fn ascii_pgm_parses() {
    let pgm = parse_pgm(b"P2\n# comment\n3 2\n255\n0 128 255\n10 20 30\n").unwrap();
    assert_eq!((pgm.width, pgm.height, pgm.max_value), (3, 2, 255));
    assert_eq!(pgm.pixels, vec![0, 128, 255, 10, 20, 30]);
}

#[test]
fn malformed_inputs_get_clear_errors() {
    let dir = std::env::temp_dir().join(format!("tether-maps-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();

    let bad_toml = dir.join("bad.toml");
    std::fs::write(&bad_toml, "name = \"x\"\nbounds = [0, 0, 10]\n").unwrap();
    let e = Map::load(&bad_toml).unwrap_err();
    assert!(matches!(e, MapError::Toml { .. }), "{e}");
    assert!(e.to_string().contains("bad.toml"), "{e}");

    let unknown_field = dir.join("typo.toml");
    std::fs::write(&unknown_field, "name = \"x\"\nbounds = [0.0, 0.0, 10.0, 5.0]\n[[wall]]\nfrom = [0.0, 0.0]\nto = [1.0, 0.0]\ndoor = [[0.5, 0.2]]\n").unwrap();
    let e = Map::load(&unknown_field).unwrap_err();
    assert!(e.to_string().contains("door"), "{e}");

    let door_off_wall = dir.join("door.toml");
    std::fs::write(&door_off_wall, "name = \"x\"\nbounds = [0.0, 0.0, 10.0, 5.0]\n[[wall]]\nfrom = [0.0, 0.0]\nto = [2.0, 0.0]\ndoors = [[1.8, 1.0]]\n").unwrap();
    let e = Map::load(&door_off_wall).unwrap_err();
    assert!(
        matches!(e, MapError::Invalid { .. }) && e.to_string().contains("door"),
        "{e}"
    );

    let bad_scenario = dir.join("scenario.toml");
    std::fs::write(
        &bad_scenario,
        "name = \"x\"\nbounds = [0.0, 0.0, 10.0, 5.0]\n[[box]]\ncenter = [5.0, 2.5]\nsize = [2.0, 2.0]\n[[scenario]]\nname = \"s\"\nstart = [5.0, 2.5, 0.0]\ngoal = [9.0, 2.5]\n",
    )
    .unwrap();
    let e = Map::load(&bad_scenario).unwrap_err();
    assert!(
        e.to_string().contains("start") && e.to_string().contains("obstacle"),
        "{e}"
    );

    let truncated = dir.join("t.pgm");
    std::fs::write(&truncated, b"P5\n10 10\n255\n\x00\x00").unwrap();
    std::fs::write(
        dir.join("t.yaml"),
        "image: t.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n",
    )
    .unwrap();
    let e = Map::load(&dir.join("t.yaml")).unwrap_err();
    assert!(
        matches!(e, MapError::Pgm { .. }) && e.to_string().contains("truncated"),
        "{e}"
    );

    std::fs::write(
        dir.join("neg.yaml"),
        "image: t.pgm\nresolution: -1\norigin: [0, 0, 0]\n",
    )
    .unwrap();
    let e = Map::load(&dir.join("neg.yaml")).unwrap_err();
    assert!(e.to_string().contains("resolution"), "{e}");

    let e = Map::load(&dir.join("missing.yaml")).unwrap_err();
    assert!(matches!(e, MapError::Io { .. }), "{e}");
    assert!(
        parse_pgm(b"P6\n1 1\n255\n\x00\x00\x00")
            .unwrap_err()
            .to_string()
            .contains("P5")
    );
    std::fs::remove_dir_all(&dir).ok();
}
