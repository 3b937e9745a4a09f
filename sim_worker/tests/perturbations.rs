//! The scanner's imperfections (`[lidar]` noise_std, dropout_prob,
//! spurious_prob / spurious_max_range), each on a hand-made scan: it does
//! what it says, in the proportion it says, and does nothing when off.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_worker::robot::{LidarConfig, perturb_scan};
use sim_worker::world::WorldConfig;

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
