//! The SAC actor inside the rollout (`env::gpu::actor`, shaders/actor.wgsl) against the candle
//! actor and the host's schedule of the same K steps (`env::cpu::rollout_host`):
//! - the device's head (mean, log-std) and actions, deterministic and sampled for the same
//!   counter-RNG noise, within f32 tolerance of the candle actor's;
//! - the noise itself: the device's draws against `env::cpu::actor_noise` (through the sampled
//!   actions of a zero-mean actor), and standard normal in its moments;
//! - a K-step rollout on the device against the host actor stepping the gpu backend (same f32
//!   physics) and the cpu backend (the f64 reference), auto-resets inside the block included;
//! - one block of K steps equal to blocks of fewer steps, and the state it leaves equal to the
//!   env's per-step path.
//! On lavapipe (`CI=true` makes a missing adapter a failure); small env counts.
mod gpu_common;

use candle_core::{Device, Tensor};
use cspr::config::{Activation, Config};
use cspr::env::cpu::{actor_noise, rollout_host, Transitions};
use cspr::env::gpu::actor::Noise;
use cspr::env::gpu::GpuEnvOptions;
use cspr::env::{BatchedEnv, CpuEnv, GpuEnv, Input, ACT_DIM, FLAG_TERMINATED, FLAG_TRUNCATED, OBS_DIM};
use cspr::sac::{Actor, Learner};
use cspr::trainer::{device_actor_weights, host_policy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn paper_config() -> Config {
    Config::from_file(std::path::Path::new("configs/paper-r3.toml")).expect("configs/paper-r3.toml")
}

/// A learner's actor of `cfg`'s shape with weights drawn wide enough that means, log-stds
/// (some beyond the clamp) and hidden units (some dead) all vary over the observations.
fn random_actor(cfg: &Config, seed: u64) -> Actor {
    let learner = Learner::new(OBS_DIM, ACT_DIM, &cfg.sac, &Device::Cpu, seed).expect("learner");
    let mut actor = learner.actor().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let params: Vec<Tensor> = actor
        .mlp()
        .params()
        .iter()
        .map(|p| {
            let dims = p.dims().to_vec();
            let scale = 1.5 / (dims[1] as f32).sqrt();
            let v: Vec<f32> = (0..p.elem_count()).map(|_| rng.random_range(-1.0f32..1.0) * scale).collect();
            Tensor::from_vec(v, dims, &Device::Cpu).expect("tensor")
        })
        .collect();
    actor.set_params(params).expect("params");
    actor
}

/// Random actions for `steps` steps of the per-step path, so that velocities and accelerations
/// of the observations are not those of a reset.
fn wander(env: &mut dyn BatchedEnv, steps: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = env.num_envs();
    let mut obs = Vec::new();
    for _ in 0..steps {
        let a: Vec<f32> = (0..n * ACT_DIM).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        obs = env.step(Input::Actions(&a)).expect("step").obs.clone();
    }
    obs
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn the_device_actor_computes_the_candle_actors_head_and_actions() {
    let Some(ctx) = gpu_common::gpu_or_skip("device_actor forward") else { return };
    let noise = Noise { seed: 0xA11CE, step0: 17 };
    for (activation, hidden) in [(Activation::Relu, vec![256, 256]), (Activation::Tanh, vec![128, 200]), (Activation::Relu, vec![30, 6])] {
        let mut cfg = paper_config();
        cfg.sac.activation = activation;
        cfg.sac.actor_hidden = hidden.clone();
        let actor = random_actor(&cfg, 5);
        let n = 96;
        let mut env = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env");
        env.reset(3).expect("reset");
        let obs = wander(&mut env, 7, 1);
        env.set_actor(&device_actor_weights(&actor).expect("weights")).expect("upload");
        let o = Tensor::from_slice(&obs, (n, OBS_DIM), &Device::Cpu).unwrap();
        let head: Vec<f32> = actor.head(&o).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let det: Vec<f32> = actor.deterministic(&o).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let sampled = host_policy(&actor, &Device::Cpu, true, noise)(&obs, 0).unwrap();

        let (d_head, d_det) = env.actor_forward(false, noise).expect("device forward");
        let (_, d_sampled) = env.actor_forward(true, noise).expect("device forward");
        let scale = head.iter().fold(1.0f32, |m, x| m.max(x.abs()));
        let (eh, ed, es) = (max_abs_diff(&head, &d_head), max_abs_diff(&det, &d_det), max_abs_diff(&sampled, &d_sampled));
        eprintln!("{activation:?} {hidden:?}: head {eh:.2e} (scale {scale:.2}), deterministic {ed:.2e}, sampled {es:.2e}");
        // f32 sums in another order (and the device's exp/tanh/log): a few ulps of the scale.
        assert!(eh <= 2e-5 * scale, "{activation:?} {hidden:?}: head differs by {eh} (scale {scale})");
        assert!(ed <= 2e-5 && es <= 2e-5, "{activation:?} {hidden:?}: actions differ by {ed} / {es}");
        // The sample is not the mode: the noise reached it, and the clamp is exercised.
        assert!(max_abs_diff(&det, &sampled) > 0.1, "sampled actions equal the deterministic ones");
        if activation == Activation::Relu && hidden[0] == 256 {
            let ls_hi = head.chunks(4).filter(|h| h[2] > 2.0 || h[3] > 2.0).count();
            assert!(ls_hi > 0, "no log-std beyond the clamp: the test is weak");
        }
    }
}

#[test]
fn the_device_noise_is_the_hosts_counter_noise() {
    let Some(ctx) = gpu_common::gpu_or_skip("device_actor noise") else { return };
    // An actor whose head is (0, 0, 0, 0): the sampled action is tanh(eps), so the device's
    // noise is read back through it.
    let cfg = paper_config();
    let mut actor = random_actor(&cfg, 9);
    let zeroed: Vec<Tensor> = actor.mlp().params().iter().map(|p| p.zeros_like().unwrap()).collect();
    actor.set_params(zeroed).unwrap();
    let n = 4096;
    let mut env = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions::default()).expect("env");
    env.set_actor(&device_actor_weights(&actor).unwrap()).unwrap();
    let noise = Noise { seed: 0x1234_5678_9ABC_DEF0, step0: 4_000_000_000 };
    let (_, a) = env.actor_forward(true, noise).unwrap();
    let mut worst = 0.0f32;
    let (mut sum, mut sq) = (0.0f64, 0.0f64);
    for i in 0..n {
        let mut eps = [0.0f32; 2];
        actor_noise(noise.seed, i as u32, noise.step0, &mut eps);
        for j in 0..2 {
            let dev = a[2 * i + j].clamp(-0.999_999, 0.999_999).atanh();
            let host = eps[j];
            if host.abs() < 3.0 {
                worst = worst.max((dev - host).abs());
            }
            sum += host as f64;
            sq += (host as f64).powi(2);
        }
    }
    let m = 2.0 * n as f64;
    let (mean, var) = (sum / m, sq / m - (sum / m).powi(2));
    eprintln!("noise: device vs host {worst:.2e}; host mean {mean:.4}, variance {var:.4}");
    assert!(worst < 1e-4, "device and host noise differ by {worst}");
    // 8192 draws: the mean's standard error is 0.011, the variance's 0.016.
    assert!(mean.abs() < 0.05 && (var - 1.0).abs() < 0.07, "noise mean {mean}, variance {var}");
}

/// The largest difference relative to max(1, |b|) (observations hold accelerations of tens of
/// m/s^2 beside positions of tenths of a metre).
fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs() / y.abs().max(1.0)).fold(0.0, f32::max)
}

/// Transitions of one block compared field by field: (worst obs / next-obs relative difference,
/// worst action and reward difference, flags equal).
fn compare(a: &Transitions, b: &Transitions) -> (f32, f32, f32, bool) {
    let o = max_rel_diff(&a.obs, &b.obs).max(max_rel_diff(&a.next_obs, &b.next_obs)).max(max_rel_diff(&a.last_obs, &b.last_obs));
    (o, max_abs_diff(&a.action, &b.action), max_abs_diff(&a.reward, &b.reward), a.flags == b.flags)
}

#[test]
fn a_k_step_block_on_the_device_is_the_hosts_schedule() {
    let Some(ctx) = gpu_common::gpu_or_skip("device_actor rollout") else { return };
    let mut cfg = paper_config();
    // Episodes of 20 steps: two auto-resets inside a block of 48.
    cfg.task.episode_steps = 20;
    let n = 64;
    let k = 48;
    let seed = 11;
    let actor = random_actor(&cfg, 21);
    let weights = device_actor_weights(&actor).unwrap();
    for explore in [false, true] {
        let noise = Noise { seed: 0xBEEF, step0: 1000 };
        let mut dev = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env");
        let obs0 = dev.reset(seed).unwrap();
        dev.set_actor(&weights).unwrap();
        let on_device = dev.actor_rollout(k as u32, explore, noise).unwrap();

        // The host's actor on the gpu backend's per-step path: the same f32 physics.
        let mut gpu = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).expect("env");
        let mut obs = gpu.reset(seed).unwrap();
        assert_eq!(obs, obs0);
        let on_gpu_host = rollout_host(&mut gpu, &mut obs, k, &mut host_policy(&actor, &Device::Cpu, explore, noise)).unwrap();
        // The host's actor on the f64 reference.
        let mut cpu = CpuEnv::new(&cfg, n).unwrap();
        let mut obs_c = cpu.reset(seed).unwrap();
        let on_cpu = rollout_host(&mut cpu, &mut obs_c, k, &mut host_policy(&actor, &Device::Cpu, explore, noise)).unwrap();

        let done = on_device.flags.iter().filter(|f| *f & (FLAG_TERMINATED | FLAG_TRUNCATED) != 0).count();
        assert_eq!(done, 2 * n, "explore {explore}: every env ends two episodes in the block");
        let (o, a, r, flags) = compare(&on_device, &on_gpu_host);
        eprintln!("explore {explore}: device vs host actor on the gpu backend: obs {o:.2e}, action {a:.2e}, reward {r:.2e}");
        assert!(flags, "explore {explore}: flags differ (device vs host on the gpu backend)");
        // A few ulps per step of the actor's sums, carried and grown by 48 closed-loop steps of
        // a wide random policy: 1e-5..1e-4 measured.
        assert!(o < 1e-3 && a < 1e-3 && r < 1e-3, "explore {explore}: device vs host on the gpu backend: {o} {a} {r}");
        let (o, a, r, flags) = compare(&on_device, &on_cpu);
        eprintln!("explore {explore}: device vs the f64 reference: obs {o:.2e}, action {a:.2e}, reward {r:.2e}");
        assert!(flags, "explore {explore}: flags differ (device vs cpu reference)");
        assert!(o < 1e-3 && a < 1e-3 && r < 1e-3, "explore {explore}: device vs cpu reference: {o} {a} {r}");

        // Where the block leaves the envs: the states the per-step path left, and the last
        // observations those states give.
        let (sd, sg) = (dev.read_states().unwrap(), gpu.read_states().unwrap());
        for (i, (x, y)) in sd.iter().zip(&sg).enumerate() {
            assert_eq!((x.step(), x.episode, x.target), (y.step(), y.episode, y.target), "env {i}: counters");
            assert!(max_abs_diff(&[x.p[0], x.p[1], x.v[0], x.v[1]], &[y.p[0], y.p[1], y.v[0], y.v[1]]) < 1e-3, "env {i}: state");
        }
        let stepped = dev.step(Input::Actions(&vec![0.0; n * ACT_DIM])).unwrap().obs.clone();
        let stepped_host = gpu.step(Input::Actions(&vec![0.0; n * ACT_DIM])).unwrap().obs.clone();
        assert!(max_rel_diff(&stepped, &stepped_host) < 1e-3, "explore {explore}: the per-step path continues from the block");
    }
}

#[test]
fn one_block_of_k_steps_equals_shorter_blocks() {
    let Some(ctx) = gpu_common::gpu_or_skip("device_actor blocks") else { return };
    let mut cfg = paper_config();
    cfg.task.episode_steps = 25;
    let (n, seed) = (40, 2);
    let actor = random_actor(&cfg, 4);
    let weights = device_actor_weights(&actor).unwrap();
    let mut one = GpuEnv::with_context(ctx.clone(), &cfg, n, GpuEnvOptions::default()).unwrap();
    one.reset(seed).unwrap();
    one.set_actor(&weights).unwrap();
    let whole = one.actor_rollout(30, true, Noise { seed: 7, step0: 0 }).unwrap();
    let mut three = GpuEnv::with_context(ctx, &cfg, n, GpuEnvOptions::default()).unwrap();
    three.reset(seed).unwrap();
    three.set_actor(&weights).unwrap();
    let parts: Vec<Transitions> = (0..3).map(|b| three.actor_rollout(10, true, Noise { seed: 7, step0: 10 * b }).unwrap()).collect();
    let cat = |f: fn(&Transitions) -> &Vec<f32>| parts.iter().flat_map(|p| f(p).clone()).collect::<Vec<f32>>();
    assert_eq!(cat(|t| &t.obs), whole.obs, "observations");
    assert_eq!(cat(|t| &t.action), whole.action, "actions");
    assert_eq!(cat(|t| &t.reward), whole.reward, "rewards");
    assert_eq!(cat(|t| &t.next_obs), whole.next_obs, "next observations");
    assert_eq!(parts.iter().flat_map(|p| p.flags.clone()).collect::<Vec<u32>>(), whole.flags, "flags");
    assert_eq!(parts[2].last_obs, whole.last_obs);
}


#[test]
fn the_actor_bench_measures_every_path_and_refuses_bad_input() {
    let Some(_ctx) = gpu_common::gpu_or_skip("device_actor bench") else { return };
    let cfg = paper_config();
    for backend in [cspr::config::Backend::Gpu, cspr::config::Backend::Cpu] {
        let row = cspr::bench::env::bench_actor_one(&cfg, backend, cspr::config::Integrator::Rk4, 16, 4, 2).expect("bench row");
        // The paper's actor: 8 x 256 + 256 x 256 + 256 x 4 multiply-adds a step.
        assert_eq!((row.actor_sizes.clone(), row.actor_macs), (vec![8, 256, 256, 4], 8 * 256 + 256 * 256 + 256 * 4));
        let rates = [row.kernel.0, row.full.0, row.host_actor.0, row.host_forward.0];
        assert!(rates.iter().all(|r| r.is_finite() && *r > 0.0), "{backend:?}: {rates:?}");
        assert_eq!(row.device_actor.is_some(), backend == cspr::config::Backend::Gpu, "{backend:?}");
        assert!(row.device_actor.is_none_or(|d| d.0.is_finite() && d.0 > 0.0));
    }
    let bin = env!("CARGO_BIN_EXE_cspr");
    for (config, steps, needle) in [("configs/paper-r3.toml", "0", "at least one step"), ("configs/spatial-4cable.toml", "2", "paper robot only")] {
        let out = std::process::Command::new(bin)
            .args(["bench", "env", "--config", config, "--envs", "4", "--steps", "1", "--backend", "cpu", "--actor-steps", steps])
            .output()
            .expect("run cspr");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{config} --actor-steps {steps}: {err}");
        assert!(err.contains("--actor-steps") && err.contains(needle), "{err}");
        assert!(out.stdout.is_empty(), "nothing printed before the refusal");
    }
}
