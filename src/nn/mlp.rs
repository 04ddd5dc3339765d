//! A multi-layer perceptron with an explicit forward and backward pass: `members` networks of
//! identical shape stacked along a leading axis (`weight: [members, in, out]`,
//! `bias: [members, 1, out]`), so the twin critics run as one batched matmul per layer.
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
//! On the CPU the narrow first layer (8-10 inputs, where gemm is inefficient) is one fused loop
//! forward and backward, and the one-output last layer of the critics one pass backward
//! (`kernels::cpu`); elsewhere the same arithmetic is spelled with candle ops.
use anyhow::{ensure, Context};
use candle_core::{Device, Tensor};
use candle_nn::{Init, VarBuilder};

use super::kernels::{act_backward, bias_act, col_sum, contiguous, cpu, matmul, Kernels, SMALL_FAN_IN};
use crate::config::{Activation, MatmulPrecision};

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
    /// Arithmetic of the matmuls (CPU kernels only).
    pub(crate) precision: MatmulPrecision,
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
    /// The MLP with layer sizes `sizes = [in, hidden.., out]` whose parameters `vb` gives, named
    /// `fc{l}.weight` `[members, in, out]` and `fc{l}.bias` `[members, 1, out]`; fresh ones are
    /// initialised like PyTorch's `nn.Linear` (uniform in `±1/sqrt(fan_in)`).
    pub fn new(vb: &VarBuilder, sizes: &[usize], members: usize, activation: Activation, kernels: Kernels) -> anyhow::Result<Self> {
        Self::with_out_init(vb, sizes, members, activation, kernels, 1.0)
    }

    /// [`Mlp::new`] with the last layer's fresh initialisation scaled by `out_scale` (0: exactly
    /// zero). Loaded parameters are taken as they are.
    pub fn with_out_init(
        vb: &VarBuilder,
        sizes: &[usize],
        members: usize,
        activation: Activation,
        kernels: Kernels,
        out_scale: f64,
    ) -> anyhow::Result<Self> {
        ensure!(sizes.len() >= 2, "an MLP needs at least an input and an output size");
        ensure!(out_scale.is_finite() && out_scale >= 0.0, "the output layer's init scale must be >= 0, got {out_scale}");
        ensure!(sizes.iter().all(|&s| s > 0), "MLP layer sizes must be positive, got {sizes:?}");
        ensure!(members > 0, "an MLP needs at least one member");
        let mut layers = Vec::with_capacity(sizes.len() - 1);
        for (l, w) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (w[0], w[1]);
            let last = l + 2 == sizes.len();
            let bound = if last { out_scale } else { 1.0 } / (fan_in as f64).sqrt();
            let init = if bound > 0.0 { Init::Uniform { lo: -bound, up: bound } } else { Init::Const(0.0) };
            let vl = vb.pp(format!("fc{l}"));
            layers.push(Dense {
                weight: vl.get_with_hints((members, fan_in, fan_out), "weight", init)?,
                bias: vl.get_with_hints((members, 1, fan_out), "bias", init)?,
            });
        }
        Self::from_layers(layers, activation, kernels)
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
        Ok(Self { layers, activation, members, kernels, precision: MatmulPrecision::F32 })
    }

    /// The same network computing its matmuls with `p` (`sac.matmul`).
    pub fn with_precision(mut self, p: MatmulPrecision) -> Self {
        self.precision = p;
        self
    }

    pub fn precision(&self) -> MatmulPrecision {
        self.precision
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

    /// The kernels it computes with.
    pub fn kernels(&self) -> Kernels {
        self.kernels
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
                bias_act(matmul(&h, &d.weight, self.kernels, self.precision)?, &d.bias, act, self.kernels)?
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
                gw[l] = Some(matmul(&x.transpose(1, 2)?, &dz, self.kernels, self.precision)?);
            }
            if l == 0 {
                if let Some(cols) = input_cols.clone() {
                    // dx[:, :, cols] = dz W[cols, :]^T
                    let wc = w.narrow(1, cols.start, cols.len())?;
                    d_input = Some(matmul(&dz, &wc.transpose(1, 2)?, self.kernels, self.precision)?);
                }
                break;
            }
            // dh = dz W^T, then through the activation that produced h = inputs[l].
            let dh = matmul(&dz, &w.transpose(1, 2)?, self.kernels, self.precision)?;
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
                    let dx = matmul(&dzm, &wc.t()?, self.kernels, self.precision)?; // [n_m, cols]
                    let v = dx.flatten_all()?.to_vec1::<f32>()?;
                    let k = cols.len();
                    for (r, &bidx) in idx[m].iter().enumerate() {
                        let o = bidx as usize * k;
                        for j in 0..k {
                            out[o + j] += v[r * k + j];
                        }
                    }
                } else {
                    let dh = matmul(&dzm, &wm.t()?, self.kernels, self.precision)?; // [n_m, in]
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
        self.polyak_from_on(source, tau, None)
    }

    /// [`Mlp::polyak_from`] with the CPU pass spread over `pool` (the same bits).
    pub fn polyak_from_on(&mut self, source: &Mlp, tau: f64, pool: Option<&rayon::ThreadPool>) -> anyhow::Result<()> {
        ensure!(self.sizes() == source.sizes() && self.members == source.members, "polyak: different networks");
        for (t, s) in self.layers.iter_mut().zip(&source.layers) {
            for (tt, ss) in [(&mut t.weight, &s.weight), (&mut t.bias, &s.bias)] {
                match self.kernels {
                    Kernels::CpuFused if tt.is_contiguous() && ss.is_contiguous() => {
                        tt.inplace_op2(ss, &cpu::Polyak { tau, pool })?;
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
