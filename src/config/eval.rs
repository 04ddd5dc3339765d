//! `[eval]`: the fixed evaluation set, the selection set and the metrics' thresholds.
use serde::{Deserialize, Serialize};

use super::{require, Bound};
use super::Backend;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Start/target pairs of the fixed evaluation set.
    pub episodes: usize,
    /// Seed of the evaluation set (apart from the training seed: every run sees the same pairs).
    pub seed: u64,
    /// Success threshold on the final error (m): 1 cm.
    pub success_threshold: f64,
    /// Fraction of the episode, at its end, the final error is averaged over: 10%.
    pub final_fraction: f64,
    /// Tension margin for a target to count as holdable at rest (fraction of t_hi kept free).
    pub hold_margin: f64,
    /// Pairs of the selection set (`train.select_best`), drawn with seed `seed + 1`.
    pub select_episodes: usize,
    /// The env the evaluations during and after training run on: `train` (the training
    /// backend), `cpu` (the f64 reference: for a hundred pairs far cheaper than a dispatch per
    /// step on a software adapter) or `gpu`.
    pub backend: EvalBackend,
    /// Time (s) from the start of an episode after which a path's tracking error counts
    /// toward its RMS and maximum (the approach onto the path is left out): 1 s.
    pub settle_time_s: f64,
}

/// Where evaluations run (`eval.backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum EvalBackend {
    /// The training backend (`train.backend`).
    #[default]
    Train,
    Cpu,
    Gpu,
}

impl super::Config {
    /// The backend evaluations run on (`eval.backend`, resolved).
    pub fn eval_backend(&self) -> Backend {
        match self.eval.backend {
            EvalBackend::Train => self.train.backend,
            EvalBackend::Cpu => Backend::Cpu,
            EvalBackend::Gpu => Backend::Gpu,
        }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes: 100,
            seed: 12345,
            success_threshold: 0.01,
            final_fraction: 0.1,
            hold_margin: 0.0,
            select_episodes: 50,
            backend: EvalBackend::Train,
            settle_time_s: 1.0,
        }
    }
}

impl EvalConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        require(&[("eval.success_threshold", self.success_threshold)], Bound::Positive)?;
        require(&[("eval.settle_time_s", self.settle_time_s)], Bound::NonNegative)?;
        if self.episodes == 0 {
            return Err("`eval.episodes` must be at least 1".into());
        }
        if self.select_episodes == 0 {
            return Err("`eval.select_episodes` must be at least 1".into());
        }
        if !(self.final_fraction > 0.0 && self.final_fraction <= 1.0) {
            return Err(format!("`eval.final_fraction` must be in (0, 1], got {}", self.final_fraction));
        }
        if !(self.hold_margin >= 0.0 && self.hold_margin < 1.0) {
            return Err(format!("`eval.hold_margin` must be in [0, 1), got {}", self.hold_margin));
        }
        Ok(())
    }
}
