//! Checkpoints: online and target weights, every optimiser's moments and step
//! count, the update counter and the learner's RNG state, so that a resumed run
//! continues exactly where it stopped — for the TD3 learners (TD3+OE, TD3, APPLR)
//! and for Residual RL (its temperature and third optimiser included). Written to a temporary directory and
//! renamed into place, so a process killed mid-write leaves the previous
//! checkpoint intact; the caller's own files (the replay buffer) go into the
//! same directory ([`Contents`]), so learner and buffer are replaced together.
//! A process killed between the two renames of the swap leaves only
//! `NAME.old`, which [`recover_interrupted`] puts back.

use super::adam::Adam;
use super::agent::{Td3Oe, Td3OeConfig};
use super::nets::NetConfig;
use super::residual::{ResidualConfig, ResidualSac};
use candle_core::Tensor;
use candle_nn::VarMap;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {path}: metadata is not valid: {message}")]
    Meta { path: PathBuf, message: String },
    #[error("checkpoint {path} was written by format {found}, this build reads {FORMAT_VERSION}")]
    Version { path: PathBuf, found: u32 },
    #[error("checkpoint {path} is from another network layout: {message}")]
    Layout { path: PathBuf, message: String },
    #[error(transparent)]
    Learner(#[from] super::agent::LearnerError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("checkpoint {path}: writing the caller's files: {source}")]
    Contents {
        path: PathBuf,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// The caller's files written into a checkpoint's temporary directory before
/// it is renamed into place (the replay buffer), so they are replaced with it.
pub type Contents<'a> = dyn Fn(&Path) -> Result<(), Box<dyn std::error::Error + Send + Sync>> + 'a;

/// No files of the caller's.
pub fn no_contents(_: &Path) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    Ok(())
}

/// Puts back a checkpoint whose swap was interrupted: `dir` missing, `dir.old`
/// (the previous checkpoint, complete) present.
pub fn recover_interrupted(dir: &Path) -> Result<(), CheckpointError> {
    let old = dir.with_extension("old");
    if !dir.exists() && old.join("meta.json").exists() {
        std::fs::rename(&old, dir).map_err(io(dir))?;
    }
    Ok(())
}

#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    format: u32,
    net: NetConfig,
    cfg: Td3OeConfig,
    /// Residual RL's own settings; absent for the TD3 learners.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    residual: Option<ResidualConfig>,
    updates: usize,
    actor_opt_t: usize,
    critic_opt_t: usize,
    /// Residual RL's temperature optimiser.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    temperature_opt_t: Option<usize>,
    rng_seed: [u8; 32],
    rng_stream: u64,
    /// u128 as a decimal string (JSON numbers cannot hold it).
    rng_word_pos: String,
    /// Caller's own state (training step, episode counters...).
    extra: serde_json::Value,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn moments(opt: &Adam) -> HashMap<String, Tensor> {
    let mut h = HashMap::new();
    for (k, (name, _)) in opt.vars.iter().enumerate() {
        h.insert(format!("m/{name}"), opt.m[k].clone());
        h.insert(format!("v/{name}"), opt.v[k].clone());
    }
    h
}

fn restore_moments(
    opt: &mut Adam,
    saved: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<(), CheckpointError> {
    for (k, (name, var)) in opt.vars.iter().enumerate() {
        for (slot, prefix) in [(0, "m"), (1, "v")] {
            let key = format!("{prefix}/{name}");
            let t = saved.get(&key).ok_or_else(|| CheckpointError::Layout {
                path: path.to_path_buf(),
                message: format!("optimiser state {key} is missing"),
            })?;
            if t.dims() != var.dims() {
                return Err(CheckpointError::Layout {
                    path: path.to_path_buf(),
                    message: format!("{key}: expected {:?}, found {:?}", var.dims(), t.dims()),
                });
            }
            if slot == 0 {
                opt.m[k] = t.clone();
            } else {
                opt.v[k] = t.clone();
            }
        }
    }
    Ok(())
}

fn load_vars(vm: &candle_nn::VarMap, file: &Path) -> Result<(), CheckpointError> {
    let saved = candle_core::safetensors::load(file, &candle_core::Device::Cpu)?;
    let data = vm.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let t = saved.get(name).ok_or_else(|| CheckpointError::Layout {
            path: file.to_path_buf(),
            message: format!("weight {name} is missing"),
        })?;
        if t.dims() != var.dims() {
            return Err(CheckpointError::Layout {
                path: file.to_path_buf(),
                message: format!("{name}: expected {:?}, found {:?}", var.dims(), t.dims()),
            });
        }
        var.set(t)?;
    }
    if let Some(extra) = saved.keys().find(|k| !data.contains_key(*k)) {
        return Err(CheckpointError::Layout {
            path: file.to_path_buf(),
            message: format!("unexpected weight {extra}"),
        });
    }
    Ok(())
}

/// What a learner hands to [`write_checkpoint`].
struct Saved<'a> {
    vars: &'a VarMap,
    target_vars: &'a VarMap,
    /// (file stem, optimiser): actor, critic and, for Residual, temperature.
    opts: Vec<(&'static str, &'a Adam)>,
    meta: Meta,
}

/// Write a checkpoint to `dir` (replacing any previous one atomically), with
/// the caller's `contents`; the metadata last, so a directory with
/// `meta.json` is complete.
fn write_checkpoint(
    dir: &Path,
    saved: Saved,
    contents: &Contents<'_>,
) -> Result<(), CheckpointError> {
    let tmp = dir.with_extension("partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    saved.vars.save(tmp.join("weights.safetensors"))?;
    saved.target_vars.save(tmp.join("targets.safetensors"))?;
    for (stem, opt) in &saved.opts {
        candle_core::safetensors::save(
            &moments(opt),
            tmp.join(format!("{stem}_adam.safetensors")),
        )?;
    }
    contents(&tmp).map_err(|source| CheckpointError::Contents {
        path: tmp.clone(),
        source,
    })?;
    let text = serde_json::to_string_pretty(&saved.meta).expect("metadata serialises");
    std::fs::write(tmp.join("meta.json"), text).map_err(io(&tmp))?;
    if dir.exists() {
        let old = dir.with_extension("old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        std::fs::rename(dir, &old).map_err(io(dir))?;
        std::fs::rename(&tmp, dir).map_err(io(dir))?;
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    } else {
        std::fs::rename(&tmp, dir).map_err(io(dir))?;
    }
    Ok(())
}

/// Read and check a checkpoint's metadata: format version and, if `expect` is
/// given, the network layout.
fn read_meta(dir: &Path, expect: Option<&NetConfig>) -> Result<Meta, CheckpointError> {
    let meta_path = dir.join("meta.json");
    let text = std::fs::read_to_string(&meta_path).map_err(io(&meta_path))?;
    let probe: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| CheckpointError::Meta {
            path: meta_path.clone(),
            message: e.to_string(),
        })?;
    let found = probe.get("format").and_then(|v| v.as_u64()).unwrap_or(0) as u32;
    if found != FORMAT_VERSION {
        return Err(CheckpointError::Version {
            path: dir.to_path_buf(),
            found,
        });
    }
    let meta: Meta = serde_json::from_value(probe).map_err(|e| CheckpointError::Meta {
        path: meta_path.clone(),
        message: e.to_string(),
    })?;
    if let Some(want) = expect
        && want != &meta.net
    {
        return Err(CheckpointError::Layout {
            path: dir.to_path_buf(),
            message: format!("checkpoint networks {:?}, requested {:?}", meta.net, want),
        });
    }
    Ok(meta)
}

/// Load weights, targets and each optimiser's moments and step count.
fn restore(
    dir: &Path,
    vars: &VarMap,
    target_vars: &VarMap,
    opts: Vec<(&'static str, &mut Adam, usize)>,
) -> Result<(), CheckpointError> {
    load_vars(vars, &dir.join("weights.safetensors"))?;
    load_vars(target_vars, &dir.join("targets.safetensors"))?;
    let dev = candle_core::Device::Cpu;
    for (stem, opt, t) in opts {
        let path = dir.join(format!("{stem}_adam.safetensors"));
        let saved = candle_core::safetensors::load(&path, &dev)?;
        restore_moments(opt, &saved, &path)?;
        opt.t = t;
    }
    Ok(())
}

impl Meta {
    /// The fields every learner fills the same way; optimiser step counts zero.
    fn base(
        net: &NetConfig,
        cfg: &Td3OeConfig,
        updates: usize,
        rng: &ChaCha8Rng,
        extra: serde_json::Value,
    ) -> Meta {
        Meta {
            format: FORMAT_VERSION,
            net: net.clone(),
            cfg: cfg.clone(),
            residual: None,
            updates,
            actor_opt_t: 0,
            critic_opt_t: 0,
            temperature_opt_t: None,
            rng_seed: rng.get_seed(),
            rng_stream: rng.get_stream(),
            rng_word_pos: rng.get_word_pos().to_string(),
            extra,
        }
    }
}

fn restore_rng(meta: &Meta, dir: &Path) -> Result<ChaCha8Rng, CheckpointError> {
    let word_pos: u128 = meta
        .rng_word_pos
        .parse()
        .map_err(|_| CheckpointError::Meta {
            path: dir.join("meta.json"),
            message: format!("rng_word_pos {:?} is not a number", meta.rng_word_pos),
        })?;
    let mut rng = <ChaCha8Rng as rand::SeedableRng>::from_seed(meta.rng_seed);
    rng.set_stream(meta.rng_stream);
    rng.set_word_pos(word_pos);
    Ok(rng)
}

impl Td3Oe {
    /// Write a checkpoint to `dir` (replacing any previous one atomically),
    /// with the caller's `extra` state and files (`contents`).
    pub fn save_checkpoint(
        &self,
        dir: &Path,
        extra: serde_json::Value,
        contents: &Contents<'_>,
    ) -> Result<(), CheckpointError> {
        write_checkpoint(
            dir,
            Saved {
                vars: &self.vars,
                target_vars: &self.target_vars,
                opts: vec![("actor", &self.actor_opt), ("critic", &self.critic_opt)],
                meta: Meta {
                    actor_opt_t: self.actor_opt.t,
                    critic_opt_t: self.critic_opt.t,
                    ..Meta::base(&self.net, &self.cfg, self.updates, &self.rng, extra)
                },
            },
            contents,
        )
    }

    /// Rebuild a learner from a checkpoint. `expect` (if given) is the network
    /// layout the caller wants; a checkpoint of another layout is refused.
    pub fn load_checkpoint(
        dir: &Path,
        expect: Option<&NetConfig>,
    ) -> Result<(Td3Oe, serde_json::Value), CheckpointError> {
        let meta = read_meta(dir, expect)?;
        if meta.residual.is_some() {
            return Err(CheckpointError::Layout {
                path: dir.to_path_buf(),
                message: "this is a Residual RL checkpoint, not a TD3 learner's".into(),
            });
        }
        let mut agent = Td3Oe::new(meta.cfg.clone(), meta.net.clone(), 0)?;
        restore(
            dir,
            &agent.vars,
            &agent.target_vars,
            vec![
                ("actor", &mut agent.actor_opt, meta.actor_opt_t),
                ("critic", &mut agent.critic_opt, meta.critic_opt_t),
            ],
        )?;
        agent.updates = meta.updates;
        agent.rng = restore_rng(&meta, dir)?;
        Ok((agent, meta.extra))
    }
}

impl ResidualSac {
    /// Write a checkpoint to `dir` (replacing any previous one atomically),
    /// with the caller's `extra` state and files (`contents`).
    pub fn save_checkpoint(
        &self,
        dir: &Path,
        extra: serde_json::Value,
        contents: &Contents<'_>,
    ) -> Result<(), CheckpointError> {
        write_checkpoint(
            dir,
            Saved {
                vars: &self.vars,
                target_vars: &self.target_vars,
                opts: vec![
                    ("actor", &self.actor_opt),
                    ("critic", &self.critic_opt),
                    ("temperature", &self.temperature_opt),
                ],
                meta: Meta {
                    residual: Some(self.rcfg.clone()),
                    actor_opt_t: self.actor_opt.t,
                    critic_opt_t: self.critic_opt.t,
                    temperature_opt_t: Some(self.temperature_opt.t),
                    ..Meta::base(&self.net, &self.cfg, self.updates, &self.rng, extra)
                },
            },
            contents,
        )
    }

    /// Rebuild a Residual RL learner from a checkpoint (see [`Td3Oe::load_checkpoint`]).
    pub fn load_checkpoint(
        dir: &Path,
        expect: Option<&NetConfig>,
    ) -> Result<(ResidualSac, serde_json::Value), CheckpointError> {
        let meta = read_meta(dir, expect)?;
        let (Some(rcfg), Some(temperature_t)) = (meta.residual.clone(), meta.temperature_opt_t)
        else {
            return Err(CheckpointError::Layout {
                path: dir.to_path_buf(),
                message: "this is a TD3 learner's checkpoint, not Residual RL's".into(),
            });
        };
        let mut agent = ResidualSac::new(meta.cfg.clone(), rcfg, meta.net.clone(), 0)?;
        restore(
            dir,
            &agent.vars,
            &agent.target_vars,
            vec![
                ("actor", &mut agent.actor_opt, meta.actor_opt_t),
                ("critic", &mut agent.critic_opt, meta.critic_opt_t),
                ("temperature", &mut agent.temperature_opt, temperature_t),
            ],
        )?;
        agent.updates = meta.updates;
        agent.rng = restore_rng(&meta, dir)?;
        Ok((agent, meta.extra))
    }
}
