//! The benchmark's kernel-only path (`bench::env::step_kernel_only`: many steps per invocation,
//! actions generated on the device, state in registers) runs the same physics as the per-step
//! path: replaying its device-generated actions through `BatchedEnv::step` gives the same states,
//! auto-resets included, bit for bit.
mod gpu_common;

use cspr::bench::env::{bench_gpu_env, step_kernel_only};
use cspr::config::{Config, Integrator};
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::rng::pcg_hash;
use cspr::env::{BatchedEnv, GpuEnv, Input};

/// bench.wgsl `bench_action` for env i, episode e, step k under `seed`.
fn bench_action(seed: u64, i: u32, episode: u32, step: u32) -> [f32; 2] {
    let mut h = pcg_hash(!(seed as u32) ^ 0x9E37_79B9);
    h = pcg_hash(h ^ (seed >> 32) as u32);
    h = pcg_hash(h ^ i);
    let key = pcg_hash(h ^ episode);
    let a = pcg_hash(key ^ (0x8000_0000 | step));
    [(a & 0xffff) as f32 / 32768.0 - 1.0, (a >> 16) as f32 / 32768.0 - 1.0]
}

#[test]
fn kernel_only_equals_stepping() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_kernel_only") else { return };
    for integrator in [Integrator::Rk4, Integrator::Euler] {
        let mut cfg = Config::default();
        cfg.task.integrator = integrator;
        cfg.task.episode_steps = 50;
        let n = 500;
        let seed = 0x1234_5678_9abc_def0;
        let mut k_env = bench_gpu_env(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env");
        let mut s_env = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env");
        k_env.reset(seed).expect("reset");
        s_env.reset(seed).expect("reset");
        // 130 steps as 4 dispatches of 30 and one of 10, across two auto-resets.
        step_kernel_only(&mut k_env, 130, 30).expect("kernel only");
        for _ in 0..130 {
            let st = s_env.read_states().expect("states");
            let a: Vec<f32> = st.iter().enumerate().flat_map(|(i, s)| bench_action(seed, i as u32, s.episode, s.step())).collect();
            s_env.step(Input::Actions(&a)).expect("step");
        }
        let (ks, ss) = (k_env.read_states().expect("states"), s_env.read_states().expect("states"));
        let mut worst = 0.0f32;
        for (i, (a, b)) in ks.iter().zip(&ss).enumerate() {
            assert_eq!((a.step(), a.episode), (b.step(), b.episode), "{integrator:?} env {i}: counters");
            assert_eq!(a.target, b.target, "{integrator:?} env {i}: target");
            for (x, y) in a.p.iter().chain(&a.v).zip(b.p.iter().chain(&b.v)) {
                worst = worst.max((x - y).abs());
            }
        }
        // The same f32 operations in both kernels: bit for bit (a compiler contracting them into
        // FMAs differently in the loop would show up here).
        assert_eq!(worst, 0.0, "{integrator:?}: kernel-only and stepped states differ by {worst}");
        assert!(ks.iter().all(|s| s.episode == 2), "two auto-resets in 130 steps of 50");
    }
}
