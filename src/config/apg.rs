//! `[apg]`: analytic policy gradients (`train.algorithm = "apg"`).
use serde::{Deserialize, Serialize};

use super::{require, Bound};

/// Analytic policy gradients (`train.algorithm = "apg"`): each iteration rolls the deterministic
/// actor out from `train.num_envs` fresh start/target pairs for `horizon` steps on the f64
/// reference physics, backpropagates the mean reward (the task's reward, `task.reward` and its
/// penalties) through the steps (their Jacobians, `env::jacobian`) and the actor, and takes one
/// Adam step. The actor's shape is `sac.actor_hidden` / `sac.activation` /
/// `sac.actor_out_init_scale`, the network SAC trains and `cspr eval` runs; its log-std head is
/// not trained. An iteration counts `num_envs * horizon` env steps against `train.*`'s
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
}

impl Default for ApgConfig {
    fn default() -> Self {
        Self {
            horizon: 400,
            lr: 1e-3,
            grad_clip: 1.0,
            grad_discount: 1.0,
            terminal_steps: 0,
            tail_envs: 0,
            tail_weight: 1.0,
        }
    }
}

impl ApgConfig {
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
        require(&[("apg.tail_weight", self.tail_weight)], Bound::NonNegative)
    }
}
