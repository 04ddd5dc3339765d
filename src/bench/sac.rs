//! `cspr bench sac`: SAC update throughput with the paper's networks (actor and critics
//! [256, 256], ReLU; `--hidden` for others), an 8-dim observation and a 2-dim action, each
//! update on a fresh batch sampled from a filled replay buffer (the sampling is inside the
//! timing), on 1 or more threads (`--threads`).
//!
//! Per batch size: `updates_per_s`, `samples_per_s = updates_per_s * batch`, and `gflops`, the
//! achieved rate of the update's matrix arithmetic (the flops of the matmuls one update runs,
//! counted from the layer shapes, times the update rate), beside `matmul_gflops`, the rate of a
//! matmul `[batch, h] x [h, h]` (h the first hidden width) with the learner's own kernel and the
//! rows split over the same threads, measured in the same run, interleaved with the updates: the
//! ceiling.
//! On Linux it adds `cpu_share` (on-CPU time over wall time: below `threads` when other
//! processes compete for the cores) and the rates per on-CPU second.
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::process_cpu_ns;
use crate::replay::ReplayBuffer;
use crate::config::MatmulPrecision;
use crate::nn::kernels::{matmul, Kernels};
use crate::sac::losses::RowSplit;
use crate::sac::{Learner, SacConfig};

/// Observation and action sizes of the benchmark (the task's).
pub const BENCH_OBS_DIM: usize = 8;
pub const BENCH_ACT_DIM: usize = 2;

/// One benchmark line.
#[derive(Debug, Clone, Serialize)]
pub struct SacBenchResult {
    pub device: String,
    pub threads: usize,
    pub hidden: Vec<usize>,
    /// `f32`, or `bf16` where the AMX kernel runs (`bf16_fallback_f32` when the CPU has none).
    pub matmul: String,
    pub batch: usize,
    pub updates: usize,
    pub updates_per_s: f64,
    pub samples_per_s: f64,
    /// Achieved matmul rate of the update.
    pub gflops: f64,
    /// Matmul `[batch, h] x [h, h]` on the same threads, same run: the ceiling.
    pub matmul_gflops: f64,
    /// `gflops / matmul_gflops`.
    pub ceiling_fraction: f64,
    /// Matmul flops of one update.
    pub gflop_per_update: f64,
    /// On-CPU time of this process over wall time during the timed updates (Linux, from
    /// /proc; `threads` for an uncontended run, less when other processes share the cores).
    pub cpu_share: Option<f64>,
    /// Updates per second of this process's on-CPU time: less sensitive to other load than
    /// `updates_per_s` (not to cache or memory-bandwidth sharing).
    pub updates_per_cpu_s: Option<f64>,
    /// The ceiling per second of on-CPU time.
    pub matmul_gflops_per_cpu_s: Option<f64>,
}

/// Wall seconds and on-CPU seconds (if known) of `f`.
fn timed<T>(device: &Device, f: impl FnOnce() -> Result<T>) -> Result<(T, f64, Option<f64>)> {
    let c0 = process_cpu_ns();
    let t0 = Instant::now();
    let r = f()?;
    device.synchronize()?;
    let wall = t0.elapsed().as_secs_f64();
    let cpu = match (c0, process_cpu_ns()) {
        (Some(a), Some(b)) if b > a => Some((b - a) as f64 * 1e-9),
        _ => None,
    };
    Ok((r, wall, cpu))
}

/// A learner and a replay buffer (100k random transitions, or `batch` if more) ready to bench.
pub fn bench_setup(batch: usize, device: &Device, cfg: &SacConfig) -> Result<(Learner, ReplayBuffer)> {
    let (o, a) = (BENCH_OBS_DIM, BENCH_ACT_DIM);
    let n = batch.max(100_000);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut u = |k: usize, lo: f32, hi: f32| -> Vec<f32> { (0..k).map(|_| rng.random_range(lo..hi)).collect() };
    let obs = u(n * o, -1.0, 1.0);
    let act = u(n * a, -1.0, 1.0);
    let rew = u(n, -1.0, 0.0);
    let next = u(n * o, -1.0, 1.0);
    let term = vec![0.0f32; n];
    let mut rb = ReplayBuffer::new(n, o, a, device, 1)?;
    rb.push_batch(&obs, &act, &rew, &next, &term)?;
    let learner = Learner::new(o, a, cfg, device, 0)?;
    Ok((learner, rb))
}

/// Seconds per call of `f`, run for about `target` (at least `min_reps` times).
fn time_per_call(target: Duration, min_reps: usize, device: &Device, mut f: impl FnMut() -> Result<()>) -> Result<(f64, usize)> {
    let t0 = Instant::now();
    let mut reps = 0;
    while reps < min_reps || t0.elapsed() < target {
        f()?;
        reps += 1;
    }
    device.synchronize()?;
    Ok((t0.elapsed().as_secs_f64() / reps as f64, reps))
}

/// The ceiling's operands: `x: [batch, h]`, `w: [h, h]` (h the hidden width), multiplied the
/// way an update multiplies: on the CPU with the learner's kernel, the rows split over `threads`
/// threads side by side.
struct Ceiling {
    x: Tensor,
    w: Tensor,
    flops: f64,
    kernels: Kernels,
    precision: MatmulPrecision,
    pool: Option<rayon::ThreadPool>,
    parts: usize,
}

impl Ceiling {
    fn new(batch: usize, hidden: usize, threads: usize, precision: MatmulPrecision, device: &Device) -> Result<Self> {
        let x = Tensor::randn(0f32, 1.0, (batch, hidden), device)?;
        let w = Tensor::randn(0f32, 1.0, (hidden, hidden), device)?;
        let kernels = Kernels::for_device(device, false);
        let pool = if threads > 1 && kernels == Kernels::CpuFused {
            Some(rayon::ThreadPoolBuilder::new().num_threads(threads - 1).build().map_err(|e| anyhow::anyhow!("thread pool: {e}"))?)
        } else {
            None
        };
        let c = Self { x, w, flops: 2.0 * (batch * hidden * hidden) as f64, kernels, precision, pool, parts: threads };
        for _ in 0..3 {
            c.once()?;
        }
        device.synchronize()?;
        Ok(c)
    }

    fn once(&self) -> Result<()> {
        match &self.pool {
            None => {
                matmul(&self.x, &self.w, self.kernels, self.precision)?;
            }
            Some(pool) => {
                let split = RowSplit { pool: Some(pool), parts: self.parts, block_rows: usize::MAX };
                split.map(self.x.dim(0)?, |r| {
                    matmul(&self.x.narrow(0, r.start, r.len())?, &self.w, self.kernels, self.precision)?;
                    Ok(())
                })?;
            }
        }
        Ok(())
    }

    /// Runs the matmul for about `target`; returns (flops, wall s, on-CPU s).
    fn run(&self, target: Duration, device: &Device) -> Result<(f64, f64, Option<f64>)> {
        let ((_, reps), wall, cpu) = timed(device, || time_per_call(target, 3, device, || self.once()))?;
        Ok((self.flops * reps as f64, wall, cpu))
    }
}

/// The ceiling alone: GFLOP/s of `[batch, 256] x [256, 256]` on one thread (wall, on-CPU).
pub fn matmul_gflops(batch: usize, device: &Device) -> Result<(f64, Option<f64>)> {
    let (f, wall, cpu) = Ceiling::new(batch, 256, 1, MatmulPrecision::F32, device)?.run(Duration::from_millis(300), device)?;
    Ok((f / wall / 1e9, cpu.map(|c| f / c / 1e9)))
}

/// What `cspr bench sac` measures: every combination of thread count and batch size.
#[derive(Debug, Clone)]
pub struct SacBenchSpec {
    pub batches: Vec<usize>,
    pub threads: Vec<usize>,
    /// Hidden layers of actor and critics (the paper: [256, 256]).
    pub hidden: Vec<usize>,
    /// Matmul arithmetic (`sac.matmul`): every combination is measured.
    pub precisions: Vec<MatmulPrecision>,
    pub updates: usize,
}

/// Runs the benchmark for each thread count and batch size and writes one line per pair (JSON
/// objects with `json`, else a table).
pub fn bench_sac(spec: &SacBenchSpec, device: &Device, json: bool, out: &mut dyn Write) -> Result<()> {
    let (batches, updates) = (&spec.batches, spec.updates);
    ensure!(!batches.is_empty(), "no batch sizes given");
    ensure!(!spec.threads.is_empty() && spec.threads.iter().all(|&t| t >= 1), "--threads must be at least 1");
    ensure!(updates > 0, "--updates must be positive");
    ensure!(!spec.hidden.is_empty() && spec.hidden.iter().all(|&h| h > 0), "--hidden needs positive widths");
    let cfg = SacConfig { actor_hidden: spec.hidden.clone(), critic_hidden: spec.hidden.clone(), ..SacConfig::default() };
    let width = spec.hidden[0];
    if !json {
        writeln!(
            out,
            "{:>6} {:>7} {:>7} {:>7} {:>8} {:>12} {:>13} {:>8} {:>14} {:>9} {:>9} {:>14} {:>16}",
            "device",
            "matmul",
            "threads",
            "batch",
            "updates",
            "updates/s",
            "samples/s",
            "GFLOP/s",
            "matmul GFLOP/s",
            "fraction",
            "cpu share",
            "updates/cpu-s",
            "matmul GF/cpu-s"
        )?;
    }
    let cases: Vec<(MatmulPrecision, usize, usize)> = spec
        .precisions
        .iter()
        .flat_map(|&p| spec.threads.iter().flat_map(move |&t| batches.iter().map(move |&b| (p, t, b))))
        .collect();
    for (precision, threads, b) in cases {
        ensure!(b > 0, "batch sizes must be positive");
        let cfg = SacConfig { matmul: precision, ..cfg.clone() };
        let (mut learner, mut rb) = bench_setup(b, device, &cfg)?;
        learner.set_threads(threads)?;
        let warmup = updates.clamp(1, 3);
        for _ in 0..warmup {
            learner.update(&rb.sample(b)?)?;
        }
        device.synchronize()?;
        // The updates in up to 5 rounds, each followed by the ceiling matmul for a fifth of the
        // round's time: both rates are averaged over the same stretch of machine conditions.
        let ceil = Ceiling::new(b, width, threads, precision, device)?;
        let rounds = updates.min(5);
        let (mut dt, mut cpu, mut c_flops, mut c_wall, mut c_cpu) = (0.0, Some(0.0), 0.0, 0.0, Some(0.0));
        let add = |acc: Option<f64>, x: Option<f64>| acc.zip(x).map(|(a, x)| a + x);
        for r in 0..rounds {
            let n = updates / rounds + usize::from(r < updates % rounds);
            let ((), w, c) = timed(device, || {
                for _ in 0..n {
                    let batch = rb.sample(b)?;
                    learner.update(&batch)?;
                }
                Ok(())
            })?;
            dt += w;
            cpu = add(cpu, c);
            let (f, w, c) = ceil.run(Duration::from_secs_f64((w / 5.0).clamp(0.05, 2.0)), device)?;
            c_flops += f;
            c_wall += w;
            c_cpu = add(c_cpu, c);
        }
        let ups = updates as f64 / dt;
        let flops = learner.update_flops(b);
        let gflops = flops * ups / 1e9;
        let (ceiling, ceiling_cpu) = (c_flops / c_wall / 1e9, c_cpu.map(|c| c_flops / c / 1e9));
        let r = SacBenchResult {
            device: crate::device::name(device).to_string(),
            threads,
            hidden: spec.hidden.clone(),
            matmul: match precision {
                MatmulPrecision::F32 => "f32".into(),
                MatmulPrecision::Bf16 if crate::nn::kernels::bf16_available() => "bf16".into(),
                MatmulPrecision::Bf16 => "bf16_fallback_f32".into(),
            },
            batch: b,
            updates,
            updates_per_s: ups,
            samples_per_s: ups * b as f64,
            gflops,
            matmul_gflops: ceiling,
            ceiling_fraction: gflops / ceiling,
            gflop_per_update: flops / 1e9,
            cpu_share: cpu.map(|c| c / dt),
            updates_per_cpu_s: cpu.map(|c| updates as f64 / c),
            matmul_gflops_per_cpu_s: ceiling_cpu,
        };
        if json {
            writeln!(out, "{}", serde_json::to_string(&r)?)?;
        } else {
            writeln!(
                out,
                "{:>6} {:>7} {:>7} {:>7} {:>8} {:>12.2} {:>13.0} {:>8.1} {:>14.1} {:>8.0}% {:>9} {:>14} {:>16}",
                r.device,
                r.matmul,
                r.threads,
                r.batch,
                r.updates,
                r.updates_per_s,
                r.samples_per_s,
                r.gflops,
                r.matmul_gflops,
                100.0 * r.ceiling_fraction,
                r.cpu_share.map(|c| format!("{c:.2}")).unwrap_or_else(|| "-".into()),
                r.updates_per_cpu_s.map(|c| format!("{c:.2}")).unwrap_or_else(|| "-".into()),
                r.matmul_gflops_per_cpu_s.map(|c| format!("{c:.1}")).unwrap_or_else(|| "-".into())
            )?;
        }
        out.flush()?;
    }
    Ok(())
}
