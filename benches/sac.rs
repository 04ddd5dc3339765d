//! `cargo bench --bench sac` (run with `RAYON_NUM_THREADS=1` for the one-core numbers): one SAC
//! update (sampling included) with the paper's networks at batch 256 and 4096, and the plain
//! candle matmul `[batch, 256] x [256, 256]` that bounds it. `cspr bench sac` prints the same
//! comparison as JSON lines with the achieved GFLOP/s.
use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use cspr::bench::sac::bench_setup;
use cspr::sac::SacConfig;

fn sac_update(c: &mut Criterion) {
    let dev = Device::Cpu;
    let cfg = SacConfig::default();
    let mut g = c.benchmark_group("sac_update");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    for b in [256usize, 4096] {
        let (mut learner, mut rb) = bench_setup(b, &dev, &cfg).expect("bench setup");
        // Elements = transitions per second.
        g.throughput(Throughput::Elements(b as u64));
        g.bench_with_input(BenchmarkId::from_parameter(b), &b, |bench, &b| {
            bench.iter(|| {
                let batch = rb.sample(b).expect("sample");
                learner.update(&batch).expect("update")
            })
        });
    }
    g.finish();
}

fn matmul_ceiling(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut g = c.benchmark_group("matmul_x256x256");
    g.sample_size(20).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(2));
    for b in [256usize, 4096] {
        let x = Tensor::randn(0f32, 1.0, (b, 256), &dev).expect("randn");
        let w = Tensor::randn(0f32, 1.0, (256, 256), &dev).expect("randn");
        // Elements = flops per second.
        g.throughput(Throughput::Elements(2 * (b * 256 * 256) as u64));
        g.bench_with_input(BenchmarkId::from_parameter(b), &b, |bench, _| bench.iter(|| x.matmul(&w).expect("matmul")));
    }
    g.finish();
}

criterion_group!(benches, sac_update, matmul_ceiling);
criterion_main!(benches);
