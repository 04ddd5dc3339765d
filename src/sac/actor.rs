//! The policy network: an [`Mlp`] with one member whose last layer emits `[mean | log_std]` of
//! a diagonal Gaussian (both heads in one matmul), squashed by tanh (the paper's eq. 9).
use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::distribution::SquashedGaussian;
use crate::config::{ActorShape, SacConfig};
use crate::nn::{Kernels, Mlp};
use anyhow::ensure;

/// The network of `shape`: `[obs_dim, hidden.., 2 act_dim]`, parameters from `vb` (drawn in
/// the same order for every learner, so a shape and a seed give the same first actor).
fn shape_mlp(shape: &ActorShape, vb: &VarBuilder, obs_dim: usize, act_dim: usize, kernels: Kernels) -> anyhow::Result<Mlp> {
    let mut sizes = vec![obs_dim];
    sizes.extend(shape.hidden);
    sizes.push(2 * act_dim);
    Mlp::with_out_init(vb, &sizes, 1, shape.activation, kernels, shape.out_init_scale)
}

/// The policy network: an MLP giving `[mean | log_std]` of a diagonal Gaussian whose sample is
/// squashed by tanh (the paper's eq. 9). `log_std` is clamped to `[log_std_min, log_std_max]`.
#[derive(Debug, Clone)]
pub struct Actor {
    pub(crate) mlp: Mlp,
    pub(crate) act_dim: usize,
    pub(crate) log_std_min: f64,
    pub(crate) log_std_max: f64,
}
impl Actor {
    /// The actor of `cfg` (`[obs_dim, actor_hidden.., 2 act_dim]`), parameters from `vb`.
    pub fn new(vb: &VarBuilder, obs_dim: usize, act_dim: usize, cfg: &SacConfig, kernels: Kernels) -> anyhow::Result<Self> {
        let mlp = shape_mlp(&cfg.actor_shape(), vb, obs_dim, act_dim, kernels)?.with_precision(cfg.matmul);
        Self::from_mlp(mlp, act_dim, cfg.log_std_min, cfg.log_std_max)
    }

    /// The actor of `shape`, f32 matmuls, parameters from `vb` (a learner other than SAC's:
    /// `apg`, whose section holds the shape).
    pub fn with_shape(vb: &VarBuilder, obs_dim: usize, act_dim: usize, shape: &ActorShape, kernels: Kernels) -> anyhow::Result<Self> {
        let mlp = shape_mlp(shape, vb, obs_dim, act_dim, kernels)?;
        Self::from_mlp(mlp, act_dim, shape.log_std_min, shape.log_std_max)
    }

    /// An actor from an MLP with one member and `2 * act_dim` outputs.
    pub fn from_mlp(mlp: Mlp, act_dim: usize, log_std_min: f64, log_std_max: f64) -> anyhow::Result<Self> {
        ensure!(mlp.members == 1, "an actor is a single network");
        let out = *mlp.sizes().last().unwrap_or(&0);
        ensure!(out == 2 * act_dim, "actor outputs {out} values, expected 2 * act_dim = {}", 2 * act_dim);
        ensure!(log_std_min < log_std_max, "log_std_min {log_std_min} must be below log_std_max {log_std_max}");
        Ok(Self { mlp, act_dim, log_std_min, log_std_max })
    }

    pub fn obs_dim(&self) -> usize {
        self.mlp.sizes()[0]
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// Replace the network's parameters (order of `Mlp::params`; shapes checked): a learner
    /// other than SAC's (`apg`) steps the actor through this.
    pub fn set_params(&mut self, params: Vec<Tensor>) -> anyhow::Result<()> {
        self.mlp.set_params(params)
    }

    /// `[B, 2 * act_dim]`: `[mean | unclamped log_std]`.
    pub fn head(&self, obs: &Tensor) -> anyhow::Result<Tensor> {
        Ok(self.mlp.forward(obs)?.squeeze(0)?)
    }

    /// The action distribution at `obs`.
    pub fn distribution(&self, obs: &Tensor) -> anyhow::Result<SquashedGaussian> {
        SquashedGaussian::with_kernels(&self.head(obs)?, self.act_dim, self.log_std_min, self.log_std_max, self.mlp.kernels)
    }

    /// `tanh(mean)`, `[B, act_dim]`, in `[-1, 1]`.
    ///
    /// Always in f32, whatever `sac.matmul` the training used: the deterministic policy is what
    /// is evaluated and exported, so every evaluation of it (during training, of the exported
    /// file, elsewhere) computes the same actions.
    pub fn deterministic(&self, obs: &Tensor) -> anyhow::Result<Tensor> {
        let f32_net = self.mlp.clone().with_precision(crate::config::MatmulPrecision::F32);
        let head = f32_net.forward(obs)?.squeeze(0)?;
        Ok(head.narrow(1, 0, self.act_dim)?.tanh()?)
    }
}
