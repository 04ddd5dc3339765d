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
//! On the CPU ([`Kernels::CpuFused`]) sampling and its backward pass are one loop each over the
//! `[B, act_dim]` values; elsewhere the same arithmetic is spelled with candle ops.
use anyhow::ensure;
use candle_core::{DType, Tensor};

use crate::nn::kernels::{cpu, Kernels};

const LN_2: f64 = std::f64::consts::LN_2;
/// `ln sqrt(2 pi)`.
const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

/// The action distribution at a batch of observations, from the actor's head output.
#[derive(Debug, Clone)]
pub struct SquashedGaussian {
    /// `[B, 2A] = [mean | unclamped log_std]`.
    head: Tensor,
    act_dim: usize,
    log_std_min: f64,
    log_std_max: f64,
    kernels: Kernels,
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
    /// `[B, A]`: 1 where the log-std clamp passes the gradient (inside the bounds, inclusive).
    clamp_pass: Tensor,
}

impl SquashedGaussian {
    /// From the actor's head output `[B, 2A] = [mean | log_std]` (log_std unclamped), with the
    /// kernels of its device.
    pub fn from_head(head: &Tensor, act_dim: usize, log_std_min: f64, log_std_max: f64) -> anyhow::Result<Self> {
        Self::with_kernels(head, act_dim, log_std_min, log_std_max, Kernels::for_device(head.device(), false))
    }

    /// Like [`SquashedGaussian::from_head`] with the kernels chosen.
    pub fn with_kernels(head: &Tensor, act_dim: usize, log_std_min: f64, log_std_max: f64, kernels: Kernels) -> anyhow::Result<Self> {
        let (_, w) = head.dims2()?;
        ensure!(w == 2 * act_dim, "actor head has {w} columns, expected {}", 2 * act_dim);
        ensure!(log_std_min <= log_std_max, "log-std bounds [{log_std_min}, {log_std_max}]");
        let kernels = if head.dtype() == DType::F32 { kernels } else { Kernels::Generic };
        let head = if kernels == Kernels::CpuFused && !head.is_contiguous() { head.contiguous()? } else { head.clone() };
        Ok(Self { head, act_dim, log_std_min, log_std_max, kernels })
    }

    /// `[B, A]`.
    pub fn mean(&self) -> anyhow::Result<Tensor> {
        Ok(self.head.narrow(1, 0, self.act_dim)?)
    }

    /// `[B, A]`, clamped to the bounds.
    pub fn log_std(&self) -> anyhow::Result<Tensor> {
        Ok(self.head.narrow(1, self.act_dim, self.act_dim)?.clamp(self.log_std_min, self.log_std_max)?)
    }

    /// `tanh(mean)`: the deterministic action.
    pub fn mode(&self) -> anyhow::Result<Tensor> {
        Ok(self.mean()?.tanh()?)
    }

    /// The reparameterised sample for standard-normal noise `eps: [B, A]`.
    pub fn rsample(&self, eps: &Tensor) -> anyhow::Result<SquashedSample> {
        let (b, a) = eps.dims2()?;
        ensure!(a == self.act_dim && b == self.head.dim(0)?, "noise {:?} for a head {:?}", eps.dims(), self.head.dims());
        if self.kernels == Kernels::CpuFused {
            return self.rsample_cpu(eps);
        }
        let raw = self.head.narrow(1, a, a)?;
        let log_std = raw.clamp(self.log_std_min, self.log_std_max)?;
        let clamp_pass = log_std.eq(&raw)?.to_dtype(self.head.dtype())?;
        let std_eps = (log_std.exp()? * eps)?;
        let u = (self.mean()? + &std_eps)?;
        let action = u.tanh()?;
        // (u - mean) / std is eps itself: use it rather than recompute it.
        let log_prob = (gaussian_log_density(eps, &log_std)? - tanh_log_det_jacobian(&u)?)?;
        Ok(SquashedSample { action, log_prob, std_eps, clamp_pass })
    }

    fn rsample_cpu(&self, eps: &Tensor) -> anyhow::Result<SquashedSample> {
        let (b, a) = eps.dims2()?;
        let eps = if eps.is_contiguous() { eps.clone() } else { eps.contiguous()? };
        let (sh, lh) = self.head.storage_and_layout();
        let (se, le) = eps.storage_and_layout();
        let head = cpu::storage_slice(&sh, lh, "actor head")?;
        let e = cpu::storage_slice(&se, le, "policy noise")?;
        let (lo, hi) = (self.log_std_min as f32, self.log_std_max as f32);
        let (c_gauss, c_jac) = ((-(a as f64) * LN_SQRT_2PI) as f32, (2.0 * LN_2 * a as f64) as f32);
        let mut action = Vec::with_capacity(b * a);
        let mut std_eps = Vec::with_capacity(b * a);
        let mut pass: Vec<f32> = Vec::with_capacity(b * a);
        let mut log_prob = Vec::with_capacity(b);
        for (h, er) in head.chunks_exact(2 * a).zip(e.chunks_exact(a)) {
            let (mut gauss, mut jac) = (0f32, 0f32);
            for j in 0..a {
                let raw = h[a + j];
                let ls = raw.max(lo).min(hi);
                let se = ls.exp() * er[j];
                let u = h[j] + se;
                action.push(u.tanh());
                std_eps.push(se);
                pass.push(if ls == raw { 1.0f32 } else { 0.0 });
                gauss += (er[j] * er[j]) * -0.5 - ls;
                let au = u.abs();
                jac += au + ((au * -2.0).exp() + 1.0).ln();
            }
            // sum_j log N(u_j) - sum_j log(1 - tanh(u_j)^2)
            log_prob.push((gauss + c_gauss) - (jac * -2.0 + c_jac));
        }
        let dev = self.head.device();
        Ok(SquashedSample {
            action: Tensor::from_vec(action, (b, a), dev)?,
            log_prob: Tensor::from_vec(log_prob, b, dev)?,
            std_eps: Tensor::from_vec(std_eps, (b, a), dev)?,
            clamp_pass: Tensor::from_vec(pass, (b, a), dev)?,
        })
    }

    /// `log pi(tanh(u) | s)` for a given pre-squash value `u: [B, A]`.
    pub fn log_prob_pre_tanh(&self, u: &Tensor) -> anyhow::Result<Tensor> {
        let log_std = self.log_std()?;
        let z = ((u - self.mean()?)? / log_std.exp()?)?;
        Ok((gaussian_log_density(&z, &log_std)? - tanh_log_det_jacobian(u)?)?)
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
        ensure!(d_action.dims() == s.action.dims(), "d_action {:?} for actions {:?}", d_action.dims(), s.action.dims());
        if self.kernels == Kernels::CpuFused {
            let (b, a) = s.action.dims2()?;
            let d_action = if d_action.is_contiguous() { d_action.clone() } else { d_action.contiguous()? };
            let (sa, la) = s.action.storage_and_layout();
            let (se, le) = s.std_eps.storage_and_layout();
            let (sp, lp) = s.clamp_pass.storage_and_layout();
            let (sd, ld) = d_action.storage_and_layout();
            let act = cpu::storage_slice(&sa, la, "sampled action")?;
            let se = cpu::storage_slice(&se, le, "std eps")?;
            let pass = cpu::storage_slice(&sp, lp, "clamp mask")?;
            let da = cpu::storage_slice(&sd, ld, "action gradient")?;
            let (c, c2) = (d_log_prob as f32, (2.0 * d_log_prob) as f32);
            let mut out = Vec::with_capacity(2 * b * a);
            for r in 0..b {
                let row = r * a..(r + 1) * a;
                let du = |j: usize| da[j] * (1.0 - act[j] * act[j]) + act[j] * c2;
                out.extend(row.clone().map(du));
                out.extend(row.map(|j| (du(j) * se[j] - c) * pass[j]));
            }
            return Ok(Tensor::from_vec(out, (b, 2 * a), self.head.device())?);
        }
        let a = &s.action;
        let du = ((d_action * a.sqr()?.affine(-1.0, 1.0)?)? + a.affine(2.0 * d_log_prob, 0.0)?)?;
        let d_log_std = ((&du * &s.std_eps)?.affine(1.0, -d_log_prob)? * &s.clamp_pass)?;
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
