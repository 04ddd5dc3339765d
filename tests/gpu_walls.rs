//! Walls and garbage on the GPU: from random states far outside the box, at huge speeds, or
//! non-finite, under random actions that include NaN, +-inf and +-1e30, the mass stays inside the
//! walls and nothing NaN or infinite comes out; NaN inputs are flagged and replaced by 0, the rest
//! clamped, exactly as the CPU reference does (compared step by step, the CPU re-synchronised to
//! the GPU state before every step so that each step is judged on its own).
//!
//! One documented difference: a state coordinate beyond ~1e18 (m or m/s) overflows the f32
//! squared cable length (f32 max 3.4e38), the step's result is non-finite and the GPU puts the
//! mass at the box centre at rest, as the reference does with a non-finite state; the f64
//! reference, which does not overflow there, clamps it onto a wall instead. Both stay inside
//! the walls; only states within the f32 range of the physics (|x| < 1e18) are compared.
mod gpu_common;

use cspr::config::{Config, Integrator, Workspace};
use cspr::env::gpu::{from_gpu_state, GpuEnvOptions};
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input, FLAG_INVALID_ACTION, FLAG_TERMINATED, OBS_DIM};
use cspr::env::gpu::GpuEnvState;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N: usize = 1000;

fn garbage_f32(r: &mut ChaCha8Rng, lo: f32, hi: f32, bad: f64) -> f32 {
    let u: f64 = r.random();
    if u < bad * 0.25 {
        f32::NAN
    } else if u < bad * 0.5 {
        f32::INFINITY
    } else if u < bad * 0.75 {
        f32::NEG_INFINITY
    } else if u < bad {
        if r.random::<bool>() { 1e30 } else { -1e30 }
    } else {
        r.random_range(lo..hi)
    }
}

/// States anywhere in [-3, 3]^2 at up to 50 m/s, 4% of the components non-finite or huge.
fn garbage_states(r: &mut ChaCha8Rng) -> Vec<GpuEnvState> {
    (0..N)
        .map(|_| GpuEnvState {
            p: [garbage_f32(r, -3.0, 3.0, 0.04), garbage_f32(r, -3.0, 3.0, 0.04)],
            v: [garbage_f32(r, -50.0, 50.0, 0.04), garbage_f32(r, -50.0, 50.0, 0.04)],
            target: [r.random_range(0.0..1.0), r.random_range(-0.3..0.3)],
            step_flags: r.random_range(0..3000),
            episode: 0,
            a: [9.81, 0.0],
            reward: 0.0,
            error: 0.0,
        })
        .collect()
}

fn garbage_inputs(r: &mut ChaCha8Rng, lo: f32, hi: f32) -> Vec<f32> {
    (0..2 * N).map(|_| garbage_f32(r, lo, hi, 0.3)).collect()
}

/// Within the range where f32 physics cannot overflow (see the module doc); non-finite states are
/// compared (both backends put them at the box centre).
fn f32_safe(s: &GpuEnvState) -> bool {
    [s.p, s.v].iter().flatten().all(|x| !(x.is_finite() && x.abs() >= 1e18))
}

fn inside(x: f32, y: f32, cfg: &Config) -> bool {
    let w = cfg.task.walls;
    x >= w.x[0] as f32 && x <= w.x[1] as f32 && y >= w.y[0] as f32 && y <= w.y[1] as f32
}

fn garbage_run(integrator: Integrator, tensions: bool) {
    let name = format!("gpu_walls {integrator:?} {}", if tensions { "tensions" } else { "actions" });
    let Some(ctx) = gpu_common::gpu_or_skip(&name) else { return };
    let mut cfg = Config::default();
    cfg.task.integrator = integrator;
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.set_record_tension(true);
    c.set_record_tension(true);
    let t_hi = c.params().t_hi as f32;
    let mut r = ChaCha8Rng::seed_from_u64(if tensions { 11 } else { 10 });
    let mut flagged = 0usize;
    for step in 0..300 {
        if step % 50 == 0 {
            g.write_states(&garbage_states(&mut r)).expect("write states");
        }
        let before = g.read_states().expect("read states");
        c.restore(&g.snapshot().expect("snapshot")).expect("restore");
        let input = if tensions { garbage_inputs(&mut r, -5.0, 30.0) } else { garbage_inputs(&mut r, -3.0, 3.0) };
        let og = if tensions { g.step(Input::Tensions(&input)) } else { g.step(Input::Actions(&input)) }
            .expect("gpu step")
            .clone();
        let oc = if tensions { c.step(Input::Tensions(&input)) } else { c.step(Input::Actions(&input)) }
            .expect("cpu step")
            .clone();
        for i in 0..N {
            if f32_safe(&before[i]) {
                assert_eq!(og.flags[i], oc.flags[i], "{name}: flags at step {step} env {i}");
            }
            let nan = input[2 * i].is_nan() || input[2 * i + 1].is_nan();
            assert_eq!(og.flags[i] & FLAG_INVALID_ACTION != 0, nan, "{name}: step {step} env {i} invalid flag");
            flagged += nan as usize;
            let row = &og.obs[OBS_DIM * i..OBS_DIM * (i + 1)];
            assert!(row.iter().all(|x| x.is_finite()), "{name}: step {step} env {i}: non-finite obs {row:?}");
            assert!(inside(row[0], row[1], &cfg), "{name}: step {step} env {i}: outside the walls {row:?}");
            assert!(og.reward[i].is_finite() && og.error[i].is_finite(), "{name}: step {step} env {i}: reward/error");
            let t = &og.tension[2 * i..2 * i + 2];
            assert!(t.iter().all(|&x| (0.0..=t_hi).contains(&x)), "{name}: step {step} env {i}: tension {t:?}");
            // One step from the same state: the same clamping, the same wall contact.
            if !f32_safe(&before[i]) {
                continue;
            }
            let d = ((row[0] - oc.obs[OBS_DIM * i]).powi(2) + (row[1] - oc.obs[OBS_DIM * i + 1]).powi(2)).sqrt();
            assert!(d <= 1e-4, "{name}: step {step} env {i}: position {row:?} vs cpu {:?}", &oc.obs[OBS_DIM * i..OBS_DIM * i + 2]);
        }
        for i in 0..N {
            let (a, b) = (&og.tension[2 * i..2 * i + 2], &oc.tension[2 * i..2 * i + 2]);
            if tensions {
                // Tensions in newtons are clamped, not computed: bit for bit the CPU's.
                assert_eq!(a, b, "{name}: recorded tensions at step {step} env {i}");
            } else {
                assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 * t_hi), "{name}: step {step}: tension {a:?} vs cpu {b:?}");
            }
        }
        for s in g.read_states().expect("read states") {
            let e = from_gpu_state(&s);
            assert!(
                [e.p.x, e.p.y, e.v.x, e.v.y, e.a.x, e.a.y].iter().all(|x| x.is_finite()),
                "{name}: non-finite device state {s:?}"
            );
        }
    }
    assert!(flagged > 1000, "{name}: NaN inputs exercised ({flagged})");
}

#[test]
fn walls_hold_under_garbage_actions_euler() {
    garbage_run(Integrator::Euler, false);
}

#[test]
fn walls_hold_under_garbage_actions_rk4() {
    garbage_run(Integrator::Rk4, false);
}

#[test]
fn walls_hold_under_garbage_tensions_rk4() {
    garbage_run(Integrator::Rk4, true);
}

/// `workspace = terminate`: leaving the box ends the episode with the penalty, the final
/// observation is clamped onto the walls, the next episode starts inside.
#[test]
fn terminate_workspace_ends_and_resets() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_walls terminate") else { return };
    let mut cfg = Config::default();
    cfg.task.workspace = Workspace::Terminate;
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.reset(1).expect("reset");
    let mut r = ChaCha8Rng::seed_from_u64(12);
    let mut states = garbage_states(&mut r);
    for s in states.iter_mut().take(N / 2) {
        s.p = [r.random_range(0.1..1.0), r.random_range(-0.3..0.3)];
        s.v = [r.random_range(-1.0..1.0), r.random_range(-1.0..1.0)];
    }
    g.write_states(&states).expect("write states");
    let mut terminated = 0;
    for step in 0..200 {
        let before = g.read_states().expect("read states");
        c.restore(&g.snapshot().expect("snapshot")).expect("restore");
        let a = garbage_inputs(&mut r, -1.0, 1.0);
        let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
        for i in 0..N {
            if f32_safe(&before[i]) {
                assert_eq!(og.flags[i], oc.flags[i], "flags at step {step} env {i}");
            }
            let row = &og.obs[OBS_DIM * i..OBS_DIM * (i + 1)];
            assert!(row.iter().all(|x| x.is_finite()) && inside(row[0], row[1], &cfg), "step {step} env {i}: {row:?}");
            if og.flags[i] & FLAG_TERMINATED != 0 {
                terminated += 1;
                let f = &og.final_obs[OBS_DIM * i..OBS_DIM * (i + 1)];
                assert!(f.iter().all(|x| x.is_finite()) && inside(f[0], f[1], &cfg), "final obs {f:?}");
                assert!(og.reward[i] <= (cfg.task.k3 - cfg.task.terminate_penalty) as f32 + 1e-3, "penalty");
                if f32_safe(&before[i]) {
                    let (gr, cr) = (og.reward[i], oc.reward[i]);
                    assert!((gr - cr).abs() <= 1e-3, "step {step} env {i}: terminal reward {gr} vs {cr}");
                }
                // The next episode: from the RNG, inside the start box, at rest.
                let s = cfg.task.start_box;
                assert!(row[0] >= s.x[0] as f32 && row[0] <= s.x[1] as f32 && row[2] == 0.0 && row[3] == 0.0);
                for k in 0..OBS_DIM {
                    assert!((row[k] - oc.obs[OBS_DIM * i + k]).abs() <= 1e-6, "reset obs env {i}");
                }
            }
        }
    }
    assert!(terminated > N / 4, "terminations exercised ({terminated})");
}

/// The free workspace on the GPU: terminations where and when the reference has them, the real
/// final state kept (outside the box), no NaN anywhere, the same next episodes.
#[test]
fn free_workspace_matches_the_reference() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_walls free") else { return };
    let mut cfg = Config::default();
    cfg.task.workspace = Workspace::Free;
    cfg.task.terminate_penalty = 0.0;
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.reset(3).expect("reset");
    let mut r = ChaCha8Rng::seed_from_u64(13);
    let mut terminated = 0;
    for step in 0..300 {
        c.restore(&g.snapshot().expect("snapshot")).expect("restore");
        // Mostly low tensions: the mass falls out of the box within the run.
        let a: Vec<f32> = (0..2 * N).map(|_| r.random_range(-1.0f32..-0.6)).collect();
        let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
        for i in 0..N {
            let row = &og.obs[OBS_DIM * i..OBS_DIM * (i + 1)];
            assert!(row.iter().all(|x| x.is_finite()), "step {step} env {i}: {row:?}");
            let (fg, fc) = (og.flags[i] & FLAG_TERMINATED, oc.flags[i] & FLAG_TERMINATED);
            if fg != fc {
                // Only a crossing within f32 rounding of the box may disagree.
                let x = og.final_obs[OBS_DIM * i].max(oc.final_obs[OBS_DIM * i]);
                let near = (x.abs() - 3.0).abs() < 1e-3;
                assert!(near, "step {step} env {i}: terminated gpu {fg} cpu {fc}");
                continue;
            }
            if fg != 0 {
                terminated += 1;
                let f = &og.final_obs[OBS_DIM * i..OBS_DIM * (i + 1)];
                assert!(f.iter().all(|x| x.is_finite()), "final obs {f:?}");
                assert!(f[0] > 3.0 || f[0] < -3.0 || f[1].abs() > 3.0, "the real final state, outside the box: {f:?}");
                assert!((og.reward[i] - oc.reward[i]).abs() <= 1e-4, "terminal reward");
                for k in 0..OBS_DIM {
                    assert!((row[k] - oc.obs[OBS_DIM * i + k]).abs() <= 1e-6, "next episode env {i}");
                }
            }
        }
    }
    assert!(terminated > N / 4, "terminations exercised ({terminated})");
}
