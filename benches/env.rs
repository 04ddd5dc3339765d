//! `cargo bench --bench env`: environment steps per second (criterion "elements" = env-steps).
//! * `env_step/{cpu,gpu}-{euler,rk4}/N`: the full `BatchedEnv::step` with host actions (upload,
//!   dispatch, read back obs, rewards, flags, errors);
//! * `env_kernel/gpu-{euler,rk4}/N`: 100 steps of the kernel alone (`GpuEnv::step_kernel_only`,
//!   actions generated on the device, nothing read back until the end);
//! * `env_kernel/cpu-*/N`: the f64 reference step loop without outputs.
//!
//! Without an adapter the gpu groups are skipped with a message. `cspr bench env --json` prints
//! the same numbers as JSON lines (src/bench_env.rs).
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use cspr::bench::env::{bench_gpu_env, cpu_step_loop, step_kernel_only};
use cspr::config::{Config, Integrator};
use cspr::env::dynamics::{EnvState, Params};
use cspr::env::gpu::{GpuEnv, GpuEnvOptions};
use cspr::env::{rng, BatchedEnv, CpuEnv, Input};
use cspr::gpu::GpuContext;
use rand::{Rng, SeedableRng};

const KERNEL_STEPS: u32 = 100;

fn config(integrator: Integrator) -> Config {
    let mut cfg = Config::default();
    cfg.task.integrator = integrator;
    cfg
}

fn name(i: Integrator) -> &'static str {
    match i {
        Integrator::Euler => "euler",
        Integrator::Rk4 => "rk4",
    }
}

fn actions(n: usize) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    (0..2 * n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

fn env_step(c: &mut Criterion) {
    let gpu = GpuContext::shared().map_err(|e| eprintln!("env bench: no GPU adapter, gpu skipped: {e:#}")).ok();
    let mut g = c.benchmark_group("env_step");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    for integrator in [Integrator::Rk4, Integrator::Euler] {
        let cfg = config(integrator);
        for n in [1usize, 1024, 65536] {
            let a = actions(n);
            g.throughput(Throughput::Elements(n as u64));
            let mut cpu = CpuEnv::new(&cfg, n).expect("cpu env");
            g.bench_with_input(BenchmarkId::new(format!("cpu-{}", name(integrator)), n), &n, |b, _| {
                b.iter(|| cpu.step(Input::Actions(&a)).expect("step").reward[0])
            });
            if let Some(ctx) = &gpu {
                let mut env = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("gpu env");
                g.bench_with_input(BenchmarkId::new(format!("gpu-{}", name(integrator)), n), &n, |b, _| {
                    b.iter(|| env.step(Input::Actions(&a)).expect("step").reward[0])
                });
            }
        }
    }
    g.finish();
}

fn env_kernel(c: &mut Criterion) {
    let gpu = GpuContext::shared().ok();
    let mut g = c.benchmark_group("env_kernel");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for integrator in [Integrator::Rk4, Integrator::Euler] {
        let cfg = config(integrator);
        for n in [1024usize, 65536] {
            g.throughput(Throughput::Elements(n as u64 * KERNEL_STEPS as u64));
            let prm = Params::from_config(&cfg);
            let mut states: Vec<EnvState> = (0..n as u32).map(|i| rng::reset_state(0, i, 0, &prm)).collect();
            let a = actions(n);
            g.bench_with_input(BenchmarkId::new(format!("cpu-{}", name(integrator)), n), &n, |b, _| {
                b.iter(|| (0..KERNEL_STEPS).map(|_| cpu_step_loop(&mut states, &a, 0, &prm)).sum::<f64>())
            });
            if let Some(ctx) = &gpu {
                let mut env = bench_gpu_env(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("gpu env");
                g.bench_with_input(BenchmarkId::new(format!("gpu-{}", name(integrator)), n), &n, |b, _| {
                    b.iter(|| step_kernel_only(&mut env, KERNEL_STEPS, KERNEL_STEPS).expect("kernel"))
                });
            }
        }
    }
    g.finish();
}

criterion_group!(benches, env_step, env_kernel);
criterion_main!(benches);
