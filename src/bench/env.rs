//! `cspr bench env`: environment throughput of each backend, integrator and batch size.
//!
//! Two numbers per row, in environment steps per second (N environments x steps / seconds):
//! * `env_steps_per_s`: the full per-step path the trainer uses, `BatchedEnv::step` with host
//!   actions: upload the actions, dispatch, read back obs, rewards, flags and errors (and the
//!   final observations when episodes end);
//! * `kernel_env_steps_per_s`: the physics alone. gpu: `GpuEnv::step_kernel_only`, actions
//!   generated on the device, `kernel_steps_per_dispatch` steps per invocation with the state in
//!   registers, nothing read back until the end. cpu: the f64 step loop (`action::step` with
//!   auto-reset) over the states, without building any output.
//!
//! One JSON object per line with `--json`, else an aligned table.
//!
//! On Linux each rate also comes as `*_idle_est`: the rate this machine would give without
//! other load, from the on-CPU time of each thread of the process (`/proc/self/task/*/schedstat`):
//! the calling thread's time (host work, serial with the device's) plus the other threads' time
//! (lavapipe's workers, or a GPU driver's) spread over the cores. Wall-clock rates on a shared
//! machine fall with other processes' load; these do much less (given for runs of 0.1 s and more:
//! the per-thread clocks advance at scheduler ticks). `loadavg` is the 1-minute load average when
//! the row was measured.
use crate::config::{Backend, Config, Integrator};
use crate::env::dynamics::{EnvState, Params};
use crate::env::gpu::{GpuEnv, GpuEnvOptions, GpuEnvState};
use crate::env::robot::{self, RState, Robot};
use crate::env::{rng, BatchedEnv, CpuEnv, Input, RobotEnv, ACT_DIM};
use crate::gpu::GpuContext;
use std::sync::Arc;

mod actor;
use actor::bench_actor_env;
pub use actor::{bench_actor_one, ActorBenchRow};
use anyhow::{Context as _, Result};
use rand::{Rng, SeedableRng};
use std::io::Write;
use std::time::Instant;

/// Steps per invocation of the gpu kernel-only path (capped by the number of steps). Long
/// dispatches are fine on lavapipe; a desktop GPU's watchdog allows seconds per dispatch.
pub const KERNEL_STEPS_PER_DISPATCH: u32 = 100;

/// One measured row.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchRow {
    pub backend: Backend,
    pub adapter: String,
    pub integrator: Integrator,
    pub envs: usize,
    pub steps: u32,
    pub env_steps_per_s: f64,
    pub kernel_env_steps_per_s: Option<f64>,
    pub kernel_steps_per_dispatch: Option<u32>,
    pub workgroup_size: Option<u32>,
    /// gpu: the kernel writes into host-mapped memory (no staging copy).
    pub mapped: Option<bool>,
    /// `env_steps_per_s` without other load (see the module doc); Linux only.
    pub env_steps_per_s_idle_est: Option<f64>,
    /// `kernel_env_steps_per_s` without other load; Linux only.
    pub kernel_env_steps_per_s_idle_est: Option<f64>,
    /// 1-minute load average when measured (Linux).
    pub loadavg: Option<f64>,
}

fn backend_name(b: Backend) -> &'static str {
    match b {
        Backend::Gpu => "gpu",
        Backend::Cpu => "cpu",
    }
}

fn integrator_name(i: Integrator) -> &'static str {
    match i {
        Integrator::Euler => "euler",
        Integrator::Rk4 => "rk4",
    }
}

impl BenchRow {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "backend": backend_name(self.backend),
            "adapter": self.adapter,
            "integrator": integrator_name(self.integrator),
            "envs": self.envs,
            "steps": self.steps,
            "env_steps_per_s": self.env_steps_per_s,
            "kernel_env_steps_per_s": self.kernel_env_steps_per_s,
            "kernel_steps_per_dispatch": self.kernel_steps_per_dispatch,
            "workgroup_size": self.workgroup_size,
            "mapped": self.mapped,
            "env_steps_per_s_idle_est": self.env_steps_per_s_idle_est,
            "kernel_env_steps_per_s_idle_est": self.kernel_env_steps_per_s_idle_est,
            "loadavg": self.loadavg,
        })
    }
}

/// Fixed random actions in [-1, 1] for `n` environments.
fn bench_actions(n: usize, act_dim: usize) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(0x5EED);
    (0..n * act_dim).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

/// On-CPU seconds of every thread of this process, by thread id (Linux).
fn thread_cpu_seconds() -> Option<Vec<(String, f64)>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc/self/task").ok()? {
        let path = e.ok()?.path();
        let tid = path.file_name()?.to_string_lossy().to_string();
        let text = std::fs::read_to_string(path.join("schedstat")).ok()?;
        let ns: f64 = text.split_whitespace().next()?.parse().ok()?;
        out.push((tid, ns * 1e-9));
    }
    Some(out)
}

fn this_thread_id() -> Option<String> {
    std::fs::read_link("/proc/thread-self").ok().and_then(|p| p.file_name().map(|f| f.to_string_lossy().to_string()))
}

/// Wall seconds of `f` and the idle-machine estimate of its duration (module doc).
fn timed(f: impl FnOnce() -> Result<()>) -> Result<(f64, Option<f64>)> {
    let before = thread_cpu_seconds();
    let t0 = Instant::now();
    f()?;
    let wall = t0.elapsed().as_secs_f64();
    let est = (|| {
        let (before, after, me) = (before?, thread_cpu_seconds()?, this_thread_id()?);
        let cores = std::thread::available_parallelism().map(|c| c.get()).unwrap_or(1) as f64;
        let (mut mine, mut others) = (0.0, 0.0);
        for (tid, t) in &after {
            let t0 = before.iter().find(|(b, _)| b == tid).map(|(_, x)| *x).unwrap_or(0.0);
            if *tid == me {
                mine += t - t0;
            } else {
                others += t - t0;
            }
        }
        let est = mine + others / cores;
        // The per-thread clocks advance at scheduler ticks (a few ms): too coarse below this.
        (est > 0.0 && wall >= MIN_EST_WALL_S).then_some(est)
    })();
    Ok((wall, est))
}

/// Shortest measurement with an idle estimate (seconds).
const MIN_EST_WALL_S: f64 = 0.1;

fn loadavg() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// Warm-up steps before timing (pipelines compiled, caches warm).
fn warmup(steps: u32) -> u32 {
    (steps / 10).clamp(1, 10)
}

/// Rates (wall, idle estimate) of `steps` steps of `n` environments taking (wall, est) seconds.
fn rates(n: usize, steps: u32, (wall, est): (f64, Option<f64>)) -> (f64, Option<f64>) {
    let work = n as f64 * steps as f64;
    (work / wall, est.map(|e| work / e))
}

/// Time `steps` full steps of `env`: (wall rate, idle-estimate rate).
fn time_full(env: &mut dyn BatchedEnv, steps: u32) -> Result<(f64, Option<f64>)> {
    let n = env.num_envs();
    let actions = bench_actions(n, env.act_dim());
    env.reset(0)?;
    for _ in 0..warmup(steps) {
        env.step(Input::Actions(&actions))?;
    }
    let t = timed(|| {
        for _ in 0..steps {
            env.step(Input::Actions(&actions))?;
        }
        Ok(())
    })?;
    Ok(rates(n, steps, t))
}

/// The cpu kernel: the reference step loop without outputs (one thread).
pub fn cpu_step_loop(states: &mut [EnvState], actions: &[f32], seed: u64, prm: &Params) -> f64 {
    let mut total = 0.0;
    for (i, s) in states.iter_mut().enumerate() {
        let r = crate::env::action::step(s, [actions[2 * i] as f64, actions[2 * i + 1] as f64], prm);
        total += r.reward;
        if r.terminated || r.truncated {
            *s = rng::reset_state(seed, i as u32, s.episode + 1, prm);
        }
    }
    total
}

/// The cpu kernel of any robot (`env/robot.rs`): its step loop without outputs (one thread).
pub fn robot_step_loop(states: &mut [RState], actions: &[f32], seed: u64, r: &Robot) -> f64 {
    let w = r.act_dim();
    let mut a = [0.0f64; 8];
    let mut total = 0.0;
    for (i, s) in states.iter_mut().enumerate() {
        for k in 0..w {
            a[k] = actions[w * i + k] as f64;
        }
        let res = robot::step(s, &a[..w], r);
        total += res.reward;
        if res.terminated || res.truncated {
            *s = robot::reset_state(seed, i as u32, s.episode + 1, r);
        }
    }
    total
}

fn time_robot_kernel(cfg: &Config, n: usize, steps: u32) -> Result<(f64, Option<f64>)> {
    let r = Robot::from_config(cfg)?;
    let mut states: Vec<RState> = (0..n as u32).map(|i| robot::reset_state(0, i, 0, &r)).collect();
    let actions = bench_actions(n, r.act_dim());
    let mut sink = 0.0;
    for _ in 0..warmup(steps) {
        sink += robot_step_loop(&mut states, &actions, 0, &r);
    }
    let t = timed(|| {
        for _ in 0..steps {
            sink += robot_step_loop(&mut states, &actions, 0, &r);
        }
        Ok(())
    })?;
    std::hint::black_box(sink);
    Ok(rates(n, steps, t))
}

fn time_cpu_kernel(cfg: &Config, n: usize, steps: u32) -> Result<(f64, Option<f64>)> {
    let prm = Params::from_config(cfg);
    let mut states: Vec<EnvState> = (0..n as u32).map(|i| rng::reset_state(0, i, 0, &prm)).collect();
    let actions = bench_actions(n, ACT_DIM);
    let mut sink = 0.0;
    for _ in 0..warmup(steps) {
        sink += cpu_step_loop(&mut states, &actions, 0, &prm);
    }
    let t = timed(|| {
        for _ in 0..steps {
            sink += cpu_step_loop(&mut states, &actions, 0, &prm);
        }
        Ok(())
    })?;
    std::hint::black_box(sink);
    Ok(rates(n, steps, t))
}

/// The benchmark and test kernels (`shaders/bench.wgsl`), appended to an env's program by
/// [`bench_gpu_env`].
pub const BENCH_WGSL: (&str, &str) = ("bench.wgsl", include_str!("../../shaders/bench.wgsl"));

/// A `GpuEnv` whose program also holds the bench and test kernels (`BENCH_WGSL`).
pub fn bench_gpu_env(ctx: Arc<GpuContext>, cfg: &Config, envs: usize, opts: GpuEnvOptions) -> Result<GpuEnv> {
    GpuEnv::with_context(ctx, cfg, envs, GpuEnvOptions { extra_wgsl: Some(BENCH_WGSL), ..opts })
}

/// The physics alone: `steps` steps of every environment of `env` (built by [`bench_gpu_env`])
/// with actions generated on the device (`bench_action`), `steps_per_dispatch` steps per
/// invocation with the state in registers, every dispatch in one submission per chunk size,
/// nothing read back; waits for the device. Full step semantics (walls, reward, auto-reset);
/// the outputs on the device hold the sums of the last dispatch afterwards.
pub fn step_kernel_only(env: &mut GpuEnv, steps: u32, steps_per_dispatch: u32) -> Result<()> {
    let k = steps_per_dispatch.clamp(1, steps.max(1));
    let (full, rem) = (steps / k, steps % k);
    for (count, per) in [(full, k), (u32::from(rem > 0), rem)] {
        if count > 0 {
            env.dispatch_extra("bench_main", per, count)?;
        }
    }
    Ok(())
}

/// Draws `draw_u32(seed, env, episode, k)` computed on the device for every env and k = 0..4,
/// in that order (tests hold them against `env::rng`); `env` built by [`bench_gpu_env`]. The
/// env's state is kept.
pub fn rng_draws(env: &mut GpuEnv, seed: u64, episode: u32) -> Result<Vec<u32>> {
    let keep = env.read_states()?;
    let snap_seed = env.snapshot()?.seed;
    env.set_uniform_seed(seed);
    let r = env.dispatch_extra("rng_main", episode, 1).and_then(|_| env.read_states());
    env.set_uniform_seed(snap_seed);
    env.write_states(&keep)?;
    let st: Vec<GpuEnvState> = r?;
    Ok(st.iter().flat_map(|s| [s.target[0].to_bits(), s.target[1].to_bits(), s.step_flags, s.episode]).collect())
}

/// Time the gpu kernel alone: `steps` steps, `per_dispatch` per invocation: (wall rate,
/// idle-estimate rate).
pub fn time_gpu_kernel(env: &mut GpuEnv, steps: u32, per_dispatch: u32) -> Result<(f64, Option<f64>)> {
    env.reset(0)?;
    step_kernel_only(env, warmup(steps).min(per_dispatch.max(1)), per_dispatch)?;
    let t = timed(|| step_kernel_only(env, steps, per_dispatch))?;
    Ok(rates(env.num_envs(), steps, t))
}

/// Measure one row.
pub fn bench_one(cfg: &Config, backend: Backend, integrator: Integrator, envs: usize, steps: u32) -> Result<BenchRow> {
    let mut cfg = cfg.clone();
    cfg.task.integrator = integrator;
    let steps = steps.max(1);
    if cfg.robot.is_platform() {
        // A rigid platform: the whole step of its env (env/platform on the cpu, the platform
        // kernel on the gpu); neither has a kernel-only path to time apart.
        let dim = if cfg.robot.dim() == 2 { "planar" } else { "spatial" };
        let what = format!("{dim} rigid platform, {} cables", cfg.robot.cables());
        let (full, adapter) = match backend {
            Backend::Cpu => (time_full(&mut crate::env::platform::cpu::PlatformEnv::new(&cfg, envs)?, steps)?, format!("cpu (f64 reference, 1 thread, {what})")),
            Backend::Gpu => {
                let ctx = GpuContext::shared()?;
                let mut env = crate::env::gpu_platform::GpuPlatformEnv::with_context(ctx.clone(), &cfg, envs)?;
                (time_full(&mut env, steps)?, format!("{} ({what})", ctx.adapter_name()))
            }
        };
        return Ok(BenchRow {
            backend,
            adapter,
            integrator,
            envs,
            steps,
            env_steps_per_s: full.0,
            kernel_env_steps_per_s: None,
            kernel_steps_per_dispatch: None,
            workgroup_size: None,
            mapped: (backend == Backend::Gpu).then_some(false),
            env_steps_per_s_idle_est: full.1,
            kernel_env_steps_per_s_idle_est: None,
            loadavg: loadavg(),
        });
    }
    match backend {
        Backend::Cpu => {
            let planar2 = cfg.robot.is_planar_two_cable();
            let (full, kernel) = if planar2 {
                (time_full(&mut CpuEnv::new(&cfg, envs)?, steps)?, time_cpu_kernel(&cfg, envs, steps)?)
            } else {
                (time_full(&mut RobotEnv::new(&cfg, envs)?, steps)?, time_robot_kernel(&cfg, envs, steps)?)
            };
            let adapter = if planar2 {
                "cpu (f64 reference, 1 thread)".to_string()
            } else {
                format!("cpu (f64 reference, 1 thread, {}-D, {} cables)", cfg.robot.dim(), cfg.robot.cables())
            };
            Ok(BenchRow {
                backend,
                adapter,
                integrator,
                envs,
                steps,
                env_steps_per_s: full.0,
                kernel_env_steps_per_s: Some(kernel.0),
                kernel_steps_per_dispatch: None,
                workgroup_size: None,
                mapped: None,
                env_steps_per_s_idle_est: full.1,
                kernel_env_steps_per_s_idle_est: kernel.1,
                loadavg: loadavg(),
            })
        }
        Backend::Gpu if !cfg.robot.is_planar_two_cable() => {
            // The robot kernel (shaders/robot.wgsl): the full step only (no bench kernels).
            let ctx = GpuContext::shared()?;
            let mut env = crate::env::gpu_robot::GpuRobotEnv::with_context(ctx.clone(), &cfg, envs)?;
            let full = time_full(&mut env, steps)?;
            Ok(BenchRow {
                backend,
                adapter: format!("{} ({}-D, {} cables)", ctx.adapter_name(), cfg.robot.dim(), cfg.robot.cables()),
                integrator,
                envs,
                steps,
                env_steps_per_s: full.0,
                kernel_env_steps_per_s: None,
                kernel_steps_per_dispatch: None,
                workgroup_size: None,
                mapped: Some(false),
                env_steps_per_s_idle_est: full.1,
                kernel_env_steps_per_s_idle_est: None,
                loadavg: loadavg(),
            })
        }
        Backend::Gpu => {
            let ctx = GpuContext::shared()?;
            let mut env = bench_gpu_env(ctx.clone(), &cfg, envs, GpuEnvOptions::default())?;
            let full = time_full(&mut env, steps)?;
            let per = KERNEL_STEPS_PER_DISPATCH.min(steps);
            let kernel = time_gpu_kernel(&mut env, steps, per)?;
            Ok(BenchRow {
                backend,
                adapter: ctx.adapter_name(),
                integrator,
                envs,
                steps,
                env_steps_per_s: full.0,
                kernel_env_steps_per_s: Some(kernel.0),
                kernel_steps_per_dispatch: Some(per),
                workgroup_size: Some(env.workgroup_size()),
                mapped: Some(env.is_mapped_path()),
                env_steps_per_s_idle_est: full.1,
                kernel_env_steps_per_s_idle_est: kernel.1,
                loadavg: loadavg(),
            })
        }
    }
}

/// `cspr bench env`: every (backend, integrator, envs) combination, one line each.
pub fn bench_env(
    cfg: &Config,
    envs: &[usize],
    steps: u32,
    backends: &[Backend],
    integrators: &[Integrator],
    actor_block: Option<u32>,
    json: bool,
    out: &mut dyn Write,
) -> Result<()> {
    if let Some(block) = actor_block {
        return bench_actor_env(cfg, envs, steps, backends, integrators, block, json, out);
    }
    if !json {
        writeln!(
            out,
            "{:<8} {:<6} {:>9} {:>7} {:>13} {:>13} {:>13} {:>13} {:>5}  adapter",
            "backend", "integ", "envs", "steps", "env_steps/s", "kernel/s", "env idle est", "kernel idle", "load"
        )?;
    }
    for &backend in backends {
        for &integrator in integrators {
            for &n in envs {
                let row = bench_one(cfg, backend, integrator, n, steps).with_context(|| {
                    format!("bench env: {} {} with {n} environments", backend_name(backend), integrator_name(integrator))
                })?;
                if json {
                    writeln!(out, "{}", row.to_json())?;
                } else {
                    let f = |x: Option<f64>| x.map(|k| format!("{k:.3e}")).unwrap_or_else(|| "-".into());
                    writeln!(
                        out,
                        "{:<8} {:<6} {:>9} {:>7} {:>13.3e} {:>13} {:>13} {:>13} {:>5}  {}",
                        backend_name(backend),
                        integrator_name(integrator),
                        n,
                        steps,
                        row.env_steps_per_s,
                        f(row.kernel_env_steps_per_s),
                        f(row.env_steps_per_s_idle_est),
                        f(row.kernel_env_steps_per_s_idle_est),
                        row.loadavg.map(|l| format!("{l:.2}")).unwrap_or_else(|| "-".into()),
                        row.adapter
                    )?;
                }
                out.flush()?;
            }
        }
    }
    Ok(())
}
