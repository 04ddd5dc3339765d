//! Properties of the CPU reference physics (src/env/dynamics.rs, rng.rs, cpu.rs), each of which a
//! wrong equation would break: free fall, statics, energy, integrator order, walls, resets,
//! rewards, truncation and snapshots.
use cspr::config::{ActionMode, Box2, Config, Integrator, Reward, Workspace};
use cspr::env::dynamics::{self, EnvState, Params, V2};
use cspr::env::{action, rng, BatchedEnv, CpuEnv, EnvSnapshot, Input, StepOutput, OBS_DIM};
use cspr::env::{FLAG_INVALID_ACTION, FLAG_TERMINATED, FLAG_TRUNCATED};
use nalgebra::{Matrix2, SymmetricEigen};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn prm_with(f: impl FnOnce(&mut Config)) -> Params {
    let mut cfg = Config::default();
    f(&mut cfg);
    Params::from_config(&cfg)
}

fn rest(p: V2, prm: &Params) -> EnvState {
    EnvState { p, v: V2::zeros(), a: prm.gravity, target: p, step: 0, episode: 0 }
}

// ---------------------------------------------------------------- free fall and statics

#[test]
fn zero_tension_is_exact_free_fall() {
    let huge = Box2::xy([-1e9, 1e9], [-1e9, 1e9]);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for integrator in [Integrator::Rk4, Integrator::Euler] {
        let prm = prm_with(|c| {
            c.task.walls = huge;
            c.task.integrator = integrator;
        });
        for _ in 0..10 {
            let p0 = V2::new(rng.random_range(0.0..1.0), rng.random_range(-0.3..0.3));
            let v0 = V2::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
            let mut s = EnvState { v: v0, ..rest(p0, &prm) };
            for k in 1..=4000u32 {
                let r = dynamics::step_tensions(&mut s, [0.0, 0.0], &prm);
                assert!(!r.invalid_action && !r.terminated);
                let t = k as f64 * prm.dt;
                let p = p0 + v0 * t + prm.gravity * (0.5 * t * t);
                let v = v0 + prm.gravity * t;
                let scale = p0.norm() + v0.norm() * t + prm.gravity.norm() * 0.5 * t * t;
                assert!((s.p - p).norm() <= 1e-12 * scale, "{integrator:?} step {k}: {} vs {p}", s.p);
                assert!((s.v - v).norm() <= 1e-12 * (v0.norm() + prm.gravity.norm() * t), "{integrator:?} step {k}");
                assert_eq!(s.a, prm.gravity);
            }
        }
    }
}

#[test]
fn static_tensions_match_the_formula_and_hold_the_mass() {
    let prm0 = prm_with(|_| {});
    let (b1, b2) = (prm0.anchors[0].y, prm0.anchors[1].y);
    let d = b2 - b1;
    let g = prm0.gravity.x;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut held = 0;
    for _ in 0..400 {
        let p = V2::new(rng.random_range(0.005..1.5), rng.random_range(-0.6..0.6));
        let l1 = (p - prm0.anchors[0]).norm();
        let l2 = (p - prm0.anchors[1]).norm();
        let want = [prm0.mass * g * l1 * (b2 - p.y) / (d * p.x), prm0.mass * g * l2 * (p.y - b1) / (d * p.x)];
        let t = dynamics::static_tensions(p, &prm0).expect("regular away from x = 0");
        for i in 0..2 {
            assert!((t[i] - want[i]).abs() <= 1e-12 * (1.0 + want[i].abs()), "p = {p}: {t:?} vs {want:?}");
        }
        assert!(dynamics::acceleration(p, t, &prm0).norm() < 1e-12, "p = {p}");
        let inside = p.y >= b1 && p.y <= b2;
        assert_eq!(t[0] >= 0.0 && t[1] >= 0.0, inside, "p = {p}: tensions {t:?}");
        if !dynamics::holdable(p, &prm0, 0.0) {
            continue;
        }
        held += 1;
        for integrator in [Integrator::Rk4, Integrator::Euler] {
            let prm = Params { integrator, ..prm0 };
            let mut s = rest(p, &prm);
            for _ in 0..4000 {
                dynamics::step_tensions(&mut s, t, &prm);
            }
            assert!((s.p - p).norm() < 1e-9, "{integrator:?}: held at {p}, drifted to {}", s.p);
            assert!(s.v.norm() < 1e-9 && s.a.norm() < 1e-9, "{integrator:?} at {p}: v {} a {}", s.v, s.a);
        }
    }
    assert!(held > 100, "{held} holdable points sampled");
    // At the NOTES.md reference points.
    let t = dynamics::static_tensions(V2::new(0.5, 0.0), &prm0).unwrap();
    assert!((t[0] - 2.86).abs() < 0.005 && (t[1] - t[0]).abs() < 1e-12, "{t:?}");
    let t = dynamics::static_tensions(V2::new(0.1, 0.0), &prm0).unwrap();
    assert!((t[0] - 7.76).abs() < 0.005, "{t:?}");
    assert!(dynamics::static_tensions(V2::new(0.0, 0.1), &prm0).is_none(), "M is singular on x = 0");
}

// ---------------------------------------------------------------- energy and order

/// Linearization at the equilibrium of constant tensions t: a = -K (p - p_eq), K = -da/dp
/// (symmetric: the system is conservative). Returns (omega_j, mode_j).
fn modes(p_eq: V2, t: [f64; 2], prm: &Params) -> [(f64, V2); 2] {
    let h = 1e-6;
    let mut j = Matrix2::zeros();
    for c in 0..2 {
        let mut dp = V2::zeros();
        dp[c] = h;
        let col = (dynamics::acceleration(p_eq + dp, t, prm) - dynamics::acceleration(p_eq - dp, t, prm)) / (2.0 * h);
        j.set_column(c, &col);
    }
    let k = -(j + j.transpose()) * 0.5;
    assert!((j + k).norm() < 1e-6 * k.norm(), "da/dp must be symmetric (conservative): {j}");
    let eig = SymmetricEigen::new(k);
    [0, 1].map(|i| {
        assert!(eig.eigenvalues[i] > 0.0, "equilibrium must be stable: {}", eig.eigenvalues);
        (eig.eigenvalues[i].sqrt(), V2::from(eig.eigenvectors.column(i).into_owned()))
    })
}

#[test]
fn rk4_conserves_energy_under_constant_tension() {
    let prm = prm_with(|c| c.task.integrator = Integrator::Rk4);
    for (p_eq, offset, v0) in [
        (V2::new(0.5, 0.0), V2::new(0.05, 0.08), V2::new(0.2, -0.3)),
        (V2::new(0.2, -0.2), V2::new(-0.03, 0.05), V2::new(0.0, 0.2)),
        (V2::new(0.9, 0.25), V2::new(0.05, -0.1), V2::new(-0.2, 0.0)),
        (V2::new(0.1, 0.1), V2::new(0.01, 0.02), V2::new(0.05, 0.0)),
    ] {
        let t = dynamics::static_tensions(p_eq, &prm).unwrap();
        let mut s = EnvState { v: v0, ..rest(p_eq + offset, &prm) };
        let e0 = dynamics::energy(s.p, s.v, t, &prm);
        let mut drift = 0.0f64;
        for _ in 0..4000 {
            dynamics::step_tensions(&mut s, t, &prm);
            let w = prm.walls;
            assert!(s.p.x > w.x[0] && s.p.x < w.x[1] && s.p.y > w.y[0] && s.p.y < w.y[1], "touched a wall at {}", s.p);
            drift = drift.max((dynamics::energy(s.p, s.v, t, &prm) - e0).abs());
        }
        println!("RK4 energy drift over 20 s around ({:.2}, {:.2}): {drift:.2e} J", p_eq.x, p_eq.y);
        assert!(drift < 1e-8, "RK4 energy drift {drift} J around {p_eq}");
    }
}

#[test]
fn euler_energy_grows_as_predicted() {
    let n = 4000usize;
    for p_eq in [V2::new(0.5, 0.0), V2::new(0.3, 0.15)] {
        for dt in [0.005, 0.01] {
            let prm = prm_with(|c| {
                c.task.integrator = Integrator::Euler;
                c.task.dt = dt;
            });
            let t = dynamics::static_tensions(p_eq, &prm).unwrap();
            let e_eq = dynamics::energy(p_eq, V2::zeros(), t, &prm);
            for (omega, mode) in modes(p_eq, t, &prm) {
                // Small swing along one mode (linear regime), started at rest.
                let amp = 1e-3;
                let period_steps = (2.0 * std::f64::consts::PI / omega / dt).round() as usize;
                // The RK4 period agrees with the linearization: count crossings of the mode coordinate.
                let rk = Params { integrator: Integrator::Rk4, ..prm };
                let mut s = rest(p_eq + mode * amp, &rk);
                let mut crossings = Vec::new();
                let mut prev = amp;
                for k in 1..=n {
                    dynamics::step_tensions(&mut s, t, &rk);
                    let q = (s.p - p_eq).dot(&mode);
                    if prev > 0.0 && q <= 0.0 {
                        crossings.push(k as f64 - q / (q - prev)); // linear interpolation
                    }
                    prev = q;
                }
                let measured = (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64 * dt;
                let omega_measured = 2.0 * std::f64::consts::PI / measured;
                assert!((omega_measured / omega - 1.0).abs() < 0.01, "omega {omega} vs period-measured {omega_measured}");
                assert!(omega > 1.5 && omega < 10.0, "omega = {omega}");

                // Euler: oscillation energy averaged over the first and the last period.
                let mut s = rest(p_eq + mode * amp, &prm);
                let mut e_osc = Vec::with_capacity(n + 1);
                e_osc.push(dynamics::energy(s.p, s.v, t, &prm) - e_eq);
                for _ in 0..n {
                    dynamics::step_tensions(&mut s, t, &prm);
                    e_osc.push(dynamics::energy(s.p, s.v, t, &prm) - e_eq);
                }
                let m = period_steps;
                let first: f64 = e_osc[..m].iter().sum::<f64>() / m as f64;
                let last: f64 = e_osc[n + 1 - m..].iter().sum::<f64>() / m as f64;
                let growth = last / first;
                let h = omega * dt;
                let steps_between = (n + 1 - m) as f64; // distance between the window centres
                let predicted = (steps_between * h * h / 2.0).exp();
                println!(
                    "Euler dt {dt} at ({:.2}, {:.2}): omega {omega:.3} rad/s (period-measured {omega_measured:.3}), \
                     energy growth {growth:.3}, predicted exp(N h^2/2) = {predicted:.3}",
                    p_eq.x, p_eq.y
                );
                assert!(predicted > 1.2, "the test must see real growth");
                // Measured within 0.5 %; (1 + h^2/2)^N differs from exp(N h^2/2) by N h^4/8 < 0.5 % here.
                assert!((growth / predicted - 1.0).abs() < 0.05, "growth {growth} vs predicted {predicted}");
            }
        }
    }
}

#[test]
fn rk4_is_fourth_order_and_euler_first_order() {
    let prm0 = prm_with(|_| {});
    let p_eq = V2::new(0.5, 0.05);
    let t = dynamics::static_tensions(p_eq, &prm0).unwrap();
    let (p0, v0) = (p_eq + V2::new(0.06, -0.1), V2::new(0.3, 0.4));
    let horizon = 2.0;
    let run = |integrator, dt: f64| {
        let prm = Params { integrator, dt, ..prm0 };
        let steps = (horizon / dt).round() as usize;
        assert!((steps as f64 * dt - horizon).abs() < 1e-12);
        let (mut p, mut v) = (p0, v0);
        for _ in 0..steps {
            (p, v) = dynamics::integrate(p, v, t, &prm);
            assert!(!dynamics::outside(p, &prm.walls));
        }
        (p, v)
    };
    let (p_ref, v_ref) = run(Integrator::Rk4, 1e-4);
    let err = |integrator, dt| {
        let (p, v) = run(integrator, dt);
        (p - p_ref).norm() + 0.1 * (v - v_ref).norm()
    };
    let rk = [err(Integrator::Rk4, 0.01), err(Integrator::Rk4, 0.005)];
    let eu = [err(Integrator::Euler, 0.01), err(Integrator::Euler, 0.005)];
    println!("RK4 errors {:.2e} {:.2e} ratio {:.2}; Euler errors {:.2e} {:.2e} ratio {:.2}", rk[0], rk[1], rk[0] / rk[1], eu[0], eu[1], eu[0] / eu[1]);
    assert!(rk[1] > 1e-12, "RK4 error {} is lost in rounding", rk[1]);
    let r = rk[0] / rk[1];
    assert!((12.0..=20.0).contains(&r), "RK4 halving ratio {r}");
    let r = eu[0] / eu[1];
    assert!((1.6..=2.4).contains(&r), "Euler halving ratio {r}");
}

// ---------------------------------------------------------------- walls and robustness

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

#[test]
fn walls_contain_any_state_under_any_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let specials = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 0.0, 1.0, -1.0];
    let n = 64;
    for workspace in [Workspace::Walls, Workspace::Terminate] {
        for action in [ActionMode::Absolute, ActionMode::Residual] {
            for integrator in [Integrator::Rk4, Integrator::Euler] {
                let mut cfg = Config::default();
                cfg.task.workspace = workspace;
                cfg.task.action = action;
                cfg.task.integrator = integrator;
                let mut env = CpuEnv::new(&cfg, n).unwrap();
                env.reset(11).unwrap();
                let walls = env.params().walls;
                let mut snap = env.snapshot().unwrap();
                for i in 0..n {
                    let big = |rng: &mut ChaCha8Rng| {
                        let m = 10f64.powf(rng.random_range(-3.0..30.0));
                        if rng.random::<bool>() { m } else { -m }
                    };
                    let state = &mut snap.state[i * 8..(i + 1) * 8];
                    state[0] = rng.random_range(-5.0..5.0);
                    state[1] = rng.random_range(-5.0..5.0);
                    state[2] = big(&mut rng);
                    state[3] = big(&mut rng);
                    if i % 8 == 0 {
                        state[0] = f64::NAN; // even a corrupt state recovers
                    }
                }
                env.restore(&snap).unwrap();
                for k in 0..50 {
                    let input: Vec<f32> = (0..2 * n)
                        .map(|_| if rng.random::<f64>() < 0.4 { specials[rng.random_range(0..specials.len())] } else { rng.random_range(-3.0..3.0) })
                        .collect();
                    let tensions = k % 2 == 1;
                    let out = if tensions {
                        env.step(Input::Tensions(&input)).unwrap()
                    } else {
                        env.step(Input::Actions(&input)).unwrap()
                    }
                    .clone();
                    let what = format!("{workspace:?} {action:?} {integrator:?} step {k}");
                    assert!(finite(&out.obs) && finite(&out.reward) && finite(&out.error), "{what}: non-finite output");
                    for i in 0..n {
                        let nan = input[2 * i].is_nan() || input[2 * i + 1].is_nan();
                        assert_eq!(out.flags[i] & FLAG_INVALID_ACTION != 0, nan, "{what} env {i}: input {:?}", &input[2 * i..2 * i + 2]);
                        if out.done(i) {
                            assert!(finite(&out.final_obs[i * OBS_DIM..(i + 1) * OBS_DIM]), "{what}: final_obs");
                        }
                    }
                    for s in env.states() {
                        assert!(!dynamics::outside(s.p, &walls), "{what}: p = {} outside the walls", s.p);
                        assert!(s.v.x.is_finite() && s.v.y.is_finite() && s.a.x.is_finite() && s.a.y.is_finite(), "{what}");
                    }
                }
            }
        }
    }
}

#[test]
fn f64_extremes_stay_finite() {
    let prm = prm_with(|_| {});
    for v in [1e300, -1e300, f64::MAX, f64::INFINITY, f64::NAN] {
        for p in [V2::new(0.5, 0.0), V2::new(-1e300, 1e300), V2::new(f64::NAN, 0.0)] {
            for t in [[0.0, 0.0], [f64::INFINITY, 1.0], [f64::NAN, f64::NAN], [1e300, -1e300]] {
                let mut s = EnvState { p, v: V2::new(v, -v), ..rest(V2::new(0.5, 0.0), &prm) };
                let r = dynamics::step_tensions(&mut s, t, &prm);
                assert_eq!(r.invalid_action, t.iter().any(|x| x.is_nan()));
                assert!(r.tension.iter().all(|x| (0.0..=prm.t_hi).contains(x)), "{:?}", r.tension);
                assert!(!dynamics::outside(s.p, &prm.walls), "p = {}", s.p);
                assert!(s.v.iter().chain(s.a.iter()).all(|x| x.is_finite()), "v {} a {}", s.v, s.a);
                assert!(r.reward.is_finite() && r.error.is_finite());
            }
        }
    }
    assert_eq!(dynamics::sanitize_action(f64::NAN), (0.0, true));
    assert_eq!(dynamics::sanitize_action(f64::INFINITY), (1.0, false));
    assert_eq!(dynamics::sanitize_action(-1e30), (-1.0, false));
}

// ---------------------------------------------------------------- resets

/// Kolmogorov-Smirnov distance of samples in [0, 1] from the uniform distribution.
fn ks_uniform(mut u: Vec<f64>) -> f64 {
    u.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = u.len() as f64;
    u.iter().enumerate().fold(0.0f64, |d, (i, &x)| d.max((i as f64 + 1.0) / n - x).max(x - i as f64 / n))
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

#[test]
fn resets_are_uniform_in_their_boxes() {
    let prm = prm_with(|c| {
        c.task.start_box = Box2::xy([0.0, 1.0], [-0.3, 0.3]);
        c.task.target_box = Box2::xy([0.2, 0.7], [-0.1, 0.25]);
    });
    let n = 100_000u32;
    // KS critical value at false-failure probability 1e-9 per axis: sqrt(ln(2 / 1e-9) / (2 n)).
    let crit = ((2.0f64 / 1e-9).ln() / (2.0 * n as f64)).sqrt();
    let over_envs: Vec<(V2, V2)> = (0..n).map(|i| rng::sample_pair(2024, i, 0, &prm)).collect();
    let over_episodes: Vec<(V2, V2)> = (0..n).map(|e| rng::sample_pair(2024, 3, e, &prm)).collect();
    for (name, draws) in [("across environments", &over_envs), ("across episodes", &over_episodes)] {
        let mut cols: Vec<Vec<f64>> = vec![Vec::new(); 4];
        for (s, t) in draws.iter() {
            for (c, (v, lo, hi)) in [
                (s.x, prm.start_box.x[0], prm.start_box.x[1]),
                (s.y, prm.start_box.y[0], prm.start_box.y[1]),
                (t.x, prm.target_box.x[0], prm.target_box.x[1]),
                (t.y, prm.target_box.y[0], prm.target_box.y[1]),
            ]
            .into_iter()
            .enumerate()
            {
                assert!(v >= lo && v < hi, "{name}: {v} outside [{lo}, {hi})");
                cols[c].push((v - lo) / (hi - lo));
            }
        }
        for (c, axis) in ["start x", "start y", "target x", "target y"].iter().enumerate() {
            let d = ks_uniform(cols[c].clone());
            assert!(d < crit, "{name}, {axis}: KS distance {d} >= {crit}");
        }
        // The four draws are independent of each other (|r| < 6 sigma).
        for (a, b) in [(0, 1), (0, 2), (1, 3), (2, 3), (0, 3)] {
            let r = correlation(&cols[a], &cols[b]);
            assert!(r.abs() < 6.0 / (n as f64).sqrt(), "{name}: correlation {r} between draws {a} and {b}");
        }
    }
    // And the KS test can fail: a skewed sample is caught.
    let skewed: Vec<f64> = (0..n).map(|i| rng::draw_unit(2024, i, 0, 0).powf(1.05)).collect();
    assert!(ks_uniform(skewed) > crit);
}

#[test]
fn resets_are_deterministic_and_distinct() {
    let cfg = Config::default();
    let n = 2000;
    let mut a = CpuEnv::new(&cfg, n).unwrap();
    let mut b = CpuEnv::new(&cfg, n).unwrap();
    let oa = a.reset(42).unwrap();
    assert_eq!(oa, a.reset(42).unwrap(), "same seed, same env");
    assert_eq!(oa, b.reset(42).unwrap(), "same seed, another env object");
    let oc = b.reset(43).unwrap();
    let prm = *a.params();
    let row = |o: &[f32], i: usize| o[i * OBS_DIM..(i + 1) * OBS_DIM].to_vec();
    let differing_seed = (0..n).filter(|&i| row(&oa, i) != row(&oc, i)).count();
    assert_eq!(differing_seed, n, "another seed gives other episodes");
    // Distinct across environments: no two starts or targets coincide.
    let mut keys: Vec<(u64, u64)> = a.states().iter().map(|s| (s.p.x.to_bits(), s.p.y.to_bits())).collect();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n, "starts repeat across environments");
    let mut keys: Vec<(u64, u64)> = a.states().iter().map(|s| (s.target.x.to_bits(), s.target.y.to_bits())).collect();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n, "targets repeat across environments");
    // The env's reset is the RNG's, at rest with a = g.
    for (i, s) in a.states().iter().enumerate() {
        assert_eq!(*s, rng::reset_state(42, i as u32, 0, &prm));
        assert_eq!((s.v, s.a, s.step, s.episode), (V2::zeros(), prm.gravity, 0, 0));
        assert_eq!(row(&oa, i), dynamics::observation(s.p, s.v, s.a, s.target, &prm).map(|x| x as f32).to_vec());
    }
    // Distinct across episodes of one environment; a pure function of (seed, env, episode).
    let mut keys: Vec<u64> = (0..1000).map(|e| rng::sample_pair(42, 7, e, &prm).0.x.to_bits()).collect();
    keys.sort();
    keys.dedup();
    assert!(keys.len() > 960, "episodes repeat their starts ({} distinct of 1000)", keys.len());
    for e in 0..100 {
        assert_eq!(rng::sample_pair(42, 7, e, &prm), rng::sample_pair(42, 7, e, &prm));
        assert_ne!(rng::sample_pair(42, 7, e, &prm), rng::sample_pair(42, 7, e + 1, &prm));
    }
    // Seeds differing only in the high word differ.
    assert_ne!(rng::sample_pair(1, 0, 0, &prm), rng::sample_pair(1 | (1 << 32), 0, 0, &prm));
}

// ---------------------------------------------------------------- rewards

#[test]
fn rewards_follow_the_formulas() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..1000 {
        let k: [f64; 4] = [0; 4].map(|_| rng.random_range(0.01..20.0));
        let eps = if rng.random::<f64>() < 0.1 { 0.0 } else { rng.random_range(0.0..3.0) };
        // With the distance penalty half the time: r - k_distance eps.
        let kd = if rng.random::<f64>() < 0.5 { 0.0 } else { rng.random_range(0.0..5.0) };
        let formulas = [(Reward::R1, -k[0] * eps), (Reward::R2, -k[1] * eps * eps), (Reward::R3, k[2] / (1.0 + k[3] * eps))];
        for (reward, want) in formulas {
            let want = want - kd * eps;
            let prm = prm_with(|c| {
                c.task.reward = reward;
                (c.task.k1, c.task.k2, c.task.k3, c.task.k4) = (k[0], k[1], k[2], k[3]);
                c.task.k_distance = kd;
            });
            let got = dynamics::reward(eps, &prm);
            assert!((got - want).abs() <= 1e-14 * (1.0 + want.abs()), "{reward:?} eps {eps} k {k:?}: {got} vs {want}");
        }
    }
    // Through the env: the reward of a step is the formula of its error, the error |p_d - p|.
    for reward in [Reward::R1, Reward::R2, Reward::R3] {
        let mut cfg = Config::default();
        cfg.task.reward = reward;
        let prm = Params::from_config(&cfg);
        let mut env = CpuEnv::new(&cfg, 16).unwrap();
        env.reset(8).unwrap();
        for _ in 0..20 {
            let before: Vec<EnvState> = env.states().to_vec();
            let act: Vec<f32> = (0..32).map(|_| rng.random_range(-1.0..1.0)).collect();
            let out = env.step(Input::Actions(&act)).unwrap().clone();
            for (i, s0) in before.iter().enumerate() {
                let mut s = *s0;
                let r = action::step(&mut s, [act[2 * i] as f64, act[2 * i + 1] as f64], &prm);
                assert_eq!(r.error, (s.target - s.p).norm());
                assert_eq!(r.reward, dynamics::reward(r.error, &prm));
                assert_eq!((out.reward[i], out.error[i]), (r.reward as f32, r.error as f32));
            }
        }
    }
}

// ---------------------------------------------------------------- truncation, termination, snapshots

#[test]
fn truncation_reports_the_final_observation_and_starts_the_next_episode() {
    let mut cfg = Config::default();
    cfg.task.episode_steps = 50;
    let n = 6;
    let seed = 77;
    let mut env = CpuEnv::new(&cfg, n).unwrap();
    env.reset(seed).unwrap();
    let prm = *env.params();
    let mut shadow: Vec<EnvState> = (0..n as u32).map(|i| rng::reset_state(seed, i, 0, &prm)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let obs32 = |s: &EnvState| dynamics::observation(s.p, s.v, s.a, s.target, &prm).map(|x| x as f32).to_vec();
    for k in 1..=120u32 {
        let act: Vec<f32> = (0..2 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let out = env.step(Input::Actions(&act)).unwrap().clone();
        for i in 0..n {
            let r = action::step(&mut shadow[i], [act[2 * i] as f64, act[2 * i + 1] as f64], &prm);
            let ends = k % 50 == 0;
            assert_eq!(r.truncated, ends);
            assert_eq!(out.flags[i], if ends { FLAG_TRUNCATED } else { 0 }, "step {k} env {i}");
            let row = |v: &[f32]| v[i * OBS_DIM..(i + 1) * OBS_DIM].to_vec();
            if ends {
                assert_eq!(row(&out.final_obs), obs32(&shadow[i]), "final_obs is the pre-reset observation");
                let next = rng::reset_state(seed, i as u32, k / 50, &prm);
                assert_eq!((next.v, next.a, next.step, next.episode), (V2::zeros(), prm.gravity, 0, k / 50));
                shadow[i] = next;
            }
            assert_eq!(row(&out.obs), obs32(&shadow[i]), "step {k} env {i}");
            assert_eq!(env.states()[i], shadow[i]);
        }
    }
    let snap = env.snapshot().unwrap();
    assert_eq!(snap.episode, vec![2; n]);
    assert_eq!(snap.step, vec![20; n]);
}

#[test]
fn leaving_the_box_terminates_with_the_penalty() {
    let mut cfg = Config::default();
    cfg.task.workspace = Workspace::Terminate;
    let mut env = CpuEnv::new(&cfg, 1).unwrap();
    env.reset_to(&[[1.0, 0.0]], &[[0.5, 0.0]]).unwrap();
    let prm = *env.params();
    // Zero tension: the mass falls through the bottom wall (x = 1.5) after about 0.32 s.
    let mut ended = None;
    for k in 1..=200u32 {
        let out = env.step(Input::Tensions(&[0.0, 0.0])).unwrap();
        if out.flags[0] != 0 {
            assert_eq!(out.flags[0], FLAG_TERMINATED);
            let e = out.error[0] as f64;
            let want = dynamics::reward(e, &prm) - prm.terminate_penalty;
            assert!((out.reward[0] as f64 - want).abs() < 1e-4, "{} vs {want}", out.reward[0]);
            assert_eq!(out.final_obs[0], prm.walls.x[1] as f32, "final position clamped onto the wall");
            ended = Some(k);
            break;
        }
    }
    let k = ended.expect("must terminate") as f64 * prm.dt;
    assert!((k - (2.0 * 0.5 / 9.81f64).sqrt()).abs() < 0.01, "fell for {k} s");
}

/// Every output bit, with `final_obs` only for the rows whose episode just ended (the other rows
/// are unspecified: they keep whatever an earlier episode end left there).
fn bits(o: &StepOutput) -> Vec<u32> {
    let f = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let ended: Vec<f32> = (0..o.flags.len())
        .filter(|&i| o.done(i))
        .flat_map(|i| o.final_obs[i * OBS_DIM..(i + 1) * OBS_DIM].to_vec())
        .collect();
    [f(&o.obs), f(&o.reward), o.flags.clone(), f(&o.error), f(&o.tension), f(&ended)].concat()
}

#[test]
fn snapshot_restore_is_exact() {
    let mut cfg = Config::default();
    cfg.task.episode_steps = 37; // so the replay crosses auto-resets
    let n = 8;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut env = CpuEnv::new(&cfg, n).unwrap();
    env.set_record_tension(true);
    env.reset(5).unwrap();
    for _ in 0..100 {
        let act: Vec<f32> = (0..2 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        env.step(Input::Actions(&act)).unwrap();
    }
    let snap: EnvSnapshot = env.snapshot().unwrap();
    let inputs: Vec<Vec<f32>> = (0..120).map(|_| (0..2 * n).map(|_| rng.random_range(-1.2..1.2)).collect()).collect();
    let play = |env: &mut CpuEnv| -> Vec<Vec<u32>> {
        inputs
            .iter()
            .enumerate()
            .map(|(k, a)| {
                let input = if k % 3 == 0 { Input::Tensions(a) } else { Input::Actions(a) };
                bits(env.step(input).unwrap())
            })
            .collect()
    };
    let first = play(&mut env);
    let end = env.snapshot().unwrap();
    env.restore(&snap).unwrap();
    assert_eq!(env.snapshot().unwrap(), snap, "snapshot of a restored env is the snapshot");
    assert_eq!(play(&mut env), first, "continuing after restore is bit-identical");
    assert_eq!(env.snapshot().unwrap(), end);
    // Into a fresh env (other seed, other state) as well.
    let mut fresh = CpuEnv::new(&cfg, n).unwrap();
    fresh.set_record_tension(true);
    fresh.reset(999).unwrap();
    fresh.restore(&snap).unwrap();
    assert_eq!(play(&mut fresh), first, "a fresh env restored from the snapshot replays bit for bit");
    // A snapshot of the wrong size is refused.
    let mut small = CpuEnv::new(&cfg, n - 1).unwrap();
    assert!(small.restore(&snap).is_err());
}

#[test]
fn free_workspace_ends_outside_its_box_on_the_real_state() {
    let mut cfg = Config::default();
    cfg.task.workspace = Workspace::Free;
    cfg.task.terminate_penalty = 0.0;
    let mut env = CpuEnv::new(&cfg, 1).unwrap();
    env.reset_to(&[[1.0, 0.0]], &[[0.5, 0.0]]).unwrap();
    let prm = *env.params();
    assert_eq!(prm.walls, cfg.task.free_box, "the free workspace's box");
    // Zero tension: free fall from x = 1 past the old walls (x = 1.5) to x = 3 after sqrt(4 / g) s.
    let mut ended = None;
    for k in 1..=400u32 {
        let out = env.step(Input::Tensions(&[0.0, 0.0])).unwrap();
        let x = out.obs[0];
        if out.flags[0] != 0 {
            assert_eq!(out.flags[0], FLAG_TERMINATED);
            let f = out.final_obs[0];
            assert!(f > 3.0 && f < 3.1, "final position is the real one, just outside the box: {f}");
            let want = dynamics::reward(out.error[0] as f64, &prm);
            assert!((out.reward[0] as f64 - want).abs() < 1e-6, "no penalty unless configured");
            ended = Some(k);
            break;
        }
        assert!(x <= 3.0, "inside until it terminates");
    }
    let t = ended.expect("must terminate") as f64 * prm.dt;
    assert!((t - (2.0 * 2.0 / 9.81f64).sqrt()).abs() < 0.01, "fell for {t} s");
}

#[test]
fn free_workspace_stays_finite_through_the_anchors_and_ends_on_a_finite_state() {
    let mut cfg = Config::default();
    cfg.task.workspace = Workspace::Free;
    let prm = Params::from_config(&cfg);
    let mut r = ChaCha8Rng::seed_from_u64(77);
    // Starts on and around the anchors (zero cable length), full tensions pulling them in.
    let mut terminated = 0;
    for trial in 0..400 {
        let a = prm.anchors[(trial / 2) % 2];
        let p = a + V2::new(r.random_range(-1e-6..1e-6), r.random_range(-1e-6..1e-6)) * (trial % 3) as f64;
        let mut s = EnvState { p, v: V2::new(r.random_range(-2.0..2.0), r.random_range(-2.0..2.0)), ..rest(p, &prm) };
        // Half the trials pull hard at random, half let the mass fall out of the box.
        let (lo, hi) = (-1.0, if trial % 2 == 0 { 1.0 } else { -0.7 });
        for _ in 0..2000 {
            let act = [r.random_range(lo..hi), r.random_range(lo..hi)];
            let before = s;
            let out = action::step(&mut s, act, &prm);
            let vals = [s.p.x, s.p.y, s.v.x, s.v.y, s.a.x, s.a.y, out.reward, out.error];
            assert!(vals.iter().all(|x| x.is_finite()), "non-finite after a step from {before:?}: {vals:?}");
            if out.terminated {
                terminated += 1;
                break;
            }
        }
    }
    assert!(terminated > 0, "some episodes leave the box");
    // A state that overflows ends the episode on the last finite one.
    let mut s = EnvState { v: V2::new(f64::MAX, 0.0), ..rest(V2::new(0.5, 0.0), &prm) };
    let keep = s;
    let out = dynamics::step_tensions(&mut s, [0.0, 0.0], &prm);
    assert!(out.terminated);
    assert_eq!((s.p, s.v), (keep.p, keep.v), "the last finite state is kept");
}

#[test]
fn the_rate_penalty_sees_the_tensions_of_the_step_before() {
    let prm = prm_with(|c| c.task.k_rate = 0.25);
    let mut r = ChaCha8Rng::seed_from_u64(31);
    let mut s = rest(V2::new(0.6, 0.1), &prm);
    // After a reset the acceleration is g: no tension before.
    assert_eq!(dynamics::previous_tensions(s.p, s.a, &prm), [0.0, 0.0]);
    let mut last = [0.0, 0.0];
    for _ in 0..200 {
        let t = [r.random_range(0.0..20.0), r.random_range(0.0..20.0)];
        let before = s;
        let out = dynamics::step_tensions(&mut s, t, &prm);
        // The state's acceleration gives back the tensions just applied.
        let back = dynamics::previous_tensions(s.p, s.a, &prm);
        assert!((back[0] - t[0]).abs() < 1e-9 && (back[1] - t[1]).abs() < 1e-9, "{back:?} vs {t:?}");
        let want = dynamics::reward(out.error, &prm) - 0.25 * ((t[0] - last[0]).abs() + (t[1] - last[1]).abs());
        assert!((out.reward - want).abs() < 1e-9, "reward {} vs {want} (from {before:?})", out.reward);
        last = t;
    }
}

#[test]
fn without_a_rate_penalty_a_wild_acceleration_does_not_reach_the_reward() {
    // k_rate = 0 means no term at all: 0 * inf would make the reward NaN.
    let prm = Params::from_config(&Config::default());
    let p = V2::new(0.5, 0.0);
    let s = EnvState { a: V2::new(f64::MAX, -f64::MAX), ..rest(p, &prm) };
    assert_eq!(dynamics::rate_penalty(&s, [3.0, 4.0], &prm), 0.0);
    let with = prm_with(|c| c.task.k_rate = 0.1);
    assert!(dynamics::rate_penalty(&s, [3.0, 4.0], &with) > 1e6, "the penalty is there when asked for");
}

#[test]
fn the_residual_fades_near_the_target() {
    let fade = 0.02;
    let faded = prm_with(|c| {
        c.task.action = ActionMode::PdResidual;
        c.task.residual_scale = 0.3;
        c.task.residual_fade = fade;
    });
    let plain = prm_with(|c| {
        c.task.action = ActionMode::PdResidual;
        c.task.residual_scale = 0.3;
    });
    let target = V2::new(0.6, 0.05);
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let mut checked = 0;
    for _ in 0..200 {
        let eps = 10f64.powf(r.random_range(-5.0..-0.5));
        let ang: f64 = r.random_range(0.0..std::f64::consts::TAU);
        let p = target + V2::new(ang.cos(), ang.sin()) * eps;
        let s = EnvState { target, v: V2::new(r.random_range(-0.1..0.1), r.random_range(-0.1..0.1)), ..rest(p, &plain) };
        let act = [r.random_range(-0.05..0.05), r.random_range(-0.05..0.05)];
        let base = action::tensions([0.0, 0.0], &s, &plain);
        assert_eq!(base, action::tensions([0.0, 0.0], &s, &faded), "no action, no residual: the fade is moot");
        let (tp, tf) = (action::tensions(act, &s, &plain), action::tensions(act, &s, &faded));
        let inside = |t: [f64; 2]| t.iter().all(|&x| x > 0.0 && x < plain.t_hi);
        if !(inside(tp) && inside(base)) {
            continue;
        }
        let f = eps / (eps + fade);
        assert!((action::residual_fade_factor(&s, &faded) - f).abs() < 1e-12);
        assert_eq!(action::residual_fade_factor(&s, &plain), 1.0);
        for i in 0..2 {
            let (dp, df) = (tp[i] - base[i], tf[i] - base[i]);
            assert!((df - f * dp).abs() < 1e-9, "residual {df} vs {f} x {dp} at eps {eps}");
        }
        checked += 1;
    }
    assert!(checked > 100, "unclipped cases exercised ({checked})");
    // On the target the controller alone acts.
    let s = EnvState { target, ..rest(target, &faded) };
    assert_eq!(action::tensions([0.9, -0.9], &s, &faded), action::tensions([0.0, 0.0], &s, &faded));
}

#[test]
fn the_acceleration_residual_moves_the_pd_acceleration_and_reaches_the_tension_corners() {
    // pd_accel_residual: the PD's desired acceleration plus k / m * a, allocated into [0, t_hi].
    let accel = prm_with(|c| {
        c.task.action = ActionMode::PdAccelResidual;
        c.task.residual_scale = 1.0;
        c.control.omega_n = 12.0;
        c.control.zeta = 0.8;
    });
    let pd = Params { action: ActionMode::PdResidual, ..accel };
    let k = accel.residual_scale * accel.t_scale / accel.mass; // m/s^2 per unit of action
    let mut r = ChaCha8Rng::seed_from_u64(8);
    let (mut exact, mut corners) = (0, 0);
    for _ in 0..2000 {
        let p = V2::new(r.random_range(0.05..1.0), r.random_range(-0.3..0.3));
        let target = V2::new(r.random_range(0.0..1.0), r.random_range(-0.3..0.3));
        let s = EnvState { target, v: V2::new(r.random_range(-1.0..1.0), r.random_range(-1.0..1.0)), ..rest(p, &accel) };
        assert_eq!(action::tensions([0.0, 0.0], &s, &accel), action::tensions([0.0, 0.0], &s, &pd), "no action: the PD itself");
        let act = [r.random_range(-1.0..1.0), r.random_range(-1.0..1.0)];
        let t = action::tensions(act, &s, &accel);
        assert!(t.iter().all(|&x| (0.0..=accel.t_hi).contains(&x)), "tensions {t:?} outside [0, t_hi]");
        let want = action::pd_desired_acceleration(&s, &accel) + V2::new(act[0], act[1]) * k;
        if t.iter().all(|&x| x > 1e-9 && x < accel.t_hi - 1e-9) {
            // Unsaturated: the allocation is exact, so the mass gets the corrected acceleration.
            let got = dynamics::acceleration(p, t, &accel);
            assert!((got - want).norm() < 1e-9 * (1.0 + want.norm()), "{got} vs {want}");
            exact += 1;
        }
        // A correction far beyond the reachable forces lands on the box's boundary.
        let big = Params { residual_scale: 100.0, ..accel };
        let unit = act[0].abs().max(act[1].abs());
        let tb = action::tensions(act.map(|a| a / unit), &s, &big);
        if tb.iter().any(|&x| x == 0.0 || x == accel.t_hi) {
            corners += 1;
        }
    }
    assert!(exact > 100, "unsaturated cases exercised ({exact})");
    assert_eq!(corners, 2000, "a huge correction saturates a cable");
    // Straight down at full authority: both cables slack, free fall.
    let s = EnvState { target: V2::new(0.5, 0.0), ..rest(V2::new(0.5, 0.0), &accel) };
    let big = Params { residual_scale: 100.0, ..accel };
    assert_eq!(action::tensions([1.0, 0.0], &s, &big), [0.0, 0.0]);
}
