//! Smoke test of the `cspr bench sac` logic (tiny), and the full table as an ignored test:
//! `RAYON_NUM_THREADS=1 cargo test --release --test sac_bench -- --ignored --nocapture`
//! (batch sizes from `CSPR_BENCH_BATCHES`, default 256,1024,4096; updates from
//! `CSPR_BENCH_UPDATES`, default 20).
use candle_core::Device;
use cspr::bench::sac::{bench_sac, SacBenchSpec};

#[test]
fn bench_sac_writes_one_json_object_per_batch() {
    let mut out = Vec::new();
    let spec = SacBenchSpec { batches: vec![8, 16], threads: vec![1, 2], hidden: vec![16, 16], precisions: vec![cspr::config::MatmulPrecision::F32], updates: 2 };
    bench_sac(&spec, &Device::Cpu, true, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    for (line, (t, b)) in lines.iter().zip([(1, 8), (1, 16), (2, 8), (2, 16)]) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        for k in ["device", "threads", "batch", "updates_per_s", "samples_per_s", "gflops", "matmul_gflops"] {
            assert!(v.get(k).is_some(), "missing {k} in {line}");
        }
        assert_eq!(v["batch"], b);
        assert_eq!(v["threads"], t);
        assert_eq!(v["device"], "cpu");
        assert!(v["updates_per_s"].as_f64().unwrap() > 0.0);
        assert!(v["gflops"].as_f64().unwrap() > 0.0);
    }
}

#[test]
#[ignore]
fn bench_table() {
    let batches: Vec<usize> = std::env::var("CSPR_BENCH_BATCHES")
        .unwrap_or_else(|_| "256,1024,4096".into())
        .split(',')
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let updates: usize = std::env::var("CSPR_BENCH_UPDATES").ok().and_then(|s| s.parse().ok()).unwrap_or(20);
    let json = std::env::var("CSPR_BENCH_JSON").is_ok();
    let mut out = std::io::stdout();
    let spec = SacBenchSpec { batches, threads: vec![1, 2], hidden: vec![256, 256], precisions: vec![cspr::config::MatmulPrecision::F32, cspr::config::MatmulPrecision::Bf16], updates };
    bench_sac(&spec, &Device::Cpu, json, &mut out).unwrap();
}
