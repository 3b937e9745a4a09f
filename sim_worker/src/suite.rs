//! A suite of evaluation conditions (`sim_worker eval --suite FILE`): the same
//! methods on the same seeded episodes under each condition, one evaluation
//! directory per condition. `conditions/transfer.toml` is the transfer suite.
//!
//! A suite file names a `reference` condition and a list of `[[condition]]`
//! tables, each with:
//! - `name`: letters, digits, `_` and `-` (it names the condition's
//!   directory), unique in the suite;
//! - `description`: what the condition changes, in words;
//! - `map` (optional): a map file; absent, the evaluation's own map;
//! - `world` (optional): world-configuration overlays, merged in order over
//!   the evaluation's configuration ([`crate::config::merge`]): a table
//!   replaces key by key, so an overlay says only what it changes.
//!
//! Paths are relative to the suite file. Every condition is loaded and
//! validated before anything runs: an unknown key, an unknown reference, a
//! map or an overlay that does not load, a configuration the world refuses,
//! each is an error that names the condition.

use crate::config::{WorldConfig, merge};
use crate::map::Map;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The suite file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SuiteFile {
    reference: String,
    condition: Vec<ConditionFile>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConditionFile {
    name: String,
    description: String,
    #[serde(default)]
    map: Option<PathBuf>,
    #[serde(default)]
    world: Vec<PathBuf>,
}

/// What a condition is, as its evaluation records it (`suite.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionInfo {
    pub name: String,
    pub description: String,
    /// The map's name (the map file's `name`).
    pub map: String,
    /// The overlays merged over the evaluation's configuration, as given.
    pub world: Vec<PathBuf>,
}

/// One condition, ready to run.
#[derive(Debug, Clone)]
pub struct Condition {
    pub info: ConditionInfo,
    pub map: Arc<Map>,
    pub world: WorldConfig,
}

/// A loaded suite: its reference condition first.
#[derive(Debug, Clone)]
pub struct Suite {
    pub path: PathBuf,
    pub reference: String,
    pub conditions: Vec<Condition>,
    /// Every condition of the file, in its order (the reference first),
    /// whatever [`Suite::select`] kept.
    order: Vec<String>,
}

/// What `suite.json` in a suite's output directory says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteRecord {
    pub suite: PathBuf,
    pub reference: String,
    pub conditions: Vec<ConditionInfo>,
}

#[derive(Debug, thiserror::Error)]
pub enum SuiteError {
    #[error("reading suite {path}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("suite {path} is not a suite file")]
    Parse {
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error("suite {0} has no conditions")]
    Empty(PathBuf),
    #[error("condition name {0:?} must be letters, digits, '_' or '-'")]
    BadName(String),
    #[error("condition {0:?} appears twice")]
    Duplicate(String),
    #[error("the reference condition {reference:?} is not in the suite; it has: {known}")]
    UnknownReference { reference: String, known: String },
    #[error("unknown condition {name:?}; the suite has: {known}")]
    UnknownCondition { name: String, known: String },
    #[error("condition {condition}: map {path}")]
    Map {
        condition: String,
        path: PathBuf,
        source: crate::map::MapError,
    },
    #[error("condition {condition}: reading overlay {path}")]
    ReadOverlay {
        condition: String,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("condition {condition}: overlay {path} is not TOML")]
    ParseOverlay {
        condition: String,
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error("condition {condition}: not a valid world configuration")]
    World {
        condition: String,
        source: Box<crate::config::ConfigError>,
    },
    #[error("condition {condition}: the world refuses it")]
    Refused {
        condition: String,
        source: crate::world::SimError,
    },
}

impl Suite {
    /// The suite at `path`, each condition over `base` (the evaluation's
    /// configuration table; empty: the paper preset) and `base_map`.
    pub fn load(path: &Path, base: &toml::Table, base_map: Arc<Map>) -> Result<Suite, SuiteError> {
        let text = std::fs::read_to_string(path).map_err(|source| SuiteError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let file: SuiteFile = toml::from_str(&text).map_err(|source| SuiteError::Parse {
            path: path.to_path_buf(),
            source: Box::new(source),
        })?;
        if file.condition.is_empty() {
            return Err(SuiteError::Empty(path.to_path_buf()));
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        let mut conditions: Vec<Condition> = Vec::new();
        for c in file.condition {
            let ok = !c.name.is_empty()
                && c.name
                    .chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-');
            if !ok {
                return Err(SuiteError::BadName(c.name));
            }
            if conditions.iter().any(|k| k.info.name == c.name) {
                return Err(SuiteError::Duplicate(c.name));
            }
            let map = match &c.map {
                Some(p) => Arc::new(Map::load(&dir.join(p)).map_err(|source| SuiteError::Map {
                    condition: c.name.clone(),
                    path: p.clone(),
                    source,
                })?),
                None => base_map.clone(),
            };
            let mut table = base.clone();
            for p in &c.world {
                let full = dir.join(p);
                let text =
                    std::fs::read_to_string(&full).map_err(|source| SuiteError::ReadOverlay {
                        condition: c.name.clone(),
                        path: p.clone(),
                        source,
                    })?;
                let over: toml::Table =
                    toml::from_str(&text).map_err(|source| SuiteError::ParseOverlay {
                        condition: c.name.clone(),
                        path: p.clone(),
                        source: Box::new(source),
                    })?;
                merge(&mut table, over);
            }
            let world = WorldConfig::try_from(table).map_err(|source| SuiteError::World {
                condition: c.name.clone(),
                source: Box::new(source),
            })?;
            world.validate().map_err(|source| SuiteError::Refused {
                condition: c.name.clone(),
                source,
            })?;
            conditions.push(Condition {
                info: ConditionInfo {
                    name: c.name,
                    description: c.description,
                    map: map.name.clone(),
                    world: c.world,
                },
                map,
                world,
            });
        }
        let Some(at) = conditions
            .iter()
            .position(|c| c.info.name == file.reference)
        else {
            return Err(SuiteError::UnknownReference {
                reference: file.reference,
                known: names(&conditions),
            });
        };
        let reference = conditions.remove(at);
        conditions.insert(0, reference);
        Ok(Suite {
            path: path.to_path_buf(),
            reference: file.reference,
            order: conditions.iter().map(|c| c.info.name.clone()).collect(),
            conditions,
        })
    }

    /// Only the conditions named (the reference always stays, first): an
    /// unknown name is refused with the suite's names.
    pub fn select(&mut self, names_wanted: &[String]) -> Result<(), SuiteError> {
        for n in names_wanted {
            if !self.conditions.iter().any(|c| &c.info.name == n) {
                return Err(SuiteError::UnknownCondition {
                    name: n.clone(),
                    known: names(&self.conditions),
                });
            }
        }
        if !names_wanted.is_empty() {
            let reference = self.reference.clone();
            self.conditions
                .retain(|c| c.info.name == reference || names_wanted.contains(&c.info.name));
        }
        Ok(())
    }

    /// The record of an output directory holding these conditions and
    /// those `earlier` records there (a run of some conditions adds to the
    /// ones before), in the suite's order.
    pub fn record_adding_to(&self, earlier: Option<&SuiteRecord>) -> SuiteRecord {
        let run = self.conditions.iter().map(|c| &c.info);
        let before = earlier.iter().flat_map(|r| &r.conditions);
        let known: Vec<&ConditionInfo> = run.chain(before).collect();
        SuiteRecord {
            suite: self.path.clone(),
            reference: self.reference.clone(),
            conditions: self
                .order
                .iter()
                .filter_map(|n| known.iter().find(|c| &c.name == n).map(|c| (*c).clone()))
                .collect(),
        }
    }
}

fn names(conditions: &[Condition]) -> String {
    conditions
        .iter()
        .map(|c| c.info.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The file a suite's output directory describes itself in.
pub const SUITE_RECORD: &str = "suite.json";

impl SuiteRecord {
    pub fn read(dir: &Path) -> Result<SuiteRecord, artifacts::FileError> {
        artifacts::read_json(&dir.join(SUITE_RECORD))
    }

    pub fn write(&self, dir: &Path) -> Result<(), artifacts::FileError> {
        artifacts::write_json_atomic(&dir.join(SUITE_RECORD), self)
    }
}
