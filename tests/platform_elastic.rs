//! Elastic cables (`env/platform/elastic.rs`) against the properties that must hold: the energy of
//! undamped cables with the winches stopped, a cable that only pulls (slack below zero tension,
//! the damper never pushing), a reset's winches holding the start pose, the winch bringing a cable
//! to its commanded tension within a step (or moving at its speed limit), the stability check's
//! sub-step count (the step it names is stable in simulation and one fewer is not), RK4's order
//! in the sub-step, the env's snapshot carrying the winches, bad input, and the observation's and
//! rollout's decoding. (The PD reaching holdable poses on elastic cables, every cable taut at
//! rest: tests/platform.rs.)
#![allow(clippy::needless_range_loop)]
use cspr::config::{check_stability, Config, Integrator};
use cspr::env::allocation::MAX_M;
use cspr::env::platform::elastic::{self, Winches};
use cspr::env::platform::pose::{self, angle_between};
use cspr::env::platform::{self as pf, Body, Platform, UQ};
use cspr::env::robot::V3;
use cspr::env::{platform::cpu::PlatformEnv, BatchedEnv, Input};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn config(name: &str) -> Config {
    Config::from_file(std::path::Path::new(&format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR")))).unwrap()
}

const ELASTIC: [&str; 2] = ["platform-kntu-planar-elastic.toml", "platform-ipanema2-elastic.toml"];

fn platform(name: &str) -> Platform {
    Platform::from_config(&config(name)).unwrap()
}

fn rand_v3(rng: &mut ChaCha8Rng, s: f64) -> V3 {
    V3::new(rng.random_range(-s..s), rng.random_range(-s..s), rng.random_range(-s..s))
}

/// The body at a holdable pose at the boxes' middle, its winches holding it at the static
/// tensions (every cable taut), set moving at up to `speed` m/s and rad/s (in its plane for a
/// planar robot): a small oscillation about the balance that keeps every cable taut.
fn oscillating(rng: &mut ChaCha8Rng, r: &Platform, e: &elastic::Elastic, speed: f64) -> (Body, Winches) {
    let centre = (r.target_box.lo + r.target_box.hi) * 0.5;
    let s = pose::start_state(centre, centre, 0, r);
    assert!(pf::holdable(s.body.p, &s.body.q, r, 0.0));
    let w = elastic::winches_at_rest(&s.body, &pose::compensating_tensions(&s, r).t, e, r);
    let mut b = s.body;
    b.v = rand_v3(rng, speed);
    b.w = rand_v3(rng, speed);
    if r.dim == 2 {
        b.v.z = 0.0;
        b.w = V3::new(0.0, 0.0, b.w.z);
    }
    (b, w)
}

#[test]
fn undamped_cables_conserve_energy_with_the_winches_stopped() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for name in ELASTIC {
        let mut r = platform(name);
        let mut e = r.elastic.unwrap();
        e.damping = [0.0; MAX_M];
        r.elastic = Some(e);
        for case in 0..4 {
            let (mut b, mut w) = oscillating(&mut rng, &r, &e, 2e-3);
            let kinetic = 0.5 * r.mass * b.v.norm_squared() + 0.5 * b.w.dot(&(r.inertia * b.w));
            let e0 = elastic::energy(&b, &w.l0, &e, &r);
            let start = b;
            let mut min_t = f64::INFINITY;
            for _ in 0..2000 {
                (b, w) = elastic::substep(&b, &w, &e, &r, 2.5e-4);
                let t = elastic::tensions(&b, &w, &e, &r);
                min_t = min_t.min(t[..r.cables].iter().copied().fold(f64::INFINITY, f64::min));
            }
            assert!((b.p - start.p).norm() > 1e-7 || (b.v - start.v).norm() > 1e-4, "{name} case {case}: the body must move");
            let drift = (elastic::energy(&b, &w.l0, &e, &r) - e0).abs() / kinetic;
            println!("{name} case {case}: energy change over 0.5 s {drift:.2e} of the kinetic energy, lowest tension {min_t:.2} N");
            assert!(drift < 1e-6, "{name} case {case}: energy change {drift:e} of the kinetic energy");
            // A slack cable would leave the spring untested: say so.
            assert!(min_t > 0.0, "{name} case {case}: a cable went slack ({min_t} N)");
        }
    }
}

#[test]
fn a_cable_only_pulls() {
    // Slack: no tension however fast the cable shortens or lengthens.
    assert_eq!(elastic::cable_tension(2.0, 5.0, 2.001, 0.0, 1e5, 200.0), 0.0);
    assert_eq!(elastic::cable_tension(2.0, -5.0, 2.001, 0.0, 1e5, 200.0), 0.0);
    // Stretched but shortening fast: the damper would push; the cable gives zero instead.
    assert_eq!(elastic::cable_tension(2.0, -10.0, 1.9999, 0.0, 1e5, 200.0), 0.0);
    // Stretched at rest: k (l - L0) with k = EA / L0.
    let t = elastic::cable_tension(2.0, 0.0, 1.999, 0.0, 1e5, 200.0);
    assert!((t - 1e5 / 1.999 * 1e-3).abs() < 1e-9, "{t}");
    // The damper acts on the stretch rate: paying out at the length's own rate adds nothing.
    assert_eq!(elastic::cable_tension(2.0, 0.3, 1.999, 0.3, 1e5, 200.0), t);
    // On a platform: paying the cables out until all are slack leaves the body in free fall.
    let r = platform("platform-ipanema2-elastic.toml");
    let e = r.elastic.unwrap();
    let b = Body::at_rest(V3::new(1.5, 0.0, 0.0), UQ::identity());
    let (len, _) = elastic::lengths_and_rates(&b, &r);
    let mut w = Winches::default();
    for j in 0..r.cables {
        w.l0[j] = len[j] + 0.01;
    }
    assert!(elastic::tensions(&b, &w, &e, &r)[..r.cables].iter().all(|&t| t == 0.0));
    let (next, _) = elastic::substep(&b, &w, &e, &r, 1e-3);
    let fall = r.gravity * 0.5 * 1e-6;
    assert!((next.p - b.p - fall).norm() < 1e-15, "{:?}", next.p - b.p);
}

#[test]
fn a_resets_winches_hold_the_start_pose() {
    for name in ELASTIC {
        let r = platform(name);
        let mut held = 0;
        for env in 0..20 {
            let s0 = pose::reset_state(5, env, 0, &r);
            if !pf::holdable(s0.body.p, &s0.body.q, &r, 0.0) {
                continue;
            }
            held += 1;
            let t_static = pose::compensating_tensions(&s0, &r).t;
            let e = r.elastic.unwrap();
            // At the start the elastic cables carry exactly the static tensions.
            let t_now = elastic::tensions(&s0.body, &s0.winches, &e, &r);
            for j in 0..r.cables {
                assert!((t_now[j] - t_static[j]).abs() < 1e-9 * t_static[j].max(1.0), "{name} env {env} cable {j}: {} vs {}", t_now[j], t_static[j]);
                assert!(t_now[j] >= r.t_lo[j] - 1e-9, "{name}: slack at rest");
            }
            // Commanding them for 2 s keeps the platform where it is.
            let mut s = s0;
            for _ in 0..400 {
                pose::advance(&mut s, &t_static, &r);
            }
            let (dp, da) = ((s.body.p - s0.body.p).norm(), angle_between(&s.body.orientation(), &s0.body.orientation()));
            assert!(dp < 1e-7 && da < 1e-7, "{name} env {env}: drifted {dp:e} m, {da:e} rad");
        }
        assert!(held >= 10, "{name}: {held} of 20 starts holdable");
    }
}

#[test]
fn the_winch_brings_a_cable_to_its_command_within_a_step() {
    let r = platform("platform-ipanema2-elastic.toml");
    let e = r.elastic.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let b = Body::at_rest(V3::new(1.5, 0.2, -0.3), UQ::from_scaled_axis(V3::new(0.02, -0.05, 0.03)));
    let (len, _) = elastic::lengths_and_rates(&b, &r);
    for _ in 0..50 {
        let mut l0 = [0.0; MAX_M];
        let mut t_cmd = [0.0; MAX_M];
        for j in 0..r.cables {
            l0[j] = len[j] * (1.0 - rng.random_range(1e-4..2e-3));
            t_cmd[j] = rng.random_range(r.t_lo[j]..r.t_hi[j]);
        }
        let rate = elastic::winch_rates(&b, &l0, &t_cmd, &e, &r);
        // With the body held where it is (l' = 0), the cable reaches its command at the step's
        // end unless the winch hit its speed limit, at which it then runs.
        let mut w = Winches { l0, rate };
        for j in 0..r.cables {
            w.l0[j] += rate[j] * r.base.dt;
        }
        let t_end = elastic::tensions(&b, &Winches { rate: [0.0; MAX_M], ..w }, &e, &r);
        for j in 0..r.cables {
            let t_with_damper = t_end[j] - e.damping[j] / w.l0[j] * rate[j];
            if rate[j].abs() < e.speed_max {
                assert!((t_with_damper - t_cmd[j]).abs() < 1e-8, "cable {j}: {t_with_damper} vs {}", t_cmd[j]);
            } else {
                assert_eq!(rate[j].abs(), e.speed_max);
            }
        }
    }
}

/// How much the energy of a small oscillation about the static pose changes over 2 s of
/// sub-steps h = dt / substeps (undamped cables, winches still), relative to its kinetic energy
/// at the start: at most about 1 where the step is stable (RK4 loses some, never gains much),
/// growing without bound where it is not.
fn energy_growth(cfg: &Config, substeps: u32) -> f64 {
    let r = Platform::from_config(cfg).unwrap();
    let mut e = r.elastic.unwrap();
    e.damping = [0.0; MAX_M];
    let mut s = pose::start_state((r.target_box.lo + r.target_box.hi) * 0.5, (r.target_box.lo + r.target_box.hi) * 0.5, 0, &r);
    s.winches = elastic::winches_at_rest(&s.body, &pose::compensating_tensions(&s, &r).t, &e, &r);
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let (mut b, mut w) = (s.body, s.winches);
    b.v = rand_v3(&mut rng, 1e-3);
    b.w = rand_v3(&mut rng, 1e-3);
    if r.dim == 2 {
        b.v.z = 0.0;
        b.w = V3::new(0.0, 0.0, b.w.z);
    }
    let kinetic = 0.5 * r.mass * b.v.norm_squared() + 0.5 * b.w.dot(&(r.inertia * b.w));
    let e0 = elastic::energy(&b, &w.l0, &e, &r);
    let h = r.base.dt / substeps as f64;
    let mut worst = 0.0f64;
    for _ in 0..(2.0 / h).round() as usize {
        (b, w) = elastic::substep(&b, &w, &e, &r, h);
        let de = (elastic::energy(&b, &w.l0, &e, &r) - e0).abs() / kinetic;
        worst = if de.is_finite() { worst.max(de) } else { f64::INFINITY };
        if worst > 1e6 {
            break;
        }
    }
    worst
}

#[test]
fn the_stability_check_names_a_sub_step_that_is_stable() {
    // Stiff undamped cables at dt = 5 ms: at the check's sub-step count a small oscillation
    // keeps its energy (within its own size) for 2 s, at one fewer it blows up; and the check
    // refuses the count below what it names, naming it.
    for name in ELASTIC {
        let mut cfg = config(name);
        let mut el = cfg.robot.elastic_params();
        el.ea = cspr::config::PerCable::All(2e6);
        el.damping = cspr::config::PerCable::All(0.0);
        let needed = (1..=64).find(|&s| {
            el.substeps = s;
            check_stability(&cfg.robot, &el, &cfg.task).is_ok()
        });
        let n = needed.expect("some count up to 64");
        assert!(n >= 2, "{name}: 2e6 N should need sub-steps at 5 ms, the check says {n}");
        el.substeps = n - 1;
        let msg = check_stability(&cfg.robot, &el, &cfg.task).unwrap_err();
        assert!(msg.contains(&format!("set `robot.elastic.substeps` = {n}")), "{msg}");
        cfg.robot.elastic = Some(el);
        let (ok, bad) = (energy_growth(&cfg, n), energy_growth(&cfg, n - 1));
        println!("{name}: the check names {n} sub-steps; energy change over 2 s / initial kinetic energy: {ok:.3} at {n}, {bad:.3e} at {}", n - 1);
        assert!(ok < 1.5, "{name}: {n} sub-steps change the energy by {ok} times the oscillation's");
        assert!(bad > 1e3, "{name}: {} sub-steps should blow up, energy change {bad}", n - 1);
    }
    // Euler (p + v h + a h^2 / 2, v + a h) amplifies an undamped oscillation at every h: no count
    // integrates undamped cables, and the check says so.
    let mut cfg = config("platform-ipanema2-elastic.toml");
    cfg.task.integrator = Integrator::Euler;
    let mut el = cfg.robot.elastic_params();
    el.damping = cspr::config::PerCable::All(0.0);
    let msg = check_stability(&cfg.robot, &el, &cfg.task).unwrap_err();
    assert!(msg.contains("no sub-step count"), "{msg}");
}

#[test]
fn rk4_converges_at_order_four_in_the_sub_step() {
    let r = platform("platform-ipanema2-elastic.toml");
    let e = r.elastic.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let (b0, mut w0) = oscillating(&mut rng, &r, &e, 5e-3);
    for j in 0..r.cables {
        w0.rate[j] = rng.random_range(-1e-4..1e-4);
    }
    let run = |h: f64| {
        let (mut b, mut w) = (b0, w0);
        let mut low = f64::INFINITY;
        for _ in 0..(0.1 / h).round() as usize {
            (b, w) = elastic::substep(&b, &w, &e, &r, h);
            low = low.min(elastic::tensions(&b, &w, &e, &r)[..r.cables].iter().copied().fold(f64::INFINITY, f64::min));
        }
        assert!(low > 0.0, "a cable went slack: the motion is not smooth");
        b.p
    };
    let fine = run(6.25e-5);
    let (e1, e2) = ((run(1e-3) - fine).norm(), (run(5e-4) - fine).norm());
    let order = (e1 / e2).log2();
    println!("errors {e1:.2e}, {e2:.2e}: order {order:.2}");
    assert!(order > 3.5, "RK4 order {order}");
}

#[test]
fn the_snapshot_carries_the_winches() {
    let cfg = config("platform-ipanema2-elastic.toml");
    let mut env = PlatformEnv::new(&cfg, 3).unwrap();
    env.reset(4).unwrap();
    let act: Vec<f32> = (0..3 * 8).map(|k| ((k % 5) as f32 - 2.0) * 0.2).collect();
    for _ in 0..15 {
        env.step(Input::Actions(&act)).unwrap();
    }
    let snap = env.snapshot().unwrap();
    let at_snapshot = env.states().to_vec();
    let a: Vec<_> = (0..20).map(|_| env.step(Input::Actions(&act)).unwrap().obs.clone()).collect();
    let mut other = PlatformEnv::new(&cfg, 3).unwrap();
    other.restore(&snap).unwrap();
    // Every state comes back, the winches' lengths and rates with it (they moved: not the reset's).
    assert_eq!(other.states(), &at_snapshot[..]);
    assert!(at_snapshot.iter().all(|s| s.winches.rate.iter().any(|&x| x != 0.0)));
    let b: Vec<_> = (0..20).map(|_| other.step(Input::Actions(&act)).unwrap().obs.clone()).collect();
    assert_eq!(a, b);
}

#[test]
fn a_stiffness_the_step_cannot_integrate_exits_2_with_nothing_written() {
    let dir = std::env::temp_dir().join(format!("cspr-elastic-bad-{}", std::process::id()));
    let run = dir.join("run");
    let cfg = format!("{}/configs/platform-ipanema2-elastic.toml", env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["train", "--config", &cfg, "--set", "robot.elastic.ea=1e6", "--out"])
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("set `robot.elastic.substeps` = 2"), "{err}");
    assert!(!run.exists(), "the run directory was written");
    // A misspelt field of the elastic section is named, through --set as in a file.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["eval", "--controller", "pd", "--episodes", "2", "--config", &cfg, "--set", "robot.elastic.stiffness=1e5"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("stiffness"), "{err}");
    // The elastic section on an ideal robot, through --set: refused, naming it.
    let ideal = format!("{}/configs/platform-ipanema2.toml", env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["eval", "--controller", "pd", "--episodes", "2", "--config", &ideal, "--set", "robot.elastic.ea=2e5"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("robot.elastic"), "{err}");
}

#[test]
fn the_observation_decodes_to_the_state() {
    // `pose::decode_observation` inverts `pose::observation` (what `cspr rollout` writes).
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    for name in ["platform-kntu-planar.toml", "platform-ipanema2-elastic.toml"] {
        let r = platform(name);
        for env in 0..5 {
            let mut s = pose::reset_state(9, env, 0, &r);
            for _ in 0..30 {
                let a: Vec<f64> = (0..r.cables).map(|_| rng.random_range(-0.5..0.5)).collect();
                pose::step(&mut s, &a, &r);
            }
            let t = pose::acting_tensions(&s, &r);
            let mut o = Vec::new();
            pose::observation(&s, &r, &t, &mut o);
            let d = pose::decode_observation(&o, &r);
            let (a, _) = pf::accelerations(&s.body, &t, &r);
            assert!((d.p - s.body.p).norm() < 1e-12 && (d.v - s.body.v).norm() < 1e-12 && (d.a - a).norm() < 1e-9, "{name}");
            assert!((d.w - s.body.w).norm() < 1e-12, "{name}: w");
            assert!(angle_between(&d.q, &s.body.orientation()) < 1e-9, "{name}: orientation off by {}", angle_between(&d.q, &s.body.orientation()));
            assert!(angle_between(&d.target_q, &s.target_q) < 1e-9 && (d.target_p - s.target_p).norm() < 1e-12, "{name}: target");
        }
    }
}

#[test]
fn a_platform_rollout_writes_its_pose() {
    // `cspr rollout` on the elastic IPAnema 2 under the PD: the CSV's columns are the platform's
    // (quaternion, body angular velocity, orientation error) and its rows are the reference's
    // own states (`pose::advance` with `pose::pd_tensions`, f32 observation rounding aside).
    let cfg = config("platform-ipanema2-elastic.toml");
    let r = Platform::from_config(&cfg).unwrap();
    let (start, target) = ([1.4, 0.3, -0.5], [1.6, -0.2, 0.4]);
    let rows = cspr::rollout::rollout(&cfg, cspr::config::Backend::Cpu, &start, &target, 300, &cspr::rollout::Drive::Pd(&cfg.control)).unwrap();
    let mut s = pose::start_state(V3::from(start), V3::from(target), 0, &r);
    let gains = cspr::env::control::PdGains::from_config(&cfg.control);
    for row in &rows {
        let al = pose::pd_tensions(&s, &r, &gains);
        pose::advance(&mut s, &al.t, &r);
        let c = row.pose.expect("a platform row has pose columns");
        let q = UQ::new_normalize(nalgebra::Quaternion::new(c.q[0], c.q[1], c.q[2], c.q[3]));
        assert!((row.p - s.body.p).norm() < 1e-5, "step {}: {:?} vs {:?}", row.step, row.p, s.body.p);
        assert!(angle_between(&q, &s.body.orientation()) < 1e-5, "step {}", row.step);
        assert!((c.angle_error_deg - angle_between(&s.body.orientation(), &s.target_q).to_degrees()).abs() < 1e-3, "step {}", row.step);
    }
    let out = std::env::temp_dir().join(format!("cspr-platform-rollout-{}.csv", std::process::id()));
    cspr::rollout::write_csv(&rows, 3, &out).unwrap();
    let header = std::fs::read_to_string(&out).unwrap().lines().next().unwrap().to_string();
    assert!(header.starts_with("step,time,x,y,z,vx,vy,vz,ax,ay,az,qw,qx,qy,qz,wx,wy,wz,angle_error_deg,t1,"), "{header}");
    std::fs::remove_file(&out).unwrap();
}
