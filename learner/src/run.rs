//! The run writer: a training run's directory ([`artifacts::RunDir`]) as the
//! learner loop fills it, with typed records.
//!
//! - `config.toml`: the [`TrainConfig`];
//! - `run.json`: the [`RunManifest`];
//! - `metrics.jsonl`: a [`MetricsRecord`] every `log_every` updates: the
//!   window's means and maxima of the update figures, the run's progress, the
//!   certificate's constants, and the episodes that ended in the window;
//! - `episodes.jsonl`: an [`EpisodeLine`] per finished training episode;
//! - `checkpoint/` with its `replay.bin`: learner and replay buffer, replaced together;
//! - `model.onnx` and `summary.json` ([`TrainSummary`]) at the end.

use crate::agent::Td3OeConfig;
use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::method::{Learner, Method, Resumed, Update};
use crate::replay::ReplayBuffer;
use artifacts::atomic::JsonlAppender;
use artifacts::{RunDir, RunManifest, write_atomic, write_json_atomic};
use planners::PlannerKind;
use serde::{Deserialize, Serialize};
use sim_worker::world::Outcome;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// A finished training episode, as episodes.jsonl holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    /// The sim worker that ran it (distributed runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
    pub episode: u64,
    pub seed: u64,
    /// The run's environment steps when it was recorded.
    pub env_step: u64,
    pub outcome: Outcome,
    pub steps: usize,
    pub episode_return: f64,
    pub collisions: usize,
    /// With the safety layer in the loop: the steps in which it replaced
    /// the acting command.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shielded_steps: Option<usize>,
}

/// Where a run is, for its monitoring record.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    pub updates: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub elapsed_s: f64,
    pub steps_per_s: f64,
    pub updates_per_s: f64,
}

/// One metrics.jsonl line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// Window means (losses, lambda, lambda~, deviations, ||grad_a Q||, ...)
    /// and maxima (`*_max`), by name.
    #[serde(flatten)]
    pub window: BTreeMap<String, f64>,
    pub updates: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub elapsed_s: f64,
    pub steps_per_s: f64,
    pub updates_per_s: f64,
    pub eps_max: f64,
    pub g_max: f64,
    pub lambda0: f64,
    /// Over the episodes that ended in the window (absent when none did).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_return: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_length: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reached: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_episodes: Option<usize>,
    /// The newest published actor version (runs that publish versions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_version: Option<u32>,
}

impl MetricsRecord {
    /// A window figure, by name.
    pub fn get(&self, k: &str) -> Option<f64> {
        self.window.get(k).copied()
    }
}

/// The fields of a metrics record that measure the wall clock, not the run:
/// two runs of one seed agree on all the others, bit for bit.
pub const WALL_CLOCK_FIELDS: [&str; 3] = ["elapsed_s", "steps_per_s", "updates_per_s"];

/// A metrics.jsonl as JSON values without their wall-clock fields (to
/// compare runs).
pub fn metrics_without_timing(
    path: &std::path::Path,
) -> Result<Vec<serde_json::Value>, artifacts::FileError> {
    let mut records: Vec<serde_json::Value> = artifacts::read_jsonl(path)?;
    for r in &mut records {
        if let Some(m) = r.as_object_mut() {
            for k in WALL_CLOCK_FIELDS {
                m.remove(k);
            }
        }
    }
    Ok(records)
}

/// Running means and maxima over one monitoring window.
#[derive(Default)]
pub struct Window {
    sums: BTreeMap<&'static str, f64>,
    maxes: BTreeMap<&'static str, f64>,
    counts: BTreeMap<&'static str, f64>,
}

impl Window {
    fn add(&mut self, k: &'static str, v: f64) {
        if v.is_finite() {
            *self.sums.entry(k).or_default() += v;
            *self.counts.entry(k).or_default() += 1.0;
        }
    }

    fn max(&mut self, k: &'static str, v: f64) {
        if v.is_finite() {
            let e = self.maxes.entry(k).or_insert(f64::NEG_INFINITY);
            *e = e.max(v);
        }
    }

    pub fn record(&mut self, u: &Update) {
        match u {
            Update::Td3(s) => {
                self.add("critic_loss", s.critic_loss);
                self.add("td_loss", s.td_loss);
                self.add("gradient_penalty", s.gradient_penalty);
                self.add("action_grad_mean", s.action_grad_mean);
                self.max("action_grad_max", s.action_grad_max);
                self.add("critic_grad_norm", s.critic_grad_norm);
                if let Some(a) = &s.actor {
                    self.add("actor_loss", a.actor_loss);
                    self.add("lambda", a.lambda);
                    self.add("lambda_tilde", a.lambda_tilde);
                    self.add("deviation_mean", a.deviation_mean);
                    self.max("deviation_max", a.deviation_max);
                    self.add("fraction_above_eps_max", a.fraction_above_eps_max);
                }
            }
            Update::Residual(s) => {
                self.add("critic_loss", s.critic_loss);
                self.add("actor_loss", s.actor_loss);
                self.add("temperature", s.temperature);
                self.add("entropy", s.entropy);
                self.add("deviation_mean", s.deviation_mean);
                self.max("deviation_max", s.deviation_max);
                self.max("deviation_inf_max", s.deviation_inf_max);
                self.add("fraction_above_eps_max", s.fraction_above_eps_max);
                self.add("critic_grad_norm", s.critic_grad_norm);
            }
        }
    }

    /// The monitoring record of this window.
    pub fn close(
        &self,
        p: &Progress,
        td3: &Td3OeConfig,
        episodes: &[EpisodeLine],
        actor_version: Option<u32>,
    ) -> MetricsRecord {
        let mut window = BTreeMap::new();
        for (k, s) in &self.sums {
            let c = self.counts[k];
            if c > 0.0 {
                window.insert(k.to_string(), s / c);
            }
        }
        for (k, v) in &self.maxes {
            window.insert(k.to_string(), *v);
        }
        let k = episodes.len() as f64;
        let mean = |f: &dyn Fn(&EpisodeLine) -> f64| {
            (!episodes.is_empty()).then(|| episodes.iter().map(f).sum::<f64>() / k)
        };
        MetricsRecord {
            window,
            updates: p.updates,
            env_steps: p.env_steps,
            episodes: p.episodes,
            elapsed_s: p.elapsed_s,
            steps_per_s: p.steps_per_s,
            updates_per_s: p.updates_per_s,
            eps_max: td3.eps_max,
            g_max: td3.g_max,
            lambda0: td3.lambda0(),
            episode_return: mean(&|e| e.episode_return),
            episode_length: mean(&|e| e.steps as f64),
            reached: mean(&|e| (e.outcome == Outcome::ReachedGoal) as u8 as f64),
            window_episodes: (!episodes.is_empty()).then_some(episodes.len()),
            actor_version,
        }
    }
}

/// What a finished run reports (summary.json).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSummary {
    /// The run's name (distributed runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
    pub method: Method,
    pub expert: PlannerKind,
    /// The run's seed (absent from summaries written before it was kept):
    /// what an evaluation of the exported model reads as its training seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    pub env_steps: u64,
    pub updates: usize,
    pub episodes: u64,
    pub wall_s: f64,
    pub steps_per_s: f64,
    pub updates_per_s: f64,
    /// Of wall_s, the time spent computing the pedestrian routes up front.
    #[serde(default)]
    pub routes_s: f64,
    pub model: PathBuf,
    /// Actor versions published (distributed runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_versions: Option<u32>,
    /// Transitions each sim worker contributed (distributed runs).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub transitions_by_worker: BTreeMap<String, u64>,
}

/// A run directory being written.
pub struct RunWriter {
    pub dir: RunDir,
    metrics: JsonlAppender,
    episodes: JsonlAppender,
}

impl RunWriter {
    /// Opens `dir` for a run: writes `config.toml`, and `run.json` unless a
    /// resumed run already has one; metrics and episodes are appended to.
    pub fn open(
        dir: RunDir,
        cfg: &TrainConfig,
        manifest: &RunManifest,
        resume: bool,
    ) -> Result<RunWriter, TrainError> {
        std::fs::create_dir_all(&dir.path).map_err(artifacts::FileError::io(&dir.path))?;
        let text = toml::to_string(cfg).map_err(|e| TrainError::Config(e.to_string()))?;
        write_atomic(&dir.config(), text.as_bytes())?;
        if !(resume && dir.manifest().exists()) {
            dir.write_manifest(manifest)?;
        }
        Ok(RunWriter {
            metrics: JsonlAppender::open(&dir.metrics())?,
            episodes: JsonlAppender::open(&dir.episodes())?,
            dir,
        })
    }

    pub fn metrics(&mut self, r: &MetricsRecord) -> Result<(), TrainError> {
        Ok(self.metrics.append(r)?)
    }

    pub fn episode(&mut self, e: &EpisodeLine) -> Result<(), TrainError> {
        Ok(self.episodes.append(e)?)
    }

    /// Learner and replay buffer, as far as the run has got: one directory,
    /// replaced at once, so a kill never pairs a learner with another
    /// moment's buffer.
    pub fn checkpoint(
        &self,
        learner: &Learner,
        buffer: &ReplayBuffer,
        at: Resumed,
    ) -> Result<(), TrainError> {
        learner.save_checkpoint(&self.dir.checkpoint(), at, &|tmp| {
            Ok(buffer.save(&tmp.join(RunDir::REPLAY))?)
        })
    }

    /// The exported actor; returns its path.
    pub fn model(&self, onnx: &[u8]) -> Result<PathBuf, TrainError> {
        let p = self.dir.model();
        write_atomic(&p, onnx)?;
        Ok(p)
    }

    pub fn summary(&self, s: &TrainSummary) -> Result<(), TrainError> {
        Ok(write_json_atomic(&self.dir.summary(), s)?)
    }
}
