//! Tension distribution: the cable tensions that produce a commanded force or wrench.
//!
//! For a structure matrix `A` (n rows: force or wrench components, n <= 6; m columns: cables,
//! n <= m <= 8) with tension limits `t_min <= t <= t_max` per cable and a wrench `f`, [`allocate`]
//! returns the exact solution of
//!
//! ```text
//!   feasible:    min |t - t_mid|^2  s.t.  A t = f,  t_min <= t <= t_max     (t_mid = (t_min + t_max) / 2)
//!   infeasible:  min |A t - f|^2    s.t.  t_min <= t <= t_max               (the nearest force in the box)
//! ```
//!
//! flagged by `feasible` with the residual `|A t - f|`, so callers can count infeasible steps.
//! This is the QP (minimum distance to the middle of the range) that CASPR offers among its
//! tension solvers; the closed-form method (Pott, Bruckmann, Mikelsons, "Closed-form force
//! distribution for parallel wire robots", Computational Kinematics 2009) solves the same problem
//! without the box and fails when a limit is crossed, and its improved variant (Pott,
//! Computational Kinematics 2014) then fixes the worst cable on its limit and repeats
//! ([`improved_closed_form`], here to compare against); neither is the QP optimum once a limit
//! is active, which is why the exact method is the one to use. Where the bounded least-squares
//! minimiser is not unique (only where the free columns at the nearest force are dependent) the
//! infeasible answer is phase 1's, not the one of them nearest t_mid.
//!
//! Method, in two phases, both active-set methods on fixed-size arrays (no allocation, a stated
//! bound on the iterations, so the WGSL twin `shaders/allocation.wgsl` follows it line for line):
//! 1. [`bounded_least_squares`]: bounded-variable least squares (Stark and Parker, "Bounded-variable
//!    least-squares: an algorithm and applications", Computational Statistics 10, 1995; the
//!    Lawson-Hanson NNLS active set with two bounds). It starts with every cable at `t_min`, frees
//!    the cable whose gradient violates its bound most, solves the free cables' least squares and
//!    steps back to the first bound crossed. Each iteration is one small least-squares solve; a
//!    column enters only with a gradient the last solve left nonzero, so the free columns stay
//!    independent (at most n free). If the residual it ends with is zero (within [`FEAS_TOL`]) the
//!    wrench is feasible, and its tensions are a feasible start for phase 2; else they are the answer.
//! 2. [`min_norm_tensions`]: the primal active-set method for a strictly convex QP (Nocedal and
//!    Wright, Numerical Optimization, 2nd ed., algorithm 16.3) with Hessian I, from that start.
//!    Each iteration either steps the free cables to the nearest point to `t_mid` that keeps
//!    `A t = f` (the projection of `t_mid - t` on the null space of the free columns), stopping at
//!    the first limit crossed, which becomes active; or, when that step is zero, frees the active
//!    cable whose multiplier has the wrong sign. At the optimum, t = clamp(t_mid - A^T y) for the
//!    multiplier y: the free cables sit between their limits, the others on the limit they push.
//!
//! Every least-squares solve is modified Gram-Schmidt with reorthogonalisation ([`lstsq`]), with
//! columns that are dependent within [`RANK_TOL`] dropped, so rank-deficient `A` (parallel
//! cables, a cable of zero length) gives finite tensions. Cables with `t_min = t_max` are never
//! freed. Iterations per phase are capped at [`iteration_bound`]`(n, m)` (8 m + 8); a run that hits
//! the cap still returns tensions inside the box, with `converged = false` (never seen on the
//! tests' random cases, whose maxima `tests/allocation.rs` prints).
// Index loops over 0..n and 0..m on purpose: they mirror the WGSL twin line for line.
#![allow(clippy::needless_range_loop)]
use thiserror::Error;

mod closed_form;
mod dual;
mod real;
pub use closed_form::improved_closed_form;
pub use dual::Dual;
pub use real::{fixed_set_tensions, norm, Real};

/// The WGSL twin of this module (f32, sizes from the pipeline constants `ALLOC_N`, `ALLOC_M`).
pub const ALLOCATION_WGSL: &str = include_str!("../../../shaders/allocation.wgsl");

/// Most rows of a structure matrix (a rigid body's wrench).
pub const MAX_N: usize = 6;
/// Most cables.
pub const MAX_M: usize = 8;

/// A column is dropped from a least-squares solve when what is left of it after removing its
/// projection on the earlier columns is below this fraction of its norm (a condition number
/// above ~1e10: f64 gives no digits there).
pub const RANK_TOL: f64 = 1e-10;
/// Relative tolerance of the optimality tests (gradients, multipliers, zero steps): a few hundred
/// f64 roundoffs of the scale of the problem.
pub const KKT_TOL: f64 = 1e-12;
/// A wrench is feasible when the phase-1 residual is at most `FEAS_TOL` times the force scale
/// (1 + |f| + sum_j |a_j| max(|t_min_j|, |t_max_j|)).
pub const FEAS_TOL: f64 = 1e-11;

/// The cap on each phase's iterations: 8 m + 8 (at most 72 for 8 cables). One iteration is one
/// least-squares solve of at most n x (n + 1) (phase 1) or m x n (phase 2).
pub fn iteration_bound(_n: usize, m: usize) -> usize {
    8 * m + 8
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum AllocationError {
    #[error("a structure matrix needs 1 to {MAX_N} rows, got {0}")]
    Rows(usize),
    #[error("a structure matrix needs 1 to {MAX_M} cables, got {0}")]
    Cables(usize),
    #[error("row (or column) {row} of the structure matrix has {got} entries, the first has {want}")]
    Ragged { row: usize, got: usize, want: usize },
    #[error("{what}: {got} limits given for {want} cables")]
    LimitCount { what: &'static str, got: usize, want: usize },
    #[error("cable {cable}: t_min {t_min} must be finite and at most t_max {t_max}")]
    Limit { cable: usize, t_min: f64, t_max: f64 },
}

/// The structure matrix A: column j is what unit tension in cable j contributes to the wrench
/// (for a point mass, the unit vector from the mass to the anchor). Entries past (n, m) are 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Structure {
    n: usize,
    m: usize,
    /// Row-major: `a[k][j]`, row k, cable j.
    a: [[f64; MAX_M]; MAX_N],
}

impl Structure {
    /// From its rows (n rows of m entries).
    pub fn from_rows(rows: &[&[f64]]) -> Result<Self, AllocationError> {
        let n = rows.len();
        if n == 0 || n > MAX_N {
            return Err(AllocationError::Rows(n));
        }
        let m = rows[0].len();
        if m == 0 || m > MAX_M {
            return Err(AllocationError::Cables(m));
        }
        let mut a = [[0.0; MAX_M]; MAX_N];
        for (k, row) in rows.iter().enumerate() {
            if row.len() != m {
                return Err(AllocationError::Ragged { row: k, got: row.len(), want: m });
            }
            a[k][..m].copy_from_slice(row);
        }
        Ok(Self { n, m, a })
    }

    /// From its columns (m cables, each n entries).
    pub fn from_columns(cols: &[&[f64]]) -> Result<Self, AllocationError> {
        let m = cols.len();
        if m == 0 || m > MAX_M {
            return Err(AllocationError::Cables(m));
        }
        let n = cols[0].len();
        if let Some((j, c)) = cols.iter().enumerate().find(|(_, c)| c.len() != n) {
            return Err(AllocationError::Ragged { row: j, got: c.len(), want: n });
        }
        if n == 0 || n > MAX_N {
            return Err(AllocationError::Rows(n));
        }
        // Straight into the fixed array (every allocation of a platform builds one).
        let mut a = [[0.0; MAX_M]; MAX_N];
        for (j, c) in cols.iter().enumerate() {
            for k in 0..n {
                a[k][j] = c[k];
            }
        }
        Ok(Self { n, m, a })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn m(&self) -> usize {
        self.m
    }

    /// Entry (row k, cable j).
    pub fn get(&self, k: usize, j: usize) -> f64 {
        self.a[k][j]
    }

    /// A t (entries past n are 0).
    pub fn apply(&self, t: &[f64; MAX_M]) -> [f64; MAX_N] {
        let mut out = [0.0; MAX_N];
        for (k, o) in out.iter_mut().enumerate().take(self.n) {
            *o = (0..self.m).map(|j| self.a[k][j] * t[j]).sum();
        }
        out
    }

    /// |A t - f| over the n rows.
    pub fn residual(&self, t: &[f64; MAX_M], f: &[f64; MAX_N]) -> f64 {
        let at = self.apply(t);
        (0..self.n).map(|k| (at[k] - f[k]).powi(2)).sum::<f64>().sqrt()
    }

    fn column_norm(&self, j: usize) -> f64 {
        (0..self.n).map(|k| self.a[k][j].powi(2)).sum::<f64>().sqrt()
    }

    fn finite(&self) -> bool {
        self.a.iter().all(|r| r.iter().all(|x| x.is_finite()))
    }
}

/// Tension limits per cable, `t_min <= t_max`, both finite (checked at construction).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    t_min: [f64; MAX_M],
    t_max: [f64; MAX_M],
}

impl Limits {
    /// Per-cable limits (equal lengths, at most [`MAX_M`]).
    pub fn new(t_min: &[f64], t_max: &[f64]) -> Result<Self, AllocationError> {
        if t_min.len() > MAX_M {
            return Err(AllocationError::Cables(t_min.len()));
        }
        if t_max.len() != t_min.len() {
            return Err(AllocationError::LimitCount { what: "t_max", got: t_max.len(), want: t_min.len() });
        }
        let mut lim = Self { t_min: [0.0; MAX_M], t_max: [0.0; MAX_M] };
        for (j, (&lo, &hi)) in t_min.iter().zip(t_max).enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(AllocationError::Limit { cable: j, t_min: lo, t_max: hi });
            }
            lim.t_min[j] = lo;
            lim.t_max[j] = hi;
        }
        Ok(lim)
    }

    /// The same limits for `m` cables.
    pub fn uniform(m: usize, t_min: f64, t_max: f64) -> Result<Self, AllocationError> {
        Self::new(&vec![t_min; m], &vec![t_max; m])
    }

    pub fn t_min(&self) -> &[f64; MAX_M] {
        &self.t_min
    }

    pub fn t_max(&self) -> &[f64; MAX_M] {
        &self.t_max
    }

    /// (t_min + t_max) / 2 per cable.
    pub fn mid(&self) -> [f64; MAX_M] {
        std::array::from_fn(|j| 0.5 * (self.t_min[j] + self.t_max[j]))
    }

    /// The upper limits lowered by `margin` of each range: [t_min, t_max - margin (t_max - t_min)]
    /// (for t_min = 0 the `[0, (1 - margin) t_hi]` of `dynamics::holdable`).
    pub fn with_margin(&self, margin: f64) -> Self {
        let mut out = *self;
        for j in 0..MAX_M {
            out.t_max[j] = self.t_max[j] - margin * (self.t_max[j] - self.t_min[j]);
        }
        out
    }
}

/// What [`allocate`] returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Tensions (N), the first m entries; always within the limits.
    pub t: [f64; MAX_M],
    /// A tension set in the limits produces f (`residual` within [`FEAS_TOL`] of the scale).
    pub feasible: bool,
    /// |A t - f| (N): the force the cables cannot supply; infinite for non-finite inputs.
    pub residual: f64,
    /// Iterations of phase 1 and phase 2.
    pub iterations: [u32; 2],
    /// Both phases met their optimality test before [`iteration_bound`].
    pub converged: bool,
}

/// The result of a least-squares solve: solution and residual vector `b - M x`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lstsq {
    pub x: [f64; MAX_M],
    pub r: [f64; MAX_M],
}

/// min |M x - b| for the matrix whose columns are `cols[j]` (entries 0..rows) for the j < ncols
/// with bit j of `mask` set; other x are 0. Modified Gram-Schmidt, each column orthogonalised
/// twice ("twice is enough": Giraud, Langou, Rozloznik 2005), columns whose remainder is below
/// [`RANK_TOL`] of their norm dropped (their x is 0: a least-squares solution still, since they
/// lie in the span of the kept ones). The residual `r` is exact to roundoff in every case.
pub fn lstsq(cols: &[[f64; MAX_M]; MAX_M], ncols: usize, mask: u32, rows: usize, b: &[f64; MAX_M]) -> Lstsq {
    let mut q = [[0.0; MAX_M]; MAX_M];
    let mut rr = [[0.0; MAX_M]; MAX_M];
    let mut kept = 0u32;
    for j in 0..ncols {
        if (mask >> j) & 1 == 0 {
            continue;
        }
        let mut v = cols[j];
        let norm0 = dot(&v, &v, rows).sqrt();
        for _sweep in 0..2 {
            for i in 0..j {
                if (kept >> i) & 1 == 1 {
                    let r = dot(&q[i], &v, rows);
                    rr[i][j] += r;
                    for k in 0..rows {
                        v[k] -= r * q[i][k];
                    }
                }
            }
        }
        let nrm = dot(&v, &v, rows).sqrt();
        if nrm > RANK_TOL * norm0 {
            kept |= 1 << j;
            rr[j][j] = nrm;
            for k in 0..rows {
                q[j][k] = v[k] / nrm;
            }
        }
    }
    let mut res = *b;
    let mut z = [0.0; MAX_M];
    for j in 0..ncols {
        if (kept >> j) & 1 == 1 {
            z[j] = dot(&q[j], &res, rows);
            for k in 0..rows {
                res[k] -= z[j] * q[j][k];
            }
        }
    }
    let mut x = [0.0; MAX_M];
    for j in (0..ncols).rev() {
        if (kept >> j) & 1 == 1 {
            let mut s = z[j];
            for i in j + 1..ncols {
                if (kept >> i) & 1 == 1 {
                    s -= rr[j][i] * x[i];
                }
            }
            x[j] = s / rr[j][j];
        }
    }
    Lstsq { x, r: res }
}

fn dot(a: &[f64; MAX_M], b: &[f64; MAX_M], len: usize) -> f64 {
    (0..len).map(|k| a[k] * b[k]).sum()
}

/// Which cables are free (between their limits) and, of the others, which sit on t_max.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActiveSet {
    pub free: u32,
    pub upper: u32,
}

/// The force scale the feasibility and optimality tests are relative to:
/// 1 + |f| + sum_j |a_j| max(|t_min_j|, |t_max_j|).
pub fn force_scale(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> f64 {
    force_scale_of(a, f, lim, &column_norms(a))
}

/// Each column's norm (entries past m are 0).
fn column_norms(a: &Structure) -> [f64; MAX_M] {
    let mut out = [0.0; MAX_M];
    for (j, o) in out.iter_mut().enumerate().take(a.m) {
        *o = a.column_norm(j);
    }
    out
}

/// [`force_scale`] from the column norms at hand.
fn force_scale_of(a: &Structure, f: &[f64; MAX_N], lim: &Limits, norms: &[f64; MAX_M]) -> f64 {
    let fnorm = (0..a.n).map(|k| f[k] * f[k]).sum::<f64>().sqrt();
    1.0 + fnorm + (0..a.m).map(|j| norms[j] * lim.t_min[j].abs().max(lim.t_max[j].abs())).sum::<f64>()
}

/// One allocation's column norms and force scale, each computed once and only when first asked
/// for (the fast path mostly needs neither).
struct Scales<'a> {
    a: &'a Structure,
    f: &'a [f64; MAX_N],
    lim: &'a Limits,
    norms: Option<[f64; MAX_M]>,
    scale: Option<f64>,
}

impl<'a> Scales<'a> {
    fn new(a: &'a Structure, f: &'a [f64; MAX_N], lim: &'a Limits) -> Self {
        Self { a, f, lim, norms: None, scale: None }
    }

    fn norms(&mut self) -> [f64; MAX_M] {
        *self.norms.get_or_insert_with(|| column_norms(self.a))
    }

    fn scale(&mut self) -> f64 {
        if let Some(s) = self.scale {
            return s;
        }
        let s = force_scale_of(self.a, self.f, self.lim, &self.norms());
        self.scale = Some(s);
        s
    }
}

/// The columns of A as `lstsq` columns (phase 1's matrix A_F).
fn columns_of(a: &Structure) -> [[f64; MAX_M]; MAX_M] {
    let mut cols = [[0.0; MAX_M]; MAX_M];
    for (j, c) in cols.iter_mut().enumerate().take(a.m) {
        for k in 0..a.n {
            c[k] = a.a[k][j];
        }
    }
    cols
}

/// Phase 1: the bounded least-squares tensions min |A t - f|^2 over the box (module doc), with
/// the active set they end on, the iterations used and whether the optimality test was met.
pub fn bounded_least_squares(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> ([f64; MAX_M], ActiveSet, u32, bool) {
    bounded_least_squares_in(a, f, lim, &mut Scales::new(a, f, lim))
}

fn bounded_least_squares_in(a: &Structure, f: &[f64; MAX_N], lim: &Limits, sc: &mut Scales) -> ([f64; MAX_M], ActiveSet, u32, bool) {
    let (n, m) = (a.n, a.m);
    let cols = columns_of(a);
    let scale = sc.scale();
    // The tolerances' column norms, once (they were taken again at every iteration).
    let norms = sc.norms();
    let mut t = lim.t_min;
    let mut aset = ActiveSet::default();
    // `inner`: stepping back after a bound was crossed (no new cable enters until a solve lands
    // inside the box). `entered`: the cable freed at this iteration (m: none) and where from.
    let mut inner = false;
    let mut entered = m;
    let mut from_upper = false;
    let mut converged = false;
    let mut iters = 0u32;
    for _ in 0..iteration_bound(n, m) {
        iters += 1;
        let mut r = [0.0; MAX_M];
        let at = a.apply(&t);
        for k in 0..n {
            r[k] = f[k] - at[k];
        }
        if !inner {
            // The bound cable whose gradient w_j = a_j . r most wants to leave its bound.
            let mut best = 0.0;
            entered = m;
            for j in 0..m {
                let movable = lim.t_max[j] > lim.t_min[j];
                let w = dot(&cols[j], &r, n);
                let up = (aset.upper >> j) & 1 == 1;
                let v = if up { -w } else { w };
                let tol = KKT_TOL * norms[j] * scale;
                if (aset.free >> j) & 1 == 0 && movable && v > tol && v > best {
                    best = v;
                    entered = j;
                }
            }
            if entered == m {
                converged = true;
                break;
            }
            from_upper = (aset.upper >> entered) & 1 == 1;
            aset.free |= 1 << entered;
            aset.upper &= !(1 << entered);
        }
        let d = lstsq(&cols, m, aset.free, n, &r).x;
        // The cable just freed must move inward; if it does not, its gradient was roundoff and
        // the current point is optimal (in exact arithmetic this cannot happen).
        if entered < m && (if from_upper { d[entered] >= 0.0 } else { d[entered] <= 0.0 }) {
            aset.free &= !(1 << entered);
            aset.upper |= (from_upper as u32) << entered;
            converged = true;
            break;
        }
        entered = m;
        // Step towards z = t + d, back to the first bound crossed.
        let mut alpha = 1.0;
        let mut block = m;
        let mut block_up = false;
        for j in 0..m {
            if (aset.free >> j) & 1 == 0 {
                continue;
            }
            let z = t[j] + d[j];
            if z <= lim.t_min[j] || z >= lim.t_max[j] {
                let up = z > lim.t_min[j];
                let bound = if up { lim.t_max[j] } else { lim.t_min[j] };
                let ratio = ((bound - t[j]) / d[j]).clamp(0.0, 1.0);
                if ratio < alpha || block == m {
                    alpha = ratio;
                    block = j;
                    block_up = up;
                }
            }
        }
        for j in 0..m {
            if (aset.free >> j) & 1 == 1 {
                t[j] = (t[j] + alpha * d[j]).clamp(lim.t_min[j], lim.t_max[j]);
            }
        }
        inner = block < m;
        if inner {
            // The blocking cable and any other free one now on a limit become bound, exactly on it.
            for j in 0..m {
                if (aset.free >> j) & 1 == 1 && (j == block || t[j] <= lim.t_min[j] || t[j] >= lim.t_max[j]) {
                    let up = if j == block { block_up } else { t[j] >= lim.t_max[j] };
                    t[j] = if up { lim.t_max[j] } else { lim.t_min[j] };
                    aset.free &= !(1 << j);
                    aset.upper = (aset.upper & !(1 << j)) | ((up as u32) << j);
                }
            }
        }
    }
    (t, aset, iters, converged)
}

/// Phase 2: from tensions `t` in the box with A t = f and their active set, the tensions of
/// min |t - t_mid|^2 s.t. A t = f and the box (module doc); iterations used, optimality test met.
pub fn min_norm_tensions(a: &Structure, lim: &Limits, t0: &[f64; MAX_M], set0: ActiveSet) -> ([f64; MAX_M], u32, bool) {
    let (n, m) = (a.n, a.m);
    let c = lim.mid();
    let tscale = 1.0 + (0..m).map(|j| lim.t_min[j].abs().max(lim.t_max[j].abs())).fold(0.0, f64::max);
    let mut t = *t0;
    let mut aset = set0;
    let mut entered = m;
    let mut from_upper = false;
    let mut converged = false;
    let mut iters = 0u32;
    for _ in 0..iteration_bound(n, m) {
        iters += 1;
        // Columns: the rows of A on the free cables (A_F^T); right-hand side: t_mid - t there.
        let mut rows = [[0.0; MAX_M]; MAX_M];
        let mut g = [0.0; MAX_M];
        for j in 0..m {
            if (aset.free >> j) & 1 == 1 {
                for k in 0..n {
                    rows[k][j] = a.a[k][j];
                }
                g[j] = c[j] - t[j];
            }
        }
        let ls = lstsq(&rows, n, (1 << n) - 1, m, &g);
        let p = ls.r;
        let pmax = p.iter().fold(0.0f64, |acc, x| acc.max(x.abs()));
        if pmax <= KKT_TOL * tscale {
            // Zero step: the multipliers of the bound cables. Cable j would take
            // s_j = t_mid_j - a_j . y if free; on t_min it must want to go lower (s_j <= t_min).
            let mut best = 0.0;
            entered = m;
            for j in 0..m {
                let s = c[j] - (0..n).map(|k| a.a[k][j] * ls.x[k]).sum::<f64>();
                let up = (aset.upper >> j) & 1 == 1;
                let v = if up { lim.t_max[j] - s } else { s - lim.t_min[j] };
                let movable = lim.t_max[j] > lim.t_min[j];
                if (aset.free >> j) & 1 == 0 && movable && v > KKT_TOL * tscale && v > best {
                    best = v;
                    entered = j;
                }
            }
            if entered == m {
                converged = true;
                break;
            }
            from_upper = (aset.upper >> entered) & 1 == 1;
            aset.free |= 1 << entered;
            aset.upper &= !(1 << entered);
            continue;
        }
        // The cable just freed must move inward (else: roundoff, or a degenerate active set
        // where the step is blocked at once; the current point, on its bound, is kept).
        if entered < m && (if from_upper { p[entered] >= 0.0 } else { p[entered] <= 0.0 }) {
            converged = true;
            break;
        }
        entered = m;
        let mut alpha = 1.0;
        let mut block = m;
        for j in 0..m {
            if (aset.free >> j) & 1 == 1 && p[j] != 0.0 {
                let bound = if p[j] < 0.0 { lim.t_min[j] } else { lim.t_max[j] };
                let ratio = ((bound - t[j]) / p[j]).clamp(0.0, 1.0);
                if ratio < alpha {
                    alpha = ratio;
                    block = j;
                }
            }
        }
        for j in 0..m {
            if (aset.free >> j) & 1 == 1 {
                t[j] = (t[j] + alpha * p[j]).clamp(lim.t_min[j], lim.t_max[j]);
            }
        }
        if block < m {
            let up = p[block] > 0.0;
            t[block] = if up { lim.t_max[block] } else { lim.t_min[block] };
            aset.free &= !(1 << block);
            aset.upper = (aset.upper & !(1 << block)) | ((up as u32) << block);
        }
    }
    (t, iters, converged)
}

/// The tensions for wrench `f` (entries past n ignored): the module doc's two problems, flagged.
/// Non-finite inputs give t_mid clamped to the box, infeasible, residual infinite.
pub fn allocate(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Allocation {
    let m = a.m;
    let mut mid = [0.0; MAX_M];
    mid[..m].copy_from_slice(&lim.mid()[..m]);
    if !(a.finite() && f[..a.n].iter().all(|x| x.is_finite())) {
        return Allocation { t: mid, feasible: false, residual: f64::INFINITY, iterations: [0, 0], converged: false };
    }
    let mut sc = Scales::new(a, f, lim);
    if let Some((t, residual)) = interior_optimum_in(a, f, lim, &mut sc) {
        return Allocation { t, feasible: true, residual, iterations: [0, 0], converged: true };
    }
    active_set_in(a, f, lim, &mut sc)
}

/// [`allocate`] without its fast path: the two active-set phases on every wrench (for the
/// tests that hold the fast path to them, and for comparison).
pub fn allocate_active_set(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Allocation {
    let m = a.m;
    let mut mid = [0.0; MAX_M];
    mid[..m].copy_from_slice(&lim.mid()[..m]);
    if !(a.finite() && f[..a.n].iter().all(|x| x.is_finite())) {
        return Allocation { t: mid, feasible: false, residual: f64::INFINITY, iterations: [0, 0], converged: false };
    }
    active_set_in(a, f, lim, &mut Scales::new(a, f, lim))
}

/// The two phases on finite inputs, with the allocation's scales.
fn active_set_in(a: &Structure, f: &[f64; MAX_N], lim: &Limits, sc: &mut Scales) -> Allocation {
    let (t1, aset, it1, ok1) = bounded_least_squares_in(a, f, lim, sc);
    let r1 = a.residual(&t1, f);
    if !(r1 <= FEAS_TOL * sc.scale()) {
        return Allocation { t: t1, feasible: false, residual: r1, iterations: [it1, 0], converged: ok1 };
    }
    let (t2, it2, ok2) = min_norm_tensions(a, lim, &t1, aset);
    Allocation { t: t2, feasible: true, residual: a.residual(&t2, f), iterations: [it1, it2], converged: ok1 && ok2 }
}

/// The fast path of [`allocate`] (the first pass of the closed form, Pott, Bruckmann, Mikelsons
/// 2009): t = t_mid + A^T y with (A A^T) y = f - A t_mid, the minimum-norm correction from the
/// middle of the range. Where it lies within every limit and gives the force (within
/// [`FEAS_TOL`]) it is the QP's optimum itself (the unique point of t_mid + range(A^T) on
/// A t = f), so both phases would end there; that is the common case of a pretensioned robot,
/// and it costs one QR of A^T (n Gram-Schmidt steps) instead of their iterations. The tensions
/// with their residual `|A t - f|` (the check's own); None otherwise: a limit crossed, or a row
/// of A within [`RANK_TOL`] of the span of those before.
pub fn interior_optimum(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Option<([f64; MAX_M], f64)> {
    let (t, residual) = interior_candidate(a, f, lim)?;
    (residual <= FEAS_TOL * force_scale(a, f, lim)).then_some((t, residual))
}

/// [`interior_optimum`] inside [`allocate`] (finite inputs): the same answer with the force scale
/// taken only when the residual needs it. With every entry of A at most 1e150 in magnitude no
/// column norm overflows, so the scale is 1 plus non-negative terms (or +inf), at least 1 with
/// monotone rounding: a residual within `FEAS_TOL` then passes the test whatever the scale.
fn interior_optimum_in(a: &Structure, f: &[f64; MAX_N], lim: &Limits, sc: &mut Scales) -> Option<([f64; MAX_M], f64)> {
    let (t, residual) = interior_candidate(a, f, lim)?;
    let sure = residual <= FEAS_TOL && a.a.iter().flatten().fold(true, |ok, x| ok & (x.abs() <= 1e150));
    (sure || residual <= FEAS_TOL * sc.scale()).then_some((t, residual))
}

/// The fast path's tensions with their residual when they lie within every limit; None when a
/// limit is crossed or a row is dependent (the residual is then not needed).
fn interior_candidate(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Option<([f64; MAX_M], f64)> {
    let (n, m) = (a.n, a.m);
    let c = lim.mid();
    let ac = a.apply(&c);
    // A^T = Q R by modified Gram-Schmidt on the rows of A, each projected twice (the
    // reorthogonalisation of `lstsq`): the normal equations (A A^T) would square the condition.
    let mut q = [[0.0; MAX_M]; MAX_N];
    let mut rr = [[0.0; MAX_N]; MAX_N];
    for i in 0..n {
        let mut v = a.a[i];
        let mut norm0 = 0.0;
        for j in 0..m {
            norm0 += v[j] * v[j];
        }
        for _sweep in 0..2 {
            for k in 0..i {
                let mut d = 0.0;
                for j in 0..m {
                    d += q[k][j] * v[j];
                }
                rr[k][i] += d;
                for j in 0..m {
                    v[j] -= d * q[k][j];
                }
            }
        }
        let mut nv = 0.0;
        for j in 0..m {
            nv += v[j] * v[j];
        }
        let nv = nv.sqrt();
        if !(nv > RANK_TOL * norm0.sqrt()) {
            return None;
        }
        rr[i][i] = nv;
        for j in 0..m {
            q[i][j] = v[j] / nv;
        }
    }
    // A d = R^T Q^T d = f - A t_mid: R^T z = f - A t_mid, d = Q z (in the row space: minimum norm).
    let mut z = [0.0; MAX_N];
    for i in 0..n {
        let mut s = f[i] - ac[i];
        for k in 0..i {
            s -= rr[k][i] * z[k];
        }
        z[i] = s / rr[i][i];
    }
    let mut t = [0.0; MAX_M];
    let mut inside = true;
    for j in 0..m {
        let mut s = c[j];
        for i in 0..n {
            s += q[i][j] * z[i];
        }
        t[j] = s;
        inside &= lim.t_min[j] <= s && s <= lim.t_max[j];
    }
    if !inside {
        return None;
    }
    Some((t, a.residual(&t, f)))
}

/// Can the robot be held at rest: is `f_hold` (the force the cables must supply at rest, -m g for
/// a point mass) feasible within `lim`? The same allocation as every step uses (apply a margin
/// with [`Limits::with_margin`]).
pub fn holdable(a: &Structure, f_hold: &[f64; MAX_N], lim: &Limits) -> bool {
    allocate(a, f_hold, lim).feasible
}

/// A wrench array from a slice of at most [`MAX_N`] entries (the rest 0).
pub fn wrench(f: &[f64]) -> [f64; MAX_N] {
    let mut out = [0.0; MAX_N];
    out[..f.len()].copy_from_slice(f);
    out
}
