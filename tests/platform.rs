//! The rigid-platform reference (`env/platform`) against the properties that must hold: energy
//! under constant tension, angular momentum of the torque-free body (the gyroscopic term), the
//! point mass of `env/robot.rs` when every attachment is at the centre, static equilibrium at the
//! allocation's tensions, RK4's fourth order (Euler's first) in dt, the planar platform staying in
//! its plane; then the pose task: the computed-torque PD reaching holdable target poses, and
//! `PlatformEnv`'s snapshot round trip.
#![allow(clippy::needless_range_loop)]
use cspr::config::Config;
use cspr::env::allocation::MAX_M;
use cspr::env::platform::pose::{self, angle_between};
use cspr::env::platform::{self as pf, Body, Platform, UQ};
use cspr::env::robot::{self, Robot, Tensions, V3};
use cspr::env::{platform::cpu::PlatformEnv, BatchedEnv, Input};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn config(name: &str) -> Config {
    Config::from_file(std::path::Path::new(&format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR")))).unwrap()
}

fn spatial() -> Platform {
    Platform::from_config(&config("platform-ipanema2.toml")).unwrap()
}

fn planar() -> Platform {
    Platform::from_config(&config("platform-kntu-planar.toml")).unwrap()
}

fn rand_v3(rng: &mut ChaCha8Rng, s: f64) -> V3 {
    V3::new(rng.random_range(-s..s), rng.random_range(-s..s), rng.random_range(-s..s))
}

fn rand_q(rng: &mut ChaCha8Rng, max_angle: f64) -> UQ {
    UQ::from_scaled_axis(rand_v3(rng, 1.0).normalize() * rng.random_range(0.0..max_angle))
}

/// A spatial platform with random attachments, a full inertia tensor with products (so the
/// gyroscopic term is not zero) and the given gravity.
fn random_spatial(rng: &mut ChaCha8Rng, gravity: V3) -> Platform {
    let mut r = spatial();
    for j in 0..r.cables {
        r.attach[j] = rand_v3(rng, 0.6);
    }
    r.inertia = pf::M3::new(1.2, 0.1, -0.05, 0.1, 0.7, 0.08, -0.05, 0.08, 0.4);
    r.inertia_inv = r.inertia.try_inverse().unwrap();
    r.gravity = gravity;
    r
}

fn rand_tensions(rng: &mut ChaCha8Rng, r: &Platform) -> Tensions {
    let mut t = [0.0; MAX_M];
    for j in 0..r.cables {
        t[j] = rng.random_range(r.t_lo[j]..r.t_hi[j]);
    }
    t
}

#[test]
fn energy_is_conserved_under_constant_tension() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut worst = 0.0f64;
    for case in 0..8 {
        let r = random_spatial(&mut rng, V3::new(9.81, 0.0, 0.0));
        let t = rand_tensions(&mut rng, &r);
        let mut b = Body { p: V3::new(1.5, 0.0, 0.0) + rand_v3(&mut rng, 0.5), q: *rand_q(&mut rng, 1.0).quaternion(), v: rand_v3(&mut rng, 0.3), w: rand_v3(&mut rng, 1.0) };
        let e0 = pf::energy(&b, &t, &r);
        let scale = r.mass * 9.81 + (0..r.cables).map(|j| t[j]).sum::<f64>();
        // 0.2 s at dt = 1 ms: the body moves and turns (checked), the energy stays.
        let start = b;
        for _ in 0..200 {
            b = pf::rk4_step(&b, &t, &r, 1e-3);
        }
        assert!((b.p - start.p).norm() > 1e-3 && angle_between(&b.orientation(), &start.orientation()) > 1e-3, "case {case}: the body must move");
        let drift = (pf::energy(&b, &t, &r) - e0).abs() / scale;
        worst = worst.max(drift);
        assert!(drift < 1e-9, "case {case}: relative energy drift {drift:e}");
        assert!((b.q.norm() - 1.0).abs() < 1e-14, "case {case}: |q| = {}", b.q.norm());
    }
    println!("worst relative energy drift over 0.2 s: {worst:.2e}");
}

#[test]
fn torque_free_body_keeps_its_angular_momentum() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let r = random_spatial(&mut rng, V3::zeros());
    let t = [0.0; MAX_M];
    // Spinning about an axis that is no principal axis: w (body frame) wanders, L (world) stays.
    let w0 = V3::new(2.0, -1.0, 3.0);
    let mut b = Body { p: V3::new(1.5, 0.0, 0.0), q: *rand_q(&mut rng, 2.0).quaternion(), v: V3::zeros(), w: w0 };
    let (l0, e0) = (pf::angular_momentum(&b, &r), pf::energy(&b, &t, &r));
    for _ in 0..2000 {
        b = pf::rk4_step(&b, &t, &r, 1e-3);
    }
    let dl = (pf::angular_momentum(&b, &r) - l0).norm() / l0.norm();
    let de = (pf::energy(&b, &t, &r) - e0).abs() / e0;
    assert!((b.w - w0).norm() > 0.5, "w must precess (gyroscopic term): {:?}", b.w);
    assert!(dl < 1e-9, "relative change of the angular momentum {dl:e}");
    assert!(de < 1e-9, "relative change of the rotational energy {de:e}");
    // Without the gyroscopic term Euler's equation gives w' = 0 here: the body would turn at
    // constant w, and for this inertia its L would change. So the check above can fail.
    let mut c = Body { w: w0, ..b };
    let l1 = pf::angular_momentum(&c, &r);
    for _ in 0..2000 {
        c.q = (c.q * UQ::from_scaled_axis(c.w * 1e-3).into_inner()).normalize();
    }
    assert!((pf::angular_momentum(&c, &r) - l1).norm() / l1.norm() > 1e-2, "a body turning at constant w must change L for this inertia");
}

#[test]
fn attachments_at_the_centre_give_the_point_mass() {
    let cfg = config("platform-ipanema2.toml");
    let mut point_cfg = cfg.clone();
    point_cfg.robot.attachments.clear();
    point_cfg.robot.inertia.clear();
    point_cfg.platform = Default::default();
    let rp = Robot::from_config(&point_cfg).unwrap();
    let mut r = Platform::from_config(&cfg).unwrap();
    r.attach = [V3::zeros(); MAX_M];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut worst = 0.0f64;
    for _ in 0..20 {
        let t = rand_tensions(&mut rng, &r);
        let (mut p, mut v) = (V3::new(1.5, 0.0, 0.0) + rand_v3(&mut rng, 0.5), rand_v3(&mut rng, 0.2));
        let mut b = Body { p, q: *rand_q(&mut rng, 1.0).quaternion(), v, w: V3::zeros() };
        let q0 = b.orientation();
        for _ in 0..100 {
            (p, v) = robot::rk4_step(p, v, &t, &rp);
            b = pf::rk4_step(&b, &t, &r, rp.base.dt);
        }
        worst = worst.max((b.p - p).norm()).max((b.v - v).norm());
        // No lever arm, no torque: the orientation stays where it was.
        assert!(angle_between(&b.orientation(), &q0) < 1e-12 && b.w.norm() == 0.0);
    }
    assert!(worst < 1e-12, "platform vs point mass: {worst:e}");
}

#[test]
fn the_allocations_tensions_hold_the_platform_at_rest() {
    for (name, r) in [("spatial", spatial()), ("planar", planar())] {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut held = 0;
        for _ in 0..50 {
            let mut p = r.target_box.lo + (r.target_box.hi - r.target_box.lo).component_mul(&V3::new(rng.random(), rng.random(), rng.random()));
            let q = if r.dim == 2 {
                p.z = 0.0;
                UQ::from_scaled_axis(V3::z() * rng.random_range(-0.2..0.2))
            } else {
                rand_q(&mut rng, 0.2)
            };
            let al = pf::allocate_wrench(p, q.quaternion(), -r.gravity * r.mass, V3::zeros(), &r);
            assert_eq!(al.feasible, pf::holdable(p, q.quaternion(), &r, 0.0));
            if !al.feasible {
                continue;
            }
            held += 1;
            let (f, tau) = pf::cable_wrench(p, q.quaternion(), &al.t, &r);
            assert!((f + r.gravity * r.mass).norm() < 1e-9 && tau.norm() < 1e-9, "{name}: wrench residual {:e}, {:e}", (f + r.gravity * r.mass).norm(), tau.norm());
            let mut b = Body::at_rest(p, q);
            for _ in 0..400 {
                b = pf::rk4_step(&b, &al.t, &r, r.base.dt);
            }
            // 2 s at rest: drift only from the roundoff of the balance.
            assert!((b.p - p).norm() < 1e-7 && angle_between(&b.orientation(), &q) < 1e-7, "{name}: drifted {:e} m", (b.p - p).norm());
        }
        assert!(held >= 25, "{name}: only {held} of 50 poses holdable");
    }
}

/// The state after T = 0.5 s from a moving, turning start under constant tension at step h.
fn run(r: &Platform, h: f64, euler: bool) -> Body {
    let t = {
        let mut t = [0.0; MAX_M];
        for j in 0..r.cables {
            t[j] = r.t_lo[j] + (j as f64 + 1.0) * 3.0;
        }
        t
    };
    let mut b = Body { p: V3::new(1.5, 0.2, -0.1), q: *UQ::from_scaled_axis(V3::new(0.1, 0.2, -0.3)).quaternion(), v: V3::new(0.1, -0.2, 0.3), w: V3::new(1.0, -2.0, 0.5) };
    let n = (0.5 / h).round() as usize;
    for _ in 0..n {
        b = if euler { pf::euler_step(&b, &t, r, h) } else { pf::rk4_step(&b, &t, r, h) };
    }
    b
}

fn distance(a: &Body, b: &Body) -> f64 {
    (a.p - b.p).norm() + (a.v - b.v).norm() + (a.w - b.w).norm() + angle_between(&a.orientation(), &b.orientation())
}

#[test]
fn rk4_converges_at_order_four_and_euler_at_order_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let r = random_spatial(&mut rng, V3::new(9.81, 0.0, 0.0));
    let exact = run(&r, 0.5 / 4096.0, false);
    let errs: Vec<f64> = [0.02, 0.01, 0.005].iter().map(|&h| distance(&run(&r, h, false), &exact)).collect();
    let orders: Vec<f64> = errs.windows(2).map(|w| (w[0] / w[1]).log2()).collect();
    println!("RK4 errors {errs:?}, orders {orders:?}");
    for o in &orders {
        assert!((3.5..4.6).contains(o), "RK4 order {o} (errors {errs:?})");
    }
    let exact_e = run(&r, 0.5 / 4096.0, false);
    let errs_e: Vec<f64> = [0.004, 0.002, 0.001].iter().map(|&h| distance(&run(&r, h, true), &exact_e)).collect();
    let orders_e: Vec<f64> = errs_e.windows(2).map(|w| (w[0] / w[1]).log2()).collect();
    println!("Euler errors {errs_e:?}, orders {orders_e:?}");
    for o in &orders_e {
        assert!((0.8..1.3).contains(o), "Euler order {o} (errors {errs_e:?})");
    }
}

#[test]
fn the_planar_platform_stays_in_its_plane() {
    let r = planar();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let t = rand_tensions(&mut rng, &r);
    let mut b = Body { p: V3::new(0.1, -0.2, 0.0), q: *UQ::from_scaled_axis(V3::z() * 0.3).quaternion(), v: V3::new(0.2, 0.1, 0.0), w: V3::new(0.0, 0.0, 1.5) };
    let e0 = pf::energy(&b, &t, &r);
    for _ in 0..400 {
        b = pf::rk4_step(&b, &t, &r, 1e-3);
        assert!(b.p.z == 0.0 && b.v.z == 0.0 && b.w.x == 0.0 && b.w.y == 0.0 && b.q.i == 0.0 && b.q.j == 0.0, "left the plane: {b:?}");
    }
    assert!((pf::energy(&b, &t, &r) - e0).abs() < 1e-9 * (r.mass * 9.81 + t.iter().sum::<f64>()));
    assert_eq!(pf::structure(b.p, &b.q, &r).n(), 3);
}

/// The computed-torque PD takes the platform from each start pose to its holdable target pose,
/// within the success tolerances (position 1 mm at most, orientation 0.1 degree).
#[test]
fn the_pd_reaches_holdable_target_poses() {
    // Ideal and elastic cables; every cable taut over the last 1 s (an elastic one could go slack).
    for name in ["platform-kntu-planar.toml", "platform-ipanema2.toml", "platform-kntu-planar-elastic.toml", "platform-ipanema2-elastic.toml"] {
        let cfg = config(name);
        let r = Platform::from_config(&cfg).unwrap();
        let gains = cspr::env::control::PdGains::from_config(&cfg.control);
        let mut reached = 0;
        let mut holdable = 0;
        for env in 0..12 {
            let mut s = pose::reset_state(7, env, 0, &r);
            assert!(angle_between(&s.body.orientation(), &s.target_q) > 1e-3, "{name}: the start and target orientations must differ");
            if !pose::holdable_target(s.target_p, &r, 0.0) {
                continue;
            }
            holdable += 1;
            let mut low = f64::INFINITY;
            for k in 0..2000 {
                let al = pose::pd_tensions(&s, &r, &gains);
                let res = pose::advance(&mut s, &al.t, &r);
                if k >= 1800 {
                    low = low.min(res.tension[..r.cables].iter().copied().fold(f64::INFINITY, f64::min));
                }
            }
            assert!(low > 0.0, "{name} env {env}: a cable slack at rest ({low} N)");
            let (e, a) = ((s.target_p - s.body.p).norm(), angle_between(&s.body.orientation(), &s.target_q));
            if e < r.pos_tolerance.min(1e-3) && a < r.angle_tolerance {
                reached += 1;
            } else {
                println!("{name} env {env}: {:.3} mm, {:.4} deg", e * 1e3, a.to_degrees());
            }
        }
        assert!(holdable >= 8, "{name}: {holdable} holdable of 12");
        assert_eq!(reached, holdable, "{name}: reached {reached} of {holdable}");
    }
}

#[test]
fn platform_env_snapshot_round_trips() {
    let cfg = config("platform-ipanema2.toml");
    let mut env = PlatformEnv::new(&cfg, 4).unwrap();
    env.reset(3).unwrap();
    let act = vec![0.1f32; 4 * 8];
    for _ in 0..10 {
        env.step(Input::Actions(&act)).unwrap();
    }
    let snap = env.snapshot().unwrap();
    let a: Vec<_> = (0..20).map(|_| env.step(Input::Actions(&act)).unwrap().obs.clone()).collect();
    let mut other = PlatformEnv::new(&cfg, 4).unwrap();
    other.restore(&snap).unwrap();
    let b: Vec<_> = (0..20).map(|_| other.step(Input::Actions(&act)).unwrap().obs.clone()).collect();
    assert_eq!(a, b);
    assert_eq!(env.obs_dim(), 30);
    assert_eq!(env.act_dim(), 8);
}

/// Env steps per second of the platforms beside the paper robot, through `make_env`'s cpu
/// backend (the full per-step path, actions in, observations out), 4096 environments, one
/// thread. A measurement, not a test (nothing is asserted; `cspr bench env` runs the point-mass
/// `RobotEnv` for any robot that is not the paper's):
///   cargo test --release --test platform -- --ignored --nocapture steps_per_second
#[test]
#[ignore]
fn steps_per_second() {
    let (envs, steps) = (4096usize, 50u32);
    for action in ["absolute", "pd_residual"] {
        let mut rates = vec![];
        for name in ["paper-r3.toml", "platform-kntu-planar.toml", "platform-ipanema2.toml"] {
            let cfg = config(name).with_overrides(&[format!("task.action=\"{action}\"")], "bench").unwrap();
            let mut env = cspr::env::make_env(&cfg, cspr::config::Backend::Cpu, envs).unwrap();
            let a: Vec<f32> = (0..envs * env.act_dim()).map(|k| ((k % 7) as f32 - 3.0) * 0.05).collect();
            env.reset(0).unwrap();
            for _ in 0..5 {
                env.step(Input::Actions(&a)).unwrap();
            }
            let t0 = std::time::Instant::now();
            for _ in 0..steps {
                env.step(Input::Actions(&a)).unwrap();
            }
            let rate = (envs as f64 * steps as f64) / t0.elapsed().as_secs_f64();
            rates.push(rate);
            println!("{action:12} {name:28} {:>7} env steps/s  ({})", format!("{rate:.3e}"), env.describe());
        }
        println!("{action:12} ratios to the paper robot: planar {:.3}, spatial {:.3}", rates[1] / rates[0], rates[2] / rates[0]);
    }
}

/// `cspr eval`'s pose figures: an evaluation of the PD on a few pairs reports, per subset, the
/// final position error eval itself computes, an orientation error that an episode of the
/// reference on the same pair reproduces, and success needing both tolerances.
#[test]
fn eval_reports_the_pose_errors_of_the_reference() {
    let mut cfg = config("platform-ipanema2.toml");
    // 1 s episodes, every position a success and an orientation tolerance below what 1 s
    // reaches: the pose's success must then come from the orientation alone.
    cfg.task.episode_steps = 200;
    cfg.eval.success_threshold = 1.0;
    cfg.platform.orientation_tolerance_deg = 1e-6;
    let n = 6;
    let set = cspr::eval::EvalSet::from_config(&cfg, n, 99);
    let mut env = cspr::env::make_env(&cfg, cspr::config::Backend::Cpu, n).unwrap();
    let rep = cspr::eval::evaluate(&cfg, env.as_mut(), &cspr::eval::Driver::Pd(&cfg.control), &set).unwrap();
    let pose = rep.pose.clone().expect("a platform's report has its pose figures");
    assert_eq!(pose.all.episodes, n);
    assert!((pose.all.final_position_error_mm - rep.all.final_error * 1e3).abs() < 1e-9);
    // The same episodes on the reference: the final window's mean orientation error.
    let r = Platform::from_config(&cfg).unwrap();
    let gains = cspr::env::control::PdGains::from_config(&cfg.control);
    let (steps, window) = (200, 20);
    let (mut sum, mut ok) = (0.0, 0);
    for i in 0..n {
        let mut s = pose::start_state(V3::from(set.starts3[i]), V3::from(set.targets3[i]), 0, &r);
        let (mut a, mut e) = (0.0, 0.0);
        for k in 0..steps {
            let al = pose::pd_tensions(&s, &r, &gains);
            let res = pose::advance(&mut s, &al.t, &r);
            if k >= steps - window {
                a += res.angle_error / window as f64;
                e += res.error / window as f64;
            }
        }
        sum += a;
        ok += (e < r.pos_tolerance && a < r.angle_tolerance) as usize;
    }
    let mean_deg = (sum / n as f64).to_degrees();
    assert!((pose.all.final_orientation_error_deg - mean_deg).abs() <= 1e-9 * mean_deg.max(1.0), "{} vs {mean_deg}", pose.all.final_orientation_error_deg);
    assert!(mean_deg > 1e-5, "the tolerance must bite for this check: {mean_deg}");
    assert_eq!(pose.all.success_rate, ok as f64 / n as f64);
    assert!(pose.all.success_rate < rep.all.success_rate, "success must need the orientation too: {} vs {}", pose.all.success_rate, rep.all.success_rate);
}

/// `cspr bench env --config` on a platform times the platform's own env (not a point mass on its
/// anchors), on either backend.
#[test]
fn bench_env_times_the_platform_itself() {
    use cspr::config::{Backend, Integrator};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/platform-ipanema2.toml");
    let cfg = cspr::config::Config::from_file(&path).unwrap();
    let row = cspr::bench::env::bench_one(&cfg, Backend::Cpu, Integrator::Rk4, 8, 3).unwrap();
    assert!(row.adapter.contains("rigid platform") && row.adapter.contains("8 cables"), "{}", row.adapter);
    assert!(row.env_steps_per_s > 0.0 && row.kernel_env_steps_per_s.is_none());
    // The gpu row where an adapter is found (tests/gpu_platform.rs holds the kernel).
    if cspr::gpu::GpuContext::shared().is_ok() {
        let row = cspr::bench::env::bench_one(&cfg, Backend::Gpu, Integrator::Rk4, 8, 3).unwrap();
        assert!(row.adapter.contains("rigid platform") && row.adapter.contains("8 cables"), "{}", row.adapter);
        assert!(row.env_steps_per_s > 0.0 && row.kernel_env_steps_per_s.is_none());
    }
}

// ---- platform.pd_saturation = "bisection" (pose::pd_bisection) ----

/// A platform of a shipped config with the PD's saturation by bisection.
fn bisecting(name: &str) -> (Platform, cspr::env::control::PdGains) {
    let mut cfg = config(name);
    cfg.platform.pd_saturation = cspr::config::PdSaturation::Bisection;
    cfg.validate().unwrap();
    (Platform::from_config(&cfg).unwrap(), cspr::env::control::PdGains::from_config(&cfg.control))
}

/// A pose task state of the evaluation's kind: a drawn start and target, the body moved by up to
/// 0.3 m and turned by up to 0.3 rad from the target, moving at up to `speed` (m/s, rad/s).
fn random_moving_state(rng: &mut ChaCha8Rng, env: u32, r: &Platform, speed: f64) -> pose::PState {
    let mut s = pose::reset_state(11, env, 0, r);
    let planar = |v: V3| if r.dim == 2 { V3::new(v.x, v.y, 0.0) } else { v };
    s.body.p = s.target_p + planar(rand_v3(rng, 0.3));
    s.body.q = (if r.dim == 2 { UQ::from_scaled_axis(V3::z() * rng.random_range(-0.3..0.3)) } else { rand_q(rng, 0.3) } * s.target_q).into_inner();
    s.body.v = planar(rand_v3(rng, speed));
    s.body.w = if r.dim == 2 { V3::z() * rng.random_range(-speed..speed) } else { rand_v3(rng, speed) };
    s
}

/// The largest share s in [0, 1] with w_g + s w_d feasible at the pose of `a` (the LP max s over
/// (t, s): A t - s w_d = w_g, t in the limits), by clarabel; None where even s = 0 is infeasible.
fn clarabel_largest_share(a: &cspr::env::allocation::Structure, wg: &[f64; 6], wd: &[f64; 6], r: &Platform) -> Option<f64> {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
    let (n, m) = (a.n(), a.m());
    let mut rows: Vec<Vec<f64>> = (0..n).map(|k| (0..m).map(|j| a.get(k, j)).chain([-wd[k]]).collect()).collect();
    let mut b: Vec<f64> = wg[..n].to_vec();
    // t <= t_hi, -t <= -t_lo, s <= 1, -s <= 0.
    for (sign, bound) in [(1.0, &r.t_hi), (-1.0, &r.t_lo)] {
        for j in 0..m {
            let mut row = vec![0.0; m + 1];
            row[j] = sign;
            rows.push(row);
            b.push(sign * bound[j]);
        }
    }
    for (sign, bound) in [(1.0, 1.0), (-1.0, 0.0)] {
        let mut row = vec![0.0; m + 1];
        row[m] = sign;
        rows.push(row);
        b.push(bound);
    }
    let q: Vec<f64> = (0..=m).map(|j| if j == m { -1.0 } else { 0.0 }).collect();
    let settings = DefaultSettings { verbose: false, max_iter: 400, tol_gap_abs: 1e-12, tol_gap_rel: 1e-12, tol_feas: 1e-12, tol_ktratio: 1e-10, ..DefaultSettings::default() };
    let cones = [ZeroConeT(n), NonnegativeConeT(2 * m + 2)];
    let mut solver = DefaultSolver::new(&CscMatrix::zeros((m + 1, m + 1)), &q, &CscMatrix::from(rows.iter().map(|r| r.iter())), &b, &cones, settings).expect("clarabel setup");
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Some(solver.solution.x[m]),
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => None,
        other => panic!("clarabel LP: {other:?}"),
    }
}

/// The bisection applies a share within 2^-N below the largest feasible one (clarabel's LP), on
/// random saturated states of IPAnema 2 and KNTU planar; the static wrench alone where even it is
/// infeasible.
#[test]
fn the_bisection_finds_the_largest_feasible_share() {
    for name in ["platform-ipanema2.toml", "platform-kntu-planar.toml"] {
        let (r, g) = bisecting(name);
        let step = 0.5f64.powi(r.pd_bisections as i32);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut saturated, mut static_infeasible, mut dynamic_feasible, mut worst) = (0, 0, 0, 0.0f64);
        for case in 0..400 {
            let s = random_moving_state(&mut rng, case, &r, 1.0);
            let (f, tau) = pose::pd_wrench(&s, &r, &g);
            let a = pf::structure(s.body.p, &s.body.q, &r);
            if pf::allocate_wrench_at(&a, f, tau, &r).feasible {
                continue;
            }
            let f_static = -r.gravity * r.mass;
            let (al, share) = pose::pd_bisection(&a, f, tau, &r);
            assert!(!al.feasible, "{name} case {case}: a scaled wrench is flagged infeasible");
            let wg = pf::wrench_for(f_static, V3::zeros(), &r);
            let wd = pf::wrench_for(f - f_static, tau, &r);
            let mut wg6 = [0.0; 6];
            let mut wd6 = [0.0; 6];
            wg6[..wg.len()].copy_from_slice(&wg);
            wd6[..wd.len()].copy_from_slice(&wd);
            let best = clarabel_largest_share(&a, &wg6, &wd6, &r);
            let st = pf::allocate_wrench_at(&a, f_static, V3::zeros(), &r);
            if !st.feasible {
                // The pose is not holdable: the static wrench's nearest tensions, by the rule, even
                // where a share of the dynamic part would be feasible (the feasible shares are an
                // interval that need not hold 0; halving may find one of them).
                static_infeasible += 1;
                dynamic_feasible += best.is_some() as usize;
                assert_eq!(share, 0.0, "{name} case {case}");
                assert_eq!(&al.t[..r.cables], &st.t[..r.cables], "{name} case {case}: not the static wrench's nearest tensions");
                continue;
            }
            let best = best.unwrap_or_else(|| panic!("{name} case {case}: clarabel calls the static wrench infeasible"));
            saturated += 1;
            // Clarabel's own tolerance (1e-12 on the constraints) moves s* by far less than 1e-7.
            assert!(share <= best + 1e-7 && best - share <= step + 1e-7, "{name} case {case}: share {share} against the largest feasible {best}");
            worst = worst.max(best - share);
            let got = pf::allocate_wrench_at(&a, f_static + (f - f_static) * share, tau * share, &r);
            assert!(got.feasible && got.t == al.t, "{name} case {case}: the tensions are not the allocation of the share's wrench");
        }
        println!("{name}: {saturated} saturated states, share at most {worst:.2e} below clarabel's (2^-{} = {step:.2e}); {static_infeasible} with the static wrench infeasible ({dynamic_feasible} of them with a feasible share in (0, 1])", r.pd_bisections);
        assert!(saturated >= 50, "{name}: only {saturated} saturated states of 400");
    }
}

/// Across the boundaries where halving jumps (the whole wrench, then its half, turning
/// infeasible as the speed grows), two states 1e-9 m/s apart: halving's tensions jump by a
/// share of the dynamic part (1/2, then 1/4), the bisection's by at most 2^-N of it (the last
/// bracket) plus the PD's gain times 1e-9.
#[test]
fn the_bisection_is_continuous_where_halving_jumps() {
    for name in ["platform-ipanema2.toml", "platform-kntu-planar.toml"] {
        let (r, g) = bisecting(name);
        let halving = Platform { pd_saturation: cspr::config::PdSaturation::Halving, ..r };
        let step = 0.5f64.powi(r.pd_bisections as i32);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (mut crossings, mut worst_bis, mut worst_finer, mut least_halving) = (0, 0.0f64, 0.0f64, f64::INFINITY);
        for case in 0..200 {
            let s0 = random_moving_state(&mut rng, case, &r, 1.0);
            // At the target pose: the wrench is the static one plus lambda times the velocity's.
            let mut s0 = pose::PState { body: Body { p: s0.target_p, q: s0.target_q.into_inner(), ..s0.body }, ..s0 };
            if !pose::holdable_target(s0.target_p, &r, 0.0) {
                continue;
            }
            let (v0, w0) = (s0.body.v, s0.body.w);
            let speed = v0.norm() + w0.norm();
            let at = |lambda: f64, s0: &mut pose::PState| {
                s0.body.v = v0 * lambda;
                s0.body.w = w0 * lambda;
                *s0
            };
            let a = pf::structure(s0.target_p, &s0.target_q, &r);
            let f_static = -r.gravity * r.mass;
            let share_ok = |s: &pose::PState, k: f64| {
                let (f, tau) = pose::pd_wrench(s, &r, &g);
                pf::allocate_wrench_at(&a, f_static + (f - f_static) * k, tau * k, &r).feasible
            };
            for k in [1.0, 0.5] {
                // lambda from feasible (0) to infeasible (hi), bisected to 1e-9 m/s of speed.
                let mut hi = 1.0;
                while share_ok(&at(hi, &mut s0), k) && hi < 1e6 {
                    hi *= 2.0;
                }
                let mut lo = 0.0;
                if hi >= 1e6 || !share_ok(&at(lo, &mut s0), k) {
                    continue;
                }
                while (hi - lo) * speed > 1e-9 {
                    let mid = 0.5 * (lo + hi);
                    if share_ok(&at(mid, &mut s0), k) {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                let (sa, sb) = (at(lo, &mut s0), at(hi, &mut s0));
                let jump = |p: &Platform| {
                    let (ta, tb) = (pose::pd_tensions(&sa, p, &g).t, pose::pd_tensions(&sb, p, &g).t);
                    (0..r.cables).map(|j| (ta[j] - tb[j]).abs()).fold(0.0, f64::max)
                };
                // The dynamic part's size in tensions: the whole PD's against the static ones.
                let (tf, ts) = (pf::allocate_wrench_at(&a, pose::pd_wrench(&sa, &r, &g).0, pose::pd_wrench(&sa, &r, &g).1, &r).t, pose::compensating_tensions(&sa, &r).t);
                let dynamic = (0..r.cables).map(|j| (tf[j] - ts[j]).abs()).fold(0.0, f64::max);
                let (jb, jh) = (jump(&r), jump(&halving));
                // The bisection's jump is the allocation's change over its last bracket (at sa,
                // from its share lo to lo - 2^-N: sb's share, sb beyond the boundary by 1e-9):
                // steep near the feasible set's boundary (the tensions nearest the middle move
                // fast as the set of tension sets shrinks), and it shrinks with 2^-N.
                let (fa, taua) = pose::pd_wrench(&sa, &r, &g);
                let lo_a = if pf::allocate_wrench_at(&a, fa, taua, &r).feasible { 1.0 } else { pose::pd_bisection(&a, fa, taua, &r).1 };
                let at_share = |sh: f64| pf::allocate_wrench_at(&a, f_static + (fa - f_static) * sh, taua * sh, &r).t;
                let (t0, t1) = (at_share(lo_a), at_share(lo_a - step));
                let bracket = (0..r.cables).map(|j| (t0[j] - t1[j]).abs()).fold(0.0, f64::max);
                let gain = r.mass * (g.kp + g.kd) * 1e-6;
                assert!(jb <= 1.01 * bracket + gain, "{name} case {case}, share {k}: bisection's tensions jump {jb:.3e} N, its last bracket spans {bracket:.3e} N");
                let finer = jump(&Platform { pd_bisections: r.pd_bisections + 8, ..r });
                assert!(finer <= jb / 16.0 + gain, "{name} case {case}, share {k}: with 8 more bisections the jump is {finer:.3e} N, {jb:.3e} N before");
                assert!(jh >= 0.05 * dynamic, "{name} case {case}, share {k}: halving's jump {jh:.3e} N is not a share of the dynamic part {dynamic:.3e} N");
                crossings += 1;
                worst_bis = worst_bis.max(jb / dynamic);
                worst_finer = worst_finer.max(finer / dynamic);
                least_halving = least_halving.min(jh / dynamic);
            }
        }
        println!(
            "{name}: {crossings} boundary crossings 1e-9 m/s wide: the bisection's tensions jump by at most {worst_bis:.2e} of the dynamic part's tensions with {} bisections, {worst_finer:.2e} with {}; halving's by at least {least_halving:.2e}",
            r.pd_bisections,
            r.pd_bisections + 8
        );
        assert!(crossings >= 40, "{name}: only {crossings} crossings");
    }
}
