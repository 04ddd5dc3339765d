//! The networks: a multi-layer perceptron with an explicit forward and backward pass, the
//! tanh-Gaussian actor and the twin critics built from it.
//!
//! Why no autograd: candle's `backward()` computes the gradient of every input of every op
//! (weight gradients where only input gradients are needed, e.g. the critic inside the actor
//! loss) and accumulates each into a fresh zero tensor. The SAC update is three small MLPs, so the
//! backward pass is written out here, layer by layer, and tested against finite differences
//! (`tests/sac_losses.rs`). Only what a loss needs runs: the critic-loss backward computes no
//! input gradient of layer 0, the actor-loss backward through the critics no weight gradients,
//! and there each row goes back through the one twin it took the minimum from
//! ([`Mlp::input_grad_selected`], half the matmul work of both).
//!
//! Layout: an [`Mlp`] holds `members` networks of identical shape stacked along a leading axis
//! (`weight: [members, in, out]`, `bias: [members, 1, out]`), so the twin critics run as one
//! batched matmul per layer. The actor is an `Mlp` with one member whose last layer emits
//! `[mean | log_std]` (both heads in one matmul).
//!
//! Kernels: on the CPU the element-wise parts (bias + activation, activation backward + bias
//! gradient) are fused in-place loops over candle's storage, the narrow first layer (8-10
//! inputs, where gemm is inefficient) is one fused loop forward and backward, and the
//! one-output last layer of the critics is one pass backward ([`Kernels::CpuFused`]); on other
//! devices, or when asked, the same arithmetic is spelled with stock candle ops and matmuls
//! ([`Kernels::Generic`], the path CUDA takes; tests run both on the CPU and compare them).
use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, ensure, Context};
use candle_core::{DType, Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::config::{Activation, SacConfig};
use super::distribution::SquashedGaussian;
use super::tensorfile::{TensorFile, TensorFileWriter};

/// Layer 0 with at most this many inputs runs as a fused CPU loop ([`Kernels::CpuFused`]).
pub const SMALL_FAN_IN: usize = 32;

/// How the element-wise parts of the networks, the optimizer and the target update are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// Fused in-place loops over the CPU storage (f32, contiguous). CPU only.
    CpuFused,
    /// Stock candle tensor ops, any device and float dtype.
    Generic,
}

impl Kernels {
    /// The kernels for `device`: fused on the CPU unless `force_generic`.
    pub fn for_device(device: &Device, force_generic: bool) -> Self {
        if device.is_cpu() && !force_generic {
            Kernels::CpuFused
        } else {
            Kernels::Generic
        }
    }
}

/// One dense layer of every member: `y[e] = x[e] @ weight[e] + bias[e]`.
#[derive(Debug, Clone)]
pub struct Dense {
    /// `[members, in, out]`.
    pub weight: Tensor,
    /// `[members, 1, out]`.
    pub bias: Tensor,
}

/// `members` MLPs of identical shape, evaluated together. Hidden layers use `activation`; the
/// last layer is linear.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub(crate) layers: Vec<Dense>,
    pub(crate) activation: Activation,
    pub(crate) members: usize,
    pub(crate) kernels: Kernels,
}

/// What the backward pass needs from a forward pass: the input of every layer
/// (`inputs[0]` is the network input, `inputs[l]` the activation of hidden layer `l - 1`).
pub struct MlpTape {
    pub(crate) inputs: Vec<Tensor>,
}

/// Gradients in the order of [`Mlp::params`]: `weight[l]` like `layers[l].weight`, `bias[l]` like
/// `layers[l].bias`.
#[derive(Debug, Clone)]
pub struct MlpGrads {
    pub weight: Vec<Tensor>,
    pub bias: Vec<Tensor>,
}

impl MlpGrads {
    /// The element-wise sum of two gradients (e.g. of two blocks of rows).
    pub fn add(self, other: &MlpGrads, k: Kernels) -> anyhow::Result<MlpGrads> {
        let sum = |a: Vec<Tensor>, b: &[Tensor]| -> anyhow::Result<Vec<Tensor>> {
            ensure!(a.len() == b.len(), "adding gradients of different networks");
            a.into_iter()
                .zip(b)
                .map(|(x, y)| {
                    ensure!(x.dims() == y.dims(), "adding gradients of shapes {:?} and {:?}", x.dims(), y.dims());
                    match k {
                        // The accumulator is ours alone (fresh from a backward pass): add in place.
                        Kernels::CpuFused if x.is_contiguous() && y.is_contiguous() => {
                            x.inplace_op2(y, &cpu::AddAssign)?;
                            Ok(x)
                        }
                        _ => Ok((x + y)?),
                    }
                })
                .collect()
        };
        Ok(MlpGrads { weight: sum(self.weight, &other.weight)?, bias: sum(self.bias, &other.bias)? })
    }

    /// `[w0, b0, w1, b1, ...]`, the order of [`Mlp::params`].
    pub fn flat(&self) -> Vec<Tensor> {
        self.weight
            .iter()
            .zip(&self.bias)
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }
}

impl Mlp {
    /// A fresh MLP with layer sizes `sizes = [in, hidden.., out]`, initialised like PyTorch's
    /// `nn.Linear` (weights and biases uniform in `±1/sqrt(fan_in)`), from `rng`.
    pub fn new(
        sizes: &[usize],
        members: usize,
        activation: Activation,
        kernels: Kernels,
        device: &Device,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<Self> {
        ensure!(sizes.len() >= 2, "an MLP needs at least an input and an output size");
        ensure!(sizes.iter().all(|&s| s > 0), "MLP layer sizes must be positive, got {sizes:?}");
        ensure!(members > 0, "an MLP needs at least one member");
        let mut layers = Vec::with_capacity(sizes.len() - 1);
        for w in sizes.windows(2) {
            let (fan_in, fan_out) = (w[0], w[1]);
            let bound = 1.0 / (fan_in as f64).sqrt();
            let mut uniform = |n: usize| -> Vec<f32> {
                (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
            };
            let weight = uniform(members * fan_in * fan_out);
            let bias = uniform(members * fan_out);
            layers.push(Dense {
                weight: Tensor::from_vec(weight, (members, fan_in, fan_out), device)?,
                bias: Tensor::from_vec(bias, (members, 1, fan_out), device)?,
            });
        }
        Ok(Self { layers, activation, members, kernels })
    }

    /// An MLP from given layers (e.g. loaded weights); checks that the shapes chain.
    pub fn from_layers(
        layers: Vec<Dense>,
        activation: Activation,
        kernels: Kernels,
    ) -> anyhow::Result<Self> {
        ensure!(!layers.is_empty(), "an MLP needs at least one layer");
        let members = layers[0].weight.dim(0)?;
        let mut prev_out = None;
        for (l, d) in layers.iter().enumerate() {
            let (e, fan_in, fan_out) = d.weight.dims3().with_context(|| format!("layer {l} weight"))?;
            ensure!(e == members, "layer {l}: {e} members, layer 0 has {members}");
            ensure!(e > 0 && fan_in > 0 && fan_out > 0, "layer {l}: empty weight {:?}", d.weight.dims());
            ensure!(
                d.bias.dims() == [members, 1, fan_out],
                "layer {l}: bias shape {:?}, expected [{members}, 1, {fan_out}]",
                d.bias.dims()
            );
            if let Some(p) = prev_out {
                ensure!(p == fan_in, "layer {l} takes {fan_in} inputs, layer {} gives {p}", l - 1);
            }
            prev_out = Some(fan_out);
        }
        Ok(Self { layers, activation, members, kernels })
    }

    /// `[in, hidden.., out]`.
    pub fn sizes(&self) -> Vec<usize> {
        let mut s = vec![self.layers[0].weight.dims()[1]];
        s.extend(self.layers.iter().map(|d| d.weight.dims()[2]));
        s
    }

    pub fn members(&self) -> usize {
        self.members
    }

    pub fn activation(&self) -> Activation {
        self.activation
    }

    pub fn device(&self) -> &Device {
        self.layers[0].weight.device()
    }

    /// The parameters as `[w0, b0, w1, b1, ...]`.
    pub fn params(&self) -> Vec<Tensor> {
        self.layers.iter().flat_map(|d| [d.weight.clone(), d.bias.clone()]).collect()
    }

    /// Replaces the parameters (same order and shapes as [`Mlp::params`]).
    pub fn set_params(&mut self, params: Vec<Tensor>) -> anyhow::Result<()> {
        ensure!(params.len() == 2 * self.layers.len(), "wrong number of parameter tensors");
        for (d, pair) in self.layers.iter_mut().zip(params.chunks_exact(2)) {
            ensure!(pair[0].dims() == d.weight.dims() && pair[1].dims() == d.bias.dims(), "parameter shape changed");
            d.weight = pair[0].clone();
            d.bias = pair[1].clone();
        }
        Ok(())
    }

    /// Number of scalar parameters.
    pub fn num_params(&self) -> usize {
        self.layers.iter().map(|d| d.weight.elem_count() + d.bias.elem_count()).sum()
    }

    /// `[B, in]` (shared by all members) or `[members, B, in]` to `[members, B, in]`.
    fn lift(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match x.rank() {
            2 => {
                let (b, n) = x.dims2()?;
                x.unsqueeze(0)?.broadcast_as((self.members, b, n))
            }
            _ => Ok(x.clone()),
        }
    }

    /// Output `[members, B, out]` for input `[B, in]` or `[members, B, in]`.
    pub fn forward(&self, x: &Tensor) -> anyhow::Result<Tensor> {
        Ok(self.run(x, false)?.0)
    }

    /// Like [`Mlp::forward`], keeping what [`Mlp::backward`] needs.
    pub fn forward_taped(&self, x: &Tensor) -> anyhow::Result<(Tensor, MlpTape)> {
        let (y, inputs) = self.run(x, true)?;
        Ok((y, MlpTape { inputs }))
    }

    fn run(&self, x: &Tensor, taped: bool) -> anyhow::Result<(Tensor, Vec<Tensor>)> {
        let mut h = self.lift(x)?;
        let mut inputs = Vec::with_capacity(if taped { self.layers.len() } else { 0 });
        let last = self.layers.len() - 1;
        for (l, d) in self.layers.iter().enumerate() {
            let act = (l < last).then_some(self.activation);
            let next = if l == 0 && self.small_fan_in() {
                // A narrow input (observation, action): one fused pass, no matmul.
                self.small_k_forward(&h, act)?
            } else {
                bias_act(h.matmul(&d.weight)?, &d.bias, act, self.kernels)?
            };
            if taped {
                inputs.push(h);
            }
            h = next;
        }
        Ok((h, inputs))
    }

    /// Whether layer 0 runs as a fused CPU loop rather than a matmul (narrow inputs, where
    /// gemm is inefficient and its output would be zeroed, written and rewritten).
    fn small_fan_in(&self) -> bool {
        self.kernels == Kernels::CpuFused && self.layers.len() >= 2 && self.layers[0].weight.dims()[1] <= SMALL_FAN_IN
    }

    /// CPU: `act(x[m] W0[m] + b0[m])` for every member, `x: [E, B, k]` (possibly broadcast).
    fn small_k_forward(&self, x: &Tensor, act: Option<Activation>) -> anyhow::Result<Tensor> {
        let (e, b, k) = x.dims3()?;
        let n = self.layers[0].weight.dims()[2];
        let (w, bias) = (contiguous(&self.layers[0].weight)?, contiguous(&self.layers[0].bias)?);
        let mut out = Vec::with_capacity(e * b * n);
        let (sw, lw) = w.storage_and_layout();
        let (sb, lb) = bias.storage_and_layout();
        let ws = cpu::storage_slice(&sw, lw, "layer 0 weight")?;
        let bs = cpu::storage_slice(&sb, lb, "layer 0 bias")?;
        for m in 0..e {
            let xm = contiguous(&x.get(m)?)?;
            let (sx, lx) = xm.storage_and_layout();
            let xs = cpu::storage_slice(&sx, lx, "layer 0 input")?;
            cpu::small_k_forward(xs, &ws[m * k * n..(m + 1) * k * n], &bs[m * n..(m + 1) * n], b, k, n, act, &mut out);
        }
        Ok(Tensor::from_vec(out, (e, b, n), x.device())?)
    }

    /// Backward pass from `d_out = dL/d(output)`, `[members, B, out]`.
    ///
    /// `weight_grads`: return dL/d(params). `input_cols`: return dL/d(input[.., cols]) as
    /// `[members, B, cols.len()]` (per member, not summed). Only the requested matmuls run.
    pub fn backward(
        &self,
        tape: &MlpTape,
        d_out: &Tensor,
        weight_grads: bool,
        input_cols: Option<std::ops::Range<usize>>,
    ) -> anyhow::Result<(Option<MlpGrads>, Option<Tensor>)> {
        let n = self.layers.len();
        ensure!(tape.inputs.len() == n, "tape from a different network");
        let mut gw: Vec<Option<Tensor>> = vec![None; n];
        let mut gb: Vec<Option<Tensor>> = vec![None; n];
        // Invariant at layer l: dz = dL/d(pre-activation output of layer l).
        let mut dz = d_out.clone();
        let mut l = n - 1;
        let unit_out = self.layers[l].weight.dims()[2] == 1;
        if self.kernels == Kernels::CpuFused && unit_out && n >= 2 {
            // One pass for a one-output last layer (the critics): its weight and bias
            // gradients, and the gradient through the activation below with its bias gradient.
            let (dz_prev, sums) = self.unit_out_backward(&tape.inputs[l], &dz, weight_grads)?;
            if let Some([w, b, bp]) = sums {
                gw[l] = Some(w);
                gb[l] = Some(b);
                gb[l - 1] = Some(bp);
            }
            dz = dz_prev;
            l -= 1;
        } else if weight_grads {
            gb[l] = Some(col_sum(&dz, self.kernels)?);
        }
        let mut d_input = None;
        loop {
            let x = &tape.inputs[l];
            let w = &self.layers[l].weight;
            if weight_grads {
                // dW = x^T dz (per member)
                gw[l] = Some(x.transpose(1, 2)?.matmul(&dz)?);
            }
            if l == 0 {
                if let Some(cols) = input_cols.clone() {
                    // dx[:, :, cols] = dz W[cols, :]^T
                    let wc = w.narrow(1, cols.start, cols.len())?;
                    d_input = Some(dz.matmul(&wc.transpose(1, 2)?)?);
                }
                break;
            }
            // dh = dz W^T, then through the activation that produced h = inputs[l].
            let dh = dz.matmul(&w.transpose(1, 2)?)?;
            if l == 1 && weight_grads && input_cols.is_none() && self.small_fan_in() {
                // Through the first activation straight into layer 0's weight and bias
                // gradients, in one pass (dz of layer 0 is never stored).
                let [w0, b0] = self.small_k_wgrad(&dh, x, &tape.inputs[0])?;
                gw[0] = Some(w0);
                gb[0] = Some(b0);
                break;
            }
            let (dz_prev, db) = act_backward(dh, x, self.activation, weight_grads, self.kernels)?;
            gb[l - 1] = db;
            dz = dz_prev;
            l -= 1;
        }
        let grads = if weight_grads {
            let unwrap_all = |v: Vec<Option<Tensor>>| -> anyhow::Result<Vec<Tensor>> {
                v.into_iter()
                    .enumerate()
                    .map(|(l, t)| t.with_context(|| format!("missing gradient of layer {l}")))
                    .collect()
            };
            Some(MlpGrads { weight: unwrap_all(gw)?, bias: unwrap_all(gb)? })
        } else {
            None
        };
        Ok((grads, d_input))
    }

    /// CPU: layer 0's weight and bias gradients from `dh = dL/d(h1)`, `h1 = act(z0)` and the
    /// input `x0: [E, B, k]`: `dz0 = dh act'(h1)`, `dW0 = x0^T dz0`, `db0 = sum_b dz0`.
    fn small_k_wgrad(&self, dh: &Tensor, h1: &Tensor, x0: &Tensor) -> anyhow::Result<[Tensor; 2]> {
        let (e, b, n) = dh.dims3()?;
        let k = x0.dims()[2];
        let (dh, h1) = (contiguous(dh)?, contiguous(h1)?);
        let mut dw = vec![0.0f32; e * k * n];
        let mut db = vec![0.0f32; e * n];
        {
            let (sd, ld) = dh.storage_and_layout();
            let (sh, lh) = h1.storage_and_layout();
            let ds = cpu::storage_slice(&sd, ld, "layer 1 gradient")?;
            let hs = cpu::storage_slice(&sh, lh, "layer 1 activation")?;
            for m in 0..e {
                let xm = contiguous(&x0.get(m)?)?;
                let (sx, lx) = xm.storage_and_layout();
                let xs = cpu::storage_slice(&sx, lx, "layer 0 input")?;
                let r = m * b * n..(m + 1) * b * n;
                cpu::small_k_wgrad(
                    &ds[r.clone()],
                    &hs[r],
                    xs,
                    b,
                    k,
                    n,
                    self.activation,
                    &mut dw[m * k * n..(m + 1) * k * n],
                    &mut db[m * n..(m + 1) * n],
                );
            }
        }
        let dev = dh.device();
        Ok([Tensor::from_vec(dw, (e, k, n), dev)?, Tensor::from_vec(db, (e, 1, n), dev)?])
    }

    /// CPU: backward through a one-output last layer and the activation below it. Returns the
    /// gradient at the previous layer's pre-activation and, with `weight_grads`, the last
    /// layer's weight and bias gradients and the previous layer's bias gradient.
    fn unit_out_backward(&self, x: &Tensor, d_out: &Tensor, weight_grads: bool) -> anyhow::Result<(Tensor, Option<[Tensor; 3]>)> {
        let last = self.layers.len() - 1;
        let (e, b, h) = x.dims3()?;
        let w = &self.layers[last].weight;
        let (x, d, w) = (contiguous(x)?, contiguous(d_out)?, contiguous(w)?);
        let (sx, lx) = x.storage_and_layout();
        let (sd, ld) = d.storage_and_layout();
        let (sw, lw) = w.storage_and_layout();
        let xs = cpu::storage_slice(&sx, lx, "unit_out_backward input")?;
        let ds = cpu::storage_slice(&sd, ld, "unit_out_backward grad")?;
        let ws = cpu::storage_slice(&sw, lw, "unit_out_backward weight")?;
        let mut dz = Vec::with_capacity(e * b * h);
        let dev = x.device();
        let sums = if weight_grads {
            let (mut dw, mut db, mut dbp) = (vec![0.0f32; e * h], vec![0.0f32; e], vec![0.0f32; e * h]);
            cpu::unit_out_backward(xs, ds, ws, b, h, self.activation, &mut dz, Some((&mut dw, &mut db, &mut dbp)));
            Some([
                Tensor::from_vec(dw, (e, h, 1), dev)?,
                Tensor::from_vec(db, (e, 1, 1), dev)?,
                Tensor::from_vec(dbp, (e, 1, h), dev)?,
            ])
        } else {
            cpu::unit_out_backward(xs, ds, ws, b, h, self.activation, &mut dz, None);
            None
        };
        Ok((Tensor::from_vec(dz, (e, b, h), dev)?, sums))
    }

    /// Input gradient `[B, cols.len()]` when row `b` of the output gradient is `d[b]` on member
    /// `member[b]` and zero on the others (a one-output network, e.g. the gradient of
    /// `min_i Q_i`): each row runs back through its own member only, half the work of
    /// [`Mlp::backward`] with two members. No weight gradients.
    pub fn input_grad_selected(
        &self,
        tape: &MlpTape,
        d: &[f32],
        member: &[u8],
        cols: std::ops::Range<usize>,
    ) -> anyhow::Result<Tensor> {
        let n = self.layers.len();
        let dev = self.device().clone();
        ensure!(tape.inputs.len() == n, "tape from a different network");
        ensure!(self.layers[n - 1].weight.dims()[2] == 1, "input_grad_selected needs a one-output network");
        ensure!(d.len() == member.len(), "input_grad_selected: {} gradients, {} choices", d.len(), member.len());
        ensure!(member.iter().all(|&m| (m as usize) < self.members), "input_grad_selected: member out of range");
        let rows = d.len();
        if self.kernels != Kernels::CpuFused || n < 2 {
            // Dense: the gradient as [members, B, 1] with zeros off the chosen member.
            let mut dense = vec![0.0f32; self.members * rows];
            for (b, (&m, &g)) in member.iter().zip(d).enumerate() {
                dense[m as usize * rows + b] = g;
            }
            let d_out = Tensor::from_vec(dense, (self.members, rows, 1), &dev)?;
            let (_, dx) = self.backward(tape, &d_out, false, Some(cols))?;
            return Ok(dx.context("no input gradient")?.sum(0)?);
        }
        // Rows of each member, in order; the per-member gradients below keep this row order.
        let idx: Vec<Vec<u32>> = (0..self.members)
            .map(|m| (0..rows as u32).filter(|&b| member[b as usize] as usize == m).collect())
            .collect();
        let x = contiguous(&tape.inputs[n - 1])?;
        let (_, b, h) = x.dims3()?;
        ensure!(b == rows, "input_grad_selected: tape of {b} rows, {rows} gradients");
        let w_last = contiguous(&self.layers[n - 1].weight)?;
        let mut dz_all = Vec::with_capacity(rows * h);
        {
            let (sx, lx) = x.storage_and_layout();
            let (sw, lw) = w_last.storage_and_layout();
            let xs = cpu::storage_slice(&sx, lx, "input_grad_selected input")?;
            let ws = cpu::storage_slice(&sw, lw, "input_grad_selected weight")?;
            cpu::unit_out_backward_selected(xs, d, ws, member, self.members, rows, h, self.activation, &mut dz_all);
        }
        let dz_all = Tensor::from_vec(dz_all, (rows, h), &dev)?;
        let mut dz: Vec<Option<Tensor>> = Vec::with_capacity(self.members);
        let mut start = 0;
        for rows_m in &idx {
            dz.push((!rows_m.is_empty()).then(|| dz_all.narrow(0, start, rows_m.len())).transpose()?);
            start += rows_m.len();
        }
        let mut out: Vec<f32> = vec![0.0; rows * cols.len()];
        for l in (0..n - 1).rev() {
            let w = &self.layers[l].weight;
            for m in 0..self.members {
                let Some(dzm) = dz[m].take() else { continue };
                let wm = w.get(m)?; // [in, out]
                if l == 0 {
                    let wc = wm.narrow(0, cols.start, cols.len())?;
                    let dx = dzm.matmul(&wc.t()?)?; // [n_m, cols]
                    let v = dx.flatten_all()?.to_vec1::<f32>()?;
                    let k = cols.len();
                    for (r, &bidx) in idx[m].iter().enumerate() {
                        let o = bidx as usize * k;
                        for j in 0..k {
                            out[o + j] += v[r * k + j];
                        }
                    }
                } else {
                    let dh = dzm.matmul(&wm.t()?)?; // [n_m, in]
                    let xl = contiguous(&tape.inputs[l])?;
                    dh.inplace_op2(&xl, &cpu::ActBackwardGathered { act: self.activation, member: m, idx: &idx[m] })?;
                    dz[m] = Some(dh);
                }
            }
        }
        Ok(Tensor::from_vec(out, (rows, cols.len()), &dev)?)
    }

    /// A copy that shares no storage with `self` (e.g. to start target networks).
    pub fn deep_clone(&self) -> anyhow::Result<Self> {
        let mut m = self.clone();
        for d in &mut m.layers {
            d.weight = d.weight.copy()?;
            d.bias = d.bias.copy()?;
        }
        Ok(m)
    }

    /// Polyak averaging toward `source` (same shapes): `p <- (1 - tau) p + tau p_source`.
    /// In place on the CPU: `self` must share no storage with other live tensors you read
    /// later (build targets with [`Mlp::deep_clone`]).
    pub fn polyak_from(&mut self, source: &Mlp, tau: f64) -> anyhow::Result<()> {
        ensure!(self.sizes() == source.sizes() && self.members == source.members, "polyak: different networks");
        for (t, s) in self.layers.iter_mut().zip(&source.layers) {
            for (tt, ss) in [(&mut t.weight, &s.weight), (&mut t.bias, &s.bias)] {
                match self.kernels {
                    Kernels::CpuFused if tt.is_contiguous() && ss.is_contiguous() => {
                        tt.inplace_op2(ss, &cpu::Polyak { tau })?;
                    }
                    _ => *tt = (tt.affine(1.0 - tau, 0.0)? + ss.affine(tau, 0.0)?)?,
                }
            }
        }
        Ok(())
    }

    /// Matmul flops (2 per multiply-add) of each layer's forward pass over `batch` rows, all members.
    pub fn layer_flops(&self, batch: usize) -> Vec<f64> {
        self.layers
            .iter()
            .map(|d| {
                let dims = d.weight.dims();
                2.0 * (dims[0] * dims[1] * dims[2] * batch) as f64
            })
            .collect()
    }

    /// Matmul flops of one forward pass over `batch` rows, all members.
    pub fn forward_flops(&self, batch: usize) -> f64 {
        self.layer_flops(batch).iter().sum()
    }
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

/// Metadata keys [`Actor::export`] reserves for itself.
pub const EXPORT_FORMAT_KEY: &str = "cspr.format";
pub const EXPORT_FORMAT: &str = "cspr-sac-actor-v1";
const EXPORT_ACTIVATION_KEY: &str = "cspr.actor.activation";
const EXPORT_LOG_STD_MIN_KEY: &str = "cspr.actor.log_std_min";
const EXPORT_LOG_STD_MAX_KEY: &str = "cspr.actor.log_std_max";

impl Actor {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        cfg: &SacConfig,
        kernels: Kernels,
        device: &Device,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<Self> {
        let mut sizes = vec![obs_dim];
        sizes.extend(&cfg.actor_hidden);
        sizes.push(2 * act_dim);
        let mlp = Mlp::new(&sizes, 1, cfg.activation, kernels, device, rng)?;
        Self::from_mlp(mlp, act_dim, cfg.log_std_min, cfg.log_std_max)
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

    /// `[B, 2 * act_dim]`: `[mean | unclamped log_std]`.
    pub fn head(&self, obs: &Tensor) -> anyhow::Result<Tensor> {
        Ok(self.mlp.forward(obs)?.squeeze(0)?)
    }

    /// The action distribution at `obs`.
    pub fn distribution(&self, obs: &Tensor) -> anyhow::Result<SquashedGaussian> {
        SquashedGaussian::with_kernels(&self.head(obs)?, self.act_dim, self.log_std_min, self.log_std_max, self.mlp.kernels)
    }

    /// `tanh(mean)`, `[B, act_dim]`, in `[-1, 1]`.
    pub fn deterministic(&self, obs: &Tensor) -> anyhow::Result<Tensor> {
        let head = self.head(obs)?;
        Ok(head.narrow(1, 0, self.act_dim)?.tanh()?)
    }

    /// Writes the actor alone (f32, safetensors) with these documented names and layouts
    /// (`H_i` the hidden sizes, `n` the number of hidden layers):
    /// `actor.fc{i}.weight [H_i, in_i]`, `actor.fc{i}.bias [H_i]` for `i < n`,
    /// `actor.mean.weight [act_dim, H_last]`, `actor.mean.bias [act_dim]`,
    /// `actor.log_std.weight [act_dim, H_last]`, `actor.log_std.bias [act_dim]`.
    /// Forward: `h = act(W x + b)` per hidden layer, `mean = W_mean h + b_mean`,
    /// `log_std = clamp(W_log_std h + b_log_std)`, action `tanh(mean)` (deterministic).
    /// `metadata` goes into the header with the activation and log-std bounds under the
    /// reserved keys `cspr.*`.
    pub fn export(&self, path: &Path, metadata: HashMap<String, String>) -> anyhow::Result<()> {
        let mut meta = metadata;
        for k in meta.keys() {
            ensure!(!k.starts_with("cspr."), "metadata key {k:?} is reserved (prefix \"cspr.\")");
        }
        meta.insert(EXPORT_FORMAT_KEY.into(), EXPORT_FORMAT.into());
        meta.insert(EXPORT_ACTIVATION_KEY.into(), activation_name(self.mlp.activation).into());
        meta.insert(EXPORT_LOG_STD_MIN_KEY.into(), format!("{:?}", self.log_std_min));
        meta.insert(EXPORT_LOG_STD_MAX_KEY.into(), format!("{:?}", self.log_std_max));
        let mut w = TensorFileWriter::default();
        let n = self.mlp.layers.len();
        let a = self.act_dim;
        for (l, d) in self.mlp.layers.iter().enumerate() {
            let wt = d.weight.squeeze(0)?.t()?; // [out, in]
            let b = d.bias.flatten_all()?;
            if l + 1 < n {
                w.f32(&format!("actor.fc{l}.weight"), &wt)?;
                w.f32(&format!("actor.fc{l}.bias"), &b)?;
            } else {
                w.f32("actor.mean.weight", &wt.narrow(0, 0, a)?)?;
                w.f32("actor.mean.bias", &b.narrow(0, 0, a)?)?;
                w.f32("actor.log_std.weight", &wt.narrow(0, a, a)?)?;
                w.f32("actor.log_std.bias", &b.narrow(0, a, a)?)?;
            }
        }
        w.write(path, Some(meta))
    }

    /// Reads a file written by [`Actor::export`]; returns the actor and the header metadata.
    pub fn load_exported(path: &Path, device: &Device) -> anyhow::Result<(Actor, HashMap<String, String>)> {
        let f = TensorFile::read(path)?;
        let ctx = || format!("actor file {}", path.display());
        let meta = f.metadata().clone();
        match meta.get(EXPORT_FORMAT_KEY) {
            Some(v) if v == EXPORT_FORMAT => {}
            other => bail!("{}: metadata {EXPORT_FORMAT_KEY} is {other:?}, expected {EXPORT_FORMAT:?}", ctx()),
        }
        let get = |k: &str| meta.get(k).with_context(|| format!("{}: metadata {k} missing", ctx()));
        let activation = parse_activation(get(EXPORT_ACTIVATION_KEY)?).with_context(ctx)?;
        let log_std_min: f64 = get(EXPORT_LOG_STD_MIN_KEY)?.parse().with_context(ctx)?;
        let log_std_max: f64 = get(EXPORT_LOG_STD_MAX_KEY)?.parse().with_context(ctx)?;
        let mut hidden = 0;
        while f.contains(&format!("actor.fc{hidden}.weight")) {
            hidden += 1;
        }
        let mut layers = Vec::with_capacity(hidden + 1);
        let mut fan_in = None;
        for l in 0..hidden {
            let name = format!("actor.fc{l}.weight");
            let shape = f.shape(&name)?;
            ensure!(shape.len() == 2, "{}: {name} has shape {shape:?}, expected [out, in]", ctx());
            if let Some(p) = fan_in {
                ensure!(shape[1] == p, "{}: {name} takes {} inputs, previous layer gives {p}", ctx(), shape[1]);
            }
            let w = f.f32(&name, &shape, device)?;
            let b = f.f32(&format!("actor.fc{l}.bias"), &[shape[0]], device)?;
            layers.push(dense_from_export(&w, &b)?);
            fan_in = Some(shape[0]);
        }
        let wm_shape = f.shape("actor.mean.weight")?;
        ensure!(wm_shape.len() == 2, "{}: actor.mean.weight has shape {wm_shape:?}", ctx());
        let (a, h) = (wm_shape[0], wm_shape[1]);
        ensure!(a > 0 && h > 0, "{}: actor.mean.weight has shape {wm_shape:?}", ctx());
        if let Some(p) = fan_in {
            ensure!(h == p, "{}: actor.mean.weight takes {h} inputs, last hidden layer gives {p}", ctx());
        }
        let wm = f.f32("actor.mean.weight", &[a, h], device)?;
        let bm = f.f32("actor.mean.bias", &[a], device)?;
        let ws = f.f32("actor.log_std.weight", &[a, h], device)?;
        let bs = f.f32("actor.log_std.bias", &[a], device)?;
        let w = Tensor::cat(&[&wm, &ws], 0)?;
        let b = Tensor::cat(&[&bm, &bs], 0)?;
        layers.push(dense_from_export(&w, &b)?);
        let kernels = Kernels::for_device(device, false);
        let mlp = Mlp::from_layers(layers, activation, kernels).with_context(ctx)?;
        let actor = Actor::from_mlp(mlp, a, log_std_min, log_std_max).with_context(ctx)?;
        Ok((actor, meta))
    }
}

fn dense_from_export(w_out_in: &Tensor, b: &Tensor) -> anyhow::Result<Dense> {
    let (out, _) = w_out_in.dims2()?;
    Ok(Dense {
        weight: w_out_in.t()?.contiguous()?.unsqueeze(0)?,
        bias: b.reshape((1, 1, out))?,
    })
}

pub(crate) fn activation_name(a: Activation) -> &'static str {
    match a {
        Activation::Relu => "relu",
        Activation::Tanh => "tanh",
    }
}

pub(crate) fn parse_activation(s: &str) -> anyhow::Result<Activation> {
    match s {
        "relu" => Ok(Activation::Relu),
        "tanh" => Ok(Activation::Tanh),
        _ => bail!("unknown activation {s:?}"),
    }
}

/// The twin critics `Q_1, Q_2 (s, a)`: an [`Mlp`] with two members whose input is
/// `[obs | action]` and whose output is `[2, B, 1]`.
#[derive(Debug, Clone)]
pub struct Critic {
    pub(crate) mlp: Mlp,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
}

impl Critic {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        cfg: &SacConfig,
        kernels: Kernels,
        device: &Device,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<Self> {
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend(&cfg.critic_hidden);
        sizes.push(1);
        let mlp = Mlp::new(&sizes, 2, cfg.activation, kernels, device, rng)?;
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

// ---------------------------------------------------------------------------------------------
// Element-wise kernels.

fn contiguous(t: &Tensor) -> candle_core::Result<Tensor> {
    if t.is_contiguous() {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

/// `act(z + bias)`; `z: [E, B, n]` (consumed: on the CPU it is overwritten), `bias: [E, 1, n]`.
pub(crate) fn bias_act(z: Tensor, bias: &Tensor, act: Option<Activation>, k: Kernels) -> anyhow::Result<Tensor> {
    match k {
        Kernels::CpuFused => {
            z.inplace_op2(bias, &cpu::BiasAct { act })?;
            Ok(z)
        }
        Kernels::Generic => {
            let y = z.broadcast_add(bias)?;
            Ok(match act {
                None => y,
                Some(Activation::Relu) => y.relu()?,
                Some(Activation::Tanh) => y.tanh()?,
            })
        }
    }
}

/// Through `h = act(z)`: returns `dz = dh * act'(z)` (computed from `h`) and, if `bias_grad`,
/// its sum over the batch, `[E, 1, n]`. `dh` is consumed (overwritten on the CPU).
pub(crate) fn act_backward(
    dh: Tensor,
    h: &Tensor,
    act: Activation,
    bias_grad: bool,
    k: Kernels,
) -> anyhow::Result<(Tensor, Option<Tensor>)> {
    match k {
        Kernels::CpuFused => {
            let (e, _, n) = dh.dims3()?;
            let op = cpu::ActBackward { act, sums: RefCell::new(if bias_grad { vec![0.0; e * n] } else { Vec::new() }) };
            let h = if h.is_contiguous() { h.clone() } else { h.contiguous()? };
            dh.inplace_op2(&h, &op)?;
            let db = if bias_grad {
                Some(Tensor::from_vec(op.sums.into_inner(), (e, 1, n), dh.device())?)
            } else {
                None
            };
            Ok((dh, db))
        }
        Kernels::Generic => {
            let dz = match act {
                Activation::Relu => (&dh * h.gt(0f64)?.to_dtype(dh.dtype())?)?,
                Activation::Tanh => (&dh * h.sqr()?.affine(-1.0, 1.0)?)?,
            };
            let db = if bias_grad { Some(dz.sum_keepdim(1)?) } else { None };
            Ok((dz, db))
        }
    }
}

/// Sum over the batch axis: `[E, B, n]` to `[E, 1, n]`.
pub(crate) fn col_sum(t: &Tensor, k: Kernels) -> anyhow::Result<Tensor> {
    match k {
        Kernels::CpuFused => {
            let (e, b, n) = t.dims3()?;
            let t = if t.is_contiguous() { t.clone() } else { t.contiguous()? };
            let sums = cpu::with_f32(&t, |s| {
                let mut out = vec![0.0f32; e * n];
                cpu::col_sum_slice(s, &mut out, b, n);
                out
            })?;
            Ok(Tensor::from_vec(sums, (e, 1, n), t.device())?)
        }
        Kernels::Generic => Ok(t.sum_keepdim(1)?),
    }
}

/// Errors (naming `what`) unless every element of every tensor is finite.
pub(crate) fn ensure_finite(tensors: &[Tensor], what: &str, k: Kernels) -> anyhow::Result<()> {
    for (i, t) in tensors.iter().enumerate() {
        let finite = match (k, t.dtype()) {
            (Kernels::CpuFused, DType::F32) => {
                let t = if t.is_contiguous() { t.clone() } else { t.contiguous()? };
                cpu::with_f32(&t, cpu::all_finite)?
            }
            _ => {
                // x * 0 is NaN exactly where x is NaN or infinite.
                let s = t.affine(0.0, 0.0)?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
                s.is_finite()
            }
        };
        if !finite {
            bail!("non-finite value in {what} (tensor {i}, shape {:?})", t.dims());
        }
    }
    Ok(())
}

/// CPU kernels over candle's storage.
pub(crate) mod cpu {
    use std::cell::RefCell;

    use candle_core::{bail, CpuStorage, InplaceOp2, Layout, Result, Storage, Tensor};

    use crate::sac::config::Activation;

    /// Defines a kernel twice, for the baseline target and with AVX2 + FMA enabled, and picks at
    /// run time. Rust never contracts `a * b + c` into an FMA, so kernels without `mul_add` give
    /// identical bits either way; those with `mul_add` (the narrow-input layer) are exact FMAs on
    /// both (a library call on CPUs without FMA).
    macro_rules! simd_kernel {
        ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
            $(#[$m])*
            #[allow(clippy::too_many_arguments)]
            $vis fn $name($($arg: $ty),*) $(-> $ret)? {
                #[inline(always)]
                #[allow(clippy::too_many_arguments)]
                fn inner($($arg: $ty),*) $(-> $ret)? $body
                #[cfg(target_arch = "x86_64")]
                {
                    #[target_feature(enable = "avx2,fma")]
                    #[allow(clippy::too_many_arguments)]
                    unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { inner($($arg),*) }
                    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                        // SAFETY: the CPU has AVX2 (checked just above).
                        return unsafe { avx2($($arg),*) };
                    }
                }
                inner($($arg),*)
            }
        };
    }
    pub(crate) use simd_kernel;

    pub(crate) fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
        match s {
            CpuStorage::F32(v) => match l.contiguous_offsets() {
                Some((a, b)) => Ok(&v[a..b]),
                None => bail!("{what}: expected a contiguous tensor"),
            },
            _ => bail!("{what}: expected f32"),
        }
    }

    pub(crate) fn slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> Result<&'a mut [f32]> {
        match s {
            CpuStorage::F32(v) => match l.contiguous_offsets() {
                Some((a, b)) => Ok(&mut v[a..b]),
                None => bail!("{what}: expected a contiguous tensor"),
            },
            _ => bail!("{what}: expected f32"),
        }
    }

    /// The f32 contents of a contiguous CPU tensor's storage (from `Tensor::storage_and_layout`).
    pub(crate) fn storage_slice<'a>(s: &'a Storage, l: &Layout, what: &str) -> Result<&'a [f32]> {
        match s {
            Storage::Cpu(s) => slice(s, l, what),
            _ => bail!("{what}: cpu kernel on a non-cpu tensor"),
        }
    }

    /// Runs `f` on the f32 contents of a contiguous CPU tensor.
    pub(crate) fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
        let (storage, layout) = t.storage_and_layout();
        Ok(f(storage_slice(&storage, layout, "cpu kernel input")?))
    }

    /// NaN-propagating ReLU (like PyTorch's).
    #[inline(always)]
    fn relu(x: f32) -> f32 {
        if x < 0.0 {
            0.0
        } else {
            x
        }
    }

    /// `g * act'(z)` from `y = act(z)`. A select, not a branch, so loops vectorize.
    #[inline(always)]
    pub(crate) fn act_grad(act: Activation, g: f32, y: f32) -> f32 {
        match act {
            Activation::Relu => {
                if y > 0.0 {
                    g
                } else {
                    0.0
                }
            }
            Activation::Tanh => g * (1.0 - y * y),
        }
    }

    simd_kernel! {
        /// No NaN or infinity.
        pub(crate) fn all_finite(s: &[f32]) -> bool {
            const EXP: u32 = 0x7f80_0000;
            s.chunks(1024).all(|c| c.iter().fold(0u32, |acc, x| acc | ((x.to_bits() & EXP == EXP) as u32)) == 0)
        }
    }

    simd_kernel! {
        /// `z[m, r, :] <- act(z[m, r, :] + bias[m, :])`, rows of `n`, `rows` rows per member.
        fn bias_act_slice(z: &mut [f32], bias: &[f32], rows: usize, n: usize, act: Option<Activation>) {
            if rows * n == 0 {
                return;
            }
            for (zm, bm) in z.chunks_exact_mut(rows * n).zip(bias.chunks_exact(n)) {
                for row in zm.chunks_exact_mut(n) {
                    match act {
                        None => row.iter_mut().zip(bm).for_each(|(x, &c)| *x += c),
                        Some(Activation::Relu) => row.iter_mut().zip(bm).for_each(|(x, &c)| *x = relu(*x + c)),
                        Some(Activation::Tanh) => row.iter_mut().zip(bm).for_each(|(x, &c)| *x = (*x + c).tanh()),
                    }
                }
            }
        }
    }

    simd_kernel! {
        /// `d <- d * act'(h)`; with a non-empty `sums` (`members * n`) also its column sums.
        fn act_backward_slice(d: &mut [f32], h: &[f32], sums: &mut [f32], rows: usize, n: usize, act: Activation) {
            if rows * n == 0 {
                return;
            }
            for (m, (dm, hm)) in d.chunks_exact_mut(rows * n).zip(h.chunks_exact(rows * n)).enumerate() {
                if sums.is_empty() {
                    dm.iter_mut().zip(hm).for_each(|(g, &y)| *g = act_grad(act, *g, y));
                } else {
                    let acc = &mut sums[m * n..(m + 1) * n];
                    for (drow, hrow) in dm.chunks_exact_mut(n).zip(hm.chunks_exact(n)) {
                        for ((g, &y), a) in drow.iter_mut().zip(hrow).zip(acc.iter_mut()) {
                            *g = act_grad(act, *g, y);
                            *a += *g;
                        }
                    }
                }
            }
        }
    }

    simd_kernel! {
        /// Column sums: `out[m, :] = sum_r t[m, r, :]`.
        pub(crate) fn col_sum_slice(t: &[f32], out: &mut [f32], rows: usize, n: usize) {
            if rows * n == 0 {
                return;
            }
            for (tm, acc) in t.chunks_exact(rows * n).zip(out.chunks_exact_mut(n)) {
                for row in tm.chunks_exact(n) {
                    acc.iter_mut().zip(row).for_each(|(a, &x)| *a += x);
                }
            }
        }
    }

    simd_kernel! {
        /// `t <- t keep + s take`.
        fn polyak_slice(t: &mut [f32], s: &[f32], keep: f32, take: f32) {
            t.iter_mut().zip(s).for_each(|(t, &s)| *t = *t * keep + s * take);
        }
    }

    simd_kernel! {
        /// Backward through a last layer with a single output, per member `m`:
        /// `x: [M, B, H]` its input (`= act(z)` of the layer before), `d: [M, B]` = dL/dout,
        /// `w: [M, H]`. Appends `dz = d w act'(x)` (`[M, B, H]`, the gradient at the previous
        /// layer's pre-activation) to `dz`; with `sums = Some((dw [M, H], db [M], dbp [M, H]))`
        /// also accumulates `dw = sum_b x d`, `db = sum_b d`, `dbp = sum_b dz`.
        pub(crate) fn unit_out_backward(
            x: &[f32],
            d: &[f32],
            w: &[f32],
            rows: usize,
            h: usize,
            act: Activation,
            dz: &mut Vec<f32>,
            sums: Option<(&mut [f32], &mut [f32], &mut [f32])>,
        ) {
            if rows * h == 0 {
                return;
            }
            match sums {
                None => {
                    for (m, xm) in x.chunks_exact(rows * h).enumerate() {
                        let wm = &w[m * h..(m + 1) * h];
                        for (xr, &dr) in xm.chunks_exact(h).zip(&d[m * rows..(m + 1) * rows]) {
                            dz.extend(xr.iter().zip(wm).map(|(&y, &wj)| act_grad(act, dr * wj, y)));
                        }
                    }
                }
                Some((dw, db, dbp)) => {
                    for (m, xm) in x.chunks_exact(rows * h).enumerate() {
                        let wm = &w[m * h..(m + 1) * h];
                        let dwm = &mut dw[m * h..(m + 1) * h];
                        let dbpm = &mut dbp[m * h..(m + 1) * h];
                        for (xr, &dr) in xm.chunks_exact(h).zip(&d[m * rows..(m + 1) * rows]) {
                            let start = dz.len();
                            dz.extend(xr.iter().zip(wm).map(|(&y, &wj)| act_grad(act, dr * wj, y)));
                            dwm.iter_mut().zip(xr).for_each(|(a, &y)| *a += y * dr);
                            dbpm.iter_mut().zip(&dz[start..]).for_each(|(a, &g)| *a += g);
                            db[m] += dr;
                        }
                    }
                }
            }
        }
    }

    simd_kernel! {
        /// Like [`unit_out_backward`] without sums, where row `b` goes through member
        /// `member[b]` only: appends, for each member in turn, the rows `b` with
        /// `member[b] == m` (in order), `dz = d[b] w[m] act'(x[m, b])`.
        pub(crate) fn unit_out_backward_selected(
            x: &[f32],
            d: &[f32],
            w: &[f32],
            member: &[u8],
            members: usize,
            rows: usize,
            h: usize,
            act: Activation,
            dz: &mut Vec<f32>,
        ) {
            for m in 0..members {
                let wm = &w[m * h..(m + 1) * h];
                for (b, (&mb, &db)) in member.iter().zip(d).enumerate() {
                    if mb as usize == m {
                        let xr = &x[(m * rows + b) * h..(m * rows + b + 1) * h];
                        dz.extend(xr.iter().zip(wm).map(|(&y, &wj)| act_grad(act, db * wj, y)));
                    }
                }
            }
        }
    }

    /// Output columns per register block of the narrow-input kernels (8 AVX2 registers).
    const BLK: usize = 64;

    #[inline(always)]
    fn act_opt(act: Option<Activation>, x: f32) -> f32 {
        match act {
            None => x,
            Some(Activation::Relu) => relu(x),
            Some(Activation::Tanh) => x.tanh(),
        }
    }

    simd_kernel! {
        /// One member of a narrow dense layer: appends `act(b + sum_kk x[r, kk] w[kk, :])` for
        /// each row `r` of `x: [rows, k]`, `w: [k, n]`, `b: [n]`. Accumulates in registers,
        /// 64 columns at a time, with fused multiply-adds.
        pub(crate) fn small_k_forward(x: &[f32], w: &[f32], b: &[f32], rows: usize, k: usize, n: usize, act: Option<Activation>, out: &mut Vec<f32>) {
            if rows * k * n == 0 {
                return;
            }
            for xr in x.chunks_exact(k).take(rows) {
                let mut j0 = 0;
                while j0 + BLK <= n {
                    let mut acc = [0f32; BLK];
                    acc.copy_from_slice(&b[j0..j0 + BLK]);
                    for (kk, &xv) in xr.iter().enumerate() {
                        let wr = &w[kk * n + j0..kk * n + j0 + BLK];
                        for t in 0..BLK {
                            acc[t] = xv.mul_add(wr[t], acc[t]);
                        }
                    }
                    out.extend(acc.iter().map(|&a| act_opt(act, a)));
                    j0 += BLK;
                }
                for j in j0..n {
                    let mut a = b[j];
                    for (kk, &xv) in xr.iter().enumerate() {
                        a = xv.mul_add(w[kk * n + j], a);
                    }
                    out.push(act_opt(act, a));
                }
            }
        }
    }

    simd_kernel! {
        /// One member: `g = dh act'(h)` per row (`dh, h: [rows, n]`), `db += sum_r g`,
        /// `dw[kk, :] += sum_r x[r, kk] g[r, :]` (`x: [rows, k]`, `dw: [k, n]`). Eight rows at a
        /// time, accumulating 64 columns of `dw` in registers.
        pub(crate) fn small_k_wgrad(dh: &[f32], h: &[f32], x: &[f32], rows: usize, k: usize, n: usize, act: Activation, dw: &mut [f32], db: &mut [f32]) {
            const R: usize = 8;
            if rows * k * n == 0 {
                return;
            }
            let mut g = vec![0f32; R * n];
            let mut r0 = 0;
            while r0 < rows {
                let nr = R.min(rows - r0);
                for i in 0..nr {
                    let o = (r0 + i) * n;
                    let gi = &mut g[i * n..(i + 1) * n];
                    for (((gj, &d), &y), bj) in gi.iter_mut().zip(&dh[o..o + n]).zip(&h[o..o + n]).zip(db.iter_mut()) {
                        *gj = act_grad(act, d, y);
                        *bj += *gj;
                    }
                }
                for kk in 0..k {
                    let mut xs = [0f32; R];
                    for i in 0..nr {
                        xs[i] = x[(r0 + i) * k + kk];
                    }
                    let dwr = &mut dw[kk * n..(kk + 1) * n];
                    let mut j0 = 0;
                    while j0 + BLK <= n {
                        let mut acc = [0f32; BLK];
                        acc.copy_from_slice(&dwr[j0..j0 + BLK]);
                        for i in 0..nr {
                            let gr = &g[i * n + j0..i * n + j0 + BLK];
                            for t in 0..BLK {
                                acc[t] = xs[i].mul_add(gr[t], acc[t]);
                            }
                        }
                        dwr[j0..j0 + BLK].copy_from_slice(&acc);
                        j0 += BLK;
                    }
                    for j in j0..n {
                        let mut a = dwr[j];
                        for i in 0..nr {
                            a = xs[i].mul_add(g[i * n + j], a);
                        }
                        dwr[j] = a;
                    }
                }
                r0 += nr;
            }
        }
    }

    simd_kernel! {
        /// `d[i, :] <- d[i, :] * act'(x[m, rows_of_m[i], :])` for `d: [n_m, H]`.
        fn act_backward_gathered_slice(d: &mut [f32], x: &[f32], m: usize, idx: &[u32], rows: usize, h: usize, act: Activation) {
            if rows * h == 0 {
                return;
            }
            for (drow, &b) in d.chunks_exact_mut(h).zip(idx) {
                let start = (m * rows + b as usize) * h;
                let xr = &x[start..start + h];
                drow.iter_mut().zip(xr).for_each(|(g, &y)| *g = act_grad(act, *g, y));
            }
        }
    }

    /// `z <- act(z + b)` with `z: [E, B, n]`, `b: [E, 1, n]`.
    pub(crate) struct BiasAct {
        pub act: Option<Activation>,
    }

    impl InplaceOp2 for BiasAct {
        fn name(&self) -> &'static str {
            "bias_act"
        }

        fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
            let dims = l1.dims();
            if dims.len() != 3 || l2.dims() != [dims[0], 1, dims[2]] {
                bail!("bias_act: shapes {:?} and {:?}", dims, l2.dims());
            }
            let z = slice_mut(s1, l1, "bias_act z")?;
            let bias = slice(s2, l2, "bias_act bias")?;
            bias_act_slice(z, bias, dims[1], dims[2], self.act);
            Ok(())
        }
    }

    /// `dh <- dh * act'(h)` with `dh, h: [E, B, n]`; if `sums` is not empty (`E * n`), also
    /// accumulates the column sums of the result into it.
    pub(crate) struct ActBackward {
        pub act: Activation,
        pub sums: RefCell<Vec<f32>>,
    }

    impl InplaceOp2 for ActBackward {
        fn name(&self) -> &'static str {
            "act_backward"
        }

        fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
            let dims = l1.dims();
            if dims.len() != 3 || l2.dims() != dims {
                bail!("act_backward: shapes {:?} and {:?}", dims, l2.dims());
            }
            let d = slice_mut(s1, l1, "act_backward grad")?;
            let h = slice(s2, l2, "act_backward activation")?;
            let mut sums = self.sums.borrow_mut();
            if !sums.is_empty() && sums.len() != dims[0] * dims[2] {
                bail!("act_backward: sum buffer of {} for {dims:?}", sums.len());
            }
            act_backward_slice(d, h, &mut sums, dims[1], dims[2], self.act);
            Ok(())
        }
    }

    /// `d <- d * act'(x[member, idx[i], :])` with `d: [n, H]` and `x: [E, B, H]`.
    pub(crate) struct ActBackwardGathered<'a> {
        pub act: Activation,
        pub member: usize,
        pub idx: &'a [u32],
    }

    impl InplaceOp2 for ActBackwardGathered<'_> {
        fn name(&self) -> &'static str {
            "act_backward_gathered"
        }

        fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
            let (dd, xd) = (l1.dims(), l2.dims());
            if dd.len() != 2 || xd.len() != 3 || dd[1] != xd[2] || dd[0] != self.idx.len() || self.member >= xd[0] {
                bail!("act_backward_gathered: shapes {dd:?} and {xd:?}");
            }
            if self.idx.iter().any(|&b| b as usize >= xd[1]) {
                bail!("act_backward_gathered: row index out of range");
            }
            let d = slice_mut(s1, l1, "act_backward_gathered grad")?;
            let x = slice(s2, l2, "act_backward_gathered activation")?;
            act_backward_gathered_slice(d, x, self.member, self.idx, xd[1], xd[2], self.act);
            Ok(())
        }
    }

    /// `t <- t + s`.
    pub(crate) struct AddAssign;

    impl InplaceOp2 for AddAssign {
        fn name(&self) -> &'static str {
            "add_assign"
        }

        fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
            if l1.dims() != l2.dims() {
                bail!("add_assign: shapes {:?} and {:?}", l1.dims(), l2.dims());
            }
            let t = slice_mut(s1, l1, "add_assign target")?;
            let s = slice(s2, l2, "add_assign source")?;
            polyak_slice(t, s, 1.0, 1.0);
            Ok(())
        }
    }

    /// `t <- t (1 - tau) + s tau`, element-wise (same rounding as the generic path's
    /// `t.affine(1 - tau, 0) + s.affine(tau, 0)`).
    pub(crate) struct Polyak {
        pub tau: f64,
    }

    impl InplaceOp2 for Polyak {
        fn name(&self) -> &'static str {
            "polyak"
        }

        fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
            if l1.dims() != l2.dims() {
                bail!("polyak: shapes {:?} and {:?}", l1.dims(), l2.dims());
            }
            let t = slice_mut(s1, l1, "polyak target")?;
            let s = slice(s2, l2, "polyak source")?;
            polyak_slice(t, s, (1.0 - self.tau) as f32, self.tau as f32);
            Ok(())
        }
    }
}
