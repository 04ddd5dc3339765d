//! `cspr bench apg`: the speed of analytic policy gradients on the config's robot.
//!
//! Two kinds of JSON lines:
//! - `"bench": "apg_jacobian"`: microseconds per environment step of one step with its
//!   Jacobians, exact (dual numbers, `env/jacobian.rs`) and by central differences (two steps
//!   per input: the derivatives APG used before), beside the plain f64 step, on one thread over
//!   `--states` states drawn by the reset RNG and moved by a few base-controller steps (the
//!   fastest of 7 passes);
//! - `"bench": "apg_update"`: APG updates (`ApgLearner::update`: one rollout of
//!   `train.num_envs` pairs x `apg.horizon` steps, its backward pass and one Adam step) per
//!   second, per thread count, derivative kind and actor path (`apg.actor_backend`: `native`,
//!   `nn::native` in blocks of pairs, or `candle`, the reference), with the env steps per second
//!   they imply and this process's on-CPU share (below `threads` when other processes compete
//!   for the cores). The rows of one actor path and thread count run back to back, and the
//!   paths alternate, so that a ratio is read within one stretch of the machine's load.
use std::io::Write;
use std::time::Instant;

use anyhow::{ensure, Result};
use candle_core::Device;
use serde::Serialize;

use super::process_cpu_ns;
use crate::apg::{ApgLearner, CentralDifferences, Model};
use crate::config::{ApgActorBackend, Config};
use crate::env::dynamics::Params;
use crate::env::jacobian::FD_STEP;
use crate::env::robot::{self, Robot};
use crate::env::rng;

/// Which step derivatives a bench row used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Derivatives {
    /// Forward-mode dual numbers (what training uses).
    Exact,
    /// Central differences of half-width `env::jacobian::FD_STEP`.
    Central,
}

/// What `cspr bench apg` runs.
#[derive(Debug, Clone)]
pub struct ApgBenchSpec {
    pub threads: Vec<usize>,
    /// Timed updates per row (after one untimed warm-up update).
    pub updates: usize,
    pub derivatives: Vec<Derivatives>,
    /// The actor paths to time.
    pub actors: Vec<ApgActorBackend>,
    /// States of the Jacobian timing.
    pub states: usize,
}

#[derive(Debug, Clone, Serialize)]
struct Sizes {
    robot: String,
    dim: usize,
    cables: usize,
    state_dim: usize,
    act_dim: usize,
    action: String,
}

#[derive(Debug, Clone, Serialize)]
struct JacobianRow {
    bench: &'static str,
    #[serde(flatten)]
    sizes: Sizes,
    states: usize,
    step_us: f64,
    exact_us: f64,
    central_us: f64,
    /// `central_us / exact_us`.
    speedup: f64,
}

#[derive(Debug, Clone, Serialize)]
struct UpdateRow {
    bench: &'static str,
    #[serde(flatten)]
    sizes: Sizes,
    derivatives: Derivatives,
    actor: ApgActorBackend,
    threads: usize,
    envs: usize,
    horizon: usize,
    updates: usize,
    updates_per_s: f64,
    s_per_update: f64,
    env_steps_per_s: f64,
    cpu_share: Option<f64>,
    /// Updates per second of this process's on-CPU time (less sensitive to other load).
    updates_per_cpu_s: Option<f64>,
}

/// Run the bench on `cfg`'s robot, one line per row to `out` (JSON lines, or a table).
pub fn bench_apg(cfg: &Config, spec: &ApgBenchSpec, json: bool, out: &mut dyn Write) -> Result<()> {
    ensure!(spec.updates > 0 && spec.states > 0, "--updates and --states must be at least 1");
    ensure!(!spec.actors.is_empty() && !spec.derivatives.is_empty(), "no actor path or derivative kind to time");
    let r = &cfg.robot;
    let name = if r.is_planar_two_cable() { "paper" } else { "robot" };
    if r.is_planar_two_cable() {
        let prm = Params::from_config(cfg);
        let sizes = Sizes { robot: name.into(), dim: 2, cables: 2, state_dim: prm.state_dim(), act_dim: prm.act_dim(), action: format!("{:?}", cfg.task.action) };
        run(cfg, &prm, |seed, env, ep| rng::reset_state(seed, env, ep, &prm), sizes, spec, json, out)
    } else {
        let rb = Robot::from_config(cfg)?;
        let sizes = Sizes { robot: name.into(), dim: rb.dim, cables: rb.cables, state_dim: rb.state_dim(), act_dim: Model::act_dim(&rb), action: format!("{:?}", cfg.task.action) };
        run(cfg, &rb, |seed, env, ep| robot::reset_state(seed, env, ep, &rb), sizes, spec, json, out)
    }
}

fn run<M: Model>(
    cfg: &Config,
    model: &M,
    reset: impl Fn(u64, u32, u32) -> M::State,
    sizes: Sizes,
    spec: &ApgBenchSpec,
    json: bool,
    out: &mut dyn Write,
) -> Result<()> {
    let seed = cfg.train.seed;
    let na = model.act_dim();
    // States along the way: reset, then a few steps of the base controller (action 0).
    let zero = vec![0.0; na];
    let states: Vec<M::State> = (0..spec.states)
        .map(|i| {
            let mut s = reset(seed, i as u32, 0);
            for _ in 0..(i % 50) {
                model.step(&mut s, &zero);
            }
            s
        })
        .collect();
    // The fastest of 7 passes (the first untimed: caches, page faults), so that a preemption by
    // another process does not land in the figure.
    let per_state_us = |f: &dyn Fn(&M::State)| {
        (0..8)
            .map(|pass| {
                let t0 = Instant::now();
                for s in &states {
                    f(s);
                }
                if pass == 0 { f64::INFINITY } else { t0.elapsed().as_secs_f64() * 1e6 / states.len() as f64 }
            })
            .fold(f64::INFINITY, f64::min)
    };
    let step_us = per_state_us(&|s| {
        let mut t = *s;
        std::hint::black_box(model.step(&mut t, &zero));
    });
    let exact_us = per_state_us(&|s| {
        std::hint::black_box(model.step_jacobian(s, &zero));
    });
    let central_us = per_state_us(&|s| {
        std::hint::black_box(model.step_jacobian_fd(s, &zero, FD_STEP));
    });
    let row = JacobianRow { bench: "apg_jacobian", sizes: sizes.clone(), states: states.len(), step_us, exact_us, central_us, speedup: central_us / exact_us };
    if json {
        writeln!(out, "{}", serde_json::to_string(&row)?)?;
    } else {
        writeln!(out, "{} d={} m={} {}: step {step_us:.2} us, exact Jacobian {exact_us:.2} us, central differences {central_us:.2} us ({:.1}x)", sizes.robot, sizes.dim, sizes.cables, sizes.action, row.speedup)?;
    }
    let n = cfg.train.num_envs;
    let starts: Vec<M::State> = (0..n).map(|i| reset(seed, i as u32, 0)).collect();
    let weights = vec![1.0; n];
    for &threads in &spec.threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        for (&d, &actor) in spec.derivatives.iter().flat_map(|d| spec.actors.iter().map(move |a| (d, a))) {
            let apg = crate::config::ApgConfig { actor_backend: actor, ..cfg.apg.clone() };
            let mut learner = ApgLearner::with_dims(&apg, &Device::Cpu, seed, (model.obs_dim(), na))?;
            let central = CentralDifferences { model, h: FD_STEP };
            let update = |l: &mut ApgLearner| -> Result<u64> {
                Ok(match d {
                    Derivatives::Exact => l.update(&starts, &weights, model, &pool)?.steps,
                    Derivatives::Central => l.update(&starts, &weights, &central, &pool)?.steps,
                })
            };
            update(&mut learner)?;
            let c0 = process_cpu_ns();
            let t0 = Instant::now();
            let mut steps = 0u64;
            for _ in 0..spec.updates {
                steps += update(&mut learner)?;
            }
            let wall = t0.elapsed().as_secs_f64();
            let cpu_share = match (c0, process_cpu_ns()) {
                (Some(a), Some(b)) if b > a => Some((b - a) as f64 * 1e-9 / wall),
                _ => None,
            };
            let row = UpdateRow {
                bench: "apg_update",
                sizes: sizes.clone(),
                derivatives: d,
                actor,
                threads,
                envs: n,
                horizon: cfg.apg.horizon,
                updates: spec.updates,
                updates_per_s: spec.updates as f64 / wall,
                s_per_update: wall / spec.updates as f64,
                env_steps_per_s: steps as f64 / wall,
                cpu_share,
                updates_per_cpu_s: cpu_share.map(|c| spec.updates as f64 / (wall * c)),
            };
            if json {
                writeln!(out, "{}", serde_json::to_string(&row)?)?;
            } else {
                writeln!(
                    out,
                    "{:?} derivatives, {:?} actor, {threads} threads: {:.2} updates/s ({:.3} s each, {:.3e} env steps/s, cpu share {:?})",
                    d, actor, row.updates_per_s, row.s_per_update, row.env_steps_per_s, row.cpu_share
                )?;
            }
            out.flush()?;
        }
    }
    Ok(())
}
