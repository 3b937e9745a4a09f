//! Replay buffer of pooled transitions (s, a, a_e(s), r, s', a_e(s'), done), a
//! fixed-capacity ring. `done` is set only for terminal transitions; a time-limit
//! truncation is stored with done = false so that its target bootstraps.
//! a_e(s') is kept for the Residual baseline, whose policy at s' is built on the
//! expert's action there.

use candle_core::{Device, Result as CResult, Tensor};
use rand::Rng;
use std::io::{Read, Write};
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum ReplayError {
    #[error("observation has {got} values, the buffer stores {expected}")]
    WrongSize { expected: usize, got: usize },
    #[error("action has {got} values, the buffer stores {expected}")]
    WrongActionSize { expected: usize, got: usize },
    #[error("{field} holds a non-finite value")]
    NonFinite { field: &'static str },
    #[error("cannot sample {batch} transitions from a buffer holding {len}")]
    TooFew { batch: usize, len: usize },
    #[error("replay file {path}: {message}")]
    File { path: String, message: String },
}

/// One transition, observations already pooled.
pub struct Transition<'a> {
    pub obs: &'a [f32],
    /// What the behaviour policy did: a command (v, w), or APPLR's parameters.
    pub action: &'a [f32],
    /// The expert's command in s and in s'.
    pub expert: [f32; 2],
    pub next_expert: [f32; 2],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub done: bool,
}

pub struct ReplayBuffer {
    dim: usize,
    action_dim: usize,
    capacity: usize,
    len: usize,
    head: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    expert: Vec<f32>,
    next_expert: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<f32>,
}

/// A minibatch as tensors: obs/next_obs [B, dim], action [B, A], expert and
/// next_expert [B, 2], reward/done [B, 1].
pub struct Batch {
    pub obs: Tensor,
    pub action: Tensor,
    pub expert: Tensor,
    pub next_expert: Tensor,
    pub reward: Tensor,
    pub next_obs: Tensor,
    pub done: Tensor,
}

const MAGIC: &[u8; 8] = b"TTHRRPL1";

impl ReplayBuffer {
    pub fn new(dim: usize, action_dim: usize, capacity: usize) -> Self {
        ReplayBuffer {
            dim,
            action_dim,
            capacity,
            len: 0,
            head: 0,
            obs: vec![0.0; dim * capacity],
            next_obs: vec![0.0; dim * capacity],
            action: vec![0.0; action_dim * capacity],
            expert: vec![0.0; 2 * capacity],
            next_expert: vec![0.0; 2 * capacity],
            reward: vec![0.0; capacity],
            done: vec![0.0; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Validate and store; the oldest transition is overwritten when full.
    pub fn push(&mut self, t: &Transition) -> Result<(), ReplayError> {
        for o in [t.obs, t.next_obs] {
            if o.len() != self.dim {
                return Err(ReplayError::WrongSize {
                    expected: self.dim,
                    got: o.len(),
                });
            }
        }
        if t.action.len() != self.action_dim {
            return Err(ReplayError::WrongActionSize {
                expected: self.action_dim,
                got: t.action.len(),
            });
        }
        let checks: [(&'static str, bool); 6] = [
            ("obs", t.obs.iter().all(|v| v.is_finite())),
            ("next_obs", t.next_obs.iter().all(|v| v.is_finite())),
            ("action", t.action.iter().all(|v| v.is_finite())),
            ("expert", t.expert.iter().all(|v| v.is_finite())),
            ("next_expert", t.next_expert.iter().all(|v| v.is_finite())),
            ("reward", t.reward.is_finite()),
        ];
        if let Some((field, _)) = checks.iter().find(|(_, ok)| !ok) {
            return Err(ReplayError::NonFinite { field });
        }
        let i = self.head;
        let (d, a) = (self.dim, self.action_dim);
        self.obs[i * d..(i + 1) * d].copy_from_slice(t.obs);
        self.next_obs[i * d..(i + 1) * d].copy_from_slice(t.next_obs);
        self.action[a * i..a * (i + 1)].copy_from_slice(t.action);
        self.expert[2 * i..2 * i + 2].copy_from_slice(&t.expert);
        self.next_expert[2 * i..2 * i + 2].copy_from_slice(&t.next_expert);
        self.reward[i] = t.reward;
        self.done[i] = if t.done { 1.0 } else { 0.0 };
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        Ok(())
    }

    /// Transition `i` (storage order): (action, expert, reward, done).
    pub fn get(&self, i: usize) -> Option<(&[f32], [f32; 2], f32, bool)> {
        if i >= self.len {
            return None;
        }
        let a = self.action_dim;
        Some((
            &self.action[a * i..a * (i + 1)],
            [self.expert[2 * i], self.expert[2 * i + 1]],
            self.reward[i],
            self.done[i] > 0.5,
        ))
    }

    /// Uniform minibatch (with replacement) drawn from `rng`.
    pub fn sample<R: Rng>(
        &self,
        rng: &mut R,
        batch: usize,
        dev: &Device,
    ) -> Result<CResult<Batch>, ReplayError> {
        if self.len == 0 || batch == 0 {
            return Err(ReplayError::TooFew {
                batch,
                len: self.len,
            });
        }
        let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..self.len)).collect();
        let gather = |src: &[f32], w: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(batch * w);
            for &i in &idx {
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            out
        };
        let t = |v: Vec<f32>, w: usize| Tensor::from_vec(v, (batch, w), dev);
        let a = self.action_dim;
        Ok((|| {
            Ok(Batch {
                obs: t(gather(&self.obs, self.dim), self.dim)?,
                action: t(gather(&self.action, a), a)?,
                expert: t(gather(&self.expert, 2), 2)?,
                next_expert: t(gather(&self.next_expert, 2), 2)?,
                reward: t(gather(&self.reward, 1), 1)?,
                next_obs: t(gather(&self.next_obs, self.dim), self.dim)?,
                done: t(gather(&self.done, 1), 1)?,
            })
        })())
    }

    /// Write the buffer (header, then the arrays as little-endian f32) to `path`
    /// through a temporary file and a rename, so a crash mid-write keeps the old one.
    pub fn save(&self, path: &Path) -> Result<(), ReplayError> {
        let err = |e: std::io::Error| ReplayError::File {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        let tmp = path.with_extension("partial");
        let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(err)?);
        w.write_all(MAGIC).map_err(err)?;
        for v in [
            self.dim,
            self.action_dim,
            self.capacity,
            self.len,
            self.head,
        ] {
            w.write_all(&(v as u64).to_le_bytes()).map_err(err)?;
        }
        let n = self.len;
        for (arr, width) in self.arrays() {
            for x in &arr[..n * width] {
                w.write_all(&x.to_le_bytes()).map_err(err)?;
            }
        }
        w.into_inner()
            .map_err(|e| err(e.into_error()))?
            .sync_all()
            .map_err(err)?;
        std::fs::rename(&tmp, path).map_err(err)
    }

    /// Read a buffer written by [`ReplayBuffer::save`]; its observation and action
    /// sizes must be `dim` and `action_dim`.
    pub fn load(path: &Path, dim: usize, action_dim: usize) -> Result<Self, ReplayError> {
        let bad = |m: String| ReplayError::File {
            path: path.display().to_string(),
            message: m,
        };
        let mut r =
            std::io::BufReader::new(std::fs::File::open(path).map_err(|e| bad(e.to_string()))?);
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic).map_err(|e| bad(e.to_string()))?;
        if &magic != MAGIC {
            return Err(bad("not a Tether replay file".into()));
        }
        let mut word = || -> Result<usize, ReplayError> {
            let mut b = [0u8; 8];
            r.read_exact(&mut b).map_err(|e| bad(e.to_string()))?;
            Ok(u64::from_le_bytes(b) as usize)
        };
        let (d, a, cap, len, head) = (word()?, word()?, word()?, word()?, word()?);
        if d != dim || a != action_dim {
            return Err(bad(format!(
                "holds observations of {d} and actions of {a}, expected {dim} and {action_dim}"
            )));
        }
        if len > cap || head >= cap.max(1) || cap == 0 {
            return Err(bad(format!(
                "inconsistent header (capacity {cap}, len {len}, head {head})"
            )));
        }
        let mut buf = ReplayBuffer::new(d, a, cap);
        buf.len = len;
        buf.head = head;
        let widths = [d, d, a, 2, 2, 1, 1];
        let mut bytes = [0u8; 4];
        for (k, width) in widths.iter().enumerate() {
            let arr = buf.array_mut(k);
            for x in arr[..len * width].iter_mut() {
                r.read_exact(&mut bytes)
                    .map_err(|e| bad(format!("truncated: {e}")))?;
                *x = f32::from_le_bytes(bytes);
            }
        }
        Ok(buf)
    }

    fn arrays(&self) -> [(&[f32], usize); 7] {
        [
            (&self.obs, self.dim),
            (&self.next_obs, self.dim),
            (&self.action, self.action_dim),
            (&self.expert, 2),
            (&self.next_expert, 2),
            (&self.reward, 1),
            (&self.done, 1),
        ]
    }

    fn array_mut(&mut self, k: usize) -> &mut [f32] {
        match k {
            0 => &mut self.obs,
            1 => &mut self.next_obs,
            2 => &mut self.action,
            3 => &mut self.expert,
            4 => &mut self.next_expert,
            5 => &mut self.reward,
            _ => &mut self.done,
        }
    }
}
