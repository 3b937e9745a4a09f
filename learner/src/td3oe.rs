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
//! | Eq. (12) lambda0 = 2 eps_max / g_max | [`lambda0`] |
//! | Theorem 1 bound lambda~ L / 2 | [`deviation_bound`] |

use candle_core::{Result, Tensor};

/// Eq. (12): the cap on the adaptive weight that makes Theorem 1's bound eps_max.
pub fn lambda0(eps_max: f64, g_max: f64) -> f64 {
    2.0 * eps_max / g_max
}

/// Theorem 1: at a stationary point, ||pi(s) - a_e(s)|| <= lambda~ L / 2.
pub fn deviation_bound(lambda_tilde: f64, lipschitz: f64) -> f64 {
    lambda_tilde * lipschitz / 2.0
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

/// Eq. (4), minimised: -lambda~ mean(Q1(s, pi(s))) + mean(||pi(s) - a_e(s)||^2).
/// q_pi [B, 1], pi and a_e [B, A]. Returns (loss, mean deviation term).
pub fn actor_loss(
    q_pi: &Tensor,
    pi: &Tensor,
    a_e: &Tensor,
    lambda_tilde: f64,
) -> Result<(Tensor, Tensor)> {
    let imitation = (pi - a_e)?.sqr()?.sum(1)?.mean_all()?; // mean ||pi - a_e||^2
    let rl = (q_pi.mean_all()? * (-lambda_tilde))?;
    Ok(((rl + &imitation)?, imitation))
}

/// Eq. (5)/(11) as Algorithm 1 line 9 writes it for twin critics:
/// beta_gp * mean( relu( 0.5 (||grad_a Q1|| + ||grad_a Q2||) - g_max )^2 ).
/// grad1, grad2 [B, A]. Returns (penalty, per-sample mean gradient norm [B]).
pub fn gradient_penalty(
    grad1: &Tensor,
    grad2: &Tensor,
    g_max: f64,
    beta_gp: f64,
) -> Result<(Tensor, Tensor)> {
    let n1 = grad1.sqr()?.sum(1)?.sqrt()?; // [B]
    let n2 = grad2.sqr()?.sum(1)?.sqrt()?; // [B]
    let mean_norm = ((n1 + n2)? * 0.5)?; // [B]
    let hinge = (&mean_norm - g_max)?.relu()?;
    Ok(((hinge.sqr()?.mean_all()? * beta_gp)?, mean_norm))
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
