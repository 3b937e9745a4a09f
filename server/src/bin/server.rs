//! `server`: so far, the learner's update benchmark. Training, serving and the
//! portal arrive with later issues.

use anyhow::Result;
use clap::{Parser, Subcommand};
use rand::{Rng, SeedableRng};
use server::learner::agent::{Td3Oe, Td3OeConfig};
use server::learner::nets::NetConfig;
use server::learner::replay::{ReplayBuffer, Transition};
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "server",
    version,
    about = "Tether's server (learner benchmark for now)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Time TD3+OE updates (default networks) on a replay buffer of random transitions.
    BenchUpdate {
        #[arg(long, default_value_t = 256)]
        batch: usize,
        #[arg(long, default_value_t = 40)]
        iters: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::BenchUpdate { batch, iters, seed } => {
            let net = NetConfig::default();
            let cfg = Td3OeConfig {
                batch,
                ..Default::default()
            };
            let mut agent = Td3Oe::new(cfg, net.clone(), seed)?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut buf = ReplayBuffer::new(net.pooled_dim(), 4096);
            for _ in 0..4096 {
                let o: Vec<f32> = (0..net.pooled_dim())
                    .map(|_| rng.random_range(0.0..1.0))
                    .collect();
                let n: Vec<f32> = (0..net.pooled_dim())
                    .map(|_| rng.random_range(0.0..1.0))
                    .collect();
                buf.push(&Transition {
                    obs: &o,
                    action: [rng.random_range(0.0..1.0), rng.random_range(-1.0..1.0)],
                    expert: [rng.random_range(0.0..0.55), rng.random_range(-1.0..1.0)],
                    reward: rng.random_range(-1.0..0.0),
                    next_obs: &n,
                    done: false,
                })?;
            }
            let mut times = Vec::new();
            for i in 0..iters + 5 {
                let b = buf.sample(&mut rng, batch, agent.device())??;
                let t0 = Instant::now();
                agent.update(&b)?;
                if i >= 5 {
                    times.push(t0.elapsed().as_secs_f64() * 1e3);
                }
            }
            let mean = times.iter().sum::<f64>() / times.len() as f64;
            times.sort_by(f64::total_cmp);
            println!(
                "TD3+OE update, batch {batch}, default networks ({} sectors, GRU {}, heads {:?}), threads {}: mean {:.2} ms, p50 {:.2} ms, max {:.2} ms over {iters} updates (half of them with the delayed actor step)",
                net.sectors,
                net.gru_hidden,
                net.hidden,
                std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into()),
                mean,
                times[times.len() / 2],
                times[times.len() - 1]
            );
            Ok(())
        }
    }
}
