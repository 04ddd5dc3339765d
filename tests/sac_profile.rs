//! Per-phase timing of one SAC update (ignored; a development aid):
//! `RAYON_NUM_THREADS=1 cargo test --release --test sac_profile -- --ignored --nocapture`
use std::time::Instant;

use candle_core::{Device, Tensor};
use cspr::bench::sac::bench_setup;
use cspr::sac::{losses, SacConfig};

#[test]
#[ignore]
fn phases() {
    let b: usize = std::env::var("CSPR_PROFILE_BATCH").ok().and_then(|s| s.parse().ok()).unwrap_or(4096);
    let dev = Device::Cpu;
    let cfg = SacConfig::default();
    let (mut learner, mut rb) = bench_setup(b, &dev, &cfg).unwrap();
    for _ in 0..2 {
        learner.update(&rb.sample(b).unwrap()).unwrap();
    }
    let n = 10;
    let batch = rb.sample(b).unwrap();
    let eps = Tensor::randn(0f32, 1.0, (b, 2), &dev).unwrap();
    let t = |name: &str, f: &mut dyn FnMut()| {
        f();
        let t0 = Instant::now();
        for _ in 0..n {
            f();
        }
        println!("{name:>24}: {:8.3} ms", t0.elapsed().as_secs_f64() / n as f64 * 1e3);
    };
    let (actor, critic, target) = (learner.actor().clone(), learner.critic().clone(), learner.critic_target().clone());
    t("sample", &mut || {
        rb.sample(b).unwrap();
    });
    t("actor forward", &mut || {
        actor.head(&batch.obs).unwrap();
    });
    t("critic forward", &mut || {
        critic.forward(&batch.obs, &batch.action).unwrap();
    });
    let head = actor.head(&batch.obs).unwrap();
    t("distribution rsample", &mut || {
        let d = cspr::sac::distribution::SquashedGaussian::from_head(&head, 2, -20.0, 2.0).unwrap();
        d.rsample(&eps).unwrap();
    });
    let x = Tensor::randn(0f32, 1.0, (b, 256), &dev).unwrap();
    let w = Tensor::randn(0f32, 1.0, (256, 256), &dev).unwrap();
    t("matmul [B,256]x[256,256]", &mut || {
        x.matmul(&w).unwrap();
    });
    t("critic target", &mut || {
        losses::critic_target(&actor, &target, &batch, &eps, 0.5, 0.99).unwrap();
    });
    let y = losses::critic_target(&actor, &target, &batch, &eps, 0.5, 0.99).unwrap();
    t("critic loss+grad", &mut || {
        losses::critic_loss(&critic, &batch, &y).unwrap();
    });
    t("actor loss+grad", &mut || {
        losses::actor_loss(&actor, &critic, &batch.obs, &eps, 0.5).unwrap();
    });
    t("update", &mut || {
        learner.update(&batch).unwrap();
    });
    println!("update flops {:.3} GFLOP", learner.update_flops(b) / 1e9);
}

/// Update time per block size (`cpu_chunk_rows`), on-CPU seconds:
/// `RAYON_NUM_THREADS=1 cargo test --release --test sac_profile chunks -- --ignored --nocapture`
#[test]
#[ignore]
fn chunks() {
    let b: usize = std::env::var("CSPR_PROFILE_BATCH").ok().and_then(|s| s.parse().ok()).unwrap_or(4096);
    let dev = Device::Cpu;
    for round in 0..2 {
        for chunk in [0usize, 256, 512, 1024, 2048] {
            let cfg = SacConfig { cpu_chunk_rows: chunk, ..Default::default() };
            let (mut learner, mut rb) = bench_setup(b, &dev, &cfg).unwrap();
            learner.update(&rb.sample(b).unwrap()).unwrap();
            let n = (40_000 / b).clamp(10, 200);
            let c0 = cspr::bench::process_cpu_ns().unwrap_or(0);
            let t0 = Instant::now();
            for _ in 0..n {
                learner.update(&rb.sample(b).unwrap()).unwrap();
            }
            let wall = t0.elapsed().as_secs_f64() / n as f64;
            let cpu = (cspr::bench::process_cpu_ns().unwrap_or(0) - c0) as f64 * 1e-9 / n as f64;
            println!("round {round} batch {b} chunk {chunk:>5}: {:7.2} ms/update wall, {:7.2} ms on-CPU", wall * 1e3, cpu * 1e3);
        }
    }
}
