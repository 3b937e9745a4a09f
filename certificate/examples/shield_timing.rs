//! Where a safety check's time goes, on synthetic scans (a corridor with a
//! door frame and two people): reading the scan, one horizon, one check,
//! one search. `cargo run --release -p certificate --example shield_timing`.

use certificate::{Certifier, Obstacles, Shield, ShieldConfig, Situation};
use protocol::{RobotBody, VelocityLimits};
use std::time::Instant;

fn scan(beams: usize, shift: f64) -> Vec<f32> {
    (0..beams)
        .map(|i| {
            let a = protocol::observation::beam_angle(i, beams);
            let (s, c) = a.sin_cos();
            let mut best = 3.5f64;
            // Corridor walls at y = ±0.9, a door frame at x = 1.2 + shift.
            if s.abs() > 1e-9 {
                best = best.min(0.9 / s.abs());
            }
            if c > 1e-9 {
                let t = (1.2 + shift) / c;
                if (t * s).abs() > 0.45 {
                    best = best.min(t);
                }
            }
            for (cx, cy, r) in [(0.8 + shift, 0.4, 0.25), (2.0, -0.3, 0.3)] {
                let b: f64 = cx * c + cy * s;
                let d = b * b - (cx * cx + cy * cy - r * r);
                if d >= 0.0 && b - d.sqrt() > 0.0 {
                    best = best.min(b - d.sqrt());
                }
            }
            best as f32
        })
        .collect()
}

fn main() {
    let beams = 720;
    let sh = Shield::new(RobotBody::PAPER, ShieldConfig::default(), 0.5, beams, 3.5).unwrap();
    let limits = VelocityLimits::PAPER;
    let scans: Vec<Vec<f32>> = (0..50).map(|k| scan(beams, k as f64 * 0.02)).collect();
    let n = 20_000;
    let mut obs = Obstacles::default();
    let t = Instant::now();
    for i in 0..n {
        let s = &scans[i % scans.len()];
        sh.obstacles_into(&Situation::new(s, [0.5, 0.1]), &limits, &mut obs)
            .unwrap();
        std::hint::black_box(&obs);
    }
    println!(
        "read the scan:   {:>8.0} ns ({} points kept)",
        t.elapsed().as_nanos() as f64 / n as f64,
        obs.len()
    );
    let t = Instant::now();
    for i in 0..n {
        let c = [0.2 + (i % 7) as f64 * 0.1, -0.6 + (i % 13) as f64 * 0.1];
        std::hint::black_box(sh.horizon([0.5, 0.1], c));
    }
    let h_ns = t.elapsed().as_nanos() as f64 / n as f64;
    println!(
        "one horizon:     {h_ns:>8.0} ns ({} arcs)",
        sh.horizon([0.5, 0.1], [0.6, 0.2]).len()
    );
    let t = Instant::now();
    let mut safe = 0;
    for i in 0..n {
        let c = [0.2 + (i % 7) as f64 * 0.1, -0.6 + (i % 13) as f64 * 0.1];
        safe += sh.is_safe(&obs, [0.5, 0.1], c) as usize;
    }
    println!(
        "one check:       {:>8.0} ns ({}% safe)",
        t.elapsed().as_nanos() as f64 / n as f64,
        100 * safe / n
    );
    let cert = Certifier::new(limits, Some(1.0), Some(sh.clone())).unwrap();
    let m = 2000;
    let t = Instant::now();
    let mut searched = 0;
    for i in 0..m {
        let s = &scans[i % scans.len()];
        let r = cert
            .certify_with(
                [1.0, 0.0],
                [0.5, 0.0],
                Some(&Situation::new(s, [0.5, 0.1])),
                &mut obs,
            )
            .unwrap();
        searched += r.status.is_shield() as usize;
    }
    println!(
        "certify, pushing on: {:>8.0} ns ({searched} of {m} searched)",
        t.elapsed().as_nanos() as f64 / m as f64
    );
    // The worst case: nothing is safe (a wall 0.3 m ahead at 1 m/s, too
    // near to stop for), so the ball's search tries every candidate and its
    // dense grid, the box's every candidate, and both give up.
    let wall: Vec<f32> = (0..beams)
        .map(|i| {
            let c = protocol::observation::beam_angle(i, beams).cos();
            if c > 1e-9 {
                (0.3 / c).min(3.5) as f32
            } else {
                3.5
            }
        })
        .collect();
    let t = Instant::now();
    let mut braked = 0;
    for _ in 0..m {
        let r = cert
            .certify_with(
                [1.0, 0.0],
                [0.5, 0.0],
                Some(&Situation::new(&wall, [1.0, 0.0])),
                &mut obs,
            )
            .unwrap();
        braked += (r.status == protocol::ActStatus::Brake) as usize;
    }
    println!(
        "certify, nothing safe: {:>8.0} ns ({braked} of {m} braked)",
        t.elapsed().as_nanos() as f64 / m as f64
    );
    // One search alone, and how many checks it makes.
    let s = &scans[0];
    let sit = Situation::new(s, [0.5, 0.1]);
    sh.obstacles_into(&sit, &limits, &mut obs).unwrap();
    obs.nearest_first();
    let region = certificate::Region::Box(limits);
    let t = Instant::now();
    let k = 2000;
    for _ in 0..k {
        std::hint::black_box(sh.nearest_safe(&obs, [0.5, 0.1], [1.0, 0.0], &region));
    }
    let per = t.elapsed().as_nanos() as f64 / k as f64;
    println!(
        "one search:      {per:>8.0} ns (about {:.0} checks)",
        per / 750.0
    );
    gaps(&sh, &limits);
}

/// How far the search's answer is from the best of a 61 x 61 grid of the
/// region, on random scenes of discs (a seeded LCG: no dependency), and how
/// often it found nothing where the grid found a safe command, for balls of
/// the paper's `eps_max` and half of it.
fn gaps(sh: &Shield, limits: &VelocityLimits) {
    for eps in [1.0, 0.5] {
        gaps_for(sh, limits, eps, 4000);
    }
}

fn gaps_for(sh: &Shield, limits: &VelocityLimits, eps: f64, scenes: usize) {
    let mut seed: u64 = 12345;
    let mut rnd = |lo: f64, hi: f64| {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((seed >> 11) as f64 / (1u64 << 53) as f64)
    };
    let mut gaps = Vec::new();
    let (mut misses, mut nonempty) = (0, 0);
    let mut obs = Obstacles::default();
    for _ in 0..scenes {
        let discs: Vec<(f64, f64, f64)> = (0..3)
            .map(|_| (rnd(-1.2, 1.5), rnd(-1.2, 1.2), rnd(0.1, 0.4)))
            .filter(|(x, y, r)| (x * x + y * y).sqrt() > r + 0.25)
            .collect();
        let ranges: Vec<f32> = (0..720)
            .map(|i| {
                let (s, c) = protocol::observation::beam_angle(i, 720).sin_cos();
                let mut best = 3.5f64;
                for &(cx, cy, r) in &discs {
                    let b = cx * c + cy * s;
                    let d = b * b - (cx * cx + cy * cy - r * r);
                    if d >= 0.0 && b - d.sqrt() > 0.0 {
                        best = best.min(b - d.sqrt());
                    }
                }
                best as f32
            })
            .collect();
        let v0 = [rnd(0.0, 1.0), rnd(-1.0, 1.0)];
        let target = [rnd(-0.5, 2.0), rnd(-2.0, 2.0)];
        let e = [rnd(-0.2, 1.0), rnd(-1.5, 1.5)];
        sh.obstacles_into(&Situation::new(&ranges, v0), limits, &mut obs)
            .unwrap();
        obs.nearest_first();
        let region = certificate::Region::Ball {
            region: certificate::TrustRegion::new(eps, *limits).unwrap(),
            centre: e,
        };
        let d = |c: [f64; 2]| ((c[0] - target[0]).powi(2) + (c[1] - target[1]).powi(2)).sqrt();
        let ours = sh.nearest_safe(&obs, v0, target, &region);
        let mut best: Option<f64> = None;
        for i in 0..=60 {
            for j in 0..=60 {
                let c = [-0.2 + 1.2 * i as f64 / 60.0, -1.5 + 3.0 * j as f64 / 60.0];
                if region.contains(c) && sh.is_safe(&obs, v0, c) {
                    best = Some(best.map_or(d(c), |b: f64| b.min(d(c))));
                }
            }
        }
        nonempty += best.is_some() as usize;
        match (ours, best) {
            (Some(c), Some(b)) if region.project(target) != c => gaps.push(d(c) - b),
            (None, Some(_)) => misses += 1,
            _ => {}
        }
    }
    gaps.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| gaps[((gaps.len() - 1) as f64 * p) as usize];
    println!(
        "eps_max {eps}: gap to the grid's best over {} searches: median {:.3}, p90 {:.3}, p99 {:.3}, max {:.3}; \
         nothing found where the grid found a safe command: {misses} of {nonempty} scenes",
        gaps.len(),
        q(0.5),
        q(0.9),
        q(0.99),
        gaps[gaps.len() - 1]
    );
}
