//! A training run's directory. Every way a run is made ends in one: `server
//! train` (in-process workers), `server serve --train` (a hub fed by sim
//! workers over zenoh); files copied from elsewhere are just directories too.
//!
//! | file | what | written |
//! |---|---|---|
//! | `run.json` | [`RunManifest`]: method, expert, seed, target, source | at the start |
//! | `config.toml` | every setting, reusable with `--config` | at the start |
//! | `metrics.jsonl` | a monitoring record every `log_every` updates | appended |
//! | `episodes.jsonl` | one record per finished training episode | appended |
//! | `checkpoint/` (with `replay.bin`) | learner state and replay buffer, replaced together | at checkpoints and the end |
//! | `journal/` | a hub's acknowledged transition batches since the checkpoint | before each acknowledgement |
//! | `model.onnx` | the exported actor | at the end |
//! | `summary.json` | what the run did | last |

use crate::atomic::{FileError, write_json_atomic};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `run.json`: what a training run is (written when it starts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunManifest {
    pub method: String,
    pub expert: String,
    pub seed: u64,
    /// Environment steps (local training) or updates (a hub) asked for.
    pub target: u64,
    /// `in-process` (server train) or `zenoh` (a hub fed by remote workers).
    pub source: String,
    pub created_ms: i64,
}

/// The paths of one run directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    pub path: PathBuf,
}

impl RunDir {
    pub const MANIFEST: &str = "run.json";
    pub const CONFIG: &str = "config.toml";
    pub const METRICS: &str = "metrics.jsonl";
    pub const EPISODES: &str = "episodes.jsonl";
    pub const CHECKPOINT: &str = "checkpoint";
    /// Inside the checkpoint directory.
    pub const REPLAY: &str = "replay.bin";
    pub const JOURNAL: &str = "journal";
    pub const MODEL: &str = "model.onnx";
    pub const SUMMARY: &str = "summary.json";

    pub fn new(path: impl Into<PathBuf>) -> RunDir {
        RunDir { path: path.into() }
    }

    /// Creates the directory if it does not exist.
    pub fn create(path: impl Into<PathBuf>) -> Result<RunDir, FileError> {
        let d = RunDir::new(path);
        std::fs::create_dir_all(&d.path).map_err(FileError::io(&d.path))?;
        Ok(d)
    }

    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }
    pub fn manifest(&self) -> PathBuf {
        self.file(Self::MANIFEST)
    }
    pub fn config(&self) -> PathBuf {
        self.file(Self::CONFIG)
    }
    pub fn metrics(&self) -> PathBuf {
        self.file(Self::METRICS)
    }
    pub fn episodes(&self) -> PathBuf {
        self.file(Self::EPISODES)
    }
    pub fn checkpoint(&self) -> PathBuf {
        self.file(Self::CHECKPOINT)
    }
    /// The checkpoint's replay buffer.
    pub fn replay(&self) -> PathBuf {
        self.checkpoint().join(Self::REPLAY)
    }
    pub fn journal(&self) -> PathBuf {
        self.file(Self::JOURNAL)
    }
    pub fn model(&self) -> PathBuf {
        self.file(Self::MODEL)
    }
    pub fn summary(&self) -> PathBuf {
        self.file(Self::SUMMARY)
    }

    /// Whether `dir` holds a training run (its manifest, or the metrics of a
    /// run from before manifests).
    pub fn holds_run(dir: &Path) -> bool {
        dir.join(Self::MANIFEST).exists() || dir.join(Self::METRICS).exists()
    }

    pub fn write_manifest(&self, m: &RunManifest) -> Result<(), FileError> {
        write_json_atomic(&self.manifest(), m)
    }

    /// The manifest's text and value; None when the run has none.
    pub fn read_manifest(&self) -> Result<Option<(String, RunManifest)>, FileError> {
        let p = self.manifest();
        let text = match std::fs::read_to_string(&p) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(FileError::io(&p)(e)),
        };
        let m =
            serde_json::from_str(&text).map_err(|source| FileError::Json { path: p, source })?;
        Ok(Some((text, m)))
    }
}

/// The training seed of an exported model, read from its own run: the model
/// `R/model.onnx` of a run directory R has R's manifest's seed; a model copied
/// out of its run as `NAME.onnx` beside `NAME.summary.json` (as
/// docs/table1/models keeps them) has that summary's `seed`. None when
/// neither says (a file that cannot be read or parsed says nothing).
pub fn training_seed_of(model: &Path) -> Option<u64> {
    if model.file_name() == Some(std::ffi::OsStr::new(RunDir::MODEL))
        && let Some(dir) = model.parent()
        && let Ok(Some((_, manifest))) = RunDir::new(dir).read_manifest()
    {
        return Some(manifest.seed);
    }
    // The summary's type is the learner's; only its seed is read here.
    let text = std::fs::read_to_string(model.with_extension(RunDir::SUMMARY)).ok()?;
    serde_json::from_str::<serde_json::Value>(&text)
        .ok()?
        .get("seed")?
        .as_u64()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_manifest_round_trips_and_a_missing_one_is_none() {
        let d = std::env::temp_dir().join(format!("tether-run-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let run = RunDir::create(&d).unwrap();
        assert!(run.read_manifest().unwrap().is_none());
        assert!(!RunDir::holds_run(&d));
        let m = RunManifest {
            method: "td3oe".into(),
            expert: "dwa".into(),
            seed: 3,
            target: 1000,
            source: "in-process".into(),
            created_ms: 42,
        };
        run.write_manifest(&m).unwrap();
        assert!(RunDir::holds_run(&d));
        assert_eq!(run.read_manifest().unwrap().unwrap().1, m);
        std::fs::write(run.manifest(), "{").unwrap();
        assert!(
            run.read_manifest()
                .unwrap_err()
                .to_string()
                .contains("run.json")
        );
        let _ = std::fs::remove_dir_all(d);
    }
    #[test]
    fn a_models_seed_comes_from_its_run_or_the_summary_beside_it() {
        let d = std::env::temp_dir().join(format!("tether-run-seed-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let run = RunDir::create(d.join("run")).unwrap();
        assert_eq!(training_seed_of(&run.model()), None);
        run.write_manifest(&RunManifest {
            method: "td3".into(),
            expert: "dwa".into(),
            seed: 7,
            target: 10,
            source: "in-process".into(),
            created_ms: 0,
        })
        .unwrap();
        assert_eq!(training_seed_of(&run.model()), Some(7));
        // Copied out of its run: the summary beside it.
        let copied = d.join("rl.onnx");
        assert_eq!(training_seed_of(&copied), None);
        std::fs::write(d.join("rl.summary.json"), r#"{"method":"td3","seed":4}"#).unwrap();
        assert_eq!(training_seed_of(&copied), Some(4));
        std::fs::write(d.join("rl.summary.json"), r#"{"method":"td3"}"#).unwrap();
        assert_eq!(training_seed_of(&copied), None);
        let _ = std::fs::remove_dir_all(d);
    }
}
