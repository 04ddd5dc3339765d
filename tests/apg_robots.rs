//! Analytic policy gradients on robots other than the paper's (`apg::Model` for `Robot`): the
//! rollout gradient of a spatial robot against finite differences of the rollout itself, the
//! shipped APG configs load and build, and a 3-D run (and one under `[randomize]`) killed with
//! SIGKILL resumes bit for bit.
mod apg_common;
use candle_core::Device;
use cspr::apg::{ApgLearner, Model};
use cspr::config::{Activation, ApgConfig, Config};
use cspr::env::robot::{self, Robot};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn config(name: &str) -> Config {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs")).join(format!("{name}.toml"));
    Config::from_file(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap()
}

/// The directional derivative of the rollout's mean reward along a pseudo-random direction in
/// parameter space equals its central difference: the exact step Jacobians of a 3-D robot with
/// four cables (the allocation inside every step) carried back through 40 steps.
#[test]
fn robot_rollout_gradient_matches_finite_differences_of_the_rollout() {
    for name in ["spatial-4cable", "planar-4cable"] {
        let mut cfg = config(name);
        cfg.task.residual_scale = 0.2;
        cfg.apg.actor_hidden = vec![16, 16];
        cfg.apg.activation = Activation::Tanh;
        cfg.apg.actor_out_init_scale = 1.0;
        let r = Robot::from_config(&cfg).unwrap();
        let learner = ApgLearner::with_dims(&cfg.apg, &Device::Cpu, 7, (Model::obs_dim(&r), Model::act_dim(&r))).unwrap();
        let actor = learner.actor();
        let starts: Vec<_> = (0..3).map(|i| robot::reset_state(4, i, 0, &r)).collect();
        let pw = [1.0, 2.0, 0.5];
        let apg = ApgConfig { horizon: 40, terminal_steps: 10, ..ApgConfig::default() };
        let pool = pool();
        apg_common::assert_agrees(name, apg_common::directional_derivatives(actor, &starts, &pw, &r, &apg, &pool, 12345, 1e-3), 1e-7);
    }
}

#[test]
fn shipped_apg_configs_build_their_robot_and_learner() {
    for (name, d, m) in [("apg-planar-4cable", 2, 4), ("apg-spatial-4cable", 3, 4), ("apg-spatial-8cable", 3, 8)] {
        let cfg = config(name);
        assert_eq!(cfg.train.algorithm, cspr::config::Algorithm::Apg, "{name}");
        let r = Robot::from_config(&cfg).unwrap();
        assert_eq!((r.dim, r.cables), (d, m), "{name}");
        let l = ApgLearner::with_dims(&cfg.apg, &Device::Cpu, 0, (Model::obs_dim(&r), Model::act_dim(&r))).unwrap();
        assert_eq!(l.iterations(), 0);
    }
}

fn cspr() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cspr"));
    c.env("RAYON_NUM_THREADS", "1");
    c
}

fn train_cmd(config: &str, out: &Path, sets: &[&str]) -> Command {
    let mut c = cspr();
    c.arg("train").arg("--config").arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(config)).arg("--out").arg(out).arg("--seed").arg("7");
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

fn safetensors_data(p: &Path) -> Vec<u8> {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    bytes[8 + n..].to_vec()
}

fn metrics_without_timing(p: &Path) -> Vec<Vec<String>> {
    let mut r = csv::Reader::from_path(p).unwrap();
    let headers: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    let timing = |c: &str| c == "wall_s" || c.ends_with("_per_s") || c.starts_with("time_");
    r.records()
        .map(|rec| {
            let rec = rec.unwrap();
            headers.iter().zip(rec.iter()).filter(|(h, _)| !timing(h)).map(|(h, v)| format!("{h}={v}")).collect()
        })
        .collect()
}

/// `tests/train.rs`'s kill-and-resume for APG on the spatial 4-cable robot: a run killed after
/// its second checkpoint and resumed ends with the uninterrupted run's policy, learner file,
/// metrics and evaluation, bit for bit; with either actor backend (`apg.actor_backend`).
#[test]
fn apg_on_a_spatial_robot_resumes_bit_exactly_after_sigkill() {
    for backend in ["candle", "native"] {
        resumes_bit_exactly("apg-spatial-4cable.toml", backend);
    }
}

/// The same under `[randomize]` (`configs/robust-apg.toml`: each iteration's pairs draw their
/// true robots and noise afresh from (seed, env, iteration), so nothing of them is saved).
#[test]
fn apg_under_randomize_resumes_bit_exactly_after_sigkill() {
    resumes_bit_exactly("robust-apg.toml", "native");
}

fn resumes_bit_exactly(config: &str, backend: &str) {
    let root = std::env::temp_dir().join(format!("cspr-test-apg3d-{config}-{backend}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (a, b) = (root.join("a"), root.join("b"));
    let sets: [&str; 14] = [
        "train.num_envs=16",
        "apg.horizon=50",
        "apg.tail_envs=8",
        "apg.actor_hidden=[32,32]",
        "train.total_env_steps=24000",
        "train.log_interval=2400",
        "train.eval_interval=9600",
        "train.checkpoint_interval=4800",
        "train.max_wall_s=0",
        "eval.select_episodes=4",
        "eval.episodes=4",
        "task.episode_steps=200",
        "train.threads=2",
        &format!("apg.actor_backend=\"{backend}\""),
    ];
    let out = train_cmd(config, &a, &sets).output().unwrap();
    assert!(out.status.success(), "reference run failed: {}", String::from_utf8_lossy(&out.stderr));
    let mut child = train_cmd(config, &b, &sets).spawn().unwrap();
    let t0 = Instant::now();
    loop {
        let ckpts = std::fs::read_dir(&b).map(|d| d.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("ckpt-")).count()).unwrap_or(0);
        if ckpts >= 2 || t0.elapsed() > Duration::from_secs(300) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let still_running = child.try_wait().unwrap().is_none();
    child.kill().unwrap();
    let _ = child.wait();
    assert!(still_running, "the run ended before it could be killed; make it longer");
    let out = cspr().arg("train").arg("--resume").arg(&b).stdout(Stdio::null()).stderr(Stdio::piped()).output().unwrap();
    assert!(out.status.success(), "resume failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::read(a.join("policy.safetensors")).unwrap() == std::fs::read(b.join("policy.safetensors")).unwrap(), "policies differ");
    let last = std::fs::read_dir(&a).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n.starts_with("ckpt-")).max().unwrap();
    assert_eq!(safetensors_data(&a.join(&last).join("apg.safetensors")), safetensors_data(&b.join(&last).join("apg.safetensors")), "{last}: learner differs");
    assert_eq!(metrics_without_timing(&a.join("metrics.csv")), metrics_without_timing(&b.join("metrics.csv")));
    let ea: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(a.join("eval.json")).unwrap()).unwrap();
    let eb: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(b.join("eval.json")).unwrap()).unwrap();
    assert_eq!(ea["all"], eb["all"]);
    let _ = std::fs::remove_dir_all(&root);
}
