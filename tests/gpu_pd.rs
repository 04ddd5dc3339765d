//! The PD controller in WGSL (shaders/control.wgsl, `BatchedEnv::step_pd`) against src/control.rs
//! driving the CPU reference (`PdController` -> `Input::Tensions`), free running over a whole
//! 4000-step episode and the first step of the next, 1000 environments, both references and
//! both integrators.
//!
//! Tolerances: the closed loop contracts (errors are damped at omega_n = 8 rad/s), so f32
//! rounding does not accumulate: measured worst position deviation 3e-6 m over the episode,
//! tolerance 3e-5 m. Tensions: measured worst 5.5e-3 N, where the allocation is ill-conditioned
//! (targets near the anchor line) or switches edges of the tension box; tolerance 5e-2 N
//! (0.25 % of t_hi). Flags exactly.
mod gpu_common;

use cspr::config::{Config, Integrator, Reference};
use cspr::env::control::PdController;
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input, OBS_DIM};

const N: usize = 1000;
const TOL_POS: f32 = 3e-5;
const TOL_TENSION: f32 = 5e-2;

fn pd_episode(integrator: Integrator, reference: Reference) {
    let name = format!("gpu_pd {integrator:?} {reference:?}");
    let Some(ctx) = gpu_common::gpu_or_skip(&name) else { return };
    let mut cfg = Config::default();
    cfg.task.integrator = integrator;
    cfg.control.reference = reference;
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.reset(11).expect("gpu reset");
    c.reset(11).expect("cpu reset");
    g.set_record_tension(true);
    c.set_record_tension(true);
    let mut pd = PdController::new(&cfg.control, c.states());
    let (mut worst_p, mut worst_t) = (0.0f32, 0.0f32);
    let steps = cfg.task.episode_steps as usize;
    let mut final_errors = Vec::new();
    for step in 0..=steps {
        let og = g.step_pd(&cfg.control).expect("gpu step_pd").clone();
        let t = pd.tensions(c.states(), c.params());
        let oc = c.step(Input::Tensions(&t)).expect("cpu step").clone();
        assert_eq!(og.flags, oc.flags, "{name}: flags at step {step}");
        for i in 0..N {
            let (src_g, src_c) = if og.done(i) { (&og.final_obs, &oc.final_obs) } else { (&og.obs, &oc.obs) };
            let dx = src_g[OBS_DIM * i] - src_c[OBS_DIM * i];
            let dy = src_g[OBS_DIM * i + 1] - src_c[OBS_DIM * i + 1];
            worst_p = worst_p.max((dx * dx + dy * dy).sqrt());
            for k in 0..2 {
                worst_t = worst_t.max((og.tension[2 * i + k] - oc.tension[2 * i + k]).abs());
            }
        }
        if step + 1 == steps {
            final_errors = og.error.clone();
        }
    }
    final_errors.sort_by(|a, b| a.total_cmp(b));
    println!(
        "{name}: worst position deviation {worst_p:.2e} m, worst tension deviation {worst_t:.2e} N; median final error {:.2e} m",
        final_errors[N / 2]
    );
    assert!(worst_p <= TOL_POS, "{name}: position deviation {worst_p}");
    assert!(worst_t <= TOL_TENSION, "{name}: tension deviation {worst_t}");
    // The controller does its job (so the comparison is of a working controller).
    assert!(final_errors[N / 2] < 0.01, "{name}: median final error {}", final_errors[N / 2]);
}

#[test]
fn pd_step_reference_euler() {
    pd_episode(Integrator::Euler, Reference::Step);
}

#[test]
fn pd_step_reference_rk4() {
    pd_episode(Integrator::Rk4, Reference::Step);
}

#[test]
fn pd_quintic_reference_euler() {
    pd_episode(Integrator::Euler, Reference::Quintic);
}

#[test]
fn pd_quintic_reference_rk4() {
    pd_episode(Integrator::Rk4, Reference::Quintic);
}

/// `make_env(cpu).step_pd` is exactly `PdController` -> `Input::Tensions` on a `CpuEnv`, with the
/// controller's starts re-taken after a reset (no adapter needed).
#[test]
fn cpu_backend_step_pd_is_the_control_rs_controller() {
    let mut cfg = Config::default();
    cfg.control.reference = Reference::Quintic;
    cfg.task.episode_steps = 50;
    let n = 64;
    let mut boxed = cspr::env::make_env(&cfg, cspr::config::Backend::Cpu, n).expect("cpu backend");
    let mut c = CpuEnv::new(&cfg, n).expect("cpu env");
    for seed in [1u64, 2] {
        boxed.reset(seed).expect("reset");
        c.reset(seed).expect("reset");
        let mut pd = PdController::new(&cfg.control, c.states());
        for step in 0..120 {
            let ob = boxed.step_pd(&cfg.control).expect("step_pd").clone();
            let t = pd.tensions(c.states(), c.params());
            let oc = c.step(Input::Tensions(&t)).expect("step").clone();
            assert_eq!(ob, oc, "seed {seed} step {step}");
        }
    }
}

/// lavapipe (Mesa 22) inlines a uniform that alone decides a branch and recompiles the shader at
/// every dispatch (2 ms each, measured): every kernel a step uses must cost about what a reset
/// does (the fastest of 30 calls at N = 64; a recompiling kernel is 20-40x slower). The fastest,
/// not the median: other work on the cores (the binary's other GPU tests, a build) only ever adds
/// time to a call, while a recompile is paid by every call, so the minimum still shows it and a
/// loaded machine does not fail the check.
#[test]
fn no_kernel_is_recompiled_per_dispatch() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_pd per-dispatch cost") else { return };
    let fastest = |f: &mut dyn FnMut()| {
        f();
        let t: Vec<f64> = (0..30)
            .map(|_| {
                let t0 = std::time::Instant::now();
                f();
                t0.elapsed().as_secs_f64()
            })
            .collect();
        t.into_iter().fold(f64::INFINITY, f64::min)
    };
    let n = 64;
    for (integrator, reference) in [(Integrator::Rk4, Reference::Quintic), (Integrator::Euler, Reference::Step)] {
        let mut cfg = Config::default();
        cfg.task.integrator = integrator;
        cfg.task.episode_steps = 3; // auto-resets in the loop
        cfg.control.reference = reference;
        let mut g = cspr::bench::env::bench_gpu_env(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("gpu env");
        let base = fastest(&mut || {
            g.reset(1).expect("reset");
        });
        let a = vec![0.3f32; 2 * n];
        let mut costs = vec![];
        for record in [false, true] {
            g.set_record_tension(record);
            costs.push(("actions", record, fastest(&mut || {
                g.step(Input::Actions(&a)).expect("step");
            })));
            costs.push(("tensions", record, fastest(&mut || {
                g.step(Input::Tensions(&a)).expect("step");
            })));
            costs.push(("pd", record, fastest(&mut || {
                g.step_pd(&cfg.control).expect("step_pd");
            })));
        }
        costs.push(("kernel only", false, fastest(&mut || cspr::bench::env::step_kernel_only(&mut g, 5, 5).expect("kernel"))));
        for (what, record, t) in costs {
            assert!(
                t < 8.0 * base + 5e-4,
                "{integrator:?}/{reference:?} {what} (record {record}): {:.0} us per call vs reset {:.0} us: recompiled per dispatch?",
                t * 1e6,
                base * 1e6
            );
        }
    }
}
