//! Throughput figures: control steps per second on one core (LiDAR, pedestrians
//! and the DWA expert once per step, as training queries it; then DWA driving
//! at move_base's controller frequency, as the planner rows run), and the cost
//! of one TEB call.

use crate::eval::{Controller, PlannerController};
use crate::map::Map;
use crate::planner::PlannerKind;
use crate::scenario::EpisodeSpec;
use crate::world::{Driver, Outcome, World, WorldConfig};
use serde::Serialize;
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
    pub teb_calls: usize,
    pub teb_mean_ms: f64,
    pub teb_p50_ms: f64,
    pub teb_p99_ms: f64,
    pub teb_max_ms: f64,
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
    let mut teb = PlannerKind::Teb.build_with(&cfg.planners);
    let mut times = Vec::with_capacity(teb_calls);
    let mut episode = 0u64;
    while times.len() < teb_calls {
        let spec = EpisodeSpec::random(&map, seed + 1000 + episode, peds, cfg.robot.radius)?;
        episode += 1;
        world.reset(&spec)?;
        teb.reset();
        while times.len() < teb_calls {
            let t0 = Instant::now();
            let out = teb.plan(&world.planner_input());
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            let r = world.step(out.cmd)?;
            if r.outcome != Outcome::Running {
                break;
            }
        }
    }
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    times.sort_by(f64::total_cmp);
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
        teb_calls,
        teb_mean_ms: mean,
        teb_p50_ms: stats::quantile_sorted(&times, 0.5),
        teb_p99_ms: stats::quantile_sorted(&times, 0.99),
        teb_max_ms: times.last().copied().unwrap_or(f64::NAN),
    })
}
