//! SAC hyperparameters. Defaults are the stable-baselines SAC defaults the paper ran (NOTES.md),
//! with Table 1's learning rate and network sizes.
use serde::{Deserialize, Serialize};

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
        }
    }
}
