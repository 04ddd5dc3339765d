//! Soft Actor-Critic in candle, on the networks, kernels and Adam of `nn/`. Who uses whom,
//! bottom up:
//!
//! - [`distribution`]: the squashed Gaussian of the paper's eq. 9 and its log-density;
//! - [`actor`] (the tanh-Gaussian policy), [`critic`] (the twin critics), [`export`] (the actor
//!   as a file a user loads elsewhere);
//! - [`losses`]: critic target, critic, actor and temperature losses as pure functions;
//! - [`learner`]: the [`Learner`] that owns all state, orders the steps, saves and loads it.
pub mod actor;
pub mod critic;
pub mod distribution;
pub mod export;
pub mod learner;
pub mod losses;

pub use crate::config::SacConfig;
pub use actor::Actor;
pub use critic::Critic;
pub use learner::{Learner, UpdateStats};

use candle_core::Tensor;

/// A batch of transitions on the training device (f32).
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, obs_dim]`.
    pub obs: Tensor,
    /// `[B, act_dim]`, in `[-1, 1]`.
    pub action: Tensor,
    /// `[B]`.
    pub reward: Tensor,
    /// `[B, obs_dim]`: the observation after the action (the real final observation on a
    /// truncation, not the auto-reset one).
    pub next_obs: Tensor,
    /// `[B]`, 0 or 1: the episode ended in a terminal state (no bootstrap). Truncations are 0.
    pub terminated: Tensor,
}

impl Batch {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.obs.dims().first().copied().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Errors unless the shapes agree with `obs_dim`, `act_dim` and each other.
    pub fn check(&self, obs_dim: usize, act_dim: usize) -> anyhow::Result<()> {
        let b = self.len();
        anyhow::ensure!(b > 0, "empty batch");
        let want: [(&str, &Tensor, Vec<usize>); 5] = [
            ("obs", &self.obs, vec![b, obs_dim]),
            ("action", &self.action, vec![b, act_dim]),
            ("reward", &self.reward, vec![b]),
            ("next_obs", &self.next_obs, vec![b, obs_dim]),
            ("terminated", &self.terminated, vec![b]),
        ];
        for (name, t, shape) in want {
            anyhow::ensure!(t.dims() == shape.as_slice(), "batch.{name} has shape {:?}, expected {shape:?}", t.dims());
            anyhow::ensure!(t.dtype() == candle_core::DType::F32, "batch.{name} is {:?}, expected f32", t.dtype());
        }
        Ok(())
    }

    /// Rows `start..start + len` (views, no copy).
    pub fn rows(&self, start: usize, len: usize) -> anyhow::Result<Batch> {
        Ok(Batch {
            obs: self.obs.narrow(0, start, len)?,
            action: self.action.narrow(0, start, len)?,
            reward: self.reward.narrow(0, start, len)?,
            next_obs: self.next_obs.narrow(0, start, len)?,
            terminated: self.terminated.narrow(0, start, len)?,
        })
    }

    /// The batch in consecutive blocks of at most `chunk_rows` rows, with their row ranges.
    pub fn row_chunks(&self, chunk_rows: usize) -> anyhow::Result<Vec<(std::ops::Range<usize>, Batch)>> {
        losses::row_ranges(self.len(), chunk_rows)
            .into_iter()
            .map(|r| Ok((r.clone(), self.rows(r.start, r.len())?)))
            .collect()
    }

    /// The five tensors, in field order.
    pub fn tensors(&self) -> [&Tensor; 5] {
        [&self.obs, &self.action, &self.reward, &self.next_obs, &self.terminated]
    }
}
