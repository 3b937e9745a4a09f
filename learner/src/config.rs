//! Everything a training run reads (a `--config` TOML may set any of it).
//!
//! A configuration starts from a preset (`preset = "paper"` unless the TOML
//! says otherwise) and every key the TOML gives overrides it:
//!
//! - `paper` (the default): the learner as the authors' `utils/TD3_OE.py` and
//!   `train.py` have it, and the paper where their code is buggy or silent
//!   (exploration noise applied); docs/RESULTS.md lists every setting with its
//!   source. The world is the `paper` world.
//! - `tether-v1`: the learner (and, unless `[world]` names another preset,
//!   the world) Tether trained with before, kept so that its tables and the
//!   goldens can be made again.

use crate::agent::Td3OeConfig;
use crate::error::TrainError;
use crate::nets::NetConfig;
use crate::residual::ResidualConfig;
use serde::{Deserialize, Serialize};
use sim_worker::collector::CollectorConfig;
use sim_worker::config::{Preset, merge, take_preset};
use sim_worker::world::WorldConfig;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "toml::Table")]
pub struct TrainConfig {
    /// The preset the learner's settings started from (informational: every
    /// setting below is explicit).
    pub preset: Preset,
    /// Environment steps of noisy expert actions before the policy acts.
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
    /// The safety layer between the acting policy and the base during
    /// training (`[shield]`; absent: none). The replay buffer then stores the
    /// command the base executed in place of a TD3 or TD3+OE action the
    /// layer replaced ([`sim_worker::collector::Action::stores_command`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield: Option<certificate::ShieldConfig>,
}

impl TrainConfig {
    /// Every setting of a preset.
    pub fn preset(p: Preset) -> TrainConfig {
        match p {
            // train.py: start_timesteps 5e3, expl_noise 0.1 of max_action (applied
            // here: their code draws it and then overwrites the action), a
            // replay buffer of 2e5 (utils/replay_buffer.py).
            Preset::Paper => TrainConfig {
                preset: p,
                warmup_steps: 5000,
                warmup_noise: 0.1,
                exploration_noise: 0.1,
                buffer: 200_000,
                sync_every: 50,
                policy_lag: 50,
                log_every: 500,
                checkpoint_every: 20_000,
                td3: Td3OeConfig::paper(),
                residual: ResidualConfig::default(),
                net: NetConfig::paper(),
                world: WorldConfig::preset(Preset::Paper),
                shield: None,
            },
            Preset::TetherV1 => TrainConfig {
                preset: p,
                td3: Td3OeConfig::tether_v1(),
                net: NetConfig::tether_v1(),
                world: WorldConfig::preset(Preset::TetherV1),
                ..TrainConfig::preset(Preset::Paper)
            },
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig::preset(Preset::Paper)
    }
}

/// The settings as a table gives them, complete (a preset merged under).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Complete {
    preset: Preset,
    warmup_steps: u64,
    warmup_noise: f64,
    exploration_noise: f64,
    buffer: usize,
    sync_every: u64,
    policy_lag: u64,
    log_every: u64,
    checkpoint_every: u64,
    td3: Td3OeConfig,
    residual: ResidualConfig,
    net: NetConfig,
    world: WorldConfig,
    #[serde(default)]
    shield: Option<certificate::ShieldConfig>,
}

impl TryFrom<toml::Table> for TrainConfig {
    type Error = sim_worker::config::ConfigError;

    fn try_from(mut t: toml::Table) -> Result<TrainConfig, Self::Error> {
        let preset = take_preset(&mut t)?;
        // The world follows the learner's preset unless it names its own (a
        // `world` that is not a table is left for deserialisation to refuse).
        let mut world = t
            .remove("world")
            .unwrap_or_else(|| toml::Value::Table(toml::Table::new()));
        if let toml::Value::Table(w) = &mut world
            && !w.contains_key("preset")
        {
            w.insert("preset".into(), toml::Value::String(preset.name().into()));
        }
        let mut base = toml::Table::try_from(TrainConfig::preset(preset))?;
        merge(&mut base, t);
        base.insert("world".into(), world);
        let c: Complete = toml::Value::Table(base).try_into()?;
        Ok(TrainConfig {
            preset: c.preset,
            warmup_steps: c.warmup_steps,
            warmup_noise: c.warmup_noise,
            exploration_noise: c.exploration_noise,
            buffer: c.buffer,
            sync_every: c.sync_every,
            policy_lag: c.policy_lag,
            log_every: c.log_every,
            checkpoint_every: c.checkpoint_every,
            td3: c.td3,
            residual: c.residual,
            net: c.net,
            world: c.world,
            shield: c.shield,
        })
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
            shield: self.shield,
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
