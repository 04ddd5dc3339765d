//! `[train]`: the learner's loop: how many environments and updates, budgets, intervals, the
//! learning-rate schedule, the stop rules and the threads.
use serde::{Deserialize, Serialize};

use super::{require, Bound};

/// Which batched environment implementation steps the robots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// WGSL compute shader through wgpu (any adapter, lavapipe included).
    Gpu,
    /// The f64 CPU reference.
    Cpu,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    Constant,
    Linear,
}

/// Where candle runs the learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LearnerDevice {
    Cpu,
    Cuda,
}

/// What learns the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Soft Actor-Critic from replayed transitions (the paper's; `sac`).
    #[default]
    Sac,
    /// Analytic policy gradients: the deterministic actor trained by backpropagation through
    /// the differentiated physics over `apg.horizon` steps (`apg`; Brax's APG).
    Apg,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// `sac` (the paper) or `apg`.
    pub algorithm: Algorithm,
    /// Environments stepped in lockstep (N). The paper: 1.
    pub num_envs: usize,
    /// Gradient updates per iteration (G). The paper: 1.
    pub updates_per_iter: usize,
    /// Batch size of each update (B). Table 1: 256.
    pub batch_size: usize,
    /// Total environment steps (all environments together). Table 1: 200k.
    pub total_env_steps: u64,
    /// Env steps collected with uniform random actions before learning starts. stable-baselines: 100.
    pub learning_starts: u64,
    /// Replay capacity (transitions). stable-baselines: 50 000.
    pub buffer_size: usize,
    pub backend: Backend,
    pub device: LearnerDevice,
    pub seed: u64,
    /// Log a metrics row every this many env steps.
    pub log_interval: u64,
    /// Evaluate every this many env steps (0: only at the end).
    pub eval_interval: u64,
    /// Checkpoint every this many env steps (0: only at the end).
    pub checkpoint_interval: u64,
    /// Keep the replay buffer in checkpoints (exact resume).
    pub checkpoint_replay: bool,
    /// Stop after this many seconds of wall time (0: no limit); the run ends with a final eval.
    pub max_wall_s: f64,
    /// Keep the policy that scores best on the selection set (`eval.select_episodes` pairs drawn
    /// with seed `eval.seed + 1`, apart from the evaluation set) at each evaluation; export it as
    /// policy.safetensors (the last one as last_policy.safetensors). SB3's EvalCallback does the same.
    pub select_best: bool,
    /// Learning-rate schedule over `total_env_steps`: `constant` (the paper) or `linear` decay
    /// from the configured rates to `lr_final_fraction` of them.
    pub lr_schedule: LrSchedule,
    pub lr_final_fraction: f64,
    /// Episode length of the training environments (0: `task.episode_steps`). Shorter training
    /// episodes see more start/target pairs; evaluation always runs `task.episode_steps`.
    pub episode_steps: u32,
    /// End the run at the first evaluation whose final error on the holdable targets is at most
    /// this (m) and whose success on them is at least `stop_success` (0: never; the run then
    /// ends at `total_env_steps` or `max_wall_s`).
    pub stop_final_error: f64,
    /// The success on the holdable targets `stop_final_error` also asks for (fraction).
    pub stop_success: f64,
    /// Threads each gradient update is split over (its rows, CPU learner): 0 for every core this
    /// process may run on; more than that is clamped to it (with a note). For a given count a
    /// run is deterministic; the count changes the order of the gradient sums.
    pub threads: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Sac,
            num_envs: 1,
            updates_per_iter: 1,
            batch_size: 256,
            total_env_steps: 200_000,
            learning_starts: 100,
            buffer_size: 50_000,
            backend: Backend::Cpu,
            device: LearnerDevice::Cpu,
            seed: 0,
            log_interval: 4000,
            eval_interval: 20_000,
            checkpoint_interval: 20_000,
            checkpoint_replay: true,
            max_wall_s: 0.0,
            select_best: false,
            lr_schedule: LrSchedule::Constant,
            lr_final_fraction: 0.1,
            episode_steps: 0,
            stop_final_error: 0.0,
            stop_success: 0.0,
            threads: 0,
        }
    }
}

impl TrainConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.num_envs == 0 {
            return Err("`train.num_envs` must be at least 1".into());
        }
        if self.batch_size == 0 {
            return Err("`train.batch_size` must be at least 1".into());
        }
        if self.buffer_size < self.num_envs {
            return Err(format!(
                "`train.buffer_size` ({}) must hold at least one step of all `train.num_envs` ({})",
                self.buffer_size, self.num_envs
            ));
        }
        if self.buffer_size < self.batch_size {
            return Err(format!(
                "`train.buffer_size` ({}) is smaller than `train.batch_size` ({}): a batch would repeat transitions",
                self.buffer_size, self.batch_size
            ));
        }
        if (self.buffer_size as u64) < self.learning_starts {
            return Err(format!(
                "`train.buffer_size` ({}) is smaller than `train.learning_starts` ({}): the random warm-up would overwrite itself",
                self.buffer_size, self.learning_starts
            ));
        }
        if self.log_interval == 0 {
            return Err("`train.log_interval` must be at least 1".into());
        }
        if !(self.lr_final_fraction >= 0.0 && self.lr_final_fraction <= 1.0) {
            return Err(format!("`train.lr_final_fraction` must be in [0, 1], got {}", self.lr_final_fraction));
        }
        if !(self.max_wall_s >= 0.0) {
            return Err(format!("`train.max_wall_s` must be >= 0, got {}", self.max_wall_s));
        }
        require(&[("train.stop_final_error", self.stop_final_error)], Bound::NonNegative)?;
        if !(0.0..=1.0).contains(&self.stop_success) {
            return Err(format!("`train.stop_success` must be in [0, 1], got {}", self.stop_success));
        }
        Ok(())
    }
}
