//! APG through the randomised physics and the measurement model (`apg::Robust`): its step is
//! the `cpu` env's under `[randomize]` bit for bit (the same resets, true states, rewards and
//! observations), its augmented Jacobian is the central difference of that composed step, its
//! rollout gradient is the finite difference of the rollout's objective, an all-zero
//! `[randomize]` is the nominal robot model to the last bit, and `cspr train` refuses what the
//! model does not hold (exit 2, naming the field).
mod apg_common;
use candle_core::Device;
use cspr::apg::{ApgLearner, Model, Robust};
use cspr::config::{Activation, ApgConfig, Config, RandomizeConfig, VelocitySensing};
use cspr::env::robot::{self, Robot};
use cspr::env::{BatchedEnv, Input, RobotEnv};
use std::path::Path;
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn config(name: &str) -> Config {
    Config::from_file(&Path::new(ROOT).join("configs").join(format!("{name}.toml"))).unwrap_or_else(|e| panic!("{e}"))
}

fn lab() -> RandomizeConfig {
    cspr::config::read_preset(&Path::new(ROOT).join("configs/randomize/lab.toml")).unwrap()
}

/// The lab preset with delay lines of several entries and noisy velocity (both delay lines
/// wrap around within a few steps).
fn long_delays() -> RandomizeConfig {
    RandomizeConfig { actuator_delay_steps: 2, observation_delay_steps: 3, ..lab() }
}

fn noisy_velocity() -> RandomizeConfig {
    RandomizeConfig { velocity: VelocitySensing::Noisy, velocity_noise: 0.01, observation_delay_steps: 1, ..lab() }
}

/// Config `name` with `r` as its `[randomize]`, and its model.
fn setup(name: &str, r: &RandomizeConfig) -> (Config, Robust) {
    let mut cfg = config(name);
    cfg.randomize = Some(r.clone());
    let model = Robust::new(Robot::from_config(&cfg).unwrap(), r).unwrap();
    (cfg, model)
}

/// Pseudo-random actions in [-amp, amp] (an LCG), `n` of them.
fn actions(state: &mut u64, n: usize, amp: f64) -> Vec<f64> {
    (0..n)
        .map(|_| {
            *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            amp * (((*state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0)
        })
        .collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The true state's floats (position, velocity, acceleration, last applied tensions, target).
fn true_floats(s: &robot::RState) -> Vec<f64> {
    [s.p.as_slice(), s.v.as_slice(), s.a.as_slice(), &s.t_prev[..], s.target.as_slice()].concat()
}

/// A rollout of the model and `cspr`'s cpu env (`RobotEnv`) from the same reset, under the same
/// actions (f32, as the env takes them; some beyond +-1, clamped by both): the same true states,
/// rewards, errors and observations bit for bit, through an episode's end and the env's reset
/// into the next episode (the model's start of episode 1).
#[test]
fn the_model_steps_as_the_cpu_env_bit_for_bit() {
    for (name, r) in [("robust-apg", lab()), ("robust-apg", long_delays()), ("robust-apg", noisy_velocity()), ("spatial-4cable", long_delays())] {
        let (mut cfg, model) = setup(name, &r);
        cfg.task.episode_steps = 250;
        let model = Robust { robot: Robot::from_config(&cfg).unwrap(), ..model };
        let (n, seed, na, od) = (5usize, 3u64, Model::act_dim(&model), Model::obs_dim(&model));
        let mut env = RobotEnv::new(&cfg, n).unwrap();
        let mut obs = env.reset(seed).unwrap();
        let mut states: Vec<_> = (0..n as u32).map(|i| model.begin(seed, i, 0)).collect();
        let mut lcg = 99;
        let mut o = vec![0f32; od];
        for k in 0..400 {
            if k == 250 {
                // The env truncated and reset every environment into episode 1.
                states = (0..n as u32).map(|i| model.begin(seed, i, 1)).collect();
            }
            for i in 0..n {
                assert_eq!(bits(&true_floats(&env.states()[i])), bits(&true_floats(&states[i].s)), "{name} step {k} env {i}: true state");
                assert_eq!((env.states()[i].step, env.states()[i].episode), (states[i].s.step, states[i].s.episode));
                model.observe(&states[i], &mut o);
                let want: Vec<u32> = obs[i * od..(i + 1) * od].iter().map(|x| x.to_bits()).collect();
                assert_eq!(o.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), want, "{name} step {k} env {i}: observation");
            }
            let u: Vec<f32> = actions(&mut lcg, n * na, 1.3).iter().map(|x| *x as f32).collect();
            let out = env.step(Input::Actions(&u)).unwrap().clone();
            for i in 0..n {
                let ui: Vec<f64> = u[i * na..(i + 1) * na].iter().map(|x| f64::from(*x)).collect();
                let info = model.step(&mut states[i], &ui);
                assert_eq!((info.reward as f32).to_bits(), out.reward[i].to_bits(), "{name} step {k} env {i}: reward");
                assert_eq!((info.error as f32).to_bits(), out.error[i].to_bits(), "{name} step {k} env {i}: error");
            }
            obs = out.obs;
        }
    }
}

/// States along rollouts of the model: (state, action) pairs at steps `at` of `envs` pairs.
fn states_along(model: &Robust, envs: u32, at: &[usize], amp: f64) -> Vec<(cspr::apg::RobustState, Vec<f64>)> {
    let na = Model::act_dim(model);
    let mut lcg = 7;
    let mut out = Vec::new();
    for e in 0..envs {
        let mut s = model.begin(11, e, 2);
        for k in 0..=*at.iter().max().unwrap() {
            let u = actions(&mut lcg, na, amp);
            if at.contains(&k) {
                out.push((s, u.clone()));
            }
            model.step(&mut s, &u);
        }
    }
    out
}

/// The exact Jacobian of the composed step (actuators, true robot, sensors) equals its central
/// differences at states of the landing, the settling and the hold (tensions from near t_min to
/// near t_max), of the planar paper robot and a spatial 4-cable robot, with one- to four-entry
/// delay lines and both velocity sensors, at two widths; and where the command is delayed, this step's
/// action moves nothing of the true state (its effect is in the delay line only).
#[test]
fn the_augmented_jacobian_is_the_central_difference_of_the_composed_step() {
    for (name, r) in [("robust-apg", lab()), ("robust-apg", long_delays()), ("spatial-4cable", long_delays()), ("robust-apg", noisy_velocity())] {
        let (_, model) = setup(name, &r);
        let (ns, na, d) = (model.state_dim(), Model::act_dim(&model), model.robot.dim);
        let mut reached = 0;
        // From step 8 on: in the first steps the slack cables sit at t_min with t_prev = t_min,
        // on the kink of the rate penalty |t - t_prev| (sign +1 there, central differences 0).
        for (s, u) in states_along(&model, 3, &[8, 12, 30, 80, 150, 299], 0.8) {
            let (next, info, exact) = model.step_jacobian(&s, &u);
            let mut plain = s;
            let plain_info = model.step(&mut plain, &u);
            assert_eq!(next, plain, "{name}: the next state is the f64 step's");
            assert_eq!(info, plain_info);
            assert!(exact.max_abs() > 0.0);
            for h in [1e-5, 1e-6] {
                let (_, _, fd) = model.step_jacobian_fd(&s, &u, h);
                let worst = [(&exact.dx, &fd.dx), (&exact.du, &fd.du), (&exact.rx, &fd.rx), (&exact.ru, &fd.ru)]
                    .iter()
                    .flat_map(|(a, b)| a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs() / (1.0 + x.abs())))
                    .fold(0.0, f64::max);
                println!("{name} step {} h {h}: worst relative difference {worst:.2e}", s.s.step);
                assert!(worst < 1e-5, "{name} step {}: exact against central differences (h {h}): worst relative {worst:.3e}", s.s.step);
            }
            if r.actuator_delay_steps > 0 {
                for i in 0..2 * d {
                    assert!(exact.du[i * na..(i + 1) * na].iter().all(|x| *x == 0.0), "{name}: a delayed command moved the true state at once");
                }
            }
            // (Where every commanded tension is clamped to a limit the action moves nothing.)
            reached += exact.du.iter().any(|x| *x != 0.0) as usize;
            assert_eq!(exact.dx.len(), ns * ns);
        }
        assert!(reached > 0, "{name}: the action reached nothing at any state");
    }
}

fn pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap()
}

/// The directional derivative of the rollout's mean reward along a pseudo-random direction in
/// parameter space equals its central difference: the exact Jacobians of the closed loop
/// through the actuators, the true robot and the sensors, carried back through 40 steps.
#[test]
fn robust_rollout_gradient_matches_finite_differences_of_the_rollout() {
    for (name, r) in [("robust-apg", lab()), ("spatial-4cable", long_delays())] {
        let (mut cfg, _) = setup(name, &r);
        cfg.task.residual_scale = 0.2;
        cfg.apg.actor_hidden = vec![16, 16];
        cfg.apg.activation = Activation::Tanh;
        cfg.apg.actor_out_init_scale = 1.0;
        let model = Robust::new(Robot::from_config(&cfg).unwrap(), &r).unwrap();
        let learner = ApgLearner::with_dims(&cfg.apg, &Device::Cpu, 7, (Model::obs_dim(&model), Model::act_dim(&model))).unwrap();
        let starts: Vec<_> = (0..3).map(|i| model.begin(4, i, 0)).collect();
        let pw = [1.0, 2.0, 0.5];
        let apg = ApgConfig { horizon: 40, terminal_steps: 10, ..ApgConfig::default() };
        apg_common::assert_agrees(name, apg_common::directional_derivatives(learner.actor(), &starts, &pw, &model, &apg, &pool(), 12345, 1e-3), 1e-7);
    }
}

/// With every magnitude 0 the model is the nominal robot's (`Model for Robot`): the same
/// states bit for bit, and the same rollout gradient (to roundoff: the adjoint runs through
/// more, zero, entries in another order).
#[test]
fn an_all_zero_section_is_the_nominal_robot_model() {
    let mut cfg = config("robust-apg");
    cfg.task.residual_scale = 0.2;
    cfg.apg.actor_hidden = vec![16, 16];
    cfg.apg.actor_out_init_scale = 1.0;
    let r = Robot::from_config(&cfg).unwrap();
    let zero = RandomizeConfig { seed: 5, ..Default::default() };
    let model = Robust::new(r, &zero).unwrap();
    let starts: Vec<_> = (0..4).map(|i| model.begin(9, i, 3)).collect();
    let nominal: Vec<_> = (0..4).map(|i| robot::reset_state(9, i, 3, &r)).collect();
    let mut lcg = 1;
    let (mut a, mut b) = (starts.clone(), nominal.clone());
    for _ in 0..300 {
        for (x, y) in a.iter_mut().zip(b.iter_mut()) {
            let u = actions(&mut lcg, 2, 1.0);
            let (ia, ib) = (model.step(x, &u), Model::step(&r, y, &u));
            assert_eq!(bits(&true_floats(&x.s)), bits(&true_floats(y)));
            assert_eq!(ia.reward.to_bits(), ib.reward.to_bits());
        }
    }
    let learner = ApgLearner::with_dims(&cfg.apg, &Device::Cpu, 3, (Model::obs_dim(&r), Model::act_dim(&r))).unwrap();
    let apg = ApgConfig { horizon: 60, ..ApgConfig::default() };
    let pw = [1.0; 4];
    let (sa, ga) = cspr::apg::rollout_gradient(learner.actor(), &starts, &pw, &model, &apg, &pool()).unwrap();
    let (sb, gb) = cspr::apg::rollout_gradient(learner.actor(), &nominal, &pw, &r, &apg, &pool()).unwrap();
    assert_eq!(sa.reward_mean.to_bits(), sb.reward_mean.to_bits());
    let (fa, fb) = (ga.flat(), gb.flat());
    let mut diff = 0.0f64;
    for (x, y) in fa.iter().zip(&fb) {
        let (x, y) = (x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), y.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        for (p, q) in x.iter().zip(&y) {
            diff = diff.max(f64::from((p - q).abs()));
        }
    }
    assert!(sa.grad_norm > 0.0 && diff <= 1e-5 * sa.grad_norm, "gradients differ by {diff} (norm {})", sa.grad_norm);
}

/// `cspr train` with APG under `[randomize]` refuses what the model does not hold: exit 2, the
/// field named, nothing written.
#[test]
fn apg_refuses_what_its_robust_model_does_not_hold() {
    let dir = std::env::temp_dir().join(format!("cspr-apg-robust-refuse-{}", std::process::id()));
    for (set, field) in [
        ("task.reference=\"circle\"", "task.reference"),
        ("randomize.actuator_delay_steps=5", "randomize.actuator_delay_steps"),
        ("randomize.observation_delay_steps=9", "randomize.observation_delay_steps"),
    ] {
        let out = dir.join("out");
        let o = Command::new(env!("CARGO_BIN_EXE_cspr"))
            .args(["train", "--config", "configs/robust-apg.toml", "--set", set, "--out"])
            .arg(&out)
            .current_dir(ROOT)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(field), "{set}: the message does not name {field}: {err}");
        assert!(!out.exists(), "{set} wrote {}", out.display());
    }
    std::fs::remove_dir_all(&dir).ok();
}

