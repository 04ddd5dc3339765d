//! `[sac]`: the SAC learner's networks, losses and optimizer.
use serde::{Deserialize, Serialize};

use super::{check_layers, require, Bound};

// SAC hyperparameters. Defaults are the stable-baselines SAC defaults the paper ran (NOTES.md),
// with Table 1's learning rate and network sizes.

/// The arithmetic of the networks' matrix products on the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    /// f32 throughout (`gemm`).
    #[default]
    F32,
    /// Products of bf16-rounded inputs accumulated in f32 on the AMX tiles (Sapphire Rapids and
    /// later), where the shapes pay; f32 elsewhere, and everywhere on CPUs without AMX (detected
    /// at run time). Weights, gradients and optimizer state stay f32.
    Bf16,
}

/// Hidden-layer activation of the MLPs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Tanh,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Actor hidden layers (Table 1: [256, 256]).
    pub actor_hidden: Vec<usize>,
    /// Critic hidden layers, each of the twin critics (stable-baselines default: like the actor).
    pub critic_hidden: Vec<usize>,
    /// Hidden activation of actor and critics.
    pub activation: Activation,
    /// Lower clamp of the actor's log-std output.
    pub log_std_min: f64,
    /// Upper clamp of the actor's log-std output.
    pub log_std_max: f64,
    /// Discount factor.
    pub gamma: f64,
    /// Steps of reward summed before each bootstrap (n-step returns; 1: the one-step target of
    /// stable-baselines). The bootstrap is then discounted by gamma^n.
    pub n_step: usize,
    /// Polyak coefficient of the target critics.
    pub tau: f64,
    /// Adam learning rate of the actor (Table 1: 1e-4).
    pub lr_actor: f64,
    /// Adam learning rate of the critics (Table 1: 1e-4).
    pub lr_critic: f64,
    /// Adam learning rate of log-alpha (Table 1: 1e-4).
    pub lr_alpha: f64,
    /// Adam beta1.
    pub adam_beta1: f64,
    /// Adam beta2.
    pub adam_beta2: f64,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Learn the entropy temperature (true, 'auto') or keep `alpha_init` fixed.
    pub auto_alpha: bool,
    /// Initial (or fixed) entropy temperature.
    pub alpha_init: f64,
    /// Target entropy; None means -dim(A).
    pub target_entropy: Option<f64>,
    /// Update the target critics every this many gradient steps.
    pub target_update_interval: usize,
    /// On the CPU, run each loss over blocks of this many rows (accumulating the gradients) so
    /// that activations stay in cache; the result is the same up to summation order. 0: the
    /// whole batch at once. Other devices always take the whole batch.
    pub cpu_chunk_rows: usize,
    /// Compute with stock candle ops only (the path non-CPU devices take), even on the CPU,
    /// instead of the fused CPU kernels. For testing that path; slower.
    pub generic_kernels: bool,
    /// Matmul arithmetic on the CPU: `f32` or `bf16` (AMX tiles, f32 accumulation).
    pub matmul: MatmulPrecision,
    /// The actor's output layer starts uniform in `±scale / sqrt(fan_in)` (1: PyTorch's
    /// `nn.Linear`; 0: exactly zero, so the first policy's mean action is 0, which with a residual
    /// action is the base controller itself).
    pub actor_out_init_scale: f64,
    /// The first this many updates train the critics alone (actor and temperature fixed), so the
    /// actor starts from critics that have learned the initial policy's values (residual policy
    /// learning's burn-in; 0: none, as stable-baselines).
    pub actor_delay_updates: u64,
}

impl SacConfig {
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

    /// The discount of the critics' bootstrap: gamma^n_step.
    pub fn bootstrap_discount(&self) -> f64 {
        self.gamma.powi(self.n_step as i32)
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            activation: Activation::Relu,
            log_std_min: -20.0,
            log_std_max: 2.0,
            gamma: 0.99,
            n_step: 1,
            tau: 0.005,
            lr_actor: 1e-4,
            lr_critic: 1e-4,
            lr_alpha: 1e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            auto_alpha: true,
            alpha_init: 1.0,
            target_entropy: None,
            target_update_interval: 1,
            cpu_chunk_rows: 512,
            generic_kernels: false,
            matmul: MatmulPrecision::F32,
            actor_out_init_scale: 1.0,
            actor_delay_updates: 0,
        }
    }
}

impl SacConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        require(
            &[
                ("sac.gamma", self.gamma),
                ("sac.tau", self.tau),
                ("sac.lr_actor", self.lr_actor),
                ("sac.lr_critic", self.lr_critic),
                ("sac.lr_alpha", self.lr_alpha),
                ("sac.alpha_init", self.alpha_init),
            ],
            Bound::Positive,
        )?;
        require(&[("sac.actor_out_init_scale", self.actor_out_init_scale)], Bound::NonNegative)?;
        if !(self.gamma < 1.0) {
            return Err(format!("`sac.gamma` must be < 1, got {}", self.gamma));
        }
        if !(self.tau <= 1.0) {
            return Err(format!("`sac.tau` must be <= 1, got {}", self.tau));
        }
        if self.log_std_min >= self.log_std_max {
            return Err("`sac.log_std_min` must be below `sac.log_std_max`".into());
        }
        check_layers("sac.actor_hidden", &self.actor_hidden)?;
        check_layers("sac.critic_hidden", &self.critic_hidden)?;
        if !(1..=1000).contains(&self.n_step) {
            return Err(format!("`sac.n_step` must be in 1..=1000, got {}", self.n_step));
        }
        if self.target_update_interval == 0 {
            return Err("`sac.target_update_interval` must be at least 1".into());
        }
        Ok(())
    }
}
