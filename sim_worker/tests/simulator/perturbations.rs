//! The world's perturbations, each on a hand-made case: it does what it
//! says, in the proportion it says, and nothing when off.
//! - The scanner's imperfections (`[lidar]` noise_std, dropout_prob,
//!   spurious_prob / spurious_max_range) on a hand-made scan.
//! - Another scanner (`[lidar.scanner]`): its fan, resampled onto the
//!   observation's directions, blind outside its field of view.
//! - The base's latency (`[base] command_delay_periods`): exactly one
//!   control period late.
//! - Odometry drift (`[base.odometry]`): the believed pose moves by the
//!   scaled velocity, its heading walks by the stated deviation.

use crate::common;

use planners::geometry::v2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_worker::robot::{LidarConfig, Pose2, Twist, perturb_scan};
use sim_worker::scenario::{Crowd, EpisodeSpec};
use sim_worker::world::{World, WorldConfig};

const N: usize = 200_000;

fn scan_at(range: f32) -> Vec<f32> {
    vec![range; N]
}

/// The fraction must be p within five binomial standard deviations.
fn assert_fraction(what: &str, hits: usize, p: f64) {
    let f = hits as f64 / N as f64;
    let sd = (p * (1.0 - p) / N as f64).sqrt();
    assert!((f - p).abs() < 5.0 * sd, "{what}: {f} against {p}");
}

#[test]
fn off_changes_nothing_and_draws_nothing() {
    let cfg = LidarConfig::default();
    let mut scan: Vec<f32> = (0..720).map(|i| 0.2 + i as f32 * 0.004).collect();
    let before = scan.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    perturb_scan(&cfg, &mut scan, &mut rng);
    assert_eq!(scan, before);
    assert_eq!(
        rng.random::<u64>(),
        ChaCha8Rng::seed_from_u64(7).random::<u64>()
    );
}

#[test]
fn gaussian_noise_has_its_standard_deviation_and_stays_in_range() {
    let cfg = LidarConfig {
        noise_std: 0.05,
        ..LidarConfig::default()
    };
    let mut scan = scan_at(2.0);
    perturb_scan(&cfg, &mut scan, &mut ChaCha8Rng::seed_from_u64(1));
    let mean = scan.iter().map(|&r| r as f64).sum::<f64>() / N as f64;
    let sd = (scan.iter().map(|&r| (r as f64 - mean).powi(2)).sum::<f64>() / N as f64).sqrt();
    assert!(
        (mean - 2.0).abs() < 5.0 * 0.05 / (N as f64).sqrt(),
        "{mean}"
    );
    assert!((sd - 0.05).abs() < 0.05 * 0.02, "{sd}");
    // Beams that hit nothing stay at max range; returns near 0 are clamped.
    let mut none = scan_at(cfg.max_range as f32);
    perturb_scan(&cfg, &mut none, &mut ChaCha8Rng::seed_from_u64(2));
    assert!(none.iter().all(|&r| r == cfg.max_range as f32));
    let mut near = scan_at(0.01);
    perturb_scan(&cfg, &mut near, &mut ChaCha8Rng::seed_from_u64(3));
    assert!(near.iter().all(|&r| r >= 0.0));
}

#[test]
fn dropouts_read_as_nothing_hit_in_their_proportion() {
    let cfg = LidarConfig {
        dropout_prob: 0.1,
        ..LidarConfig::default()
    };
    let mut scan = scan_at(1.0);
    perturb_scan(&cfg, &mut scan, &mut ChaCha8Rng::seed_from_u64(4));
    let dropped = scan.iter().filter(|&&r| r == cfg.max_range as f32).count();
    assert_eq!(dropped + scan.iter().filter(|&&r| r == 1.0).count(), N);
    assert_fraction("dropouts", dropped, 0.1);
}

#[test]
fn spurious_returns_are_short_and_in_their_proportion() {
    let cfg = LidarConfig {
        spurious_prob: 0.05,
        spurious_max_range: 0.3,
        ..LidarConfig::default()
    };
    let mut scan = scan_at(2.0);
    perturb_scan(&cfg, &mut scan, &mut ChaCha8Rng::seed_from_u64(5));
    let spurious: Vec<f32> = scan.iter().copied().filter(|&r| r != 2.0).collect();
    assert!(spurious.iter().all(|&r| (0.0..0.3).contains(&r)));
    assert_fraction("spurious returns", spurious.len(), 0.05);
    // Uniform: about half below the middle.
    let low = spurious.iter().filter(|&&r| r < 0.15).count() as f64;
    assert!((low / spurious.len() as f64 - 0.5).abs() < 0.03);
}

#[test]
fn bad_settings_are_refused_by_name() {
    for (edit, key) in [
        (
            (|l: &mut LidarConfig| l.dropout_prob = 1.5) as fn(&mut LidarConfig),
            "dropout_prob",
        ),
        (
            |l: &mut LidarConfig| l.spurious_prob = -0.1,
            "spurious_prob",
        ),
        (|l: &mut LidarConfig| l.noise_std = f64::NAN, "noise_std"),
        (
            |l: &mut LidarConfig| {
                l.spurious_prob = 0.1;
                l.spurious_max_range = 9.0;
            },
            "spurious_max_range",
        ),
    ] {
        let mut cfg = WorldConfig::default();
        edit(&mut cfg.lidar);
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains(key), "{key}: {e}");
    }
    // The keys are the config file's.
    let l: LidarConfig =
        toml::from_str("dropout_prob = 0.02\nspurious_prob = 0.01\nspurious_max_range = 0.25")
            .unwrap();
    assert_eq!(
        (l.dropout_prob, l.spurious_prob, l.spurious_max_range),
        (0.02, 0.01, 0.25)
    );
    WorldConfig {
        lidar: l,
        ..WorldConfig::default()
    }
    .validate()
    .unwrap();
}

/// An empty 12 m x 8 m room, the robot at its middle facing +x.
fn room_world(cfg: WorldConfig, seed: u64) -> World {
    let map = common::walled_room("perturbed", 12.0, 8.0, "");
    let mut w = World::new(map, cfg).unwrap();
    w.reset(&spec(seed)).unwrap();
    w
}

fn spec(seed: u64) -> EpisodeSpec {
    EpisodeSpec {
        name: "room".into(),
        seed,
        start: Pose2::new(3.0, 4.0, 0.0),
        goal: v2(10.5, 4.0),
        crowd: Crowd::Scripted(vec![]),
        max_steps: Some(1000),
    }
}

#[test]
fn another_scanner_is_resampled_onto_the_models_directions() {
    let mut cfg = WorldConfig::default();
    cfg.lidar.max_range = 8.0;
    let own = room_world(cfg.clone(), 1).sensed_scan().to_vec();
    cfg.lidar.scanner = Some(planners::kinematics::ScannerConfig {
        fov_deg: 270.0,
        beams: 1440,
    });
    let w = room_world(cfg.clone(), 1);
    let other = w.sensed_scan().to_vec();
    assert_eq!(other.len(), 720, "the observation's beams");
    // Model beam k points at -pi + k * 0.5° from the heading: the 270° fan
    // covers beams 90..=630; behind it nothing was seen.
    for k in 0..720 {
        let a = protocol::observation::beam_angle(k, 720).to_degrees();
        if a.abs() <= 134.5 {
            // The nearest of the denser scanner's beams within a quarter
            // degree of this direction: between the model's neighbouring
            // beams' ranges on a wall.
            let near = &own[k - 1..=k + 1];
            let (lo, hi) = near
                .iter()
                .fold((f32::MAX, f32::MIN), |(l, h), &r| (l.min(r), h.max(r)));
            assert!(
                other[k] >= lo - 1e-4 && other[k] <= hi + 1e-4,
                "beam {k} ({a:.1}°): {} outside {lo}..{hi}",
                other[k]
            );
        } else if a.abs() > 135.5 {
            assert!(other[k].is_nan(), "beam {k} ({a:.1}°) is behind the fan");
            assert_eq!(w.scan()[k], 8.0, "the observation reads it as no return");
        }
    }
    // The observation reads the blind beams as nothing hit; the safety
    // layer, given the sensed scan, never as free (protocol's rule, tested
    // there).
    let obs = w.observation();
    assert!(obs.scans().iter().all(|r| r.is_finite()));
    let blind = other.iter().filter(|r| r.is_nan()).count();
    assert!((170..=182).contains(&blind), "{blind}");
    let history = WorldConfig::default().episode.history;
    assert!(obs.scans().iter().filter(|&&r| r == 8.0).count() >= history * blind);
    // The robot publishes the observation's scan (the wire carries no
    // NaN): the sensed one with no return for the blind beams.
    let [msg, ..] = w.sensor_messages(0, 0);
    let protocol::Message::Scan(published) = msg else {
        panic!("the scan first")
    };
    assert_eq!(published.ranges, w.scan());
    assert!(
        published
            .ranges
            .iter()
            .zip(&other)
            .all(|(a, b)| a == b || (b.is_nan() && *a == 8.0))
    );
}

#[test]
fn a_late_base_executes_each_command_exactly_one_period_later() {
    let commands: Vec<Twist> = (0..12)
        .map(|i| Twist::new(0.1 * (i % 5) as f64, 0.3 * ((i % 3) as f64 - 1.0)))
        .collect();
    let mut late_cfg = WorldConfig::default();
    late_cfg.base.command_delay_periods = 1;
    let mut late = room_world(late_cfg, 3);
    let mut prompt = room_world(WorldConfig::default(), 3);
    // The prompt base is given nothing first, then the late one's commands.
    prompt.step(Twist::ZERO).unwrap();
    let first = late.step(commands[0]).unwrap();
    assert_eq!(
        late.robot.vel,
        Twist::ZERO,
        "still at rest after one period"
    );
    assert_eq!(first.command, commands[0], "the command given is reported");
    for i in 1..commands.len() {
        late.step(commands[i]).unwrap();
        prompt.step(commands[i - 1]).unwrap();
        assert_eq!(late.robot.pose, prompt.robot.pose);
        assert_eq!(late.robot.vel, prompt.robot.vel);
    }
    // Without a delay the base starts at once.
    let mut w = room_world(WorldConfig::default(), 3);
    w.step(Twist::new(0.4, 0.0)).unwrap();
    assert!(w.robot.vel.v > 0.0);
}

#[test]
fn odometry_drifts_by_its_scale_errors() {
    let mut cfg = WorldConfig::default();
    cfg.base.odometry.v_scale_error = 0.1;
    let mut w = room_world(cfg.clone(), 4);
    for _ in 0..20 {
        w.step(Twist::new(0.3, 0.0)).unwrap();
    }
    let (truth, believed) = (w.robot.pose, w.believed_pose());
    let driven = truth.x - 3.0;
    assert!(driven > 2.0, "{driven}");
    assert!(((believed.x - 3.0) - 1.1 * driven).abs() < 1e-9);
    assert_eq!((believed.y, believed.theta), (truth.y, truth.theta));
    // The observation's waypoint features are the believed pose's.
    let wp = w.waypoint();
    let want = protocol::observation::waypoint_features(
        [believed.x, believed.y, believed.theta],
        [wp.x, wp.y],
    );
    assert_eq!(w.observation().waypoint(), want);
    // A turn-rate error turns the believed heading by that much more.
    cfg.base.odometry = Default::default();
    cfg.base.odometry.w_scale_error = -0.2;
    let mut w = room_world(cfg, 4);
    for _ in 0..6 {
        w.step(Twist::new(0.0, 0.5)).unwrap();
    }
    let turned = w.robot.pose.theta;
    assert!(turned > 1.0, "{turned}");
    assert!((w.believed_pose().theta - 0.8 * turned).abs() < 1e-9);
    // Off, the believed pose is the true one.
    let mut w = room_world(WorldConfig::default(), 4);
    w.step(Twist::new(0.3, 0.2)).unwrap();
    assert_eq!(w.believed_pose(), w.robot.pose);
}

#[test]
fn the_odometrys_heading_walks_by_its_deviation_per_root_metre() {
    let mut cfg = WorldConfig::default();
    cfg.base.odometry.heading_walk = 0.05;
    let (mut errors, mut driven) = (Vec::new(), 0.0);
    for seed in 0..300 {
        let mut w = room_world(cfg.clone(), seed);
        for _ in 0..10 {
            w.step(Twist::new(0.4, 0.0)).unwrap();
        }
        driven = w.robot.pose.x - 3.0;
        errors.push(w.believed_pose().theta - w.robot.pose.theta);
    }
    let sd = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    let want = 0.05 * f64::sqrt(driven);
    // 300 samples: the sample deviation within 15% (about 3.7 of its own
    // standard errors).
    assert!((sd / want - 1.0).abs() < 0.15, "{sd} against {want}");
}

#[test]
fn bad_scanner_and_base_settings_are_refused_by_name() {
    let mut cfg = WorldConfig::default();
    cfg.lidar.scanner = Some(planners::kinematics::ScannerConfig {
        fov_deg: 400.0,
        beams: 1440,
    });
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("lidar.scanner"), "{e}");
    let mut cfg = WorldConfig::default();
    cfg.base.odometry.v_scale_error = 1.5;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("v_scale_error"), "{e}");
    let mut cfg = WorldConfig::default();
    cfg.base.odometry.heading_walk = -0.1;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("heading_walk"), "{e}");
    // The keys are the config file's; an unknown one is refused by name.
    let c: WorldConfig = toml::from_str(
        "[base]\ncommand_delay_periods = 1\n[base.odometry]\nw_scale_error = 0.03\n\
         [lidar.scanner]\nfov_deg = 270.0\nbeams = 1440\n",
    )
    .unwrap();
    assert_eq!(c.base.command_delay_periods, 1);
    assert_eq!(c.base.odometry.w_scale_error, 0.03);
    assert_eq!(c.lidar.scanner.unwrap().beams, 1440);
    let e = toml::from_str::<WorldConfig>("[base]\ndelay = 1\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("delay"), "{e}");
}

#[test]
fn randomisation_draws_each_episode_within_its_ranges_from_its_seed() {
    let mut cfg = WorldConfig::default();
    cfg.randomize.lidar_noise_std = Some([0.01, 0.05]);
    cfg.randomize.command_delay_periods = Some([0, 1]);
    cfg.randomize.acceleration_scale = Some([0.5, 1.0]);
    cfg.randomize.pedestrian_speed_scale = Some([1.0, 1.5]);
    let map = common::walled_room("perturbed", 12.0, 8.0, "");
    let mut w = World::new(map, cfg.clone()).unwrap();
    let nominal = WorldConfig::default();
    let mut delays = [0; 2];
    let mut noise = Vec::new();
    for seed in 0..60 {
        w.reset(&spec(seed)).unwrap();
        let c = &w.cfg;
        assert!((0.01..0.05).contains(&c.lidar.noise_std));
        delays[c.base.command_delay_periods] += 1;
        let k = c.robot.acc_v / nominal.robot.acc_v;
        assert!((0.5..1.0).contains(&k));
        assert!((c.robot.acc_w / nominal.robot.acc_w - k).abs() < 1e-12);
        let s = c.crowd.walker_speed[0] / nominal.crowd.walker_speed[0];
        assert!((1.0..1.5).contains(&s));
        // What is not randomised stays as configured.
        assert_eq!(c.lidar.dropout_prob, 0.0);
        assert_eq!(c.robot.max_v, nominal.robot.max_v);
        noise.push(c.lidar.noise_std);
    }
    assert!(delays[0] > 15 && delays[1] > 15, "{delays:?}");
    // The same seed draws the same world.
    w.reset(&spec(7)).unwrap();
    let again = w.cfg.clone();
    w.reset(&spec(8)).unwrap();
    w.reset(&spec(7)).unwrap();
    assert_eq!(w.cfg, again);
    assert_eq!(w.cfg.lidar.noise_std, noise[7]);
}

#[test]
fn bad_randomisation_ranges_are_refused() {
    let mut cfg = WorldConfig::default();
    cfg.randomize.lidar_noise_std = Some([0.05, 0.01]);
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("randomize lidar_noise_std [0.05, 0.01]"), "{e}");
    let mut cfg = WorldConfig::default();
    cfg.randomize.acceleration_scale = Some([-0.5, 1.0]);
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("acceleration_scale") && e.contains("above 0"),
        "{e}"
    );
    let mut cfg = WorldConfig::default();
    cfg.randomize.command_delay_periods = Some([2, 1]);
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("command_delay_periods [2, 1]"), "{e}");
    // Values the world would panic on mid-episode are refused up front.
    let mut cfg = WorldConfig::default();
    cfg.robot.acc_v = -1.0;
    assert!(cfg.validate().unwrap_err().to_string().contains("acc_v"));
    let mut cfg = WorldConfig::default();
    cfg.crowd.walker_speed = [1.0, 0.5];
    assert!(
        cfg.validate()
            .unwrap_err()
            .to_string()
            .contains("walker_speed")
    );
    let mut cfg = WorldConfig::default();
    cfg.randomize.lidar_dropout_prob = Some([0.0, 1.5]);
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("high ends") && e.contains("dropout_prob"), "{e}");
    let e = toml::from_str::<WorldConfig>("[randomize]\nlidar_noise = [0.0, 0.1]\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("lidar_noise"), "{e}");
}

#[test]
fn the_yardstick_measures_the_true_distance_not_the_noisy_scan() {
    // Spurious returns at every beam: the scanner reads the robot as
    // touching something, the evaluation's distance is the walls'.
    let mut cfg = WorldConfig::default();
    cfg.lidar.spurious_prob = 1.0;
    cfg.lidar.spurious_max_range = 0.3;
    let mut noisy = room_world(cfg, 5);
    let mut clean = room_world(WorldConfig::default(), 5);
    let (a, b) = (
        noisy.step(Twist::ZERO).unwrap(),
        clean.step(Twist::ZERO).unwrap(),
    );
    assert!(a.min_range < 0.3, "{}", a.min_range);
    assert_eq!(a.true_min_range, b.min_range);
    assert_eq!(b.true_min_range, b.min_range, "unperturbed: the same");
    assert!((a.true_clearance() - b.clearance).abs() < 1e-12);
    let m = WorldConfig::default().metrics;
    assert_eq!(m.proximity_distance(&a), m.proximity_distance(&b));
}
