//! The learner: TD3+OE and its baselines on candle, CPU.
//!
//! - [`nets`]: encoder, actor, twin critics, with the critic's differentiable
//!   action-gradient;
//! - [`scan_conv`]: the encoder's convolutions as one op with its backward;
//! - [`td3oe`]: the paper's equations, one function each;
//! - [`agent`] (TD3+OE, TD3, APPLR), [`residual`] (Residual RL), [`train`].

pub mod adam;
pub mod agent;
pub mod checkpoint;
pub mod export;
pub mod gru;
mod kernels;
pub mod nets;
pub mod replay;
pub mod residual;
pub mod scan_conv;
pub mod td3oe;
pub mod train;
pub mod twin_heads;

#[cfg(test)]
mod tests;
