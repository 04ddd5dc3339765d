//! The tanh-squashed diagonal Gaussian policy of the paper's eq. 9,
//! `a = tanh(u)`, `u ~ N(mean, std^2)`, with the change-of-variables density
//! (Haarnoja et al. 2018a, "Soft Actor-Critic: Off-Policy Maximum Entropy Deep RL with a
//! Stochastic Actor", appendix C, eq. 21):
//!
//! `log pi(a|s) = log N(u; mean, std) - sum_j log(1 - tanh(u_j)^2)`,
//!
//! where `log(1 - tanh(u)^2) = 2 (ln 2 - |u| - ln(1 + exp(-2|u|)))` is evaluated in this form,
//! which stays finite where `1 - tanh(u)^2` rounds to zero (|u| beyond ~9 in f32).
//!
//! Everything here is stock candle ops on `[B, act_dim]` tensors (small), on any device.
use anyhow::ensure;
use candle_core::Tensor;

const LN_2: f64 = std::f64::consts::LN_2;
/// `ln sqrt(2 pi)`.
const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

/// The action distribution at a batch of observations.
#[derive(Debug, Clone)]
pub struct SquashedGaussian {
    /// `[B, A]`.
    pub mean: Tensor,
    /// `[B, A]`, clamped to the configured bounds.
    pub log_std: Tensor,
    /// `[B, A]`: 1 where the clamp passes the gradient (inside the bounds, inclusive), else 0.
    clamp_pass: Tensor,
}

/// A reparameterised sample `a = tanh(mean + std * eps)` and what its backward pass needs.
#[derive(Debug, Clone)]
pub struct SquashedSample {
    /// `[B, A]` in `[-1, 1]`.
    pub action: Tensor,
    /// `[B]`: `log pi(action | s)`.
    pub log_prob: Tensor,
    /// `[B, A]`: `std * eps = u - mean`.
    std_eps: Tensor,
}

impl SquashedGaussian {
    /// From the actor's head output `[B, 2A] = [mean | log_std]` (log_std unclamped).
    pub fn from_head(head: &Tensor, act_dim: usize, log_std_min: f64, log_std_max: f64) -> anyhow::Result<Self> {
        let (_, w) = head.dims2()?;
        ensure!(w == 2 * act_dim, "actor head has {w} columns, expected {}", 2 * act_dim);
        let mean = head.narrow(1, 0, act_dim)?;
        let raw = head.narrow(1, act_dim, act_dim)?;
        let log_std = raw.clamp(log_std_min, log_std_max)?;
        let clamp_pass = log_std.eq(&raw)?.to_dtype(head.dtype())?;
        Ok(Self { mean, log_std, clamp_pass })
    }

    /// `tanh(mean)`: the deterministic action.
    pub fn mode(&self) -> anyhow::Result<Tensor> {
        Ok(self.mean.tanh()?)
    }

    /// The reparameterised sample for standard-normal noise `eps: [B, A]`.
    pub fn rsample(&self, eps: &Tensor) -> anyhow::Result<SquashedSample> {
        let std_eps = (self.log_std.exp()? * eps)?;
        let u = (&self.mean + &std_eps)?;
        let action = u.tanh()?;
        // (u - mean) / std is eps itself: use it rather than recompute it.
        let log_prob = (gaussian_log_density(eps, &self.log_std)? - tanh_log_det_jacobian(&u)?)?;
        Ok(SquashedSample { action, log_prob, std_eps })
    }

    /// `log pi(tanh(u) | s)` for a given pre-squash value `u: [B, A]`.
    pub fn log_prob_pre_tanh(&self, u: &Tensor) -> anyhow::Result<Tensor> {
        let z = ((u - &self.mean)? / self.log_std.exp()?)?;
        Ok((gaussian_log_density(&z, &self.log_std)? - tanh_log_det_jacobian(u)?)?)
    }

    /// Backward through [`SquashedGaussian::rsample`]: given `d_action = dL/d(action)` `[B, A]`
    /// and a uniform `d_log_prob = dL/d(log_prob_b)` for every row, returns
    /// `dL/d(head)` `[B, 2A]` (zero on clamped log-std entries).
    ///
    /// With `u = mean + std eps`, `a = tanh(u)`: `d log pi / du = 2 a` (from the Jacobian term;
    /// the Gaussian term depends on eps alone) and `d log pi / d log_std = -1` directly, so
    /// `du = d_action (1 - a^2) + 2 a d_log_prob`, `d mean = du`,
    /// `d log_std = du std eps - d_log_prob`.
    pub fn rsample_backward(&self, s: &SquashedSample, d_action: &Tensor, d_log_prob: f64) -> anyhow::Result<Tensor> {
        let a = &s.action;
        let du = ((d_action * a.sqr()?.affine(-1.0, 1.0)?)? + a.affine(2.0 * d_log_prob, 0.0)?)?;
        let d_log_std = ((&du * &s.std_eps)?.affine(1.0, -d_log_prob)? * &self.clamp_pass)?;
        Ok(Tensor::cat(&[&du, &d_log_std], 1)?)
    }
}

/// `sum_j log N(z_j std_j + mean_j; mean_j, std_j) = sum_j (-z_j^2 / 2 - log_std_j - ln sqrt(2 pi))`, `[B]`.
pub fn gaussian_log_density(z: &Tensor, log_std: &Tensor) -> anyhow::Result<Tensor> {
    let a = z.dim(1)? as f64;
    let s = (z.sqr()?.affine(-0.5, 0.0)? - log_std)?;
    Ok(s.sum(1)?.affine(1.0, -a * LN_SQRT_2PI)?)
}

/// `sum_j log(1 - tanh(u_j)^2) = sum_j 2 (ln 2 - |u_j| - ln(1 + exp(-2 |u_j|)))`, `[B]`.
pub fn tanh_log_det_jacobian(u: &Tensor) -> anyhow::Result<Tensor> {
    let a = u.dim(1)? as f64;
    let abs = u.abs()?;
    let softplus = abs.affine(-2.0, 0.0)?.exp()?.affine(1.0, 1.0)?.log()?;
    Ok((abs + softplus)?.sum(1)?.affine(-2.0, 2.0 * LN_2 * a)?)
}
