//! Resets on the GPU: the counter-based RNG (shaders/rng.wgsl) reproduces src/env/rng.rs bit for
//! bit in its u32 draws; starts and targets then equal the CPU's to f32 rounding (the box
//! mapping lo + u (hi - lo) is evaluated in f32 on the GPU); auto-resets continue the episode
//! counter; `reset_to` is exact; statistics over 65536 environments agree.
mod gpu_common;

use cspr::bench::env::{bench_gpu_env, rng_draws};
use cspr::config::Config;
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::rng::draw_u32;
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input, OBS_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Two f32 ulps at 1: the start/target components lie in [-0.6, 1.5].
const TOL_BOX: f32 = 2.5e-7;

#[test]
fn rng_draws_are_bit_exact() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_reset rng draws") else { return };
    let n = 4000;
    let mut g = bench_gpu_env(ctx, &Config::default(), n, GpuEnvOptions::default()).expect("gpu env");
    let seeds = [0u64, 1, 12345, 0xDEAD_BEEF_CAFE_BABE, u64::MAX, 1 << 32];
    let episodes = [0u32, 1, 7, 65535, u32::MAX];
    for &seed in &seeds {
        for &episode in &episodes {
            let got = rng_draws(&mut g, seed, episode).expect("rng draws");
            assert_eq!(got.len(), 4 * n);
            for (j, &d) in got.iter().enumerate() {
                let (env, k) = ((j / 4) as u32, (j % 4) as u32);
                let want = draw_u32(seed, env, episode, k);
                assert_eq!(d, want, "seed {seed:#x} episode {episode} env {env} draw {k}: gpu {d:#010x} cpu {want:#010x}");
            }
        }
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn reset_matches_cpu_and_its_statistics() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_reset statistics") else { return };
    let cfg = Config::default();
    let n = 65536;
    let mut g = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, n).expect("cpu env");
    for seed in [0u64, 42, 0xFFFF_FFFF_0000_0001] {
        let og = g.reset(seed).expect("gpu reset");
        let oc = c.reset(seed).expect("cpu reset");
        assert_eq!(og.len(), n * OBS_DIM);
        let d = max_abs_diff(&og, &oc);
        assert!(d <= TOL_BOX, "seed {seed}: reset observations differ by {d}");
        // At rest, under zero tension (a = g), exactly.
        for row in og.chunks_exact(OBS_DIM) {
            assert_eq!(&row[2..6], &[0.0, 0.0, 9.81, 0.0]);
        }
        // The same statistics: means of start and target per axis, min/max inside the boxes.
        let stats = |o: &[f32], k: usize| {
            let xs: Vec<f64> = o.chunks_exact(OBS_DIM).map(|r| r[k] as f64).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            let (lo, hi) = xs.iter().fold((f64::MAX, f64::MIN), |(l, h), &x| (l.min(x), h.max(x)));
            (mean, lo, hi)
        };
        for (k, (lo, hi)) in [(0, (0.005, 1.0)), (1, (-0.3, 0.3)), (6, (0.0, 1.0)), (7, (-0.3, 0.3))] {
            let (mg, lg, hg) = stats(&og, k);
            let (mc, _, _) = stats(&oc, k);
            assert!((mg - mc).abs() < 1e-7, "seed {seed} component {k}: mean gpu {mg} cpu {mc}");
            assert!(lg >= lo - 1e-6 && hg <= hi + 1e-6, "component {k} outside [{lo}, {hi}]: [{lg}, {hg}]");
            let mid = 0.5 * (lo + hi);
            assert!((mg - mid).abs() < 0.01 * (hi - lo), "component {k}: mean {mg} far from {mid}");
        }
        // Reproducible, and the seed matters.
        assert_eq!(g.reset(seed).expect("reset"), og);
        assert_ne!(g.reset(seed ^ 1).expect("reset"), og);
    }
}

#[test]
fn auto_resets_follow_the_episode_counter() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_reset auto-reset") else { return };
    let mut cfg = Config::default();
    cfg.task.episode_steps = 7;
    let n = 1000;
    let mut g = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, n).expect("cpu env");
    g.reset(99).expect("gpu reset");
    c.reset(99).expect("cpu reset");
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let mut resets = 0;
    for step in 0..30 {
        let a: Vec<f32> = (0..2 * n).map(|_| r.random_range(-1.0..1.0)).collect();
        let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
        assert_eq!(og.flags, oc.flags, "step {step}");
        let ends = (step + 1) % 7 == 0;
        for i in 0..n {
            assert_eq!(og.done(i), ends, "step {step} env {i}: truncation every 7 steps");
            if ends {
                let (rg, rc) = (&og.obs[OBS_DIM * i..OBS_DIM * (i + 1)], &oc.obs[OBS_DIM * i..OBS_DIM * (i + 1)]);
                assert!(max_abs_diff(rg, rc) <= TOL_BOX, "step {step} env {i}: new episode {rg:?} vs cpu {rc:?}");
                resets += 1;
            }
        }
        let (sg, sc) = (g.snapshot().expect("snapshot"), c.snapshot().expect("snapshot"));
        assert_eq!(sg.step, sc.step, "step counters at step {step}");
        assert_eq!(sg.episode, sc.episode, "episode counters at step {step}");
    }
    assert_eq!(resets, 4 * n);
}

#[test]
fn reset_to_is_exact_and_later_resets_use_the_seed() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_reset reset_to") else { return };
    let mut cfg = Config::default();
    cfg.task.episode_steps = 5;
    let n = 777;
    let mut g = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, n).expect("cpu env");
    g.reset(2024).expect("gpu reset");
    c.reset(2024).expect("cpu reset");
    let mut r = ChaCha8Rng::seed_from_u64(6);
    // Some starts outside the walls (clamped onto them), targets anywhere.
    let starts: Vec<[f64; 2]> = (0..n).map(|_| [r.random_range(-0.5..2.0), r.random_range(-1.0..1.0)]).collect();
    let targets: Vec<[f64; 2]> = (0..n).map(|_| [r.random_range(0.0..1.0), r.random_range(-0.3..0.3)]).collect();
    let og = g.reset_to(&starts, &targets).expect("gpu reset_to");
    let oc = c.reset_to(&starts, &targets).expect("cpu reset_to");
    assert_eq!(og, oc, "reset_to: the same f64 start state, rounded once");
    assert!(g.reset_to(&starts[1..], &targets[1..]).is_err(), "wrong length is an error");
    for step in 0..5 {
        let a = vec![0.0f32; 2 * n];
        let og = g.step(Input::Actions(&a)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(&a)).expect("cpu step").clone();
        if step == 4 {
            assert!(og.flags.iter().all(|&f| f == 2), "truncation after 5 steps");
            assert!(max_abs_diff(&og.obs, &oc.obs) <= TOL_BOX, "episode 1 from seed 2024");
        }
    }
}
