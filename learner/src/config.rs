//! Everything a training run reads (a `--config` TOML may set any of it).

use crate::agent::Td3OeConfig;
use crate::error::TrainError;
use crate::nets::NetConfig;
use crate::residual::ResidualConfig;
use serde::{Deserialize, Serialize};
use sim_worker::collector::CollectorConfig;
use sim_worker::world::WorldConfig;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Environment steps of noisy expert actions before the policy acts (DESIGN: 5e3).
    pub warmup_steps: u64,
    /// Std of the warm-up noise on the expert's command, as a fraction of a_max.
    pub warmup_noise: f64,
    /// Std of the exploration noise on the actor's action, as a fraction of a_max.
    pub exploration_noise: f64,
    pub buffer: usize,
    /// Updates between the actor copies sent to the collector.
    pub sync_every: u64,
    /// Steps the collector may run ahead of the copy it uses.
    pub policy_lag: u64,
    /// Updates between monitoring records.
    pub log_every: u64,
    /// Environment steps between checkpoints (0: only at the end).
    pub checkpoint_every: u64,
    pub td3: Td3OeConfig,
    pub residual: ResidualConfig,
    pub net: NetConfig,
    pub world: WorldConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            warmup_steps: 5000,
            warmup_noise: 0.1,
            exploration_noise: 0.1,
            buffer: 200_000,
            sync_every: 50,
            policy_lag: 50,
            log_every: 500,
            checkpoint_every: 20_000,
            td3: Td3OeConfig::default(),
            residual: ResidualConfig::default(),
            net: NetConfig::default(),
            world: WorldConfig::default(),
        }
    }
}

impl TrainConfig {
    /// The collector of a run with this seed, from `start_step` and
    /// `start_episode` to `end_step`.
    pub fn collector(
        &self,
        seed: u64,
        start_step: u64,
        start_episode: u64,
        end_step: u64,
    ) -> CollectorConfig {
        CollectorConfig {
            seed,
            warmup_steps: self.warmup_steps,
            warmup_noise: self.warmup_noise,
            exploration_noise: self.exploration_noise,
            start_step,
            start_episode,
            end_step: Some(end_step),
        }
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        self.td3.validate()?;
        self.net
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))?;
        self.world
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))?;
        let (n, w) = (&self.net, &self.world);
        if n.layout() != w.observation_layout() {
            return Err(TrainError::Config(format!(
                "the networks read {} scans of {} beams to {} m, the world produces {} scans of {} beams to {} m",
                n.history,
                n.beams,
                n.max_range,
                w.episode.history,
                w.lidar.beams,
                w.lidar.max_range
            )));
        }
        if self.buffer < self.td3.batch {
            return Err(TrainError::Config(format!(
                "buffer ({}) must hold at least one batch ({})",
                self.buffer, self.td3.batch
            )));
        }
        if self.sync_every == 0 || self.log_every == 0 {
            return Err(TrainError::Config(
                "sync_every and log_every must be at least 1".into(),
            ));
        }
        self.collector(0, 0, 0, 0)
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))
    }
}
