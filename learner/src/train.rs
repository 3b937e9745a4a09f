//! `server train`: a run in one process, the collector's steps fed to the
//! learner loop through [`LocalFeed`].

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::learner_loop::{Budget, LearnerLoop, LoopConfig};
use crate::local::LocalFeed;
use crate::method::{Learner, Method, Resumed};
use crate::replay::ReplayBuffer;
use crate::run::{RunWriter, TrainSummary};
use artifacts::{RunDir, RunManifest, now_ms};
use planners::PlannerKind;
use sim_worker::map::Map;
use sim_worker::world::WorldConfig;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// What the caller of [`train`] asked for.
pub struct TrainRequest {
    pub method: Method,
    pub expert: PlannerKind,
    pub steps: u64,
    pub seed: u64,
    pub out: PathBuf,
    pub resume: bool,
    pub cfg: TrainConfig,
    pub map: Arc<Map>,
}

/// Whether `dir` holds a complete checkpoint (putting back one whose swap a
/// kill interrupted).
pub fn has_checkpoint(dir: &RunDir) -> Result<bool, TrainError> {
    crate::checkpoint::recover_interrupted(&dir.checkpoint())?;
    Ok(dir.checkpoint().join("meta.json").exists())
}

/// What a run starts from: with `resume` and a checkpoint in `dir`, its
/// learner, replay buffer and progress; otherwise new ones. `server train`
/// and the distributed hub both start here.
pub fn starting_point(
    method: Method,
    expert: PlannerKind,
    cfg: &TrainConfig,
    seed: u64,
    dir: &RunDir,
    resume: bool,
) -> Result<(Learner, ReplayBuffer, Resumed), TrainError> {
    let net = cfg.net_for(method, expert);
    if resume && has_checkpoint(dir)? {
        let (learner, at) = Learner::load_checkpoint(method, &dir.checkpoint(), &net)?;
        // Runs checkpointed before the buffer moved into checkpoint/ keep it
        // beside it.
        let replay = Some(dir.replay())
            .filter(|p| p.exists())
            .unwrap_or_else(|| dir.file(RunDir::REPLAY));
        let buffer = ReplayBuffer::load(&replay, net.pooled_dim(), net.action_dim())?;
        Ok((learner, buffer, at))
    } else {
        Ok((
            Learner::new(method, expert, cfg, seed)?,
            ReplayBuffer::new(net.pooled_dim(), net.action_dim(), cfg.buffer),
            Resumed::default(),
        ))
    }
}

/// Run (or resume) a training run; writes config.toml, run.json,
/// metrics.jsonl, episodes.jsonl, checkpoint/ (with replay.bin), model.onnx and
/// summary.json to `out`. `progress` hears the step count and a status line.
pub fn train(
    req: TrainRequest,
    progress: &mut dyn FnMut(u64, &str),
) -> Result<TrainSummary, TrainError> {
    let TrainRequest {
        method,
        expert,
        steps,
        seed,
        out,
        resume,
        cfg,
        map,
    } = req;
    cfg.validate()?;
    let dir = RunDir::create(out)?;
    let (learner, buffer, start) = starting_point(method, expert, &cfg, seed, &dir, resume)?;
    let writer = RunWriter::open(
        dir,
        &cfg,
        &RunManifest {
            method: method.name().into(),
            expert: expert.name().into(),
            seed,
            target: steps,
            source: "in-process".into(),
            created_ms: now_ms(),
        },
        resume,
    )?;
    let t_routes = Instant::now();
    warm_pedestrian_routes(&map, &cfg.world);
    let routes_s = t_routes.elapsed().as_secs_f64();
    let mut feed = LocalFeed::start(
        method,
        expert,
        &cfg,
        map,
        cfg.collector(seed, start.env_steps, start.episodes, steps),
        learner.snapshot()?,
        progress,
    )?;
    let run = LearnerLoop {
        method,
        expert,
        seed,
        cfg: &cfg,
        learner,
        buffer,
        writer,
        start,
        run: None,
    };
    let lc = LoopConfig {
        budget: Budget::EnvSteps(steps),
        max_owed: 1,
        publish_every: cfg.sync_every,
        first_version: None,
        checkpoint_interval: None,
    };
    let (summary, _) = run.run(&mut feed, &lc, routes_s)?;
    Ok(summary)
}

/// Every pedestrian route of the map up front, on both cores. The map caches
/// them as episodes ask for them; cold, the early learning phase's collector
/// spent most of its time in these A* searches (6.7% of a training run's
/// samples in `perf`), on the learner's cores. The routes are deterministic, so
/// when they are computed does not change any episode.
pub fn warm_pedestrian_routes(map: &Map, world: &WorldConfig) {
    // Without a pool the cache fills as episodes need routes, as before.
    if let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(2).build() {
        pool.install(|| map.warm_routes(world.crowd.route_radius()));
    }
}
