//! The scalar the physics is written in: `f64` for every step the environments take, or a
//! forward-mode dual number (a value and N partial derivatives: [`Dual`], the fast one
//! `env/jacobian.rs` uses, or `num_dual::DualSVec64<N>`, the well-kept crate the tests hold it
//! to) for the exact step Jacobians. One source of the equations serves all three.
//!
//! Every branch of the physics (walls, clamps, the allocation's active set, zero-length cables)
//! is decided on the value alone ([`Real::value`]); the derivative is then that of the branch
//! taken. For `f64` every method below is the very `f64` operation the code used before it was
//! generic (`f64::clamp`, `f64::max`, `f64::sqrt`, [`allocate`]), so its arithmetic is unchanged
//! bit for bit.
//!
//! The allocation is not differentiated through its iterations. A dual number's tensions are
//! the f64 allocator's on the values, with the derivative of the solution at that active set
//! (the implicit-function theorem on the KKT system with the active set fixed):
//! - feasible (`min |t - t_mid|^2, A t = f`): with the free cables F and the bound ones B held
//!   on their limits, `t_F = t_mid_F + A_F^T (A_F A_F^T)^{-1} (f - A_B t_B - A_F t_mid_F)`;
//! - infeasible (bounded least squares): `t_F = (A_F^T A_F)^{-1} A_F^T (f - A_B t_B)`.
//!
//! Both are evaluated in dual arithmetic (so A's dependence on the position and f's on the
//! state and action carry through) and the value is then replaced by the allocator's, bit for
//! bit. A cable exactly on a limit counts as bound (a one-sided derivative there); dependent rows
//! of the small system (a vertex where fewer than n cables are free) are dropped, which gives
//! the derivative along the face the allocator ended on.
use num_dual::{DualNum, DualSVec64};
use num_traits::{One, Zero};
use std::iter::Sum;
use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub, SubAssign};

use super::dual::Dual;
use super::{allocate, Allocation, Limits, Structure, MAX_M, MAX_N};

/// A pivot below this fraction of the largest diagonal entry drops its row in [`solve_small`].
const PIVOT_TOL: f64 = 1e-12;

/// The scalar of the physics (module doc).
pub trait Real:
    Copy
    + Zero
    + One
    + Sum
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
    + AddAssign<f64>
    + SubAssign<f64>
    + Send
    + Sync
    + nalgebra::Scalar
    + nalgebra::ClosedAddAssign
    + nalgebra::ClosedSubAssign
    + nalgebra::ClosedMulAssign
    + nalgebra::ClosedDivAssign
    + Neg<Output = Self>
{
    /// The value, without derivatives.
    fn value(self) -> f64;
    /// A constant (zero derivatives).
    fn cst(x: f64) -> Self;
    /// `self` with its value replaced by `v`, derivatives kept.
    fn with_value(self, v: f64) -> Self;
    /// `f64::clamp`; for a dual number decided on the value (a clamped one is constant).
    fn clamp_to(self, lo: f64, hi: f64) -> Self;
    /// `f64::max(self, x)`, decided on the value.
    fn max_of(self, x: f64) -> Self;
    /// `f64::min(self, x)`, decided on the value.
    fn min_of(self, x: f64) -> Self;
    /// `sqrt` of a non-negative value; for a dual number of value 0 (a norm at its kink) the
    /// derivative is taken as 0 instead of 0/0.
    fn sqrt_norm(self) -> Self;
    /// `|x|` (for a dual number the derivative is sign(x); at 0 the implementation's choice:
    /// +1 for [`Dual`], -1 for num-dual's).
    fn abs(self) -> Self;
    /// The tensions of [`allocate`] for the structure with columns `cols` (n rows, m cables)
    /// and wrench `f`, with the f64 allocation (its flags) beside them.
    fn allocate(cols: &[[Self; MAX_N]; MAX_M], n: usize, m: usize, f: &[Self; MAX_N], lim: &Limits) -> ([Self; MAX_M], Allocation);
    /// `robot::cable_units` in this scalar: the generic code, but for f64, which lays the same
    /// operations out across the cables so that they vectorise (the hot loop of every
    /// point-mass step; bit for bit the generic code's, `robot::tests`).
    #[inline]
    fn cable_units(p: nalgebra::Vector3<Self>, r: &crate::env::robot::Robot) -> [nalgebra::Vector3<Self>; MAX_M] {
        crate::env::robot::cable_units_generic(p, r)
    }
}

/// The f64 structure and wrench of generic ones (their values).
fn values<T: Real>(cols: &[[T; MAX_N]; MAX_M], n: usize, m: usize, f: &[T; MAX_N]) -> (Structure, [f64; MAX_N]) {
    let mut a = [[0.0; MAX_M]; MAX_N];
    for j in 0..m {
        for k in 0..n {
            a[k][j] = cols[j][k].value();
        }
    }
    (Structure { n, m, a }, f.map(|x| x.value()))
}

impl Real for f64 {
    #[inline]
    fn value(self) -> f64 {
        self
    }
    #[inline]
    fn cst(x: f64) -> Self {
        x
    }
    #[inline]
    fn with_value(self, v: f64) -> Self {
        v
    }
    #[inline]
    fn clamp_to(self, lo: f64, hi: f64) -> Self {
        self.clamp(lo, hi)
    }
    #[inline]
    fn max_of(self, x: f64) -> Self {
        self.max(x)
    }
    #[inline]
    fn min_of(self, x: f64) -> Self {
        self.min(x)
    }
    #[inline]
    fn sqrt_norm(self) -> Self {
        self.sqrt()
    }
    #[inline]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    fn allocate(cols: &[[Self; MAX_N]; MAX_M], n: usize, m: usize, f: &[Self; MAX_N], lim: &Limits) -> ([Self; MAX_M], Allocation) {
        let (a, f) = values(cols, n, m, f);
        let al = allocate(&a, &f, lim);
        (al.t, al)
    }
    #[inline]
    fn cable_units(p: nalgebra::Vector3<f64>, r: &crate::env::robot::Robot) -> [nalgebra::Vector3<f64>; MAX_M] {
        crate::env::robot::cable_units_f64(p, r)
    }
}

impl<const N: usize> Real for DualSVec64<N> {
    #[inline]
    fn value(self) -> f64 {
        self.re
    }
    #[inline]
    fn cst(x: f64) -> Self {
        Self::from_re(x)
    }
    #[inline]
    fn with_value(self, v: f64) -> Self {
        Self { re: v, eps: self.eps }
    }
    #[inline]
    fn clamp_to(self, lo: f64, hi: f64) -> Self {
        if self.re < lo {
            Self::from_re(lo)
        } else if self.re > hi {
            Self::from_re(hi)
        } else {
            self
        }
    }
    #[inline]
    fn max_of(self, x: f64) -> Self {
        if self.re < x {
            Self::from_re(x)
        } else {
            self
        }
    }
    #[inline]
    fn min_of(self, x: f64) -> Self {
        if self.re > x {
            Self::from_re(x)
        } else {
            self
        }
    }
    #[inline]
    fn sqrt_norm(self) -> Self {
        if self.re > 0.0 {
            DualNum::sqrt(&self)
        } else {
            Self::from_re(self.re.max(0.0).sqrt())
        }
    }
    #[inline]
    fn abs(self) -> Self {
        num_traits::Signed::abs(&self)
    }
    fn allocate(cols: &[[Self; MAX_N]; MAX_M], n: usize, m: usize, f: &[Self; MAX_N], lim: &Limits) -> ([Self; MAX_M], Allocation) {
        let (a, fv) = values(cols, n, m, f);
        let al = allocate(&a, &fv, lim);
        (fixed_set_tensions(cols, n, m, f, lim, &al), al)
    }
}

impl<const N: usize> Real for Dual<N> {
    #[inline]
    fn value(self) -> f64 {
        self.re
    }
    #[inline]
    fn cst(x: f64) -> Self {
        Dual::constant(x)
    }
    #[inline]
    fn with_value(self, v: f64) -> Self {
        Dual { re: v, eps: self.eps }
    }
    #[inline]
    fn clamp_to(self, lo: f64, hi: f64) -> Self {
        if self.re < lo {
            Dual::constant(lo)
        } else if self.re > hi {
            Dual::constant(hi)
        } else {
            self
        }
    }
    #[inline]
    fn max_of(self, x: f64) -> Self {
        if self.re < x {
            Dual::constant(x)
        } else {
            self
        }
    }
    #[inline]
    fn min_of(self, x: f64) -> Self {
        if self.re > x {
            Dual::constant(x)
        } else {
            self
        }
    }
    #[inline]
    fn sqrt_norm(self) -> Self {
        if self.re > 0.0 {
            self.sqrt()
        } else {
            Dual::constant(self.re.max(0.0).sqrt())
        }
    }
    #[inline]
    fn abs(self) -> Self {
        Dual::abs(self)
    }
    fn allocate(cols: &[[Self; MAX_N]; MAX_M], n: usize, m: usize, f: &[Self; MAX_N], lim: &Limits) -> ([Self; MAX_M], Allocation) {
        let (a, fv) = values(cols, n, m, f);
        let al = allocate(&a, &fv, lim);
        (fixed_set_tensions(cols, n, m, f, lim, &al), al)
    }
}

/// The tensions of `al` with the derivatives of the solution at its active set (module doc).
pub fn fixed_set_tensions<T: Real>(cols: &[[T; MAX_N]; MAX_M], n: usize, m: usize, f: &[T; MAX_N], lim: &Limits, al: &Allocation) -> [T; MAX_M] {
    let mut t = al.t.map(T::cst);
    if !al.residual.is_finite() {
        return t;
    }
    let (lo, hi) = (lim.t_min(), lim.t_max());
    let free: Vec<usize> = (0..m).filter(|&j| al.t[j] > lo[j] && al.t[j] < hi[j]).collect();
    if free.is_empty() {
        return t;
    }
    // g = f - A_B t_B: what the free cables must supply.
    let mut g = *f;
    for j in (0..m).filter(|j| !free.contains(j)) {
        for k in 0..n {
            g[k] -= cols[j][k] * t[j];
        }
    }
    let k_free = free.len();
    let mut sys = [[T::zero(); MAX_M]; MAX_M];
    let mut rhs = [T::zero(); MAX_M];
    if al.feasible {
        let mid = lim.mid();
        for k in 0..n {
            rhs[k] = g[k];
            for &j in &free {
                rhs[k] -= cols[j][k] * T::cst(mid[j]);
            }
            for l in 0..n {
                for &j in &free {
                    sys[k][l] += cols[j][k] * cols[j][l];
                }
            }
        }
        let y = solve_small(&mut sys, &mut rhs, n);
        for &j in &free {
            let mut tj = T::cst(mid[j]);
            for k in 0..n {
                tj += cols[j][k] * y[k];
            }
            t[j] = tj.with_value(al.t[j]);
        }
    } else {
        for (p, &i) in free.iter().enumerate() {
            for k in 0..n {
                rhs[p] += cols[i][k] * g[k];
            }
            for (q, &j) in free.iter().enumerate() {
                for k in 0..n {
                    sys[p][q] += cols[i][k] * cols[j][k];
                }
            }
        }
        let x = solve_small(&mut sys, &mut rhs, k_free);
        for (p, &j) in free.iter().enumerate() {
            t[j] = x[p].with_value(al.t[j]);
        }
    }
    t
}

/// Solves the symmetric positive semi-definite `k x k` system `sys x = rhs` by Gaussian
/// elimination with pivots chosen on the values; a row whose pivot is below [`PIVOT_TOL`] of the
/// largest diagonal entry is dropped (its unknown 0).
fn solve_small<T: Real>(sys: &mut [[T; MAX_M]; MAX_M], rhs: &mut [T; MAX_M], k: usize) -> [T; MAX_M] {
    let scale = (0..k).map(|i| sys[i][i].value().abs()).fold(0.0, f64::max);
    let mut order = [0usize; MAX_M];
    let mut used = [false; MAX_M];
    let mut kept = [false; MAX_M];
    for (step, slot) in order.iter_mut().enumerate().take(k) {
        // The unused row with the largest diagonal entry (symmetric pivoting keeps the symmetry).
        let p = (0..k).filter(|&i| !used[i]).max_by(|&a, &b| sys[a][a].value().abs().total_cmp(&sys[b][b].value().abs())).unwrap_or(step);
        used[p] = true;
        *slot = p;
        let piv = sys[p][p];
        if !(piv.value().abs() > PIVOT_TOL * scale) {
            continue;
        }
        kept[p] = true;
        for i in 0..k {
            if used[i] {
                continue;
            }
            let factor = sys[i][p] / piv;
            for j in 0..k {
                let v = sys[p][j];
                sys[i][j] -= factor * v;
            }
            let v = rhs[p];
            rhs[i] -= factor * v;
        }
    }
    let mut x = [T::zero(); MAX_M];
    for &p in order[..k].iter().rev() {
        if !kept[p] {
            continue;
        }
        let mut s = rhs[p];
        for j in 0..k {
            if j != p && kept[j] && order_index(&order[..k], j) > order_index(&order[..k], p) {
                s -= sys[p][j] * x[j];
            }
        }
        x[p] = s / sys[p][p];
    }
    x
}

fn order_index(order: &[usize], j: usize) -> usize {
    order.iter().position(|&o| o == j).unwrap_or(usize::MAX)
}

/// `|v|` as nalgebra's `norm` computes it for f64 (`sqrt` of the dot product, bit for bit), with
/// [`Real::sqrt_norm`]'s derivative 0 at the zero vector.
#[inline]
pub fn norm<T: Real, const D: usize>(v: &nalgebra::SVector<T, D>) -> T {
    v.dot(v).sqrt_norm()
}
