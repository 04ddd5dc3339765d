//! bf16 AMX matrix multiply for Sapphire Rapids (and later) x86-64 CPUs: the one kernel here
//! no crate has (tract-linalg's reads past its buffer when K % 32 != 0), kept small, isolated,
//! and tested against an f64 reference and f32 `gemm` (`tests/amx.rs`); `sac.matmul = "bf16"`.
//!
//! `C (+)= A · B` with f32 inputs given as arbitrary-stride views, converted to
//! bf16 (round to nearest even) while packing into AMX tile layouts, multiplied
//! with `tdpbf16ps` (f32 accumulation) and written as f32 to a row-major C.
//!
//! ```text
//! use cspr::nn::kernels::amx::{amx_available, matmul, AmxScratch, MatMut, MatRef};
//! let (b, i, o) = (256, 128, 64);
//! let x = vec![1.0f32; b * i];
//! let w = vec![0.5f32; i * o];
//! let mut y = vec![0.0f32; b * o];
//! let mut scratch = AmxScratch::new();
//! if amx_available() {
//!     let xm = MatRef::row_major(&x, b, i).unwrap();
//!     let wm = MatRef::row_major(&w, i, o).unwrap();
//!     let mut ym = MatMut::row_major(&mut y, b, o).unwrap();
//!     matmul(&mut ym, xm, wm, false, &mut scratch).unwrap(); // Y = X·W
//!     // dX = dY·Wᵀ: matmul(.., dym, wm.t(), ..);  dW = Xᵀ·dY: matmul(.., xm.t(), dym, ..)
//! }
//! ```

mod detect;
#[cfg(target_arch = "x86_64")]
mod kernel;
mod pack;

pub use detect::amx_available;

use pack::Line;
use std::fmt;

/// Why a call did not compute anything (C is left untouched in every case).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AmxError {
    /// No AMX-BF16 / AVX512-BF16, not Linux x86-64, or the kernel refused the
    /// XTILEDATA permission. Use an f32 fallback.
    Unavailable,
    /// `A.cols != B.rows`, `C.rows != A.rows` or `C.cols != B.cols`
    /// (or a pre-packed B of a different shape).
    DimensionMismatch,
    /// A view does not fit inside its slice (or its index arithmetic overflows), or
    /// a mutable view has `row_stride < cols`.
    OutOfBounds,
}

impl fmt::Display for AmxError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AmxError::Unavailable => f.write_str("AMX-BF16 is not available on this CPU/OS"),
            AmxError::DimensionMismatch => f.write_str("matrix dimensions do not match"),
            AmxError::OutOfBounds => f.write_str("matrix view does not fit its slice"),
        }
    }
}

impl std::error::Error for AmxError {}

/// Read-only f32 matrix view: element `(i, j)` is `data[i * row_stride + j * col_stride]`.
///
/// Invariant (checked by the constructors): every element of the view is inside
/// `data`. Strides may be anything (including 0, or overlapping); `t()` swaps
/// the roles of rows and columns, which is how `Wᵀ` / `Xᵀ` are expressed.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

fn view_fits(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    if rows == 0 || cols == 0 {
        return true;
    }
    let last = (rows - 1).checked_mul(rs).and_then(|r| (cols - 1).checked_mul(cs).and_then(|c| r.checked_add(c)));
    matches!(last, Some(l) if l < len)
}

impl<'a> MatRef<'a> {
    /// General strided view. Errors with `OutOfBounds` if it does not fit `data`.
    pub fn new(data: &'a [f32], rows: usize, cols: usize, row_stride: usize, col_stride: usize) -> Result<Self, AmxError> {
        if !view_fits(data.len(), rows, cols, row_stride, col_stride) {
            return Err(AmxError::OutOfBounds);
        }
        Ok(MatRef { data, rows, cols, rs: row_stride, cs: col_stride })
    }
    /// Dense row-major `rows x cols` view (row stride = `cols`).
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Result<Self, AmxError> {
        Self::new(data, rows, cols, cols, 1)
    }
    /// Transposed view (no copy).
    pub fn t(self) -> Self {
        MatRef { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    pub fn row_stride(&self) -> usize {
        self.rs
    }
    pub fn col_stride(&self) -> usize {
        self.cs
    }
}

/// Mutable row-major f32 view: element `(i, j)` is `data[i * row_stride + j]`.
/// Invariant: fits `data`, and `row_stride >= cols` when `rows > 1` (rows disjoint).
#[derive(Debug)]
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    rs: usize,
}

impl<'a> MatMut<'a> {
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize, row_stride: usize) -> Result<Self, AmxError> {
        if (rows > 1 && row_stride < cols) || !view_fits(data.len(), rows, cols, row_stride, 1) {
            return Err(AmxError::OutOfBounds);
        }
        Ok(MatMut { data, rows, cols, rs: row_stride })
    }
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Result<Self, AmxError> {
        Self::new(data, rows, cols, cols)
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    pub fn row_stride(&self) -> usize {
        self.rs
    }
}

/// Reusable packing buffers (A panel <= 32 KiB, B up to `ceil(N/16) * min(ceil(K/32), 16)` KiB).
/// Keep one per thread and pass it to every call: after the first call with the
/// largest shape no further allocation happens.
#[derive(Default)]
pub struct AmxScratch {
    a: Vec<Line>,
    b: Vec<Line>,
}

impl AmxScratch {
    pub fn new() -> Self {
        Self::default()
    }
    /// Bytes currently held.
    pub fn capacity_bytes(&self) -> usize {
        (self.a.capacity() + self.b.capacity()) * std::mem::size_of::<Line>()
    }
}

/// B (K x N) converted to bf16 and packed once into VNNI tiles, for reuse across
/// calls (e.g. a weight matrix used by many forward passes).
#[derive(Default)]
pub struct PackedB {
    lines: Vec<Line>,
    k: usize,
    n: usize,
}

impl PackedB {
    pub fn new() -> Self {
        Self::default()
    }
    /// (Re)packs `b`, reusing the allocation. Errors with `Unavailable` without AMX.
    pub fn pack(&mut self, b: MatRef<'_>) -> Result<(), AmxError> {
        if !amx_available() {
            return Err(AmxError::Unavailable);
        }
        let kbt = b.rows.div_ceil(32);
        let need = pack::b_lines(b.cols, kbt);
        // Every line of the packed range is written by the packer: no clearing needed.
        self.lines.resize(need, pack::ZERO_LINE);
        self.k = b.rows;
        self.n = b.cols;
        #[cfg(target_arch = "x86_64")]
        if need > 0 {
            // SAFETY: amx_available() implies AVX512F/BW/VL/BF16.
            unsafe { pack::pack_b_range(&b, 0, kbt, &mut self.lines) };
        }
        Ok(())
    }
    pub fn rows(&self) -> usize {
        self.k
    }
    pub fn cols(&self) -> usize {
        self.n
    }
}

fn check_shapes(c: &MatMut<'_>, m: usize, k: usize, kb: usize, n: usize) -> Result<(), AmxError> {
    if k != kb || c.rows != m || c.cols != n {
        return Err(AmxError::DimensionMismatch);
    }
    Ok(())
}

/// Handles empty shapes; returns true when there is nothing left to do.
fn trivial(c: &mut MatMut<'_>, k: usize, accumulate: bool) -> bool {
    if c.rows == 0 || c.cols == 0 {
        return true;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..c.rows {
                c.data[r * c.rs..][..c.cols].fill(0.0);
            }
        }
        return true;
    }
    false
}

/// `C = A·B` (or `C += A·B` when `accumulate`), bf16 inputs, f32 accumulation.
///
/// `A` is M x K, `B` is K x N (any strides, e.g. `w.t()`), `C` is M x N row-major.
/// On error nothing is written. Inputs are rounded to bf16 (RNE; denormals flush to
/// zero), products are exact and accumulated in f32.
pub fn matmul(c: &mut MatMut<'_>, a: MatRef<'_>, b: MatRef<'_>, accumulate: bool, scratch: &mut AmxScratch) -> Result<(), AmxError> {
    if !amx_available() {
        return Err(AmxError::Unavailable);
    }
    check_shapes(c, a.rows, a.cols, b.rows, b.cols)?;
    if trivial(c, a.cols, accumulate) {
        return Ok(());
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: amx_available() returned true; shapes checked, all non-empty.
    unsafe {
        kernel::run(c, &a, kernel::BOperand::Raw(&b), accumulate, scratch)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (b, accumulate, scratch);
    Ok(())
}

/// Like [`matmul`] with a pre-packed B.
pub fn matmul_prepacked(
    c: &mut MatMut<'_>,
    a: MatRef<'_>,
    b: &PackedB,
    accumulate: bool,
    scratch: &mut AmxScratch,
) -> Result<(), AmxError> {
    if !amx_available() {
        return Err(AmxError::Unavailable);
    }
    check_shapes(c, a.rows, a.cols, b.k, b.n)?;
    if trivial(c, a.cols, accumulate) {
        return Ok(());
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: amx_available() returned true; shapes checked, all non-empty; `b`
    // was packed for exactly k x n.
    unsafe {
        kernel::run(c, &a, kernel::BOperand::Packed { lines: &b.lines, kbt: b.k.div_ceil(32) }, accumulate, scratch)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (b, accumulate, scratch);
    Ok(())
}

/// Flat-argument form of [`matmul`]: `A(i,p) = a[i*a_rs + p*a_cs]`,
/// `B(p,j) = b[p*b_rs + j*b_cs]`, `C(i,j) = c[i*c_rs + j]`.
#[allow(clippy::too_many_arguments)]
pub fn matmul_strided(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    b_rs: usize,
    b_cs: usize,
    c: &mut [f32],
    c_rs: usize,
    accumulate: bool,
    scratch: &mut AmxScratch,
) -> Result<(), AmxError> {
    let am = MatRef::new(a, m, k, a_rs, a_cs)?;
    let bm = MatRef::new(b, k, n, b_rs, b_cs)?;
    let mut cm = MatMut::new(c, m, n, c_rs)?;
    matmul(&mut cm, am, bm, accumulate, scratch)
}

/// MLP forward `Y (+)= X·W`: X `[batch x inp]`, W `[inp x out]`, Y `[batch x out]`, all dense row-major.
#[allow(clippy::too_many_arguments)]
pub fn linear_forward(
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    batch: usize,
    inp: usize,
    out: usize,
    accumulate: bool,
    scratch: &mut AmxScratch,
) -> Result<(), AmxError> {
    matmul(&mut MatMut::row_major(y, batch, out)?, MatRef::row_major(x, batch, inp)?, MatRef::row_major(w, inp, out)?, accumulate, scratch)
}

/// MLP input gradient `dX (+)= dY·Wᵀ`: dY `[batch x out]`, W `[inp x out]`, dX `[batch x inp]`.
#[allow(clippy::too_many_arguments)]
pub fn linear_input_grad(
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
    batch: usize,
    inp: usize,
    out: usize,
    accumulate: bool,
    scratch: &mut AmxScratch,
) -> Result<(), AmxError> {
    matmul(
        &mut MatMut::row_major(dx, batch, inp)?,
        MatRef::row_major(dy, batch, out)?,
        MatRef::row_major(w, inp, out)?.t(),
        accumulate,
        scratch,
    )
}

/// MLP weight gradient `dW (+)= Xᵀ·dY`: X `[batch x inp]`, dY `[batch x out]`, dW `[inp x out]`.
#[allow(clippy::too_many_arguments)]
pub fn linear_weight_grad(
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
    batch: usize,
    inp: usize,
    out: usize,
    accumulate: bool,
    scratch: &mut AmxScratch,
) -> Result<(), AmxError> {
    matmul(
        &mut MatMut::row_major(dw, inp, out)?,
        MatRef::row_major(x, batch, inp)?.t(),
        MatRef::row_major(dy, batch, out)?,
        accumulate,
        scratch,
    )
}

/// Heuristic from the single-core benchmark on Sapphire Rapids (see REPORT.md):
/// `true` when the AMX path, conversion and packing included, is expected to beat
/// f32 `gemm` for an `m x k · k x n` product. A small contraction (`k < 16`: the
/// tile is padded to 32) or a tiny `m`/`n` (padded to 16) wastes most of each tile,
/// and for those shapes f32 is as fast or faster.
pub fn amx_recommended(m: usize, n: usize, k: usize) -> bool {
    amx_available() && k >= 16 && m >= 16 && n >= 4 && m.saturating_mul(n).saturating_mul(k) >= 32 * 32 * 32
}

/// The bf16 value (as bits) the packers produce for `x`: round to nearest even,
/// NaN -> quiet NaN (sign and top payload kept), denormals -> signed zero.
pub fn bf16_bits(x: f32) -> u16 {
    let u = x.to_bits();
    if x.is_nan() {
        return ((u >> 16) | 0x40) as u16;
    }
    if u & 0x7f80_0000 == 0 {
        return ((u >> 16) & 0x8000) as u16; // zero or denormal -> signed zero
    }
    let r = u.wrapping_add(0x7fff + ((u >> 16) & 1));
    (r >> 16) as u16
}

/// `x` rounded to bf16 and widened back to f32 (what the kernel multiplies).
pub fn bf16_round(x: f32) -> f32 {
    f32::from_bits((bf16_bits(x) as u32) << 16)
}

#[cfg(all(test, target_arch = "x86_64"))]
mod unit {
    use super::*;
    use std::arch::x86_64::*;

    #[test]
    fn transpose16_matches_scalar() {
        if !amx_available() {
            eprintln!("skipping: AMX unavailable");
            return;
        }
        #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
        fn go() {
            let src: Vec<i32> = (0..256).collect();
            let mut r = [_mm512_setzero_si512(); 16];
            for (i, ri) in r.iter_mut().enumerate() {
                // SAFETY: 16 i32 in range.
                *ri = unsafe { _mm512_loadu_si512(src[i * 16..].as_ptr().cast()) };
            }
            let mut out = [pack::ZERO_LINE; 16];
            pack::transpose16_store(&r, &mut out);
            for (i, line) in out.iter().enumerate() {
                for j in 0..16 {
                    let v = line.0[2 * j] as i32 | ((line.0[2 * j + 1] as i32) << 16);
                    assert_eq!(v, (j * 16 + i) as i32, "row {i} col {j}");
                }
            }
        }
        // SAFETY: features implied by amx_available().
        unsafe { go() }
    }

    #[test]
    fn vector_conversion_matches_scalar_bf16_bits() {
        if !amx_available() {
            eprintln!("skipping: AMX unavailable");
            return;
        }
        let mut state = 0x1234_5678_9abc_def0u64;
        let check = |bits: &[u32; 32]| {
            let x: [f32; 32] = bits.map(f32::from_bits);
            // SAFETY: features implied by amx_available().
            let v = unsafe { pack::cvt32(&x) };
            for i in 0..32 {
                assert_eq!(v[i], bf16_bits(x[i]), "x = {:e} ({:#010x})", x[i], bits[i]);
            }
        };
        let specials = [
            0u32,
            0x8000_0000,
            1,
            0x807f_ffff,
            0x0080_0000,
            0x7f7f_ffff,
            0x7f80_0000,
            0xff80_0000,
            0x7fc0_0000,
            0x7f80_0001,
            0xffbf_ffff,
            0x3f80_8000,
            0x3f81_8000,
            0x3f80_8001,
            0x3f80_7fff,
            0x7f7f_8000,
        ];
        let mut blk = [0u32; 32];
        for (i, s) in specials.iter().enumerate() {
            blk[i] = *s;
            blk[i + 16] = *s ^ 0x8000_0000;
        }
        check(&blk);
        for _ in 0..200_000 {
            for b in blk.iter_mut() {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                *b = (state >> 11) as u32;
            }
            check(&blk);
        }
    }
}
