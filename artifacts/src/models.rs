//! The model repository, laid out like Triton's: `ROOT/NAME/VERSION/model.onnx`,
//! VERSION a positive integer. The server serves the highest version of each
//! name and picks up new ones as they appear; the training hub stores every
//! actor it publishes here and keeps the last few.
//!
//! A version is written into a hidden temporary directory and renamed into
//! place, so a scan never sees a half-written model.

use crate::atomic::FileError;
use std::path::PathBuf;

/// The file inside every version directory.
pub const MODEL_FILE: &str = "model.onnx";

/// One stored model version.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct ModelVersion {
    pub name: String,
    pub version: u32,
    pub path: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelRepository {
    pub root: PathBuf,
}

impl ModelRepository {
    pub fn new(root: impl Into<PathBuf>) -> ModelRepository {
        ModelRepository { root: root.into() }
    }

    /// Every stored version of every validly named model, sorted by name
    /// then version. A missing root is an empty repository.
    pub fn versions(&self) -> Vec<ModelVersion> {
        let mut out = Vec::new();
        let Ok(names) = std::fs::read_dir(&self.root) else {
            return out;
        };
        for entry in names.flatten() {
            let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                continue;
            };
            if !protocol::keys::valid_name(&name) {
                continue;
            }
            let Ok(versions) = std::fs::read_dir(entry.path()) else {
                continue;
            };
            for v in versions.flatten() {
                let Some(version) = v.file_name().to_str().and_then(|s| s.parse::<u32>().ok())
                else {
                    continue;
                };
                let path = v.path().join(MODEL_FILE);
                if version > 0 && path.is_file() {
                    out.push(ModelVersion {
                        name: name.clone(),
                        version,
                        path,
                    });
                }
            }
        }
        out.sort();
        out
    }

    /// The highest version of each model.
    pub fn latest(&self) -> Vec<ModelVersion> {
        let mut out: Vec<ModelVersion> = Vec::new();
        for v in self.versions() {
            match out.last_mut() {
                Some(last) if last.name == v.name => *last = v,
                _ => out.push(v),
            }
        }
        out
    }

    /// Stores `onnx` as `name`'s `version` (replacing a version of that
    /// number), then removes all but the last `keep` versions (0: keep all).
    pub fn store(
        &self,
        name: &str,
        version: u32,
        onnx: &[u8],
        keep: u32,
    ) -> Result<PathBuf, FileError> {
        if !protocol::keys::valid_name(name) {
            return Err(FileError::Name(name.to_string()));
        }
        let dir = self.root.join(name);
        let tmp = dir.join(format!(".{version}.tmp"));
        std::fs::create_dir_all(&tmp).map_err(FileError::io(&tmp))?;
        let f = tmp.join(MODEL_FILE);
        std::fs::write(&f, onnx).map_err(FileError::io(&f))?;
        let dst = dir.join(version.to_string());
        if dst.exists() {
            std::fs::remove_dir_all(&dst).map_err(FileError::io(&dst))?;
        }
        std::fs::rename(&tmp, &dst).map_err(FileError::io(&dst))?;
        if keep > 0 {
            for old in self.versions() {
                if old.name == name && old.version + keep <= version {
                    let d = dir.join(old.version.to_string());
                    std::fs::remove_dir_all(&d).map_err(FileError::io(&d))?;
                }
            }
        }
        Ok(dst.join(MODEL_FILE))
    }

    /// Where `name`'s `version` lives (whether or not it exists).
    pub fn path_of(&self, name: &str, version: u32) -> PathBuf {
        self.root
            .join(name)
            .join(version.to_string())
            .join(MODEL_FILE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_scanned_stored_atomically_and_pruned() {
        let root = std::env::temp_dir().join(format!("tether-models-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let repo = ModelRepository::new(&root);
        assert!(repo.latest().is_empty(), "a missing root is empty");
        for v in 1..=5 {
            repo.store("run1", v, format!("v{v}").as_bytes(), 3)
                .unwrap();
        }
        repo.store("other", 2, b"x", 0).unwrap();
        // Not models: a bad name, version 0, a non-number, a half-written tmp.
        for junk in ["bad name/1", "run1/0", "run1/latest", "run1/.9.tmp"] {
            std::fs::create_dir_all(root.join(junk)).unwrap();
            std::fs::write(root.join(junk).join(MODEL_FILE), b"junk").unwrap();
        }
        let kept: Vec<u32> = repo
            .versions()
            .iter()
            .filter(|v| v.name == "run1")
            .map(|v| v.version)
            .collect();
        assert_eq!(kept, vec![3, 4, 5], "the last three versions are kept");
        let latest = repo.latest();
        assert_eq!(
            latest
                .iter()
                .map(|v| (v.name.as_str(), v.version))
                .collect::<Vec<_>>(),
            vec![("other", 2), ("run1", 5)]
        );
        assert_eq!(std::fs::read(&latest[1].path).unwrap(), b"v5");
        assert_eq!(latest[1].path, repo.path_of("run1", 5));
        assert!(matches!(
            repo.store("a/b", 1, b"", 0),
            Err(FileError::Name(_))
        ));
        let _ = std::fs::remove_dir_all(root);
    }
}
