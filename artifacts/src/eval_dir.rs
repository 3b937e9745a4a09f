//! An evaluation's directory: `episodes.jsonl` (one record per method and
//! episode), `signals.jsonl` (every 0.5 s control step), then `eval.json`, the
//! [`EvalManifest`], last: a reader that sees the manifest sees complete
//! records.

use crate::atomic::{FileError, write_json_atomic, write_jsonl};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The manifest's file name.
pub const EVAL_MANIFEST: &str = "eval.json";
pub const EVAL_EPISODES: &str = "episodes.jsonl";
pub const EVAL_SIGNALS: &str = "signals.jsonl";
pub const EVAL_CONTACTS: &str = "contacts.jsonl";

/// What an evaluation's metrics count, in words, from its own settings: the
/// tables and pages that show its numbers say these, not a fixed text.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricDefinitions {
    pub proximity: String,
    pub stuck: String,
    pub contacts: String,
}

/// How one method of an evaluation was driven.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalMethod {
    pub name: String,
    /// `planner`, `onnx` (a local model through onnxruntime) or `remote` (a
    /// model served over zenoh).
    pub driver: String,
    /// The model file of an `onnx` method.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// The seed the model was trained with, as its run recorded it
    /// ([`crate::training_seed_of`]; absent: not known).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// `eval.json`: what an evaluation directory holds, so a run store can index it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalManifest {
    pub map: String,
    pub episodes: usize,
    pub seed: u64,
    /// `random` or the scenario's name.
    pub source: String,
    pub baseline: String,
    pub reference: String,
    pub methods: Vec<EvalMethod>,
    /// Milliseconds since the Unix epoch.
    pub created_ms: i64,
    /// What its metrics count (absent from manifests written before they
    /// were recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub definitions: Option<MetricDefinitions>,
    /// The settings of the safety layer every method drove through (the
    /// `certificate` crate's `ShieldConfig`; absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield: Option<serde_json::Value>,
}

/// The paths of one evaluation directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EvalDir {
    pub path: PathBuf,
}

impl EvalDir {
    pub fn new(path: impl Into<PathBuf>) -> EvalDir {
        EvalDir { path: path.into() }
    }
    pub fn manifest(&self) -> PathBuf {
        self.path.join(EVAL_MANIFEST)
    }
    pub fn episodes(&self) -> PathBuf {
        self.path.join(EVAL_EPISODES)
    }
    pub fn signals(&self) -> PathBuf {
        self.path.join(EVAL_SIGNALS)
    }
    pub fn contacts(&self) -> PathBuf {
        self.path.join(EVAL_CONTACTS)
    }

    /// Whether `dir` holds an evaluation.
    pub fn holds_eval(dir: &Path) -> bool {
        dir.join(EVAL_MANIFEST).exists()
    }

    /// Writes the episodes, the signals, the contacts, then the manifest,
    /// each atomically.
    pub fn write<E: Serialize, S: Serialize, C: Serialize>(
        &self,
        manifest: &EvalManifest,
        episodes: &[E],
        signals: &[S],
        contacts: &[C],
    ) -> Result<(), FileError> {
        std::fs::create_dir_all(&self.path).map_err(FileError::io(&self.path))?;
        write_jsonl(&self.episodes(), episodes)?;
        write_jsonl(&self.signals(), signals)?;
        write_jsonl(&self.contacts(), contacts)?;
        write_json_atomic(&self.manifest(), manifest)
    }

    /// The manifest's text and value.
    pub fn read_manifest(&self) -> Result<(String, EvalManifest), FileError> {
        let p = self.manifest();
        let text = std::fs::read_to_string(&p).map_err(FileError::io(&p))?;
        let m =
            serde_json::from_str(&text).map_err(|source| FileError::Json { path: p, source })?;
        Ok((text, m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_manifest_comes_last_and_round_trips() {
        let d = std::env::temp_dir().join(format!("tether-eval-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let dir = EvalDir::new(&d);
        assert!(!EvalDir::holds_eval(&d));
        let m = EvalManifest {
            map: "hospital".into(),
            episodes: 2,
            seed: 1,
            source: "random".into(),
            baseline: "dwa".into(),
            reference: "dwa".into(),
            methods: vec![EvalMethod {
                name: "dwa".into(),
                driver: "planner".into(),
                model: None,
                seed: None,
            }],
            created_ms: 7,
            definitions: None,
            shield: None,
        };
        dir.write(&m, &[1u8, 2], &[3u8], &[4u8]).unwrap();
        assert!(EvalDir::holds_eval(&d));
        assert_eq!(dir.read_manifest().unwrap().1, m);
        assert_eq!(
            crate::read_jsonl::<u8>(&dir.episodes()).unwrap(),
            vec![1, 2]
        );
        let _ = std::fs::remove_dir_all(d);
    }
}
