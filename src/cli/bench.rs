//! `cspr bench env|sac|train|apg`.
use super::{BackendArg, ConfigArgs, IntegratorArg};
use crate::config::{Backend, ConfigError, Integrator, LearnerDevice, MatmulPrecision};
use anyhow::Result;
use clap::{Subcommand, ValueEnum};
use std::io::Write;

#[derive(Subcommand)]
pub(super) enum BenchCmd {
    /// Env steps per second: the full per-step path and the kernel alone.
    Env {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_delimiter = ',', default_value = "1,1024,65536,1048576")]
        envs: Vec<usize>,
        #[arg(long, default_value_t = 100)]
        steps: u32,
        #[arg(long, value_delimiter = ',', value_enum, default_value = "gpu,cpu")]
        backend: Vec<BackendArg>,
        #[arg(long, value_delimiter = ',', value_enum, default_value = "rk4")]
        integrator: Vec<IntegratorArg>,
        /// Time the actor paths instead (the paper robot, the config's actor): the kernel alone,
        /// the per-step path without and with the host actor, the host actor alone, and the
        /// actor on the device in blocks of this many steps (gpu).
        #[arg(long)]
        actor_steps: Option<u32>,
        #[arg(long)]
        json: bool,
    },
    /// SAC gradient updates per second against the matmul ceiling.
    Sac {
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096,16384")]
        batch: Vec<usize>,
        #[arg(long, default_value_t = 50)]
        updates: usize,
        /// Threads an update is split over (one row each).
        #[arg(long, value_delimiter = ',', default_value = "1")]
        threads: Vec<usize>,
        /// Hidden layers of actor and critics.
        #[arg(long, value_delimiter = ',', default_value = "256,256")]
        hidden: Vec<usize>,
        /// Matmul arithmetic (sac.matmul): f32, bf16 (AMX), or both.
        #[arg(long, value_delimiter = ',', value_enum, default_value = "f32")]
        matmul: Vec<MatmulArg>,
        #[arg(long, value_enum, default_value = "cpu")]
        device: DeviceArg,
        #[arg(long)]
        json: bool,
    },
    /// APG updates per second per thread count, and the step Jacobian's time, exact (dual
    /// numbers) against central differences, on the config's robot.
    Apg {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        threads: Vec<usize>,
        /// Timed updates per row.
        #[arg(long, default_value_t = 5)]
        updates: usize,
        /// Step derivatives: exact, central, or both.
        #[arg(long, value_delimiter = ',', value_enum, default_value = "exact,central")]
        derivatives: Vec<DerivArg>,
        /// The actor's passes in the rollout (`apg.actor_backend`): native, candle, or both.
        #[arg(long, value_delimiter = ',', value_enum, default_value = "native,candle")]
        actor: Vec<ActorArg>,
        /// States the Jacobian timing runs over.
        #[arg(long, default_value_t = 2000)]
        states: usize,
        #[arg(long)]
        json: bool,
    },
    /// The scaling study: short trainings over a grid of configs, wall time to a quality threshold.
    Train {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// An axis of the grid: --grid train.num_envs=16,32,64 (repeatable; every combination runs).
        #[arg(long = "grid", value_name = "KEY=V1,V2,...")]
        grid: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "0")]
        seeds: Vec<u64>,
        /// The threshold: final error on the holdable targets (m)...
        #[arg(long, default_value_t = 0.01)]
        final_error: f64,
        /// ... and success on them.
        #[arg(long, default_value_t = 0.95)]
        success: f64,
        /// Wall-time budget of each run (s).
        #[arg(long, default_value_t = 120.0)]
        max_wall: f64,
        /// Where the runs go; study.jsonl, study.md and study.png are written there.
        #[arg(long, default_value = "runs/scaling")]
        out: std::path::PathBuf,
        /// Train every run for its whole budget (the time to the threshold is still measured,
        /// at the resolution of train.log_interval): compares the quality at a fixed budget.
        #[arg(long)]
        full: bool,
    },
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(super) enum MatmulArg {
    F32,
    Bf16,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(super) enum DerivArg {
    Exact,
    Central,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(super) enum ActorArg {
    Native,
    Candle,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(super) enum DeviceArg {
    Cpu,
    Cuda,
}

pub(super) fn run(what: BenchCmd) -> Result<()> {
    let stdout = std::io::stdout();
    let mut lock = stdout.lock();
    match what {
        BenchCmd::Env { cfg, envs, steps, backend, integrator, actor_steps, json } => {
            let (c, _) = cfg.load()?;
            if actor_steps == Some(0) {
                return Err(ConfigError::new("--actor-steps", "0: a block has at least one step").into());
            }
            if actor_steps.is_some() && !c.robot.is_planar_two_cable() {
                let why = format!("the actor paths run the paper robot only (2 cables in the plane); this config's robot has {} cables in {} dimensions", c.robot.cables(), c.robot.dim());
                return Err(ConfigError::new("--actor-steps", why).into());
            }
            let b: Vec<Backend> = backend.into_iter().map(Into::into).collect();
            let i: Vec<Integrator> = integrator.into_iter().map(Into::into).collect();
            crate::bench::env::bench_env(&c, &envs, steps, &b, &i, actor_steps, json, &mut lock)
        }
        BenchCmd::Sac { batch, updates, threads, hidden, matmul, device, json } => {
            if let Some(t) = threads.iter().find(|&&t| t == 0 || t > crate::device::cores()) {
                return Err(ConfigError::new("--threads", format!("{t}: must be in 1..={} (the cores here)", crate::device::cores())).into());
            }
            let dev = crate::device::open(match device {
                DeviceArg::Cpu => LearnerDevice::Cpu,
                DeviceArg::Cuda => LearnerDevice::Cuda,
            })?;
            let precisions = matmul
                .into_iter()
                .map(|m| match m {
                    MatmulArg::F32 => MatmulPrecision::F32,
                    MatmulArg::Bf16 => MatmulPrecision::Bf16,
                })
                .collect();
            let spec = crate::bench::sac::SacBenchSpec { batches: batch, threads, hidden, precisions, updates };
            crate::bench::sac::bench_sac(&spec, &dev, json, &mut lock)
        }
        BenchCmd::Apg { cfg, threads, updates, derivatives, actor, states, json } => {
            use crate::bench::apg::{ApgBenchSpec, Derivatives};
            if let Some(t) = threads.iter().find(|&&t| t == 0 || t > crate::device::cores()) {
                return Err(ConfigError::new("--threads", format!("{t}: must be in 1..={} (the cores here)", crate::device::cores())).into());
            }
            if updates == 0 || states == 0 {
                return Err(ConfigError::new("--updates/--states", "must be at least 1").into());
            }
            let (c, _) = cfg.load()?;
            let derivatives = derivatives
                .into_iter()
                .map(|d| match d {
                    DerivArg::Exact => Derivatives::Exact,
                    DerivArg::Central => Derivatives::Central,
                })
                .collect();
            let actors = actor
                .into_iter()
                .map(|a| match a {
                    ActorArg::Native => crate::config::ApgActorBackend::Native,
                    ActorArg::Candle => crate::config::ApgActorBackend::Candle,
                })
                .collect();
            crate::bench::apg::bench_apg(&c, &ApgBenchSpec { threads, updates, derivatives, actors, states }, json, &mut lock)
        }
        BenchCmd::Train { cfg, grid, seeds, final_error, success, max_wall, out, full } => {
            use crate::bench::train::{self, Axis, StudySpec};
            let (base, name) = cfg.load()?;
            let axes = grid.iter().map(|g| Axis::parse(g)).collect::<Result<Vec<_>, _>>()?;
            if !(final_error > 0.0 && (0.0..=1.0).contains(&success) && max_wall > 0.0) {
                return Err(ConfigError::new("--final-error/--success/--max-wall", "need a positive error, a success in [0, 1] and a positive budget").into());
            }
            if out.join("study.jsonl").exists() {
                return Err(ConfigError::new("--out", format!("{} already holds a study", out.display())).into());
            }
            let spec = StudySpec { axes, seeds, final_error, success, max_wall_s: max_wall, out: out.clone(), stop_at_threshold: !full };
            let rows = train::run_study(&base, &name, &spec, &mut lock)?;
            let md = train::table(&rows);
            crate::io::write_atomic(&out.join("study.md"), md.as_bytes())?;
            train::plot_study(&rows, &out.join("study.png"))?;
            eprint!("{md}");
            Ok(())
        }
    }?;
    lock.flush()?;
    Ok(())
}
