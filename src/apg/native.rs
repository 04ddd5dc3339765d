//! [`rollout_gradient`](super::rollout_gradient) with the actor's passes on `nn::native`
//! (`apg.actor_backend = "native"`): the same objective and the same gradient (the same
//! equations, in f64 for the physics and the adjoint, f32 for the actor), computed in fixed
//! blocks of [`BLOCK_ROWS`] pairs.
//!
//! The pairs of a rollout are independent given the actor, so each block runs its whole
//! rollout (observations, the actor, the steps with their Jacobians) and then its whole
//! backward pass on one thread, with no exchange between blocks but one: the objective's
//! normalisation (the total weight of the live steps) is summed over the blocks between the
//! two phases. Each block's parameter gradient is one product per layer over its 300 passes
//! stacked (`NativeMlp::param_grads`); the blocks' gradients and statistics are then added in
//! block order. So the result depends on the block size, never on the thread count or on which
//! thread ran a block: a run resumed with other `--threads` continues bit for bit.
use anyhow::{ensure, Result};
use rayon::prelude::*;

use super::{global_norm, step_weight, Model, RolloutStats};
use crate::config::ApgConfig;
use crate::nn::native::{add_grads, to_mlp_grads, NativeMlp, NativeTape};
use crate::nn::MlpGrads;
use crate::sac::Actor;

/// Pairs per block: a block is the unit of work of a thread, and its row count is the height
/// of the actor's products (16: four blocks for 64 pairs, so two threads split them evenly,
/// and tall enough for `gemm`'s tiles).
pub const BLOCK_ROWS: usize = 16;

/// Buffers the native rollout reuses from one call to the next (its result does not depend on
/// them): per block, the actor's tape, the step Jacobians and the actions of every step.
#[derive(Debug, Default)]
pub struct NativeWorkspace {
    blocks: Vec<Block>,
}

#[derive(Debug, Default)]
struct Block {
    tape: NativeTape,
    /// Per step and row: `[dx, du, rx, ru]` of its Jacobian (`jac_len` values).
    jac: Vec<f64>,
    /// Per step and row: whether the environment was live (took the step).
    live: Vec<bool>,
    /// Per step and row: the actions taken (`act_dim` each).
    actions: Vec<f64>,
    sums: Sums,
}

/// A block's forward statistics, weighted as in `rollout_gradient`.
#[derive(Debug, Default, Clone, Copy)]
struct Sums {
    reward: f64,
    error: f64,
    weight: f64,
    live_steps: u64,
    invalid: u64,
}

/// See [`rollout_gradient`](super::rollout_gradient): the same contract, with the actor's
/// passes on `nn::native` over blocks of [`BLOCK_ROWS`] pairs spread over `pool`, buffers from
/// `ws`.
pub fn rollout_gradient_native<M: Model>(
    actor: &Actor,
    starts: &[M::State],
    pair_weights: &[f64],
    model: &M,
    cfg: &ApgConfig,
    pool: &rayon::ThreadPool,
    ws: &mut NativeWorkspace,
) -> Result<(RolloutStats, MlpGrads)> {
    let n = starts.len();
    ensure!(n > 0 && cfg.horizon > 0, "a rollout needs at least one environment and one step");
    ensure!(pair_weights.len() == n, "{} pair weights for {n} starts", pair_weights.len());
    ensure!(actor.obs_dim() == model.obs_dim() && actor.act_dim() == model.act_dim(), "the actor's sizes are not the robot's");
    let net = NativeMlp::from_mlp(actor.mlp())?;
    // Affine observations: one Jacobian serves every state.
    let obs_jac = model.obs_jacobian(&starts[0]);
    let ranges: Vec<std::ops::Range<usize>> = (0..n).step_by(BLOCK_ROWS).map(|a| a..(a + BLOCK_ROWS).min(n)).collect();
    ws.blocks.resize_with(ranges.len(), Block::default);
    ws.blocks.truncate(ranges.len());
    pool.install(|| {
        ws.blocks.par_iter_mut().zip(&ranges).for_each(|(b, r)| b.forward(&net, &starts[r.clone()], &pair_weights[r.clone()], model, cfg));
    });
    let mut total = Sums::default();
    for b in &ws.blocks {
        total.reward += b.sums.reward;
        total.error += b.sums.error;
        total.weight += b.sums.weight;
        total.live_steps += b.sums.live_steps;
        total.invalid += b.sums.invalid;
    }
    ensure!(total.live_steps > 0 && total.weight > 0.0, "no environment took a weighted step");
    // J = sum weight_t r_t / sum weight_t: the reward derivatives of step t carry w weight_t.
    let w = 1.0 / total.weight;
    let grads: Vec<Vec<Vec<f32>>> = pool.install(|| {
        ws.blocks.par_iter_mut().zip(&ranges).map(|(b, r)| b.backward(&net, &pair_weights[r.clone()], model, cfg, &obs_jac, w)).collect()
    });
    let mut grads = grads.into_iter();
    let mut acc = grads.next().unwrap_or_default();
    for g in grads {
        add_grads(&mut acc, &g);
    }
    let grads = to_mlp_grads(acc, actor.mlp())?;
    let stats = RolloutStats {
        reward_mean: total.reward * w,
        error_mean: total.error * w,
        steps: total.live_steps,
        grad_norm: global_norm(&grads.flat())?,
        invalid_actions: total.invalid,
    };
    Ok((stats, grads))
}

fn jac_len(ns: usize, na: usize) -> usize {
    ns * ns + ns * na + ns + na
}

impl Block {
    /// The block's rollout from `starts`: the actor's passes on the tape, each live step's
    /// Jacobians and actions kept, the weighted sums.
    fn forward<M: Model>(&mut self, net: &NativeMlp, starts: &[M::State], pair_weights: &[f64], model: &M, cfg: &ApgConfig) {
        let rows = starts.len();
        let (na, ns, no) = (model.act_dim(), model.state_dim(), model.obs_dim());
        let (horizon, jl) = (cfg.horizon, jac_len(ns, na));
        self.tape.reset(net, rows, na, horizon);
        self.jac.resize(horizon * rows * jl, 0.0);
        self.live.clear();
        self.live.resize(horizon * rows, false);
        self.actions.resize(horizon * rows * na, 0.0);
        self.sums = Sums::default();
        let mut states = starts.to_vec();
        let mut alive = vec![true; rows];
        let mut obs = vec![0f32; rows * no];
        let mut head = vec![0f32; rows * na];
        for t in 0..horizon {
            let weight = step_weight(t, cfg);
            for (s, o) in states.iter().zip(obs.chunks_mut(no)) {
                model.observe(s, o);
            }
            net.forward(&obs, rows, na, &mut self.tape, &mut head);
            let acts = &mut self.actions[t * rows * na..(t + 1) * rows * na];
            for (a, h) in acts.iter_mut().zip(&head) {
                *a = f64::from(*h).tanh();
            }
            for r in 0..rows {
                if !alive[r] {
                    continue;
                }
                let at = (t * rows + r) * jl;
                let (next, info) = model.step_jacobian_into(&states[r], &acts[r * na..(r + 1) * na], &mut self.jac[at..at + jl]);
                states[r] = next;
                self.live[t * rows + r] = true;
                let wt = weight * pair_weights[r];
                let s = &mut self.sums;
                s.reward += wt * info.reward;
                s.error += wt * info.error;
                s.weight += wt;
                s.live_steps += 1;
                s.invalid += info.invalid_action as u64;
                if info.terminated {
                    alive[r] = false;
                }
            }
        }
    }

    /// The block's backward pass (the adjoint `lambda = dJ/dx'` back through the steps and the
    /// actor), `w` the objective's normalisation; its parameter gradient, flat.
    fn backward<M: Model>(&mut self, net: &NativeMlp, pair_weights: &[f64], model: &M, cfg: &ApgConfig, obs_jac: &[f64], w: f64) -> Vec<Vec<f32>> {
        let rows = pair_weights.len();
        let (na, ns, no) = (model.act_dim(), model.state_dim(), model.obs_dim());
        let (horizon, jl, discount) = (cfg.horizon, jac_len(ns, na), cfg.grad_discount);
        let mut lambda = vec![0.0f64; rows * ns];
        let mut carried = vec![0.0f64; rows * ns];
        let mut d_head = vec![0f32; rows * na];
        let mut d_obs = vec![0f32; rows * no];
        for t in (0..horizon).rev() {
            let rw_t = w * step_weight(t, cfg);
            d_head.fill(0.0);
            carried.fill(0.0);
            for r in 0..rows {
                if !self.live[t * rows + r] {
                    continue;
                }
                let at = (t * rows + r) * jl;
                let j = &self.jac[at..at + jl];
                let (dx, rest) = j.split_at(ns * ns);
                let (du, rest) = rest.split_at(ns * na);
                let (rx, ru) = rest.split_at(ns);
                let l = &lambda[r * ns..(r + 1) * ns];
                let rw = rw_t * pair_weights[r];
                for c in 0..na {
                    // dJ/du_c = rw dr/du_c + discount sum_k lambda_k J_u[k][c]
                    let mut g = rw * ru[c];
                    for (k, lk) in l.iter().enumerate() {
                        g += discount * lk * du[k * na + c];
                    }
                    let u = self.actions[(t * rows + r) * na + c];
                    d_head[r * na + c] = (g * (1.0 - u * u)) as f32;
                }
                let cr = &mut carried[r * ns..(r + 1) * ns];
                for (c, cc) in cr.iter_mut().enumerate() {
                    let mut g = rw * rx[c];
                    for (k, lk) in l.iter().enumerate() {
                        g += discount * lk * dx[k * ns + c];
                    }
                    *cc = g;
                }
            }
            net.backward(&mut self.tape, t, &d_head, &mut d_obs);
            for r in 0..rows {
                if !self.live[t * rows + r] {
                    continue;
                }
                let cr = &mut carried[r * ns..(r + 1) * ns];
                for (k, dk) in d_obs[r * no..(r + 1) * no].iter().enumerate() {
                    let dk = f64::from(*dk);
                    for (c, cc) in cr.iter_mut().enumerate() {
                        *cc += dk * obs_jac[k * ns + c];
                    }
                }
            }
            std::mem::swap(&mut lambda, &mut carried);
        }
        net.param_grads(&self.tape)
    }
}
