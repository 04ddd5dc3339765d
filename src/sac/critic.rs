//! The twin critics `Q_1, Q_2 (s, a)` of clipped double-Q: one [`Mlp`] with two members.
use anyhow::{ensure, Context};
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::nn::kernels::Kernels;
use crate::nn::mlp::{Mlp, MlpGrads, MlpTape};
use crate::config::SacConfig;

/// The twin critics `Q_1, Q_2 (s, a)`: an [`Mlp`] with two members whose input is
/// `[obs | action]` and whose output is `[2, B, 1]`.
#[derive(Debug, Clone)]
pub struct Critic {
    pub(crate) mlp: Mlp,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
}

impl Critic {
    /// The twin critics of `cfg` (`[obs_dim + act_dim, critic_hidden.., 1]`), parameters from `vb`.
    pub fn new(vb: &VarBuilder, obs_dim: usize, act_dim: usize, cfg: &SacConfig, kernels: Kernels) -> anyhow::Result<Self> {
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend(&cfg.critic_hidden);
        sizes.push(1);
        let mlp = Mlp::new(vb, &sizes, 2, cfg.activation, kernels)?.with_precision(cfg.matmul);
        Ok(Self { mlp, obs_dim, act_dim })
    }

    pub fn from_mlp(mlp: Mlp, obs_dim: usize, act_dim: usize) -> anyhow::Result<Self> {
        let sizes = mlp.sizes();
        ensure!(sizes[0] == obs_dim + act_dim, "critic input {} != obs_dim + act_dim", sizes[0]);
        ensure!(*sizes.last().unwrap_or(&0) == 1, "a critic outputs one value");
        Ok(Self { mlp, obs_dim, act_dim })
    }

    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    fn input(obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        Ok(Tensor::cat(&[obs, action], 1)?)
    }

    /// `[2, B, 1]`.
    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        self.mlp.forward(&Self::input(obs, action)?)
    }

    pub fn forward_taped(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<(Tensor, MlpTape)> {
        self.mlp.forward_taped(&Self::input(obs, action)?)
    }

    /// dL/d(params) for `d_q = dL/dQ`, `[2, B, 1]`.
    pub fn weight_grads(&self, tape: &MlpTape, d_q: &Tensor) -> anyhow::Result<MlpGrads> {
        let (g, _) = self.mlp.backward(tape, d_q, true, None)?;
        g.context("no gradients")
    }

    /// dL/d(action), `[B, act_dim]`, summed over both critics; no weight gradients.
    pub fn action_grad(&self, tape: &MlpTape, d_q: &Tensor) -> anyhow::Result<Tensor> {
        let cols = self.obs_dim..self.obs_dim + self.act_dim;
        let (_, d) = self.mlp.backward(tape, d_q, false, Some(cols))?;
        Ok(d.context("no input gradient")?.sum(0)?)
    }

    /// dL/d(action), `[B, act_dim]`, for `L = sum_b d[b] Q_{which[b]}(s_b, a_b)` (e.g. the
    /// smaller twin per row): each row runs back through its own critic only.
    pub fn action_grad_selected(&self, tape: &MlpTape, d: &[f32], which: &[u8]) -> anyhow::Result<Tensor> {
        let cols = self.obs_dim..self.obs_dim + self.act_dim;
        self.mlp.input_grad_selected(tape, d, which, cols)
    }
}
