//! Correctness tests for the AMX bf16 matmul. Every test prints a message and
//! returns early (passes) when AMX is unavailable.

use cspr::nn::kernels::amx::*;

macro_rules! require_amx {
    () => {
        if !amx_available() {
            eprintln!("skipping {}: AMX-BF16 unavailable on this machine", module_path!());
            return;
        }
    };
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    /// uniform in [-1, 1)
    fn f(&mut self) -> f32 {
        ((self.next() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f()).collect()
    }
}

/// How a logical rows x cols operand is stored.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Layout {
    /// row-major with 3 floats of padding per row
    Row,
    /// column-major (a transposed view) with 5 floats of padding per column
    Col,
    /// neither stride is 1
    Gen,
}

/// Storage + strides for a rows x cols operand, filled with random values.
/// Returns (data, rs, cs); the last element of the view is the last of `data`.
fn make(rng: &mut Rng, rows: usize, cols: usize, lay: Layout) -> (Vec<f32>, usize, usize) {
    let (rs, cs) = match lay {
        Layout::Row => (cols + 3, 1),
        Layout::Col => (1, rows + 5),
        Layout::Gen => (2 * cols + 1, 2),
    };
    let len = if rows == 0 || cols == 0 { 0 } else { (rows - 1) * rs + (cols - 1) * cs + 1 };
    // fill everything (padding too) with random values: padding must never matter
    (rng.vec(len), rs, cs)
}

fn get(d: &[f32], rs: usize, cs: usize, i: usize, j: usize) -> f32 {
    d[i * rs + j * cs]
}

struct Case {
    m: usize,
    n: usize,
    k: usize,
    la: Layout,
    lb: Layout,
    c_pad: usize,
    accumulate: bool,
    prepacked: bool,
}

/// Runs one case, checks against both references and that C's padding is untouched.
fn check(case: &Case, rng: &mut Rng, scratch: &mut AmxScratch) {
    let Case { m, n, k, la, lb, c_pad, accumulate, prepacked } = *case;
    let (ad, ars, acs) = make(rng, m, k, la);
    let (bd, brs, bcs) = make(rng, k, n, lb);
    let c_rs = n + c_pad;
    let c0 = rng.vec(m * c_rs);
    let mut c = c0.clone();
    let a = MatRef::new(&ad, m, k, ars, acs).unwrap();
    let b = MatRef::new(&bd, k, n, brs, bcs).unwrap();
    {
        let mut cm = MatMut::new(&mut c, m, n, c_rs).unwrap();
        if prepacked {
            let mut pb = PackedB::new();
            pb.pack(b).unwrap();
            matmul_prepacked(&mut cm, a, &pb, accumulate, scratch).unwrap();
        } else {
            matmul(&mut cm, a, b, accumulate, scratch).unwrap();
        }
    }
    // references
    for i in 0..m {
        for j in 0..c_rs {
            let got = c[i * c_rs + j];
            if j >= n {
                assert_eq!(got.to_bits(), c0[i * c_rs + j].to_bits(), "padding of C touched at ({i},{j})");
                continue;
            }
            let (mut s16, mut s32, mut sa) = (0f64, 0f64, 0f64);
            for p in 0..k {
                let x = get(&ad, ars, acs, i, p);
                let y = get(&bd, brs, bcs, p, j);
                s16 += bf16_round(x) as f64 * bf16_round(y) as f64;
                s32 += x as f64 * y as f64;
                sa += (x as f64 * y as f64).abs();
            }
            let base = if accumulate { c0[i * c_rs + j] as f64 } else { 0.0 };
            let scale = sa + base.abs();
            let e16 = (got as f64 - (base + s16)).abs();
            let e32 = (got as f64 - (base + s32)).abs();
            assert!(
                e16 <= 1e-5 * scale + 1e-30,
                "{case:?}: ({i},{j}) got {got} want(bf16 inputs) {} err {e16:e} scale {scale:e}",
                base + s16
            );
            assert!(e32 <= 8e-3 * scale + 1e-30, "{case:?}: ({i},{j}) got {got} want(f32) {} err {e32:e}", base + s32);
        }
    }
}

impl std::fmt::Debug for Case {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "m={} n={} k={} A={:?} B={:?} c_pad={} acc={} prepacked={}",
            self.m, self.n, self.k, self.la, self.lb, self.c_pad, self.accumulate, self.prepacked
        )
    }
}

const DIMS: [usize; 15] = [1, 7, 8, 10, 15, 16, 17, 31, 32, 33, 100, 255, 256, 257, 300];

#[test]
fn odd_shapes_sweep_each_dim() {
    require_amx!();
    let mut rng = Rng(1);
    let mut s = AmxScratch::new();
    for &d in &DIMS {
        for (la, lb) in [(Layout::Row, Layout::Row), (Layout::Row, Layout::Col), (Layout::Col, Layout::Row)] {
            for (m, n, k) in [(d, 33, 47), (33, d, 47), (33, 47, d), (d, d, d)] {
                check(&Case { m, n, k, la, lb, c_pad: 0, accumulate: false, prepacked: false }, &mut rng, &mut s);
            }
        }
    }
}

#[test]
fn small_cube_all_layouts() {
    require_amx!();
    let mut rng = Rng(2);
    let mut s = AmxScratch::new();
    let dims = [1, 7, 16, 17, 33];
    let lays = [Layout::Row, Layout::Col, Layout::Gen];
    for &m in &dims {
        for &n in &dims {
            for &k in &dims {
                for la in lays {
                    for lb in lays {
                        check(&Case { m, n, k, la, lb, c_pad: 2, accumulate: (m + n + k) % 2 == 0, prepacked: false }, &mut rng, &mut s);
                    }
                }
            }
        }
    }
}

#[test]
fn accumulate_and_c_stride() {
    require_amx!();
    let mut rng = Rng(3);
    let mut s = AmxScratch::new();
    for (m, n, k) in [(64, 64, 64), (100, 70, 255), (32, 32, 32), (257, 31, 10), (48, 80, 600)] {
        for acc in [false, true] {
            for pad in [0, 5] {
                check(&Case { m, n, k, la: Layout::Row, lb: Layout::Row, c_pad: pad, accumulate: acc, prepacked: false }, &mut rng, &mut s);
            }
        }
    }
}

#[test]
fn prepacked_b_matches() {
    require_amx!();
    let mut rng = Rng(4);
    let mut s = AmxScratch::new();
    for (m, n, k) in [(256, 256, 256), (100, 10, 257), (33, 300, 31), (70, 64, 1100)] {
        for lb in [Layout::Row, Layout::Col] {
            check(&Case { m, n, k, la: Layout::Row, lb, c_pad: 1, accumulate: true, prepacked: true }, &mut rng, &mut s);
        }
    }
}

#[test]
fn large_k_multi_chunk() {
    require_amx!();
    let mut rng = Rng(5);
    let mut s = AmxScratch::new();
    // k > 512 uses several k-chunks (C is reloaded between chunks), incl. a partial one
    for (m, n, k) in [(64, 48, 512), (64, 48, 513), (40, 33, 1500), (17, 16, 2049)] {
        for (la, lb) in [(Layout::Row, Layout::Row), (Layout::Col, Layout::Row), (Layout::Row, Layout::Col)] {
            check(&Case { m, n, k, la, lb, c_pad: 0, accumulate: false, prepacked: false }, &mut rng, &mut s);
        }
    }
}

/// Dense f32 reference through the `gemm` crate (what the RL trainer uses today).
#[allow(clippy::too_many_arguments)]
fn gemm_f32(m: usize, n: usize, k: usize, a: &[f32], ars: usize, acs: usize, b: &[f32], brs: usize, bcs: usize) -> Vec<f32> {
    let mut c = vec![0f32; m * n];
    // SAFETY: all strides/extents describe in-bounds views of the given slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            acs as isize,
            ars as isize,
            b.as_ptr(),
            bcs as isize,
            brs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    c
}

#[test]
fn mlp_three_forms_vs_gemm_f32() {
    require_amx!();
    let mut rng = Rng(6);
    let mut s = AmxScratch::new();
    for (bt, inp, out) in
        [(256, 256, 256), (256, 10, 256), (256, 256, 1), (256, 256, 4), (1024, 256, 256), (4096, 128, 128), (128, 8, 64), (300, 64, 10)]
    {
        let x = rng.vec(bt * inp);
        let w = rng.vec(inp * out);
        let dy = rng.vec(bt * out);
        // forward
        let mut y = vec![0f32; bt * out];
        linear_forward(&x, &w, &mut y, bt, inp, out, false, &mut s).unwrap();
        let yr = gemm_f32(bt, out, inp, &x, inp, 1, &w, out, 1);
        compare(&y, &yr, inp, "forward", (bt, inp, out));
        // input gradient dX = dY Wᵀ
        let mut dx = vec![0f32; bt * inp];
        linear_input_grad(&dy, &w, &mut dx, bt, inp, out, false, &mut s).unwrap();
        let dxr = gemm_f32(bt, inp, out, &dy, out, 1, &w, 1, out);
        compare(&dx, &dxr, out, "input_grad", (bt, inp, out));
        // weight gradient dW = Xᵀ dY
        let mut dw = vec![0f32; inp * out];
        linear_weight_grad(&x, &dy, &mut dw, bt, inp, out, false, &mut s).unwrap();
        let dwr = gemm_f32(inp, out, bt, &x, 1, inp, &dy, out, 1);
        compare(&dw, &dwr, bt, "weight_grad", (bt, inp, out));
    }
}

/// Inputs are uniform in [-1,1): Σ|ab| over k terms is about k/4; bf16 rounding of
/// both inputs gives at most 2^-8 relative error per product.
fn compare(got: &[f32], want: &[f32], k: usize, what: &str, shape: (usize, usize, usize)) {
    let tol = 8e-3 * (k as f32 / 4.0).max(1.0);
    let mut max_err = 0f32;
    for (g, w) in got.iter().zip(want) {
        assert!(g.is_finite());
        max_err = max_err.max((g - w).abs());
    }
    assert!(max_err <= tol, "{what} {shape:?}: max |amx - gemm f32| = {max_err} > {tol}");
}

#[test]
fn nan_and_inf_propagate() {
    require_amx!();
    let mut s = AmxScratch::new();
    let (m, n, k) = (40, 40, 70);
    let mut a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    a[3 * k + 5] = f32::NAN; // row 3 -> all NaN
    a[20 * k + 69] = f32::INFINITY; // row 20 -> +inf (b > 0)
    a[33 * k + 1] = f32::NEG_INFINITY; // row 33 -> -inf
    a[35 * k + 2] = f32::INFINITY; // row 35: +inf + -inf -> NaN
    a[35 * k + 3] = f32::NEG_INFINITY;
    a[38 * k + 4] = 3.0e38; // still finite in bf16 (max ~3.39e38)
    let mut c = vec![0f32; m * n];
    linear_forward(&a, &b, &mut c, m, k, n, false, &mut s).unwrap();
    for i in 0..m {
        for j in 0..n {
            let v = c[i * n + j];
            match i {
                3 | 35 => assert!(v.is_nan(), "({i},{j}) = {v}"),
                20 => assert_eq!(v, f32::INFINITY),
                33 => assert_eq!(v, f32::NEG_INFINITY),
                38 => assert!(v.is_finite() && v > 1e37),
                _ => assert_eq!(v, 0.5 * 0.25 * k as f32, "({i},{j})"),
            }
        }
    }
    // inf * 0 = NaN
    let mut b0 = vec![0.0f32; k * n];
    b0[5 * n + 7] = f32::INFINITY;
    let a1 = vec![1.0f32; m * k];
    linear_forward(&a1, &b0, &mut c, m, k, n, false, &mut s).unwrap();
    for i in 0..m {
        for j in 0..n {
            let v = c[i * n + j];
            if j == 7 { assert_eq!(v, f32::INFINITY) } else { assert_eq!(v, 0.0) }
        }
    }
    let mut a2 = vec![0.0f32; m * k];
    a2[0] = f32::INFINITY;
    linear_forward(&a2, &b0, &mut c, m, k, n, false, &mut s).unwrap();
    assert!(c[0].is_nan(), "inf*0 must be NaN, got {}", c[0]); // k=0 term: inf * b0[0][0] = inf*0
}

/// An mmap'ed region with PROT_NONE guard pages on both sides: any read or write
/// outside [start, end) of the usable area faults (SIGSEGV fails the test).
struct Guarded {
    base: *mut libc::c_void,
    total: usize,
    page: usize,
    usable: usize,
}

impl Guarded {
    fn new(floats: usize) -> Self {
        // SAFETY: plain anonymous mmap/mprotect calls, results checked.
        unsafe {
            let page = libc::sysconf(libc::_SC_PAGESIZE) as usize;
            let usable = (floats * 4).div_ceil(page).max(1) * page;
            let total = usable + 2 * page;
            let base =
                libc::mmap(std::ptr::null_mut(), total, libc::PROT_READ | libc::PROT_WRITE, libc::MAP_PRIVATE | libc::MAP_ANONYMOUS, -1, 0);
            assert!(base != libc::MAP_FAILED);
            assert_eq!(libc::mprotect(base, page, libc::PROT_NONE), 0);
            assert_eq!(libc::mprotect(base.cast::<u8>().add(page + usable).cast(), page, libc::PROT_NONE), 0);
            Guarded { base, total, page, usable }
        }
    }
    /// `n` floats ending exactly at the trailing guard page (`at_end`) or starting
    /// exactly after the leading one.
    fn slice(&mut self, n: usize, at_end: bool) -> &mut [f32] {
        assert!(n * 4 <= self.usable);
        let off = if at_end { self.page + self.usable - n * 4 } else { self.page };
        // SAFETY: [off, off + 4n) lies within the read/write middle of the mapping,
        // which lives as long as `self` and is borrowed mutably.
        unsafe { std::slice::from_raw_parts_mut(self.base.cast::<u8>().add(off).cast::<f32>(), n) }
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        // SAFETY: unmapping exactly what new() mapped.
        unsafe { libc::munmap(self.base, self.total) };
    }
}

#[test]
fn never_touches_memory_outside_the_views() {
    require_amx!();
    let mut rng = Rng(7);
    let mut s = AmxScratch::new();
    for &(m, n, k) in &[(1, 1, 1), (7, 10, 10), (17, 33, 31), (100, 1, 257), (33, 17, 600), (256, 256, 256), (255, 10, 8)] {
        for at_end in [true, false] {
            for (la, lb) in [(Layout::Row, Layout::Row), (Layout::Row, Layout::Col), (Layout::Col, Layout::Row), (Layout::Gen, Layout::Gen)]
            {
                // exact-length storage for each view (no padding after the last element)
                let (asrc, ars, acs) = make(&mut rng, m, k, la);
                let (bsrc, brs, bcs) = make(&mut rng, k, n, lb);
                let (mut ga, mut gb, mut gc) = (Guarded::new(asrc.len()), Guarded::new(bsrc.len()), Guarded::new(m * n));
                let a = ga.slice(asrc.len(), at_end);
                a.copy_from_slice(&asrc);
                let b = gb.slice(bsrc.len(), at_end);
                b.copy_from_slice(&bsrc);
                let c = gc.slice(m * n, at_end);
                c.fill(1.0);
                let am = MatRef::new(a, m, k, ars, acs).unwrap();
                let bm = MatRef::new(b, k, n, brs, bcs).unwrap();
                let mut cm = MatMut::row_major(c, m, n).unwrap();
                matmul(&mut cm, am, bm, true, &mut s).unwrap();
                let mut pb = PackedB::new();
                pb.pack(bm).unwrap();
                matmul_prepacked(&mut cm, am, &pb, true, &mut s).unwrap();
                // spot-check a value: C = 1 + 2·A·B
                let (i, j) = (m - 1, n - 1);
                let mut want = 0f64;
                for p in 0..k {
                    want += bf16_round(get(&asrc, ars, acs, i, p)) as f64 * bf16_round(get(&bsrc, brs, bcs, p, j)) as f64;
                }
                let got = c[i * n + j] as f64;
                assert!((got - (1.0 + 2.0 * want)).abs() < 1e-4 * (k as f64), "{m}x{n}x{k}: {got} vs {}", 1.0 + 2.0 * want);
            }
        }
    }
}

#[test]
fn scratch_reuse_across_shapes_is_clean() {
    require_amx!();
    let mut rng = Rng(8);
    let mut s = AmxScratch::new();
    // big shape fills the scratch with data, then smaller / odd shapes must not see it
    for (m, n, k) in [(300, 300, 700), (5, 3, 9), (64, 64, 600), (17, 100, 33), (1, 1, 1), (300, 300, 700)] {
        check(&Case { m, n, k, la: Layout::Row, lb: Layout::Row, c_pad: 0, accumulate: false, prepacked: false }, &mut rng, &mut s);
    }
    let cap = s.capacity_bytes();
    check(
        &Case { m: 200, n: 200, k: 200, la: Layout::Row, lb: Layout::Row, c_pad: 0, accumulate: false, prepacked: false },
        &mut rng,
        &mut s,
    );
    assert_eq!(cap, s.capacity_bytes(), "scratch grew for a smaller problem");
}

#[test]
fn errors_and_empty_shapes() {
    require_amx!();
    let mut s = AmxScratch::new();
    let a = vec![1.0f32; 6];
    let b = vec![1.0f32; 6];
    let mut c = vec![7.0f32; 9];
    // view does not fit
    assert_eq!(MatRef::new(&a, 3, 3, 3, 1).unwrap_err(), AmxError::OutOfBounds);
    assert_eq!(MatRef::new(&a, 2, 3, usize::MAX, 1).unwrap_err(), AmxError::OutOfBounds);
    assert_eq!(MatMut::new(&mut c, 3, 3, 2).unwrap_err(), AmxError::OutOfBounds);
    // dimension mismatch leaves C untouched
    let am = MatRef::row_major(&a, 2, 3).unwrap();
    let bm = MatRef::row_major(&b, 2, 3).unwrap();
    let mut cm = MatMut::row_major(&mut c, 2, 3).unwrap();
    assert_eq!(matmul(&mut cm, am, bm, false, &mut s).unwrap_err(), AmxError::DimensionMismatch);
    assert!(c.iter().all(|&v| v == 7.0));
    // k = 0: C = 0 (or unchanged with accumulate); m = 0 / n = 0: nothing
    let e: [f32; 0] = [];
    let mut cm = MatMut::row_major(&mut c, 3, 3).unwrap();
    matmul(&mut cm, MatRef::row_major(&e, 3, 0).unwrap(), MatRef::row_major(&e, 0, 3).unwrap(), true, &mut s).unwrap();
    assert!(c.iter().all(|&v| v == 7.0));
    let mut cm = MatMut::row_major(&mut c, 3, 3).unwrap();
    matmul(&mut cm, MatRef::row_major(&e, 3, 0).unwrap(), MatRef::row_major(&e, 0, 3).unwrap(), false, &mut s).unwrap();
    assert!(c.iter().all(|&v| v == 0.0));
    let mut ce: [f32; 0] = [];
    let mut cm = MatMut::row_major(&mut ce, 0, 3).unwrap();
    matmul(&mut cm, MatRef::row_major(&e, 0, 2).unwrap(), MatRef::row_major(&b, 2, 3).unwrap(), false, &mut s).unwrap();
    // flat API
    let mut c2 = vec![0f32; 4];
    matmul_strided(2, 2, 3, &a, 3, 1, &b, 1, 3, &mut c2, 2, false, &mut s).unwrap();
    assert_eq!(c2, vec![3.0; 4]);
}

#[test]
fn recommendation_heuristic() {
    require_amx!();
    // (m, n, k) as in the benchmark table
    assert!(amx_recommended(256, 256, 256));
    assert!(amx_recommended(4096, 256, 256));
    assert!(amx_recommended(256, 10, 256)); // dX with in = 10: N = 10 is fine
    assert!(amx_recommended(256, 4, 256)); // forward with out = 4
    assert!(!amx_recommended(256, 256, 10)); // forward with in = 10: K padded 10 -> 32
    assert!(!amx_recommended(10, 256, 256)); // dW with in = 10: M = 10
    assert!(!amx_recommended(256, 1, 256)); // out = 1
    assert!(!amx_recommended(256, 256, 4)); // dX with out = 4: K = 4
}
