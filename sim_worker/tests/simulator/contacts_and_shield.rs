//! Contacts told apart by kind and fault, and the safety layer held to the
//! simulator's own contact detection: a command it certifies, replayed in a
//! static world (held for the control period, then braked), never touches
//! anything.

use certificate::{ActStatus, Certifier, Shield, ShieldConfig, Situation};
use planners::geometry::{StaticScene, StaticShape, V2, v2};
use planners::{LocalPlanner, PlanOutput, PlannerInput};
use proptest::prelude::*;
use sim_worker::map::{Map, PedKind};
use sim_worker::robot::{Disc, LidarConfig, Robot, RobotConfig, cast_scan};
use sim_worker::scenario::{Crowd, EpisodeSpec, ScriptedPed};
use sim_worker::world::{ContactKind, Driver, World, WorldConfig};
use sim_worker::{Pose2, Twist};
use std::sync::Arc;

use crate::common;

/// A 10 m x 6 m room.
fn room() -> Arc<Map> {
    common::walled_room("room", 10.0, 6.0, "")
}

fn episode(start: Pose2, crowd: Vec<ScriptedPed>) -> EpisodeSpec {
    EpisodeSpec {
        name: "contacts".into(),
        seed: 3,
        start,
        // Behind the robots of these tests, out of their way.
        goal: v2(0.8, 3.0),
        crowd: Crowd::Scripted(crowd),
        max_steps: None,
    }
}

/// A person standing (speed ~0) where the robot's footprint overlaps them.
fn standing(kind: PedKind, at: V2) -> ScriptedPed {
    ScriptedPed {
        start: at,
        goal: at + v2(0.0, 0.01),
        kind,
        speed: Some(0.01),
        delay: 100.0,
    }
}

#[test]
fn contacts_are_told_apart_by_kind_and_fault() {
    let cfg = WorldConfig::default();
    // Creeping into a wall: the static scene, the robot's fault.
    let mut w = World::new(room(), cfg.clone()).unwrap();
    w.reset(&episode(Pose2::new(9.0, 3.0, 0.0), vec![]))
        .unwrap();
    let mut all = Vec::new();
    for _ in 0..20 {
        all.extend(w.step(Twist::new(0.2, 0.0)).unwrap().contacts);
    }
    assert_eq!(
        all.len(),
        1,
        "one contact while pressed against it: {all:?}"
    );
    let c = all[0];
    assert_eq!(c.kind, ContactKind::Static);
    assert!(c.at_fault && c.robot_towards > 0.1, "{c:?}");
    assert!((c.robot_speed - 0.2).abs() < 1e-9, "{c:?}");
    assert!(
        (c.x - 10.0).abs() < 0.1,
        "on the face of the wall at x = 10: {c:?}"
    );

    // A person overlapping a robot standing still: not the robot's fault.
    let mut w = World::new(room(), cfg.clone()).unwrap();
    w.reset(&episode(
        Pose2::new(3.0, 3.0, 0.0),
        vec![standing(PedKind::Walker, v2(3.3, 3.0))],
    ))
    .unwrap();
    let r = w.step(Twist::ZERO).unwrap();
    assert_eq!(r.contacts.len(), 1, "{r:?}");
    assert_eq!(r.contacts[0].kind, ContactKind::Walker);
    assert!(!r.contacts[0].at_fault, "{:?}", r.contacts[0]);

    // Driving into a wheelchair ahead: the robot's fault, a person.
    let mut w = World::new(room(), cfg.clone()).unwrap();
    w.reset(&episode(
        Pose2::new(3.0, 3.0, 0.0),
        vec![standing(PedKind::Wheelchair, v2(3.75, 3.0))],
    ))
    .unwrap();
    let mut all = Vec::new();
    for _ in 0..4 {
        all.extend(w.step(Twist::new(0.5, 0.0)).unwrap().contacts);
    }
    let c = all
        .iter()
        .find(|c| c.kind == ContactKind::Wheelchair)
        .unwrap_or_else(|| panic!("{all:?}"));
    assert!(c.kind.is_person() && c.at_fault, "{c:?}");

    // Backing away from a person behind: not at fault, even while moving.
    let mut w = World::new(room(), cfg).unwrap();
    w.reset(&episode(
        Pose2::new(3.0, 3.0, 0.0),
        vec![standing(PedKind::Walker, v2(2.7, 3.0))],
    ))
    .unwrap();
    let r = w.step(Twist::new(0.5, 0.0)).unwrap();
    assert_eq!(r.contacts.len(), 1, "{r:?}");
    assert!(!r.contacts[0].at_fault, "{:?}", r.contacts[0]);
}

#[test]
fn the_safety_layer_stops_a_policy_short_of_a_wall() {
    let cfg = WorldConfig::default();
    let start = Pose2::new(7.0, 3.0, 0.0);
    // Full speed at the wall 3 m ahead, every step.
    let drive = |shield: Option<ShieldConfig>| {
        let mut w = World::new(room(), cfg.clone()).unwrap();
        w.set_shield(shield).unwrap();
        w.reset(&episode(start, vec![])).unwrap();
        let (mut contacts, mut changed) = (0, 0);
        for _ in 0..20 {
            let r = w.step(Twist::new(1.0, 0.0)).unwrap();
            contacts += r.contacts.len();
            changed += r.shield.changed();
            if r.outcome != sim_worker::Outcome::Running {
                break;
            }
        }
        (contacts, changed, w.robot.pose.x)
    };
    let (contacts, changed, _) = drive(None);
    assert_eq!((contacts, changed), (1, 0));
    let (contacts, changed, x) = drive(Some(ShieldConfig::default()));
    assert_eq!(contacts, 0);
    assert!(changed > 0);
    // Stopped within the margin's reach of the wall, not metres short.
    assert!(x > 9.4 && x < 10.0 - 0.22, "stopped at {x}");
}

/// A local planner that asks for full speed ahead at every tick.
struct FullAhead;

impl LocalPlanner for FullAhead {
    fn name(&self) -> &'static str {
        "full_ahead"
    }
    fn plan(&mut self, _: &PlannerInput) -> PlanOutput {
        PlanOutput {
            cmd: Twist::new(1.0, 0.0),
            ok: true,
        }
    }
    fn reset(&mut self) {}
}

#[test]
fn the_safety_layer_stops_a_late_base_short_of_a_wall() {
    // A base one control period late (the transfer suite's latency): the
    // layer checks each command after the one still queued, so full speed
    // at the wall ends short of it, as with a prompt base.
    let mut cfg = WorldConfig::default();
    cfg.base.command_delay_periods = 1;
    for policy in [true, false] {
        let mut w = World::new(room(), cfg.clone()).unwrap();
        w.set_shield(Some(ShieldConfig::default())).unwrap();
        w.reset(&episode(Pose2::new(6.5, 3.0, 0.0), vec![]))
            .unwrap();
        let (mut contacts, mut changed) = (0, 0);
        for _ in 0..30 {
            let r = if policy {
                w.step(Twist::new(1.0, 0.0)).unwrap()
            } else {
                // A planner's ticks: the queue holds a period of them.
                w.step_with(Driver::Planner(&mut FullAhead)).unwrap()
            };
            contacts += r.contacts.len();
            changed += r.shield.changed();
            if r.outcome != sim_worker::Outcome::Running {
                break;
            }
        }
        let x = w.robot.pose.x;
        assert_eq!(contacts, 0, "policy {policy}: stopped at {x}");
        assert!(changed > 0);
        assert!(
            x > 9.0 && x < 10.0 - 0.22,
            "policy {policy}: stopped at {x}"
        );
    }
}

/// A box: centre, half extents, angle.
type BoxSpec = ((f64, f64), (f64, f64), f64);

/// A scene of boxes around a robot at the origin facing +x.
fn scene(boxes: &[BoxSpec]) -> StaticScene {
    let shapes: Vec<StaticShape> = boxes
        .iter()
        .map(|&((x, y), (hx, hy), a)| StaticShape::rect(v2(x, y), v2(hx, hy), a))
        .collect();
    StaticScene::new(shapes, v2(-5.0, -5.0), v2(5.0, 5.0))
}

/// Whether the footprint touches anything, by the simulator's own test.
fn touches(scene: &StaticScene, people: &[Disc], p: V2, r: f64) -> bool {
    scene.disc_collides(p, r)
        || people
            .iter()
            .any(|d| (d.center - p).length() < d.radius + r)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    /// Random static scenes, velocities, policy actions and (for a late
    /// base) pending commands: whatever the certifier returns (but the
    /// brake, which is offered when nothing is safe), held for the control
    /// period after the pending commands and then braked as the simulated
    /// base does (everything, or v on the turn held: the layer certifies
    /// that one of the two keeps clear), never brings the footprint into
    /// contact.
    #[test]
    fn a_certified_command_never_touches_a_static_world(
        boxes in prop::collection::vec(
            ((-2.5f64..2.5, -2.5f64..2.5), (0.05f64..0.8, 0.05f64..0.8), -1.6f64..1.6), 0..5),
        discs in prop::collection::vec(((-2.0f64..2.0, -2.0f64..2.0), 0.15f64..0.4), 0..4),
        v0 in (-0.2f64..1.0, -1.5f64..1.5),
        raw in (-0.5f64..2.0, -2.0f64..2.0),
        expert in (-0.2f64..1.0, -1.5f64..1.5),
        eps in prop_oneof![Just(None), Just(Some(1.0)), Just(Some(0.3))],
        pending in prop_oneof![
            2 => Just(Vec::new()),
            1 => prop::collection::vec((-0.2f64..1.0, -1.5f64..1.5), 1..3),
        ],
    ) {
        let robot = RobotConfig::default();
        let lidar = LidarConfig::default();
        let r = robot.radius;
        let scene = scene(&boxes);
        let people: Vec<Disc> = discs
            .iter()
            .map(|&((x, y), radius)| Disc { center: v2(x, y), radius })
            .collect();
        // Only starts clear of everything (by more than the margin).
        prop_assume!(!touches(&scene, &people, V2::ZERO, r + ShieldConfig::default().margin + 0.01));
        let pose = Pose2::new(0.0, 0.0, 0.0);
        let mut ranges = vec![0f32; lidar.beams];
        cast_scan(&lidar, &scene, &people, &pose, &mut ranges);
        let shield = Shield::new(
            robot.body(),
            ShieldConfig::default(),
            0.5,
            lidar.beams,
            lidar.max_range,
        )
        .unwrap();
        let certifier = Certifier::new(robot.limits(), eps, Some(shield)).unwrap();
        let v0 = [v0.0, v0.1];
        // A late base executes the pending commands first, a period each.
        let pending: Vec<[f64; 2]> = pending.iter().map(|&(v, w)| [v, w]).collect();
        let situation = Situation { pending: &pending, ..Situation::new(&ranges, v0) };
        let c = certifier
            .certify([raw.0, raw.1], [expert.0, expert.1], Some(&situation))
            .unwrap();
        prop_assume!(c.status != ActStatus::Brake);
        // The pending commands, then the certified one, each held for the
        // period; then one of the two brakings the layer certifies with:
        // everything braked, or v braked on the turn held.
        let commands: Vec<Twist> = pending
            .iter()
            .chain(std::iter::once(&c.action))
            .map(|a| Twist::new(a[0], a[1]))
            .collect();
        let until = 10 * commands.len();
        let replay = |turn_held: bool| -> Option<(Pose2, usize)> {
            let mut body = Robot { pose, vel: Twist::new(v0[0], v0[1]) };
            for k in 0..200 + until {
                let command = if k < until {
                    commands[k / 10]
                } else if turn_held {
                    Twist::new(0.0, body.vel.w)
                } else {
                    Twist::ZERO
                };
                body.integrate(&robot, command, 0.05);
                if touches(&scene, &people, body.pose.pos(), r) {
                    return Some((body.pose, k + 1));
                }
                if k >= until && body.vel.v == 0.0 {
                    break;
                }
            }
            None
        };
        let (both, held) = (replay(false), replay(true));
        prop_assert!(
            both.is_none() || held.is_none(),
            "{:?} from {:?} after {:?}: contact braking both at {:?}, on the turn at {:?}",
            c, v0, pending, both, held
        );
    }
}
