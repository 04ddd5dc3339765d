//! f32 -> bf16 converting packers into the AMX tile layouts.
//!
//! Packed buffers are slices of 64-byte aligned [`Line`]s; one tile is 16 lines
//! (1 KiB). Two layouts are produced:
//!
//! * **A tile** (16 rows x 32 k): line `r` holds `bf16(A[m0 + r][k0 + 0..32])`.
//! * **B tile** (VNNI, 16 k-pairs x 16 columns x 2): line `kp` holds, at u16 index
//!   `2n + j`, `bf16(B[k0 + 2kp + j][n0 + n])`.
//!
//! Everything outside the logical matrix (M, N or K padding) is written as +0.0, so
//! the tile kernel never sees garbage; sources are only read through masked loads
//! whose active lanes are proven in-bounds by the [`MatRef`] invariant, so nothing
//! past the caller's slice is ever touched.
//!
//! The conversion is `vcvtne2ps2bf16` (round to nearest even; NaN stays NaN and is
//! quietened; denormal inputs become signed zero, exactly like [`super::bf16_bits`]).

/// One 64-byte cache line of bf16 values (a tile row).
#[derive(Clone, Copy)]
#[repr(C, align(64))]
pub(crate) struct Line(pub [u16; 32]);

pub(crate) const ZERO_LINE: Line = Line([0; 32]);
/// Lines per 1 KiB tile.
pub(crate) const TILE_LINES: usize = 16;

#[inline]
pub(crate) fn div_ceil(a: usize, b: usize) -> usize {
    a.div_ceil(b)
}

/// Number of `Line`s needed by [`pack_b_range`] for `cols` columns and `kcb` k-tiles.
#[inline]
pub(crate) fn b_lines(cols: usize, kcb: usize) -> usize {
    div_ceil(cols, 16) * kcb * TILE_LINES
}

#[cfg(target_arch = "x86_64")]
pub(crate) use imp::*;

#[cfg(target_arch = "x86_64")]
mod imp {
    use super::*;
    use super::super::MatRef;
    use std::arch::x86_64::*;

    /// `permutexvar_epi16` index: interleave u16 lanes 0..16 (lo row) with 16..32 (hi row).
    static INTERLEAVE: [u16; 32] = {
        let mut t = [0u16; 32];
        let mut n = 0;
        while n < 16 {
            t[2 * n] = n as u16;
            t[2 * n + 1] = 16 + n as u16;
            n += 1;
        }
        t
    };

    #[inline(always)]
    fn mask16(n: usize) -> u16 {
        if n >= 16 { 0xFFFF } else { ((1u32 << n) - 1) as u16 }
    }

    /// Loads `min(n_valid, 16)` consecutive f32 starting at `base + off`; other lanes 0.
    ///
    /// # Safety
    /// Elements `off .. off + min(n_valid, 16)` must lie inside the allocation behind
    /// `base` (they are the only ones accessed: masked-off lanes are never read and
    /// never fault). AVX512F must be available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    #[inline]
    unsafe fn load16(base: *const f32, off: usize, n_valid: usize) -> __m512 {
        if n_valid == 0 {
            _mm512_setzero_ps()
        } else {
            // SAFETY: n_valid > 0 so `off` itself is in bounds (caller contract); the
            // masked load reads only the first min(n_valid,16) lanes.
            unsafe { _mm512_maskz_loadu_ps(mask16(n_valid), base.add(off)) }
        }
    }

    /// bf16 of `lo` in u16 lanes 0..16 and of `hi` in lanes 16..32 (RNE).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    #[inline]
    fn cvt2(lo: __m512, hi: __m512) -> __m512i {
        // SAFETY of the transmute: __m512bh and __m512i are both plain 64-byte vectors.
        unsafe { std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo)) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    #[inline]
    fn interleave_idx() -> __m512i {
        // SAFETY: INTERLEAVE is a 64-byte static; unaligned load is fine.
        unsafe { _mm512_loadu_si512(INTERLEAVE.as_ptr().cast()) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    #[inline]
    fn store_line(l: &mut Line, v: __m512i) {
        // SAFETY: `l` is a valid, 64-byte aligned, 64-byte long exclusive reference.
        unsafe { _mm512_store_si512((l as *mut Line).cast(), v) }
    }

    /// Transposes a 16x16 matrix of 32-bit elements held in `r` (row i = r[i]) and
    /// stores row j of the transpose to `out[j]` directly from registers.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    #[inline]
    pub(crate) fn transpose16_store(r: &[__m512i; 16], out: &mut [Line]) {
        let out = &mut out[..16];
        let mut t = [_mm512_setzero_si512(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
        }
        let mut u = [_mm512_setzero_si512(); 16];
        for g in 0..4 {
            let b = 4 * g;
            u[b] = _mm512_unpacklo_epi64(t[b], t[b + 2]);
            u[b + 1] = _mm512_unpackhi_epi64(t[b], t[b + 2]);
            u[b + 2] = _mm512_unpacklo_epi64(t[b + 1], t[b + 3]);
            u[b + 3] = _mm512_unpackhi_epi64(t[b + 1], t[b + 3]);
        }
        // u[4g + j], 128-bit lane L = column 4L + j of rows 4g..4g+4.
        for j in 0..4 {
            let v0 = _mm512_shuffle_i32x4::<0x44>(u[j], u[4 + j]);
            let v1 = _mm512_shuffle_i32x4::<0xEE>(u[j], u[4 + j]);
            let v2 = _mm512_shuffle_i32x4::<0x44>(u[8 + j], u[12 + j]);
            let v3 = _mm512_shuffle_i32x4::<0xEE>(u[8 + j], u[12 + j]);
            store_line(&mut out[j], _mm512_shuffle_i32x4::<0x88>(v0, v2));
            store_line(&mut out[4 + j], _mm512_shuffle_i32x4::<0xDD>(v0, v2));
            store_line(&mut out[8 + j], _mm512_shuffle_i32x4::<0x88>(v1, v3));
            store_line(&mut out[12 + j], _mm512_shuffle_i32x4::<0xDD>(v1, v3));
        }
    }

    /// Converts 32 f32 with the packers' instruction (for tests / scalar paths).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    pub(crate) fn cvt32(x: &[f32; 32]) -> [u16; 32] {
        // SAFETY: `x` is 32 valid f32 (two 16-lane loads).
        let (lo, hi) = unsafe { (_mm512_loadu_ps(x.as_ptr()), _mm512_loadu_ps(x.as_ptr().add(16))) };
        let mut out = Line([0; 32]);
        store_line(&mut out, cvt2(lo, hi));
        out.0
    }

    /// Packs an A panel: rows `m0 .. m0 + 16*mh`, k-tiles `kt0 .. kt0 + kcb`.
    /// Tile `(h, kt)` goes to lines `(h*kcb + kt)*16 ..`.
    ///
    /// # Safety
    /// AVX512F/BW/VL/BF16 must be available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    pub(crate) unsafe fn pack_a_panel(a: &MatRef<'_>, m0: usize, mh: usize, kt0: usize, kcb: usize, out: &mut [Line]) {
        let out = &mut out[..mh * kcb * TILE_LINES]; // bounds check once
        let k0 = kt0 * 32;
        let ptr = a.data.as_ptr();
        if a.cs == 1 || a.cols <= 1 {
            // Rows contiguous along k: two masked loads + one convert per tile row.
            // Tile by tile, so the panel is written sequentially.
            for h in 0..mh {
                let rbase = m0 + h * 16;
                let mv = a.rows.saturating_sub(rbase).min(16);
                for kt in 0..kcb {
                    let tile = &mut out[(h * kcb + kt) * TILE_LINES..][..TILE_LINES];
                    let kk = k0 + kt * 32;
                    let nv = a.cols.saturating_sub(kk).min(32);
                    let (nlo, nhi) = (nv.min(16), nv.saturating_sub(16));
                    for (r, line) in tile.iter_mut().enumerate() {
                        if r >= mv || nv == 0 {
                            *line = ZERO_LINE;
                            continue;
                        }
                        let base = (rbase + r) * a.rs + kk * a.cs;
                        // SAFETY: elements (rbase + r, kk + i) for i < nv are inside the
                        // matrix, hence inside `a.data` (MatRef invariant); with
                        // cs == 1 (or nv == 1) they are at base + i.
                        let (lo, hi) = unsafe { (load16(ptr, base, nlo), load16(ptr, base + 16, nhi)) };
                        store_line(line, cvt2(lo, hi));
                    }
                }
            }
        } else if a.rs == 1 || a.rows <= 1 {
            // Columns contiguous along m (A = Xᵀ): build k-pair rows, then transpose.
            let il = interleave_idx();
            for h in 0..mh {
                let rbase = m0 + h * 16;
                let mv = a.rows.saturating_sub(rbase).min(16);
                for kt in 0..kcb {
                    let tile = &mut out[(h * kcb + kt) * TILE_LINES..][..TILE_LINES];
                    if mv == 0 {
                        tile.fill(ZERO_LINE);
                        continue;
                    }
                    let mut v = [_mm512_setzero_si512(); 16];
                    for (kp, vk) in v.iter_mut().enumerate() {
                        let k = k0 + kt * 32 + 2 * kp;
                        // SAFETY: for a valid k, elements (rbase + i, k), i < mv, are in
                        // the matrix and (rs == 1 or mv == 1) at offset base + i.
                        let lo = if k < a.cols { unsafe { load16(ptr, rbase * a.rs + k * a.cs, mv) } } else { _mm512_setzero_ps() };
                        let hi =
                            if k + 1 < a.cols { unsafe { load16(ptr, rbase * a.rs + (k + 1) * a.cs, mv) } } else { _mm512_setzero_ps() };
                        *vk = _mm512_permutexvar_epi16(il, cvt2(lo, hi));
                    }
                    transpose16_store(&v, tile);
                }
            }
        } else {
            // Arbitrary strides: gather (bounds-checked) then convert.
            for h in 0..mh {
                for r in 0..16 {
                    let row = m0 + h * 16 + r;
                    for kt in 0..kcb {
                        let kk = k0 + kt * 32;
                        let mut tmp = [0f32; 32];
                        if row < a.rows {
                            let nv = a.cols.saturating_sub(kk).min(32);
                            for (i, t) in tmp.iter_mut().enumerate().take(nv) {
                                *t = a.data[row * a.rs + (kk + i) * a.cs];
                            }
                        }
                        out[(h * kcb + kt) * TILE_LINES + r] = Line(cvt32(&tmp));
                    }
                }
            }
        }
    }

    /// Packs k-tiles `kt0 .. kt0 + kcb` of B (all columns) into VNNI B tiles;
    /// tile `(nt, kt)` goes to lines `(nt*kcb + kt)*16 ..`.
    ///
    /// # Safety
    /// AVX512F/BW/VL/BF16 must be available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    pub(crate) unsafe fn pack_b_range(b: &MatRef<'_>, kt0: usize, kcb: usize, out: &mut [Line]) {
        let nbt = div_ceil(b.cols, 16);
        let out = &mut out[..nbt * kcb * TILE_LINES];
        let ptr = b.data.as_ptr();
        if b.cs == 1 || b.cols <= 1 {
            // Rows contiguous along n (forward W, weight-grad dZ): convert two k rows,
            // interleave into k-pairs.
            let il = interleave_idx();
            for nt in 0..nbt {
                let n0 = nt * 16;
                let nv = (b.cols - n0).min(16);
                for kt in 0..kcb {
                    let tile = &mut out[(nt * kcb + kt) * TILE_LINES..][..TILE_LINES];
                    for (kp, line) in tile.iter_mut().enumerate() {
                        let k = (kt0 + kt) * 32 + 2 * kp;
                        // SAFETY: for valid k, elements (k, n0 + i), i < nv, are in the
                        // matrix and (cs == 1 or nv == 1) at offset base + i.
                        let lo = if k < b.rows { unsafe { load16(ptr, k * b.rs + n0 * b.cs, nv) } } else { _mm512_setzero_ps() };
                        let hi = if k + 1 < b.rows { unsafe { load16(ptr, (k + 1) * b.rs + n0 * b.cs, nv) } } else { _mm512_setzero_ps() };
                        store_line(line, _mm512_permutexvar_epi16(il, cvt2(lo, hi)));
                    }
                }
            }
        } else if b.rs == 1 || b.rows <= 1 {
            // Columns contiguous along k (B = Wᵀ): each column gives 16 k-pairs as
            // 32-bit lanes; a 16x16 transpose puts k-pairs on tile rows.
            for nt in 0..nbt {
                let n0 = nt * 16;
                for kt in 0..kcb {
                    let kk = (kt0 + kt) * 32;
                    let nvk = b.rows.saturating_sub(kk).min(32);
                    let mut w = [_mm512_setzero_si512(); 16];
                    if nvk > 0 {
                        for (n, wn) in w.iter_mut().enumerate() {
                            let col = n0 + n;
                            if col >= b.cols {
                                break;
                            }
                            let base = kk * b.rs + col * b.cs;
                            // SAFETY: elements (kk + i, col), i < nvk, are in the
                            // matrix and (rs == 1 or nvk == 1) at offset base + i.
                            let (lo, hi) = unsafe { (load16(ptr, base, nvk.min(16)), load16(ptr, base + 16, nvk.saturating_sub(16))) };
                            *wn = cvt2(lo, hi);
                        }
                    }
                    transpose16_store(&w, &mut out[(nt * kcb + kt) * TILE_LINES..][..TILE_LINES]);
                }
            }
        } else {
            // Arbitrary strides: gather (bounds-checked) then convert + interleave.
            let il = interleave_idx();
            for nt in 0..nbt {
                let n0 = nt * 16;
                let nv = (b.cols - n0).min(16);
                for kt in 0..kcb {
                    for kp in 0..16 {
                        let k = (kt0 + kt) * 32 + 2 * kp;
                        let mut tmp = [0f32; 32];
                        for j in 0..2 {
                            if k + j < b.rows {
                                for i in 0..nv {
                                    tmp[16 * j + i] = b.data[(k + j) * b.rs + (n0 + i) * b.cs];
                                }
                            }
                        }
                        let c = cvt32(&tmp);
                        // SAFETY: `c` is 64 bytes of initialised u16.
                        let v = unsafe { _mm512_loadu_si512(c.as_ptr().cast()) };
                        store_line(&mut out[(nt * kcb + kt) * TILE_LINES + kp], _mm512_permutexvar_epi16(il, v));
                    }
                }
            }
        }
    }
}
