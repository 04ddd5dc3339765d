//! The numerical kernels every part of the learner uses (a leaf: it uses nothing of `nn` or the learners):
//! matrix products, the element-wise passes of the networks (bias + activation and its
//! backward, column sums), finiteness checks; in two implementations, [`Kernels::CpuFused`]
//! (fused loops over CPU storage, `cpu.rs`, and `gemm` called directly, single-threaded, so that
//! the learner decides how work is spread over the cores) and [`Kernels::Generic`] (stock candle
//! ops, any device: the path CUDA takes). Tests run both on the CPU and compare them.
use std::cell::RefCell;

use anyhow::bail;
use candle_core::{DType, Device, Tensor};

use crate::config::{Activation, MatmulPrecision};

pub mod amx;
pub(crate) mod cpu;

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

pub(crate) fn contiguous(t: &Tensor) -> candle_core::Result<Tensor> {
    if t.is_contiguous() {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

/// `a @ b` for `a: [E, M, K]` and `b: [E, K, N]` (or both 2-D), any strides (transposed and
/// broadcast views included): `[E, M, N]` (or `[M, N]`). On the CPU ([`Kernels::CpuFused`]) one
/// single-threaded `gemm` call per member on candle's storage, so that the learner alone decides
/// how an update is spread over threads (candle's own matmul would start its thread pool inside
/// each of ours); the same arithmetic as candle's matmul with one thread, hence the same bits.
///
/// With `p = Bf16` and AMX present, the products whose shapes pay (`amx::amx_recommended`) run
/// on the AMX tiles (bf16 inputs, f32 accumulation); the others stay f32.
pub(crate) fn matmul(a: &Tensor, b: &Tensor, k: Kernels, p: MatmulPrecision) -> anyhow::Result<Tensor> {
    if k == Kernels::Generic || a.dtype() != DType::F32 || b.dtype() != DType::F32 {
        return Ok(a.matmul(b)?);
    }
    let (ad, bd) = (a.dims(), b.dims());
    let rank = ad.len();
    anyhow::ensure!(
        (rank == 2 || rank == 3) && bd.len() == rank && ad[rank - 1] == bd[rank - 2] && ad[..rank - 2] == bd[..rank - 2],
        "matmul of shapes {ad:?} and {bd:?}"
    );
    let members = if rank == 3 { ad[0] } else { 1 };
    let (m, kk, n) = (ad[rank - 2], ad[rank - 1], bd[rank - 1]);
    let mut out = vec![0f32; members * m * n];
    {
        let (sa, la) = a.storage_and_layout();
        let (sb, lb) = b.storage_and_layout();
        let av = cpu::storage_all(&sa, "matmul lhs")?;
        let bv = cpu::storage_all(&sb, "matmul rhs")?;
        let (sta, stb) = (la.stride(), lb.stride());
        let batch = |st: &[usize]| if rank == 3 { st[0] } else { 0 };
        let (a_e, a_r, a_c) = (batch(sta), sta[rank - 2], sta[rank - 1]);
        let (b_e, b_r, b_c) = (batch(stb), stb[rank - 2], stb[rank - 1]);
        // Every element either operand can reach must lie inside its storage.
        let last = |off: usize, e: usize, r: usize, c: usize, rows: usize, cols: usize| {
            off + members.saturating_sub(1) * e + rows.saturating_sub(1) * r + cols.saturating_sub(1) * c
        };
        if m * n * kk > 0 {
            anyhow::ensure!(last(la.start_offset(), a_e, a_r, a_c, m, kk) < av.len(), "matmul lhs view outside its storage");
            anyhow::ensure!(last(lb.start_offset(), b_e, b_r, b_c, kk, n) < bv.len(), "matmul rhs view outside its storage");
        }
        let use_amx = p == MatmulPrecision::Bf16 && amx::amx_recommended(m, n, kk) && bf16_available();
        if use_amx {
            AMX_MATMULS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        for e in 0..members {
            if m * n * kk == 0 {
                continue;
            }
            let dst = &mut out[e * m * n..(e + 1) * m * n];
            if use_amx {
                let (ao, bo) = (la.start_offset() + e * a_e, lb.start_offset() + e * b_e);
                AMX_SCRATCH.with(|s| {
                    amx::matmul_strided(m, n, kk, &av[ao..], a_r, a_c, &bv[bo..], b_r, b_c, dst, n, false, &mut s.borrow_mut())
                })
                .map_err(|e| anyhow::anyhow!("bf16 matmul {m}x{kk}x{n}: {e}"))?;
                continue;
            }
            // SAFETY: the bounds of both views were checked above; `dst` holds m * n values,
            // row-major (column stride 1, row stride n); gemm reads and writes nothing else.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    kk,
                    dst.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    av.as_ptr().add(la.start_offset() + e * a_e),
                    a_c as isize,
                    a_r as isize,
                    bv.as_ptr().add(lb.start_offset() + e * b_e),
                    b_c as isize,
                    b_r as isize,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        }
    }
    let shape: Vec<usize> = if rank == 3 { vec![members, m, n] } else { vec![m, n] };
    Ok(Tensor::from_vec(out, shape, a.device())?)
}

/// While alive, the calling thread flushes denormal results to zero and reads denormal inputs as
/// zero (MXCSR FTZ and DAZ, as GPUs and the bf16 tiles do); the previous mode comes back on drop.
/// Dead units' gradients are exactly zero, so their Adam moments, and then activations and
/// gradients that touch them, decay into denormals, and every f32 operation on a denormal takes a
/// microcode assist on x86 (some hundred cycles): measured here, a long run's updates became about
/// half as fast. Values that small (below 1.2e-38) change no step.
pub struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl FlushDenormals {
    pub fn new() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let saved = mxcsr();
            set_mxcsr(saved | FTZ | DAZ);
            Self { saved }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Self {}
        }
    }
}

impl Default for FlushDenormals {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for FlushDenormals {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        set_mxcsr(self.saved);
    }
}

#[cfg(target_arch = "x86_64")]
const FTZ: u32 = 1 << 15;
#[cfg(target_arch = "x86_64")]
const DAZ: u32 = 1 << 6;

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr: u32 = 0;
    // SAFETY: stmxcsr stores this thread's 32-bit MXCSR into `csr`, which is valid for writes.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags)) };
    csr
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(csr: u32) {
    // SAFETY: ldmxcsr loads MXCSR from `csr`; the values written here differ from the thread's own
    // only in FTZ and DAZ, which change how denormals are treated and never unmask an exception.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags)) };
}

/// Runs `f(i)` for every `i` in `0..n` and returns the results in order: `f(0)` on the calling
/// thread while the others run on `pool`, whose threads wake up while the caller already works
/// (a handoff of every part to the pool would wait for a sleeping thread before anything ran). The
/// learner's pool has one thread fewer than the parts it splits into.
pub fn fork_join<T: Send>(pool: Option<&rayon::ThreadPool>, n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let Some(pool) = pool.filter(|_| n > 1) else {
        return (0..n).map(f).collect();
    };
    let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
    let (first, rest) = slots.split_first_mut().expect("n > 1");
    let f = &f;
    pool.in_place_scope(|s| {
        for (i, slot) in rest.iter_mut().enumerate() {
            s.spawn(move |_| *slot = Some(f(i + 1)));
        }
        *first = Some(f(0));
    });
    slots.into_iter().map(|s| s.expect("every part ran")).collect()
}

thread_local! {
    /// Packing buffers of the AMX kernel, one set per thread (the learner's threads each have
    /// their own), reused across calls.
    static AMX_SCRATCH: RefCell<amx::AmxScratch> = RefCell::new(amx::AmxScratch::new());
}

/// Matmuls this process has run on the AMX tiles: what a run's provenance reports as the
/// precision that actually ran (`run.json`'s `matmul_ran`), not what was asked for.
static AMX_MATMULS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

pub fn amx_matmuls() -> u64 {
    AMX_MATMULS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Whether bf16 matmuls can run here (AMX, asked for once); a note on stderr the first time
/// they cannot, since the run then computes in f32.
pub fn bf16_available() -> bool {
    static NOTED: std::sync::Once = std::sync::Once::new();
    let ok = amx::amx_available();
    if !ok {
        NOTED.call_once(|| eprintln!("note: sac.matmul = \"bf16\" but this CPU has no usable AMX-BF16: computing in f32"));
    }
    ok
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