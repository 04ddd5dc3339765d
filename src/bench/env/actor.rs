//! `cspr bench env --actor-steps K`: the actor inside the rollout (issue 30 item 3) beside the
//! paths of the parent module, measured side by side per row.
use super::{backend_name, bench_gpu_env, integrator_name, loadavg, rates, time_cpu_kernel, time_full, time_gpu_kernel, timed, warmup, KERNEL_STEPS_PER_DISPATCH};
use crate::config::{Backend, Config, Integrator};
use crate::env::cpu::rollout_host;
use crate::env::gpu::actor::Noise;
use crate::env::gpu::{GpuEnv, GpuEnvOptions};
use crate::env::{BatchedEnv, CpuEnv, ACT_DIM};
use crate::gpu::GpuContext;
use crate::sac::Actor;
use crate::trainer::{device_actor_weights, host_policy};
use anyhow::{Context as _, Result};
use std::io::Write;

/// One row of the actor paths of one backend and batch size, measured side by side (env-steps
/// per second, each with its idle estimate):
/// * `kernel`: the physics alone (as in [`BenchRow`]);
/// * `full`: the per-step path with fixed host actions, no actor (as in [`BenchRow`]);
/// * `host_actor`: the per-step path with the candle actor on the host choosing every step's
///   actions (`env::cpu::rollout_host` with the exploring actor: forward, counter-RNG noise,
///   sample; the transitions gathered as the replay ring takes them), the trainer's path today;
/// * `host_forward`: the host actor's forward and sample alone, on fixed observations;
/// * `device_actor`: gpu only, blocks of `block` steps with the actor on the device
///   (`GpuEnv::actor_rollout_into`: the weights uploaded once, each block one submission and one
///   read back of its transitions, unpacked).
#[derive(Debug, Clone, PartialEq)]
pub struct ActorBenchRow {
    pub backend: Backend,
    pub adapter: String,
    pub integrator: Integrator,
    pub envs: usize,
    pub steps: u32,
    pub block: u32,
    pub actor_sizes: Vec<usize>,
    /// Multiply-adds of one forward pass of the actor: its arithmetic per env step.
    pub actor_macs: usize,
    pub kernel: (f64, Option<f64>),
    pub full: (f64, Option<f64>),
    pub host_actor: (f64, Option<f64>),
    pub host_forward: (f64, Option<f64>),
    pub device_actor: Option<(f64, Option<f64>)>,
    pub loadavg: Option<f64>,
}

impl ActorBenchRow {
    pub fn to_json(&self) -> serde_json::Value {
        let r = |x: Option<(f64, Option<f64>)>| x.map(|x| x.0);
        let e = |x: Option<(f64, Option<f64>)>| x.and_then(|x| x.1);
        serde_json::json!({
            "bench": "actor",
            "backend": backend_name(self.backend),
            "adapter": self.adapter,
            "integrator": integrator_name(self.integrator),
            "envs": self.envs,
            "steps": self.steps,
            "block": self.block,
            "actor_sizes": self.actor_sizes,
            "actor_macs": self.actor_macs,
            "kernel_env_steps_per_s": self.kernel.0,
            "env_steps_per_s": self.full.0,
            "host_actor_env_steps_per_s": self.host_actor.0,
            "host_forward_env_steps_per_s": self.host_forward.0,
            "device_actor_env_steps_per_s": r(self.device_actor),
            "kernel_env_steps_per_s_idle_est": self.kernel.1,
            "env_steps_per_s_idle_est": self.full.1,
            "host_actor_env_steps_per_s_idle_est": self.host_actor.1,
            "host_forward_env_steps_per_s_idle_est": self.host_forward.1,
            "device_actor_env_steps_per_s_idle_est": e(self.device_actor),
            "loadavg": self.loadavg,
        })
    }
}

/// The noise stream of the bench's exploring actor.
const BENCH_NOISE: Noise = Noise { seed: 0xBE9C_4AC7, step0: 0 };

/// The config's actor (fresh weights, seed 0: its arithmetic does not depend on their values).
fn bench_actor(cfg: &Config) -> Result<Actor> {
    let learner = crate::sac::Learner::new(crate::env::OBS_DIM, ACT_DIM, &cfg.sac, &candle_core::Device::Cpu, 0)?;
    Ok(learner.actor().clone())
}

/// `steps` steps of `env` with the host actor choosing the actions (`rollout_host`).
fn time_host_actor(env: &mut dyn BatchedEnv, actor: &Actor, steps: u32) -> Result<(f64, Option<f64>)> {
    let n = env.num_envs();
    let dev = candle_core::Device::Cpu;
    let mut obs = env.reset(0)?;
    let mut policy = host_policy(actor, &dev, true, BENCH_NOISE);
    rollout_host(env, &mut obs, warmup(steps) as usize, &mut policy)?;
    let t = timed(|| rollout_host(env, &mut obs, steps as usize, &mut policy).map(|_| ()))?;
    Ok(rates(n, steps, t))
}

/// The host actor's forward and sample alone, `steps` times on the observations of a reset.
fn time_host_forward(env: &mut dyn BatchedEnv, actor: &Actor, steps: u32) -> Result<(f64, Option<f64>)> {
    let n = env.num_envs();
    let dev = candle_core::Device::Cpu;
    let obs = env.reset(0)?;
    let mut policy = host_policy(actor, &dev, true, BENCH_NOISE);
    policy(&obs, 0)?;
    let t = timed(|| {
        for s in 0..steps {
            std::hint::black_box(policy(&obs, s as usize)?);
        }
        Ok(())
    })?;
    Ok(rates(n, steps, t))
}

/// `steps` steps (rounded up to whole blocks of `block`) with the actor on the device.
fn time_device_actor(env: &mut GpuEnv, actor: &Actor, steps: u32, block: u32) -> Result<(f64, Option<f64>)> {
    let n = env.num_envs();
    env.reset(0)?;
    env.set_actor(&device_actor_weights(actor)?)?;
    let mut tr = crate::env::cpu::Transitions::zeroed(n, block as usize, crate::env::OBS_DIM, ACT_DIM);
    env.actor_rollout_into(block, true, BENCH_NOISE, &mut tr)?;
    let blocks = steps.div_ceil(block);
    let t = timed(|| {
        for b in 0..blocks {
            let noise = Noise { step0: (b + 1) * block, ..BENCH_NOISE };
            env.actor_rollout_into(block, true, noise, &mut tr)?;
        }
        Ok(())
    })?;
    Ok(rates(n, blocks * block, t))
}

/// Measure the actor paths of one backend at `envs` environments (the paper robot).
pub fn bench_actor_one(cfg: &Config, backend: Backend, integrator: Integrator, envs: usize, steps: u32, block: u32) -> Result<ActorBenchRow> {
    let mut cfg = cfg.clone();
    cfg.task.integrator = integrator;
    anyhow::ensure!(cfg.robot.is_planar_two_cable(), "the actor paths are built for the paper robot only (2 cables in the plane)");
    anyhow::ensure!(block >= 1, "--actor-steps must be at least 1");
    let steps = steps.max(1);
    let actor = bench_actor(&cfg)?;
    let w = device_actor_weights(&actor)?;
    let (actor_sizes, actor_macs) = (w.sizes().to_vec(), w.macs());
    let (adapter, kernel, full, host_actor, host_forward, device_actor) = match backend {
        Backend::Cpu => {
            let mut env = CpuEnv::new(&cfg, envs)?;
            let kernel = time_cpu_kernel(&cfg, envs, steps)?;
            let full = time_full(&mut env, steps)?;
            let host_actor = time_host_actor(&mut env, &actor, steps)?;
            let host_forward = time_host_forward(&mut env, &actor, steps)?;
            ("cpu (f64 reference, 1 thread)".to_string(), kernel, full, host_actor, host_forward, None)
        }
        Backend::Gpu => {
            let ctx = GpuContext::shared()?;
            let mut env = bench_gpu_env(ctx.clone(), &cfg, envs, GpuEnvOptions::default())?;
            let per = KERNEL_STEPS_PER_DISPATCH.min(steps);
            let kernel = time_gpu_kernel(&mut env, steps, per)?;
            let full = time_full(&mut env, steps)?;
            let host_actor = time_host_actor(&mut env, &actor, steps)?;
            let host_forward = time_host_forward(&mut env, &actor, steps)?;
            let device_actor = time_device_actor(&mut env, &actor, steps, block)?;
            (ctx.adapter_name(), kernel, full, host_actor, host_forward, Some(device_actor))
        }
    };
    Ok(ActorBenchRow {
        backend,
        adapter,
        integrator,
        envs,
        steps,
        block,
        actor_sizes,
        actor_macs,
        kernel,
        full,
        host_actor,
        host_forward,
        device_actor,
        loadavg: loadavg(),
    })
}

/// `cspr bench env --actor-steps K`: the actor rows ([`ActorBenchRow`]) of every (backend,
/// integrator, envs) combination, one line each.
#[allow(clippy::too_many_arguments)]
pub(super) fn bench_actor_env(
    cfg: &Config,
    envs: &[usize],
    steps: u32,
    backends: &[Backend],
    integrators: &[Integrator],
    block: u32,
    json: bool,
    out: &mut dyn Write,
) -> Result<()> {
    if !json {
        writeln!(
            out,
            "{:<8} {:<6} {:>9} {:>6} {:>6} {:>12} {:>12} {:>12} {:>12} {:>12} {:>5}  adapter",
            "backend", "integ", "envs", "steps", "block", "kernel/s", "full/s", "host actor/s", "host fwd/s", "dev actor/s", "load"
        )?;
    }
    for &backend in backends {
        for &integrator in integrators {
            for &n in envs {
                let row = bench_actor_one(cfg, backend, integrator, n, steps, block).with_context(|| {
                    format!("bench env (actor): {} {} with {n} environments", backend_name(backend), integrator_name(integrator))
                })?;
                if json {
                    writeln!(out, "{}", row.to_json())?;
                } else {
                    let f = |x: Option<(f64, Option<f64>)>| x.map(|k| format!("{:.3e}", k.0)).unwrap_or_else(|| "-".into());
                    writeln!(
                        out,
                        "{:<8} {:<6} {:>9} {:>6} {:>6} {:>12} {:>12} {:>12} {:>12} {:>12} {:>5}  {} (actor {:?}, {} MACs/step)",
                        backend_name(backend),
                        integrator_name(integrator),
                        n,
                        steps,
                        block,
                        f(Some(row.kernel)),
                        f(Some(row.full)),
                        f(Some(row.host_actor)),
                        f(Some(row.host_forward)),
                        f(row.device_actor),
                        row.loadavg.map(|l| format!("{l:.2}")).unwrap_or_else(|| "-".into()),
                        row.adapter,
                        row.actor_sizes,
                        row.actor_macs
                    )?;
                }
                out.flush()?;
            }
        }
    }
    Ok(())
}
