//! The SAC losses as pure functions of the networks and a batch: each returns its value and the
//! gradient the learner applies; none changes anything. The learner ([`super::Learner`]) orders
//! the steps.
//!
//! Equations: the paper's (Vu & Alsmadi) eq. 13 (actor objective), eq. 14 (Bellman equation of
//! the critics), with the clipped double-Q and entropy terms of Haarnoja et al. 2018b, "Soft
//! Actor-Critic Algorithms and Applications", arXiv:1812.05905 (eq. 5 critic, eq. 7 / 9 actor,
//! eq. 18 temperature), in the form stable-baselines computes them (the paper's library).
use anyhow::Context;
use candle_core::{DType, Tensor};

use super::distribution::SquashedSample;
use super::actor::Actor;
use super::critic::Critic;
use super::mlp::MlpGrads;
use super::Batch;

/// The critic's regression target, eq. 14 with clipped double-Q and the soft value:
///
/// `y = r + gamma (1 - terminated) (min_i Qbar_i(s', a') - alpha log pi(a'|s'))`,
/// `a' = tanh(mean(s') + std(s') eps_next)`, `Qbar_i` the target critics.
///
/// The bootstrap is masked by `terminated` only: a truncated transition (time limit) still
/// bootstraps from `next_obs`. Returns `[B]`.
pub fn critic_target(
    actor: &Actor,
    target_critic: &Critic,
    batch: &Batch,
    eps_next: &Tensor,
    alpha: f64,
    gamma: f64,
) -> anyhow::Result<Tensor> {
    critic_target_chunked(actor, target_critic, batch, eps_next, alpha, gamma, usize::MAX)
}

/// [`critic_target`] computed `chunk_rows` rows at a time (the same values: rows are
/// independent). Smaller blocks keep the activations in cache on the CPU.
pub fn critic_target_chunked(
    actor: &Actor,
    target_critic: &Critic,
    batch: &Batch,
    eps_next: &Tensor,
    alpha: f64,
    gamma: f64,
    chunk_rows: usize,
) -> anyhow::Result<Tensor> {
    let mut parts = Vec::new();
    for (rows, batch) in batch.row_chunks(chunk_rows)? {
        let next = actor.distribution(&batch.next_obs)?.rsample(&eps_next.narrow(0, rows.start, rows.len())?)?;
        let q_next = target_critic.forward(&batch.next_obs, &next.action)?; // [2, b, 1]
        let q_min = q_next.min(0)?.squeeze(1)?; // [b]
        let soft_v = (q_min - next.log_prob.affine(alpha, 0.0)?)?;
        let not_done = batch.terminated.affine(-gamma, gamma)?; // gamma (1 - d)
        parts.push((&batch.reward + (soft_v * not_done)?)?);
    }
    Ok(if parts.len() == 1 { parts.remove(0) } else { Tensor::cat(&parts, 0)? })
}

/// Value and gradient of the critic loss.
pub struct CriticLoss {
    /// `J_Q`.
    pub loss: f32,
    /// Mean of `Q_1(s, a)` and `Q_2(s, a)` over the batch.
    pub q_mean: f32,
    /// dJ_Q / d(critic params).
    pub grads: MlpGrads,
}

/// The critic loss (eq. 14 as a mean-squared Bellman error; 2018b eq. 5), summed over the twins
/// like stable-baselines: `J_Q = 1/2 sum_i mean_b (Q_i(s_b, a_b) - y_b)^2`, `target = y` `[B]`
/// (no gradient flows into it).
pub fn critic_loss(critic: &Critic, batch: &Batch, target: &Tensor) -> anyhow::Result<CriticLoss> {
    critic_loss_chunked(critic, batch, target, usize::MAX)
}

/// [`critic_loss`] accumulated over blocks of `chunk_rows` rows (the same value and gradient up
/// to the order of the sums).
pub fn critic_loss_chunked(critic: &Critic, batch: &Batch, target: &Tensor, chunk_rows: usize) -> anyhow::Result<CriticLoss> {
    let b = batch.len() as f64;
    let (mut loss, mut q_sum, mut grads) = (0.0, 0.0, None::<MlpGrads>);
    for (rows, batch) in batch.row_chunks(chunk_rows)? {
        let (q, tape) = critic.forward_taped(&batch.obs, &batch.action)?; // [2, b, 1]
        let diff = q.broadcast_sub(&target.narrow(0, rows.start, rows.len())?.reshape((1, (), 1))?)?;
        loss += scalar(&diff.sqr()?.sum_all()?)? * 0.5 / b;
        q_sum += scalar(&q.sum_all()?)?;
        // dJ/dQ_i = (Q_i - y) / B
        let g = critic.weight_grads(&tape, &diff.affine(1.0 / b, 0.0)?)?;
        grads = Some(match grads {
            None => g,
            Some(acc) => acc.add(&g, critic.mlp.kernels)?,
        });
    }
    Ok(CriticLoss { loss: loss as f32, q_mean: (q_sum / (2.0 * b)) as f32, grads: grads.context("empty batch")? })
}

/// Value and gradient of the actor loss.
pub struct ActorLoss {
    /// `J_pi`.
    pub loss: f32,
    /// Mean of `log pi(a|s)` over the batch (its negative estimates the entropy; the temperature
    /// loss uses it).
    pub log_prob_mean: f32,
    /// dJ_pi / d(actor params).
    pub grads: MlpGrads,
}

/// The actor loss, the negative of the paper's eq. 13 (2018b eq. 7, in its reparameterised form
/// 2018b eq. 9) with the clipped double-Q: `J_pi = mean_b (alpha log pi(a_b|s_b) - min_i Q_i(s_b, a_b))`,
/// `a_b = tanh(mean(s_b) + std(s_b) eps_b)`. Gradients flow through the action into the actor
/// only: the critics give input gradients, no weight gradients.
pub fn actor_loss(actor: &Actor, critic: &Critic, obs: &Tensor, eps: &Tensor, alpha: f64) -> anyhow::Result<ActorLoss> {
    actor_loss_chunked(actor, critic, obs, eps, alpha, usize::MAX)
}

/// [`actor_loss`] accumulated over blocks of `chunk_rows` rows.
pub fn actor_loss_chunked(
    actor: &Actor,
    critic: &Critic,
    obs: &Tensor,
    eps: &Tensor,
    alpha: f64,
    chunk_rows: usize,
) -> anyhow::Result<ActorLoss> {
    let b = obs.dim(0)?;
    let bf = b as f64;
    let (mut loss, mut log_prob_sum, mut grads) = (0.0, 0.0, None::<MlpGrads>);
    for rows in row_ranges(b, chunk_rows) {
        let (obs, eps) = (obs.narrow(0, rows.start, rows.len())?, eps.narrow(0, rows.start, rows.len())?);
        let (head, actor_tape) = actor.mlp.forward_taped(&obs)?;
        let dist = super::distribution::SquashedGaussian::with_kernels(
            &head.squeeze(0)?,
            actor.act_dim,
            actor.log_std_min,
            actor.log_std_max,
            actor.mlp.kernels,
        )?;
        let s: SquashedSample = dist.rsample(&eps)?;
        let (q, critic_tape) = critic.forward_taped(&obs, &s.action)?; // [2, b, 1]
        let (q1, q2) = (q.get(0)?, q.get(1)?); // [b, 1]
        let q_min = q1.minimum(&q2)?;
        loss += scalar(&(s.log_prob.affine(alpha, 0.0)? - q_min.squeeze(1)?)?.sum_all()?)? / bf;
        log_prob_sum += scalar(&s.log_prob.sum_all()?)?;
        // dJ/dQ_i = -1/B on the smaller twin (the first on ties), 0 on the other: each row runs
        // back through the twin it took the minimum from.
        let which: Vec<u8> = q1.le(&q2)?.flatten_all()?.to_vec1::<u8>()?.iter().map(|&first| 1 - first).collect();
        let d_q = vec![(-1.0 / bf) as f32; which.len()];
        let d_action = critic.action_grad_selected(&critic_tape, &d_q, &which)?; // [b, A]
        let d_head = dist.rsample_backward(&s, &d_action, alpha / bf)?;
        let (g, _) = actor.mlp.backward(&actor_tape, &d_head.unsqueeze(0)?, true, None)?;
        let g = g.context("actor gradients")?;
        grads = Some(match grads {
            None => g,
            Some(acc) => acc.add(&g, actor.mlp.kernels)?,
        });
    }
    Ok(ActorLoss {
        loss: loss as f32,
        log_prob_mean: (log_prob_sum / bf) as f32,
        grads: grads.context("empty batch")?,
    })
}

/// `0..n` in consecutive ranges of at most `chunk` (one range if `chunk >= n`).
pub(crate) fn row_ranges(n: usize, chunk: usize) -> Vec<std::ops::Range<usize>> {
    let chunk = chunk.max(1);
    (0..n).step_by(chunk).map(|s| s..(s + chunk).min(n)).collect()
}

/// Value and gradient of the temperature loss.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlphaLoss {
    pub loss: f32,
    /// dJ / d(log alpha).
    pub grad: f32,
}

/// The temperature loss, 2018b eq. 18, `J(alpha) = E[-alpha log pi(a|s) - alpha Hbar]`, in the
/// log-alpha parameterisation stable-baselines optimises:
/// `J = -log_alpha (mean_b log pi(a_b|s_b) + Hbar)`, `dJ/d log_alpha = -(mean log pi + Hbar)`.
/// It lowers alpha while the entropy `-mean log pi` is above the target `Hbar`, raises it below.
pub fn alpha_loss(log_alpha: f64, log_prob_mean: f64, target_entropy: f64) -> AlphaLoss {
    let g = -(log_prob_mean + target_entropy);
    AlphaLoss { loss: (log_alpha * g) as f32, grad: g as f32 }
}

fn scalar(t: &Tensor) -> anyhow::Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}
