//! The learner: TD3+OE and its baselines on candle, CPU, and the one loop
//! that trains them. No network, no database, no async runtime: where
//! transitions come from is a [`learner_loop::Feed`].
//!
//! - [`nets`]: encoder, actor, twin critics, with the critic's differentiable
//!   action-gradient; [`scan_conv`], [`gru`], [`twin_heads`]: fused ops with
//!   their backward passes;
//! - [`td3oe`]: the paper's equations, one function each;
//! - [`agent`] (TD3+OE, TD3, APPLR), [`residual`] (Residual RL), behind
//!   [`method::Learner`]; [`replay`], [`adam`], [`checkpoint`], [`export`];
//! - [`config`]: a run's settings; [`learner_loop`]: the update schedule of
//!   every run; [`run`]: the run directory it writes; [`local`]: the
//!   in-process feed (the simulator's collector on a thread); [`train`]:
//!   `server train`; [`bench`]: the update benchmark.

pub mod adam;
pub mod agent;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod export;
pub mod gru;
mod kernels;
pub mod learner_loop;
pub mod local;
pub mod method;
pub mod nets;
pub mod replay;
pub mod residual;
pub mod run;
pub mod scan_conv;
pub mod td3oe;
pub mod train;
pub mod twin_heads;

pub use config::TrainConfig;
pub use error::TrainError;
pub use method::{Learner, Method};
pub use train::{TrainRequest, train};

#[cfg(test)]
mod tests;
