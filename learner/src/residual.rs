//! The Residual RL baseline (paper Eq. 7–11, after its reference [32]): the
//! executed action is the expert's plus a squashed-Gaussian residual of radius
//! rho (the paper's rho = eps_max), trained SAC-style (twin critics on the composed action, an
//! entropy bonus with a learned temperature).
//!
//! | paper | function |
//! |---|---|
//! | Eq. (7) a = clip(pi_E + pi_R) | [`composed_action`] |
//! | Eq. (8)–(9) u ~ N(mu, Sigma), pi_R = rho tanh(u) | [`squashed_residual`] |
//! | log-density of pi_R (tanh change of variables) | [`residual_log_prob`] |
//! | Eq. (10) ||a - pi_E||_inf <= rho | tested in `tests.rs` |
//! | Eq. (11) max E[Q(s, pi_E + pi_R)], with SAC's entropy term | [`residual_actor_loss`] |

use super::adam::Adam;
use super::agent::{LearnerError, Td3OeConfig, copy_vars, seeded_init};
use super::nets::{Encoders, Mlp, NetConfig, TwinCritic};
use super::replay::Batch;
use super::td3oe::td_loss;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// What the residual learner adds to the shared TD3 settings (learning rates,
/// batch, gamma, tau and grad clip come from [`Td3OeConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResidualConfig {
    /// The residual's radius: ||a - pi_E||_inf <= rho (Eq. 10), so the card
    /// certifies ||a - pi_E||_2 <= sqrt(2) rho. 0.5, the eps_max the authors'
    /// code names (their Residual code is not published).
    pub rho: f64,
    pub init_temperature: f64,
    pub temperature_lr: f64,
    /// SAC's target entropy, -|A| by default.
    pub target_entropy: f64,
    pub log_std_min: f64,
    pub log_std_max: f64,
}

impl Default for ResidualConfig {
    fn default() -> Self {
        ResidualConfig {
            rho: 0.5,
            init_temperature: 0.1,
            temperature_lr: 3e-4,
            target_entropy: -2.0,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }
}

/// Eq. (7): a = clip(pi_E(s) + pi_R(s), low, high). expert, residual [B, 2].
pub fn composed_action(
    expert: &Tensor,
    residual: &Tensor,
    low: &Tensor,
    high: &Tensor,
) -> Result<Tensor> {
    (expert + residual)?
        .broadcast_maximum(low)?
        .broadcast_minimum(high)
}

/// Eq. (8)–(9): u = mu + sigma * xi (xi ~ N(0, I) drawn by the caller), and
/// pi_R = rho tanh(u), so ||pi_R||_inf <= rho. Returns (u, pi_R).
pub fn squashed_residual(
    mu: &Tensor,
    log_std: &Tensor,
    xi: &Tensor,
    rho: f64,
) -> Result<(Tensor, Tensor)> {
    let u = (mu + (log_std.exp()? * xi)?)?;
    let r = (u.tanh()? * rho)?;
    Ok((u, r))
}

/// log pi_R(r | s) for r = rho tanh(u), u = mu + sigma xi:
/// sum_i [ log N(u_i; mu_i, sigma_i) - log rho - log(1 - tanh(u_i)^2) ], with
/// log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), exact where tanh saturates
/// in f32. [B, 1].
pub fn residual_log_prob(u: &Tensor, log_std: &Tensor, xi: &Tensor, rho: f64) -> Result<Tensor> {
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let gauss = ((xi.sqr()? * -0.5)? - log_std)?.affine(1.0, -half_log_2pi)?;
    let m2u = u.affine(-2.0, 0.0)?;
    let log_1m_tanh2 =
        ((u.neg()? - softplus(&m2u)?)? + std::f64::consts::LN_2)?.affine(2.0, 0.0)?;
    let jac = log_1m_tanh2.affine(1.0, rho.ln())?;
    (gauss - jac)?.sum_keepdim(1)
}

/// softplus(x) = max(x, 0) + log(1 + exp(-|x|)), stable for large |x|.
fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Eq. (11) as SAC optimises it, minimised: mean(temperature * log pi - min(Q1, Q2)).
pub fn residual_actor_loss(q_min: &Tensor, log_prob: &Tensor, temperature: f64) -> Result<Tensor> {
    ((log_prob * temperature)? - q_min)?.mean_all()
}

/// The residual policy: [features, a_e] -> (mu [B, 2], log_std [B, 2]).
pub struct ResidualActor {
    pub head: Mlp,
    log_std_min: f64,
    log_std_max: f64,
}

impl ResidualActor {
    pub fn new(net: &NetConfig, cfg: &ResidualConfig, vb: VarBuilder) -> Result<Self> {
        Ok(ResidualActor {
            head: Mlp::new(net.feature_dim() + 2, net.hidden, 4, vb.pp("head"))?,
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
        })
    }

    /// features [B, F], expert [B, 2] -> (mu, log_std), log_std squashed into its range.
    pub fn forward(&self, features: &Tensor, expert: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.head.forward(&Tensor::cat(&[features, expert], 1)?)?; // [B, 4]
        let mu = out.narrow(1, 0, 2)?;
        let raw = out.narrow(1, 2, 2)?.tanh()?;
        let (lo, hi) = (self.log_std_min, self.log_std_max);
        let log_std = raw.affine(0.5 * (hi - lo), 0.5 * (hi + lo))?;
        Ok((mu, log_std))
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ResidualStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub temperature: f64,
    /// -mean log pi over the batch.
    pub entropy: f64,
    /// Deterministic (mean) composed action against a_e: 2-norm mean/max, and the
    /// share above rho; the inf-norm max, which Eq. (10) bounds by rho.
    pub deviation_mean: f64,
    pub deviation_max: f64,
    pub fraction_above_eps_max: f64,
    pub deviation_inf_max: f64,
    pub critic_grad_norm: f64,
}

pub struct ResidualSac {
    pub cfg: Td3OeConfig,
    pub rcfg: ResidualConfig,
    pub net: NetConfig,
    pub vars: VarMap,
    pub target_vars: VarMap,
    pub critic: TwinCritic,
    pub critic_target: TwinCritic,
    pub actor: ResidualActor,
    /// [1], shares storage with the variable `temperature.log`.
    pub log_temperature: Tensor,
    pub(crate) actor_opt: Adam,
    pub(crate) critic_opt: Adam,
    pub(crate) temperature_opt: Adam,
    pub updates: usize,
    pub rng: ChaCha8Rng,
    dev: Device,
    low: Tensor,
    high: Tensor,
}

impl ResidualSac {
    pub fn new(
        cfg: Td3OeConfig,
        rcfg: ResidualConfig,
        net: NetConfig,
        seed: u64,
    ) -> std::result::Result<Self, LearnerError> {
        cfg.validate()?;
        net.validate()
            .map_err(|e| LearnerError::Config(e.to_string()))?;
        if net.action_dim() != 2 {
            return Err(LearnerError::Config(
                "the residual policy acts on (v, w) commands".into(),
            ));
        }
        if net.encoders != Encoders::Shared {
            return Err(LearnerError::Config(
                "the residual policy reads the critic's features: it needs net.encoders = \"shared\""
                    .into(),
            ));
        }
        if !(rcfg.rho.is_finite() && rcfg.rho > 0.0) {
            return Err(LearnerError::Config(format!(
                "residual: rho must be > 0, got {}",
                rcfg.rho
            )));
        }
        if !(rcfg.init_temperature > 0.0 && rcfg.log_std_min < rcfg.log_std_max) {
            return Err(LearnerError::Config(format!(
                "residual: init_temperature must be > 0 and log_std_min < log_std_max, got {rcfg:?}"
            )));
        }
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let critic = TwinCritic::new(&net, vb.pp("critic"))?;
        let actor = ResidualActor::new(&net, &rcfg, vb.pp("actor"))?;
        // Shape [1] (not a scalar): seeded_init reads fan-ins from dims[1..].
        let log_temperature = vb.get_with_hints(
            1,
            "temperature.log",
            candle_nn::Init::Const(rcfg.init_temperature.ln()),
        )?;
        let target_vars = VarMap::new();
        let tb = VarBuilder::from_varmap(&target_vars, DType::F32, &dev);
        let critic_target = TwinCritic::new(&net, tb.pp("critic"))?;
        seeded_init(&vars, seed)?;
        // seeded_init draws every variable; put back the ones with a prescribed start.
        vars.data().lock().expect("varmap lock")["temperature.log"]
            .set(&Tensor::new(&[rcfg.init_temperature.ln() as f32], &dev)?)?;
        // Zero-initialised mean (the residual starts as "follow the expert").
        {
            let l3 = &actor.head.l3;
            let w = l3.weight().to_vec2::<f32>()?;
            let mut w2 = w.clone();
            for row in w2.iter_mut().take(2) {
                row.iter_mut().for_each(|x| *x = 0.0);
            }
            let data = vars.data().lock().expect("varmap lock");
            let flat: Vec<f32> = w2.into_iter().flatten().collect();
            data["actor.head.l3.weight"].set(&Tensor::from_vec(flat, l3.weight().dims(), &dev)?)?;
            let mut b = l3.bias().expect("bias").to_vec1::<f32>()?;
            b[0] = 0.0;
            b[1] = 0.0;
            data["actor.head.l3.bias"].set(&Tensor::from_vec(b, 4, &dev)?)?;
        }
        copy_vars(&vars, &target_vars, 1.0)?;
        let actor_opt = Adam::new(&vars, "actor.", cfg.actor_lr)?;
        let critic_opt = Adam::new(&vars, "critic.", cfg.critic_lr)?;
        let temperature_opt = Adam::new(&vars, "temperature.", rcfg.temperature_lr)?;
        let row = |v: &[f32]| Tensor::new(v, &dev)?.unsqueeze(0);
        Ok(ResidualSac {
            low: row(&net.action_low)?,
            high: row(&net.action_high)?,
            cfg,
            rcfg,
            net,
            vars,
            target_vars,
            critic,
            critic_target,
            actor,
            log_temperature,
            actor_opt,
            critic_opt,
            temperature_opt,
            updates: 0,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0005_ac00),
            dev,
        })
    }

    pub fn rho(&self) -> f64 {
        self.rcfg.rho
    }

    /// The L2 radius the construction certifies: clipping into a box that holds
    /// a_e is non-expansive, so ||a - a_e||_2 <= ||pi_R||_2 <= sqrt(2) rho.
    pub fn certified_radius(&self) -> f64 {
        std::f64::consts::SQRT_2 * self.rho()
    }

    pub fn temperature(&self) -> Result<f64> {
        Ok(self.log_temperature.exp()?.sum_all()?.to_scalar::<f32>()? as f64)
    }

    fn standard_normal(&mut self, rows: usize) -> Result<Tensor> {
        let v: Vec<f32> = (0..rows * 2)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        Tensor::from_vec(v, (rows, 2), &self.dev)
    }

    /// The composed action for one pooled observation: deterministic (tanh of the
    /// mean) when `xi` is None, otherwise sampled with the given standard normal draw.
    pub fn act_pooled(
        &self,
        pooled: &[f32],
        expert: [f32; 2],
        xi: Option<[f32; 2]>,
    ) -> Result<Vec<f32>> {
        let x = Tensor::from_vec(pooled.to_vec(), (1, pooled.len()), &self.dev)?;
        let e = Tensor::new(&[expert], &self.dev)?;
        let f = self.critic.features_pooled(&x)?;
        let (mu, log_std) = self.actor.forward(&f, &e)?;
        let xi = Tensor::new(&[xi.unwrap_or([0.0, 0.0])], &self.dev)?;
        let (_, r) = squashed_residual(&mu, &log_std, &xi, self.rho())?;
        composed_action(&e, &r, &self.low, &self.high)?
            .squeeze(0)?
            .to_vec1()
    }

    /// One SAC update of the critics, the residual policy and the temperature.
    pub fn update(&mut self, b: &Batch) -> Result<ResidualStats> {
        let n = b.obs.dim(0)?;
        let rho = self.rho();
        let temp = self.temperature()?;
        // Target: y = r + gamma (1 - d) (min Q'(s', a') - temp log pi(a'|s')), with a'
        // built on the expert's action in s'.
        let xi_n = self.standard_normal(n)?;
        let f_next = self.critic.features_pooled(&b.next_obs)?.detach();
        let (mu_n, ls_n) = self.actor.forward(&f_next, &b.next_expert)?;
        let (u_n, r_n) = squashed_residual(&mu_n, &ls_n, &xi_n, rho)?;
        let a_next = composed_action(&b.next_expert, &r_n, &self.low, &self.high)?;
        let logp_n = residual_log_prob(&u_n, &ls_n, &xi_n, rho)?;
        let ft_next = self.critic_target.features_pooled(&b.next_obs)?;
        let (q1n, q2n) = self.critic_target.q(&ft_next, &a_next)?;
        let soft = (q1n.minimum(&q2n)? - (logp_n * temp)?)?;
        let not_done = (b.done.neg()? + 1.0)?;
        let y = (&b.reward + (not_done * soft)?.affine(self.cfg.gamma, 0.0)?)?.detach();

        let f = self.critic.features_pooled(&b.obs)?;
        let (q1, q2) = self.critic.q(&f, &b.action)?;
        let closs = td_loss(&q1, &q2, &y)?;
        let grads = closs.backward()?;
        let critic_grad_norm = self.critic_opt.step(&grads, self.cfg.grad_clip)?;

        // Policy: Eq. (11) with the entropy term, features detached.
        let f_c = f.detach();
        let xi = self.standard_normal(n)?;
        let (mu, log_std) = self.actor.forward(&f_c, &b.expert)?;
        let (u, r) = squashed_residual(&mu, &log_std, &xi, rho)?;
        let a = composed_action(&b.expert, &r, &self.low, &self.high)?;
        let logp = residual_log_prob(&u, &log_std, &xi, rho)?;
        let (qa1, qa2) = self.critic.q(&f_c, &a)?;
        let aloss = residual_actor_loss(&qa1.minimum(&qa2)?, &logp, temp)?;
        let grads = aloss.backward()?;
        self.actor_opt.step(&grads, self.cfg.grad_clip)?;

        // Temperature: minimise -log_temp * mean(log pi + target entropy).
        let target = (logp.detach() + self.rcfg.target_entropy)?.mean_all()?;
        let tloss = self
            .log_temperature
            .broadcast_mul(&target)?
            .sum_all()?
            .neg()?;
        let grads = tloss.backward()?;
        self.temperature_opt.step(&grads, f64::INFINITY)?;

        copy_vars(&self.vars, &self.target_vars, self.cfg.tau)?;
        self.updates += 1;

        // Deviation of the deterministic composed action.
        let (_, r_det) =
            squashed_residual(&mu.detach(), &log_std.detach(), &xi.zeros_like()?, rho)?;
        let a_det = composed_action(&b.expert, &r_det, &self.low, &self.high)?;
        let diff = (a_det - &b.expert)?;
        let dev2: Vec<f32> = diff.sqr()?.sum(1)?.sqrt()?.to_vec1()?;
        let dev_inf = diff.abs()?.max_keepdim(1)?.max_all()?.to_scalar::<f32>()? as f64;

        Ok(ResidualStats {
            critic_loss: closs.to_scalar::<f32>()? as f64,
            actor_loss: aloss.to_scalar::<f32>()? as f64,
            temperature: temp,
            entropy: -(logp.mean_all()?.to_scalar::<f32>()? as f64),
            deviation_mean: dev2.iter().map(|v| *v as f64).sum::<f64>() / n as f64,
            deviation_max: dev2.iter().fold(0.0f64, |a, v| a.max(*v as f64)),
            fraction_above_eps_max: dev2.iter().filter(|v| **v > rho as f32).count() as f64
                / n as f64,
            deviation_inf_max: dev_inf,
            critic_grad_norm,
        })
    }
}
