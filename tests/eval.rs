//! Evaluation and rollouts in the terminating workspaces: an episode that ends in a terminal
//! state keeps its terminal error for the rest of the evaluation (the env's auto-reset to another
//! pair is not part of it), and a rollout ends on the terminal state, not on an auto-reset one.
use candle_core::{Device, Tensor};
use cspr::config::{Backend, Config, Workspace};
use cspr::env::{ACT_DIM, OBS_DIM};
use cspr::eval::{evaluate, Driver, EvalSet};
use cspr::rollout::{rollout, Drive};
use cspr::config::Activation;
use cspr::nn::{Dense, Kernels, Mlp};
use cspr::sac::Actor;

/// An actor whose deterministic action is tanh(-10) ~ -1 everywhere: zero tension, free fall.
fn falling_actor() -> Actor {
    let dev = Device::Cpu;
    let h = 4;
    let w0 = Tensor::zeros((1, OBS_DIM, h), candle_core::DType::F32, &dev).unwrap();
    let b0 = Tensor::zeros((1, 1, h), candle_core::DType::F32, &dev).unwrap();
    let w1 = Tensor::zeros((1, h, 2 * ACT_DIM), candle_core::DType::F32, &dev).unwrap();
    let b1 = Tensor::from_vec(vec![-10.0f32, -10.0, 0.0, 0.0], (1, 1, 2 * ACT_DIM), &dev).unwrap();
    let layers = vec![Dense { weight: w0, bias: b0 }, Dense { weight: w1, bias: b1 }];
    let mlp = Mlp::from_layers(layers, Activation::Relu, Kernels::CpuFused).unwrap();
    Actor::from_mlp(mlp, ACT_DIM, -20.0, 2.0).unwrap()
}

fn config(workspace: Workspace) -> Config {
    let mut cfg = Config::default();
    cfg.task.workspace = workspace;
    cfg.task.episode_steps = 400; // 2 s: the mass leaves the box early in the episode
    cfg
}

#[test]
fn a_terminated_episode_keeps_its_terminal_error_in_the_evaluation() {
    let actor = falling_actor();
    let dev = Device::Cpu;
    for workspace in [Workspace::Terminate, Workspace::Free] {
        let cfg = config(workspace);
        let set = EvalSet::from_config(&cfg, 12, 99);
        for backend in [Backend::Cpu, Backend::Gpu] {
            let mut env = match cspr::env::make_env(&cfg, backend, set.len()) {
                Ok(e) => e,
                Err(e) if backend == Backend::Gpu && std::env::var("CI").is_err() => {
                    eprintln!("SKIPPED the gpu backend: {e:#}");
                    continue;
                }
                Err(e) => panic!("{e:#}"),
            };
            let r = evaluate(&cfg, env.as_mut(), &Driver::Policy { actor: &actor, device: &dev }, &set).unwrap();
            assert_eq!(r.all.terminated_fraction, 1.0, "{workspace:?} {backend:?}: every episode falls out");
            // After the last termination the mean error over the set no longer moves.
            let tail = &r.per_step_mean_error[300..];
            assert!(tail.iter().all(|&e| e == tail[0]), "{workspace:?} {backend:?}: errors after termination change");
            // The final error of each episode is its terminal error: the target's distance to
            // where the mass left (the wall at x = 1.5, or beyond x = 3 in the free box).
            let exit_x = if workspace == Workspace::Free { 3.0 } else { 1.5 };
            for (i, e) in r.episodes.iter().map(|ep| ep.final_error).enumerate() {
                let t = set.targets[i];
                let lower = ((exit_x - t[0]).powi(2)).sqrt();
                assert!(e >= lower - 1e-3 && e < lower + 0.3, "{workspace:?} {backend:?} pair {i}: final error {e}, target {t:?}");
            }
        }
    }
}

#[test]
fn a_rollout_ends_on_the_terminal_state() {
    let actor = falling_actor();
    let dev = Device::Cpu;
    for workspace in [Workspace::Terminate, Workspace::Free] {
        let cfg = config(workspace);
        let rows = rollout(&cfg, Backend::Cpu, &[0.5, 0.0], &[0.5, 0.1], 400, &Drive::Policy { actor: &actor, device: &dev }).unwrap();
        let last = rows.last().unwrap();
        assert!(last.done, "{workspace:?}: the episode ends");
        assert!(rows.len() < 400, "{workspace:?}: stops at the termination");
        let exit_x = if workspace == Workspace::Free { 3.0 } else { 1.5 };
        assert!((last.p.x - exit_x).abs() < 0.1, "{workspace:?}: last row at x = {} (not an auto-reset start)", last.p.x);
        assert!(rows.windows(2).all(|w| w[1].p.x >= w[0].p.x), "{workspace:?}: a fall, no jump back to a start");
    }
}

#[test]
fn rollout_refuses_positions_outside_the_workspace() {
    let cfg = Config::default();
    let drive = Drive::Pd(&cfg.control);
    for (start, target, what) in [([5.0, 9.0], [0.5, 0.0], "--start"), ([0.5, 0.0], [0.5, 0.9], "--target")] {
        let e = rollout(&cfg, Backend::Cpu, &start, &target, 10, &drive).unwrap_err();
        let ce = e.downcast_ref::<cspr::config::ConfigError>().expect("a ConfigError (exit code 2)");
        assert_eq!(ce.source_name, what);
        assert!(ce.message.contains("outside the workspace"), "{}", ce.message);
    }
}

/// `cspr eval --pairs`: the seeded set written out and read back evaluates to the same report,
/// and a malformed file is an error naming the file and the row.
#[test]
fn pairs_from_a_csv_file_evaluate_like_the_seeded_set() {
    let mut cfg = Config::default();
    cfg.task.episode_steps = 300;
    let set = EvalSet::from_config(&cfg, 9, 4242);
    let dir = std::env::temp_dir().join(format!("cspr-pairs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("pairs.csv");
    let mut text = String::from("start_x,start_y,target_x,target_y\n");
    for (s, t) in set.starts.iter().zip(&set.targets) {
        // {:?} prints the shortest representation that reads back to the same f64
        text += &format!("{:?},{:?},{:?},{:?}\n", s[0], s[1], t[0], t[1]);
    }
    std::fs::write(&path, text).unwrap();
    let read = EvalSet::read_csv(&cfg, &path).unwrap();
    assert_eq!(read.starts, set.starts);
    assert_eq!(read.targets, set.targets);
    assert_eq!(read.holdable, set.holdable);
    let driver = Driver::Pd(&cfg.control);
    let mut env = cspr::env::make_env(&cfg, Backend::Cpu, set.len()).unwrap();
    let a = evaluate(&cfg, env.as_mut(), &driver, &set).unwrap();
    let mut env = cspr::env::make_env(&cfg, Backend::Cpu, read.len()).unwrap();
    let b = evaluate(&cfg, env.as_mut(), &driver, &read).unwrap();
    assert_eq!(a.per_step_mean_error, b.per_step_mean_error);
    assert_eq!(a.episodes, b.episodes);

    std::fs::write(&path, "start_x,start_y,target_x,target_y\n0.5,0,0.2,0.1\n0.5,zero,0.2,0.1\n").unwrap();
    let e = format!("{:#}", EvalSet::read_csv(&cfg, &path).unwrap_err());
    assert!(e.contains("pairs.csv") && e.contains("pair 2"), "{e}");
    std::fs::write(&path, "start_x,start_y,target_x,target_y\n").unwrap();
    let e = format!("{:#}", EvalSet::read_csv(&cfg, &path).unwrap_err());
    assert!(e.contains("no pairs"), "{e}");
    let e = format!("{:#}", EvalSet::read_csv(&cfg, &dir.join("absent.csv")).unwrap_err());
    assert!(e.contains("absent.csv"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// eval_episodes.csv as read back: one map per row, header -> field.
fn read_episodes_csv(path: &std::path::Path) -> Vec<std::collections::HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    assert_eq!(header.join(","), cspr::eval::EPISODES_CSV_HEADER);
    r.records().map(|rec| header.iter().cloned().zip(rec.unwrap().iter().map(String::from)).collect()).collect()
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-12 * b.abs().max(1e-9), "{what}: rows give {a}, eval.json {b}");
}

/// `cspr eval --out` writes one row per pair beside eval.json, and the rows aggregate to its
/// figures: means of the errors, counts of success and termination, the largest peak tension.
#[test]
fn eval_out_writes_one_row_per_pair_that_aggregate_to_eval_json() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pd");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["eval", "--controller", "pd", "--backend", "cpu", "--episodes", "24", "--set", "task.episode_steps=600", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    let rows = read_episodes_csv(&out.join("eval_episodes.csv"));
    assert_eq!(rows.len(), 24);
    let set = EvalSet::from_config(&Config::embedded_default().unwrap(), 24, Config::embedded_default().unwrap().eval.seed);
    let num = |r: &std::collections::HashMap<String, String>, k: &str| -> f64 { r[k].parse().unwrap_or_else(|_| panic!("{k} = {:?}", r[k])) };
    let yes = |r: &std::collections::HashMap<String, String>, k: &str| -> bool { r[k].parse().unwrap_or_else(|_| panic!("{k} = {:?}", r[k])) };
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r["episode"], i.to_string());
        assert_eq!([num(r, "start_x"), num(r, "start_y")], set.starts[i], "pair {i}'s start, to the bit");
        assert_eq!([num(r, "target_x"), num(r, "target_y")], set.targets[i]);
        assert_eq!(yes(r, "holdable"), set.holdable[i]);
    }
    for (subset, keep) in [("all", &(|_: &std::collections::HashMap<String, String>| true) as &dyn Fn(&_) -> bool), ("holdable", &|r| yes(r, "holdable"))] {
        let rs: Vec<_> = rows.iter().filter(|r| keep(r)).collect();
        let m = rs.len() as f64;
        let s = &e[subset];
        assert_eq!(s["episodes"].as_u64(), Some(rs.len() as u64));
        let mean = |k: &str| rs.iter().map(|r| num(r, k)).sum::<f64>() / m;
        for k in ["mean_error", "final_error", "final_spread", "at_limit_fraction", "tension_change"] {
            close(mean(k), s[k].as_f64().unwrap(), &format!("{subset}.{k}"));
        }
        close(rs.iter().filter(|r| yes(r, "success")).count() as f64 / m, s["success_rate"].as_f64().unwrap(), "success_rate");
        close(rs.iter().filter(|r| yes(r, "terminated")).count() as f64 / m, s["terminated_fraction"].as_f64().unwrap(), "terminated_fraction");
        let peak = rs.iter().map(|r| num(r, "peak_tension")).fold(0.0, f64::max);
        assert_eq!(peak, s["peak_tension"].as_f64().unwrap());
        let settled: Vec<f64> = rs.iter().filter(|r| !r["settle_time_s"].is_empty()).map(|r| num(r, "settle_time_s")).collect();
        close(settled.len() as f64 / m, s["settled_fraction"].as_f64().unwrap(), "settled_fraction");
        if !settled.is_empty() {
            close(settled.iter().sum::<f64>() / settled.len() as f64, s["settle_time_s"].as_f64().unwrap(), "settle_time_s");
        }
    }
    // The PD holds every holdable target: a real mix of successes to count, no termination.
    assert!(rows.iter().any(|r| yes(r, "success")) && rows.iter().all(|r| !yes(r, "terminated") && r["terminated_step"].is_empty()));
}

/// An episode that leaves the workspace is marked in its row, with the step it ended at.
#[test]
fn episodes_that_leave_the_workspace_are_marked_with_their_step() {
    let actor = falling_actor();
    let dev = Device::Cpu;
    let cfg = config(Workspace::Free);
    let set = EvalSet::from_config(&cfg, 6, 99);
    let mut env = cspr::env::make_env(&cfg, Backend::Cpu, set.len()).unwrap();
    let r = evaluate(&cfg, env.as_mut(), &Driver::Policy { actor: &actor, device: &dev }, &set).unwrap();
    assert_eq!(r.episodes.len(), 6);
    let dir = tempfile::tempdir().unwrap();
    cspr::eval::write_episodes_csv(&r, &dir.path().join("e.csv")).unwrap();
    let rows = read_episodes_csv(&dir.path().join("e.csv"));
    for (i, (ep, row)) in r.episodes.iter().zip(&rows).enumerate() {
        assert!(ep.terminated && row["terminated"] == "true", "pair {i} falls out");
        let k = ep.terminated_step.expect("the step it left at");
        assert!(k > 1 && k < cfg.task.episode_steps, "pair {i} left at step {k}");
        assert_eq!(row["terminated_step"], k.to_string());
        // Free fall from rest: x - x0 = g t^2 / 2 reaches the box's edge at x = 3 at step k.
        let t = k as f64 * cfg.task.dt;
        let x0 = set.starts[i][0];
        let fallen = 0.5 * 9.81 * t * t;
        assert!((x0 + fallen - 3.0).abs() < 0.1, "pair {i}: left at {k} ({t} s), from x0 = {x0}: fell {fallen} m");
    }
}
