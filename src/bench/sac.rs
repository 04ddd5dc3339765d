//! `cspr bench sac`: SAC update throughput with the paper's networks (actor and critics
//! [256, 256], ReLU), an 8-dim observation and a 2-dim action, each update on a fresh batch
//! sampled from a filled replay buffer (the sampling is inside the timing).
//!
//! Per batch size: `updates_per_s`, `samples_per_s = updates_per_s * batch`, and `gflops`, the
//! achieved rate of the update's matrix arithmetic (the flops of the matmuls one update runs,
//! counted from the layer shapes, times the update rate), beside `matmul_gflops`, the rate of a
//! plain candle matmul `[batch, 256] x [256, 256]` measured in the same run, interleaved with
//! the updates: the ceiling.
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
use crate::sac::{Learner, SacConfig};

/// Observation and action sizes of the benchmark (the task's).
pub const BENCH_OBS_DIM: usize = 8;
pub const BENCH_ACT_DIM: usize = 2;

/// One benchmark line.
#[derive(Debug, Clone, Serialize)]
pub struct SacBenchResult {
    pub device: String,
    pub threads: usize,
    pub batch: usize,
    pub updates: usize,
    pub updates_per_s: f64,
    pub samples_per_s: f64,
    /// Achieved matmul rate of the update.
    pub gflops: f64,
    /// Plain candle matmul `[batch, 256] x [256, 256]`, same run: the ceiling.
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

/// The ceiling's operands: `x: [batch, 256]`, `w: [256, 256]`.
struct Ceiling {
    x: Tensor,
    w: Tensor,
    flops: f64,
}

impl Ceiling {
    fn new(batch: usize, device: &Device) -> Result<Self> {
        let x = Tensor::randn(0f32, 1.0, (batch, 256), device)?;
        let w = Tensor::randn(0f32, 1.0, (256, 256), device)?;
        for _ in 0..3 {
            x.matmul(&w)?;
        }
        device.synchronize()?;
        Ok(Self { x, w, flops: 2.0 * (batch * 256 * 256) as f64 })
    }

    /// Runs the matmul for about `target`; returns (flops, wall s, on-CPU s).
    fn run(&self, target: Duration, device: &Device) -> Result<(f64, f64, Option<f64>)> {
        let ((_, reps), wall, cpu) = timed(device, || {
            time_per_call(target, 3, device, || {
                self.x.matmul(&self.w)?;
                Ok(())
            })
        })?;
        Ok((self.flops * reps as f64, wall, cpu))
    }
}

/// The ceiling alone: GFLOP/s of `[batch, 256] x [256, 256]` with candle (wall, on-CPU).
pub fn matmul_gflops(batch: usize, device: &Device) -> Result<(f64, Option<f64>)> {
    let (f, wall, cpu) = Ceiling::new(batch, device)?.run(Duration::from_millis(300), device)?;
    Ok((f / wall / 1e9, cpu.map(|c| f / c / 1e9)))
}

/// Runs the benchmark for each batch size and writes one line per size (JSON objects with
/// `json`, else a table).
pub fn bench_sac(batches: &[usize], updates: usize, device: &Device, json: bool, out: &mut dyn Write) -> Result<()> {
    ensure!(!batches.is_empty(), "no batch sizes given");
    ensure!(updates > 0, "--updates must be positive");
    let cfg = SacConfig::default();
    let threads = candle_core::utils::get_num_threads();
    if !json {
        writeln!(
            out,
            "{:>6} {:>7} {:>7} {:>8} {:>12} {:>13} {:>8} {:>14} {:>9} {:>9} {:>14} {:>16}",
            "device",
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
    for &b in batches {
        ensure!(b > 0, "batch sizes must be positive");
        let (mut learner, mut rb) = bench_setup(b, device, &cfg)?;
        let warmup = updates.clamp(1, 3);
        for _ in 0..warmup {
            learner.update(&rb.sample(b)?)?;
        }
        device.synchronize()?;
        // The updates in up to 5 rounds, each followed by the ceiling matmul for a fifth of the
        // round's time: both rates are averaged over the same stretch of machine conditions.
        let ceil = Ceiling::new(b, device)?;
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
                "{:>6} {:>7} {:>7} {:>8} {:>12.2} {:>13.0} {:>8.1} {:>14.1} {:>8.0}% {:>9} {:>14} {:>16}",
                r.device,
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
