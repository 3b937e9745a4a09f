//! TD3+OE (the paper's Algorithm 1): TD3 with an online-expert consistency term in
//! the actor loss, a capped adaptive weight, and a hinge penalty on the critic's
//! action-gradient. One function per equation:
//!
//! | paper | function |
//! |---|---|
//! | Eq. (4) actor loss | [`actor_loss`] |
//! | lambda = alpha / mean|Q|, lambda~ = min(lambda, lambda0) | [`capped_lambda`] |
//! | Eq. (5) / (11) gradient penalty (Algorithm 1, line 9) | [`gradient_penalty`] |
//! | Eq. (6) critic loss = TD + GP | [`critic_loss`] |
//! | Algorithm 1 line 8, TD target | [`td_target`] |
//! | Algorithm 1 line 7, target smoothing | [`smoothed_target_action`] |
//! | Eq. (12) lambda0 = 2 eps_max / g_max, for the loss's normalisation | [`lambda0`] |
//! | Theorem 1 bound lambda~ L / 2, for the loss's normalisation | [`deviation_bound`] |
//!
//! ## The certificate depends on how the imitation term is normalised
//!
//! Write the imitation term of Eq. (4) as `kappa * ||pi(s) - a_e(s)||^2` per
//! sample, averaged over the batch ([`Imitation`]):
//!
//! - `kappa = 1`: the squared norm, Eq. (4) as the paper writes it;
//! - `kappa = 1/d`: the mean over the batch *and* the d action dimensions, what
//!   the authors' `F.mse_loss(pi, a_e)` computes (d = 2 for (v, w)).
//!
//! The actor minimises `-lambda~ Q1(s, pi) + kappa ||pi - a_e||^2` per state; a
//! stationary point in the action (the actor's output, for an actor that can
//! represent it) satisfies
//!
//! ```text
//! -lambda~ grad_a Q1(s, pi) + 2 kappa (pi - a_e) = 0
//!   =>  ||pi - a_e|| = lambda~ ||grad_a Q1|| / (2 kappa) <= lambda0 L / (2 kappa)
//! ```
//!
//! with L >= ||grad_a Q1|| (the hinge penalty of Eq. 5 drives L to g_max). For
//! the radius eps_max the cap must therefore be `lambda0 = 2 kappa eps_max / g_max`:
//! Eq. (12) for the squared norm, and `lambda0 = 2 eps_max / (d g_max)` for the
//! authors' mean — with which their `lambda_0 = 2 * 0.5 / 10 = 0.1` certifies a
//! radius of `d * 0.5 = 1.0`, not the 0.5 its name says. [`lambda0`] and
//! [`deviation_bound`] take the normalisation, so the cap the learner uses, the
//! radius the model card states and the radius the server projects onto are
//! one number (`Td3OeConfig::lambda0`, the card's `eps_max`).

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// How the imitation term of Eq. (4) is normalised (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Imitation {
    /// mean over the batch of ||pi - a_e||^2: Eq. (4) as written.
    SquaredNorm,
    /// mean over the batch and the action dimensions of (pi - a_e)^2: the
    /// authors' `F.mse_loss(pi, a_e)`.
    MeanSquaredError,
}

impl Imitation {
    /// kappa: the per-sample weight of ||pi - a_e||^2 for `action_dim` dimensions.
    pub fn kappa(self, action_dim: usize) -> f64 {
        match self {
            Imitation::SquaredNorm => 1.0,
            Imitation::MeanSquaredError => 1.0 / action_dim.max(1) as f64,
        }
    }
}

/// Which action-gradients the hinge penalty caps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PenaltyOn {
    /// ||grad_a Q1|| only, the critic the actor ascends: the authors' code, and
    /// all Theorem 1 needs.
    Q1,
    /// 0.5 (||grad_a Q1|| + ||grad_a Q2||): Algorithm 1 line 9 as printed.
    TwinMean,
}

/// lambda0 = 2 kappa eps_max / g_max: the cap on the adaptive weight for which
/// Theorem 1's bound is eps_max under the imitation term's normalisation kappa
/// (Eq. 12 is kappa = 1).
pub fn lambda0(eps_max: f64, g_max: f64, kappa: f64) -> f64 {
    2.0 * kappa * eps_max / g_max
}

/// Theorem 1: at a stationary point, ||pi(s) - a_e(s)|| <= lambda~ L / (2 kappa).
pub fn deviation_bound(lambda_tilde: f64, lipschitz: f64, kappa: f64) -> f64 {
    lambda_tilde * lipschitz / (2.0 * kappa)
}

/// The adaptive weight of Eq. (4) as TD3+BC defines it, lambda = alpha / mean|Q1(s, pi(s))|
/// (a detached scalar), and its capped form lambda~ = min(lambda, lambda0).
/// Returns (lambda, lambda~).
pub fn capped_lambda(q_pi: &Tensor, alpha: f64, lambda0: f64) -> Result<(f64, f64)> {
    let mean_abs = q_pi.detach().abs()?.mean_all()?.to_scalar::<f32>()? as f64;
    Ok(lambda_from_mean_abs_q(mean_abs, alpha, lambda0))
}

/// [`capped_lambda`] from mean|Q1(s, pi(s))| already reduced (over a sharded batch).
pub fn lambda_from_mean_abs_q(mean_abs: f64, alpha: f64, lambda0: f64) -> (f64, f64) {
    let lambda = alpha / mean_abs.max(1e-8);
    (lambda, lambda.min(lambda0))
}

/// Eq. (4), minimised: -lambda~ mean(Q1(s, pi(s))) + kappa mean(||pi(s) - a_e(s)||^2),
/// kappa from `imitation`. q_pi [B, 1], pi and a_e [B, A]. Returns (loss, the
/// imitation term).
pub fn actor_loss(
    q_pi: &Tensor,
    pi: &Tensor,
    a_e: &Tensor,
    lambda_tilde: f64,
    imitation: Imitation,
) -> Result<(Tensor, Tensor)> {
    let squared = (pi - a_e)?.sqr()?;
    let term = match imitation {
        Imitation::SquaredNorm => squared.sum(1)?.mean_all()?, // mean ||pi - a_e||^2
        Imitation::MeanSquaredError => squared.mean_all()?,    // F.mse_loss
    };
    let rl = (q_pi.mean_all()? * (-lambda_tilde))?;
    Ok(((rl + &term)?, term))
}

/// Eq. (5)/(11): beta_gp * mean( relu(g - g_max)^2 ) with g per sample either
/// ||grad_a Q1|| (the authors' code) or 0.5 (||grad_a Q1|| + ||grad_a Q2||)
/// (Algorithm 1 line 9 as printed), at the buffer's actions.
/// grad1, grad2 [B, A]. Returns (penalty, the per-sample g [B]).
pub fn gradient_penalty(
    grad1: &Tensor,
    grad2: &Tensor,
    g_max: f64,
    beta_gp: f64,
    on: PenaltyOn,
) -> Result<(Tensor, Tensor)> {
    let n1 = grad1.sqr()?.sum(1)?.sqrt()?; // [B]
    let g = match on {
        PenaltyOn::Q1 => n1,
        PenaltyOn::TwinMean => ((n1 + grad2.sqr()?.sum(1)?.sqrt()?)? * 0.5)?, // [B]
    };
    let hinge = (&g - g_max)?.relu()?;
    Ok(((hinge.sqr()?.mean_all()? * beta_gp)?, g))
}

/// TD3's twin TD loss: mean((y - Q1)^2 + (y - Q2)^2); y is detached.
pub fn td_loss(q1: &Tensor, q2: &Tensor, y: &Tensor) -> Result<Tensor> {
    let y = y.detach();
    ((q1 - &y)?.sqr()? + (q2 - &y)?.sqr()?)?.mean_all()
}

/// Eq. (6): L_critic = L_TD + L_GP.
pub fn critic_loss(td: &Tensor, gp: &Tensor) -> Result<Tensor> {
    td + gp
}

/// Algorithm 1 line 8: y = r + gamma (1 - done) min(Q1', Q2'). `done` is 1 only for
/// terminal transitions (goal, abort); a time-limit truncation has done = 0, so it
/// bootstraps. All [B, 1].
pub fn td_target(
    reward: &Tensor,
    done: &Tensor,
    q1_next: &Tensor,
    q2_next: &Tensor,
    gamma: f64,
) -> Result<Tensor> {
    let min_q = q1_next.minimum(q2_next)?;
    let not_done = (done.neg()? + 1.0)?;
    reward + (not_done * min_q)?.affine(gamma, 0.0)?
}

/// Algorithm 1 line 7: a~ = clip(pi'(s') + clip(N(0, sigma~), -c, c), low, high),
/// with `noise` [B, A] drawn by the caller (seeded) from N(0, sigma~).
pub fn smoothed_target_action(
    pi_next: &Tensor,
    noise: &Tensor,
    clip: &Tensor,
    low: &Tensor,
    high: &Tensor,
) -> Result<Tensor> {
    let neg_clip = clip.neg()?;
    let n = noise
        .broadcast_maximum(&neg_clip)?
        .broadcast_minimum(clip)?;
    (pi_next + n)?
        .broadcast_maximum(low)?
        .broadcast_minimum(high)
}
