//! The files Tether exchanges, defined once for every process that writes or
//! reads them:
//!
//! - [`run_dir`]: a training run's directory (`run.json`, `config.toml`,
//!   `metrics.jsonl`, `episodes.jsonl`, `checkpoint/` with its `replay.bin`,
//!   a hub's `journal/`, `model.onnx`, `summary.json`) and its manifest;
//! - [`eval_dir`]: an evaluation's directory (`episodes.jsonl`,
//!   `signals.jsonl`, then `eval.json` last) and its manifest;
//! - [`models`]: the model repository `ROOT/NAME/VERSION/model.onnx` that the
//!   server serves from: scan, store (atomically), keep the last K versions;
//! - [`atomic`]: writes through a temporary file and a rename, so a reader
//!   never sees half a file, and JSON lines in and out.
//!
//! Plain `std::fs`: no async runtime, no network, no database.

pub mod atomic;
pub mod eval_dir;
pub mod models;
pub mod run_dir;

pub use atomic::{FileError, read_json, read_jsonl, write_atomic, write_json_atomic, write_jsonl};
pub use eval_dir::{EVAL_MANIFEST, EvalManifest, EvalMethod, MetricDefinitions};
pub use models::{ModelRepository, ModelVersion};
pub use run_dir::{RunDir, RunManifest, training_seed_of};

/// Milliseconds since the Unix epoch: the timestamp of every manifest, and
/// the clock the portal's database stores.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}
