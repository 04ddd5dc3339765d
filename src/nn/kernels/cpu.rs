//! CPU kernels over candle's storage: element-wise passes, the narrow first layer, the
//! one-output last layer, and in-place ops (`InplaceOp2`). Each is a plain loop over slices,
//! compiled twice (baseline and AVX2 + FMA, chosen at run time by [`simd_kernel!`]); the generic
//! path (`Kernels::Generic`, stock candle ops) is their reference in the tests.
use std::cell::RefCell;

use candle_core::{bail, CpuStorage, InplaceOp2, Layout, Result, Storage, Tensor};

use crate::config::Activation;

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

/// All f32 values of a CPU tensor's storage, whatever its layout (for strided views).
pub(crate) fn storage_all<'a>(s: &'a Storage, what: &str) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(CpuStorage::F32(v)) => Ok(v),
        Storage::Cpu(_) => bail!("{what}: expected f32"),
        _ => bail!("{what}: cpu kernel on a non-cpu tensor"),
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
/// `t.affine(1 - tau, 0) + s.affine(tau, 0)`), in chunks side by side on `pool` if given.
pub(crate) struct Polyak<'a> {
    pub tau: f64,
    pub pool: Option<&'a rayon::ThreadPool>,
}

impl InplaceOp2 for Polyak<'_> {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
        if l1.dims() != l2.dims() {
            bail!("polyak: shapes {:?} and {:?}", l1.dims(), l2.dims());
        }
        let t = slice_mut(s1, l1, "polyak target")?;
        let s = slice(s2, l2, "polyak source")?;
        let (keep, take) = ((1.0 - self.tau) as f32, self.tau as f32);
        const CHUNK: usize = 16 * 1024;
        match self.pool {
            Some(pool) if t.len() > CHUNK => {
                let len = t.len().div_ceil(pool.current_num_threads() + 1);
                let parts: Vec<std::sync::Mutex<&mut [f32]>> = t.chunks_mut(len).map(std::sync::Mutex::new).collect();
                super::fork_join(Some(pool), parts.len(), |i| {
                    let mut ti = parts[i].lock().unwrap_or_else(|e| e.into_inner());
                    let m = ti.len();
                    polyak_slice(&mut ti, &s[i * len..i * len + m], keep, take);
                });
            }
            _ => polyak_slice(t, s, keep, take),
        }
        Ok(())
    }
}
