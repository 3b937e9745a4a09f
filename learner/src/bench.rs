//! The update benchmark (`server bench-update`): TD3+OE updates on a replay
//! buffer of random transitions, timed with and without the delayed actor step.

use crate::agent::{Td3Oe, Td3OeConfig};
use crate::error::TrainError;
use crate::nets::NetConfig;
use crate::replay::{ReplayBuffer, Transition};
use rand::{Rng, SeedableRng};
use std::time::Instant;

/// Update durations in milliseconds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct UpdateBench {
    pub batch: usize,
    pub iters: usize,
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub max_ms: f64,
    /// Updates without the delayed actor step, and with it.
    pub critic_only_ms: f64,
    pub with_actor_ms: f64,
}

/// Times `iters` updates (after 5 untimed ones) of a learner with `td3`, `net`
/// and batch `batch` on 4096 random transitions.
pub fn bench_update(
    td3: &Td3OeConfig,
    net: &NetConfig,
    batch: usize,
    iters: usize,
    seed: u64,
) -> Result<UpdateBench, TrainError> {
    let cfg = Td3OeConfig {
        batch,
        ..td3.clone()
    };
    let mut agent = Td3Oe::new(cfg, net.clone(), seed)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut buf = ReplayBuffer::new(net.pooled_dim(), 2, 4096);
    for _ in 0..4096 {
        let o: Vec<f32> = (0..net.pooled_dim())
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        let n: Vec<f32> = (0..net.pooled_dim())
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        buf.push(&Transition {
            obs: &o,
            action: &[rng.random_range(0.0..1.0), rng.random_range(-1.0..1.0)],
            expert: [rng.random_range(0.0..0.55), rng.random_range(-1.0..1.0)],
            next_expert: [rng.random_range(0.0..0.55), rng.random_range(-1.0..1.0)],
            reward: rng.random_range(-1.0..0.0),
            next_obs: &n,
            done: false,
        })?;
    }
    let mut times = Vec::new();
    let (mut with_actor, mut critic_only) = (Vec::new(), Vec::new());
    for i in 0..iters + 5 {
        let b = buf.sample(&mut rng, batch, agent.device())??;
        let t0 = Instant::now();
        let stats = agent.update(&b)?;
        if i >= 5 {
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            times.push(ms);
            match stats.actor {
                Some(_) => with_actor.push(ms),
                None => critic_only.push(ms),
            }
        }
    }
    let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let mean_ms = mean_of(&times);
    times.sort_by(f64::total_cmp);
    Ok(UpdateBench {
        batch,
        iters,
        mean_ms,
        p50_ms: times.get(times.len() / 2).copied().unwrap_or(f64::NAN),
        max_ms: times.last().copied().unwrap_or(f64::NAN),
        critic_only_ms: mean_of(&critic_only),
        with_actor_ms: mean_of(&with_actor),
    })
}
