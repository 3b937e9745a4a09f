//! Benchmarks of the serving path (`server bench-act`, `server bench-links`,
//! `server bench-projection`),
//! printed as figures for docs/BENCHMARKS.md. Not tests: nothing here asserts a time.

pub mod act;
pub mod links;

use certificate::{ProjectionKind, TrustRegion};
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

/// Nanoseconds per call over a set of calls, and the tail.
#[derive(Debug, Serialize)]
pub struct CallTimes {
    pub n: usize,
    pub mean_ns: f64,
    pub p50_ns: f64,
    pub p99_ns: f64,
    pub max_ns: f64,
}

fn call_times(mut v: Vec<f64>) -> CallTimes {
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| {
        if v.is_empty() {
            0.0
        } else {
            stats::quantile_sorted(&v, p)
        }
    };
    CallTimes {
        n: v.len(),
        mean_ns: v.iter().sum::<f64>() / v.len().max(1) as f64,
        p50_ns: q(0.5),
        p99_ns: q(0.99),
        max_ns: v.last().copied().unwrap_or(0.0),
    }
}

#[derive(Debug, Serialize)]
pub struct ShieldBench {
    /// Situations recorded from DWA episodes in the hospital (scan, velocity,
    /// a_e), each asked with a policy action a_e + N(0, spread²) per axis.
    pub situations: usize,
    pub beams: usize,
    /// Commands each situation's base still holds (a late base): DWA's
    /// last ones before the situation, oldest first, each for a period.
    pub pending: usize,
    /// Today's certificate alone: the trust region's projection.
    pub projection: CallTimes,
    /// The trust region and the safety layer (reading the scan included).
    pub shielded: CallTimes,
    /// The shielded calls whose projection was safe (one check), and those
    /// where the layer searched.
    pub shielded_safe: CallTimes,
    pub shielded_search: CallTimes,
    /// Answers by status name.
    pub statuses: std::collections::BTreeMap<String, usize>,
    /// SHA-256 of every answer in order (the command's bits and its status):
    /// two builds with the same digest served the same commands bit for bit.
    pub answers_sha256: String,
}

/// The shielded projection beside today's on the same requests: situations
/// recorded along DWA's episodes in the hospital (the paper world, 720
/// beams), with policy actions scattered around the expert's command by
/// `spread` per axis, eps_max 1.0 (the paper preset's card). With a positive
/// `pending` the base is late by that many periods: each situation's queue
/// holds the commands DWA gave in the steps before it (the stop before the
/// episode's first), and every check tracks them first.
pub fn bench_shield(
    situations: usize,
    spread: f64,
    pending: usize,
    seed: u64,
) -> Result<ShieldBench, sim_worker::world::SimError> {
    use certificate::{Certifier, Obstacles, ShieldConfig, Situation};
    use planners::PlannerKind;
    use sha2::Digest;
    use sim_worker::world::{Driver, World, WorldConfig};
    let cfg = WorldConfig::default();
    let map = std::sync::Arc::new(sim_worker::Map::hospital());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // (scan, velocity, a_e, the queue of commands the base holds)
    type Recorded = (Vec<f32>, [f64; 2], [f64; 2], Vec<[f64; 2]>);
    let mut recorded: Vec<Recorded> = Vec::with_capacity(situations);
    let mut episode = 0;
    while recorded.len() < situations {
        let spec = sim_worker::EpisodeSpec::random(
            &map,
            seed * 1000 + episode,
            cfg.crowd.count,
            cfg.robot.radius,
        )
        .map_err(|e| sim_worker::world::SimError::Config(e.to_string()))?;
        episode += 1;
        let mut w = World::new(map.clone(), cfg.clone())?;
        w.reset(&spec)?;
        let mut dwa = PlannerKind::Dwa.build_with(&cfg.planners);
        let mut queue = vec![[0.0; 2]; pending];
        while recorded.len() < situations {
            let e = w.expert(dwa.as_mut()).cmd;
            recorded.push((
                w.scan().to_vec(),
                [w.robot.vel.v, w.robot.vel.w],
                [e.v, e.w],
                queue.clone(),
            ));
            if pending > 0 {
                queue.remove(0);
                queue.push([e.v, e.w]);
            }
            let r = w.step_with(Driver::Planner(dwa.as_mut()))?;
            if r.outcome != sim_worker::Outcome::Running {
                break;
            }
        }
    }
    let normal = rand_distr::Normal::new(0.0, spread.max(1e-9)).expect("a positive spread");
    let raws: Vec<[f64; 2]> = recorded
        .iter()
        .map(|(_, _, e, _)| {
            [
                e[0] + rand_distr::Distribution::sample(&normal, &mut rng),
                e[1] + rand_distr::Distribution::sample(&normal, &mut rng),
            ]
        })
        .collect();
    let limits = cfg.robot.limits();
    let shield = World::shield_for(&cfg, ShieldConfig::default(), cfg.episode.control_period)
        .expect("the default shield");
    let plain = Certifier::new(limits, Some(1.0), None).expect("a valid region");
    let shielded = Certifier::new(limits, Some(1.0), Some(shield)).expect("a valid region");
    let mut obstacles = Obstacles::default();
    let (mut t_plain, mut t_all, mut t_safe, mut t_search) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut statuses = std::collections::BTreeMap::new();
    let mut answers = sha2::Sha256::new();
    for ((scan, v0, e, queue), raw) in recorded.iter().zip(&raws) {
        let t = Instant::now();
        let p = std::hint::black_box(plain.project(std::hint::black_box(*raw), *e));
        t_plain.push(t.elapsed().as_nanos() as f64);
        let situation = Situation {
            pending: queue,
            ..Situation::new(scan, *v0)
        };
        let t = Instant::now();
        let c = std::hint::black_box(shielded.certify_with(
            std::hint::black_box(*raw),
            *e,
            Some(&situation),
            &mut obstacles,
        ));
        let ns = t.elapsed().as_nanos() as f64;
        t_all.push(ns);
        let (Ok(p), Ok(c)) = (p, c) else { continue };
        if c.action == p.action && c.status == p.status {
            t_safe.push(ns);
        } else {
            t_search.push(ns);
        }
        *statuses.entry(c.status.name().to_string()).or_insert(0) += 1;
        for x in c.action {
            answers.update(x.to_bits().to_le_bytes());
        }
        answers.update(c.status.name().as_bytes());
    }
    Ok(ShieldBench {
        situations: recorded.len(),
        beams: cfg.lidar.beams,
        pending,
        projection: call_times(t_plain),
        shielded: call_times(t_all),
        shielded_safe: call_times(t_safe),
        shielded_search: call_times(t_search),
        statuses,
        answers_sha256: format!("{:x}", answers.finalize()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The answers' digest is the answers': the same situations and actions
    /// give the same digest, other actions another.
    #[test]
    fn the_shield_bench_digest_follows_the_answers() {
        let a = bench_shield(40, 0.3, 0, 1).unwrap();
        let b = bench_shield(40, 0.3, 0, 1).unwrap();
        let c = bench_shield(40, 0.6, 0, 1).unwrap();
        assert_eq!(a.answers_sha256, b.answers_sha256);
        assert_ne!(a.answers_sha256, c.answers_sha256);
        assert_eq!(a.answers_sha256.len(), 64);
    }

    /// Every situation is certified, with a late base's queue as without:
    /// a queue the bench builds wrongly (non-finite, or refused) would drop
    /// calls from the statuses.
    #[test]
    fn the_shield_bench_certifies_every_situation_with_a_queue() {
        for pending in [0, 1, 2] {
            let b = bench_shield(60, 0.3, pending, 1).unwrap();
            assert_eq!((b.situations, b.pending), (60, pending));
            assert_eq!(b.statuses.values().sum::<usize>(), 60, "{:?}", b.statuses);
            assert_eq!(b.shielded.n, 60);
            assert_eq!(b.shielded_safe.n + b.shielded_search.n, 60);
        }
    }
}
