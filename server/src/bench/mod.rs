//! Benchmarks of the serving path (`server bench-act`, `server bench-projection`),
//! printed as figures for docs/BENCHMARKS.md. Not tests: nothing here asserts a time.

pub mod act;

use crate::trust_region::{ProjectionKind, TrustRegion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Serialize)]
pub struct Latency {
    pub n: usize,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub per_s: f64,
}

fn latency(mut v: Vec<f64>, wall: f64) -> Latency {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    let q = |p: f64| stats::quantile_sorted(&v, p);
    Latency {
        n: v.len(),
        p50_us: q(0.5),
        p90_us: q(0.9),
        p99_us: q(0.99),
        max_us: *v.last().expect("non-empty"),
        per_s: v.len() as f64 / wall,
    }
}

#[derive(Debug, Serialize)]
pub struct ProjectionBench {
    /// Nanoseconds per `TrustRegion::project` call, by the case it took.
    pub inside_ns: f64,
    pub ball_ns: f64,
    /// The box binds: the closed form.
    pub ball_and_box_ns: f64,
    /// The same box-binding calls' problems solved by clarabel, the reference.
    pub clarabel_ns: f64,
    pub calls: [usize; 3],
}

/// Time `TrustRegion::project` on random (policy, expert) pairs, split by case:
/// inside (no projection), ball (closed form), ball and box (the box binds:
/// the closed form), and, beside it, clarabel on each box-binding problem.
pub fn bench_projection(calls: usize, seed: u64) -> ProjectionBench {
    let region = TrustRegion::new(0.5, protocol::VelocityLimits::PAPER).expect("valid region");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sums = [0.0f64; 3];
    let mut counts = [0usize; 3];
    let mut clarabel_ns = 0.0;
    for _ in 0..calls {
        let e = [rng.random_range(-0.2..1.0), rng.random_range(-1.5..1.5)];
        let raw = [rng.random_range(-1.0..2.0), rng.random_range(-3.0..3.0)];
        let t = Instant::now();
        let p = std::hint::black_box(region.project(std::hint::black_box(raw), e));
        let ns = t.elapsed().as_nanos() as f64;
        let k = match p.kind {
            ProjectionKind::Inside => 0,
            ProjectionKind::Ball => 1,
            ProjectionKind::BallAndBox => {
                let t = Instant::now();
                std::hint::black_box(region.solve(std::hint::black_box(raw), e));
                clarabel_ns += t.elapsed().as_nanos() as f64;
                2
            }
            ProjectionKind::Expert(_) | ProjectionKind::Infeasible(_) => continue,
        };
        sums[k] += ns;
        counts[k] += 1;
    }
    let mean = |k: usize| sums[k] / counts[k].max(1) as f64;
    ProjectionBench {
        inside_ns: mean(0),
        ball_ns: mean(1),
        ball_and_box_ns: mean(2),
        clarabel_ns: clarabel_ns / counts[2].max(1) as f64,
        calls: counts,
    }
}
