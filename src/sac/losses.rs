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
use crate::nn::mlp::MlpGrads;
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
    critic_target_split(actor, target_critic, batch, eps_next, alpha, gamma, &RowSplit::blocks(chunk_rows))
}

/// [`critic_target`] with the rows spread as `split` says (the same values).
pub fn critic_target_split(
    actor: &Actor,
    target_critic: &Critic,
    batch: &Batch,
    eps_next: &Tensor,
    alpha: f64,
    gamma: f64,
    split: &RowSplit,
) -> anyhow::Result<Tensor> {
    let parts = split.map(batch.len(), |part| {
        let mut out = Vec::new();
        for rows in split.blocks_of(part) {
            let b = batch.rows(rows.start, rows.len())?;
            let next = actor.distribution(&b.next_obs)?.rsample(&eps_next.narrow(0, rows.start, rows.len())?)?;
            let q_next = target_critic.forward(&b.next_obs, &next.action)?; // [2, b, 1]
            let q_min = q_next.min(0)?.squeeze(1)?; // [b]
            let soft_v = (q_min - next.log_prob.affine(alpha, 0.0)?)?;
            let not_done = b.terminated.affine(-gamma, gamma)?; // gamma (1 - d)
            out.push((&b.reward + (soft_v * not_done)?)?);
        }
        Ok(out)
    })?;
    let mut all: Vec<Tensor> = parts.into_iter().flatten().collect();
    Ok(if all.len() == 1 { all.remove(0) } else { Tensor::cat(&all, 0)? })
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
    critic_loss_split(critic, batch, target, &RowSplit::blocks(chunk_rows))
}

/// [`critic_loss`] with the rows spread as `split` says; the parts' sums are added in part order.
pub fn critic_loss_split(critic: &Critic, batch: &Batch, target: &Tensor, split: &RowSplit) -> anyhow::Result<CriticLoss> {
    critic_loss_over(critic, batch, split, |_, rows| Ok(target.narrow(0, rows.start, rows.len())?))
}

#[allow(clippy::too_many_arguments)]
/// [`critic_target`] and [`critic_loss`] in one pass over the rows (each part computes the
/// targets of its own rows and then their loss), as the learner runs them: one parallel section
/// instead of two. The same values as the two calls with the same `split`.
pub fn critic_step_split(
    actor: &Actor,
    target_critic: &Critic,
    critic: &Critic,
    batch: &Batch,
    eps_next: &Tensor,
    alpha: f64,
    gamma: f64,
    split: &RowSplit,
) -> anyhow::Result<CriticLoss> {
    critic_loss_over(critic, batch, split, |block, rows| {
        critic_target(actor, target_critic, block, &eps_next.narrow(0, rows.start, rows.len())?, alpha, gamma)
    })
}

/// The critic loss over `split`'s blocks, each block's targets `[rows]` from `target_of(block,
/// rows)` (`rows`: the block's place in `batch`).
fn critic_loss_over(
    critic: &Critic,
    batch: &Batch,
    split: &RowSplit,
    target_of: impl Fn(&Batch, std::ops::Range<usize>) -> anyhow::Result<Tensor> + Sync,
) -> anyhow::Result<CriticLoss> {
    let b = batch.len() as f64;
    let parts = split.map(batch.len(), |part| {
        let (mut loss, mut q_sum, mut grads) = (0.0, 0.0, None::<MlpGrads>);
        for rows in split.blocks_of(part) {
            let block = batch.rows(rows.start, rows.len())?;
            let y = target_of(&block, rows)?;
            let (q, tape) = critic.forward_taped(&block.obs, &block.action)?; // [2, b, 1]
            let diff = q.broadcast_sub(&y.reshape((1, (), 1))?)?;
            loss += scalar(&diff.sqr()?.sum_all()?)? * 0.5 / b;
            q_sum += scalar(&q.sum_all()?)?;
            // dJ/dQ_i = (Q_i - y) / B
            let g = critic.weight_grads(&tape, &diff.affine(1.0 / b, 0.0)?)?;
            grads = Some(match grads {
                None => g,
                Some(acc) => acc.add(&g, critic.mlp.kernels)?,
            });
        }
        Ok((loss, q_sum, grads.context("empty part")?))
    })?;
    let (mut loss, mut q_sum, mut grads) = (0.0, 0.0, None::<MlpGrads>);
    for (l, q, g) in parts {
        loss += l;
        q_sum += q;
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
    actor_loss_split(actor, critic, obs, eps, alpha, &RowSplit::blocks(chunk_rows))
}

/// [`actor_loss`] with the rows spread as `split` says; the parts' sums are added in part order.
pub fn actor_loss_split(actor: &Actor, critic: &Critic, obs: &Tensor, eps: &Tensor, alpha: f64, split: &RowSplit) -> anyhow::Result<ActorLoss> {
    let b = obs.dim(0)?;
    let bf = b as f64;
    let parts = split.map(b, |part| {
        let (mut loss, mut log_prob_sum, mut grads) = (0.0, 0.0, None::<MlpGrads>);
        for rows in split.blocks_of(part) {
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
        Ok((loss, log_prob_sum, grads.context("empty part")?))
    })?;
    let (mut loss, mut log_prob_sum, mut grads) = (0.0, 0.0, None::<MlpGrads>);
    for (l, lp, g) in parts {
        loss += l;
        log_prob_sum += lp;
        grads = Some(match grads {
            None => g,
            Some(acc) => acc.add(&g, actor.mlp.kernels)?,
        });
    }
    Ok(ActorLoss { loss: loss as f32, log_prob_mean: (log_prob_sum / bf) as f32, grads: grads.context("empty batch")? })
}

/// How a loss spreads the rows of a batch: `parts` contiguous parts of (nearly) equal size, run
/// side by side on `pool` when there is one, each walked in blocks of at most `block_rows` rows
/// (activations stay in cache). Results are combined in part order, so for a given number of
/// parts the value is deterministic whatever the scheduling; one part of whole-batch blocks is
/// the plain loss.
pub struct RowSplit<'a> {
    pub pool: Option<&'a rayon::ThreadPool>,
    pub parts: usize,
    pub block_rows: usize,
}

impl RowSplit<'_> {
    /// One part, in blocks of `block_rows` rows (`usize::MAX`: the whole batch at once).
    pub fn blocks(block_rows: usize) -> Self {
        RowSplit { pool: None, parts: 1, block_rows }
    }

    /// `0..n` as `parts` contiguous ranges of nearly equal length (no empty ones).
    pub fn part_ranges(&self, n: usize) -> Vec<std::ops::Range<usize>> {
        let p = self.parts.clamp(1, n.max(1));
        (0..p).map(|i| (i * n / p)..((i + 1) * n / p)).filter(|r| !r.is_empty()).collect()
    }

    /// A part's rows in blocks of at most `block_rows`.
    pub fn blocks_of(&self, part: std::ops::Range<usize>) -> Vec<std::ops::Range<usize>> {
        row_ranges(part.len(), self.block_rows).into_iter().map(|r| (r.start + part.start)..(r.end + part.start)).collect()
    }

    /// `f` of every part of `0..n`, in part order (side by side on the pool when there is one).
    pub fn map<T: Send>(
        &self,
        n: usize,
        f: impl Fn(std::ops::Range<usize>) -> anyhow::Result<T> + Sync,
    ) -> anyhow::Result<Vec<T>> {
        let parts = self.part_ranges(n);
        crate::nn::kernels::fork_join(self.pool, parts.len(), |i| f(parts[i].clone())).into_iter().collect()
    }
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
