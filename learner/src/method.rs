//! The trainable methods of Table I and their learners behind one type.

use crate::agent::Td3OeConfig;
use crate::agent::{Td3Oe, UpdateStats};
use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::nets::{CommandBox, Encoders, NetConfig};
use crate::replay::ReplayBuffer;
use crate::residual::{ResidualSac, ResidualStats};
use candle_core::Tensor;
use candle_nn::VarMap;
use planners::PlannerKind;
use planners::applr::{applr_high, applr_low};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The trainable methods of Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// TD3+OE (the paper's RL+OE).
    Td3oe,
    /// TD3 without the expert term (the paper's RL).
    Td3,
    /// Expert plus a bounded squashed-Gaussian residual, SAC-trained (Eq. 7–11).
    Residual,
    /// TD3 choosing the planner's parameters (DWA's or TEB's) every step.
    Applr,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Td3oe => "td3oe",
            Method::Td3 => "td3",
            Method::Residual => "residual",
            Method::Applr => "applr",
        }
    }

    /// The method as the paper's Table I names it.
    pub fn paper_name(self) -> &'static str {
        match self {
            Method::Td3oe => "RL+OE",
            Method::Td3 => "RL (TD3)",
            Method::Residual => "Residual RL",
            Method::Applr => "APPLR",
        }
    }

    /// The method a model card's `method` names, if it is one of these.
    pub fn from_name(name: &str) -> Option<Method> {
        <Method as clap::ValueEnum>::value_variants()
            .iter()
            .copied()
            .find(|m| m.name() == name)
    }
}

/// What a method trains: its networks' layout and its learner's settings.
impl TrainConfig {
    /// The network layout this method trains against `expert` (APPLR's actor
    /// outputs that planner's 8 parameters).
    pub fn net_for(&self, method: Method, expert: PlannerKind) -> NetConfig {
        let mut net = self.net.clone();
        let r = &self.world.robot;
        match (method, net.command_box) {
            (Method::Applr, _) => {
                net.action_low = applr_low(expert);
                net.action_high = applr_high(expert);
            }
            (Method::Td3oe | Method::Td3, CommandBox::Symmetric(m)) => {
                net.action_low = vec![-m, -m];
                net.action_high = vec![m, m];
            }
            _ => {
                net.action_low = vec![r.min_v as f32, -r.max_w as f32];
                net.action_high = vec![r.max_v as f32, r.max_w as f32];
            }
        }
        if method == Method::Residual {
            // The residual's policy reads the critic's features: the baseline
            // keeps one shared encoder (neither the paper nor its reference
            // gives the residual's networks).
            net.encoders = Encoders::Shared;
        }
        net
    }

    pub fn td3_for(&self, method: Method) -> Td3OeConfig {
        Td3OeConfig {
            expert_term: method == Method::Td3oe,
            ..self.td3.clone()
        }
    }
}

/// A parameter snapshot: deep copies of every online variable.
pub type Snapshot = Vec<(String, Tensor)>;

/// The learner of one method.
pub enum Learner {
    Td3(Box<Td3Oe>),
    Residual(Box<ResidualSac>),
}

/// One update's figures, whichever the method.
pub enum Update {
    Td3(UpdateStats),
    Residual(ResidualStats),
}

impl Learner {
    pub fn new(
        method: Method,
        expert: PlannerKind,
        cfg: &TrainConfig,
        seed: u64,
    ) -> Result<Learner, TrainError> {
        let net = cfg.net_for(method, expert);
        Ok(match method {
            Method::Residual => Learner::Residual(Box::new(ResidualSac::new(
                cfg.td3.clone(),
                cfg.residual.clone(),
                net,
                seed,
            )?)),
            _ => Learner::Td3(Box::new(Td3Oe::new(cfg.td3_for(method), net, seed)?)),
        })
    }

    pub fn vars(&self) -> &VarMap {
        match self {
            Learner::Td3(a) => &a.vars,
            Learner::Residual(a) => &a.vars,
        }
    }

    pub fn updates(&self) -> usize {
        match self {
            Learner::Td3(a) => a.updates,
            Learner::Residual(a) => a.updates,
        }
    }

    pub fn batch(&self) -> usize {
        match self {
            Learner::Td3(a) => a.cfg.batch,
            Learner::Residual(a) => a.cfg.batch,
        }
    }

    pub fn update(
        &mut self,
        buf: &ReplayBuffer,
        rng: &mut ChaCha8Rng,
    ) -> Result<Update, TrainError> {
        let dev = candle_core::Device::Cpu;
        let b = buf.sample(rng, self.batch(), &dev)??;
        Ok(match self {
            Learner::Td3(a) => Update::Td3(a.update(&b)?),
            Learner::Residual(a) => Update::Residual(a.update(&b)?),
        })
    }

    /// The policy's action for one pooled observation: the actor's output (TD3
    /// learners), or the composed action a_e + residual (sampled with the standard
    /// normal draw `xi`, or at the mean when None).
    pub fn act(
        &self,
        pooled: &[f32],
        expert: [f32; 2],
        xi: Option<[f32; 2]>,
    ) -> Result<Vec<f32>, TrainError> {
        Ok(match self {
            Learner::Td3(a) => a.act_pooled(pooled)?,
            Learner::Residual(r) => r.act_pooled(pooled, expert, xi)?,
        })
    }

    /// Deep copies of every online variable, for the collector's policy.
    pub fn snapshot(&self) -> Result<Snapshot, TrainError> {
        let data = self.vars().data().lock().expect("varmap lock");
        let mut out = Vec::with_capacity(data.len());
        for (k, v) in data.iter() {
            out.push((k.clone(), v.as_tensor().copy()?));
        }
        Ok(out)
    }

    pub fn load_snapshot(&self, snap: &[(String, Tensor)]) -> Result<(), TrainError> {
        let data = self.vars().data().lock().expect("varmap lock");
        for (k, t) in snap {
            if let Some(v) = data.get(k) {
                v.set(t)?;
            }
        }
        Ok(())
    }

    pub fn export_onnx(
        &self,
        method: Method,
        expert: PlannerKind,
        steps: u64,
    ) -> Result<Vec<u8>, TrainError> {
        Ok(match self {
            Learner::Td3(a) => a.export_onnx(method.name(), expert.name(), steps)?,
            Learner::Residual(a) => a.export_onnx(expert.name(), steps)?,
        })
    }
}

/// Where a checkpointed run had got to.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Resumed {
    pub env_steps: u64,
    pub episodes: u64,
    /// The last transition journal record the checkpoint holds (a hub's
    /// runs; 0: none).
    pub journal: u64,
    /// Updates owed at the checkpoint (a busy hub's loop owes some): a
    /// resumed run does them, keeping one update per transition.
    pub owed: u64,
    /// The transitions each sim worker had sent (distributed runs), so a
    /// resumed run's summary counts over the whole run.
    pub by_worker: std::collections::BTreeMap<String, u64>,
}

impl Learner {
    /// Saves weights, targets, optimiser states, update count and RNG to `dir`,
    /// with the run's progress and the caller's `contents` (the replay buffer).
    pub fn save_checkpoint(
        &self,
        dir: &std::path::Path,
        at: Resumed,
        contents: &crate::checkpoint::Contents<'_>,
    ) -> Result<(), TrainError> {
        let extra = serde_json::json!({
            "env_steps": at.env_steps,
            "episodes": at.episodes,
            "journal": at.journal,
            "owed": at.owed,
            "by_worker": at.by_worker,
        });
        match self {
            Learner::Td3(a) => a.save_checkpoint(dir, extra, contents)?,
            Learner::Residual(a) => a.save_checkpoint(dir, extra, contents)?,
        }
        Ok(())
    }

    /// The learner of `method` as checkpointed in `dir`, and where its run was.
    pub fn load_checkpoint(
        method: Method,
        dir: &std::path::Path,
        net: &crate::nets::NetConfig,
    ) -> Result<(Learner, Resumed), TrainError> {
        let (learner, extra) = if method == Method::Residual {
            let (agent, extra) = ResidualSac::load_checkpoint(dir, Some(net))?;
            (Learner::Residual(Box::new(agent)), extra)
        } else {
            let (agent, extra) = Td3Oe::load_checkpoint(dir, Some(net))?;
            (Learner::Td3(Box::new(agent)), extra)
        };
        let get = |k: &str| extra.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
        // Checkpoints written before the counts were kept have none.
        let by_worker = match extra.get("by_worker") {
            None => Default::default(),
            Some(v) => serde_json::from_value(v.clone()).map_err(|e| {
                crate::checkpoint::CheckpointError::Meta {
                    path: dir.to_path_buf(),
                    message: format!("by_worker: {e}"),
                }
            })?,
        };
        Ok((
            learner,
            Resumed {
                env_steps: get("env_steps"),
                episodes: get("episodes"),
                journal: get("journal"),
                owed: get("owed"),
                by_worker,
            },
        ))
    }
}
