//! The TD3+OE learner (Algorithm 1) and plain TD3 (the RL baseline: no expert
//! term), over the networks of [`super::nets`].

use super::adam::Adam;
use super::nets::{Actor, Encoders, NetConfig, TwinCritic};
use super::replay::Batch;
use super::td3oe::*;
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// The learner's settings. [`Td3OeConfig::paper`] (the default) is the authors'
/// `utils/TD3_OE.py` and `train.py`; [`Td3OeConfig::tether_v1`] the settings
/// Tether trained with before.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3OeConfig {
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub batch: usize,
    pub gamma: f64,
    pub tau: f64,
    /// Target smoothing noise and its clip, as fractions of a_max (half the action range).
    pub policy_noise: f64,
    pub noise_clip: f64,
    pub policy_delay: usize,
    pub alpha: f64,
    /// The certified radius ||pi - a_e|| <= eps_max (Theorem 1): with g_max and
    /// the imitation term's normalisation it sets lambda0 ([`Td3OeConfig::lambda0`]).
    pub eps_max: f64,
    pub g_max: f64,
    pub beta_gp: f64,
    pub grad_clip: f64,
    /// How the imitation term is normalised (the certificate depends on it).
    pub imitation: Imitation,
    /// Which critics' action-gradients the hinge penalty caps.
    pub penalty_on: PenaltyOn,
    /// false: plain TD3 (no expert term, no cap), the paper's "RL" baseline.
    pub expert_term: bool,
}

/// The imitation term compares (v, w) commands: its d in kappa = 1/d.
const COMMAND_DIM: usize = 2;

impl Td3OeConfig {
    /// The authors' `TD3_OE.py` and `train.py`: their `F.mse_loss` imitation
    /// term, the penalty on Q1 at the buffer's actions, and their
    /// `lambda_0 = 2 * 0.5 / 10 = 0.1`, which under that normalisation certifies
    /// eps_max = 1.0 (the module doc of [`crate::td3oe`]). Target smoothing 0.2
    /// and its clip 0.5 are fractions of a_max, as their `train.py` scales them
    /// by max_action.
    pub fn paper() -> Td3OeConfig {
        Td3OeConfig {
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            batch: 256,
            gamma: 0.95,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            alpha: 2.5,
            eps_max: 1.0,
            g_max: 10.0,
            beta_gp: 1e-2,
            grad_clip: 10.0,
            imitation: Imitation::MeanSquaredError,
            penalty_on: PenaltyOn::Q1,
            expert_term: true,
        }
    }

    /// Tether's settings before the paper preset: Eq. (4) with the squared
    /// norm (lambda0 0.1 certifies 0.5), the penalty on both critics.
    pub fn tether_v1() -> Td3OeConfig {
        Td3OeConfig {
            eps_max: 0.5,
            imitation: Imitation::SquaredNorm,
            penalty_on: PenaltyOn::TwinMean,
            ..Td3OeConfig::paper()
        }
    }
}

impl Default for Td3OeConfig {
    fn default() -> Self {
        Td3OeConfig::paper()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error("invalid learner configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl Td3OeConfig {
    pub fn validate(&self) -> std::result::Result<(), LearnerError> {
        let bad = |m: String| Err(LearnerError::Config(m));
        if !(self.eps_max.is_finite() && self.eps_max > 0.0) {
            return bad(format!("eps_max must be > 0, got {}", self.eps_max));
        }
        if !(self.g_max.is_finite() && self.g_max > 0.0) {
            return bad(format!("g_max must be > 0, got {}", self.g_max));
        }
        if self.batch == 0 || self.policy_delay == 0 {
            return bad("batch and policy_delay must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.tau) {
            return bad(format!(
                "gamma {} must be in [0, 1) and tau {} in [0, 1]",
                self.gamma, self.tau
            ));
        }
        let l0 = self.lambda0();
        if !(l0.is_finite() && l0 > 0.0) {
            return bad(format!(
                "eps_max {} and g_max {} give lambda0 = {l0}: it must be a positive number",
                self.eps_max, self.g_max
            ));
        }
        Ok(())
    }

    /// The cap on lambda that makes eps_max the certified radius under this
    /// imitation term (Eq. 12 generalised, [`crate::td3oe`]).
    pub fn lambda0(&self) -> f64 {
        lambda0(self.eps_max, self.g_max, self.kappa())
    }

    /// The imitation term's per-sample weight of ||pi - a_e||^2.
    pub fn kappa(&self) -> f64 {
        self.imitation.kappa(COMMAND_DIM)
    }
}

/// What one update measured (the certificate's monitoring).
#[derive(Debug, Clone, Default, Serialize)]
pub struct UpdateStats {
    pub critic_loss: f64,
    pub td_loss: f64,
    pub gradient_penalty: f64,
    /// Batch mean and max of the penalised action-gradient norm (`penalty_on`), to compare with g_max.
    pub action_grad_mean: f64,
    pub action_grad_max: f64,
    pub critic_grad_norm: f64,
    /// Set on the delayed actor updates only.
    pub actor: Option<ActorStats>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ActorStats {
    pub actor_loss: f64,
    pub lambda: f64,
    pub lambda_tilde: f64,
    /// ||pi(s) - a_e(s)|| over the batch.
    pub deviation_mean: f64,
    pub deviation_max: f64,
    pub fraction_above_eps_max: f64,
    pub actor_grad_norm: f64,
}

pub struct Td3Oe {
    pub cfg: Td3OeConfig,
    pub net: NetConfig,
    pub vars: VarMap,
    pub target_vars: VarMap,
    pub actor: Actor,
    pub critic: TwinCritic,
    pub actor_target: Actor,
    pub critic_target: TwinCritic,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub updates: usize,
    pub rng: ChaCha8Rng,
    dev: Device,
    low: Tensor,
    high: Tensor,
    noise_clip: Tensor,
    a_max: Vec<f64>,
}

impl Td3Oe {
    pub fn new(
        cfg: Td3OeConfig,
        net: NetConfig,
        seed: u64,
    ) -> std::result::Result<Self, LearnerError> {
        cfg.validate()?;
        net.validate()
            .map_err(|e| LearnerError::Config(e.to_string()))?;
        if cfg.expert_term && net.action_dim() != 2 {
            return Err(LearnerError::Config(format!(
                "the expert term compares (v, w) commands, but the actor has {} outputs",
                net.action_dim()
            )));
        }
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        // Shared: one scan encoder, trained by the critic loss only; the actor
        // reads its features detached (as in SAC-AE/DrQ), which halves the
        // encoder work per update. Separate: the actor's own encoder, trained by
        // the actor's loss, and one per critic (the authors' networks).
        let networks = |vb: VarBuilder| -> Result<(TwinCritic, Actor)> {
            let critic = TwinCritic::new(&net, vb.pp("critic"))?;
            let actor = match net.encoders {
                Encoders::Shared => {
                    Actor::with_encoder(&net, critic.encoder.clone(), vb.pp("actor"))?
                }
                Encoders::Separate => Actor::new(&net, vb.pp("actor"))?,
            };
            Ok((critic, actor))
        };
        let (critic, actor) = networks(vb)?;
        let target_vars = VarMap::new();
        let tb = VarBuilder::from_varmap(&target_vars, DType::F32, &dev);
        let (critic_target, actor_target) = networks(tb)?;
        // candle's CPU initialisers use an unseedable thread RNG: draw the initial
        // weights again from the run's seed so that a run is repeatable.
        seeded_init(&vars, seed)?;
        // Algorithm 1 line 2: targets start as copies.
        copy_vars(&vars, &target_vars, 1.0)?;
        let actor_opt = Adam::new(&vars, "actor.", cfg.actor_lr)?;
        let critic_opt = Adam::new(&vars, "critic.", cfg.critic_lr)?;
        let a_max = net.action_half_span();
        let row = |v: Vec<f32>| Tensor::new(v.as_slice(), &dev)?.unsqueeze(0);
        Ok(Td3Oe {
            low: row(net.action_low.clone())?,
            high: row(net.action_high.clone())?,
            noise_clip: row(a_max.iter().map(|a| (cfg.noise_clip * a) as f32).collect())?,
            a_max,
            cfg,
            net,
            vars,
            target_vars,
            actor,
            critic,
            actor_target,
            critic_target,
            actor_opt,
            critic_opt,
            updates: 0,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0007_d30e),
            dev,
        })
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Gaussian noise [B, A] with per-dimension std `frac * a_max`, from the seeded RNG.
    pub fn noise(&mut self, rows: usize, frac: f64) -> Result<Tensor> {
        let dists: Vec<Normal<f64>> = self
            .a_max
            .iter()
            .map(|a| Normal::new(0.0, (frac * a).max(1e-12)).expect("std > 0"))
            .collect();
        let mut v = Vec::with_capacity(rows * dists.len());
        for _ in 0..rows {
            for d in &dists {
                v.push(d.sample(&mut self.rng) as f32);
            }
        }
        Tensor::from_vec(v, (rows, dists.len()), &self.dev)
    }

    /// The actor's action for one pooled observation (no noise).
    pub fn act_pooled(&self, pooled: &[f32]) -> Result<Vec<f32>> {
        let x = Tensor::from_vec(pooled.to_vec(), (1, pooled.len()), &self.dev)?;
        self.actor.forward_pooled(&x)?.squeeze(0)?.to_vec1()
    }

    /// Algorithm 1 lines 7–9 on rows `start..start + len` of the batch: the
    /// smoothed target action, the TD target, the critic loss with the gradient
    /// penalty, and its gradients. `noise` [B, A] is the whole batch's target
    /// smoothing noise. Every term is a mean over the rows, so the batch's loss and
    /// gradients are the row-weighted sums of its shards' ([`Td3Oe::update`]).
    pub(crate) fn critic_shard(
        &self,
        b: &Batch,
        noise: &Tensor,
        start: usize,
        len: usize,
    ) -> Result<(GradStore, CriticShard)> {
        let rows = |t: &Tensor| t.narrow(0, start, len);
        // Lines 7-8, no gradients. With a shared encoder the target actor reads
        // the target critic's, so the features of s' are computed once for both.
        let next_obs = rows(&b.next_obs)?;
        let f_next = self.critic_target.features_pooled(&next_obs)?;
        let pi_next = self.policy_of(&self.actor_target, &next_obs, &f_next)?;
        let a_next = smoothed_target_action(
            &pi_next,
            &rows(noise)?,
            &self.noise_clip,
            &self.low,
            &self.high,
        )?;
        let (q1n, q2n) = self.critic_target.q(&f_next, &a_next)?;
        let y = td_target(
            &rows(&b.reward)?,
            &rows(&b.done)?,
            &q1n,
            &q2n,
            self.cfg.gamma,
        )?
        .detach();
        // Line 9: the critic loss with the gradient penalty at the buffer actions.
        let f = self.critic.features_pooled(&rows(&b.obs)?)?;
        let e = self.critic.eval_with_gradients(&f, &rows(&b.action)?)?;
        let td = td_loss(&e.q1, &e.q2, &y)?;
        let (gp, norms) = gradient_penalty(
            &e.grad1,
            &e.grad2,
            self.cfg.g_max,
            self.cfg.beta_gp,
            self.cfg.penalty_on,
        )?;
        let loss = critic_loss(&td, &gp)?;
        let grads = loss.backward()?;
        let shard = CriticShard {
            loss: loss.to_scalar::<f32>()? as f64,
            td: td.to_scalar::<f32>()? as f64,
            gp: gp.to_scalar::<f32>()? as f64,
            norms: norms.to_vec1::<f32>()?,
            features: f.detach(),
        };
        Ok((grads, shard))
    }

    /// One TD3+OE update (Algorithm 1, lines 7–12) on a minibatch of pooled transitions.
    ///
    /// The critic step (the encoder's forward and backward, most of an update's
    /// cost) runs on the two halves of the batch in two threads, and their
    /// gradients are summed with weights len/B — the gradient of the batch mean,
    /// up to float rounding (`sharded_critic_gradient_equals_the_full_batch_gradient`).
    /// The halves do not depend on the number of cores, so a run is repeatable.
    pub fn update(&mut self, b: &Batch) -> Result<UpdateStats> {
        let n = b.obs.dim(0)?;
        let noise = self.noise(n, self.cfg.policy_noise)?;
        let shards: Vec<(usize, usize)> = if n >= 2 {
            vec![(0, n / 2), (n / 2, n - n / 2)]
        } else {
            vec![(0, n)]
        };
        let (stores, parts): (Vec<GradStore>, Vec<CriticShard>) =
            on_shards(&shards, |_, start, len| {
                self.critic_shard(b, &noise, start, len)
            })?
            .into_iter()
            .unzip();
        let weights = shard_weights(&shards);
        let grads = merge_gradients(&self.critic_opt, stores, &weights)?;
        let critic_grad_norm = self.critic_opt.step(&grads, self.cfg.grad_clip)?;
        let weighted = |f: fn(&CriticShard) -> f64| -> f64 {
            parts.iter().zip(&weights).map(|(p, w)| w * f(p)).sum()
        };
        let norms_v: Vec<f32> = parts.iter().flat_map(|p| p.norms.iter().copied()).collect();
        let mut stats = UpdateStats {
            critic_loss: weighted(|p| p.loss),
            td_loss: weighted(|p| p.td),
            gradient_penalty: weighted(|p| p.gp),
            action_grad_mean: norms_v.iter().map(|v| *v as f64).sum::<f64>() / n as f64,
            action_grad_max: norms_v.iter().fold(0.0f64, |a, v| a.max(*v as f64)),
            critic_grad_norm,
            actor: None,
        };
        self.updates += 1;

        // Lines 10-12: delayed actor update and soft target update.
        if self.updates.is_multiple_of(self.cfg.policy_delay) {
            let features: Vec<&Tensor> = parts.iter().map(|p| &p.features).collect();
            let (grads, a) = self.actor_gradients(&features, &b.obs, &b.expert, &shards)?;
            let actor_grad_norm = self.actor_opt.step(&grads, self.cfg.grad_clip)?;
            // APPLR's actions are planner parameters: no distance to the expert's command.
            let dev: Vec<f32> = if self.net.action_dim() == 2 {
                (a.pi - &b.expert)?.sqr()?.sum(1)?.sqrt()?.to_vec1()?
            } else {
                vec![f32::NAN; n]
            };
            let eps = self.cfg.eps_max as f32;
            stats.actor = Some(ActorStats {
                actor_loss: a.loss,
                lambda: a.lambda,
                lambda_tilde: a.lambda_tilde,
                deviation_mean: dev.iter().map(|v| *v as f64).sum::<f64>() / n as f64,
                deviation_max: dev.iter().fold(0.0f64, |a, v| a.max(*v as f64)),
                fraction_above_eps_max: dev.iter().filter(|v| **v > eps).count() as f64 / n as f64,
                actor_grad_norm,
            });
            copy_vars(&self.vars, &self.target_vars, self.cfg.tau)?;
        }
        Ok(stats)
    }
}

impl Td3Oe {
    /// pi(s) of `actor` (the online or the target one) for pooled `obs`: with a
    /// shared encoder from `critic_features`, the matching critic's features of
    /// the same rows, already computed; otherwise through the actor's own encoder.
    fn policy_of(&self, actor: &Actor, obs: &Tensor, critic_features: &Tensor) -> Result<Tensor> {
        match self.net.encoders {
            Encoders::Shared => actor.act_from_features(critic_features),
            Encoders::Separate => actor.forward_pooled(obs),
        }
    }

    /// Algorithm 1 line 10: the actor loss (Eq. 4, or TD3's -mean Q1 without the
    /// expert term) and its gradients, on the critic step's shards: `features[i]`
    /// are the critic's detached features of rows `shards[i]` of the batch `obs`.
    /// With a shared encoder the actor reads them; with its own it encodes `obs`.
    /// Q1(s, pi(s)) reads the critic's features computed before this update's
    /// critic step (one Adam step of the encoder earlier; the heads are
    /// current), which saves an encoder pass. lambda needs the whole batch's
    /// mean |Q1(s, pi(s))|, so the shards' forward passes run first, then their
    /// losses and backward passes; the gradients are summed with weights len/B
    /// like the critic's.
    pub(crate) fn actor_gradients(
        &self,
        features: &[&Tensor],
        obs: &Tensor,
        expert: &Tensor,
        shards: &[(usize, usize)],
    ) -> Result<(GradStore, ActorStep)> {
        let n: usize = shards.iter().map(|s| s.1).sum();
        let forward: Vec<(Tensor, Tensor)> = on_shards(shards, |i, start, len| {
            let pi = self.policy_of(&self.actor, &obs.narrow(0, start, len)?, features[i])?; // [len, A]
            let q_pi = self.critic.q1(features[i], &pi)?; // [len, 1]
            Ok((pi, q_pi))
        })?;
        let mut abs_sum = 0.0;
        for (_, q_pi) in &forward {
            abs_sum += q_pi.detach().abs()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let (lambda, lambda_tilde) = if self.cfg.expert_term {
            lambda_from_mean_abs_q(abs_sum / n as f64, self.cfg.alpha, self.cfg.lambda0())
        } else {
            (1.0, 1.0)
        };
        let (stores, losses): (Vec<GradStore>, Vec<f64>) = on_shards(shards, |i, start, len| {
            let (pi, q_pi) = &forward[i];
            let loss = if self.cfg.expert_term {
                actor_loss(
                    q_pi,
                    pi,
                    &expert.narrow(0, start, len)?,
                    lambda_tilde,
                    self.cfg.imitation,
                )?
                .0
            } else {
                q_pi.mean_all()?.neg()?
            };
            Ok((loss.backward()?, loss.to_scalar::<f32>()? as f64))
        })?
        .into_iter()
        .unzip();
        let weights = shard_weights(shards);
        let pi = Tensor::cat(&forward.iter().map(|(p, _)| p).collect::<Vec<_>>(), 0)?;
        Ok((
            merge_gradients(&self.actor_opt, stores, &weights)?,
            ActorStep {
                loss: losses.iter().zip(&weights).map(|(l, w)| l * w).sum(),
                lambda,
                lambda_tilde,
                pi: pi.detach(),
            },
        ))
    }
}

/// The actor step's loss, weights and actions on a batch.
pub(crate) struct ActorStep {
    pub loss: f64,
    pub lambda: f64,
    pub lambda_tilde: f64,
    /// pi(s) [B, A], detached.
    pub pi: Tensor,
}

/// len / B for every shard (start, len) of a batch of B rows: the weights that
/// make the shards' mean losses and gradients the batch's.
fn shard_weights(shards: &[(usize, usize)]) -> Vec<f64> {
    let n: usize = shards.iter().map(|s| s.1).sum();
    shards.iter().map(|s| s.1 as f64 / n as f64).collect()
}

/// `f(i, start, len)` for every shard `i` (rows `start..start + len`), the first
/// on this thread and the others on the learner's shard thread; results in
/// shard order.
///
/// The shard thread lives as long as the process rather than being spawned per
/// call: a fresh thread gets a fresh allocator heap, whose pages the kernel
/// zero-fills again on every update (7% of an update in `perf`). It is a
/// one-thread rayon pool, so candle's kernels called from it see one thread, as
/// on the calling thread with RAYON_NUM_THREADS=1.
fn on_shards<T: Send>(
    shards: &[(usize, usize)],
    f: impl Fn(usize, usize, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    use std::panic::{AssertUnwindSafe, catch_unwind};
    static POOL: std::sync::OnceLock<
        std::result::Result<rayon::ThreadPool, rayon::ThreadPoolBuildError>,
    > = std::sync::OnceLock::new();
    let pool = POOL
        .get_or_init(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(|_| "learner-shard".into())
                .build()
        })
        .as_ref()
        .map_err(|e| candle_core::Error::Msg(format!("learner shard thread: {e}")))?;
    let f = &f;
    // A panicking shard becomes an error of this update, not of the process.
    let guarded = |i: usize, start: usize, len: usize| -> Result<T> {
        catch_unwind(AssertUnwindSafe(|| f(i, start, len)))
            .unwrap_or_else(|_| Err(candle_core::Error::Msg(format!("shard {i} panicked"))))
    };
    let guarded = &guarded;
    let mut rest: Vec<Option<Result<T>>> = (1..shards.len()).map(|_| None).collect();
    let first = pool.in_place_scope(|scope| {
        for (slot, (i, &(start, len))) in rest.iter_mut().zip(shards.iter().enumerate().skip(1)) {
            scope.spawn(move |_| *slot = Some(guarded(i, start, len)));
        }
        guarded(0, shards[0].0, shards[0].1)
    });
    let mut out = vec![first?];
    for r in rest {
        out.push(r.expect("rayon scopes join their jobs")?);
    }
    Ok(out)
}

/// The critic step's result on one shard of a batch.
pub(crate) struct CriticShard {
    /// Shard means of the critic loss, its TD part and its penalty.
    pub loss: f64,
    pub td: f64,
    pub gp: f64,
    /// Per row: 0.5 (||grad_a Q1|| + ||grad_a Q2||).
    pub norms: Vec<f32>,
    /// The critic's features of s [len, F], detached.
    pub features: Tensor,
}

/// sum_i w_i grad_i for every variable `opt` optimises, in a store `opt.step` reads
/// (the first shard's, its entries replaced: candle has no public GradStore::new).
pub(crate) fn merge_gradients(
    opt: &Adam,
    mut stores: Vec<GradStore>,
    weights: &[f64],
) -> Result<GradStore> {
    if stores.len() == 1 {
        return Ok(stores.remove(0));
    }
    let mut merged = Vec::new();
    for (_, var) in &opt.vars {
        let mut sum: Option<Tensor> = None;
        for (g, w) in stores.iter().zip(weights) {
            if let Some(t) = g.get(var) {
                let term = (t.detach() * *w)?;
                sum = Some(match sum {
                    None => term,
                    Some(acc) => (acc + term)?,
                });
            }
        }
        if let Some(t) = sum {
            merged.push((var.as_tensor().clone(), t));
        }
    }
    let mut out = stores.swap_remove(0);
    for (var, g) in merged {
        out.insert(&var, g);
    }
    Ok(out)
}

/// PyTorch's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for every
/// variable (biases use their weight's fan-in), drawn in name order from `seed`.
pub fn seeded_init(vm: &VarMap, seed: u64) -> Result<()> {
    use rand::Rng;
    let data = vm.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let fan_in = if dims.len() >= 2 {
            dims[1..].iter().product::<usize>()
        } else {
            let weight = name.replace("bias", "weight");
            data.get(&weight)
                .map(|w| w.dims()[1..].iter().product::<usize>())
                .unwrap_or(dims[0])
        };
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
        var.set(&Tensor::from_vec(v, dims.as_slice(), var.device())?)?;
    }
    Ok(())
}

/// theta' <- tau theta + (1 - tau) theta', matched by name (Algorithm 1 line 12).
/// The target may hold a subset of the online variables (Residual keeps target
/// critics only); online variables without a target are skipped.
pub fn copy_vars(online: &VarMap, target: &VarMap, tau: f64) -> Result<()> {
    let src = online.data().lock().expect("varmap lock");
    let dst = target.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = src.keys().collect();
    names.sort();
    for name in names {
        let s = &src[name];
        let Some(d) = dst.get(name) else {
            continue;
        };
        let next = if tau >= 1.0 {
            s.as_tensor().copy()?
        } else {
            ((s.as_tensor() * tau)? + (d.as_tensor() * (1.0 - tau))?)?
        };
        d.set(&next)?;
    }
    Ok(())
}
