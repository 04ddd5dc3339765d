//! Analytic policy gradients on a tracking task (`apg::Tracking`): the model's steps are the
//! batched environment's (same path draws, same references, same rewards), its rollout
//! gradient matches finite differences of the rollout on a family of circles, and the configs
//! APG cannot differentiate are refused with the field named.
mod apg_common;
use candle_core::Device;
use cspr::apg::{ApgLearner, Model, TrackState, Tracking};
use cspr::config::{Activation, ApgConfig, Config, PathKind};
use cspr::env::reference::PathSpec;
use cspr::env::robot::Robot;
use cspr::env::{BatchedEnv, Input, RobotEnv};
use std::path::PathBuf;

fn config(name: &str) -> Config {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs")).join(format!("{name}.toml"));
    Config::from_file(&path).unwrap_or_else(|e| panic!("{e}"))
}

/// The circle family of `spatial-4cable-circle.toml` (random centre, radius, speed, phase).
fn circles() -> Config {
    let mut cfg = config("spatial-4cable-circle");
    cfg.path.random = true;
    cfg
}

fn starts(cfg: &Config, seed: u64, n: u32, episode: u32) -> (Tracking, Vec<TrackState>) {
    let r = Robot::from_config(cfg).unwrap();
    let spec = PathSpec::from_config(cfg).unwrap().expect("a path config");
    let s = (0..n).map(|i| TrackState::begin(&spec, seed, i, episode, &r).expect("a periodic path")).collect();
    (Tracking { robot: r }, s)
}

/// What APG differentiates is what the environments run: 300 steps of the same actions give
/// the same observations and rewards (f32) on the batched cpu env and on the model.
#[test]
fn tracking_model_steps_like_the_batched_env() {
    for kind in [PathKind::Circle, PathKind::Figure8, PathKind::Helix] {
        let mut cfg = circles();
        cfg.task.reference = kind;
        let n = 4;
        let mut env = RobotEnv::new(&cfg, n).unwrap();
        let obs0 = env.reset(9).unwrap();
        let (model, mut st) = starts(&cfg, 9, n as u32, 0);
        let (no, na) = (model.obs_dim(), model.act_dim());
        assert_eq!(env.obs_dim(), no);
        let mut o = vec![0.0f32; no];
        for (i, s) in st.iter().enumerate() {
            model.observe(s, &mut o);
            assert_eq!(&obs0[i * no..(i + 1) * no], &o[..], "{kind:?} env {i}: first observation");
        }
        for k in 0..300 {
            let u: Vec<f32> = (0..n * na).map(|j| 0.3 * ((k * 7 + j * 3) as f32).sin()).collect();
            let out = env.step(Input::Actions(&u)).unwrap().clone();
            for (i, s) in st.iter_mut().enumerate() {
                let uu: Vec<f64> = u[i * na..(i + 1) * na].iter().map(|&x| x as f64).collect();
                let info = model.step(s, &uu);
                model.observe(s, &mut o);
                assert_eq!(&out.obs[i * no..(i + 1) * no], &o[..], "{kind:?} env {i} step {k}: observation");
                assert_eq!(out.reward[i], info.reward as f32, "{kind:?} env {i} step {k}: reward");
            }
        }
    }
}

/// The directional derivative of the rollout's mean reward along a pseudo-random direction in
/// parameter space equals its central difference on a family of moving references.
#[test]
fn tracking_rollout_gradient_matches_finite_differences_of_the_rollout() {
    let mut cfg = circles();
    cfg.task.residual_scale = 0.2;
    cfg.apg.actor_hidden = vec![16, 16];
    cfg.apg.activation = Activation::Tanh;
    cfg.apg.actor_out_init_scale = 1.0;
    let (model, st) = starts(&cfg, 4, 3, 0);
    let learner = ApgLearner::with_dims(&cfg.apg, &Device::Cpu, 7, (model.obs_dim(), model.act_dim())).unwrap();
    let actor = learner.actor();
    let pw = [1.0, 2.0, 0.5];
    let apg = ApgConfig { horizon: 60, terminal_steps: 10, ..ApgConfig::default() };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    apg_common::assert_agrees("circles", apg_common::directional_derivatives(actor, &st, &pw, &model, &apg, &pool, 99, 1e-3), 1e-7);
}

/// The step Jacobians of the tracking step agree with central differences of the same step
/// (the moving reference held as the constant it is).
#[test]
fn tracking_step_jacobian_matches_central_differences() {
    let cfg = circles();
    let (model, st) = starts(&cfg, 3, 5, 2);
    for (i, s) in st.iter().enumerate() {
        let mut s = *s;
        for _ in 0..50 {
            model.step(&mut s, &vec![0.1; model.act_dim()]);
        }
        let u: Vec<f64> = (0..model.act_dim()).map(|j| 0.2 * ((i + j) as f64).cos()).collect();
        let (a, ia, ja) = model.step_jacobian(&s, &u);
        let (b, ib, jb) = model.step_jacobian_fd(&s, &u, 1e-6);
        assert_eq!(a, b, "env {i}: the next state");
        assert_eq!(ia, ib, "env {i}: the step's report");
        let scale = 1.0 + ja.dx.iter().chain(&ja.du).chain(&ja.rx).chain(&ja.ru).fold(0.0f64, |m, x| m.max(x.abs()));
        let worst = ja.dx.iter().zip(&jb.dx).chain(ja.du.iter().zip(&jb.du)).chain(ja.rx.iter().zip(&jb.rx)).chain(ja.ru.iter().zip(&jb.ru)).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(worst / scale < 1e-6, "env {i}: exact against central differences: {worst} (scale {scale})");
        assert!(ja.ru.iter().any(|x| *x != 0.0), "env {i}: the reward depends on the action");
    }
}

#[test]
fn apg_refuses_paths_it_cannot_differentiate() {
    let mut cfg = config("apg-spatial-4cable");
    cfg.task.reference = PathKind::Circle;
    cfg.validate().unwrap_or_else(|e| panic!("a circle trains with APG: {e}"));
    let dir = std::env::temp_dir().join(format!("cspr-apg-paths-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("wp.csv");
    std::fs::write(&file, "x,y,z\n0.55,0.0,0.0\n0.6,0.1,0.0\n").unwrap();
    cfg.task.reference = PathKind::Waypoints;
    cfg.path.file = file.display().to_string();
    let e = cfg.validate().unwrap_err();
    assert!(e.contains("train.algorithm") && e.contains("periodic"), "{e}");
    cfg.train.algorithm = cspr::config::Algorithm::Sac;
    cfg.validate().unwrap_or_else(|e| panic!("waypoints train with SAC: {e}"));
    std::fs::remove_dir_all(&dir).ok();
}
