//! The gpu backend (WGSL, f32) against the CPU reference (f64), over 1000 random environments
//! and a whole 4000-step episode (default dt 0.005) plus the first step of the next one, for both
//! integrators, under random actions (with NaN / inf / out-of-range components) and under
//! constant tensions.
//!
//! Tolerances, and why they are right for f32 (measured on lavapipe, then given margin):
//! * f32 rounds at 6e-8 relative, ~1e-7 m on positions of order 1 m. Where the motion stays
//!   smooth (constant tensions, no wall contact: a conservative oscillation) the rounding
//!   accumulates mostly as phase error, linearly in time: over the whole 20 s episode the
//!   measured median deviation is 3e-6 m, the 99th percentile 3e-5 m, the worst environment
//!   2.6e-4 m (Euler, whose swing grows; RK4 9e-5 m); tolerances 1e-4 m (p99) and 1e-3 m (all).
//! * Wall contact (inelastic, a non-smooth map) and random actions make the dynamics sensitive:
//!   the f64 reference itself, perturbed by 1e-7 relative in one coordinate, drifts to 1e-4 m
//!   after 1000 steps and to ~1 m by step 4000 (measured; GPU vs CPU grows the same way). A
//!   free-running comparison is then meaningless, so the CPU is re-synchronised to
//!   the GPU state (an exact snapshot: f32 widened) every WINDOW = 100 steps and the deviation is
//!   bounded within each window: measured worst 3.3e-6 m, 99th percentile over environments
//!   1.6e-6 m. A wall near-miss (one side touches the wall a step earlier and loses its normal
//!   velocity) gives rare outliers up to ~3e-4 m; tolerance 2e-3 m for every environment, and
//!   2e-5 m for 99% of them (what catches a small systematic error).
//! * Velocities take a one-step jump at a near-miss (up to ~1 m/s); they are held to 1e-3 m/s for
//!   99% of the environments.
//! * Accelerations (observed): the cable direction, hence a, is ill-conditioned next to an
//!   anchor (the walls stop the mass at x = 0.005 m, 5 mm from the anchor line, where one f32
//!   ulp of position turns the cable by ~1e-5 rad): compared relative, |da| / (1 + |a|), measured
//!   99th percentile 1e-4 (random actions) to 4e-4 (constant tensions), worst 2e-4; tolerances
//!   2e-3 (p99) and 2e-2 (all).
//! * Rewards: |d r3 / d eps| <= K3 K4 = 10, so |dr| <= 10 |dp| + f32 rounding.
//! * Flags (truncation at step 4000, invalid actions) are compared exactly, and so are the step
//!   and episode counters. Resets draw from the shared counter-based RNG: the new start and
//!   target equal the CPU's to f32 rounding (1e-6 m).
mod gpu_common;

use cspr::config::{Config, Integrator};
use cspr::env::dynamics::{static_tensions, V2};
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input, StepOutput, FLAG_INVALID_ACTION, FLAG_TRUNCATED, OBS_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N: usize = 1000;
const WINDOW: usize = 100;
const TOL_SMOOTH: f32 = 1e-3;
const TOL_SMOOTH_P99: f32 = 1e-4;
const TOL_POS: f32 = 2e-3;
const TOL_POS_P99: f32 = 2e-5;
const TOL_VEL_P99: f32 = 1e-3;
const TOL_RESET: f32 = 1e-6;
const TOL_ACC_P99: f32 = 2e-3;
const TOL_ACC: f32 = 2e-2;

fn config(integrator: Integrator) -> Config {
    let mut cfg = Config::default();
    cfg.task.integrator = integrator;
    assert_eq!(cfg.task.episode_steps, 4000);
    assert_eq!(cfg.task.dt, 0.005);
    cfg
}

fn pos_dev(a: &[f32], b: &[f32], i: usize) -> f32 {
    let (dx, dy) = (a[OBS_DIM * i] - b[OBS_DIM * i], a[OBS_DIM * i + 1] - b[OBS_DIM * i + 1]);
    (dx * dx + dy * dy).sqrt()
}

fn vel_dev(a: &[f32], b: &[f32], i: usize) -> f32 {
    let (dx, dy) = (a[OBS_DIM * i + 2] - b[OBS_DIM * i + 2], a[OBS_DIM * i + 3] - b[OBS_DIM * i + 3]);
    (dx * dx + dy * dy).sqrt()
}

/// |a_gpu - a_cpu| / (1 + |a_cpu|) (next to an anchor a is ill-conditioned in f32).
fn acc_dev(a: &[f32], b: &[f32], i: usize) -> f32 {
    let (dx, dy) = (a[OBS_DIM * i + 4] - b[OBS_DIM * i + 4], a[OBS_DIM * i + 5] - b[OBS_DIM * i + 5]);
    let m = (b[OBS_DIM * i + 4].powi(2) + b[OBS_DIM * i + 5].powi(2)).sqrt();
    (dx * dx + dy * dy).sqrt() / (1.0 + m)
}

fn p99(v: &[f32]) -> f32 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s[s.len() * 99 / 100]
}

/// Random actions in [-1.2, 1.2]; 1% of the components NaN, 1% +-inf or +-1e30.
fn random_actions(r: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..2 * n)
        .map(|_| {
            let u: f32 = r.random();
            if u < 0.01 {
                f32::NAN
            } else if u < 0.015 {
                if r.random::<bool>() { f32::INFINITY } else { f32::NEG_INFINITY }
            } else if u < 0.02 {
                if r.random::<bool>() { 1e30 } else { -1e30 }
            } else {
                r.random_range(-1.2..1.2)
            }
        })
        .collect()
}

/// Observations after a reset agree to f32 rounding: start, target exactly at rest, a = g.
fn assert_reset_rows(g: &[f32], c: &[f32], rows: impl Iterator<Item = usize>, what: &str) {
    for i in rows {
        for k in 0..OBS_DIM {
            let (a, b) = (g[OBS_DIM * i + k], c[OBS_DIM * i + k]);
            assert!((a - b).abs() <= TOL_RESET, "{what}: env {i} obs[{k}] gpu {a} cpu {b}");
        }
        assert_eq!(&g[OBS_DIM * i + 2..OBS_DIM * i + 4], &[0.0, 0.0], "{what}: env {i} not at rest");
    }
}

/// Per-step comparison of everything but the positions' tolerance, which the caller owns.
fn compare_step(og: &StepOutput, oc: &StepOutput, step: usize, pos: &mut [f32], vel: &mut [f32], acc: &mut [f32]) {
    assert_eq!(og.flags, oc.flags, "flags differ at step {step}");
    for i in 0..N {
        let dp = pos_dev(&og.obs, &oc.obs, i);
        let done = og.done(i);
        if !done {
            pos[i] = pos[i].max(dp);
            vel[i] = vel[i].max(vel_dev(&og.obs, &oc.obs, i));
            acc[i] = acc[i].max(acc_dev(&og.obs, &oc.obs, i));
        }
        let dr = (og.reward[i] - oc.reward[i]).abs();
        let de = (og.error[i] - oc.error[i]).abs();
        let dpf = if done { pos_dev(&og.final_obs, &oc.final_obs, i) } else { dp };
        assert!(dr <= 10.0 * dpf + 5e-6, "step {step} env {i}: reward gpu {} cpu {}", og.reward[i], oc.reward[i]);
        assert!(de <= dpf + 1e-6, "step {step} env {i}: error gpu {} cpu {}", og.error[i], oc.error[i]);
    }
}

fn random_actions_episode(integrator: Integrator) {
    let name = format!("gpu_parity random actions {integrator:?}");
    let Some(ctx) = gpu_common::gpu_or_skip(&name) else { return };
    let cfg = config(integrator);
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    let og = g.reset(7).expect("gpu reset");
    let oc = c.reset(7).expect("cpu reset");
    assert_reset_rows(&og, &oc, 0..N, "reset(7)");
    let mut r = ChaCha8Rng::seed_from_u64(1);
    let (mut pos, mut vel, mut acc) = (vec![0.0f32; N], vec![0.0f32; N], vec![0.0f32; N]);
    let mut invalid = 0usize;
    let steps = cfg.task.episode_steps as usize + 1;
    for step in 0..steps {
        if step % WINDOW == 0 && step > 0 {
            let snap = g.snapshot().expect("snapshot");
            c.restore(&snap).expect("restore");
        }
        let a = random_actions(&mut r, N);
        let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
        compare_step(&og, &oc, step, &mut pos, &mut vel, &mut acc);
        for i in 0..N {
            let nan = a[2 * i].is_nan() || a[2 * i + 1].is_nan();
            assert_eq!(og.flags[i] & FLAG_INVALID_ACTION != 0, nan, "step {step} env {i}: invalid-action flag");
            invalid += nan as usize;
        }
        if step + 1 == cfg.task.episode_steps as usize {
            // Truncation of every environment at step 4000, its final observation, the reset.
            assert!(og.flags.iter().all(|f| f & FLAG_TRUNCATED != 0), "all truncate at step 4000");
            for i in 0..N {
                let d = pos_dev(&og.final_obs, &oc.final_obs, i);
                assert!(d <= TOL_POS, "env {i}: final obs position off by {d}");
                let (tg, tc) = (&og.final_obs[OBS_DIM * i + 6..OBS_DIM * i + 8], &oc.final_obs[OBS_DIM * i + 6..OBS_DIM * i + 8]);
                assert!(tg.iter().zip(tc).all(|(a, b)| (a - b).abs() <= TOL_RESET), "env {i}: final obs target");
            }
            assert_reset_rows(&og.obs, &oc.obs, 0..N, "auto-reset after truncation");
        } else {
            assert!(og.flags.iter().all(|f| f & FLAG_TRUNCATED == 0), "no truncation before step 4000 (step {step})");
        }
    }
    assert!(invalid > 100, "the NaN actions were exercised ({invalid})");
    let sg = g.snapshot().expect("snapshot");
    let sc = c.snapshot().expect("snapshot");
    assert_eq!(sg.step, sc.step, "step counters");
    assert_eq!(sg.episode, sc.episode, "episode counters");
    assert!(sg.episode.iter().all(|&e| e == 1), "one auto-reset each");
    let worst = pos.iter().cloned().fold(0.0, f32::max);
    let worst_acc = acc.iter().cloned().fold(0.0, f32::max);
    println!(
        "{name}: worst position deviation {worst:.2e} m, p99 {:.2e}; velocity p99 {:.2e}; acceleration (relative) p99 {:.2e} worst {worst_acc:.2e}",
        p99(&pos),
        p99(&vel),
        p99(&acc)
    );
    assert!(worst <= TOL_POS, "position deviation {worst} above {TOL_POS}");
    assert!(p99(&pos) <= TOL_POS_P99, "99th percentile position deviation {} above {TOL_POS_P99}", p99(&pos));
    assert!(p99(&vel) <= TOL_VEL_P99, "99th percentile velocity deviation {} above {TOL_VEL_P99}", p99(&vel));
    assert!(p99(&acc) <= TOL_ACC_P99, "99th percentile acceleration deviation {} above {TOL_ACC_P99}", p99(&acc));
    assert!(worst_acc <= TOL_ACC, "acceleration deviation {worst_acc} above {TOL_ACC}");
}

/// Constant tensions: the static tensions of a random holdable point (the mass swings about
/// that equilibrium), free running for the whole episode, no re-synchronisation.
fn constant_tensions_episode(integrator: Integrator) {
    let name = format!("gpu_parity constant tensions {integrator:?}");
    let Some(ctx) = gpu_common::gpu_or_skip(&name) else { return };
    let cfg = config(integrator);
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    let og = g.reset(3).expect("gpu reset");
    let oc = c.reset(3).expect("cpu reset");
    assert_reset_rows(&og, &oc, 0..N, "reset(3)");
    let prm = *c.params();
    let mut r = ChaCha8Rng::seed_from_u64(2);
    let t: Vec<f32> = (0..N)
        .flat_map(|_| loop {
            let p = V2::new(r.random_range(0.05..1.0), r.random_range(-0.3..0.3));
            if let Some(t) = static_tensions(p, &prm) {
                if t.iter().all(|&x| (0.0..=prm.t_hi).contains(&x)) {
                    break [t[0] as f32, t[1] as f32];
                }
            }
        })
        .collect();
    let walls = cfg.task.walls;
    let mut touched = vec![false; N];
    let (mut pos, mut vel) = (vec![0.0f32; N], vec![0.0f32; N]);
    for step in 0..cfg.task.episode_steps as usize {
        let og = g.step(Input::Tensions(&t)).expect("gpu step").clone();
        let oc = c.step(Input::Tensions(&t)).expect("cpu step").clone();
        assert_eq!(og.flags, oc.flags, "flags at step {step}");
        for (i, s) in c.states().iter().enumerate() {
            let p = if og.done(i) { V2::new(oc.final_obs[OBS_DIM * i] as f64, oc.final_obs[OBS_DIM * i + 1] as f64) } else { s.p };
            touched[i] |= p.x <= walls.x[0] || p.x >= walls.x[1] || p.y <= walls.y[0] || p.y >= walls.y[1];
            let (src_g, src_c) = if og.done(i) { (&og.final_obs, &oc.final_obs) } else { (&og.obs, &oc.obs) };
            pos[i] = pos[i].max(pos_dev(src_g, src_c, i));
            vel[i] = vel[i].max(vel_dev(src_g, src_c, i));
        }
        if step + 1 == cfg.task.episode_steps as usize {
            assert!(og.flags.iter().all(|&f| f == FLAG_TRUNCATED), "all truncate at step 4000, nothing else");
            assert_reset_rows(&og.obs, &oc.obs, 0..N, "auto-reset after truncation");
        }
    }
    let smooth: Vec<f32> = (0..N).filter(|&i| !touched[i]).map(|i| pos[i]).collect();
    let worst = smooth.iter().cloned().fold(0.0, f32::max);
    println!(
        "{name}: {} of {N} environments never touch a wall; their worst position deviation over 20 s {worst:.2e} m, p99 {:.2e}, median {:.2e}",
        smooth.len(), p99(&smooth), { let mut m = smooth.clone(); m.sort_by(|a, b| a.total_cmp(b)); m[m.len() / 2] }
    );
    assert!(smooth.len() >= 250, "too few smooth trajectories ({}) for the test to mean much", smooth.len());
    assert!(worst <= TOL_SMOOTH, "smooth-trajectory deviation {worst} above {TOL_SMOOTH}");
    assert!(p99(&smooth) <= TOL_SMOOTH_P99, "smooth-trajectory p99 deviation {} above {TOL_SMOOTH_P99}", p99(&smooth));
}

/// Constant tensions anywhere in [0, t_hi] (most slam into a wall): windowed, as for actions.
fn constant_tensions_windowed(integrator: Integrator) {
    let name = format!("gpu_parity constant tensions with walls {integrator:?}");
    let Some(ctx) = gpu_common::gpu_or_skip(&name) else { return };
    let cfg = config(integrator);
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.reset(5).expect("gpu reset");
    c.reset(5).expect("cpu reset");
    let mut r = ChaCha8Rng::seed_from_u64(3);
    let t_hi = c.params().t_hi as f32;
    let t: Vec<f32> = (0..2 * N).map(|_| r.random_range(0.0..t_hi)).collect();
    let (mut pos, mut vel, mut acc) = (vec![0.0f32; N], vec![0.0f32; N], vec![0.0f32; N]);
    for step in 0..cfg.task.episode_steps as usize + 1 {
        if step % WINDOW == 0 && step > 0 {
            c.restore(&g.snapshot().expect("snapshot")).expect("restore");
        }
        let og = g.step(Input::Tensions(&t)).expect("gpu step").clone();
        let oc = c.step(Input::Tensions(&t)).expect("cpu step").clone();
        compare_step(&og, &oc, step, &mut pos, &mut vel, &mut acc);
    }
    let worst = pos.iter().cloned().fold(0.0, f32::max);
    println!(
        "{name}: worst windowed position deviation {worst:.2e} m, p99 {:.2e}; acceleration (relative) p99 {:.2e}",
        p99(&pos),
        p99(&acc)
    );
    assert!(worst <= TOL_POS, "position deviation {worst} above {TOL_POS}");
    assert!(p99(&pos) <= TOL_POS_P99, "99th percentile position deviation {} above {TOL_POS_P99}", p99(&pos));
    assert!(p99(&acc) <= TOL_ACC_P99, "99th percentile acceleration deviation {} above {TOL_ACC_P99}", p99(&acc));
}

#[test]
fn random_actions_euler() {
    random_actions_episode(Integrator::Euler);
}

#[test]
fn random_actions_rk4() {
    random_actions_episode(Integrator::Rk4);
}

#[test]
fn constant_tensions_euler() {
    constant_tensions_episode(Integrator::Euler);
}

#[test]
fn constant_tensions_rk4() {
    constant_tensions_episode(Integrator::Rk4);
}

#[test]
fn constant_tensions_with_walls_euler() {
    constant_tensions_windowed(Integrator::Euler);
}

#[test]
fn constant_tensions_with_walls_rk4() {
    constant_tensions_windowed(Integrator::Rk4);
}

/// The other task choices: relative observation (with a scaled error), residual actions (around
/// the gravity-compensating tensions, around the PD controller, on its acceleration), the `half` tension mapping,
/// rewards r1, r2 and r3; windowed over 600 steps like the random-action episode. Every
/// observation component is compared (the relative error scaled back).
#[test]
fn other_task_modes() {
    use cspr::config::{ActionMode, Observation, Reward, TensionMapping};
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_parity other task modes") else { return };
    for (reward, integrator, action) in [
        (Reward::R1, Integrator::Rk4, ActionMode::Residual),
        (Reward::R2, Integrator::Euler, ActionMode::Residual),
        (Reward::R3, Integrator::Rk4, ActionMode::PdResidual),
        (Reward::R1, Integrator::Rk4, ActionMode::PdAccelResidual),
    ] {
        let mut cfg = config(integrator);
        cfg.task.observation = Observation::Relative;
        cfg.task.obs_error_scale = 7.5;
        cfg.task.action = action;
        cfg.control.omega_n = 12.0;
        cfg.control.zeta = 0.8;
        cfg.task.residual_scale = 0.5;
        cfg.task.reward = reward;
        let around_pd = matches!(action, ActionMode::PdResidual | ActionMode::PdAccelResidual);
        cfg.task.k_distance = if around_pd { 0.5 } else { 0.0 };
        cfg.task.k_rate = if action == ActionMode::PdResidual { 0.05 } else { 0.0 };
        cfg.task.residual_fade = if around_pd { 0.02 } else { 0.0 };
        // The speed fade where no rate penalty amplifies f32's tension rounding (both modes share
        // the fade).
        cfg.task.residual_fade_speed = if action == ActionMode::PdAccelResidual { 0.1 } else { 0.0 };
        cfg.robot.tension_mapping = TensionMapping::Half;
        let mut g = GpuEnv::with_context(ctx.clone(), &cfg, N, GpuEnvOptions::default()).expect("gpu env");
        let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
        let og = g.reset(21).expect("reset");
        let oc = c.reset(21).expect("reset");
        let d0 = og.iter().zip(&oc).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(d0 <= 7.5 * 4.0 * TOL_RESET, "{reward:?}: reset observations differ by {d0}");
        let mut r = ChaCha8Rng::seed_from_u64(22);
        let mut worst = [0.0f32; OBS_DIM];
        for step in 0..600 {
            if step % WINDOW == 0 && step > 0 {
                c.restore(&g.snapshot().expect("snapshot")).expect("restore");
            }
            let a = random_actions(&mut r, N);
            let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
            let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
            assert_eq!(og.flags, oc.flags, "{reward:?}: flags at step {step}");
            for i in 0..N {
                for k in 0..OBS_DIM {
                    let (x, y) = (og.obs[OBS_DIM * i + k], oc.obs[OBS_DIM * i + k]);
                    // a / |g| is relative to size, like the acceleration elsewhere.
                    let d = if k == 4 || k == 5 { (x - y).abs() / (1.0 + y.abs()) } else { (x - y).abs() };
                    worst[k] = worst[k].max(d);
                }
                // r1 = -eps, r2 = -eps^2 with eps < 2.5 m, r3 = 1 / (1 + 10 eps) - 0.5 eps: |dr| <= 10.5 |d eps|;
                // the rate penalty (0.05 per N) from tensions recovered in f32: within 1e-3 N.
                let de = (og.error[i] - oc.error[i]).abs();
                let dr = (og.reward[i] - oc.reward[i]).abs();
                assert!(dr <= 10.5 * de + 1e-4, "{reward:?} step {step} env {i}: reward {} vs {}", og.reward[i], oc.reward[i]);
            }
        }
        let w: Vec<String> = worst.iter().map(|x| format!("{x:.2e}")).collect();
        println!("gpu_parity other modes {reward:?}: worst deviation per observation component {}", w.join(" "));
        assert!(worst[0] <= 7.5 * TOL_POS && worst[1] <= 7.5 * TOL_POS, "scaled error {worst:?}");
        assert!(worst[2] <= 0.5 && worst[3] <= 0.5, "velocities {worst:?}");
        assert!(worst[4] <= TOL_ACC && worst[5] <= TOL_ACC, "a / g {worst:?}");
        assert!(worst[6] <= TOL_RESET && worst[7] <= TOL_RESET, "targets {worst:?}");
    }
}
