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
            for (i, &e) in r.final_errors.iter().enumerate() {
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
    assert_eq!(a.final_errors, b.final_errors);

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
