//! The one learner loop (Algorithm 1's update schedule) for every way
//! transitions arrive: `server train`'s in-process collector and a hub fed by
//! sim workers over zenoh differ only in their [`Feed`].
//!
//! - Each transition pushed after the warm-up, with a batch in the buffer,
//!   owes one update (the update-to-data ratio 1 of Algorithm 1).
//! - The loop takes arrivals while it owes fewer than `max_owed` updates
//!   (waiting for one when it owes none) and does one update per iteration:
//!   with `max_owed = 1` every step is followed by its update before the next
//!   step is taken, which makes an in-process run repeatable; a hub allows
//!   more, and the feed's bounded queue pushes back on the workers.
//! - Every `publish_every` updates the feed publishes the actor (weights for
//!   the collector, an ONNX version for sim workers); every `log_every` a
//!   [`MetricsRecord`] is written; every `checkpoint_every` environment steps
//!   learner and replay buffer are saved, with the updates still owed and the
//!   last journal record they hold, and the feed is told
//!   ([`Feed::checkpointed`]); a hub also checkpoints every
//!   `checkpoint_interval`. A busy hub always owes some updates, so a
//!   checkpoint does not wait for none: the resumed run does them.
//! - The budget is environment steps (local runs) or updates (a hub); at the
//!   end the feed is closed, whatever it still holds is stored (not trained
//!   on), then checkpoint, model and summary are written.

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::method::{Learner, Method, Resumed};
use crate::nets::{NetConfig, pool_observation};
use crate::replay::{ReplayBuffer, Transition};
use crate::run::{EpisodeLine, MetricsRecord, Progress, RunWriter, TrainSummary, Window};
use planners::PlannerKind;
use protocol::WireTransition;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::time::Instant;

/// One transition with its observations pooled (the replay buffer's form).
#[derive(Debug, Clone, PartialEq)]
pub struct PooledTransition {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub expert: [f32; 2],
    pub next_expert: [f32; 2],
    pub reward: f32,
    pub next_obs: Vec<f32>,
    pub done: bool,
}

impl PooledTransition {
    /// A transition as the collector makes it (or a worker sends it), with its
    /// observations pooled for these networks. A time limit is not a terminal
    /// state: a truncated transition bootstraps (done stays false).
    pub fn of(net: &NetConfig, t: WireTransition) -> PooledTransition {
        PooledTransition {
            obs: pool_observation(net, &t.observation),
            action: t.action,
            expert: t.expert,
            next_expert: t.next_expert,
            reward: t.reward,
            next_obs: pool_observation(net, &t.next_observation),
            done: t.done,
        }
    }
}

/// What a feed delivers at once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Arrival {
    /// The sim worker and the actor version it acted with (distributed runs).
    pub worker: Option<(String, u32)>,
    pub transitions: Vec<PooledTransition>,
    /// Episodes that ended with these transitions (their `env_step` is set
    /// by the loop).
    pub episodes: Vec<EpisodeLine>,
    /// The feed's journal record of these transitions (a hub journals every
    /// batch it acknowledges; records arrive in journal order).
    pub journal: Option<u64>,
}

/// The feed's answer to "anything new?".
pub enum Next {
    Arrival(Arrival),
    /// Nothing yet.
    Idle,
    /// The source has ended: no more will come.
    Closed,
}

/// Where transitions come from and where new actors go.
pub trait Feed {
    /// The next arrival; `wait`: nothing is owed, so block a while for one.
    fn next(&mut self, wait: bool) -> Result<Next, TrainError>;
    /// Publish the actor after `updates` updates; the version number, for
    /// feeds that number what they publish.
    fn publish(&mut self, learner: &Learner, updates: u64) -> Result<Option<u32>, TrainError>;
    /// After every iteration: where the run is, and the record just written.
    fn progress(&mut self, _p: &LoopStatus, _record: Option<&MetricsRecord>) {}
    /// Whether the run must stop before its budget (the server stopping).
    fn stop_requested(&self) -> bool {
        false
    }
    /// No more arrivals will be taken: what was accepted but not yet taken,
    /// to be stored; and the source's end (a collector thread's error).
    fn close(&mut self) -> Result<Vec<Arrival>, TrainError>;
    /// A checkpoint now holds every arrival up to journal record `journal`.
    fn checkpointed(&mut self, _journal: u64) -> Result<(), TrainError> {
        Ok(())
    }
}

/// When the loop ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Budget {
    /// After this many environment steps (and their updates).
    EnvSteps(u64),
    /// After this many updates.
    Updates(u64),
}

#[derive(Debug, Clone)]
pub struct LoopConfig {
    pub budget: Budget,
    pub max_owed: u64,
    pub publish_every: u64,
    /// The first actor version's number minus one (None: the feed does not
    /// number versions).
    pub first_version: Option<u32>,
    /// Also checkpoint when this long has passed since the last one (a hub:
    /// a killed server redoes at most this much learning; None: by
    /// transitions only, as a local run, whose results do not depend on it).
    pub checkpoint_interval: Option<std::time::Duration>,
}

/// The loop's state, as feeds see it.
#[derive(Debug, Clone, Default)]
pub struct LoopStatus {
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub buffered: usize,
    pub actor_version: Option<u32>,
    pub by_worker: BTreeMap<String, u64>,
    /// The last journal record stored.
    pub journal: u64,
}

/// What the caller of [`LearnerLoop::run`] provides.
pub struct LearnerLoop<'a> {
    pub method: Method,
    pub expert: PlannerKind,
    pub seed: u64,
    pub cfg: &'a TrainConfig,
    pub learner: Learner,
    pub buffer: ReplayBuffer,
    pub writer: RunWriter,
    /// Where a resumed run starts.
    pub start: Resumed,
    /// The run's name, for its summary (distributed runs).
    pub run: Option<String>,
}

impl LearnerLoop<'_> {
    /// Runs to the budget (or the feed's end, or a stop), then writes the
    /// checkpoint, the model and the summary. `extra_s` is time spent before
    /// (counted in the summary's wall time: the pedestrian routes).
    pub fn run(
        mut self,
        feed: &mut dyn Feed,
        lc: &LoopConfig,
        extra_s: f64,
    ) -> Result<(TrainSummary, LoopStatus), TrainError> {
        let cfg = self.cfg;
        let warmup = cfg.warmup_steps;
        let batch = self.learner.batch();
        let start_updates = self.learner.updates();
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.seed ^ 0x5a3b_1e00_u64.wrapping_add(self.start.env_steps),
        );
        let mut st = LoopStatus {
            env_steps: self.start.env_steps,
            updates: start_updates as u64,
            episodes: self.start.episodes,
            buffered: self.buffer.len(),
            actor_version: lc.first_version,
            by_worker: self.start.by_worker.clone(),
            journal: self.start.journal,
        };
        let mut owed = self.start.owed;
        let mut window = Window::default();
        let mut recent: Vec<EpisodeLine> = Vec::new();
        let every = cfg.checkpoint_every;
        // The first multiple of `every` past where the run starts.
        let next_after = |steps: u64| {
            steps
                .checked_div(every)
                .map_or(u64::MAX, |k| (k + 1) * every)
        };
        let mut next_checkpoint = next_after(st.env_steps);
        let mut last_checkpoint = Instant::now();
        let t0 = Instant::now();
        let mut last_log = Instant::now();
        let (mut steps_at_log, mut updates_at_log) = (st.env_steps, st.updates);
        loop {
            if feed.stop_requested() {
                break;
            }
            let done = match lc.budget {
                Budget::EnvSteps(n) => st.env_steps >= n && owed == 0,
                Budget::Updates(n) => st.updates >= n,
            };
            if done {
                break;
            }
            if owed < lc.max_owed {
                match feed.next(owed == 0)? {
                    Next::Arrival(a) => {
                        owed += self.store(a, &mut st, Some((warmup, batch)), &mut recent)?;
                    }
                    Next::Idle => {}
                    Next::Closed => break,
                }
            }
            let mut record = None;
            if owed > 0 {
                let u = self.learner.update(&self.buffer, &mut rng)?;
                owed -= 1;
                window.record(&u);
                st.updates = self.learner.updates() as u64;
                let n = st.updates;
                if n.is_multiple_of(lc.publish_every)
                    && let Some(v) = feed.publish(&self.learner, n)?
                {
                    st.actor_version = Some(v);
                }
                if n.is_multiple_of(cfg.log_every) {
                    let dt = last_log.elapsed().as_secs_f64().max(1e-9);
                    let rec = window.close(
                        &Progress {
                            updates: n,
                            env_steps: st.env_steps,
                            episodes: st.episodes,
                            elapsed_s: t0.elapsed().as_secs_f64(),
                            steps_per_s: (st.env_steps - steps_at_log) as f64 / dt,
                            updates_per_s: (n - updates_at_log) as f64 / dt,
                        },
                        &cfg.td3,
                        &recent,
                        st.actor_version,
                    );
                    self.writer.metrics(&rec)?;
                    window = Window::default();
                    recent.clear();
                    last_log = Instant::now();
                    (steps_at_log, updates_at_log) = (st.env_steps, n);
                    record = Some(rec);
                }
            }
            let budget_reached = matches!(lc.budget, Budget::EnvSteps(n) if st.env_steps >= n);
            let due = st.env_steps >= next_checkpoint
                || lc
                    .checkpoint_interval
                    .is_some_and(|i| last_checkpoint.elapsed() >= i && st.env_steps > 0);
            if due && !budget_reached {
                self.writer
                    .checkpoint(&self.learner, &self.buffer, self.at(&st, owed))?;
                feed.checkpointed(st.journal)?;
                next_checkpoint = next_after(st.env_steps);
                last_checkpoint = Instant::now();
            }
            st.buffered = self.buffer.len();
            feed.progress(&st, record.as_ref());
        }
        // Keep everything the feed accepted: the saved buffer holds all of it.
        for a in feed.close()? {
            self.store(a, &mut st, None, &mut recent)?;
        }
        st.buffered = self.buffer.len();
        if let Budget::EnvSteps(n) = lc.budget
            && st.env_steps < n
            && !feed.stop_requested()
        {
            return Err(TrainError::Collector(format!(
                "stopped after {} of {n} steps",
                st.env_steps
            )));
        }
        self.writer
            .checkpoint(&self.learner, &self.buffer, self.at(&st, owed))?;
        feed.checkpointed(st.journal)?;
        let onnx = self
            .learner
            .export_onnx(self.method, self.expert, st.env_steps)?;
        let model = self.writer.model(&onnx)?;
        let wall = t0.elapsed().as_secs_f64() + extra_s;
        let summary = TrainSummary {
            run: self.run.clone(),
            method: self.method,
            expert: self.expert,
            seed: Some(self.seed),
            env_steps: st.env_steps,
            updates: self.learner.updates(),
            episodes: st.episodes,
            wall_s: wall,
            steps_per_s: (st.env_steps - self.start.env_steps) as f64 / wall.max(1e-9),
            // This invocation's updates (a resumed run started from `start_updates`).
            updates_per_s: (self.learner.updates() - start_updates) as f64 / wall.max(1e-9),
            routes_s: extra_s,
            model,
            actor_versions: st.actor_version,
            transitions_by_worker: st.by_worker.clone(),
        };
        self.writer.summary(&summary)?;
        Ok((summary, st))
    }

    fn at(&self, st: &LoopStatus, owed: u64) -> Resumed {
        Resumed {
            env_steps: st.env_steps,
            episodes: st.episodes,
            journal: st.journal,
            owed,
            by_worker: st.by_worker.clone(),
        }
    }

    /// Pushes an arrival into the buffer and logs its episodes; returns the
    /// updates it owes (`owing`: warm-up and batch size; None: owes none).
    fn store(
        &mut self,
        a: Arrival,
        st: &mut LoopStatus,
        owing: Option<(u64, usize)>,
        recent: &mut Vec<EpisodeLine>,
    ) -> Result<u64, TrainError> {
        let mut owed = 0;
        for t in &a.transitions {
            self.buffer.push(&Transition {
                obs: &t.obs,
                action: &t.action,
                expert: t.expert,
                next_expert: t.next_expert,
                reward: t.reward,
                next_obs: &t.next_obs,
                done: t.done,
            })?;
            st.env_steps += 1;
            if let Some((warmup, batch)) = owing
                && st.env_steps > warmup
                && self.buffer.len() >= batch
            {
                owed += 1;
            }
        }
        if let Some(j) = a.journal {
            st.journal = st.journal.max(j);
        }
        if let Some((worker, _)) = &a.worker {
            *st.by_worker.entry(worker.clone()).or_default() += a.transitions.len() as u64;
        }
        for mut e in a.episodes {
            st.episodes += 1;
            e.env_step = st.env_steps;
            self.writer.episode(&e)?;
            recent.push(e);
        }
        Ok(owed)
    }
}
