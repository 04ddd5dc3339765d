//! `[apg]`: analytic policy gradients (`train.algorithm = "apg"`).
use serde::{Deserialize, Serialize};

use super::{check_layers, require, Activation, Bound, SacConfig};

/// What computes the actor's passes inside an APG rollout (`apg.actor_backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ApgActorBackend {
    /// `nn::native`: plain f32 passes over fixed blocks of pairs (`apg::native`), each block's
    /// rollout and backward pass on one thread; the same bits for any thread count.
    Native,
    /// candle's `Mlp`, one pass over all pairs per step (the reference; the arithmetic of the
    /// runs made before the native path).
    Candle,
}

/// Analytic policy gradients (`train.algorithm = "apg"`): each iteration rolls the deterministic
/// actor out from `train.num_envs` fresh start/target pairs for `horizon` steps on the f64
/// reference physics, backpropagates the mean reward (the task's reward, `task.reward` and its
/// penalties) through the steps (their Jacobians, `env::jacobian`) and the actor, and takes one
/// Adam step. The actor is SAC's network (`cspr eval` runs either), of this section's shape
/// (`actor_hidden`, `activation`, `actor_out_init_scale`; nothing of `[sac]` is used); its
/// log-std head is not trained. An iteration counts `num_envs * horizon` env steps against `train.*`'s
/// intervals and limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApgConfig {
    /// Steps of each rollout (the gradient's horizon).
    pub horizon: usize,
    /// Adam learning rate of the actor (scaled by `train.lr_schedule`).
    pub lr: f64,
    /// Largest global norm of a gradient; longer ones are scaled down to it (0: no clipping).
    pub grad_clip: f64,
    /// Factor on the gradient carried back through each step (1: the exact gradient). Below 1,
    /// a reward k steps later weighs grad_discount^k in an action's gradient: an effective
    /// credit horizon of 1 / (1 - grad_discount) steps, trading bias for the variance that
    /// long backpropagated products of step Jacobians carry.
    pub grad_discount: f64,
    /// The reward of the horizon's last step counts this many more times: the value of the rest
    /// of an episode spent where the rollout ended, exact for a robot at rest there (0: none;
    /// `task.episode_steps - horizon`: the evaluation's whole remaining episode).
    pub terminal_steps: usize,
    /// Extra rollout pairs that first run `horizon` steps under the actor without a gradient,
    /// then roll out like the others: windows from later in the episode (where a robot settles,
    /// or fails to), which fresh pairs never reach (0: none).
    pub tail_envs: usize,
    /// Weight of a tail pair's rewards against a fresh pair's 1 (the rest of the episode that
    /// its window stands for, over the pairs that sample it).
    pub tail_weight: f64,
    /// The actor's hidden layers (Table 1: [256, 256], as `sac.actor_hidden`).
    pub actor_hidden: Vec<usize>,
    /// Hidden activation of the actor.
    pub activation: Activation,
    /// The actor's output layer starts uniform in `±scale / sqrt(fan_in)` (1: PyTorch's
    /// `nn.Linear`; 0: exactly zero, so the first policy's action is 0: with a residual action,
    /// the base controller itself).
    pub actor_out_init_scale: f64,
    /// Clamp of the actor's log-std output: untrained here, but part of the exported policy (a
    /// sampling reader of the file uses it).
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// Adam beta1.
    pub adam_beta1: f64,
    /// Adam beta2.
    pub adam_beta2: f64,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Compute with stock candle ops only (the path non-CPU devices take), even on the CPU,
    /// instead of the fused CPU kernels. For testing that path; slower.
    pub generic_kernels: bool,
    /// The actor's passes in the rollout: `native` (default: faster, the same result for any
    /// thread count) or `candle` (the reference; different f32 sums, so a different run).
    pub actor_backend: ApgActorBackend,
}

impl Default for ApgConfig {
    fn default() -> Self {
        // The actor's defaults are SAC's: one network, whichever learner trains it.
        let sac = SacConfig::default();
        Self {
            horizon: 400,
            lr: 1e-3,
            grad_clip: 1.0,
            grad_discount: 1.0,
            terminal_steps: 0,
            tail_envs: 0,
            tail_weight: 1.0,
            actor_hidden: sac.actor_hidden,
            activation: sac.activation,
            actor_out_init_scale: sac.actor_out_init_scale,
            log_std_min: sac.log_std_min,
            log_std_max: sac.log_std_max,
            adam_beta1: sac.adam_beta1,
            adam_beta2: sac.adam_beta2,
            adam_eps: sac.adam_eps,
            generic_kernels: sac.generic_kernels,
            actor_backend: ApgActorBackend::Native,
        }
    }
}

impl ApgConfig {
    /// The actor's shape: `actor_hidden`, `activation`, `actor_out_init_scale`, the log-std clamp.
    pub fn actor_shape(&self) -> super::ActorShape<'_> {
        super::ActorShape {
            hidden: &self.actor_hidden,
            activation: self.activation,
            out_init_scale: self.actor_out_init_scale,
            log_std_min: self.log_std_min,
            log_std_max: self.log_std_max,
        }
    }

    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.horizon == 0 {
            return Err("`apg.horizon` must be at least 1".into());
        }
        require(&[("apg.lr", self.lr)], Bound::Positive)?;
        require(&[("apg.grad_clip", self.grad_clip)], Bound::NonNegative)?;
        if !(self.grad_discount > 0.0 && self.grad_discount <= 1.0) {
            return Err(format!("`apg.grad_discount` must be in (0, 1], got {}", self.grad_discount));
        }
        require(&[("apg.tail_weight", self.tail_weight)], Bound::NonNegative)?;
        check_layers("apg.actor_hidden", &self.actor_hidden)?;
        require(&[("apg.actor_out_init_scale", self.actor_out_init_scale)], Bound::NonNegative)?;
        if self.log_std_min >= self.log_std_max {
            return Err("`apg.log_std_min` must be below `apg.log_std_max`".into());
        }
        Ok(())
    }
}
