//! `cspr bench env|sac`.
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
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(super) enum MatmulArg {
    F32,
    Bf16,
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
        BenchCmd::Env { cfg, envs, steps, backend, integrator, json } => {
            let (c, _) = cfg.load()?;
            let b: Vec<Backend> = backend.into_iter().map(Into::into).collect();
            let i: Vec<Integrator> = integrator.into_iter().map(Into::into).collect();
            crate::bench::env::bench_env(&c, &envs, steps, &b, &i, json, &mut lock)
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
    }?;
    lock.flush()?;
    Ok(())
}
