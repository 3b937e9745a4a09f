//! The learner: TD3+OE and (later) its baselines on candle, CPU.
//!
//! - [`nets`]: encoder, actor, twin critics, with the critic's differentiable
//!   action-gradient;
//! - [`td3oe`]: the paper's equations, one function each.

pub mod adam;
pub mod agent;
pub mod checkpoint;
pub mod export;
pub mod nets;
pub mod replay;
pub mod residual;
pub mod td3oe;
pub mod train;

#[cfg(test)]
mod tests;
