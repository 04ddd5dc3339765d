//! The two transfer paths of the gpu backend give the same bits: kernels writing straight into
//! host-mapped memory (unified-memory adapters, lavapipe's default here) and the staging-copy
//! path every discrete GPU takes (forced here on a second device of the same adapter).
mod gpu_common;

use cspr::config::Config;
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::{BatchedEnv, GpuEnv, Input};
use cspr::gpu::GpuContext;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

#[test]
fn staging_copies_equal_mapped_memory() {
    let Some(shared) = gpu_common::gpu_or_skip("gpu_copy_path") else { return };
    let copy_ctx = Arc::new(GpuContext::from_env_with(false).expect("second device"));
    assert!(!copy_ctx.mappable_primary);
    let mut cfg = Config::default();
    cfg.task.episode_steps = 60; // auto-resets and final observations on both paths
    let n = 1000;
    let mut a_env = GpuEnv::with_context(shared, &cfg, n, GpuEnvOptions::default()).expect("env");
    let mut b_env = GpuEnv::with_context(copy_ctx, &cfg, n, GpuEnvOptions::default()).expect("copy-path env");
    assert!(!b_env.is_mapped_path());
    assert_eq!(a_env.reset(4).expect("reset"), b_env.reset(4).expect("reset"));
    a_env.set_record_tension(true);
    b_env.set_record_tension(true);
    let mut r = ChaCha8Rng::seed_from_u64(4);
    for step in 0..150 {
        let x: Vec<f32> = (0..2 * n).map(|_| r.random_range(-1.0..1.0)).collect();
        let oa = a_env.step(Input::Actions(&x)).expect("step").clone();
        let ob = b_env.step(Input::Actions(&x)).expect("step").clone();
        assert_eq!(oa, ob, "step {step}: mapped ({}) and copy paths differ", a_env.is_mapped_path());
        if step % 50 == 49 {
            let pa = a_env.step_pd(&cfg.control).expect("pd").clone();
            let pb = b_env.step_pd(&cfg.control).expect("pd").clone();
            assert_eq!(pa, pb, "step_pd after step {step}");
        }
    }
    assert_eq!(a_env.snapshot().expect("snapshot"), b_env.snapshot().expect("snapshot"));
}
