//! The improved closed-form force distribution: a second method, host only, kept to compare the
//! exact one against (CASPR keeps its solvers interchangeable and tests them on each other).
use super::{columns_of, force_scale, lstsq, Limits, Structure, FEAS_TOL, MAX_M, MAX_N};

/// The improved closed-form force distribution (Pott, Computational Kinematics 2014; the closed
/// form of Pott, Bruckmann, Mikelsons 2009 is its first pass): t = t_mid + A_F^+ (f - A t_mid)
/// on the free cables F (the minimum-norm correction, so without limits this is the QP's
/// optimum); while some cable is outside its limits, the one furthest outside is fixed on the
/// limit it crossed and the rest redistributed; `None` once fewer than n cables (or a rank-
/// deficient set) are left. At most m - n + 1 passes. Not the QP optimum once a limit is active,
/// and it can miss feasible wrenches: [`allocate`] is the method the physics uses; this one is
/// here to compare against (CASPR's interchangeable solvers), host only.
pub fn improved_closed_form(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Option<[f64; MAX_M]> {
    let (n, m) = (a.n, a.m);
    let cols = columns_of(a);
    let c = lim.mid();
    let mut t = c;
    let mut free: u32 = (1 << m) - 1;
    for _ in 0..=(m - n.min(m)) {
        // The free cables' share: f minus the fixed cables' forces, minus A_F t_mid.
        let mut r = [0.0; MAX_M];
        let at = a.apply(&t);
        for k in 0..n {
            r[k] = f[k] - at[k];
        }
        // A basic solution of A_F d = r, then its part in the row space of A_F (the minimum-norm
        // one): d minus the residual of projecting d on the range of A_F^T.
        let basic = lstsq(&cols, m, free, n, &r);
        if basic.r[..n].iter().map(|x| x * x).sum::<f64>().sqrt() > FEAS_TOL * force_scale(a, f, lim) {
            return None;
        }
        let mut rows = [[0.0; MAX_M]; MAX_M];
        for j in 0..m {
            if (free >> j) & 1 == 1 {
                for k in 0..n {
                    rows[k][j] = a.a[k][j];
                }
            }
        }
        let null_part = lstsq(&rows, n, (1 << n) - 1, m, &basic.x).r;
        let mut worst = 0.0;
        let mut worst_j = m;
        let mut trial = t;
        for j in 0..m {
            if (free >> j) & 1 == 1 {
                trial[j] = c[j] + basic.x[j] - null_part[j];
                let out = (lim.t_min[j] - trial[j]).max(trial[j] - lim.t_max[j]);
                if out > worst {
                    worst = out;
                    worst_j = j;
                }
            }
        }
        if worst_j == m {
            return Some(trial);
        }
        t[worst_j] = trial[worst_j].clamp(lim.t_min[worst_j], lim.t_max[worst_j]);
        free &= !(1 << worst_j);
        if (free.count_ones() as usize) < n {
            return None;
        }
    }
    None
}
