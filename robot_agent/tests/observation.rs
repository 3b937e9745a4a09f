//! The observation contract where its two sides meet: a model trained on the
//! simulator's observations is served to robots whose agent assembles them
//! from sensor messages. The same sensor stream (the messages a simulated body
//! publishes, episode after episode) goes through the simulator's path and
//! the agent's path, and the two observations must agree bit for bit at every
//! step, across an episode boundary (a pose jump restarts the agent's window).

use planners::PlannerKind;
use protocol::Message;
use robot_agent::{Agent, AgentConfig};
use sim_worker::world::{Outcome, World, WorldConfig};
use sim_worker::{EpisodeSpec, Map};
use std::sync::Arc;
use std::time::Duration;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn the_agent_assembles_the_simulators_observation_bit_for_bit() {
    let map = Arc::new(Map::hospital());
    let cfg = WorldConfig::default();
    let mut world = World::new(map.clone(), cfg.clone()).unwrap();
    let mut agent = Agent::new(AgentConfig {
        layout: cfg.observation_layout(),
        ..AgentConfig::new("r1", "m")
    });
    let mut planner = PlannerKind::Dwa.build_with(&cfg.planners);
    let (mut seq, mut compared, mut episodes) = (0u64, 0usize, 0usize);
    for seed in [3, 4, 5] {
        let spec = EpisodeSpec::random(&map, seed, cfg.crowd.count, cfg.robot.radius).unwrap();
        world.reset(&spec).unwrap();
        planner.reset();
        episodes += 1;
        for _ in 0..80 {
            seq += 1;
            let now = Duration::from_millis(500 * seq);
            for m in world.sensor_messages(seq, 0) {
                match m {
                    Message::Scan(s) => agent.on_scan(s, now).unwrap(),
                    Message::Odometry(o) => agent.on_odometry(o, now),
                    Message::Waypoint(w) => agent.on_waypoint(w.position, now),
                    other => panic!("a body publishes no {:?}", other.kind()),
                }
            }
            let simulator = world.observation();
            let robot = agent.observation().expect("every sensor has spoken");
            assert_eq!(
                bits(&robot),
                bits(simulator.as_slice()),
                "episode {episodes}, step {seq}: the agent's observation differs"
            );
            compared += 1;
            let cmd = planner.plan(&world.planner_input()).cmd;
            if world.step(cmd).unwrap().outcome != Outcome::Running {
                break;
            }
        }
    }
    assert!(compared > 150, "only {compared} steps compared");
}

/// Another scanner where its two sides meet: the simulated robot's driver
/// publishes its 270° fan as a LaserScan, and the agent's resampling of that
/// message is the scan the simulator's own safety layer and costmap used,
/// NaN (nothing seen) behind, step after step.
#[test]
fn the_agent_resamples_another_scanner_as_the_simulator_does() {
    let map = Arc::new(Map::hospital());
    let mut cfg = WorldConfig::default();
    cfg.lidar.scanner = Some(planners::kinematics::ScannerConfig {
        fov_deg: 270.0,
        beams: 1440,
    });
    cfg.lidar.noise_std = 0.02;
    let mut world = World::new(map.clone(), cfg.clone()).unwrap();
    let spec = EpisodeSpec::scenario(&map, "corridor_person", 3).unwrap();
    world.reset(&spec).unwrap();
    let range_max = cfg.lidar.max_range as f32;
    let mut planner = PlannerKind::Dwa.build_with(&cfg.planners);
    for step in 0..20 {
        let laser = sim_worker::remote::ros_laser_scan(&world, range_max, Default::default());
        assert_eq!(laser.ranges.len(), 1440, "the device's own beams");
        assert!((laser.angle_min.to_degrees() + 135.0).abs() < 1e-3);
        let agent = robot_agent::ros2::scan::resample(&laser, 720, range_max).unwrap();
        let sim = world.sensed_scan();
        assert!(
            agent
                .iter()
                .zip(sim)
                .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())),
            "step {step}"
        );
        assert!(
            agent[0].is_nan() && !agent[360].is_nan(),
            "blind behind, seeing ahead"
        );
        let cmd = world.expert(planner.as_mut()).cmd;
        if world.step(cmd).unwrap().outcome != Outcome::Running {
            break;
        }
    }
}
