//! Analytic policy gradients (Brax's APG; SHAC without its critic): the deterministic actor is
//! trained on the exact gradient of the task's mean reward over a rollout of `apg.horizon`
//! steps, taken by backpropagation through the physics (the step Jacobians of
//! `env::jacobian`, on the f64 reference) and through the actor (SAC's policy network, of
//! `[apg]`'s shape, by the explicit backward pass of `nn::Mlp`).
//!
//! Where SAC learns a critic of the return and follows it, this follows the return itself: for
//! a smooth, deterministic, fully known robot the gradient is exact up to the kinks of the step,
//! and every rollout pair contributes to every parameter. Residual actions around the PD
//! controller (`task.action = "pd_residual"`) keep the closed loop stable over the horizon, so
//! the backpropagated gradient neither explodes nor vanishes there.
//!
//! - [`rollout_gradient`]: a pure function from (actor, start states, physics) to the rollout's
//!   mean reward and its gradient;
//! - [`ApgLearner`]: the actor and its Adam state, one clipped step per rollout; saved and loaded
//!   bit-exactly for resume.
use std::path::Path;

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::config::{ApgActorBackend, ApgConfig, MatmulPrecision};
use crate::env::jacobian::StepJacobian;
use crate::env::{ACT_DIM, OBS_DIM};
use crate::io::tensorfile::{TensorFile, TensorFileWriter};
use crate::nn::{Adam, AdamConfig, Kernels, MlpGrads, MlpTape, StateSource};
use crate::sac::Actor;

mod model;
mod native;
mod robust;
mod tracking;
pub use model::{CentralDifferences, Model, StepInfo};
pub use native::{rollout_gradient_native, NativeWorkspace, BLOCK_ROWS};
pub use robust::{Queue, Ring, Robust, RobustState, MAX_DELAY};
pub use tracking::{TrackState, Tracking};

/// What one rollout measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RolloutStats {
    /// Weighted mean reward per step over the rollout's live steps (the objective, maximised;
    /// the weights of `apg.terminal_steps`).
    pub reward_mean: f64,
    /// Mean distance to the target over the live steps, with the same weights (m).
    pub error_mean: f64,
    /// Environment steps taken (terminated environments stop).
    pub steps: u64,
    /// Norm of the gradient before clipping.
    pub grad_norm: f64,
    /// Actions that were NaN (replaced by 0).
    pub invalid_actions: u64,
}

/// What the backward pass keeps of one step of every environment.
struct StepRecord {
    /// Per environment, while it is live: the step's Jacobians.
    live: Vec<Option<StepJacobian>>,
    /// The actions, `act_dim` per environment.
    actions: Vec<f64>,
    tape: MlpTape,
    /// The step's weight in the objective.
    weight: f64,
}

/// Weight of step `t`'s reward: 1, and `1 + apg.terminal_steps` for the horizon's last step,
/// whose state stands for the rest of the episode (exact for a robot at rest there).
fn step_weight(t: usize, cfg: &ApgConfig) -> f64 {
    if t + 1 == cfg.horizon {
        1.0 + cfg.terminal_steps as f64
    } else {
        1.0
    }
}

/// The mean reward of `apg.horizon` steps of the deterministic `actor` from each of `starts`
/// (the last step's reward counted `1 + apg.terminal_steps` times, start i's rewards
/// `pair_weights[i]` times), and its gradient with respect to the actor's parameters (order of
/// `Mlp::params`), on the physics of `model` (the paper's `Params` or any `Robot`).
///
/// Forward: `u = tanh(mean(obs(x)))`, `x' = step(x, u)`. Backward, with `lambda = dJ/dx'`:
/// `dJ/du = dr/du + lambda J_u`, `dJ/dx = dr/dx + lambda J_x + (dJ/dobs) dobs/dx`, where
/// `dJ/dobs` and the parameter gradient come from the actor's backward pass at that step;
/// `apg.grad_discount` multiplies `lambda` at every step back. An environment that terminates
/// (the free workspace) contributes nothing after it. The per-environment physics runs on `pool`
/// (each environment's arithmetic is its own, so the result does not depend on the threads).
pub fn rollout_gradient<M: Model>(
    actor: &Actor,
    starts: &[M::State],
    pair_weights: &[f64],
    model: &M,
    cfg: &ApgConfig,
    pool: &rayon::ThreadPool,
) -> Result<(RolloutStats, MlpGrads)> {
    let (horizon, grad_discount) = (cfg.horizon, cfg.grad_discount);
    let n = starts.len();
    ensure!(n > 0 && horizon > 0, "a rollout needs at least one environment and one step");
    ensure!(pair_weights.len() == n, "{} pair weights for {n} starts", pair_weights.len());
    let mlp = actor.mlp();
    ensure!(mlp.precision() == MatmulPrecision::F32, "analytic gradients need the f32 actor");
    let (na, ns, no) = (model.act_dim(), model.state_dim(), model.obs_dim());
    let device = mlp.device().clone();
    let mut states = starts.to_vec();
    let mut alive = vec![true; n];
    let mut records = Vec::with_capacity(horizon);
    let (mut reward_sum, mut error_sum, mut live_steps, mut invalid) = (0.0, 0.0, 0u64, 0u64);
    // Steps' weights in the objective, summed over the live ones.
    let mut total_weight = 0.0;
    // Affine observations: one Jacobian serves every state.
    let obs_jac = model.obs_jacobian(&starts[0]);
    for t in 0..horizon {
        let weight = step_weight(t, cfg);
        let (head, tape) = mlp.forward_taped(&observations(&states, model, &device)?)?;
        let actions = squashed_means(&head, na)?;
        let live: Vec<_> = pool.install(|| {
            states
                .par_iter()
                .zip(actions.par_chunks(na))
                .zip(&alive)
                .map(|((s, u), &a)| a.then(|| model.step_jacobian(s, u)))
                .collect()
        });
        let mut jacs = Vec::with_capacity(n);
        for (i, l) in live.into_iter().enumerate() {
            jacs.push(l.map(|(next, info, jac)| {
                states[i] = next;
                let weight = weight * pair_weights[i];
                reward_sum += weight * info.reward;
                error_sum += weight * info.error;
                total_weight += weight;
                live_steps += 1;
                invalid += info.invalid_action as u64;
                if info.terminated {
                    alive[i] = false;
                }
                jac
            }));
        }
        records.push(StepRecord { live: jacs, actions, tape, weight });
    }
    ensure!(live_steps > 0 && total_weight > 0.0, "no environment took a weighted step");
    // J = sum weight_t r_t / sum weight_t: the reward derivatives of step t carry w weight_t.
    let w = 1.0 / total_weight;
    let mut lambda = vec![0.0f64; n * ns];
    let mut grads: Option<MlpGrads> = None;
    let out_dim = 2 * na;
    for rec in records.iter().rev() {
        let mut d_head = vec![0.0f32; n * out_dim];
        let mut carried = vec![0.0f64; n * ns];
        for i in 0..n {
            let Some(jac) = &rec.live[i] else { continue };
            let l = &lambda[i * ns..(i + 1) * ns];
            let rw = w * rec.weight * pair_weights[i];
            for j in 0..na {
                // dJ/du_j = rw dr/du_j + discount sum_k lambda_k J_u[k][j]
                let mut g = rw * jac.ru[j];
                for (k, lk) in l.iter().enumerate() {
                    g += grad_discount * lk * jac.du[k * na + j];
                }
                let u = rec.actions[i * na + j];
                d_head[i * out_dim + j] = (g * (1.0 - u * u)) as f32;
            }
            let c = &mut carried[i * ns..(i + 1) * ns];
            for (j, cj) in c.iter_mut().enumerate() {
                let mut g = rw * jac.rx[j];
                for (k, lk) in l.iter().enumerate() {
                    g += grad_discount * lk * jac.dx[k * ns + j];
                }
                *cj = g;
            }
        }
        let d_out = Tensor::from_vec(d_head, (1, n, out_dim), &device)?;
        let (g, d_obs) = mlp.backward(&rec.tape, &d_out, true, Some(0..no))?;
        let g = g.context("the actor's backward pass gave no parameter gradient")?;
        grads = Some(match grads {
            None => g,
            Some(acc) => acc.add(&g, mlp.kernels())?,
        });
        let d_obs = d_obs.context("the actor's backward pass gave no input gradient")?.squeeze(0)?.to_vec2::<f32>()?;
        for (i, l) in rec.live.iter().enumerate() {
            if l.is_some() {
                let c = &mut carried[i * ns..(i + 1) * ns];
                for (k, dk) in d_obs[i].iter().enumerate() {
                    let dk = f64::from(*dk);
                    for (j, cj) in c.iter_mut().enumerate() {
                        *cj += dk * obs_jac[k * ns + j];
                    }
                }
            }
        }
        lambda = carried;
    }
    let grads = grads.context("empty rollout")?;
    let stats = RolloutStats {
        reward_mean: reward_sum * w,
        error_mean: error_sum * w,
        steps: live_steps,
        grad_norm: global_norm(&grads.flat())?,
        invalid_actions: invalid,
    };
    Ok((stats, grads))
}

/// The actor's observations of `states`, one row each.
fn observations<M: Model>(states: &[M::State], model: &M, device: &Device) -> Result<Tensor> {
    let no = model.obs_dim();
    let mut obs = vec![0.0f32; states.len() * no];
    for (s, o) in states.iter().zip(obs.chunks_mut(no)) {
        model.observe(s, o);
    }
    Ok(Tensor::from_vec(obs, (states.len(), no), device)?)
}

/// The deterministic actions `tanh(mean)` of the actor head's output `(1, n, 2 act_dim)`,
/// `act_dim` per row.
fn squashed_means(head: &Tensor, act_dim: usize) -> Result<Vec<f64>> {
    let mean = head.squeeze(0)?.narrow(1, 0, act_dim)?.to_vec2::<f32>()?;
    Ok(mean.iter().flat_map(|m| m.iter().map(|x| f64::from(*x).tanh())).collect())
}

/// `steps` steps of the deterministic `actor` from `states`, in place, without a gradient (the
/// way into a later window of the episode). Returns, per state, whether it is still live (not
/// terminated), and the environment steps taken.
pub fn advance<M: Model>(actor: &Actor, states: &mut [M::State], steps: usize, model: &M, pool: &rayon::ThreadPool) -> Result<(Vec<bool>, u64)> {
    let mlp = actor.mlp();
    let device = mlp.device().clone();
    let na = model.act_dim();
    let mut alive = vec![true; states.len()];
    let mut taken = 0u64;
    for _ in 0..steps {
        let head = mlp.forward(&observations(states, model, &device)?)?;
        let actions = squashed_means(&head, na)?;
        taken += pool.install(|| {
            states
                .par_iter_mut()
                .zip(actions.par_chunks(na))
                .zip(&mut alive)
                .map(|((s, u), a)| {
                    if !*a {
                        return 0;
                    }
                    *a = !model.step(s, u).terminated;
                    1u64
                })
                .sum::<u64>()
        });
    }
    Ok((alive, taken))
}

/// `sqrt(sum of squares)` over every tensor.
pub fn global_norm(ts: &[Tensor]) -> Result<f64> {
    let mut s = 0.0f64;
    for t in ts {
        s += f64::from(t.sqr()?.sum_all()?.to_scalar::<f32>()?);
    }
    Ok(s.sqrt())
}

/// The actor and its optimizer.
pub struct ApgLearner {
    actor: Actor,
    adam: Adam,
    cfg: ApgConfig,
    iterations: u64,
    lr_scale: f64,
    /// The native rollout's buffers (no state: not saved).
    workspace: NativeWorkspace,
}

/// Names in the learner file (`apg.safetensors`).
const ITERATIONS: &str = "apg.iterations";
const ADAM_STEP: &str = "apg.adam.step";

impl ApgLearner {
    /// A fresh actor of `apg`'s shape (seeded like SAC's: `Learner::new` draws from the same
    /// stream, so the same shape and seed give the same first actor), Adam at `apg.lr`.
    pub fn new(apg: &ApgConfig, device: &Device, seed: u64) -> Result<Self> {
        Self::with_dims(apg, device, seed, (OBS_DIM, ACT_DIM))
    }

    /// [`ApgLearner::new`] for a robot of `(obs_dim, act_dim)` (`Model::obs_dim`, `act_dim`).
    pub fn with_dims(apg: &ApgConfig, device: &Device, seed: u64, dims: (usize, usize)) -> Result<Self> {
        let src = StateSource::Fresh { seed, aliases: Vec::new() };
        Self::build(apg, device, &src, dims)
    }

    fn build(apg: &ApgConfig, device: &Device, src: &StateSource, (obs_dim, act_dim): (usize, usize)) -> Result<Self> {
        let kernels = Kernels::for_device(device, apg.generic_kernels);
        let vb = src.var_builder(device);
        // f32 matmuls: the gradient is exact, and `rollout_gradient` refuses anything else.
        let actor = Actor::with_shape(&vb.pp("actor"), obs_dim, act_dim, &apg.actor_shape(), kernels)?;
        let params = actor.mlp().params();
        let adam_cfg = AdamConfig { lr: apg.lr, beta1: apg.adam_beta1, beta2: apg.adam_beta2, eps: apg.adam_eps };
        let mut adam = Adam::new(adam_cfg, &params, kernels)?;
        let am = vb.pp("adam");
        for (i, p) in params.iter().enumerate() {
            adam.m[i] = am.get_with_hints(p.dims(), &format!("m{i}"), candle_nn::Init::Const(0.0))?;
            adam.v[i] = am.get_with_hints(p.dims(), &format!("v{i}"), candle_nn::Init::Const(0.0))?;
        }
        adam.step = src.counter(ADAM_STEP)?;
        Ok(Self { actor, adam, cfg: apg.clone(), iterations: src.counter(ITERATIONS)?, lr_scale: 1.0, workspace: NativeWorkspace::default() })
    }

    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// Iterations (Adam steps) so far.
    pub fn iterations(&self) -> u64 {
        self.iterations
    }

    /// Multiply `apg.lr` by `s` from the next step on (`train.lr_schedule`).
    pub fn set_lr_scale(&mut self, s: f64) {
        self.lr_scale = s;
    }

    /// One rollout from `starts` (weighted by `pair_weights`), one Adam step on its clipped gradient (not taken if the
    /// gradient is not finite: the error says so and the learner is unchanged).
    pub fn update<M: Model>(&mut self, starts: &[M::State], pair_weights: &[f64], model: &M, pool: &rayon::ThreadPool) -> Result<RolloutStats> {
        let (stats, grads) = match self.cfg.actor_backend {
            ApgActorBackend::Native => rollout_gradient_native(&self.actor, starts, pair_weights, model, &self.cfg, pool, &mut self.workspace)?,
            ApgActorBackend::Candle => rollout_gradient(&self.actor, starts, pair_weights, model, &self.cfg, pool)?,
        };
        ensure!(stats.grad_norm.is_finite(), "the gradient is not finite (norm {})", stats.grad_norm);
        // Ascent on the reward: Adam minimises, so it gets -grad, scaled to at most grad_clip.
        let clip = self.cfg.grad_clip;
        let scale = if clip > 0.0 && stats.grad_norm > clip { clip / stats.grad_norm } else { 1.0 };
        let g: Vec<Tensor> = grads.flat().iter().map(|t| t.affine(-scale, 0.0)).collect::<Result<_, _>>()?;
        self.adam.cfg.lr = self.cfg.lr * self.lr_scale;
        let step = self.adam.propose(&self.actor.mlp().params(), &g)?;
        let params = self.adam.commit(step);
        self.actor.set_params(params)?;
        self.iterations += 1;
        Ok(stats)
    }

    /// Everything the learner is, bit-exactly (resume).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut w = TensorFileWriter::default();
        for (i, p) in self.actor.mlp().params().iter().enumerate() {
            let (l, kind) = (i / 2, if i % 2 == 0 { "weight" } else { "bias" });
            w.f32(&format!("actor.fc{l}.{kind}"), p)?;
        }
        for (i, (m, v)) in self.adam.m.iter().zip(&self.adam.v).enumerate() {
            w.f32(&format!("adam.m{i}"), m)?;
            w.f32(&format!("adam.v{i}"), v)?;
        }
        w.u64s(ITERATIONS, &[self.iterations]);
        w.u64s(ADAM_STEP, &[self.adam.step]);
        w.write(path, None)
    }

    /// A learner saved by [`ApgLearner::save`], for `apg` (its actor's shape included).
    pub fn load(path: &Path, apg: &ApgConfig, device: &Device) -> Result<Self> {
        Self::load_with_dims(path, apg, device, (OBS_DIM, ACT_DIM))
    }

    /// [`ApgLearner::load`] for a robot of `(obs_dim, act_dim)`.
    pub fn load_with_dims(path: &Path, apg: &ApgConfig, device: &Device, dims: (usize, usize)) -> Result<Self> {
        let f = TensorFile::read(path)?;
        Self::build(apg, device, &StateSource::File(&f), dims).with_context(|| format!("cannot load {}", path.display()))
    }
}
