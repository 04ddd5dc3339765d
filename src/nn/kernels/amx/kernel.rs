//! AMX tile kernel (inline asm) and the blocked driver (x86-64 only).
//!
//! Tile registers (palette 1, every tile 16 rows x 64 bytes):
//!
//! | tmm0 | tmm1 | C(0,0) C(0,1) |  f32 accumulators, a 32x32 block of C
//! | tmm2 | tmm3 | C(1,0) C(1,1) |
//! | tmm4, tmm5 | A tiles for row halves 0/1 (16 x 32 bf16)
//! | tmm6, tmm7 | B tiles for column halves 0/1 (VNNI 16 k-pairs x 16 x 2)
//!
//! Driver loop (GotoBLAS style): k-chunks of `KCB` k-tiles outermost; per chunk
//! B is packed once (or taken pre-packed); per 32-row stripe of A the A panel
//! (<= 32 KiB, stays in L1) is converted+packed, then every 32-column block of C is
//! computed with `KCB` `tdpbf16ps` steps per accumulator tile. C tiles go straight
//! to/from C when the block is full, else through a 32x32 temporary.

use super::pack::{self, Line, TILE_LINES};
use super::{AmxScratch, MatMut, MatRef};

/// k-tiles (of 32) per k-chunk: KC = 512.
pub(crate) const KCB: usize = 16;

/// Where B comes from.
pub(crate) enum BOperand<'a, 'b> {
    /// Convert and pack on the fly.
    Raw(&'a MatRef<'b>),
    /// Already packed (all k-tiles, layout `[nt][kt]`).
    Packed { lines: &'a [Line], kbt: usize },
}

mod tiles {
    use super::Line;
    use std::arch::asm;

    #[repr(C, align(64))]
    pub(crate) struct TileCfg([u8; 64]);

    impl TileCfg {
        /// Palette 1, tiles 0..8 = 16 rows x 64 bytes.
        pub(crate) fn all_16x64() -> Self {
            let mut c = [0u8; 64];
            c[0] = 1; // palette_id
            for t in 0..8 {
                c[16 + 2 * t] = 64; // colsb (u16 LE)
                c[48 + t] = 16; // rows
            }
            TileCfg(c)
        }
    }

    /// Holds the tile configuration; releases the tile state on drop (also on panic).
    pub(crate) struct TileGuard(());

    impl TileGuard {
        /// # Safety
        /// AMX-TILE must be usable by this thread (see `amx_available`).
        pub(crate) unsafe fn load(cfg: &TileCfg) -> Self {
            // SAFETY: cfg is a valid 64-byte, 64-aligned palette-1 configuration
            // (reserved bytes zero); AMX permission granted by the caller's contract.
            unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
            TileGuard(())
        }
    }

    impl Drop for TileGuard {
        fn drop(&mut self) {
            // SAFETY: a TileGuard only exists after a successful ldtilecfg, so AMX is
            // usable; tilerelease just resets the tile state to INIT.
            unsafe { asm!("tilerelease", options(nostack, nomem)) };
        }
    }

    /// Zero the accumulators used by an MH x NH block.
    ///
    /// # Safety: tiles configured (TileGuard alive).
    #[inline(always)]
    pub(crate) unsafe fn zero<const MH: usize, const NH: usize>() {
        // SAFETY: tiles configured by the caller; only tile registers are touched.
        unsafe {
            asm!("tilezero tmm0", options(nostack, nomem));
            if NH == 2 {
                asm!("tilezero tmm1", options(nostack, nomem));
            }
            if MH == 2 {
                asm!("tilezero tmm2", options(nostack, nomem));
            }
            if MH == 2 && NH == 2 {
                asm!("tilezero tmm3", options(nostack, nomem));
            }
        }
    }

    /// Load accumulators from a row-major f32 block at `c` (row stride `stride` bytes).
    ///
    /// # Safety
    /// Tiles configured; rows `0..16*MH`, bytes `0..64*NH` of each row at `c` readable.
    #[inline(always)]
    pub(crate) unsafe fn load_c<const MH: usize, const NH: usize>(c: *const f32, stride: usize) {
        // SAFETY: caller guarantees the 16*MH x 16*NH f32 block is readable; the
        // pointers below are formed only for tiles that exist in this block.
        unsafe {
            asm!("tileloadd tmm0, [{c} + {s}*1]", c = in(reg) c, s = in(reg) stride, options(nostack, readonly));
            if NH == 2 {
                asm!("tileloadd tmm1, [{c} + {s}*1]", c = in(reg) c.add(16), s = in(reg) stride, options(nostack, readonly));
            }
            if MH == 2 {
                let c2 = c.byte_add(16 * stride);
                asm!("tileloadd tmm2, [{c} + {s}*1]", c = in(reg) c2, s = in(reg) stride, options(nostack, readonly));
                if NH == 2 {
                    asm!("tileloadd tmm3, [{c} + {s}*1]", c = in(reg) c2.add(16), s = in(reg) stride, options(nostack, readonly));
                }
            }
        }
    }

    /// Store accumulators to a row-major f32 block at `c` (row stride `stride` bytes).
    ///
    /// # Safety
    /// Tiles configured; rows `0..16*MH`, bytes `0..64*NH` of each row at `c` writable
    /// and not aliased by any live reference.
    #[inline(always)]
    pub(crate) unsafe fn store_c<const MH: usize, const NH: usize>(c: *mut f32, stride: usize) {
        // SAFETY: see function contract.
        unsafe {
            asm!("tilestored [{c} + {s}*1], tmm0", c = in(reg) c, s = in(reg) stride, options(nostack));
            if NH == 2 {
                asm!("tilestored [{c} + {s}*1], tmm1", c = in(reg) c.add(16), s = in(reg) stride, options(nostack));
            }
            if MH == 2 {
                let c2 = c.byte_add(16 * stride);
                asm!("tilestored [{c} + {s}*1], tmm2", c = in(reg) c2, s = in(reg) stride, options(nostack));
                if NH == 2 {
                    asm!("tilestored [{c} + {s}*1], tmm3", c = in(reg) c2.add(16), s = in(reg) stride, options(nostack));
                }
            }
        }
    }

    /// `nk` (>= 1) steps of C(i,j) += A_i · B_j over consecutive 1 KiB tiles.
    ///
    /// # Safety
    /// Tiles configured; `nk >= 1`; for each used operand, `nk` consecutive tiles
    /// (nk * 16 Lines) readable from the pointer. Unused operands are not accessed.
    #[inline(always)]
    pub(crate) unsafe fn kloop<const MH: usize, const NH: usize>(
        a0: *const Line,
        a1: *const Line,
        b0: *const Line,
        b1: *const Line,
        nk: usize,
    ) {
        debug_assert!(nk >= 1);
        // SAFETY: see function contract; each iteration reads one tile per used
        // operand and advances by 1024 bytes, nk iterations in total.
        unsafe {
            match (MH, NH) {
                (2, 2) => asm!(
                    "2:",
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{a1} + {s}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tileloadd tmm7, [{b1} + {s}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    "add {a0}, 1024",
                    "add {a1}, 1024",
                    "add {b0}, 1024",
                    "add {b1}, 1024",
                    "dec {n}",
                    "jnz 2b",
                    a0 = inout(reg) a0 => _, a1 = inout(reg) a1 => _,
                    b0 = inout(reg) b0 => _, b1 = inout(reg) b1 => _,
                    n = inout(reg) nk => _, s = in(reg) 64usize,
                    options(nostack, readonly)
                ),
                (2, 1) => asm!(
                    "2:",
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{a1} + {s}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "add {a0}, 1024",
                    "add {a1}, 1024",
                    "add {b0}, 1024",
                    "dec {n}",
                    "jnz 2b",
                    a0 = inout(reg) a0 => _, a1 = inout(reg) a1 => _,
                    b0 = inout(reg) b0 => _,
                    n = inout(reg) nk => _, s = in(reg) 64usize,
                    options(nostack, readonly)
                ),
                (1, 2) => asm!(
                    "2:",
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm7, [{b1} + {s}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "add {a0}, 1024",
                    "add {b0}, 1024",
                    "add {b1}, 1024",
                    "dec {n}",
                    "jnz 2b",
                    a0 = inout(reg) a0 => _,
                    b0 = inout(reg) b0 => _, b1 = inout(reg) b1 => _,
                    n = inout(reg) nk => _, s = in(reg) 64usize,
                    options(nostack, readonly)
                ),
                _ => asm!(
                    "2:",
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "add {a0}, 1024",
                    "add {b0}, 1024",
                    "dec {n}",
                    "jnz 2b",
                    a0 = inout(reg) a0 => _,
                    b0 = inout(reg) b0 => _,
                    n = inout(reg) nk => _, s = in(reg) 64usize,
                    options(nostack, readonly)
                ),
            }
        }
        let _ = (a1, b1);
    }
}

/// 64-byte aligned 32x32 f32 temporary for edge blocks.
#[repr(C, align(64))]
pub(crate) struct EdgeBlock(pub [f32; 32 * 32]);

/// Everything one C block needs.
struct Block<'p> {
    a0: &'p [Line],
    a1: &'p [Line],
    b0: &'p [Line],
    b1: &'p [Line],
    nk: usize,
    m0: usize,
    n0: usize,
    mrows: usize,
    ncols: usize,
    load_c: bool,
}

/// One MH x NH tile block of C.
///
/// # Safety
/// Tiles configured (TileGuard alive).
#[inline(always)]
unsafe fn block<const MH: usize, const NH: usize>(c: &mut MatMut<'_>, blk: &Block<'_>, tmp: &mut EdgeBlock) {
    let nk = blk.nk;
    // Operand extents: every used operand must hold nk tiles (checked, not assumed).
    assert!(nk >= 1 && blk.a0.len() >= nk * TILE_LINES && blk.b0.len() >= nk * TILE_LINES);
    if MH == 2 {
        assert!(blk.a1.len() >= nk * TILE_LINES);
    }
    if NH == 2 {
        assert!(blk.b1.len() >= nk * TILE_LINES);
    }
    let (a0, a1, b0, b1) = (blk.a0.as_ptr(), blk.a1.as_ptr(), blk.b0.as_ptr(), blk.b1.as_ptr());
    let full = blk.mrows == 16 * MH && blk.ncols == 16 * NH;
    if full {
        // Rows m0..m0+16*MH and columns n0..n0+16*NH are inside C (full block), so
        // by the MatMut invariant every accessed f32 is inside c.data.
        assert!(blk.m0 + 16 * MH <= c.rows && blk.n0 + 16 * NH <= c.cols);
        let stride = c.rs * 4;
        // SAFETY: in-bounds per the assertion above and the MatMut invariant.
        let cp = unsafe { c.data.as_mut_ptr().add(blk.m0 * c.rs + blk.n0) };
        // SAFETY: tiles configured (caller); block memory valid (see above); the
        // exclusive borrow of `c` guarantees no other live reference to it.
        unsafe {
            if blk.load_c {
                tiles::load_c::<MH, NH>(cp, stride);
            } else {
                tiles::zero::<MH, NH>();
            }
            tiles::kloop::<MH, NH>(a0, a1, b0, b1, nk);
            tiles::store_c::<MH, NH>(cp, stride);
        }
    } else {
        let t = &mut tmp.0;
        if blk.load_c {
            for r in 0..blk.mrows {
                let src = &c.data[(blk.m0 + r) * c.rs + blk.n0..][..blk.ncols];
                t[r * 32..r * 32 + blk.ncols].copy_from_slice(src);
            }
        }
        // SAFETY: `t` is 32 x 32 f32 with a 128-byte row stride, covering any
        // MH, NH <= 2 block; tiles configured by the caller.
        unsafe {
            if blk.load_c {
                tiles::load_c::<MH, NH>(t.as_ptr(), 128);
            } else {
                tiles::zero::<MH, NH>();
            }
            tiles::kloop::<MH, NH>(a0, a1, b0, b1, nk);
            tiles::store_c::<MH, NH>(t.as_mut_ptr(), 128);
        }
        for r in 0..blk.mrows {
            let dst = &mut c.data[(blk.m0 + r) * c.rs + blk.n0..][..blk.ncols];
            dst.copy_from_slice(&t[r * 32..r * 32 + blk.ncols]);
        }
    }
}

/// C (+)= A · B for validated, consistent, non-empty shapes (k >= 1).
///
/// # Safety
/// `super::amx_available()` returned true (AMX-BF16 + AVX512-BF16 usable).
pub(crate) unsafe fn run(c: &mut MatMut<'_>, a: &MatRef<'_>, b: BOperand<'_, '_>, accumulate: bool, s: &mut AmxScratch) {
    let (m, n, k) = (a.rows, c.cols, a.cols);
    debug_assert!(m >= 1 && n >= 1 && k >= 1 && c.rows == m);
    let kbt = k.div_ceil(32);
    let nbt = n.div_ceil(16);

    // A panel: 2 halves x KCB tiles.
    let a_lines = 2 * KCB.min(kbt) * TILE_LINES;
    if s.a.len() < a_lines {
        s.a.resize(a_lines, pack::ZERO_LINE);
    }
    // B: either the caller's packed buffer, or packed here (whole if it fits one
    // k-chunk, else one chunk at a time into the scratch).
    let whole_b = kbt <= KCB;
    if let BOperand::Raw(bm) = &b {
        let need = pack::b_lines(n, kbt.min(KCB));
        if s.b.len() < need {
            s.b.resize(need, pack::ZERO_LINE);
        }
        if whole_b {
            // SAFETY: features guaranteed by the caller's contract.
            unsafe { pack::pack_b_range(bm, 0, kbt, &mut s.b) };
        }
    }
    if let BOperand::Packed { lines, kbt: pk } = &b {
        assert!(*pk == kbt && lines.len() >= nbt * kbt * TILE_LINES);
    }

    let cfg = tiles::TileCfg::all_16x64();
    // SAFETY: AMX usable (caller contract). Released when `_guard` drops.
    let _guard = unsafe { tiles::TileGuard::load(&cfg) };
    let mut tmp = EdgeBlock([0.0; 1024]);

    let mut kt0 = 0;
    while kt0 < kbt {
        let kcb = KCB.min(kbt - kt0);
        // B tile (nt, kt0 + j) lives at lines ((nt*nt_stride) + off + j)*16 of bbuf.
        let (bbuf, nt_stride, off): (&[Line], usize, usize) = match &b {
            BOperand::Packed { lines, .. } => (lines, kbt, kt0),
            BOperand::Raw(_) if whole_b => (&s.b[..], kbt, kt0),
            BOperand::Raw(bm) => {
                // SAFETY: features guaranteed by the caller's contract.
                unsafe { pack::pack_b_range(bm, kt0, kcb, &mut s.b) };
                (&s.b[..], kcb, 0)
            }
        };
        let load_c = accumulate || kt0 > 0;
        let mut m0 = 0;
        while m0 < m {
            let mrows = 32.min(m - m0);
            let mh = mrows.div_ceil(16);
            // SAFETY: features guaranteed by the caller's contract.
            unsafe { pack::pack_a_panel(a, m0, mh, kt0, kcb, &mut s.a) };
            let apan = &s.a[..mh * kcb * TILE_LINES];
            let a0 = &apan[..kcb * TILE_LINES];
            let a1 = if mh == 2 { &apan[kcb * TILE_LINES..] } else { a0 };
            let mut n0 = 0;
            while n0 < n {
                let ncols = 32.min(n - n0);
                let nh = ncols.div_ceil(16);
                let nt = n0 / 16;
                let b0 = &bbuf[(nt * nt_stride + off) * TILE_LINES..][..kcb * TILE_LINES];
                let b1 = if nh == 2 { &bbuf[((nt + 1) * nt_stride + off) * TILE_LINES..][..kcb * TILE_LINES] } else { b0 };
                let blk = Block { a0, a1, b0, b1, nk: kcb, m0, n0, mrows, ncols, load_c };
                // SAFETY: tiles configured (`_guard` alive).
                unsafe {
                    match (mh, nh) {
                        (2, 2) => block::<2, 2>(c, &blk, &mut tmp),
                        (2, 1) => block::<2, 1>(c, &blk, &mut tmp),
                        (1, 2) => block::<1, 2>(c, &blk, &mut tmp),
                        _ => block::<1, 1>(c, &blk, &mut tmp),
                    }
                }
                n0 += 32;
            }
            m0 += 32;
        }
        kt0 += kcb;
    }
}
