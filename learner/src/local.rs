//! The in-process feed of `server train`: the simulator's one collector on a
//! thread of its own, acting with a copy of the learner's policy, and the
//! learner loop on the caller's thread. They meet in a bounded channel.
//!
//! The simulator needs ~2 ms of a core per step; the learner's critic step runs
//! on two batch halves in two threads, so it uses both cores between steps.
//!
//! Determinism: the collector uses the actor of update `k * sync_every` from
//! environment step `warmup + policy_lag + k * sync_every` on, waiting for it if
//! the learner is late, so a run is repeatable whatever the thread timing.

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::learner_loop::{Arrival, Feed, LoopStatus, Next, PooledTransition};
use crate::method::{Learner, Method, Snapshot};
use crate::nets::{NetConfig, pool_observation};
use crate::run::{EpisodeLine, MetricsRecord};
use planners::PlannerKind;
use planners::applr::TunedPlanner;
use sim_worker::collector::{
    Action, Behaviour, CollectError, Collected, Collector, CollectorConfig, Flow, Noise, Phase,
    Sink, StepState,
};
use sim_worker::map::Map;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, SyncSender};
use std::thread::JoinHandle;

/// A method acting with the collector's copy of the learner's policy.
pub struct LearnerBehaviour {
    method: Method,
    policy: Learner,
    net: NetConfig,
    weights: Receiver<Snapshot>,
    /// The copy in use: the actor of update `version * sync_every`.
    version: u64,
    warmup_steps: u64,
    policy_lag: u64,
    sync_every: u64,
    /// Residual RL's radius: its warm-up actions stay inside it.
    rho: f32,
    /// APPLR's planner, run with the parameters its policy chooses.
    tuned: TunedPlanner,
}

impl LearnerBehaviour {
    pub fn new(
        method: Method,
        expert: PlannerKind,
        cfg: &TrainConfig,
        initial: &Snapshot,
        weights: Receiver<Snapshot>,
        start_step: u64,
    ) -> Result<LearnerBehaviour, TrainError> {
        let policy = Learner::new(method, expert, cfg, 0)?;
        policy.load_snapshot(initial)?;
        Ok(LearnerBehaviour {
            method,
            policy,
            net: cfg.net_for(method, expert),
            weights,
            version: start_step.saturating_sub(cfg.warmup_steps) / cfg.sync_every,
            warmup_steps: cfg.warmup_steps,
            policy_lag: cfg.policy_lag,
            sync_every: cfg.sync_every,
            rho: cfg.residual.rho as f32,
            tuned: TunedPlanner::new(expert, &cfg.world.planners),
        })
    }
}

impl Behaviour for LearnerBehaviour {
    fn prepare(&mut self, step: u64) -> Result<Flow, CollectError> {
        // Switch to the actor this step is entitled to (see the module doc).
        if step >= self.warmup_steps + self.policy_lag {
            let want = (step - self.warmup_steps - self.policy_lag) / self.sync_every;
            while self.version < want {
                let Ok(snap) = self.weights.recv() else {
                    return Ok(Flow::Stop); // the learner has stopped
                };
                self.version += 1;
                if self.version == want {
                    self.policy
                        .load_snapshot(&snap)
                        .map_err(CollectError::behaviour)?;
                }
            }
        }
        Ok(Flow::Continue)
    }

    fn episode_start(&mut self) {
        self.tuned.reset();
    }

    fn act(
        &mut self,
        s: &StepState<'_>,
        phase: Phase,
        noise: &mut Noise,
    ) -> Result<Action, CollectError> {
        let pooled = pool_observation(&self.net, s.observation);
        let ae = [s.expert.v as f32, s.expert.w as f32];
        let act = |xi| {
            self.policy
                .act(&pooled, ae, xi)
                .map_err(CollectError::behaviour)
        };
        Ok(match (self.method, phase) {
            (Method::Td3oe | Method::Td3, Phase::Warmup) => {
                Action::command(noise.gaussian(&ae, phase))
            }
            (Method::Td3oe | Method::Td3, Phase::Explore) => {
                Action::command(noise.gaussian(&act(None)?, phase))
            }
            (Method::Residual, Phase::Warmup) => {
                // The noisy expert, kept inside the residual's radius.
                let mut a = noise.gaussian(&ae, phase);
                for i in 0..2 {
                    a[i] = a[i].clamp(ae[i] - self.rho, ae[i] + self.rho);
                }
                Action {
                    stores_command: false,
                    ..Action::command(a)
                }
            }
            (Method::Residual, Phase::Explore) => {
                let xi = noise.standard_normal();
                // Its log-probability is the residual's: keep it even when
                // the safety layer replaces the command.
                Action {
                    stores_command: false,
                    ..Action::command(act(Some(xi))?)
                }
            }
            (Method::Applr, _) => {
                let params = match phase {
                    Phase::Warmup => noise.uniform(),
                    Phase::Explore => noise.gaussian(&act(None)?, phase),
                };
                Action {
                    command: self.tuned.plan_with(&params, &s.world.planner_input()).cmd,
                    stored: params,
                    stores_command: false,
                }
            }
        })
    }
}

/// Pools each collected transition and sends it to the learner loop.
struct ChannelSink {
    tx: SyncSender<Arrival>,
    net: NetConfig,
}

impl Sink for ChannelSink {
    fn push(&mut self, c: Collected) -> Result<Flow, CollectError> {
        let t = c.transition;
        let episodes = c
            .episode_end
            .map(|e| EpisodeLine {
                worker: None,
                episode: e.episode,
                seed: e.seed,
                env_step: e.step,
                outcome: e.outcome,
                steps: e.steps,
                episode_return: e.episode_return,
                collisions: e.collisions,
                shielded_steps: e.shielded_steps,
            })
            .into_iter()
            .collect();
        let a = Arrival {
            worker: None,
            transitions: vec![PooledTransition::of(&self.net, t)],
            episodes,
            journal: None,
        };
        // A send fails only once the learner has stopped taking steps.
        Ok(if self.tx.send(a).is_ok() {
            Flow::Continue
        } else {
            Flow::Stop
        })
    }
}

/// The collector thread and the learner's ends of its channels.
pub struct LocalFeed<'p> {
    rx: Option<Receiver<Arrival>>,
    weights: Option<Sender<Snapshot>>,
    thread: Option<JoinHandle<Result<(), CollectError>>>,
    progress: &'p mut dyn FnMut(u64, &str),
    status: String,
}

impl<'p> LocalFeed<'p> {
    /// Starts the collector thread from `collector`'s start step; it acts with
    /// `initial` (the learner's weights now) until newer ones are published.
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        method: Method,
        expert: PlannerKind,
        cfg: &TrainConfig,
        map: Arc<Map>,
        collector: CollectorConfig,
        initial: Snapshot,
        progress: &'p mut dyn FnMut(u64, &str),
    ) -> Result<LocalFeed<'p>, TrainError> {
        let net = cfg.net_for(method, expert);
        let (tx, rx) = std::sync::mpsc::sync_channel::<Arrival>(256);
        let (wtx, wrx) = std::sync::mpsc::channel();
        let cfg = cfg.clone();
        let thread = std::thread::Builder::new()
            .name("collector".into())
            .spawn(move || -> Result<(), CollectError> {
                let mut behaviour = LearnerBehaviour::new(
                    method,
                    expert,
                    &cfg,
                    &initial,
                    wrx,
                    collector.start_step,
                )
                .map_err(CollectError::behaviour)?;
                let mut c = Collector::new(
                    map,
                    cfg.world.clone(),
                    expert,
                    collector,
                    net.action_low.clone(),
                    net.action_high.clone(),
                )?;
                c.run(&mut behaviour, &mut ChannelSink { tx, net })?;
                Ok(())
            })
            .map_err(|e| TrainError::Collector(format!("starting the collector thread: {e}")))?;
        Ok(LocalFeed {
            rx: Some(rx),
            weights: Some(wtx),
            thread: Some(thread),
            progress,
            status: String::new(),
        })
    }
}

impl Feed for LocalFeed<'_> {
    fn next(&mut self, _wait: bool) -> Result<Next, TrainError> {
        // Every step is waited for: the run's order does not depend on timing.
        Ok(match self.rx.as_ref().map(|rx| rx.recv()) {
            Some(Ok(a)) => Next::Arrival(a),
            _ => Next::Closed,
        })
    }

    fn publish(&mut self, learner: &Learner, _updates: u64) -> Result<Option<u32>, TrainError> {
        if let Some(w) = &self.weights {
            // A send fails only once the collector has produced its last step.
            let _ = w.send(learner.snapshot()?);
        }
        Ok(None)
    }

    fn progress(&mut self, p: &LoopStatus, record: Option<&MetricsRecord>) {
        if let Some(r) = record {
            let fmt = |v: Option<f64>| v.map_or_else(|| "-".into(), |v| format!("{v:.3}"));
            self.status = format!(
                "{:.0} steps/s {:.1} upd/s ret {} lambda~ {} dev {} |gQ| {}",
                r.steps_per_s,
                r.updates_per_s,
                fmt(r.episode_return),
                fmt(r.get("lambda_tilde")),
                fmt(r.get("deviation_mean")),
                fmt(r.get("action_grad_mean")),
            );
        }
        (self.progress)(p.env_steps, &self.status);
    }

    fn close(&mut self) -> Result<Vec<Arrival>, TrainError> {
        // Unblock the collector whether it waits to send a step or for weights.
        drop(self.rx.take());
        drop(self.weights.take());
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(Ok(()))) | None => Ok(Vec::new()),
            Some(Ok(Err(e))) => Err(TrainError::Collect(e)),
            Some(Err(_)) => Err(TrainError::Collector(
                "the collector thread panicked".into(),
            )),
        }
    }
}
