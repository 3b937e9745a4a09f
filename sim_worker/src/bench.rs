//! Throughput figures: control steps per second on one core (LiDAR, pedestrians
//! and the DWA expert once per step, as training queries it; then DWA driving
//! at move_base's controller frequency, as the planner rows run), and the cost
//! of one TEB call as move_base makes it (at the controller frequency, TEB
//! driving), with the world's `max_number_classes` and with 4.

use crate::eval::{Controller, PlannerController};
use crate::map::Map;
use crate::scenario::EpisodeSpec;
use crate::world::{Driver, Outcome, World, WorldConfig};
use planners::{LocalPlanner, PlanOutput, PlannerInput, PlannerKind, Teb};
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub pedestrians: usize,
    pub beams: usize,
    pub control_steps: usize,
    pub control_steps_per_s: f64,
    /// DWA driving at move_base's controller frequency (Hz) instead.
    pub controller_frequency: f64,
    pub controller_rate_steps: usize,
    pub controller_rate_steps_per_s: f64,
    /// Mean time of each part of a control step (µs).
    pub world_step_us: f64,
    pub dwa_us: f64,
    /// Per-episode set-up: sampling start and goal, and World::reset.
    pub episodes: u64,
    pub episode_sample_ms: f64,
    pub episode_reset_ms: f64,
    /// TEB with the world's parameters, then with `max_number_classes` 4.
    pub teb: Vec<TebBench>,
}

/// The cost of TEB calls at one `max_number_classes`.
#[derive(Debug, Clone, Serialize)]
pub struct TebBench {
    pub max_number_classes: usize,
    pub homotopy: bool,
    pub calls: usize,
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Bands optimised per call, on average.
    pub mean_classes: f64,
    /// The calls grouped by how many bands they optimised.
    pub by_bands: Vec<BandsBench>,
    /// SHA-256 of every command in order (v and w bits, and whether it was
    /// valid): two builds with the same digest planned the same commands.
    pub commands_sha256: String,
}

/// TEB calls that optimised the same number of bands.
#[derive(Debug, Clone, Serialize)]
pub struct BandsBench {
    pub bands: usize,
    pub calls: usize,
    pub mean_ms: f64,
}

/// A TEB that times each of its calls.
struct TimedTeb {
    teb: Teb,
    times_ms: Vec<f64>,
    bands: Vec<usize>,
    commands: Sha256,
}

impl LocalPlanner for TimedTeb {
    fn name(&self) -> &'static str {
        "teb"
    }
    fn plan(&mut self, input: &PlannerInput) -> PlanOutput {
        let t0 = Instant::now();
        let out = self.teb.plan(input);
        self.times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        self.bands.push(self.teb.last_classes);
        self.commands.update(out.cmd.v.to_bits().to_le_bytes());
        self.commands.update(out.cmd.w.to_bits().to_le_bytes());
        self.commands.update([u8::from(out.ok)]);
        out
    }
    fn reset(&mut self) {
        self.teb.reset();
    }
}

/// `calls` TEB calls, TEB driving the episodes as move_base runs it.
fn bench_teb(
    map: &Arc<Map>,
    cfg: &WorldConfig,
    calls: usize,
    seed: u64,
) -> Result<TebBench, BenchError> {
    let mut world = World::new(map.clone(), cfg.clone())?;
    let mut timed = TimedTeb {
        teb: Teb::new(cfg.planners.teb.clone()),
        times_ms: Vec::with_capacity(calls),
        bands: Vec::with_capacity(calls),
        commands: Sha256::new(),
    };
    let mut episode = 0u64;
    while timed.times_ms.len() < calls {
        let spec = EpisodeSpec::random(
            map,
            seed + 1000 + episode,
            cfg.crowd.count,
            cfg.robot.radius,
        )?;
        episode += 1;
        world.reset(&spec)?;
        timed.reset();
        while timed.times_ms.len() < calls {
            let r = world.step_with(Driver::Planner(&mut timed))?;
            if r.outcome != Outcome::Running {
                break;
            }
        }
    }
    let n = timed.times_ms.len();
    let mean = timed.times_ms.iter().sum::<f64>() / n.max(1) as f64;
    let most = timed.bands.iter().copied().max().unwrap_or(0);
    let by_bands = (1..=most)
        .filter_map(|b| {
            let t: Vec<f64> = timed
                .times_ms
                .iter()
                .zip(&timed.bands)
                .filter(|(_, k)| **k == b)
                .map(|(t, _)| *t)
                .collect();
            (!t.is_empty()).then(|| BandsBench {
                bands: b,
                calls: t.len(),
                mean_ms: t.iter().sum::<f64>() / t.len() as f64,
            })
        })
        .collect();
    let mean_classes = timed.bands.iter().sum::<usize>() as f64 / n.max(1) as f64;
    let mut times = timed.times_ms;
    times.sort_by(f64::total_cmp);
    Ok(TebBench {
        max_number_classes: cfg.planners.teb.max_number_classes,
        homotopy: cfg.planners.teb.enable_homotopy_class_planning,
        calls: n,
        mean_ms: mean,
        p50_ms: stats::quantile_sorted(&times, 0.5),
        p99_ms: stats::quantile_sorted(&times, 0.99),
        max_ms: times.last().copied().unwrap_or(f64::NAN),
        mean_classes,
        by_bands,
        commands_sha256: format!("{:x}", timed.commands.finalize()),
    })
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Sim(#[from] crate::world::SimError),
    #[error(transparent)]
    Scenario(#[from] crate::scenario::ScenarioError),
}

/// Run `steps` control steps of random episodes driven by DWA on this thread, then
/// `teb_calls` TEB calls on the states of TEB-driven episodes.
pub fn run(
    map: Arc<Map>,
    cfg: WorldConfig,
    steps: usize,
    teb_calls: usize,
    seed: u64,
) -> Result<BenchReport, BenchError> {
    let peds = cfg.crowd.count;
    let beams = cfg.lidar.beams;
    let mut world = World::new(map.clone(), cfg.clone())?;
    let mut dwa = PlannerController::with_params(PlannerKind::Dwa, &cfg.planners);
    // Warm-up (untimed): fills the map's shared pedestrian-route cache, as any
    // long run does after its first episodes.
    map.warm_routes(cfg.crowd.route_radius());
    let (mut t_world, mut t_dwa, mut t_spec, mut t_reset) = (0.0, 0.0, 0.0, 0.0);
    let mut done = 0;
    let mut episode = 0u64;
    let start = Instant::now();
    while done < steps {
        let t0 = Instant::now();
        let spec = EpisodeSpec::random(&map, seed + episode, peds, cfg.robot.radius)?;
        let t1 = Instant::now();
        episode += 1;
        let mut obs = world.reset(&spec)?;
        t_spec += (t1 - t0).as_secs_f64();
        t_reset += t1.elapsed().as_secs_f64();
        while done < steps {
            let t0 = Instant::now();
            let cmd = dwa.act(&world, &obs, crate::Twist::ZERO);
            let t1 = Instant::now();
            let r = world.step(cmd)?;
            obs = world.observation();
            let t2 = Instant::now();
            t_dwa += (t1 - t0).as_secs_f64();
            t_world += (t2 - t1).as_secs_f64();
            done += 1;
            if r.outcome != Outcome::Running {
                break;
            }
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let dwa_episodes = episode;
    // DWA driving as move_base runs it: at the controller frequency, the
    // local costmap at its update frequency, within each control step.
    let rate_steps = steps.div_ceil(4);
    let mut done = 0;
    let start_rate = Instant::now();
    while done < rate_steps {
        let spec = EpisodeSpec::random(&map, seed + episode, peds, cfg.robot.radius)?;
        episode += 1;
        world.reset(&spec)?;
        dwa.reset();
        while done < rate_steps {
            let planner = dwa.local_planner().expect("a planner controller");
            let r = world.step_with(Driver::Planner(planner))?;
            done += 1;
            if r.outcome != Outcome::Running {
                break;
            }
        }
    }
    let rate_elapsed = start_rate.elapsed().as_secs_f64();
    let mut teb = vec![bench_teb(&map, &cfg, teb_calls, seed)?];
    if cfg.planners.teb.max_number_classes != 4 {
        let mut four = cfg.clone();
        four.planners.teb.max_number_classes = 4;
        teb.push(bench_teb(&map, &four, teb_calls, seed)?);
    }
    Ok(BenchReport {
        pedestrians: peds,
        beams,
        control_steps: steps,
        control_steps_per_s: steps as f64 / elapsed,
        controller_frequency: cfg.move_base.controller_frequency,
        controller_rate_steps: rate_steps,
        controller_rate_steps_per_s: rate_steps as f64 / rate_elapsed,
        world_step_us: t_world / steps as f64 * 1e6,
        dwa_us: t_dwa / steps as f64 * 1e6,
        episodes: dwa_episodes,
        episode_sample_ms: t_spec / dwa_episodes as f64 * 1e3,
        episode_reset_ms: t_reset / dwa_episodes as f64 * 1e3,
        teb,
    })
}
