//! The one episode collector of training, for every method and every place
//! transitions are made (the in-process collector of `server train` and a sim
//! worker feeding a hub over zenoh).
//!
//! Per step: the expert plans a_e in the state the behaviour acts in; the
//! [`Behaviour`] returns the action to store and the command to execute; the
//! world steps; the expert plans a_e(s') in the next state (a truncated
//! transition bootstraps from it); the [`Sink`] takes the transition, with the
//! episode's record when it ended.
//!
//! Warm-up and exploration noise live here and nowhere else: a step is a
//! warm-up step while the run is in its first `warmup_steps` or the behaviour
//! has no policy yet (a sim worker before the first actor), and [`Noise`] adds
//! the configured Gaussian to an action, clipped to its box.
//!
//! Determinism: episode `k` of a run with seed `s` is episode seed
//! `TRAIN_SEED_BASE + s * 100_000 + k`, and the noise stream is seeded from the
//! run's seed and its start step, so a run (and a resumed run) is repeatable.

use crate::eval::EpisodeTally;
use crate::map::Map;
use crate::robot::Twist;
use crate::scenario::EpisodeSpec;
use crate::world::{Outcome, SimError, World, WorldConfig};
use planners::{LocalPlanner, PlannerKind};
use protocol::WireTransition;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};
use std::sync::Arc;

/// Episode seeds of training start here, far from the evaluation seeds.
pub const TRAIN_SEED_BASE: u64 = 1_000_000;

/// Episodes a run's seed may use before the next seed's begin.
pub const EPISODES_PER_SEED: u64 = 100_000;

#[derive(Debug, Clone, PartialEq)]
pub struct CollectorConfig {
    /// The run's (or worker's) seed.
    pub seed: u64,
    /// Steps of warm-up actions at the run's start (DESIGN: 5e3).
    pub warmup_steps: u64,
    /// Std of the warm-up noise on the expert's command, as a fraction of a_max.
    pub warmup_noise: f64,
    /// Std of the exploration noise on the policy's action, as a fraction of a_max.
    pub exploration_noise: f64,
    /// Where a resumed run starts (0 and 0 for a new one).
    pub start_step: u64,
    pub start_episode: u64,
    /// The step to stop at (None: when the behaviour or the sink says).
    pub end_step: Option<u64>,
    /// The safety layer between the behaviour and the base (None: off).
    pub shield: Option<certificate::ShieldConfig>,
}

impl CollectorConfig {
    pub fn new(seed: u64) -> CollectorConfig {
        CollectorConfig {
            seed,
            warmup_steps: 0,
            warmup_noise: 0.1,
            exploration_noise: 0.1,
            start_step: 0,
            start_episode: 0,
            end_step: None,
            shield: None,
        }
    }

    pub fn validate(&self) -> Result<(), BadNoise> {
        for (name, value) in [
            ("warmup_noise", self.warmup_noise),
            ("exploration_noise", self.exploration_noise),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(BadNoise { name, value });
            }
        }
        Ok(())
    }

    /// The seed of episode `episode` of this run.
    pub fn episode_seed(&self, episode: u64) -> u64 {
        TRAIN_SEED_BASE + self.seed * EPISODES_PER_SEED + episode
    }
}

/// A noise level that is not a non-negative number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{name} must be >= 0, got {value}")]
pub struct BadNoise {
    pub name: &'static str,
    pub value: f64,
}

/// Which noise an action gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Warm-up: the expert's command (or a random action) with warm-up noise.
    Warmup,
    /// The policy's action with exploration noise.
    Explore,
}

/// The collector's noise: Gaussian with a std that is a fraction of half the
/// action box's width (TD3's a_max), clipped to the box.
pub struct Noise {
    rng: ChaCha8Rng,
    low: Vec<f32>,
    high: Vec<f32>,
    half_span: Vec<f64>,
    warmup: f64,
    exploration: f64,
}

impl Noise {
    pub fn new(
        rng: ChaCha8Rng,
        low: Vec<f32>,
        high: Vec<f32>,
        warmup: f64,
        exploration: f64,
    ) -> Noise {
        let half_span = low
            .iter()
            .zip(&high)
            .map(|(l, h)| (*h as f64 - *l as f64) / 2.0)
            .collect();
        Noise {
            rng,
            low,
            high,
            half_span,
            warmup,
            exploration,
        }
    }

    /// `base` + N(0, (fraction · a_max)²) per dimension, the fraction of this
    /// phase, clipped to the box.
    pub fn gaussian(&mut self, base: &[f32], phase: Phase) -> Vec<f32> {
        let frac = match phase {
            Phase::Warmup => self.warmup,
            Phase::Explore => self.exploration,
        };
        base.iter()
            .enumerate()
            .map(|(i, b)| {
                let n = if frac > 0.0 {
                    Normal::new(0.0, frac * self.half_span[i])
                        .expect("std >= 0")
                        .sample(&mut self.rng)
                } else {
                    0.0
                };
                ((*b as f64 + n) as f32).clamp(self.low[i], self.high[i])
            })
            .collect()
    }

    /// A uniform draw from the box (APPLR's warm-up: random parameters).
    pub fn uniform(&mut self) -> Vec<f32> {
        (0..self.low.len())
            .map(|i| self.rng.random_range(self.low[i]..self.high[i]))
            .collect()
    }

    /// Two standard normal draws (a stochastic policy's reparameterisation).
    pub fn standard_normal(&mut self) -> [f32; 2] {
        [
            StandardNormal.sample(&mut self.rng),
            StandardNormal.sample(&mut self.rng),
        ]
    }
}

/// What a behaviour sees in one step.
pub struct StepState<'a> {
    pub world: &'a World,
    /// The flat observation (protocol's layout).
    pub observation: &'a [f32],
    /// The expert's command in this state.
    pub expert: Twist,
}

/// A behaviour's choice: the action the replay buffer stores (the policy's
/// output space: a command, or APPLR's planner parameters) and the command the
/// robot executes.
#[derive(Debug, Clone, PartialEq)]
pub struct Action {
    pub stored: Vec<f32>,
    pub command: Twist,
    /// The stored action is the command (TD3, TD3+OE): when the safety layer
    /// replaces the command, the replacement is stored, since it is what
    /// produced the reward and the next state.
    pub stores_command: bool,
}

impl Action {
    /// An action in command space, (v, w): the robot executes what is stored.
    pub fn command(a: Vec<f32>) -> Action {
        Action {
            command: Twist::new(a[0] as f64, a[1] as f64),
            stored: a,
            stores_command: true,
        }
    }
}

/// Whether collection goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// The acting part of a method during training.
pub trait Behaviour {
    /// Before step `step` (counted over the whole run, resumed runs too):
    /// take a newer policy if there is one; `Stop` ends the collection.
    fn prepare(&mut self, step: u64) -> Result<Flow, CollectError>;
    /// Whether a policy is there to act with; without one every step is a
    /// warm-up step.
    fn has_policy(&self) -> bool {
        true
    }
    /// A new episode begins (forget per-episode state).
    fn episode_start(&mut self) {}
    fn act(
        &mut self,
        state: &StepState<'_>,
        phase: Phase,
        noise: &mut Noise,
    ) -> Result<Action, CollectError>;
}

/// A finished training episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeEnd {
    /// The run's episode counter (resumed runs continue it).
    pub episode: u64,
    pub seed: u64,
    /// The run's step count at the episode's end.
    pub step: u64,
    pub outcome: Outcome,
    pub steps: usize,
    pub episode_return: f64,
    pub collisions: usize,
    /// With the safety layer on: the steps in which it replaced the command.
    pub shielded_steps: Option<usize>,
    /// % of steps closer to an obstacle than the metrics' threshold.
    pub proximity_pct: f64,
    pub stuck_pct: f64,
}

/// One collected transition (s, a, a_e, r, s', a_e(s'), done = terminal,
/// truncated = time limit), as a sim worker sends it, with the episode's
/// record on its last transition.
#[derive(Debug, Clone, PartialEq)]
pub struct Collected {
    pub transition: WireTransition,
    pub episode_end: Option<EpisodeEnd>,
}

/// Where collected transitions go.
pub trait Sink {
    fn push(&mut self, step: Collected) -> Result<Flow, CollectError>;
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("the behaviour failed: {0}")]
    Behaviour(#[source] BoxError),
    #[error("the transitions' destination failed: {0}")]
    Sink(#[source] BoxError),
}

impl CollectError {
    pub fn behaviour(e: impl Into<BoxError>) -> CollectError {
        CollectError::Behaviour(e.into())
    }
    pub fn sink(e: impl Into<BoxError>) -> CollectError {
        CollectError::Sink(e.into())
    }
}

/// What a collection did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CollectReport {
    /// The run's step count at the end.
    pub step: u64,
    /// Steps and finished episodes of this collection.
    pub steps: u64,
    pub episodes: u64,
}

pub struct Collector {
    map: Arc<Map>,
    world: World,
    expert: Box<dyn LocalPlanner>,
    cfg: CollectorConfig,
    noise: Noise,
}

impl Collector {
    /// `low`/`high`: the box of the stored action (the noise is clipped to it).
    pub fn new(
        map: Arc<Map>,
        world: WorldConfig,
        expert: PlannerKind,
        cfg: CollectorConfig,
        low: Vec<f32>,
        high: Vec<f32>,
    ) -> Result<Collector, SimError> {
        cfg.validate()
            .map_err(|e| SimError::Config(e.to_string()))?;
        if low.len() != high.len()
            || low
                .iter()
                .zip(&high)
                .any(|(l, h)| l.partial_cmp(h) != Some(std::cmp::Ordering::Less))
        {
            return Err(SimError::Config(format!(
                "the action box {low:?}..{high:?} is empty"
            )));
        }
        let expert = expert.build_with(&world.planners);
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xc011_ec70 ^ cfg.start_step);
        let noise = Noise::new(rng, low, high, cfg.warmup_noise, cfg.exploration_noise);
        let mut world = World::new(map.clone(), world)?;
        world.set_shield(cfg.shield)?;
        Ok(Collector {
            map,
            world,
            expert,
            cfg,
            noise,
        })
    }

    /// Runs episodes until the end step, or until the behaviour or the sink
    /// says stop. A step the simulator refuses ends that episode (logged) and
    /// the next one begins; an episode whose start cannot be placed is skipped.
    pub fn run(
        &mut self,
        behaviour: &mut dyn Behaviour,
        sink: &mut dyn Sink,
    ) -> Result<CollectReport, CollectError> {
        let cfg = self.cfg.clone();
        let mut step = cfg.start_step;
        let mut episode = cfg.start_episode;
        let mut report = CollectReport::default();
        let robot = self.world.cfg.robot.clone();
        let pedestrians = self.world.cfg.crowd.count;
        'episodes: loop {
            if cfg.end_step.is_some_and(|e| step >= e) {
                break;
            }
            let seed = cfg.episode_seed(episode);
            episode += 1;
            let Ok(spec) = EpisodeSpec::random(&self.map, seed, pedestrians, robot.radius) else {
                continue;
            };
            let Ok(first) = self.world.reset(&spec) else {
                continue;
            };
            self.expert.reset();
            behaviour.episode_start();
            let mut obs = first.to_vec();
            // The expert as move_base runs it: a_e, and whether it was a valid command.
            let mut a_e = self.world.expert(self.expert.as_mut());
            let mut tally = EpisodeTally::default();
            let mut collisions = 0usize;
            let mut shielded_steps = 0usize;
            loop {
                if cfg.end_step.is_some_and(|e| step >= e) {
                    break 'episodes;
                }
                if behaviour.prepare(step)? == Flow::Stop {
                    break 'episodes;
                }
                let phase = if step < cfg.warmup_steps || !behaviour.has_policy() {
                    Phase::Warmup
                } else {
                    Phase::Explore
                };
                let action = behaviour.act(
                    &StepState {
                        world: &self.world,
                        observation: &obs,
                        expert: a_e.cmd,
                    },
                    phase,
                    &mut self.noise,
                )?;
                let r =
                    match self
                        .world
                        .step_beside(robot.clamp(action.command), Some(a_e.cmd), a_e.ok)
                    {
                        Ok(r) => r,
                        Err(err) => {
                            tracing::warn!("training episode {seed}: {err}; starting a new one");
                            continue 'episodes;
                        }
                    };
                step += 1;
                report.steps += 1;
                collisions += r.collision as usize;
                let mut stored = action.stored;
                shielded_steps += (r.shield.changed() > 0) as usize;
                if action.stores_command && r.command != r.requested {
                    // What the base executed (the layer's command, in the box).
                    stored = vec![r.command.v as f32, r.command.w as f32];
                }
                tally.count(&self.world.cfg.metrics, &r);
                let next = self.world.observation().to_vec();
                let next_ae = self.world.expert(self.expert.as_mut());
                let ended = r.done || r.truncated;
                let flow = sink.push(Collected {
                    transition: WireTransition {
                        observation: std::mem::take(&mut obs),
                        action: stored,
                        expert: [a_e.cmd.v as f32, a_e.cmd.w as f32],
                        next_expert: [next_ae.cmd.v as f32, next_ae.cmd.w as f32],
                        reward: r.reward as f32,
                        next_observation: next.clone(),
                        done: r.done,
                        truncated: r.truncated,
                    },
                    episode_end: ended.then(|| {
                        let shares = tally.shares();
                        EpisodeEnd {
                            episode: episode - 1,
                            seed,
                            step,
                            outcome: r.outcome,
                            steps: tally.steps,
                            episode_return: tally.episode_return,
                            collisions,
                            shielded_steps: self.world.shielded().then_some(shielded_steps),
                            proximity_pct: shares.proximity_pct,
                            stuck_pct: shares.stuck_pct,
                        }
                    }),
                })?;
                report.episodes += ended as u64;
                if flow == Flow::Stop {
                    break 'episodes;
                }
                if ended {
                    continue 'episodes;
                }
                obs = next;
                a_e = next_ae;
            }
        }
        report.step = step;
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_has_the_configured_spread_and_stays_in_the_box() {
        let (low, high) = (vec![-0.2f32, -1.5], vec![1.0f32, 1.5]);
        let half = [0.6, 1.5];
        let rng = ChaCha8Rng::seed_from_u64(3);
        let mut noise = Noise::new(rng, low, high, 1.0, 0.1);
        let base = [0.4f32, 0.0];
        let n = 20000;
        let draws: Vec<Vec<f32>> = (0..n)
            .map(|_| noise.gaussian(&base, Phase::Explore))
            .collect();
        for d in 0..2 {
            let mean = draws.iter().map(|v| v[d] as f64).sum::<f64>() / n as f64;
            let var = draws
                .iter()
                .map(|v| (v[d] as f64 - mean).powi(2))
                .sum::<f64>()
                / n as f64;
            assert!((mean - base[d] as f64).abs() < 0.01, "dim {d}: mean {mean}");
            assert!(
                (var.sqrt() - 0.1 * half[d]).abs() < 0.01 * half[d] + 1e-3,
                "dim {d}: std {} vs {}",
                var.sqrt(),
                0.1 * half[d]
            );
        }
        // The warm-up's larger noise, clipped to the box.
        for _ in 0..100 {
            let edge = noise.gaussian(&[1.0, 1.5], Phase::Warmup);
            assert!(edge[0] <= 1.0 && edge[1] <= 1.5 && edge[0] >= -0.2 && edge[1] >= -1.5);
        }
        let u = noise.uniform();
        assert!((-0.2..1.0).contains(&u[0]) && (-1.5..1.5).contains(&u[1]));
    }

    /// Acts with the expert's command and records the phase of every step.
    struct Recorder {
        phases: Vec<Phase>,
        policy_from: u64,
        step: u64,
        episodes: usize,
    }

    impl Behaviour for Recorder {
        fn prepare(&mut self, step: u64) -> Result<Flow, CollectError> {
            self.step = step;
            Ok(Flow::Continue)
        }
        fn has_policy(&self) -> bool {
            self.step >= self.policy_from
        }
        fn episode_start(&mut self) {
            self.episodes += 1;
        }
        fn act(
            &mut self,
            s: &StepState<'_>,
            phase: Phase,
            _noise: &mut Noise,
        ) -> Result<Action, CollectError> {
            self.phases.push(phase);
            Ok(Action::command(vec![s.expert.v as f32, s.expert.w as f32]))
        }
    }

    #[derive(Default)]
    struct Keep(Vec<Collected>);

    impl Sink for Keep {
        fn push(&mut self, step: Collected) -> Result<Flow, CollectError> {
            self.0.push(step);
            Ok(Flow::Continue)
        }
    }

    fn collect(warmup: u64, policy_from: u64, end: u64) -> (Recorder, Keep, CollectReport) {
        let map = Arc::new(Map::hospital());
        let mut world = WorldConfig::default();
        world.crowd.count = 2;
        world.episode.max_steps = 12;
        let cfg = CollectorConfig {
            warmup_steps: warmup,
            end_step: Some(end),
            ..CollectorConfig::new(9)
        };
        let mut c = Collector::new(
            map,
            world,
            PlannerKind::Dwa,
            cfg,
            vec![-0.2, -1.5],
            vec![1.0, 1.5],
        )
        .unwrap();
        let mut b = Recorder {
            phases: Vec::new(),
            policy_from,
            step: 0,
            episodes: 0,
        };
        let mut sink = Keep::default();
        let report = c.run(&mut b, &mut sink).unwrap();
        (b, sink, report)
    }

    #[test]
    fn warm_up_lasts_its_steps_and_until_a_policy_is_there() {
        let (b, _, r) = collect(10, 0, 30);
        assert_eq!((r.step, r.steps), (30, 30));
        assert!(b.phases[..10].iter().all(|p| *p == Phase::Warmup));
        assert!(b.phases[10..].iter().all(|p| *p == Phase::Explore));
        // No warm-up of its own, but no policy before step 20 (a sim worker
        // before the first actor).
        let (b, _, _) = collect(0, 20, 30);
        assert!(b.phases[..20].iter().all(|p| *p == Phase::Warmup));
        assert!(b.phases[20..].iter().all(|p| *p == Phase::Explore));
    }

    #[test]
    fn an_episode_ends_with_its_record_and_a_time_limit_is_not_terminal() {
        let (b, kept, r) = collect(0, 0, 40);
        let ends: Vec<&Collected> = kept.0.iter().filter(|c| c.episode_end.is_some()).collect();
        assert_eq!(r.episodes as usize, ends.len());
        assert!(b.episodes >= ends.len());
        let mut prev_step = 0;
        for e in &ends {
            let rec = e.episode_end.as_ref().unwrap();
            assert!(rec.step > prev_step && rec.steps <= 12);
            prev_step = rec.step;
            if rec.outcome == Outcome::Timeout {
                let t = &e.transition;
                assert!(t.truncated && !t.done, "a time limit bootstraps");
            }
        }
        assert!(
            ends.iter().any(|e| e.transition.truncated),
            "12-step episodes end in timeouts"
        );
        // Each transition's next observation is the following one's observation
        // within an episode.
        for w in kept.0.windows(2) {
            if w[0].episode_end.is_none() {
                let (a, b) = (&w[0].transition, &w[1].transition);
                assert_eq!(a.next_observation, b.observation);
                assert_eq!(a.next_expert, b.expert);
            }
        }
    }
}
