//! The trainer end to end through the `cspr` binary: it learns, it resumes bit-exactly after
//! SIGKILL, and bad configs are refused before anything is written.
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn cspr() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cspr"));
    c.env("RAYON_NUM_THREADS", "1");
    c
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cspr-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// A safetensors file's header (as JSON, key order aside) and data bytes.
fn safetensors_parts(p: &Path) -> (serde_json::Value, Vec<u8>) {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header, bytes[8 + n..].to_vec())
}

/// Columns of metrics.csv that depend on timing, not on the computation.
fn is_timing(col: &str) -> bool {
    col == "wall_s" || col.ends_with("_per_s") || col.starts_with("time_")
}

fn metrics_without_timing(p: &Path) -> Vec<Vec<String>> {
    let mut r = csv::Reader::from_path(p).unwrap();
    let headers: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records()
        .map(|rec| {
            let rec = rec.unwrap();
            headers.iter().zip(rec.iter()).filter(|(h, _)| !is_timing(h)).map(|(h, v)| format!("{h}={v}")).collect()
        })
        .collect()
}

/// A small CPU-backend run for the resume test: several checkpoints, updates from early on.
const RESUME_SETS: &[&str] = &[
    "train.backend=cpu",
    "train.num_envs=4",
    "train.updates_per_iter=2",
    "train.batch_size=64",
    "train.total_env_steps=6000",
    "train.learning_starts=400",
    "train.buffer_size=10000",
    "train.episode_steps=300",
    "train.log_interval=400",
    "train.eval_interval=2000",
    "train.checkpoint_interval=800",
    "train.max_wall_s=0",
    "sac.actor_hidden=[32,32]",
    "sac.critic_hidden=[32,32]",
    "task.episode_steps=200",
    "eval.episodes=8",
    // Updates split over two threads (clamped to one on a one-core machine): still exact.
    "train.threads=2",
];

fn train_cmd(out: &Path, sets: &[&str]) -> Command {
    let mut c = cspr();
    c.arg("train").arg("--out").arg(out).arg("--seed").arg("7");
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

/// The files of SAC's checkpoints, and the final one of `RESUME_SETS`.
const SAC_CKPT: (&str, &[&str]) = ("ckpt-000000006000", &["learner.safetensors", "replay.safetensors", "env.safetensors"]);

#[test]
fn sigkill_then_resume_matches_an_uninterrupted_run() {
    sigkill_then_resume(tmpdir("resume"), RESUME_SETS, SAC_CKPT);
}

/// The same for analytic policy gradients: 20 rollouts of 64 fresh and 32 tail pairs x 100
/// steps (12800 env steps each, the tail's way in included), a checkpoint every 32000 env steps.
#[test]
fn apg_sigkill_then_resume_matches_an_uninterrupted_run() {
    let sets = [
        "train.algorithm=apg",
        "train.num_envs=64",
        "apg.horizon=100",
        "apg.lr=3e-3",
        "apg.grad_clip=0.01",
        "apg.terminal_steps=100",
        "apg.tail_envs=32",
        "apg.tail_weight=4",
        "train.total_env_steps=256000",
        "train.log_interval=6400",
        "train.eval_interval=64000",
        "train.checkpoint_interval=32000",
        "train.max_wall_s=0",
        "train.select_best=true",
        "eval.select_episodes=4",
        "sac.actor_hidden=[32,32]",
        "sac.actor_out_init_scale=0",
        "task.action=pd_residual",
        "task.observation=relative",
        "task.obs_error_scale=30",
        "task.reward=r1",
        "task.episode_steps=200",
        "eval.episodes=8",
        "eval.backend=cpu",
        "train.threads=2",
    ];
    sigkill_then_resume(tmpdir("resume-apg"), &sets, ("ckpt-000000256000", &["apg.safetensors"]));
}

/// With n-step returns the transitions held back at the kill are in the checkpoint.
/// A checkpoint's `trainer.json` carries f64s (the last evaluation among them) that a resumed run
/// writes to its metrics again: every one must parse back to its own bits. (serde_json's default
/// parser can be one ulp off; a resume then logged 0.09110204283641904 for ...905.)
#[test]
fn checkpoint_json_round_trips_every_f64_bit_for_bit() {
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    for i in 0..20_000 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        // Uniform bits (every exponent) and values in [0, 1) like errors and rates.
        let v = if i % 2 == 0 { f64::from_bits(x) } else { (x >> 11) as f64 / (1u64 << 53) as f64 };
        if !v.is_finite() {
            continue;
        }
        let back: f64 = serde_json::from_str(&serde_json::to_string(&v).unwrap()).unwrap();
        assert_eq!(back.to_bits(), v.to_bits(), "{v:e} came back as {back:e}");
    }
    let v = 0.09110204283641905f64;
    assert_eq!(serde_json::from_str::<f64>(&serde_json::to_string(&v).unwrap()).unwrap().to_bits(), v.to_bits());
}

#[test]
fn sigkill_then_resume_with_n_step_returns_matches_an_uninterrupted_run() {
    let sets: Vec<&str> = RESUME_SETS.iter().copied().chain(["sac.n_step=3"]).collect();
    sigkill_then_resume(tmpdir("resume-nstep"), &sets, SAC_CKPT);
}

/// Kill a run of `sets` after its second checkpoint, resume it, and compare everything with an
/// uninterrupted run: the policy byte for byte, `files` of the final checkpoint `ckpt`, the
/// metrics without timings, the evaluation.
fn sigkill_then_resume(root: PathBuf, sets: &[&str], (ckpt, files): (&str, &[&str])) {
    let a = root.join("a");
    let b = root.join("b");
    let out = train_cmd(&a, sets).output().unwrap();
    assert!(out.status.success(), "reference run failed: {}", String::from_utf8_lossy(&out.stderr));

    let mut child = train_cmd(&b, sets).spawn().unwrap();
    let t0 = Instant::now();
    // Kill as soon as the second checkpoint exists, so the run is cut mid-way.
    loop {
        let ckpts = std::fs::read_dir(&b).map(|d| d.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("ckpt-")).count()).unwrap_or(0);
        if ckpts >= 2 || t0.elapsed() > Duration::from_secs(300) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let still_running = child.try_wait().unwrap().is_none();
    child.kill().unwrap(); // SIGKILL
    let _ = child.wait();
    assert!(still_running, "the run ended before it could be killed; make it longer");
    assert!(!b.join("policy.safetensors").exists(), "killed run must not have finished");

    let out = cspr().arg("train").arg("--resume").arg(&b).stdout(Stdio::null()).stderr(Stdio::piped()).output().unwrap();
    assert!(out.status.success(), "resume failed: {}", String::from_utf8_lossy(&out.stderr));

    let (ha, da) = safetensors_parts(&a.join("policy.safetensors"));
    let (hb, db) = safetensors_parts(&b.join("policy.safetensors"));
    assert!(da == db, "resumed policy weights differ from the uninterrupted run's");
    assert_eq!(ha, hb, "policy headers differ");
    // Byte for byte (metadata order included), so users can hash exported policies.
    assert!(std::fs::read(a.join("policy.safetensors")).unwrap() == std::fs::read(b.join("policy.safetensors")).unwrap());
    for f in files {
        let (ha, da) = safetensors_parts(&a.join(ckpt).join(f));
        let (hb, db) = safetensors_parts(&b.join(ckpt).join(f));
        assert!(da == db && ha == hb, "final checkpoint {f} differs");
    }
    let ma = metrics_without_timing(&a.join("metrics.csv"));
    let mb = metrics_without_timing(&b.join("metrics.csv"));
    assert_eq!(ma.len(), mb.len(), "metrics rows differ in number");
    assert_eq!(ma, mb, "metrics differ");
    let ea = read_json(&a.join("eval.json"));
    let eb = read_json(&b.join("eval.json"));
    assert_eq!(ea["all"], eb["all"]);
    // run.json keeps the killed process's record as it was and adds the resume's.
    let run = read_json(&b.join("run.json"));
    let (first, resumes) = (&run["provenance"], run["resumes"].as_array().expect("the resume is recorded"));
    assert_eq!(resumes.len(), 1);
    assert!(first["ended_utc"].is_null() && first["stopped_by"].is_null(), "the killed process never ended: {first}");
    assert_eq!(first["from_env_steps"], 0);
    let r = &resumes[0];
    assert!(r["from_env_steps"].as_u64().unwrap() > 0, "resumed from a checkpoint: {r}");
    assert_eq!(r["stopped_by"], "steps");
    assert_eq!(r["done_env_steps"], ea["env_steps"]);
    assert!(r["command_line"].as_array().unwrap().iter().any(|x| x == "--resume"));
    assert!(r["started_utc"].as_str().unwrap() >= first["started_utc"].as_str().unwrap());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_short_run_on_the_software_adapter_learns() {
    let root = tmpdir("learn");
    let dir = root.join("run");
    let sets = [
        "train.backend=gpu",
        "train.num_envs=32",
        "train.updates_per_iter=4",
        "train.batch_size=256",
        "train.total_env_steps=96000",
        "train.learning_starts=6400",
        "train.buffer_size=200000",
        "train.episode_steps=400",
        "train.log_interval=3200",
        "train.eval_interval=3200",
        "train.checkpoint_interval=0",
        "train.max_wall_s=0",
        "sac.actor_hidden=[64,64]",
        "sac.critic_hidden=[64,64]",
        "sac.lr_actor=1e-3",
        "sac.lr_critic=1e-3",
        "sac.lr_alpha=1e-3",
        "task.episode_steps=800",
        "eval.episodes=32",
    ];
    let out = train_cmd(&dir, &sets).output().unwrap();
    assert!(out.status.success(), "training failed: {}", String::from_utf8_lossy(&out.stderr));
    // The first evaluation ran before any update (learning starts later): the untrained policy.
    let rows = cspr::metrics::read_metrics(&dir.join("metrics.csv")).unwrap();
    let untrained = rows.iter().find_map(|r| r.eval_final_error).expect("an evaluation before learning");
    assert_eq!(rows[0].updates, 0, "the first eval must precede learning");
    let e = read_json(&dir.join("eval.json"));
    let trained = e["all"]["final_error"].as_f64().unwrap();
    let trained_mean = e["all"]["mean_error"].as_f64().unwrap();
    eprintln!("final error: untrained {untrained:.4} m, trained {trained:.4} m (mean over episode {trained_mean:.4} m)");
    assert!(trained < 0.5 * untrained, "trained {trained} m is not clearly below untrained {untrained} m");
    for f in ["config.toml", "metrics.csv", "policy.safetensors", "eval.json", "eval_steps.csv"] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    // The exported policy evaluates the same through `cspr eval`.
    let out = cspr()
        .args(["eval", "--json", "--episodes", "32", "--policy"])
        .arg(dir.join("policy.safetensors"))
        .output()
        .unwrap();
    assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
    let ev: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let again = ev["all"]["final_error"].as_f64().unwrap();
    assert!((again - trained).abs() <= 1e-6 + 1e-4 * trained, "cspr eval {again} vs training's final eval {trained}");
    // Plots of the run: PNG and SVG.
    for ext in ["png", "svg"] {
        let fig = root.join(format!("fig.{ext}"));
        let out = cspr().arg("plot").arg(&dir).arg("--out").arg(&fig).output().unwrap();
        assert!(out.status.success(), "plot failed: {}", String::from_utf8_lossy(&out.stderr));
        let bytes = std::fs::read(&fig).unwrap();
        if ext == "png" {
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
            assert!(bytes.len() > 20_000, "a PNG of {} bytes holds no plot", bytes.len());
        } else {
            let text = String::from_utf8(bytes).unwrap();
            assert!(text.contains("<svg") && text.contains("environment steps") && text.contains("polyline"));
        }
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn config_errors_exit_2_and_write_nothing() {
    let root = tmpdir("cfgerr");
    let bad = root.join("bad.toml");
    std::fs::write(&bad, "[train]\nnum_envz = 4\n").unwrap();
    let dir = root.join("never");
    let out = cspr().arg("train").arg("--config").arg(&bad).arg("--out").arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("num_envz") && err.contains("bad.toml"), "{err}");
    assert!(!dir.exists(), "nothing may be written on a config error");

    let out = cspr().args(["train", "--set", "task.dt=-0.1", "--out"]).arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("task.dt"));
    assert!(!dir.exists());

    let out = cspr().args(["train", "--set", "train.bogus=1", "--out"]).arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("train.bogus"));
    assert!(!dir.exists());

    // A buffer smaller than a batch, or than the random warm-up.
    for (sets, field) in [
        (vec!["train.buffer_size=10", "train.batch_size=256", "train.learning_starts=0", "train.num_envs=1"], "train.batch_size"),
        (vec!["train.buffer_size=300", "train.batch_size=256", "train.learning_starts=1000", "train.num_envs=1"], "train.learning_starts"),
    ] {
        let mut c = cspr();
        c.arg("train").arg("--out").arg(&dir);
        for s in sets {
            c.arg("--set").arg(s);
        }
        let out = c.output().unwrap();
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("train.buffer_size") && err.contains(field), "{err}");
        assert!(!dir.exists());
    }

    // --threads 0, or more threads than cores.
    for n in ["0", "100000"] {
        let out = cspr().args(["train", "--threads", n, "--out"]).arg(&dir).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "--threads {n}");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--threads"));
        assert!(!dir.exists());
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_run_that_cannot_start_writes_nothing() {
    let root = tmpdir("nostart");
    let dir = root.join("run");
    // A learner device this build does not have (the tests never build the cuda feature), and
    // more environments than the gpu backend (lavapipe: about 2.8M) serves.
    for set in ["train.device=cuda", "train.num_envs=2000000000"] {
        let out = cspr().args(["train", "--set", set, "--set", "train.buffer_size=2000000000", "--out"]).arg(&dir).output().unwrap();
        assert!(!out.status.success(), "{set}: started");
        assert!(!dir.exists(), "{set}: the run directory was written: {}", String::from_utf8_lossy(&out.stderr));
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn resume_falls_back_to_the_previous_checkpoint_when_the_latest_is_unreadable() {
    let root = tmpdir("fallback");
    let a = root.join("a");
    let out = train_cmd(&a, RESUME_SETS).output().unwrap();
    assert!(out.status.success(), "reference run failed: {}", String::from_utf8_lossy(&out.stderr));
    // A copy whose newest checkpoint is damaged: it must resume from the one before and, being
    // deterministic, end exactly where the reference did.
    let c = root.join("c");
    std::fs::create_dir_all(&c).unwrap();
    for e in std::fs::read_dir(&a).unwrap() {
        let e = e.unwrap();
        let to = c.join(e.file_name());
        if e.path().is_dir() {
            std::fs::create_dir_all(&to).unwrap();
            for f in std::fs::read_dir(e.path()).unwrap() {
                let f = f.unwrap();
                std::fs::copy(f.path(), to.join(f.file_name())).unwrap();
            }
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
    let latest = std::fs::read_to_string(c.join("latest")).unwrap();
    assert_eq!(latest.trim(), "ckpt-000000006000");
    std::fs::write(c.join("ckpt-000000006000/learner.safetensors"), b"not a safetensors file").unwrap();
    for f in ["policy.safetensors", "eval.json", "eval_steps.csv"] {
        std::fs::remove_file(c.join(f)).unwrap();
    }
    let out = cspr().arg("train").arg("--resume").arg(&c).stdout(Stdio::null()).stderr(Stdio::piped()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "resume failed: {err}");
    assert!(err.contains("could not be loaded") && err.contains("ckpt-000000005600"), "the fallback is said: {err}");
    assert!(std::fs::read(a.join("policy.safetensors")).unwrap() == std::fs::read(c.join("policy.safetensors")).unwrap());
    assert_eq!(metrics_without_timing(&a.join("metrics.csv")), metrics_without_timing(&c.join("metrics.csv")));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_run_directory_is_never_overwritten() {
    let root = tmpdir("nooverwrite");
    let dir = root.join("run");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("config.toml"), "precious").unwrap();
    let out = cspr().args(["train", "--set", "train.total_env_steps=10", "--out"]).arg(&dir).output().unwrap();
    assert!(!out.status.success());
    assert_eq!(std::fs::read_to_string(dir.join("config.toml")).unwrap(), "precious");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn seeds_side_by_side_each_get_their_own_run_and_log() {
    let root = tmpdir("jobs");
    let base = root.join("sweep");
    let mut c = cspr();
    c.arg("train").arg("--out").arg(&base).args(["--seeds", "3,4", "--jobs", "2"]);
    for s in RESUME_SETS.iter().filter(|s| !s.starts_with("train.total_env_steps") && !s.starts_with("train.threads")) {
        c.arg("--set").arg(s);
    }
    c.args(["--set", "train.total_env_steps=1200"]);
    let out = c.stdout(Stdio::null()).stderr(Stdio::piped()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for s in [3, 4] {
        let dir = base.join(format!("seed-{s}"));
        assert!(dir.join("policy.safetensors").exists(), "seed {s} finished");
        assert_eq!(read_json(&dir.join("run.json"))["seed"], s);
        let log = std::fs::read_to_string(base.join(format!("seed-{s}.log"))).unwrap();
        assert!(log.contains("eval ("), "seed {s}'s output is in its log: {log}");
        // Each side-by-side run gets its share of the cores.
        let share = (std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) / 2).max(1);
        let cfg = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        assert!(cfg.contains(&format!("threads = {share}\n")), "{cfg}");
    }
    // Run again into the same folder: refused before anything starts, nothing overwritten.
    let before = std::fs::read(base.join("seed-3/policy.safetensors")).unwrap();
    let again = cspr().arg("train").arg("--out").arg(&base).args(["--seeds", "3,4", "--jobs", "2"]).output().unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a run"));
    assert_eq!(std::fs::read(base.join("seed-3/policy.safetensors")).unwrap(), before);
    let _ = std::fs::remove_dir_all(&root);
}

/// The main job ends on its step budget, whatever the machine's load: no wall-clock cap in the
/// embedded default (a cap stays available as an option).
#[test]
fn the_embedded_default_ends_on_its_step_budget() {
    let cfg = cspr::config::Config::embedded_default().unwrap();
    assert_eq!(cfg.train.max_wall_s, 0.0, "fast.toml must not stop on wall time");
    assert_eq!((cfg.train.stop_final_error, cfg.train.stop_success), (0.0, 0.0), "nor on an evaluation");
    assert!(cfg.train.total_env_steps >= 100_000, "a budget that trains: {}", cfg.train.total_env_steps);
}

/// The embedded default, shortened: the same config and thread count give the same policy bytes
/// twice, and the run records what made it (run.json), how it ended (eval.json) and every
/// evaluation episode (eval_episodes.csv).
#[test]
fn two_runs_of_the_default_give_the_same_bytes_and_record_their_provenance() {
    let root = tmpdir("twice");
    let sets = [
        "train.total_env_steps=4800",
        "train.eval_interval=2400",
        "train.log_interval=1600",
        "eval.episodes=12",
        "eval.select_episodes=6",
        "task.episode_steps=400",
        "train.threads=1",
    ];
    let dirs = [root.join("a"), root.join("b")];
    for d in &dirs {
        let out = train_cmd(d, &sets).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "run failed: {err}");
        assert!(err.trim_end().ends_with("ended on its step budget: 4800 of 4800 planned env steps"), "the printout ends with how the run ended: {err}");
    }
    let bytes = |d: &Path| std::fs::read(d.join("policy.safetensors")).unwrap();
    assert!(bytes(&dirs[0]) == bytes(&dirs[1]), "two identical runs exported different policies");

    let e = read_json(&dirs[0].join("eval.json"));
    assert_eq!((e["planned_env_steps"].as_u64(), e["done_env_steps"].as_u64(), e["stopped_by"].as_str()), (Some(4800), Some(4800), Some("steps")));

    let run = read_json(&dirs[0].join("run.json"));
    assert_eq!((run["group"].as_str(), run["seed"].as_u64()), (Some("fast"), Some(7)));
    assert!(run.get("resumes").is_none(), "a run that was not resumed lists no resumes");
    let p = &run["provenance"];
    assert_eq!(p["source"], "recorded");
    assert_eq!(p["cspr_version"], env!("CARGO_PKG_VERSION"));
    // Built from this repository: a 40-digit commit and a known dirty flag.
    let commit = p["git_commit"].as_str().expect("the commit cspr was built from");
    assert!(commit.len() == 40 && commit.chars().all(|c| c.is_ascii_hexdigit()), "{commit}");
    assert!(p["git_dirty"].is_boolean());
    assert_eq!(p["threads"], 1, "the threads asked for");
    assert_eq!(p["matmul_requested"], "bf16", "fast.toml asks for bf16");
    let amx = cspr::nn::kernels::amx::amx_available();
    assert_eq!(p["matmul_ran"], if amx { "bf16-amx" } else { "f32" });
    let features: Vec<&str> = p["cpu_features"].as_array().unwrap().iter().map(|f| f.as_str().unwrap()).collect();
    #[cfg(target_arch = "x86_64")]
    assert_eq!(features.contains(&"avx2"), std::arch::is_x86_feature_detected!("avx2"), "{features:?}");
    assert_eq!(features.contains(&"amx-bf16"), amx);
    if std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|c| c.contains("model name")) {
        assert!(p["cpu_model"].as_str().is_some_and(|m| !m.is_empty()));
    }
    assert_eq!(p["env_backend"], "gpu");
    assert!(p["adapter"].as_str().is_some_and(|a| !a.is_empty()), "the wgpu adapter: {}", p["adapter"]);
    assert_eq!(p["learner_device"], "cpu");
    let cmd: Vec<&str> = p["command_line"].as_array().unwrap().iter().map(|a| a.as_str().unwrap()).collect();
    assert!(cmd.len() > 3 && cmd[0].ends_with("cspr") && cmd[1] == "train" && cmd.contains(&"train.total_env_steps=4800"), "{cmd:?}");
    let (started, ended) = (p["started_utc"].as_str().unwrap(), p["ended_utc"].as_str().unwrap());
    for t in [started, ended] {
        assert!(t.len() == 20 && t.ends_with('Z') && &t[4..5] == "-" && &t[10..11] == "T", "RFC 3339 UTC: {t}");
    }
    assert!(started <= ended);
    assert_eq!((p["planned_env_steps"].as_u64(), p["done_env_steps"].as_u64(), p["stopped_by"].as_str()), (Some(4800), Some(4800), Some("steps")));

    // One row per pair of the final evaluation, which aggregate to eval.json.
    let mut r = csv::Reader::from_path(dirs[0].join("eval_episodes.csv")).unwrap();
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    let col = |k: &str| header.iter().position(|h| h == k).unwrap();
    let rows: Vec<csv::StringRecord> = r.records().map(|x| x.unwrap()).collect();
    assert_eq!(rows.len(), 12);
    let mean = |k: &str| rows.iter().map(|x| x[col(k)].parse::<f64>().unwrap()).sum::<f64>() / 12.0;
    for k in ["mean_error", "final_error"] {
        let want = e["all"][k].as_f64().unwrap();
        assert!((mean(k) - want).abs() <= 1e-12 * want, "{k}: rows {} vs eval.json {want}", mean(k));
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// A run that a cap cuts short (the wall clock, an evaluation target) says so: at the end of its
/// printout, in eval.json and in run.json.
#[test]
fn a_run_cut_short_by_a_cap_says_so() {
    let root = tmpdir("capped");
    let dir = root.join("run");
    let sets: Vec<&str> = RESUME_SETS.iter().copied().chain(["train.total_env_steps=100000000", "train.max_wall_s=0.5", "train.checkpoint_interval=0"]).collect();
    let out = train_cmd(&dir, &sets).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let last = err.trim_end().lines().last().unwrap();
    assert!(last.starts_with("STOPPED EARLY by train.max_wall_s") && last.contains("of 100000000 planned env steps"), "{err}");
    let e = read_json(&dir.join("eval.json"));
    let done = e["done_env_steps"].as_u64().unwrap();
    assert!(done > 0 && done < 100_000_000, "{done}");
    assert_eq!((e["planned_env_steps"].as_u64(), e["stopped_by"].as_str()), (Some(100_000_000), Some("max_wall_s")));
    let p = &read_json(&dir.join("run.json"))["provenance"];
    assert_eq!((p["done_env_steps"].as_u64(), p["stopped_by"].as_str()), (Some(done), Some("max_wall_s")));
    assert_eq!(p["threads"].as_u64(), Some(std::thread::available_parallelism().map(|n| n.get().min(2)).unwrap_or(1) as u64));
    let ran = if cspr::nn::kernels::amx::amx_available() { "bf16-amx" } else { "f32" };
    assert_eq!((p["env_backend"].as_str(), p["adapter"].as_str(), p["matmul_requested"].as_str(), p["matmul_ran"].as_str()), (Some("cpu"), None, Some("bf16"), Some(ran)));

    // The evaluation target as the cap: any error meets 10 m, so the first evaluation (2000
    // steps, RESUME_SETS) ends the run.
    let dir = root.join("goal");
    let sets: Vec<&str> = RESUME_SETS.iter().copied().chain(["train.stop_final_error=10", "train.checkpoint_interval=0"]).collect();
    let out = train_cmd(&dir, &sets).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.trim_end().lines().last().unwrap().starts_with("STOPPED EARLY by train.stop_final_error: 2000 of 6000 planned env steps"), "{err}");
    let e = read_json(&dir.join("eval.json"));
    assert_eq!((e["done_env_steps"].as_u64(), e["stopped_by"].as_str()), (Some(2000), Some("stop_final_error")));
    let _ = std::fs::remove_dir_all(&root);
}
