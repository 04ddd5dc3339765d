//! Batch sizes: 1,048,576 environments on one device (checked against the CPU reference), a
//! batch that needs a 2-D dispatch (more workgroups than one dimension allows), and a batch
//! the adapter cannot hold, refused with a message that names the limit.
mod gpu_common;

use cspr::config::Config;
use cspr::env::gpu::{dispatch_size, max_envs_for_limits, GpuEnvOptions};
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn a_million_environments() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_large 1M") else { return };
    let cfg = Config::default();
    let n = 1 << 20;
    let mut g = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions::default()).expect("1,048,576 environments");
    let mut c = CpuEnv::new(&cfg, n).expect("cpu env");
    let og = g.reset(1).expect("reset");
    let oc = c.reset(1).expect("reset");
    assert_eq!(og.len(), 8 * n);
    let d = og.iter().zip(&oc).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(d <= 2.5e-7, "reset of 1M envs: {d}");
    let mut r = ChaCha8Rng::seed_from_u64(4);
    for step in 0..3 {
        let a: Vec<f32> = (0..2 * n).map(|_| r.random_range(-1.0..1.0)).collect();
        let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
        assert_eq!(og.flags, oc.flags, "step {step}");
        // Positions, velocities and targets to f32 rounding; accelerations relative to their
        // size (next to an anchor the cable direction, hence a, is ill-conditioned in f32).
        for (i, (rg, rc)) in og.obs.chunks_exact(8).zip(oc.obs.chunks_exact(8)).enumerate() {
            for k in [0, 1, 2, 3, 6, 7] {
                assert!((rg[k] - rc[k]).abs() <= 1e-5, "step {step} env {i} obs[{k}]: {rg:?} vs cpu {rc:?}");
            }
            for k in [4, 5] {
                assert!((rg[k] - rc[k]).abs() <= 1e-4 * (1.0 + rc[k].abs()), "step {step} env {i} obs[{k}]: {rg:?} vs {rc:?}");
            }
        }
        // The last environment is stepped too (bounds and dispatch cover all of them).
        assert_ne!(og.obs[8 * (n - 1)..8 * (n - 1) + 4], [0.0; 4]);
    }
}

#[test]
fn two_dimensional_dispatch_covers_every_environment() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_large 2-D dispatch") else { return };
    let cfg = Config::default();
    let n = 70_000;
    let max = ctx.device.limits().max_compute_workgroups_per_dimension;
    assert!(dispatch_size(n as u64, 1, max).map(|(_, y)| y > 1).unwrap_or(false) || max as usize >= n);
    let mut flat = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("wg 64");
    let mut tall = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions { workgroup_size: 1, ..Default::default() }).expect("wg 1");
    assert_eq!(flat.reset(9).expect("reset"), tall.reset(9).expect("reset"));
    let mut r = ChaCha8Rng::seed_from_u64(8);
    for _ in 0..5 {
        let a: Vec<f32> = (0..2 * n).map(|_| r.random_range(-1.0..1.0)).collect();
        let of = flat.step(Input::Actions(&a)).expect("step").clone();
        let ot = tall.step(Input::Actions(&a)).expect("step").clone();
        assert_eq!(of, ot, "workgroup size 1 (2-D dispatch) and 64 (1-D) give the same step");
    }
    assert_eq!(flat.snapshot().expect("snapshot"), tall.snapshot().expect("snapshot"));
}

#[test]
fn too_many_environments_is_a_clear_error() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_large refusal") else { return };
    let max = max_envs_for_limits(&ctx.device.limits());
    assert!(max >= 1 << 20, "this adapter cannot serve 1,048,576 environments (max {max})");
    let cfg = Config::default();
    let err = match GpuEnv::with_context(ctx, &cfg, max + 1, GpuEnvOptions::default()) {
        Ok(_) => panic!("{} environments accepted beyond the limit", max + 1),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains(&format!("at most {max}")), "{err}");
    assert!(err.contains("max_storage_buffer_binding_size") || err.contains("max_buffer_size"), "{err}");
    println!("refusal: {err}");
}
