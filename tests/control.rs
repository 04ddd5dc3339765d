//! The computed-tension PD controller (src/control.rs): its reference, its exact box-constrained
//! tension allocation (against brute force and the KKT conditions), the holdable/unholdable split
//! evaluation reports, and closed-loop convergence on the CPU reference physics.
use cspr::config::{Config, ControlConfig, Reference};
use cspr::env::control::*;
use cspr::env::dynamics::{self, cable_units, holdable, static_tensions, Params, V2};
use cspr::env::{rng, BatchedEnv, CpuEnv, Input};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn cfg() -> Config {
    Config::default()
}

fn prm() -> Params {
    Params::from_config(&cfg())
}

/// The evaluation pairs: draws of the reset RNG (seed = eval.seed, env i, episode 0).
fn pairs(n: usize, prm: &Params) -> Vec<(V2, V2)> {
    (0..n as u32).map(|i| rng::sample_pair(cfg().eval.seed, i, 0, prm)).collect()
}

/// Per-episode errors of a PD run over full episodes on the CPU env.
struct Run {
    /// Mean error over the last 10% of the steps.
    final_err: Vec<f64>,
    /// Mean error over the whole episode.
    mean_err: Vec<f64>,
    /// Largest error after the first `reference_time` (quintic tracking) -- all steps for step.
    max_err_late: Vec<f64>,
}

fn run_pd(cfg: &Config, pairs: &[(V2, V2)]) -> Run {
    let n = pairs.len();
    let mut env = CpuEnv::new(cfg, n).unwrap();
    let starts: Vec<[f64; 2]> = pairs.iter().map(|(s, _)| [s.x, s.y]).collect();
    let targets: Vec<[f64; 2]> = pairs.iter().map(|(_, t)| [t.x, t.y]).collect();
    env.reset_to(&starts, &targets).unwrap();
    let prm = *env.params();
    let mut ctl = PdController::new(&cfg.control, env.states());
    let steps = cfg.task.episode_steps as usize;
    let tail_from = steps - steps / 10;
    let late_from = (cfg.control.reference_time / prm.dt).ceil() as usize + 1;
    let mut sum_all = vec![0.0; n];
    let mut sum_tail = vec![0.0; n];
    let mut max_late = vec![0.0f64; n];
    for k in 1..=steps {
        let t = ctl.tensions(env.states(), &prm);
        let out = env.step(Input::Tensions(&t)).unwrap();
        assert_eq!(out.invalid_actions(), 0);
        for i in 0..n {
            let e = out.error[i] as f64;
            assert!(e.is_finite());
            sum_all[i] += e;
            if k > tail_from {
                sum_tail[i] += e;
            }
            if k >= late_from {
                max_late[i] = max_late[i].max(e);
            }
        }
        if k < steps {
            assert!(out.flags.iter().all(|&f| f == 0), "no episode may end before step {steps}");
        }
    }
    Run {
        final_err: sum_tail.iter().map(|s| s / (steps - tail_from) as f64).collect(),
        mean_err: sum_all.iter().map(|s| s / steps as f64).collect(),
        max_err_late: max_late,
    }
}

#[test]
fn gains_follow_the_config() {
    let g = PdGains::from_config(&ControlConfig::default());
    assert_eq!(g, PdGains { kp: 64.0, kd: 16.0 });
    let g = PdGains::new(3.0, 0.5);
    assert_eq!(g, PdGains { kp: 9.0, kd: 3.0 });
}

#[test]
fn at_rest_on_a_holdable_target_gives_the_static_tensions() {
    let prm = prm();
    let ctrl = ControlConfig::default();
    for p in [V2::new(0.5, 0.1), V2::new(0.1, 0.0), V2::new(0.9, -0.29)] {
        let t = pd_tensions(p, V2::zeros(), p, p, 0.0, &prm, &ctrl);
        let s = static_tensions(p, &prm).unwrap();
        assert!((t[0] - s[0]).abs() < 1e-12 && (t[1] - s[1]).abs() < 1e-12, "{t:?} vs {s:?}");
        // The required force is exactly produced: zero acceleration.
        assert!(dynamics::acceleration(p, t, &prm).norm() < 1e-12);
    }
}

#[test]
fn quintic_reference_endpoints_and_derivatives() {
    let start = V2::new(0.1, -0.2);
    let target = V2::new(0.8, 0.25);
    let t_ref = 1.3;
    let (p0, v0, a0) = quintic_reference(start, target, 0.0, t_ref);
    let (p1, v1, a1) = quintic_reference(start, target, t_ref, t_ref);
    assert!((p0 - start).norm() < 1e-15 && v0.norm() < 1e-15 && a0.norm() < 1e-15);
    assert!((p1 - target).norm() < 1e-15 && v1.norm() < 1e-12 && a1.norm() < 1e-12);
    // Outside [0, T]: the start before, the target after, at rest.
    assert_eq!(quintic_reference(start, target, -1.0, t_ref), (start, V2::zeros(), V2::zeros()));
    assert_eq!(quintic_reference(start, target, 5.0, t_ref), (target, V2::zeros(), V2::zeros()));
    // Midpoint is halfway, with the peak velocity 15/8 d/T and zero acceleration.
    let (pm, vm, am) = quintic_reference(start, target, 0.5 * t_ref, t_ref);
    assert!((pm - (start + target) * 0.5).norm() < 1e-15);
    assert!((vm - (target - start) * (15.0 / 8.0 / t_ref)).norm() < 1e-12);
    assert!(am.norm() < 1e-12);
    // v and a are the derivatives of p (central differences).
    let h = 1e-5;
    for k in 1..50 {
        let t = t_ref * k as f64 / 50.0;
        let (_, v, a) = quintic_reference(start, target, t, t_ref);
        let (pp, vp, _) = quintic_reference(start, target, t + h, t_ref);
        let (pn, vn, _) = quintic_reference(start, target, t - h, t_ref);
        assert!(((pp - pn) / (2.0 * h) - v).norm() < 1e-8, "velocity at t = {t}");
        assert!(((vp - vn) / (2.0 * h) - a).norm() < 1e-7, "acceleration at t = {t}");
    }
    // The config switch picks it.
    let ctrl = ControlConfig { reference: Reference::Quintic, reference_time: t_ref, ..Default::default() };
    assert_eq!(reference(start, target, 0.4, &ctrl), quintic_reference(start, target, 0.4, t_ref));
    let step = ControlConfig::default();
    assert_eq!(reference(start, target, 0.4, &step), (target, V2::zeros(), V2::zeros()));
}

/// KKT conditions of min |M t - f|^2 on the box: with g = M^T (M t - f), g_i = 0 where the bound is
/// inactive, g_i >= 0 at t_i = 0, g_i <= 0 at t_i = t_hi. Sufficient for the global optimum (convex).
fn assert_kkt(e: [V2; 2], f: V2, t_hi: f64, t: [f64; 2], what: &str) {
    let r = e[0] * t[0] + e[1] * t[1] - f;
    let scale = (e[0].norm() + e[1].norm()) * (f.norm() + t_hi * (e[0].norm() + e[1].norm())) + 1e-300;
    let tol = 1e-9 * scale;
    for i in 0..2 {
        assert!(t[i] >= 0.0 && t[i] <= t_hi, "{what}: t = {t:?} outside [0, {t_hi}]");
        let g = e[i].dot(&r);
        if t[i] == 0.0 {
            assert!(g >= -tol, "{what}: at t{i} = 0 the gradient {g} must be >= 0 (t = {t:?})");
        } else if t[i] == t_hi {
            assert!(g <= tol, "{what}: at t{i} = t_hi the gradient {g} must be <= 0 (t = {t:?})");
        } else {
            assert!(g.abs() <= tol, "{what}: interior t{i} with gradient {g} (t = {t:?})");
        }
    }
}

/// min over the (n x n) grid of [0, t_hi]^2 of |M t - f|.
fn brute_force(e: [V2; 2], f: V2, t_hi: f64, n: usize) -> f64 {
    let h = t_hi / (n - 1) as f64;
    let mut best = f64::INFINITY;
    for i in 0..n {
        let r0 = e[0] * (i as f64 * h) - f;
        for j in 0..n {
            let t2 = j as f64 * h;
            let rx = r0.x + e[1].x * t2;
            let ry = r0.y + e[1].y * t2;
            let r = rx * rx + ry * ry;
            if r < best {
                best = r;
            }
        }
    }
    best.sqrt()
}

#[test]
fn box_lsq_matches_brute_force_and_kkt() {
    let prm = prm();
    let t_hi = prm.t_hi;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut cases: Vec<([V2; 2], V2, &str)> = Vec::new();
    let unit = |a: f64| V2::new(a.cos(), a.sin());
    for _ in 0..60 {
        // Cable directions of a random position (from the anchor line x = 0 out to the walls).
        let x: f64 = if rng.random::<f64>() < 0.3 { rng.random_range(1e-6..0.02) } else { rng.random_range(0.005..1.5) };
        let p = V2::new(x, rng.random_range(-0.6..0.6));
        let e = cable_units(p, &prm);
        // Required forces: gravity plus PD demands from tiny to far out of reach, any direction.
        let mag = 10f64.powf(rng.random_range(-2.0..2.5));
        let f = -prm.mass * prm.gravity + unit(rng.random_range(0.0..std::f64::consts::TAU)) * mag;
        cases.push((e, f, "cable geometry"));
    }
    for _ in 0..40 {
        // Arbitrary vectors (not unit), any force.
        let e = [unit(rng.random_range(0.0..6.3)) * rng.random_range(0.1..3.0), unit(rng.random_range(0.0..6.3)) * rng.random_range(0.1..3.0)];
        let f = unit(rng.random_range(0.0..6.3)) * rng.random_range(0.0..80.0);
        cases.push((e, f, "random vectors"));
    }
    for _ in 0..30 {
        // Near-singular and singular: parallel and antiparallel cables.
        let a = rng.random_range(0.0..6.3);
        let eps = [0.0, 1e-15, 1e-12, 1e-9, 1e-6][rng.random_range(0..5)];
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let e = [unit(a), unit(a + eps) * sign];
        let f = unit(rng.random_range(0.0..6.3)) * rng.random_range(0.0..50.0);
        cases.push((e, f, "near-singular"));
    }
    // Feasible interior, exactly: t* in the box.
    for _ in 0..20 {
        let e = cable_units(V2::new(rng.random_range(0.05..1.0), rng.random_range(-0.3..0.3)), &prm);
        let t = [rng.random_range(0.0..t_hi), rng.random_range(0.0..t_hi)];
        cases.push((e, e[0] * t[0] + e[1] * t[1], "feasible"));
    }
    // Degenerate: a zero cable (mass on the anchor), both zero, zero force.
    cases.push(([V2::zeros(), unit(0.3)], V2::new(-3.0, 2.0), "zero cable"));
    cases.push(([unit(2.0), V2::zeros()], V2::new(4.0, 9.0), "zero cable"));
    cases.push(([V2::zeros(), V2::zeros()], V2::new(4.0, 9.0), "zero cables"));
    cases.push(([unit(1.0), unit(2.0)], V2::zeros(), "zero force"));

    let n = 2001;
    let h = t_hi / (n - 1) as f64;
    let mut worse_clamped = 0;
    for (k, (e, f, what)) in cases.iter().enumerate() {
        let what = format!("case {k} ({what}): e = {e:?}, f = {f:?}");
        let t = box_lsq_tensions(*e, *f, t_hi);
        assert_kkt(*e, *f, t_hi, t, &what);
        let res = residual_sq(*e, t, *f).sqrt();
        let grid = brute_force(*e, *f, t_hi, n);
        // Nothing on the grid beats the exact optimum; the grid is at most half a step away.
        assert!(res <= grid + 1e-9 * (1.0 + f.norm()), "{what}: residual {res} but the grid reaches {grid}");
        let slack = (e[0].norm() + e[1].norm()) * h / 2.0 + 1e-9;
        assert!(grid - res <= slack, "{what}: grid {grid} vs exact {res}, beyond the grid step");
        // Naive clamping is never better, and is worse somewhere.
        let c = clamped_tensions(*e, *f, t_hi);
        let rc = residual_sq(*e, c, *f).sqrt();
        assert!(rc >= res - 1e-9 * (1.0 + f.norm()), "{what}: clamping beat the exact solution");
        if rc > res + 1e-6 {
            worse_clamped += 1;
        }
    }
    assert!(worse_clamped > 10, "naive clamping should lose on infeasible demands ({worse_clamped} cases)");
    // Non-finite demands give zero tension rather than NaN.
    assert_eq!(box_lsq_tensions([unit(1.0), unit(2.0)], V2::new(f64::NAN, 1.0), t_hi), [0.0, 0.0]);
}

#[test]
fn unholdable_targets_are_reported() {
    let prm = prm();
    assert_eq!(prm.t_hi, 20.0, "default mapping: tensions up to 2 t_max = 20 N");
    // On y = 0 the boundary is t = m g L / (2 x) = t_hi: x* = 0.3 / sqrt((2 t_hi / (m g))^2 - 1).
    let ratio = 2.0 * prm.t_hi / (prm.mass * prm.gravity.x);
    let x_star = 0.3 / (ratio * ratio - 1.0).sqrt();
    assert!((x_star - 0.0371).abs() < 5e-4, "x* = {x_star}");
    let line: Vec<V2> = (0..=1000).map(|k| V2::new(k as f64 * 1e-4, 0.0)).collect(); // x in [0, 0.1]
    let (yes, no) = classify_targets(&line, &prm, 0.0);
    assert_eq!(yes.len() + no.len(), line.len());
    for &i in &no {
        assert!(line[i].x < x_star + 1e-9, "x = {} reported unholdable", line[i].x);
    }
    for &i in &yes {
        assert!(line[i].x > x_star - 1e-9, "x = {} reported holdable", line[i].x);
    }
    assert!(no.contains(&0), "x = 0 (M singular) must be unholdable");
    assert!(no.len() > 360 && no.len() < 380, "{} unholdable on [0, 0.1]", no.len());

    // Fraction of the paper's box (cell midpoints of a fine grid): about 2.4 % (NOTES.md).
    let (nx, ny) = (2000, 1200);
    let grid: Vec<V2> = (0..nx)
        .flat_map(|i| (0..ny).map(move |j| V2::new((i as f64 + 0.5) / nx as f64, -0.3 + 0.6 * (j as f64 + 0.5) / ny as f64)))
        .collect();
    let (_, no) = classify_targets(&grid, &prm, 0.0);
    let frac = no.len() as f64 / grid.len() as f64;
    println!("unholdable fraction of the paper's box: {:.3} %", 100.0 * frac);
    assert!((frac - 0.024).abs() < 0.002, "unholdable fraction {frac}");
    // Every unholdable cell is near the anchor line: none beyond x = 0.1.
    assert!(no.iter().all(|&i| grid[i].x < 0.1));
    // A margin only shrinks the holdable set.
    let (_, no10) = classify_targets(&grid, &prm, 0.1);
    assert!(no10.len() > no.len());
    // And the half mapping (t_hi = 10 N) loses more.
    let mut half = cfg();
    half.robot.tension_mapping = cspr::config::TensionMapping::Half;
    let (_, no_half) = classify_targets(&grid, &Params::from_config(&half), 0.0);
    assert!(no_half.len() > no.len());
}

/// Random pairs of the paper's box, plus the four corner starts towards holdable random targets.
fn holdable_pairs(prm: &Params, margin: f64) -> Vec<(V2, V2)> {
    let mut out: Vec<(V2, V2)> = pairs(200, prm).into_iter().filter(|(_, t)| holdable(*t, prm, margin)).collect();
    let b = prm.start_box;
    let corners = [V2::new(b.x[0], b.y[0]), V2::new(b.x[0], b.y[1]), V2::new(b.x[1], b.y[0]), V2::new(b.x[1], b.y[1])];
    let targets: Vec<V2> = out.iter().take(40).map(|(_, t)| *t).collect();
    for c in corners {
        for t in &targets {
            out.push((c, *t));
        }
    }
    out
}

#[test]
fn pd_reaches_every_holdable_target_under_1mm() {
    let cfg = cfg();
    let prm = Params::from_config(&cfg);
    let pairs = holdable_pairs(&prm, 0.1);
    assert!(pairs.len() > 300);
    let run = run_pd(&cfg, &pairs);
    for (i, e) in run.final_err.iter().enumerate() {
        assert!(*e < 1e-3, "pair {i} {:?}: final error {e} m", pairs[i]);
    }
}

#[test]
fn pd_with_quintic_reference_reaches_and_tracks() {
    let mut cfg = cfg();
    cfg.control.reference = Reference::Quintic;
    cfg.control.reference_time = 1.0;
    let prm = Params::from_config(&cfg);
    let pairs = holdable_pairs(&prm, 0.1);
    let run = run_pd(&cfg, &pairs);
    let step = run_pd(&Config::default(), &pairs);
    for (i, e) in run.final_err.iter().enumerate() {
        assert!(*e < 1e-3, "pair {i} {:?}: final error {e} m", pairs[i]);
    }
    // After the reference has arrived the error stays small (it tracked instead of lagging).
    let worst_late = run.max_err_late.iter().cloned().fold(0.0, f64::max);
    let mean_q: f64 = run.mean_err.iter().sum::<f64>() / pairs.len() as f64;
    let mean_s: f64 = step.mean_err.iter().sum::<f64>() / pairs.len() as f64;
    println!("quintic: worst error after T = {worst_late:.2e} m, mean episode error {mean_q:.2e} m (step: {mean_s:.2e} m)");
    assert!(worst_late < 0.01, "worst error after the reference arrived: {worst_late}");
}

#[test]
fn controller_figures_on_200_random_pairs() {
    let cfg = cfg();
    let prm = Params::from_config(&cfg);
    assert_eq!((cfg.control.omega_n, cfg.control.zeta, cfg.control.reference), (8.0, 1.0, Reference::Step));
    assert_eq!((prm.dt, prm.t_hi, prm.episode_steps), (0.005, 20.0, 4000));
    let pairs = pairs(200, &prm);
    let targets: Vec<V2> = pairs.iter().map(|(_, t)| *t).collect();
    let (yes, no) = classify_targets(&targets, &prm, cfg.eval.hold_margin);
    let run = run_pd(&cfg, &pairs);
    let reached = |idx: &[usize]| idx.iter().filter(|&&i| run.final_err[i] < 0.01).count();
    let mean = |v: &[f64], idx: &[usize]| idx.iter().map(|&i| v[i]).sum::<f64>() / idx.len().max(1) as f64;
    let all: Vec<usize> = (0..pairs.len()).collect();
    println!(
        "PD on 200 pairs: holdable {}/{}; reached (< 1 cm) {}/200 (holdable {}/{}, unholdable {}/{}); \
         mean final error {:.3} mm (holdable {:.2e} mm, unholdable {:.2} mm); mean error over the episode {:.2} mm",
        yes.len(),
        pairs.len(),
        reached(&all),
        reached(&yes),
        yes.len(),
        reached(&no),
        no.len(),
        1e3 * mean(&run.final_err, &all),
        1e3 * mean(&run.final_err, &yes),
        1e3 * mean(&run.final_err, &no),
        1e3 * mean(&run.mean_err, &all),
    );
    for &i in &no {
        println!("  unholdable target {:?}: final error {:.2} mm", pairs[i].1, 1e3 * run.final_err[i]);
    }
    // Close to the peers' figures: 194/200 holdable, all reached, 0.44 mm, 6.1 mm.
    assert!((188..=199).contains(&yes.len()), "holdable {}", yes.len());
    assert_eq!(reached(&yes), yes.len(), "every holdable target is reached");
    assert!(mean(&run.final_err, &yes) < 1e-6, "holdable targets converge exactly");
    assert!(mean(&run.final_err, &all) < 2e-3);
    let episode = mean(&run.mean_err, &all);
    assert!(episode > 3e-3 && episode < 1e-2, "mean episode error {episode}");
}

#[test]
fn controller_keeps_episode_starts_across_auto_resets() {
    let mut cfg = cfg();
    cfg.task.episode_steps = 30;
    cfg.control.reference = Reference::Quintic;
    let n = 5;
    let mut env = CpuEnv::new(&cfg, n).unwrap();
    env.reset(99).unwrap();
    let prm = *env.params();
    let mut ctl = PdController::new(&cfg.control, env.states());
    for k in 1..=75u32 {
        let before: Vec<_> = env.states().to_vec();
        let t = ctl.tensions(env.states(), &prm);
        let episode = (k - 1) / 30;
        for i in 0..n {
            let (start, _) = rng::sample_pair(99, i as u32, episode, &prm);
            let start = dynamics::apply_walls(start, V2::zeros(), &prm.walls).0;
            assert_eq!(ctl.starts()[i], start, "step {k} env {i}");
            let want = pd_tensions_state(&before[i], start, &prm, &cfg.control);
            assert_eq!([t[2 * i], t[2 * i + 1]], [want[0] as f32, want[1] as f32]);
        }
        env.step(Input::Tensions(&t)).unwrap();
    }
}

/// The gain search keeps only the points that keep the precision and picks the lowest mean error
/// among them, per reference; faster gains than the default's get there sooner.
#[test]
fn pd_tuning_finds_faster_gains_and_keeps_the_precision() {
    use cspr::eval::EvalSet;
    use cspr::tune::{best, evaluate_pd, sweep, PdGrid};
    let mut cfg = Config::default();
    cfg.task.episode_steps = 600; // 3 s: long enough to settle
    let set = EvalSet::from_config(&cfg, 24, 4242);
    let backend = cspr::config::Backend::Cpu;
    let baseline = evaluate_pd(&cfg, &cfg.control, &set, backend).unwrap();
    let grid = PdGrid { omega_n: vec![2.0, 8.0, 12.0], zeta: vec![0.8, 1.0], references: vec![Reference::Step], reference_time: vec![1.0] };
    let points = sweep(&cfg, &grid, &set, backend, 2, &baseline).unwrap();
    assert_eq!(points.len(), 6);
    let b = best(&points);
    assert_eq!(b.len(), 1, "one best for the step reference");
    let (ctrl, p) = &b[0];
    assert!(p.kept);
    for q in points.iter().filter(|q| q.kept) {
        assert!(p.mean_error <= q.mean_error, "the best has the lowest mean error among the kept points");
    }
    // omega_n = 2 is too slow to settle in 3 s: not kept.
    assert!(points.iter().filter(|q| q.omega_n == 2.0).all(|q| !q.kept));
    assert!(ctrl.omega_n >= 8.0 && p.mean_error <= baseline.all.mean_error);
}

/// On a rigid platform the gain search's bar reads the pose success (position and orientation):
/// a point whose positions all arrive but whose orientations do not is not kept.
#[test]
fn pd_tuning_on_a_platform_needs_the_orientation_too() {
    use cspr::eval::EvalSet;
    use cspr::tune::{evaluate_pd, PrecisionBar};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/platform-kntu-planar.toml");
    let mut cfg = Config::from_file(&path).unwrap();
    cfg.task.episode_steps = 1000;
    let set = EvalSet::from_config(&cfg, 6, 4242);
    let report = evaluate_pd(&cfg, &cfg.control, &set, cspr::config::Backend::Cpu).unwrap();
    let pose = report.pose.as_ref().expect("a platform's report has its pose figures");
    assert_eq!((report.holdable.success_rate, pose.holdable.success_rate), (1.0, 1.0), "the PD reaches these poses");
    let bar = PrecisionBar::for_config(&cfg, &report);
    assert!(bar.keeps(&report));
    let mut off = report.clone();
    off.pose.as_mut().unwrap().holdable.success_rate = 0.5;
    assert_eq!(off.holdable.success_rate, 1.0, "the positions still arrive");
    assert!(!bar.keeps(&off), "orientations that miss must drop the point");
}
