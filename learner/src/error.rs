//! The learner's one error type: what a training run can fail on.

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Learner(#[from] crate::agent::LearnerError),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    #[error(transparent)]
    Replay(#[from] crate::replay::ReplayError),
    #[error(transparent)]
    Export(#[from] crate::export::ExportError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    File(#[from] artifacts::FileError),
    #[error("the simulator thread stopped: {0}")]
    Collect(#[source] sim_worker::collector::CollectError),
    #[error("the simulator thread stopped: {0}")]
    Collector(String),
    #[error("the feed: {0}")]
    Feed(#[source] Box<dyn std::error::Error + Send + Sync>),
    #[error("publishing actor version {version}: {message}")]
    Publish { version: u32, message: String },
}
