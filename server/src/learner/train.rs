//! Training: a collector thread steps the simulator (the expert planner in every
//! state, the behaviour policy with its exploration noise) while the learner
//! thread updates once per environment step. The two meet in a bounded channel.
//! The simulator needs ~2 ms of a core per step; the learner's critic step runs
//! on two batch halves in two threads, so it uses both cores between steps.
//!
//! Determinism: the collector uses the actor of update `k * sync_every` from
//! environment step `warmup + policy_lag + k * sync_every` on, waiting for it if
//! the learner is late, so a run is repeatable whatever the thread timing.

use super::agent::{Td3Oe, Td3OeConfig, UpdateStats};
use super::nets::{NetConfig, pool_observation};
use super::replay::{ReplayBuffer, Transition};
use super::residual::{ResidualConfig, ResidualSac, ResidualStats};
use candle_core::Tensor;
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};
use serde::{Deserialize, Serialize};
use sim_worker::map::Map;
use sim_worker::planner::applr::{applr_high, applr_low, dwa_params_from};
use sim_worker::planner::{Dwa, LocalPlanner, PlannerKind};
use sim_worker::robot::Twist;
use sim_worker::scenario::EpisodeSpec;
use sim_worker::world::{Outcome, World, WorldConfig};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender};
use std::time::Instant;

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
    /// TD3 choosing DWA's parameters every step.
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
}

/// Everything a training run reads (a `--config` TOML may set any of it).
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

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Learner(#[from] super::agent::LearnerError),
    #[error(transparent)]
    Checkpoint(#[from] super::checkpoint::CheckpointError),
    #[error(transparent)]
    Replay(#[from] super::replay::ReplayError),
    #[error(transparent)]
    Export(#[from] super::export::ExportError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the simulator thread stopped: {0}")]
    Collector(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl TrainConfig {
    /// The network layout this method trains (APPLR's actor outputs the 8 DWA parameters).
    pub fn net_for(&self, method: Method) -> NetConfig {
        let mut net = self.net.clone();
        if method == Method::Applr {
            net.action_low = applr_low();
            net.action_high = applr_high();
        } else {
            let r = &self.world.robot;
            net.action_low = vec![r.min_v as f32, -r.max_w as f32];
            net.action_high = vec![r.max_v as f32, r.max_w as f32];
        }
        net
    }

    pub fn td3_for(&self, method: Method) -> Td3OeConfig {
        Td3OeConfig {
            expert_term: method == Method::Td3oe,
            ..self.td3.clone()
        }
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        self.td3.validate()?;
        self.net.validate().map_err(TrainError::Config)?;
        self.world
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))?;
        let (n, w) = (&self.net, &self.world);
        if n.beams != w.lidar.beams
            || n.history != w.episode.history
            || (n.max_range as f64 - w.lidar.max_range).abs() > 1e-6
        {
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
        for (name, v) in [
            ("warmup_noise", self.warmup_noise),
            ("exploration_noise", self.exploration_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(TrainError::Config(format!("{name} must be >= 0, got {v}")));
            }
        }
        Ok(())
    }
}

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
    pub fn new(method: Method, cfg: &TrainConfig, seed: u64) -> Result<Learner, TrainError> {
        let net = cfg.net_for(method);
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

    pub fn update(
        &mut self,
        buf: &ReplayBuffer,
        rng: &mut ChaCha8Rng,
    ) -> Result<Update, TrainError> {
        let dev = candle_core::Device::Cpu;
        let batch = match self {
            Learner::Td3(a) => a.cfg.batch,
            Learner::Residual(a) => a.cfg.batch,
        };
        let b = buf.sample(rng, batch, &dev)??;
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
    pub fn snapshot(&self) -> Result<Vec<(String, Tensor)>, TrainError> {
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

/// One environment step as the collector sends it.
pub struct StepMsg {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub expert: [f32; 2],
    pub next_expert: [f32; 2],
    pub reward: f32,
    pub next_obs: Vec<f32>,
    pub done: bool,
    pub episode_end: Option<EpisodeRecord>,
}

/// A finished training episode.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode: u64,
    pub seed: u64,
    pub env_step: u64,
    pub outcome: Outcome,
    pub steps: usize,
    pub episode_return: f64,
    pub collisions: usize,
}

/// Episode seeds of training runs start here, far from the evaluation seeds.
pub const TRAIN_SEED_BASE: u64 = 1_000_000;

struct Collector {
    method: Method,
    cfg: TrainConfig,
    expert_kind: PlannerKind,
    map: Arc<Map>,
    seed: u64,
    start_step: u64,
    start_episode: u64,
    total_steps: u64,
}

impl Collector {
    fn run(
        self,
        tx: SyncSender<StepMsg>,
        weights: Receiver<Vec<(String, Tensor)>>,
        initial: Vec<(String, Tensor)>,
    ) -> Result<(), String> {
        let e = |x: &dyn std::fmt::Display| x.to_string();
        let cfg = &self.cfg;
        let policy = Learner::new(self.method, cfg, 0).map_err(|x| e(&x))?;
        policy.load_snapshot(&initial).map_err(|x| e(&x))?;
        let mut version: u64 = self.start_step.saturating_sub(cfg.warmup_steps) / cfg.sync_every;
        let net = cfg.net_for(self.method);
        let half_span = net.action_half_span();
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0xc011_ec70 ^ self.start_step);
        let mut world = World::new(self.map.clone(), cfg.world.clone()).map_err(|x| e(&x))?;
        let mut expert = self.expert_kind.build_with(&cfg.world.planners);
        let mut applr_dwa = Dwa::new(cfg.world.planners.dwa.clone());
        let robot = cfg.world.robot.clone();
        let mut episode = self.start_episode;
        let mut step = self.start_step;
        let peds = cfg.world.crowd.count;
        'episodes: while step < self.total_steps {
            let ep_seed = TRAIN_SEED_BASE + self.seed * 100_000 + episode;
            episode += 1;
            let spec = match EpisodeSpec::random(&self.map, ep_seed, peds, robot.radius) {
                Ok(s) => s,
                Err(_) => continue,
            };
            let Ok(obs) = world.reset(&spec) else {
                continue;
            };
            expert.reset();
            applr_dwa.reset();
            let mut pooled = pool_observation(&net, &obs.to_vec());
            let mut a_e = expert.plan(&world.planner_input()).cmd;
            let (mut ret, mut len, mut collisions) = (0.0f64, 0usize, 0usize);
            loop {
                if step >= self.total_steps {
                    break 'episodes;
                }
                // Switch to the actor this step is entitled to (see the module doc).
                if step >= cfg.warmup_steps + cfg.policy_lag {
                    let want = (step - cfg.warmup_steps - cfg.policy_lag) / cfg.sync_every;
                    while version < want {
                        let Ok(snap) = weights.recv() else {
                            return Ok(()); // the learner has stopped
                        };
                        version += 1;
                        if version == want {
                            policy.load_snapshot(&snap).map_err(|x| e(&x))?;
                        }
                    }
                }
                let warm = step < cfg.warmup_steps;
                let ae = [a_e.v as f32, a_e.w as f32];
                let (action, cmd) = match self.method {
                    Method::Td3oe | Method::Td3 => {
                        let base = if warm {
                            ae.to_vec()
                        } else {
                            policy.act(&pooled, ae, None).map_err(|x| e(&x))?
                        };
                        let noise = if warm {
                            cfg.warmup_noise
                        } else {
                            cfg.exploration_noise
                        };
                        let a = noisy(&base, noise, &half_span, &net, &mut rng);
                        let cmd = Twist::new(a[0] as f64, a[1] as f64);
                        (a, cmd)
                    }
                    Method::Residual => {
                        let a = if warm {
                            // Noisy expert, kept inside the residual's radius.
                            let rho = cfg.td3.eps_max as f32;
                            let mut a = noisy(&ae, cfg.warmup_noise, &half_span, &net, &mut rng);
                            for i in 0..2 {
                                a[i] = a[i].clamp(ae[i] - rho, ae[i] + rho);
                            }
                            a
                        } else {
                            let xi = [
                                StandardNormal.sample(&mut rng),
                                StandardNormal.sample(&mut rng),
                            ];
                            policy.act(&pooled, ae, Some(xi)).map_err(|x| e(&x))?
                        };
                        let cmd = Twist::new(a[0] as f64, a[1] as f64);
                        (a, cmd)
                    }
                    Method::Applr => {
                        let params = if warm {
                            (0..net.action_dim())
                                .map(|i| rng.random_range(net.action_low[i]..net.action_high[i]))
                                .collect()
                        } else {
                            let p = policy.act(&pooled, ae, None).map_err(|x| e(&x))?;
                            noisy(&p, cfg.exploration_noise, &half_span, &net, &mut rng)
                        };
                        applr_dwa.params = dwa_params_from(&params, &cfg.world.planners.dwa);
                        let cmd = applr_dwa.plan(&world.planner_input()).cmd;
                        (params, cmd)
                    }
                };
                let r = match world.step(robot.clamp(cmd)) {
                    Ok(r) => r,
                    Err(err) => {
                        eprintln!("training episode {ep_seed}: {err}; starting a new one");
                        continue 'episodes;
                    }
                };
                step += 1;
                len += 1;
                ret += r.reward;
                collisions += r.collision as usize;
                let next = world.observation();
                let next_pooled = pool_observation(&net, &next.to_vec());
                let ended = r.done || r.truncated;
                // a_e(s'): the expert's command in the next state (also this
                // episode's last state, which a truncated transition bootstraps from).
                let next_ae = expert.plan(&world.planner_input()).cmd;
                let msg = StepMsg {
                    obs: std::mem::take(&mut pooled),
                    action,
                    expert: ae,
                    next_expert: [next_ae.v as f32, next_ae.w as f32],
                    reward: r.reward as f32,
                    next_obs: next_pooled.clone(),
                    done: r.done,
                    episode_end: ended.then(|| EpisodeRecord {
                        episode: episode - 1,
                        seed: ep_seed,
                        env_step: step,
                        outcome: r.outcome,
                        steps: len,
                        episode_return: ret,
                        collisions,
                    }),
                };
                if tx.send(msg).is_err() {
                    return Ok(());
                }
                if ended {
                    continue 'episodes;
                }
                pooled = next_pooled;
                a_e = next_ae;
            }
        }
        Ok(())
    }
}

/// base + N(0, (frac * a_max)^2), clipped to the action box.
pub fn noisy(
    base: &[f32],
    frac: f64,
    half_span: &[f64],
    net: &NetConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    base.iter()
        .enumerate()
        .map(|(i, b)| {
            let n = if frac > 0.0 {
                Normal::new(0.0, frac * half_span[i])
                    .expect("std >= 0")
                    .sample(rng)
            } else {
                0.0
            };
            ((*b as f64 + n) as f32).clamp(net.action_low[i], net.action_high[i])
        })
        .collect()
}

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

/// Where a run is, for its monitoring record.
pub(crate) struct Progress {
    pub updates: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub elapsed_s: f64,
    pub steps_per_s: f64,
    pub updates_per_s: f64,
}

/// Running means over one monitoring window.
#[derive(Default)]
pub(crate) struct Window {
    n: f64,
    sums: std::collections::BTreeMap<&'static str, f64>,
    maxes: std::collections::BTreeMap<&'static str, f64>,
    counts: std::collections::BTreeMap<&'static str, f64>,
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
    pub(crate) fn record(&mut self, u: &Update) {
        self.n += 1.0;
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
    fn mean(&self, k: &str) -> Option<f64> {
        let c = *self.counts.get(k)?;
        (c > 0.0).then(|| self.sums[k] / c)
    }
    /// One monitoring record (a metrics.jsonl line): the window's means and
    /// maxima, the run's progress, the certificate's constants, and the
    /// episodes that ended in the window as (return, length, reached goal).
    pub(crate) fn record_json(
        &self,
        p: &Progress,
        td3: &Td3OeConfig,
        episodes: &[(f64, f64, bool)],
    ) -> serde_json::Map<String, serde_json::Value> {
        let mut rec = self.to_json();
        rec.insert("updates".into(), p.updates.into());
        rec.insert("env_steps".into(), p.env_steps.into());
        rec.insert("episodes".into(), p.episodes.into());
        rec.insert("elapsed_s".into(), p.elapsed_s.into());
        rec.insert("steps_per_s".into(), p.steps_per_s.into());
        rec.insert("updates_per_s".into(), p.updates_per_s.into());
        rec.insert("eps_max".into(), td3.eps_max.into());
        rec.insert("g_max".into(), td3.g_max.into());
        rec.insert("lambda0".into(), td3.lambda0().into());
        if !episodes.is_empty() {
            let k = episodes.len() as f64;
            let mean =
                |f: &dyn Fn(&(f64, f64, bool)) -> f64| episodes.iter().map(f).sum::<f64>() / k;
            rec.insert("episode_return".into(), mean(&|e| e.0).into());
            rec.insert("episode_length".into(), mean(&|e| e.1).into());
            rec.insert("reached".into(), mean(&|e| e.2 as u8 as f64).into());
            rec.insert("window_episodes".into(), episodes.len().into());
        }
        rec
    }

    fn to_json(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        for k in self.sums.keys() {
            if let Some(v) = self.mean(k) {
                m.insert(k.to_string(), v.into());
            }
        }
        for (k, v) in &self.maxes {
            m.insert(k.to_string(), (*v).into());
        }
        m
    }
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub method: Method,
    pub expert: PlannerKind,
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
}

/// Run (or resume) a training run; writes config.toml, metrics.jsonl,
/// episodes.jsonl, checkpoint/, replay.bin, model.onnx and summary.json to `out`.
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
    if method == Method::Applr && expert != PlannerKind::Dwa {
        return Err(TrainError::Config(
            "APPLR tunes DWA's parameters: use --expert dwa".into(),
        ));
    }
    std::fs::create_dir_all(&out).map_err(io_err(&out))?;
    let ckpt_dir = out.join("checkpoint");
    let replay_path = out.join("replay.bin");
    let net = cfg.net_for(method);

    let (mut learner, mut buf, start_step, start_episode) = if resume && ckpt_dir.exists() {
        let (learner, extra) = if method == Method::Residual {
            let (agent, extra) = ResidualSac::load_checkpoint(&ckpt_dir, Some(&net))?;
            (Learner::Residual(Box::new(agent)), extra)
        } else {
            let (agent, extra) = Td3Oe::load_checkpoint(&ckpt_dir, Some(&net))?;
            (Learner::Td3(Box::new(agent)), extra)
        };
        let buf = ReplayBuffer::load(&replay_path, net.pooled_dim(), net.action_dim())?;
        let s = extra.get("env_steps").and_then(|v| v.as_u64()).unwrap_or(0);
        let ep = extra.get("episodes").and_then(|v| v.as_u64()).unwrap_or(0);
        (learner, buf, s, ep)
    } else {
        (
            Learner::new(method, &cfg, seed)?,
            ReplayBuffer::new(net.pooled_dim(), net.action_dim(), cfg.buffer),
            0,
            0,
        )
    };
    let text = toml::to_string(&cfg).map_err(|e| TrainError::Config(e.to_string()))?;
    std::fs::write(out.join("config.toml"), text).map_err(io_err(&out))?;
    if !(resume && out.join(crate::runs::RUN_MANIFEST).exists()) {
        crate::runs::RunManifest {
            method: method.name().into(),
            expert: expert.name().into(),
            seed,
            target: steps,
            source: "in-process".into(),
            created_ms: crate::runs::now_ms(),
        }
        .write(&out)
        .map_err(io_err(&out))?;
    }
    let open_append = |name: &str| -> Result<std::fs::File, TrainError> {
        let p = out.join(name);
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .map_err(io_err(&p))
    };
    let mut metrics = open_append("metrics.jsonl")?;
    let mut episodes_log = open_append("episodes.jsonl")?;

    let (tx, rx) = std::sync::mpsc::sync_channel::<StepMsg>(256);
    let (wtx, wrx) = std::sync::mpsc::channel();
    let t_routes = Instant::now();
    warm_pedestrian_routes(&map, &cfg.world);
    let routes_s = t_routes.elapsed().as_secs_f64();
    let collector = Collector {
        method,
        cfg: cfg.clone(),
        expert_kind: expert,
        map,
        seed,
        start_step,
        start_episode,
        total_steps: steps,
    };
    let initial = learner.snapshot()?;
    let handle = std::thread::Builder::new()
        .name("collector".into())
        .spawn(move || collector.run(tx, wrx, initial))
        .map_err(io_err(&out))?;

    let start_updates = learner.updates();
    let mut sample_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a3b_1e00_u64.wrapping_add(start_step));
    let t0 = Instant::now();
    let mut env_steps = start_step;
    let mut episodes = start_episode;
    let mut window = Window::default();
    let mut recent: Vec<EpisodeRecord> = Vec::new();
    let mut last_log = Instant::now();
    let (mut steps_at_log, mut updates_at_log) = (env_steps, learner.updates());
    let mut status = String::new();
    while env_steps < steps {
        let Ok(m) = rx.recv() else {
            break;
        };
        buf.push(&Transition {
            obs: &m.obs,
            action: &m.action,
            expert: m.expert,
            next_expert: m.next_expert,
            reward: m.reward,
            next_obs: &m.next_obs,
            done: m.done,
        })?;
        env_steps += 1;
        if let Some(ep) = m.episode_end {
            episodes += 1;
            let line = serde_json::to_string(&ep).expect("episode record serialises");
            writeln!(episodes_log, "{line}").map_err(io_err(&out))?;
            recent.push(ep);
        }
        if env_steps > cfg.warmup_steps && buf.len() >= cfg.td3.batch {
            let u = learner.update(&buf, &mut sample_rng)?;
            window.record(&u);
            let n = learner.updates() as u64;
            if n.is_multiple_of(cfg.sync_every) {
                // A send fails only once the collector has produced its last step.
                let _ = wtx.send(learner.snapshot()?);
            }
            if n.is_multiple_of(cfg.log_every) {
                let dt = last_log.elapsed().as_secs_f64().max(1e-9);
                let episodes_window: Vec<(f64, f64, bool)> = recent
                    .iter()
                    .map(|e| {
                        (
                            e.episode_return,
                            e.steps as f64,
                            e.outcome == Outcome::ReachedGoal,
                        )
                    })
                    .collect();
                let rec = window.record_json(
                    &Progress {
                        updates: n,
                        env_steps,
                        episodes,
                        elapsed_s: t0.elapsed().as_secs_f64(),
                        steps_per_s: (env_steps - steps_at_log) as f64 / dt,
                        updates_per_s: (n - updates_at_log as u64) as f64 / dt,
                    },
                    &cfg.td3,
                    &episodes_window,
                );
                let fmt = |k: &str| {
                    rec.get(k)
                        .and_then(|v| v.as_f64())
                        .map(|v| format!("{v:.3}"))
                        .unwrap_or_else(|| "-".into())
                };
                status = format!(
                    "{:.0} steps/s {:.1} upd/s ret {} lambda~ {} dev {} |gQ| {}",
                    (env_steps - steps_at_log) as f64 / dt,
                    (n - updates_at_log as u64) as f64 / dt,
                    fmt("episode_return"),
                    fmt("lambda_tilde"),
                    fmt("deviation_mean"),
                    fmt("action_grad_mean"),
                );
                let line = serde_json::to_string(&rec).expect("metrics serialise");
                writeln!(metrics, "{line}").map_err(io_err(&out))?;
                window = Window::default();
                recent.clear();
                last_log = Instant::now();
                steps_at_log = env_steps;
                updates_at_log = n as usize;
            }
        }
        if cfg.checkpoint_every > 0
            && env_steps.is_multiple_of(cfg.checkpoint_every)
            && env_steps < steps
        {
            save(&learner, &buf, &ckpt_dir, &replay_path, env_steps, episodes)?;
        }
        progress(env_steps, &status);
    }
    drop(rx);
    drop(wtx);
    match handle.join() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(TrainError::Collector(e)),
        Err(_) => return Err(TrainError::Collector("panicked".into())),
    }
    if env_steps < steps {
        return Err(TrainError::Collector(format!(
            "stopped after {env_steps} of {steps} steps"
        )));
    }
    save(&learner, &buf, &ckpt_dir, &replay_path, env_steps, episodes)?;
    let model = out.join("model.onnx");
    let bytes = learner.export_onnx(method, expert, env_steps)?;
    std::fs::write(&model, bytes).map_err(io_err(&model))?;
    let wall = t0.elapsed().as_secs_f64() + routes_s;
    let done_steps = (env_steps - start_step) as f64;
    let summary = TrainSummary {
        method,
        expert,
        env_steps,
        updates: learner.updates(),
        episodes,
        wall_s: wall,
        steps_per_s: done_steps / wall.max(1e-9),
        // This invocation's updates (a resumed run started from `start_updates`).
        updates_per_s: (learner.updates() - start_updates) as f64 / wall.max(1e-9),
        routes_s,
        model,
    };
    let p = out.join("summary.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&summary).expect("summary serialises"),
    )
    .map_err(io_err(&p))?;
    Ok(summary)
}

/// Every pedestrian route of the map up front, on both cores. The map caches
/// them as episodes ask for them; cold, the early learning phase's collector
/// spent most of its time in these A* searches (6.7% of a training run's
/// samples in `perf`), on the learner's cores. The routes are deterministic, so
/// when they are computed does not change any episode.
fn warm_pedestrian_routes(map: &Map, world: &WorldConfig) {
    // Without a pool the cache fills as episodes need routes, as before.
    if let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(2).build() {
        pool.install(|| map.warm_routes(world.crowd.route_radius()));
    }
}

pub(crate) fn save(
    learner: &Learner,
    buf: &ReplayBuffer,
    ckpt: &Path,
    replay: &Path,
    env_steps: u64,
    episodes: u64,
) -> Result<(), TrainError> {
    let extra = serde_json::json!({ "env_steps": env_steps, "episodes": episodes });
    match learner {
        Learner::Td3(a) => a.save_checkpoint(ckpt, extra)?,
        Learner::Residual(a) => a.save_checkpoint(ckpt, extra)?,
    }
    buf.save(replay)?;
    Ok(())
}
