//! The native APG rollout (`apg::rollout_gradient_native`, the actor on `nn::native` in blocks
//! of pairs) against the candle one (`apg::rollout_gradient`, itself held to finite
//! differences of the rollout in tests/apg.rs): the same objective and gradient within f32
//! tolerance, on the paper's robot and a spatial 4-cable robot, with terminations and weighted
//! pairs; and the same bits for any thread count.
use candle_core::Device;
use cspr::apg::{rollout_gradient, rollout_gradient_native, ApgLearner, Model, NativeWorkspace, RolloutStats, BLOCK_ROWS};
use cspr::config::{ActionMode, Activation, ApgConfig, Config, Observation, Workspace};
use cspr::env::dynamics::Params;
use cspr::env::robot::{self, Robot};
use cspr::env::rng;
use cspr::nn::MlpGrads;

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
}

/// `apg-pd.toml`'s task (PD residual with the speed fade, the rate penalty) with a random
/// (not zero) output layer, so the actor shapes the rollout from the first step.
fn task() -> Config {
    let mut cfg = Config::from_file(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/apg-pd.toml"))).unwrap();
    cfg.apg.actor_hidden = vec![64, 64];
    cfg.apg.actor_out_init_scale = 1.0;
    cfg.apg.horizon = 80;
    cfg.apg.terminal_steps = 20;
    cfg
}

fn flat(g: &MlpGrads) -> Vec<Vec<f32>> {
    g.flat().iter().map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
}

/// Largest entry difference over the largest entry, over every tensor.
fn rel_err(a: &MlpGrads, b: &MlpGrads) -> f64 {
    let (a, b) = (flat(a), flat(b));
    let scale = b.iter().flatten().fold(0f32, |m, x| m.max(x.abs())) as f64;
    let diff = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs() as f64).fold(0.0, f64::max);
    diff / scale
}

fn both<M: Model>(cfg: &ApgConfig, learner: &ApgLearner, starts: &[M::State], w: &[f64], model: &M) -> ((RolloutStats, MlpGrads), (RolloutStats, MlpGrads)) {
    let p = pool(2);
    let reference = rollout_gradient(learner.actor(), starts, w, model, cfg, &p).unwrap();
    let native = rollout_gradient_native(learner.actor(), starts, w, model, cfg, &p, &mut NativeWorkspace::default()).unwrap();
    (reference, native)
}

fn check(what: &str, (r, n): ((RolloutStats, MlpGrads), (RolloutStats, MlpGrads)), tol: f64) {
    let (sr, gr) = r;
    let (sn, gn) = n;
    assert_eq!(sr.steps, sn.steps, "{what}: live steps");
    assert!((sr.reward_mean - sn.reward_mean).abs() <= 1e-6 * sr.reward_mean.abs(), "{what}: objective {} against {}", sn.reward_mean, sr.reward_mean);
    assert!((sr.grad_norm - sn.grad_norm).abs() <= tol * sr.grad_norm, "{what}: gradient norm {} against {}", sn.grad_norm, sr.grad_norm);
    let e = rel_err(&gn, &gr);
    assert!(e < tol, "{what}: gradient differs by {e:.2e} of its largest entry");
}

#[test]
fn native_rollout_matches_candle_on_the_paper_robot() {
    let cfg = task();
    let prm = Params::from_config(&cfg);
    // 37 pairs: two full blocks and a partial one; unequal weights.
    let n = 2 * BLOCK_ROWS + 5;
    let starts: Vec<_> = (0..n as u32).map(|i| rng::reset_state(3, i, 0, &prm)).collect();
    let w: Vec<f64> = (0..n).map(|i| 0.5 + (i % 3) as f64).collect();
    let learner = ApgLearner::new(&cfg.apg, &Device::Cpu, 5).unwrap();
    check("paper", both(&cfg.apg, &learner, &starts, &w, &prm), 1e-4);
}

#[test]
fn native_rollout_matches_candle_with_terminations() {
    // The free workspace with a small box: some pairs leave it and stop mid-rollout.
    let mut cfg = task();
    cfg.task.workspace = Workspace::Free;
    cfg.task.free_box.x = [0.3, 0.7];
    cfg.task.free_box.y = [-0.15, 0.15];
    cfg.task.action = ActionMode::Residual;
    cfg.apg.activation = Activation::Tanh;
    let prm = Params::from_config(&cfg);
    let n = BLOCK_ROWS + 3;
    let starts: Vec<_> = (0..n as u32).map(|i| rng::reset_state(4, i, 0, &prm)).collect();
    let learner = ApgLearner::new(&cfg.apg, &Device::Cpu, 6).unwrap();
    let ((sr, gr), native) = both(&cfg.apg, &learner, &starts, &vec![1.0; n], &prm);
    assert!(sr.steps < (n * cfg.apg.horizon) as u64, "no pair terminated: the test does not exercise it");
    check("free workspace", ((sr, gr), native), 1e-4);
}

#[test]
fn native_rollout_matches_candle_on_a_spatial_robot() {
    let mut cfg = Config::from_file(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/apg-spatial-4cable.toml"))).unwrap();
    cfg.apg.actor_hidden = vec![48, 32];
    cfg.apg.actor_out_init_scale = 1.0;
    cfg.apg.horizon = 40;
    cfg.task.observation = Observation::Relative;
    let rb = Robot::from_config(&cfg).unwrap();
    let n = BLOCK_ROWS + 1;
    let starts: Vec<_> = (0..n as u32).map(|i| robot::reset_state(2, i, 0, &rb)).collect();
    let learner = ApgLearner::with_dims(&cfg.apg, &Device::Cpu, 8, (Model::obs_dim(&rb), Model::act_dim(&rb))).unwrap();
    check("spatial 4-cable", both(&cfg.apg, &learner, &starts, &vec![1.0; n], &rb), 1e-4);
}

/// The blocks are fixed and added in order: 1, 2 and 3 threads give the same bits.
#[test]
fn native_rollout_is_the_same_for_any_thread_count() {
    let cfg = task();
    let prm = Params::from_config(&cfg);
    let n = 4 * BLOCK_ROWS;
    let starts: Vec<_> = (0..n as u32).map(|i| rng::reset_state(9, i, 0, &prm)).collect();
    let learner = ApgLearner::new(&cfg.apg, &Device::Cpu, 1).unwrap();
    let w = vec![1.0; n];
    let run = |threads| {
        let (s, g) = rollout_gradient_native(learner.actor(), &starts, &w, &prm, &cfg.apg, &pool(threads), &mut NativeWorkspace::default()).unwrap();
        (s, flat(&g))
    };
    let one = run(1);
    assert!(one.0.grad_norm > 0.0);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    // A reused workspace changes nothing either.
    let mut ws = NativeWorkspace::default();
    let p = pool(2);
    let a = rollout_gradient_native(learner.actor(), &starts, &w, &prm, &cfg.apg, &p, &mut ws).unwrap();
    let b = rollout_gradient_native(learner.actor(), &starts, &w, &prm, &cfg.apg, &p, &mut ws).unwrap();
    assert_eq!((a.0, flat(&a.1)), (b.0, flat(&b.1)));
}
