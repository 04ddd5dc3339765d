//! Snapshot / restore on the GPU: the f32 state widened to f64 and back is exact, so a restored
//! env replays bit for bit (across auto-resets too); a GPU snapshot restores into the CPU
//! reference; tension recording is on only when asked.
mod gpu_common;

use cspr::config::Config;
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input, StepOutput, OBS_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N: usize = 513;

fn actions(seed: u64, steps: usize) -> Vec<Vec<f32>> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..steps).map(|_| (0..2 * N).map(|_| r.random_range(-1.0..1.0)).collect()).collect()
}

/// The outputs that must replay exactly (final_obs only where an episode ended).
fn replayable(o: &StepOutput) -> (Vec<u32>, Vec<u32>, Vec<u32>, Vec<u32>, Vec<u32>) {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let mut fin = Vec::new();
    for i in 0..o.flags.len() {
        if o.done(i) {
            fin.extend(bits(&o.final_obs[OBS_DIM * i..OBS_DIM * (i + 1)]));
        }
    }
    (bits(&o.obs), bits(&o.reward), o.flags.clone(), bits(&o.error), fin)
}

#[test]
fn restore_replays_bit_for_bit() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_snapshot replay") else { return };
    let mut cfg = Config::default();
    cfg.task.episode_steps = 40; // auto-resets inside the replayed stretch
    let mut g = GpuEnv::with_context(ctx.clone(), &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    g.reset(77).expect("reset");
    let a = actions(1, 100);
    for x in &a[..25] {
        g.step(Input::Actions(x)).expect("step");
    }
    let snap = g.snapshot().expect("snapshot");
    assert_eq!(snap.seed, 77);
    assert!(snap.state.iter().all(|&x| (x as f32) as f64 == x), "snapshot values are f32 values widened");
    let first: Vec<_> = a[25..].iter().map(|x| replayable(g.step(Input::Actions(x)).expect("step"))).collect();
    assert!(first.iter().any(|o| !o.4.is_empty()), "the replay crosses an auto-reset");

    // The same env, restored.
    g.restore(&snap).expect("restore");
    assert_eq!(g.snapshot().expect("snapshot"), snap, "restore then snapshot is the identity");
    let again: Vec<_> = a[25..].iter().map(|x| replayable(g.step(Input::Actions(x)).expect("step"))).collect();
    assert!(first == again, "restored env does not replay bit for bit");

    // A fresh env (another seed before) restored from the snapshot: the seed comes with it.
    let mut h = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    h.reset(5).expect("reset");
    h.restore(&snap).expect("restore");
    let other: Vec<_> = a[25..].iter().map(|x| replayable(h.step(Input::Actions(x)).expect("step"))).collect();
    assert!(first == other, "a second env restored from the snapshot does not replay bit for bit");

    let mut wrong = snap.clone();
    wrong.step.pop();
    assert!(g.restore(&wrong).is_err(), "a snapshot of another size is an error");
}

#[test]
fn gpu_snapshot_restores_into_the_cpu_reference() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_snapshot cross-backend") else { return };
    let cfg = Config::default();
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.reset(3).expect("reset");
    let a = actions(2, 60);
    for x in &a[..50] {
        g.step(Input::Actions(x)).expect("step");
    }
    let snap = g.snapshot().expect("snapshot");
    c.restore(&snap).expect("cpu restore");
    assert_eq!(c.snapshot().expect("cpu snapshot"), snap, "the CPU holds the GPU state exactly");
    for x in &a[50..] {
        let og = g.step(Input::Actions(x)).expect("gpu step").clone();
        let oc = c.step(Input::Actions(x)).expect("cpu step").clone();
        assert_eq!(og.flags, oc.flags);
        let d = og.obs.iter().zip(&oc.obs).map(|(p, q)| (p - q).abs()).fold(0.0, f32::max);
        assert!(d < 1e-3, "10 steps from the same state: max obs difference {d}");
    }
}

#[test]
fn tension_recording_on_request() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_snapshot tension recording") else { return };
    let cfg = Config::default();
    let mut g = GpuEnv::with_context(ctx, &cfg, N, GpuEnvOptions::default()).expect("gpu env");
    let mut c = CpuEnv::new(&cfg, N).expect("cpu env");
    g.reset(8).expect("reset");
    c.reset(8).expect("reset");
    let a = actions(3, 3);
    assert!(g.step(Input::Actions(&a[0])).expect("step").tension.is_empty(), "off by default");
    c.step(Input::Actions(&a[0])).expect("step");
    g.set_record_tension(true);
    c.set_record_tension(true);
    let tg = g.step(Input::Actions(&a[1])).expect("step").tension.clone();
    let tc = c.step(Input::Actions(&a[1])).expect("step").tension.clone();
    assert_eq!(tg.len(), 2 * N);
    let d = tg.iter().zip(&tc).map(|(p, q)| (p - q).abs()).fold(0.0, f32::max);
    assert!(d <= 1e-5, "tension t = t_max (a + 1): gpu vs cpu {d}");
    g.set_record_tension(false);
    assert!(g.step(Input::Actions(&a[2])).expect("step").tension.is_empty(), "off again");
}

/// An error belongs to the env and the operation that caused it: a failed operation of one env,
/// or an error raised on the shared device outside every env operation, fails no later operation
/// of that env or of another env on the same device.
#[test]
fn an_error_belongs_to_the_operation_that_caused_it() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu errors") else { return };
    let cfg = Config::default();
    let n = 16;
    let mut a = cspr::bench::env::bench_gpu_env(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env a");
    let mut b = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env b");
    let act = vec![0.2f32; 2 * n];
    a.step(Input::Actions(&act)).expect("a steps");
    b.step(Input::Actions(&act)).expect("b steps");
    // A failing operation of env a: an entry point its program does not have.
    let e = a.dispatch_extra("no_such_kernel", 0, 1).expect_err("an unknown kernel is an error");
    assert!(format!("{e:#}").contains("no_such_kernel"), "{e:#}");
    for _ in 0..3 {
        a.step(Input::Actions(&act)).expect("a goes on after its own failed operation");
        b.step(Input::Actions(&act)).expect("b is not failed by a's error");
    }
    // An error on the shared device outside every env operation (a mapped buffer of 3 bytes).
    let _bad = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("invalid on purpose"),
        size: 3,
        usage: wgpu::BufferUsages::MAP_WRITE,
        mapped_at_creation: true,
    });
    for _ in 0..3 {
        a.step(Input::Actions(&act)).expect("a is not failed by an error outside its operations");
        b.step(Input::Actions(&act)).expect("b is not failed by an error outside its operations");
        b.snapshot().expect("snapshots too");
    }
    // The device recorded that error; it is reported (once) to whoever asks for it.
    assert!(ctx.check_errors().is_err(), "the uncaptured error is kept for check_errors");
    assert!(ctx.check_errors().is_ok(), "and reported once");
}
