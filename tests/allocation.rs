//! The tension distribution (`env::allocation`) against clarabel, an interior-point QP solver, on
//! random geometries and wrenches: planar 2 and 4 cables, spatial 4 (hung from the top corners)
//! and 8 (frame corners) cables, random 3 x m and 6 x 8 matrices (tests/allocation_common). Feasible wrenches: within 1e-6 N of
//! clarabel's min |t - t_mid|^2 and A t = f to 1e-9; infeasible ones: a residual no worse than
//! clarabel's bounded least squares beyond 1e-6. Also: the 2-cable robot's exact allocation
//! (`control::box_lsq_tensions`) to 1e-9, `holdable` against `dynamics::holdable`, and the
//! degenerate cases (rank-deficient A, t_min = t_max, f = 0, non-finite input), and the improved
//! closed form checked against the QP (feasible where it answers, never nearer t_mid).
#![allow(clippy::needless_range_loop)]
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
use cspr::config::Config;
use cspr::env::allocation::{allocate, allocate_active_set, holdable, improved_closed_form, interior_optimum, iteration_bound, wrench, Allocation, Limits, Structure, MAX_N};
use cspr::env::control::box_lsq_tensions;
use cspr::env::dynamics::{cable_units, Params, V2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod allocation_common;
use allocation_common::{draw, padded, Family};

fn settings() -> DefaultSettings<f64> {
    // Far tighter than the defaults (1e-8): the comparison is at 1e-6 N on tensions up to ~100 N.
    DefaultSettings {
        verbose: false,
        max_iter: 400,
        tol_gap_abs: 1e-12,
        tol_gap_rel: 1e-12,
        tol_feas: 1e-12,
        tol_ktratio: 1e-10,
        ..DefaultSettings::default()
    }
}

/// Dense row-major rows into clarabel's CSC.
fn csc(rows: &[Vec<f64>]) -> CscMatrix<f64> {
    CscMatrix::from(rows.iter().map(|r| r.iter()))
}

/// The box as clarabel's `G t + s = h, s >= 0`: t <= t_max, -t <= -t_min.
fn box_rows(m: usize, lim: &Limits) -> (Vec<Vec<f64>>, Vec<f64>) {
    let mut rows = vec![];
    let mut b = vec![];
    for j in 0..m {
        let mut r = vec![0.0; m];
        r[j] = 1.0;
        rows.push(r);
        b.push(lim.t_max()[j]);
    }
    for j in 0..m {
        let mut r = vec![0.0; m];
        r[j] = -1.0;
        rows.push(r);
        b.push(-lim.t_min()[j]);
    }
    (rows, b)
}

/// clarabel's min 1/2 |t - t_mid|^2 s.t. A t = f, box: Some(t) when solved, None when it reports
/// the problem infeasible.
fn clarabel_qp(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Option<Vec<f64>> {
    let (n, m) = (a.n(), a.m());
    let p = CscMatrix::identity(m);
    let q: Vec<f64> = lim.mid()[..m].iter().map(|c| -c).collect();
    let mut rows: Vec<Vec<f64>> = (0..n).map(|k| (0..m).map(|j| a.get(k, j)).collect()).collect();
    let mut b: Vec<f64> = f[..n].to_vec();
    let (br, bb) = box_rows(m, lim);
    rows.extend(br);
    b.extend(bb);
    let cones = [ZeroConeT(n), NonnegativeConeT(2 * m)];
    let mut s = DefaultSolver::new(&p, &q, &csc(&rows), &b, &cones, settings()).expect("clarabel setup");
    s.solve();
    match s.solution.status {
        SolverStatus::Solved => Some(s.solution.x.clone()),
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => None,
        other => panic!("clarabel QP: {other:?}"),
    }
}

/// clarabel's min 1/2 |A t - f|^2 over the box.
fn clarabel_bls(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> Vec<f64> {
    let (n, m) = (a.n(), a.m());
    // P = A^T A (upper triangle), q = -A^T f.
    let mut p = vec![vec![0.0; m]; m];
    for i in 0..m {
        for j in i..m {
            p[i][j] = (0..n).map(|k| a.get(k, i) * a.get(k, j)).sum();
        }
    }
    let q: Vec<f64> = (0..m).map(|j| -(0..n).map(|k| a.get(k, j) * f[k]).sum::<f64>()).collect();
    let (rows, b) = box_rows(m, lim);
    let cones = [NonnegativeConeT(2 * m)];
    let mut s = DefaultSolver::new(&csc(&p), &q, &csc(&rows), &b, &cones, settings()).expect("clarabel setup");
    s.solve();
    assert!(
        matches!(s.solution.status, SolverStatus::Solved | SolverStatus::AlmostSolved),
        "clarabel BLS: {:?}",
        s.solution.status
    );
    s.solution.x.clone()
}

/// Tensions inside the limits (exactly: the method clamps).
fn in_box(al: &Allocation, m: usize, lim: &Limits) -> bool {
    (0..m).all(|j| al.t[j] >= lim.t_min()[j] && al.t[j] <= lim.t_max()[j])
}

#[derive(Default, Debug)]
struct Stats {
    feasible: usize,
    infeasible: usize,
    max_dev: f64,
    max_eq: f64,
    max_worse: f64,
    max_better: f64,
    max_iters: [u32; 2],
    flag_disagree: usize,
}

fn run_family(fam: Family, cases: usize, seed: u64) -> Stats {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut st = Stats::default();
    for case in 0..cases {
        let (a, lim, f) = draw(fam, &mut rng);
        let m = a.m();
        let al = allocate(&a, &f, &lim);
        assert!(in_box(&al, m, &lim), "{fam:?} case {case}: tensions outside the box: {:?}", &al.t[..m]);
        assert!(al.converged, "{fam:?} case {case}: hit the iteration bound {}", iteration_bound(a.n(), m));
        st.max_iters = [st.max_iters[0].max(al.iterations[0]), st.max_iters[1].max(al.iterations[1])];
        let qp = clarabel_qp(&a, &f, &lim);
        match (&qp, al.feasible) {
            (Some(tc), true) => {
                st.feasible += 1;
                let dev = (0..m).map(|j| (al.t[j] - tc[j]).abs()).fold(0.0, f64::max);
                assert!(dev <= 1e-6, "{fam:?} case {case}: {dev:e} N from clarabel: {:?} vs {tc:?}", &al.t[..m]);
                assert!(al.residual <= 1e-9, "{fam:?} case {case}: |A t - f| = {:e}", al.residual);
                st.max_dev = st.max_dev.max(dev);
                st.max_eq = st.max_eq.max(al.residual);
            }
            _ => {
                // Infeasible for one of the two (or both): our residual against clarabel's
                // bounded least squares. A disagreement on the flag is a wrench on the border
                // of the reachable set (clarabel's own residual there is at its tolerance).
                let tb = clarabel_bls(&a, &f, &lim);
                let rc = a.residual(&padded(&tb), &f);
                assert!(
                    al.residual <= rc + 1e-6,
                    "{fam:?} case {case}: residual {:e} worse than clarabel's {rc:e} (ours feasible: {})",
                    al.residual,
                    al.feasible
                );
                if qp.is_some() != al.feasible {
                    st.flag_disagree += 1;
                    assert!(al.residual <= 1e-6 && rc <= 1e-6, "{fam:?} case {case}: flags differ off the border: ours {:e}, clarabel {rc:e}", al.residual);
                } else {
                    st.infeasible += 1;
                    st.max_worse = st.max_worse.max(al.residual - rc);
                    st.max_better = st.max_better.max(rc - al.residual);
                }
            }
        }
    }
    st
}

/// Cases per family.
const CASES: usize = 2000;

#[test]
fn agrees_with_clarabel_on_random_geometries_and_wrenches() {
    let fams = [
        (Family::Planar2, 6),
        (Family::Planar4, 1),
        (Family::Spatial4, 2),
        (Family::Spatial8, 3),
        (Family::Random3, 4),
        (Family::Random6x8, 5),
    ];
    for (fam, seed) in fams {
        let st = run_family(fam, CASES, seed);
        println!(
            "{fam:?}: {CASES} cases, {} feasible (max |t - t_clarabel| {:.2e} N, max |A t - f| {:.2e}), {} infeasible \
             (residual minus clarabel's: worst {:.2e}, best {:.2e}), {} on the border; max iterations {:?}",
            st.feasible, st.max_dev, st.max_eq, st.infeasible, st.max_worse, -st.max_better, st.flag_disagree, st.max_iters
        );
        // Both kinds of wrench must be exercised for the comparison to mean anything.
        assert!(st.feasible >= 300 && st.infeasible >= 100, "{fam:?}: {st:?}");
        assert!(st.flag_disagree <= 3, "{fam:?}: {st:?}");
    }
}

/// The fast path (the closed form's first pass, taken where it lands inside every limit) is the
/// QP's optimum: it gives the two active-set phases' tensions to rounding and the same flag, on
/// every family; where it does not apply, `allocate` is the phases themselves, bit for bit.
#[test]
fn fast_path_gives_the_active_set_answer() {
    for (fam, seed) in [(Family::Planar2, 16), (Family::Planar4, 11), (Family::Spatial4, 12), (Family::Spatial8, 13), (Family::Random3, 14), (Family::Random6x8, 15)] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut fast, mut worst) = (0usize, 0.0f64);
        for case in 0..CASES {
            let (a, lim, f) = draw(fam, &mut rng);
            let m = a.m();
            let (al, slow) = (allocate(&a, &f, &lim), allocate_active_set(&a, &f, &lim));
            assert_eq!(al.feasible, slow.feasible, "{fam:?} case {case}: the flag");
            match interior_optimum(&a, &f, &lim) {
                Some((t, residual)) => {
                    fast += 1;
                    assert_eq!(al.residual, residual, "{fam:?} case {case}: the fast path's residual is the one reported");
                    assert_eq!(&al.t[..m], &t[..m], "{fam:?} case {case}: allocate takes the fast path where it applies");
                    let dev = (0..m).map(|j| (al.t[j] - slow.t[j]).abs()).fold(0.0, f64::max);
                    assert!(dev <= 1e-9, "{fam:?} case {case}: {dev:e} N from the active-set answer");
                    worst = worst.max(dev);
                }
                None => assert_eq!(al, slow, "{fam:?} case {case}: off the fast path allocate is the active set"),
            }
        }
        println!("{fam:?}: {CASES} cases, {fast} on the fast path, max |t_fast - t_active_set| {worst:.2e} N");
        assert!(fast >= 100, "{fam:?}: the fast path must be exercised ({fast} of {CASES})");
    }
}

#[test]
fn two_cables_agree_with_box_lsq_tensions() {
    let prm = Params::from_config(&Config::default());
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let lim = Limits::uniform(2, 0.0, prm.t_hi).unwrap();
    let mut worst = 0.0f64;
    let mut infeasible = 0;
    for case in 0..5000 {
        // Half on the robot (positions anywhere around its anchors), half random 2 x 2 matrices.
        let e = if case % 2 == 0 {
            let p = V2::new(rng.random_range(-1.0..1.5), rng.random_range(-1.0..1.0));
            cable_units(p, &prm)
        } else {
            [V2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)), V2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0))]
        };
        let f = V2::new(rng.random_range(-0.7..0.7), rng.random_range(-0.7..0.7)) * prm.t_hi;
        let want = box_lsq_tensions(e, f, prm.t_hi);
        let a = Structure::from_columns(&[&[e[0].x, e[0].y], &[e[1].x, e[1].y]]).unwrap();
        let al = allocate(&a, &wrench(&[f.x, f.y]), &lim);
        let dev = (al.t[0] - want[0]).abs().max((al.t[1] - want[1]).abs());
        assert!(dev <= 1e-9, "case {case}: {:?} vs box_lsq {want:?} (e {e:?}, f {f:?}, feasible {})", &al.t[..2], al.feasible);
        worst = worst.max(dev);
        infeasible += usize::from(!al.feasible);
    }
    println!("2 x 2: 5000 cases ({infeasible} infeasible), max |t - box_lsq_tensions| {worst:.2e} N");
    assert!(infeasible > 500 && infeasible < 4500, "{infeasible}");
}

#[test]
fn holdable_agrees_with_the_two_cable_robot() {
    let prm = Params::from_config(&Config::default());
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let margin = 0.05;
    let lim = Limits::uniform(2, 0.0, prm.t_hi).unwrap().with_margin(margin);
    let f_hold = -prm.gravity * prm.mass;
    let (mut yes, mut no) = (0, 0);
    for _ in 0..4000 {
        let p = V2::new(rng.random_range(-0.5..1.5), rng.random_range(-1.0..1.0));
        let e = cable_units(p, &prm);
        let a = Structure::from_columns(&[&[e[0].x, e[0].y], &[e[1].x, e[1].y]]).unwrap();
        let h = holdable(&a, &wrench(&[f_hold.x, f_hold.y]), &lim);
        assert_eq!(h, cspr::env::dynamics::holdable(p, &prm, margin), "p {p:?}");
        if h {
            yes += 1;
        } else {
            no += 1;
        }
    }
    assert!(yes > 100 && no > 100, "{yes} holdable, {no} not");
}

#[test]
fn degenerate_cases_give_finite_tensions_and_the_right_flag() {
    let finite = |al: &Allocation| al.t.iter().all(|x| x.is_finite()) && al.residual.is_finite();
    // Four parallel cables (rank 1): forces along them are feasible, others are not.
    let s = 0.5f64.sqrt();
    let a = Structure::from_columns(&[&[s, s], &[s, s], &[2.0 * s, 2.0 * s], &[s, s]]).unwrap();
    let lim = Limits::uniform(4, 1.0, 10.0).unwrap();
    let al = allocate(&a, &wrench(&[10.0, 10.0]), &lim);
    assert!(al.feasible && finite(&al) && al.residual < 1e-9, "{al:?}");
    let al = allocate(&a, &wrench(&[10.0, -10.0]), &lim);
    assert!(!al.feasible && finite(&al), "{al:?}");
    // Left: the off-line part of f (|.| = 10 sqrt 2) and the least force along the line (5 sqrt 2... in
    // units of the column (s, s): 1 + 1 + 2 + 1 = 5), so sqrt(200 + 25) = 15.
    assert!((al.residual - 15.0).abs() < 1e-9, "{al:?}");
    // A zero column (a cable of zero length) and a zero row.
    let a = Structure::from_rows(&[&[1.0, 0.0, -1.0, 0.0], &[0.0, 0.0, 0.0, 0.0]]).unwrap();
    let al = allocate(&a, &wrench(&[2.0, 0.0]), &lim);
    assert!(al.feasible && finite(&al), "{al:?}");
    assert!((al.t[1] - 5.5).abs() < 1e-9 && (al.t[3] - 5.5).abs() < 1e-9, "unloaded cables sit at the middle: {al:?}");
    assert!((al.t[0] - 6.5).abs() < 1e-9 && (al.t[2] - 4.5).abs() < 1e-9, "{al:?}");
    let al = allocate(&a, &wrench(&[0.0, 1.0]), &lim);
    assert!(!al.feasible && finite(&al) && (al.residual - 1.0).abs() < 1e-9, "{al:?}");
    // t_min = t_max: only A t_min is feasible, and t = t_min either way.
    let a = Structure::from_rows(&[&[1.0, 0.0, -1.0, 0.5], &[0.0, 1.0, 0.5, -1.0]]).unwrap();
    let fixed = Limits::uniform(4, 3.0, 3.0).unwrap();
    let f = a.apply(&padded(&[3.0; 4]));
    let al = allocate(&a, &f, &fixed);
    assert!(al.feasible && al.t[..4] == [3.0; 4], "{al:?}");
    let al = allocate(&a, &wrench(&[f[0] + 1.0, f[1]]), &fixed);
    assert!(!al.feasible && al.t[..4] == [3.0; 4] && (al.residual - 1.0).abs() < 1e-12, "{al:?}");
    // Some cables fixed, the others free: the free ones carry the rest.
    let some = Limits::new(&[3.0, 0.0, 3.0, 0.0], &[3.0, 10.0, 3.0, 10.0]).unwrap();
    let al = allocate(&a, &wrench(&[1.0, 1.0]), &some);
    assert!(finite(&al) && al.t[0] == 3.0 && al.t[2] == 3.0, "{al:?}");
    // f = 0: with t_min = 0 the robot (in force closure) is feasible; with t_min > 0 and cables
    // that cannot cancel, it is not.
    let lim0 = Limits::uniform(4, 0.0, 10.0).unwrap();
    let al = allocate(&a, &wrench(&[0.0, 0.0]), &lim0);
    assert!(al.feasible && al.residual < 1e-9 && finite(&al), "{al:?}");
    assert!(al.t[..4].iter().all(|&t| t > 0.0), "force closure: the internal force is used to approach the middle: {al:?}");
    let one_sided = Structure::from_rows(&[&[1.0, 1.0], &[0.0, 1.0]]).unwrap();
    let al = allocate(&one_sided, &wrench(&[0.0, 0.0]), &Limits::uniform(2, 1.0, 5.0).unwrap());
    assert!(!al.feasible && finite(&al) && al.t[..2] == [1.0, 1.0], "{al:?}");
    // Non-finite input: flagged, tensions the middle of the box.
    let al = allocate(&a, &wrench(&[f64::NAN, 0.0]), &lim0);
    assert!(!al.feasible && al.t[..4] == [5.0; 4] && al.residual == f64::INFINITY, "{al:?}");
    // Bad limits and sizes are errors, not tensions.
    assert!(Limits::new(&[2.0], &[1.0]).is_err());
    assert!(Limits::new(&[0.0, 0.0], &[1.0]).is_err());
    assert!(Structure::from_rows(&[&[1.0; 9]]).is_err());
    assert!(Structure::from_rows(&[&[1.0, 2.0], &[1.0]]).is_err());
}

#[test]
fn improved_closed_form_is_feasible_and_never_better_than_the_qp() {
    // Where the closed form finds tensions they produce f within the limits, sit no nearer the
    // middle than the QP's, and equal them when no limit is active there; how often it misses a
    // feasible wrench or the optimum is printed (Pott's method is not exact by design).
    for (fam, seed) in [(Family::Planar4, 11), (Family::Spatial8, 12), (Family::Random6x8, 13)] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut found, mut missed, mut suboptimal, mut feasible) = (0, 0, 0, 0);
        for case in 0..2000 {
            let (a, lim, f) = draw(fam, &mut rng);
            let m = a.m();
            let qp = allocate(&a, &f, &lim);
            let cf = improved_closed_form(&a, &f, &lim);
            feasible += usize::from(qp.feasible);
            let Some(t) = cf else {
                missed += usize::from(qp.feasible);
                continue;
            };
            found += 1;
            assert!(qp.feasible, "{fam:?} case {case}: the closed form found tensions the QP calls infeasible");
            assert!(a.residual(&t, &f) <= 1e-9, "{fam:?} case {case}: |A t - f| = {:e}", a.residual(&t, &f));
            assert!((0..m).all(|j| t[j] >= lim.t_min()[j] && t[j] <= lim.t_max()[j]), "{fam:?} case {case}: {t:?}");
            let dist = |t: &[f64]| (0..m).map(|j| (t[j] - lim.mid()[j]).powi(2)).sum::<f64>();
            let (d_cf, d_qp) = (dist(&t), dist(&qp.t));
            assert!(d_cf >= d_qp - 1e-9 * (1.0 + d_qp), "{fam:?} case {case}: closed form nearer the middle than the QP optimum");
            let qp_free = (0..m).all(|j| qp.t[j] > lim.t_min()[j] && qp.t[j] < lim.t_max()[j]);
            let dev = (0..m).map(|j| (t[j] - qp.t[j]).abs()).fold(0.0, f64::max);
            if qp_free {
                assert!(dev <= 1e-9, "{fam:?} case {case}: no limit active, yet {dev:e} N from the QP");
            }
            suboptimal += usize::from(dev > 1e-6);
        }
        println!("{fam:?}: closed form found tensions for {found} of {feasible} feasible wrenches; {suboptimal} of them > 1e-6 N off the QP optimum; {missed} missed");
        assert!(found > feasible / 2, "{fam:?}: {found} of {feasible}");
    }
}
