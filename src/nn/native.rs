//! A one-member MLP's forward and backward passes in plain f32 over slices, for learners that
//! run many small passes (APG: one forward and one backward pass per rollout step) where
//! candle's per-operation overhead (a tensor per op, views, copies to and from `Vec`) costs
//! more than the arithmetic. The parameters are a copy of an [`Mlp`]'s (candle stays the
//! source of truth and the reference: `tests/native_mlp.rs` holds outputs and gradients to it).
//!
//! - Forward: one pass over a block of rows; the hidden layers' products are single-threaded
//!   `gemm` calls (as `kernels::matmul`), the narrow first layer and the narrow head are loops
//!   the compiler vectorises (`simd_kernel!`). Only the first `out_cols` outputs are computed
//!   (APG uses the actor's mean, not its log-std).
//! - Backward: one pass back through the layers per forward pass, in any order, giving the
//!   input gradient at once and keeping each layer's pre-activation gradient; the parameter
//!   gradient of every pass is then one product per layer over all passes stacked
//!   ([`NativeMlp::param_grads`]), the shape `gemm` runs fastest.
//!
//! Everything is a pure function of the parameters and the inputs: the same bits for the same
//! block of rows, whatever thread runs it.
use anyhow::{ensure, Result};

use super::kernels::cpu::{act_grad, simd_kernel};
use super::mlp::{Mlp, MlpGrads};
use crate::config::Activation;

/// Layer 0 with at most this many inputs, and a head of at most this many outputs, run as
/// plain loops instead of `gemm` (too narrow for its tiles).
const NARROW: usize = 32;

/// A plain-f32 copy of a one-member MLP: layer `l`'s weight `[fan_in, fan_out]` row-major (as
/// candle stores it) and its transpose, and its bias.
#[derive(Debug, Clone)]
pub struct NativeMlp {
    sizes: Vec<usize>,
    activation: Activation,
    weight: Vec<Vec<f32>>,
    /// `weight[l]` transposed, `[fan_out, fan_in]`: contiguous rows for the narrow products.
    weight_t: Vec<Vec<f32>>,
    bias: Vec<Vec<f32>>,
    /// `weight_t[0]` with its rows padded to 16 (a first layer of at most 16 inputs).
    weight_t16: Vec<f32>,
}

/// What the forward passes of one block of `rows` rows keep for the backward passes: every
/// layer's input for each pass, contiguous over passes, and, once a pass's backward has run,
/// every layer's pre-activation gradient (the last layer's `out_cols` wide).
#[derive(Debug, Clone, Default)]
pub struct NativeTape {
    rows: usize,
    out_cols: usize,
    passes: usize,
    max_passes: usize,
    /// `inputs[l]`: `passes x rows x fan_in(l)`.
    inputs: Vec<Vec<f32>>,
    /// `dz[l]`: `passes x rows x width(l)`, `width = fan_out` (`out_cols` for the last layer).
    dz: Vec<Vec<f32>>,
}

impl NativeTape {
    /// Empty the tape for up to `max_passes` passes over `rows` rows keeping `out_cols`
    /// outputs. Its buffers are kept and only grow (their old values are never read: every
    /// pass writes its slices before they are used), so a reused tape allocates nothing.
    pub fn reset(&mut self, net: &NativeMlp, rows: usize, out_cols: usize, max_passes: usize) {
        let layers = net.sizes.len() - 1;
        self.rows = rows;
        self.out_cols = out_cols;
        self.passes = 0;
        self.max_passes = max_passes;
        self.inputs.resize_with(layers, Vec::new);
        self.dz.resize_with(layers, Vec::new);
        for l in 0..layers {
            let width = if l + 1 == layers { out_cols } else { net.sizes[l + 1] };
            let (ni, nz) = (max_passes * rows * net.sizes[l], max_passes * rows * width);
            if self.inputs[l].len() < ni {
                self.inputs[l].resize(ni, 0.0);
            }
            if self.dz[l].len() < nz {
                self.dz[l].resize(nz, 0.0);
            }
        }
    }

    /// Forward passes recorded.
    pub fn passes(&self) -> usize {
        self.passes
    }
}

simd_kernel! {
    /// `out[r, :] = act(b + x[r, :] W)` for a narrow `x` (`rows x k`), `W: [k, n]` row-major,
    /// 32 columns at a time in registers (exact FMAs, so the same bits with or without AVX2).
    fn narrow_in_forward(x: &[f32], w: &[f32], b: &[f32], rows: usize, k: usize, n: usize, act: Option<Activation>, out: &mut [f32]) {
        const BLK: usize = 32;
        for r in 0..rows {
            let xr = &x[r * k..(r + 1) * k];
            let or = &mut out[r * n..(r + 1) * n];
            let mut j0 = 0;
            while j0 < n {
                let width = BLK.min(n - j0);
                let mut acc = [0f32; BLK];
                acc[..width].copy_from_slice(&b[j0..j0 + width]);
                for (kk, &xv) in xr.iter().enumerate() {
                    let wr = &w[kk * n + j0..kk * n + j0 + width];
                    for t in 0..width {
                        acc[t] = xv.mul_add(wr[t], acc[t]);
                    }
                }
                for t in 0..width {
                    or[j0 + t] = activate(act, acc[t]);
                }
                j0 += width;
            }
        }
    }
}

simd_kernel! {
    /// `out[r, j] = b[j] + x[r, :] . wt[j, :]` for a narrow head (`wt: [n, k]`, the weight
    /// transposed), eight partial sums per dot product.
    fn narrow_out_forward(x: &[f32], wt: &[f32], b: &[f32], rows: usize, k: usize, n: usize, out: &mut [f32]) {
        for r in 0..rows {
            let xr = &x[r * k..(r + 1) * k];
            for j in 0..n {
                out[r * n + j] = b[j] + dot(xr, &wt[j * k..(j + 1) * k]);
            }
        }
    }
}

simd_kernel! {
    /// `dx[r, :] = sum_j d[r, j] wt[j, :]` (`d: [rows, n]`, `wt: [n, k]`): the input gradient of
    /// a narrow head.
    fn narrow_out_backward(d: &[f32], wt: &[f32], rows: usize, k: usize, n: usize, dx: &mut [f32]) {
        for r in 0..rows {
            let dr = &mut dx[r * k..(r + 1) * k];
            dr.fill(0.0);
            for j in 0..n {
                let g = d[r * n + j];
                let wr = &wt[j * k..(j + 1) * k];
                for t in 0..k {
                    dr[t] = g.mul_add(wr[t], dr[t]);
                }
            }
        }
    }
}

simd_kernel! {
    /// `out += x W` for `x: [rows, k]` and `W: [k, n]`, both row-major: tiles of 4 rows x 16
    /// columns held in eight vector registers over the whole k loop (W's 16 columns of a row
    /// loaded once per 4 rows), the tails one row or one column at a time. No packing: the
    /// weights are read in place (they stay in the L2 cache over a rollout), which is what
    /// makes short products (16 rows) cheaper than `gemm`'s.
    fn tile_matmul(x: &[f32], w: &[f32], rows: usize, k: usize, n: usize, out: &mut [f32]) {
        const C: usize = 16;
        const RB: usize = 4;
        assert!(x.len() >= rows * k && w.len() >= k * n && out.len() >= rows * n);
        let mut j0 = 0;
        while j0 + C <= n {
            let mut r0 = 0;
            while r0 + RB <= rows {
                let xs: [&[f32]; RB] = std::array::from_fn(|i| &x[(r0 + i) * k..(r0 + i + 1) * k]);
                let mut acc = [[0f32; C]; RB];
                for (i, a) in acc.iter_mut().enumerate() {
                    a.copy_from_slice(&out[(r0 + i) * n + j0..(r0 + i) * n + j0 + C]);
                }
                for (kk, wrow) in w.chunks_exact(n).take(k).enumerate() {
                    let wr: &[f32; C] = wrow[j0..j0 + C].try_into().unwrap();
                    for i in 0..RB {
                        let xv = xs[i][kk];
                        for t in 0..C {
                            acc[i][t] = xv.mul_add(wr[t], acc[i][t]);
                        }
                    }
                }
                for (i, a) in acc.iter().enumerate() {
                    out[(r0 + i) * n + j0..(r0 + i) * n + j0 + C].copy_from_slice(a);
                }
                r0 += RB;
            }
            for r in r0..rows {
                let xr = &x[r * k..(r + 1) * k];
                let mut acc = [0f32; C];
                acc.copy_from_slice(&out[r * n + j0..r * n + j0 + C]);
                for (kk, wrow) in w.chunks_exact(n).take(k).enumerate() {
                    let wr: &[f32; C] = wrow[j0..j0 + C].try_into().unwrap();
                    for t in 0..C {
                        acc[t] = xr[kk].mul_add(wr[t], acc[t]);
                    }
                }
                out[r * n + j0..r * n + j0 + C].copy_from_slice(&acc);
            }
            j0 += C;
        }
        for r in 0..rows {
            for j in j0..n {
                let mut a = out[r * n + j];
                for kk in 0..k {
                    a = x[r * k + kk].mul_add(w[kk * n + j], a);
                }
                out[r * n + j] = a;
            }
        }
    }
}

simd_kernel! {
    /// `dx[r, :k] = sum_j d[r, j] wt16[j, :]` for a narrow input (`k <= 16`; `wt16: [n, 16]`,
    /// the weight transposed and padded to 16 columns): four independent accumulators of 16
    /// lanes over j, so the loop is not one chain of dependent FMAs.
    fn narrow_in_backward16(d: &[f32], wt16: &[f32], rows: usize, k: usize, n: usize, dx: &mut [f32]) {
        const L: usize = 16;
        const Q: usize = 4;
        for r in 0..rows {
            let dr = &d[r * n..(r + 1) * n];
            let mut acc = [[0f32; L]; Q];
            let mut j = 0;
            while j + Q <= n {
                for q in 0..Q {
                    let g = dr[j + q];
                    let wr: &[f32; L] = wt16[(j + q) * L..(j + q + 1) * L].try_into().unwrap();
                    for t in 0..L {
                        acc[q][t] = g.mul_add(wr[t], acc[q][t]);
                    }
                }
                j += Q;
            }
            for jj in j..n {
                let wr: &[f32; L] = wt16[jj * L..(jj + 1) * L].try_into().unwrap();
                for t in 0..L {
                    acc[0][t] = dr[jj].mul_add(wr[t], acc[0][t]);
                }
            }
            for t in 0..k {
                dx[r * k + t] = (acc[0][t] + acc[1][t]) + (acc[2][t] + acc[3][t]);
            }
        }
    }
}

simd_kernel! {
    /// `g[i] *= act'(y[i])` in place.
    fn act_backward_inplace(g: &mut [f32], y: &[f32], act: Activation) {
        for (gi, &yi) in g.iter_mut().zip(y) {
            *gi = act_grad(act, *gi, yi);
        }
    }
}

simd_kernel! {
    /// `x[i] = act(x[i])` in place.
    fn activate_inplace(x: &mut [f32], act: Activation) {
        for v in x.iter_mut() {
            *v = activate(Some(act), *v);
        }
    }
}

/// `a . b` with eight partial sums in a fixed order (a vector register's lanes).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 8;
    let mut acc = [0f32; L];
    let chunks = a.len() / L;
    for c in 0..chunks {
        for t in 0..L {
            acc[t] = a[c * L + t].mul_add(b[c * L + t], acc[t]);
        }
    }
    let mut s = 0.0;
    for i in chunks * L..a.len() {
        s = a[i].mul_add(b[i], s);
    }
    acc.iter().fold(s, |x, y| x + y)
}

#[inline(always)]
fn activate(act: Option<Activation>, x: f32) -> f32 {
    match act {
        Some(Activation::Relu) => {
            if x < 0.0 {
                0.0
            } else {
                x
            }
        }
        Some(Activation::Tanh) => x.tanh(),
        None => x,
    }
}

/// `dst (+)= lhs rhs` with `m x k` and `k x n` operands given by their strides (element
/// `(i, j)` of `lhs` at `i * lhs_rs + j * lhs_cs`), `dst` row-major `m x n`; single-threaded
/// `gemm` (`accumulate`: add to `dst`, else overwrite it).
#[allow(clippy::too_many_arguments)]
fn gemm_into(m: usize, n: usize, k: usize, dst: &mut [f32], accumulate: bool, lhs: &[f32], lhs_rs: usize, lhs_cs: usize, rhs: &[f32], rhs_rs: usize, rhs_cs: usize) {
    if m * n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    let reach = |rs: usize, cs: usize, rows: usize, cols: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(dst.len() >= m * n && reach(lhs_rs, lhs_cs, m, k) < lhs.len() && reach(rhs_rs, rhs_cs, k, n) < rhs.len(), "gemm_into: operand outside its slice");
    // SAFETY: every element either operand reaches lies inside its slice (checked above); dst
    // holds m * n values, row-major; gemm reads and writes nothing else.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            if accumulate { 1.0f32 } else { 0.0 },
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

impl NativeMlp {
    /// A copy of `mlp`'s parameters (one member, f32, any device).
    pub fn from_mlp(mlp: &Mlp) -> Result<Self> {
        ensure!(mlp.members() == 1, "the native MLP runs one network, not {} stacked", mlp.members());
        let sizes = mlp.sizes();
        let (mut weight, mut weight_t, mut bias) = (Vec::new(), Vec::new(), Vec::new());
        for (l, d) in mlp.layers.iter().enumerate() {
            let (fan_in, fan_out) = (sizes[l], sizes[l + 1]);
            let w = d.weight.flatten_all()?.to_vec1::<f32>()?;
            let mut wt = vec![0f32; w.len()];
            for i in 0..fan_in {
                for j in 0..fan_out {
                    wt[j * fan_in + i] = w[i * fan_out + j];
                }
            }
            weight.push(w);
            weight_t.push(wt);
            bias.push(d.bias.flatten_all()?.to_vec1::<f32>()?);
        }
        let (fan_in, fan_out) = (sizes[0], sizes[1]);
        let mut weight_t16 = Vec::new();
        if fan_in <= 16 {
            weight_t16 = vec![0f32; fan_out * 16];
            for j in 0..fan_out {
                weight_t16[j * 16..j * 16 + fan_in].copy_from_slice(&weight_t[0][j * fan_in..(j + 1) * fan_in]);
            }
        }
        Ok(Self { sizes, activation: mlp.activation(), weight, weight_t, bias, weight_t16 })
    }

    /// `[in, hidden.., out]`.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    fn layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Output `[rows, out_cols]` (the first `out_cols` outputs) of input `x: [rows, in]`; with
    /// `tape`, the pass is recorded on it (after [`NativeTape::reset`] for `rows`, `out_cols`).
    pub fn forward(&self, x: &[f32], rows: usize, out_cols: usize, tape: &mut NativeTape, out: &mut [f32]) {
        let layers = self.layers();
        let n_in = self.sizes[0];
        assert!(out_cols <= self.sizes[layers], "{out_cols} outputs of {}", self.sizes[layers]);
        assert!(tape.rows == rows && tape.out_cols == out_cols && tape.inputs.len() == layers, "tape not reset for this pass");
        assert!(tape.passes < tape.max_passes, "the tape holds {} passes", tape.max_passes);
        assert!(x.len() >= rows * n_in && out.len() >= rows * out_cols, "forward: short input or output");
        let p = tape.passes;
        tape.inputs[0][p * rows * n_in..(p + 1) * rows * n_in].copy_from_slice(&x[..rows * n_in]);
        for l in 0..layers {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let last = l + 1 == layers;
            let start = tape.passes * rows * fan_in;
            // The layer's input is this pass's slice of the tape; its output goes to the next
            // layer's tape (hidden) or to `out` (last).
            let (lower, upper) = tape.inputs.split_at_mut(l + 1);
            let input = &lower[l][start..start + rows * fan_in];
            if last {
                if out_cols <= NARROW {
                    narrow_out_forward(input, &self.weight_t[l][..out_cols * fan_in], &self.bias[l], rows, fan_in, out_cols, out);
                } else {
                    for r in 0..rows {
                        out[r * out_cols..(r + 1) * out_cols].copy_from_slice(&self.bias[l][..out_cols]);
                    }
                    gemm_into(rows, out_cols, fan_in, out, true, input, fan_in, 1, &self.weight[l], fan_out, 1);
                }
                break;
            }
            let y = &mut upper[0][p * rows * fan_out..(p + 1) * rows * fan_out];
            let act = self.activation;
            if l == 0 && fan_in <= NARROW {
                narrow_in_forward(input, &self.weight[l], &self.bias[l], rows, fan_in, fan_out, Some(act), y);
            } else {
                for r in 0..rows {
                    y[r * fan_out..(r + 1) * fan_out].copy_from_slice(&self.bias[l]);
                }
                tile_matmul(input, &self.weight[l], rows, fan_in, fan_out, y);
                activate_inplace(y, act);
            }
        }
        tape.passes += 1;
    }

    /// The backward pass of recorded pass `pass` from `d_out = dL/d(output[:, ..out_cols])`
    /// (`[rows, out_cols]`; the other outputs have no gradient): the input gradient into
    /// `d_in` (`[rows, in]`), and each layer's pre-activation gradient kept on the tape for
    /// [`NativeMlp::param_grads`]. Passes may run back in any order; each once.
    pub fn backward(&self, tape: &mut NativeTape, pass: usize, d_out: &[f32], d_in: &mut [f32]) {
        let layers = self.layers();
        let (rows, out_cols) = (tape.rows, tape.out_cols);
        assert!(pass < tape.passes, "pass {pass} of {} recorded", tape.passes);
        assert!(d_out.len() >= rows * out_cols && d_in.len() >= rows * self.sizes[0], "backward: short gradient");
        let width = |l: usize| if l + 1 == layers { out_cols } else { self.sizes[l + 1] };
        let at = |l: usize| pass * rows * width(l)..(pass + 1) * rows * width(l);
        tape.dz[layers - 1][at(layers - 1)].copy_from_slice(&d_out[..rows * out_cols]);
        let NativeTape { inputs, dz, .. } = tape;
        for l in (0..layers).rev() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = width(l);
            let (below, here) = dz.split_at_mut(l);
            let g = &here[0][at(l)];
            // dx = dz W^T (W's first `w` columns), into the layer below's dz or into d_in.
            let dx: &mut [f32] = if l == 0 { &mut d_in[..rows * fan_in] } else { &mut below[l - 1][pass * rows * fan_in..(pass + 1) * rows * fan_in] };
            if l + 1 == layers && w <= NARROW {
                narrow_out_backward(g, &self.weight_t[l][..w * fan_in], rows, fan_in, w, dx);
            } else if l == 0 && fan_in <= 16 {
                narrow_in_backward16(g, &self.weight_t16, rows, fan_in, fan_out, dx);
            } else if l == 0 && fan_in <= NARROW {
                // dx[r, :] = sum_j dz[r, j] W^T[j, :]: the head's loop on W^T's short rows.
                narrow_out_backward(g, &self.weight_t[l], rows, fan_in, fan_out, dx);
            } else if w == fan_out {
                // dx = dz W^T, W^T row-major `[fan_out, fan_in]`.
                dx.fill(0.0);
                tile_matmul(g, &self.weight_t[l], rows, fan_out, fan_in, dx);
            } else {
                // A wide head's first `w` columns: rhs(j, i) = W[i, j], W^T by strides.
                gemm_into(rows, fan_in, w, dx, false, g, w, 1, &self.weight[l], 1, fan_out);
            }
            if l > 0 {
                let y = &inputs[l][pass * rows * fan_in..(pass + 1) * rows * fan_in];
                act_backward_inplace(dx, y, self.activation);
            }
        }
    }

    /// The parameter gradient, summed over every recorded pass (each of whose backward passes
    /// has run), in [`Mlp::params`]' layout as flat vectors: `[w0, b0, w1, b1, ..]`, the last
    /// layer's columns past `out_cols` zero.
    pub fn param_grads(&self, tape: &NativeTape) -> Vec<Vec<f32>> {
        let layers = self.layers();
        let (rows, out_cols) = (tape.rows, tape.out_cols);
        let k = tape.passes * rows;
        let mut out = Vec::with_capacity(2 * layers);
        for l in 0..layers {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = if l + 1 == layers { out_cols } else { fan_out };
            let x = &tape.inputs[l][..k * fan_in];
            let g = &tape.dz[l][..k * w];
            // dW[:, ..w] = X^T G over every row of every pass.
            let mut dw_narrow = vec![0f32; fan_in * w];
            gemm_into(fan_in, w, k, &mut dw_narrow, false, x, 1, fan_in, g, w, 1);
            let mut db = vec![0f32; fan_out];
            for r in 0..k {
                for (b, &v) in db[..w].iter_mut().zip(&g[r * w..(r + 1) * w]) {
                    *b += v;
                }
            }
            let dw = if w == fan_out {
                dw_narrow
            } else {
                let mut full = vec![0f32; fan_in * fan_out];
                for i in 0..fan_in {
                    full[i * fan_out..i * fan_out + w].copy_from_slice(&dw_narrow[i * w..(i + 1) * w]);
                }
                full
            };
            out.push(dw);
            out.push(db);
        }
        out
    }
}

/// Flat gradients (`NativeMlp::param_grads`' layout) as an [`MlpGrads`] of `mlp`'s shapes, on
/// its device.
pub fn to_mlp_grads(flat: Vec<Vec<f32>>, mlp: &Mlp) -> Result<MlpGrads> {
    let params = mlp.params();
    ensure!(flat.len() == params.len(), "{} gradient tensors for {} parameters", flat.len(), params.len());
    let mut weight = Vec::new();
    let mut bias = Vec::new();
    for (i, (g, p)) in flat.into_iter().zip(&params).enumerate() {
        let t = candle_core::Tensor::from_vec(g, p.dims(), p.device())?;
        if i % 2 == 0 {
            weight.push(t);
        } else {
            bias.push(t);
        }
    }
    Ok(MlpGrads { weight, bias })
}

/// `acc[i] += g[i]` over every tensor, in order (a fixed-order reduction of blocks' gradients).
pub fn add_grads(acc: &mut [Vec<f32>], g: &[Vec<f32>]) {
    for (a, b) in acc.iter_mut().zip(g) {
        for (x, y) in a.iter_mut().zip(b) {
            *x += *y;
        }
    }
}
