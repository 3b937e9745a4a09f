//! Replay buffer of pooled transitions (s, a, a_e, r, s', done), a fixed-capacity
//! ring. `done` is set only for terminal transitions; a time-limit truncation is
//! stored with done = false so that its target bootstraps.

use candle_core::{Device, Result as CResult, Tensor};
use rand::Rng;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum ReplayError {
    #[error("observation has {got} values, the buffer stores {expected}")]
    WrongSize { expected: usize, got: usize },
    #[error("{field} holds a non-finite value")]
    NonFinite { field: &'static str },
    #[error("cannot sample {batch} transitions from a buffer holding {len}")]
    TooFew { batch: usize, len: usize },
}

/// One transition, observations already pooled.
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: [f32; 2],
    pub expert: [f32; 2],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub done: bool,
}

pub struct ReplayBuffer {
    dim: usize,
    capacity: usize,
    len: usize,
    head: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    expert: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<f32>,
}

/// A minibatch as tensors: obs/next_obs [B, dim], action/expert [B, 2], reward/done [B, 1].
pub struct Batch {
    pub obs: Tensor,
    pub action: Tensor,
    pub expert: Tensor,
    pub reward: Tensor,
    pub next_obs: Tensor,
    pub done: Tensor,
}

impl ReplayBuffer {
    pub fn new(dim: usize, capacity: usize) -> Self {
        ReplayBuffer {
            dim,
            capacity,
            len: 0,
            head: 0,
            obs: vec![0.0; dim * capacity],
            next_obs: vec![0.0; dim * capacity],
            action: vec![0.0; 2 * capacity],
            expert: vec![0.0; 2 * capacity],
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

    /// Validate and store; the oldest transition is overwritten when full.
    pub fn push(&mut self, t: &Transition) -> Result<(), ReplayError> {
        for (o, _) in [(t.obs, 0), (t.next_obs, 1)] {
            if o.len() != self.dim {
                return Err(ReplayError::WrongSize {
                    expected: self.dim,
                    got: o.len(),
                });
            }
        }
        let checks: [(&'static str, bool); 5] = [
            ("obs", t.obs.iter().all(|v| v.is_finite())),
            ("next_obs", t.next_obs.iter().all(|v| v.is_finite())),
            ("action", t.action.iter().all(|v| v.is_finite())),
            ("expert", t.expert.iter().all(|v| v.is_finite())),
            ("reward", t.reward.is_finite()),
        ];
        if let Some((field, _)) = checks.iter().find(|(_, ok)| !ok) {
            return Err(ReplayError::NonFinite { field });
        }
        let i = self.head;
        self.obs[i * self.dim..(i + 1) * self.dim].copy_from_slice(t.obs);
        self.next_obs[i * self.dim..(i + 1) * self.dim].copy_from_slice(t.next_obs);
        self.action[2 * i..2 * i + 2].copy_from_slice(&t.action);
        self.expert[2 * i..2 * i + 2].copy_from_slice(&t.expert);
        self.reward[i] = t.reward;
        self.done[i] = if t.done { 1.0 } else { 0.0 };
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        Ok(())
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
        Ok((|| {
            Ok(Batch {
                obs: t(gather(&self.obs, self.dim), self.dim)?,
                action: t(gather(&self.action, 2), 2)?,
                expert: t(gather(&self.expert, 2), 2)?,
                reward: t(gather(&self.reward, 1), 1)?,
                next_obs: t(gather(&self.next_obs, self.dim), self.dim)?,
                done: t(gather(&self.done, 1), 1)?,
            })
        })())
    }
}
