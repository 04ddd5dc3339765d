//! Analytic policy gradients: the step Jacobian against the closed form of the paper's Euler
//! step, the rollout gradient against finite differences of the rollout itself, the learner's
//! way into tail windows against the policy's rollout, the save/load round trip, and learning (the objective improves on fixed pairs).
mod apg_common;
use candle_core::Device;
use cspr::apg::{advance, ApgLearner};
use cspr::config::Backend;
use cspr::rollout::{rollout, Drive};
use cspr::config::{ActionMode, Activation, ApgConfig, Config, Integrator, Observation};
use cspr::env::dynamics::{cable_units, EnvState, Params, V2};
use cspr::env::jacobian::{observation_jacobian, step_derivatives};

fn pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap()
}

fn state(p: [f64; 2], v: [f64; 2], target: [f64; 2], prm: &Params) -> EnvState {
    EnvState { p: V2::from(p), v: V2::from(v), a: prm.gravity, target: V2::from(target), step: 0, episode: 0 }
}

/// Under the Euler step with absolute tensions t = t_scale (u + 1) away from the walls,
/// p' = p + v dt + a dt^2 / 2, v' = v + a dt, a = (e1 t1 + e2 t2) / m + g: the velocity and
/// action columns are known in closed form.
#[test]
fn step_jacobian_matches_the_euler_step_in_closed_form() {
    let mut cfg = Config::default();
    cfg.task.integrator = Integrator::Euler;
    cfg.task.action = ActionMode::Absolute;
    let prm = Params::from_config(&cfg);
    let s = state([0.6, 0.1], [0.3, -0.2], [0.5, 0.0], &prm);
    let u = [0.1, -0.2];
    let d = step_derivatives(&s, u, &prm);
    let dt = prm.dt;
    // d p' / d v = dt I, d v' / d v = I.
    for (i, j, want) in [(0, 2, dt), (1, 3, dt), (0, 3, 0.0), (2, 2, 1.0), (3, 3, 1.0), (2, 3, 0.0)] {
        assert!((d.dnext_dstate[i][j] - want).abs() < 1e-8, "d x'[{i}] / d x[{j}] = {}, want {want}", d.dnext_dstate[i][j]);
    }
    // d v' / d u_k = e_k t_scale dt / m, d p' / d u_k = e_k t_scale dt^2 / (2 m).
    let e = cable_units(s.p, &prm);
    for k in 0..2 {
        for c in 0..2 {
            let dv = e[k][c] * prm.t_scale * dt / prm.mass;
            let dp = dv * 0.5 * dt;
            assert!((d.dnext_daction[2 + c][k] - dv).abs() < 1e-8, "d v'[{c}] / d u[{k}]");
            assert!((d.dnext_daction[c][k] - dp).abs() < 1e-10, "d p'[{c}] / d u[{k}]");
        }
    }
    // r3 = k3 / (1 + k4 eps): d r / d u through eps' only.
    let mut next = s;
    cspr::env::action::step(&mut next, u, &prm);
    let eps = (next.target - next.p).norm();
    let dr_deps = -prm.k[2] * prm.k[3] / (1.0 + prm.k[3] * eps).powi(2);
    let unit = (next.p - next.target) / eps;
    for k in 0..2 {
        let want = dr_deps * (unit.x * d.dnext_daction[0][k] + unit.y * d.dnext_daction[1][k]);
        assert!((d.dreward_daction[k] - want).abs() < 1e-8, "d r / d u[{k}] = {}, want {want}", d.dreward_daction[k]);
    }
    // The relative observation: d (s (target - p)) / d p = -s I, d (a / |g|) / d a = I / |g|.
    cfg.task.observation = Observation::Relative;
    cfg.task.obs_error_scale = 30.0;
    let prm = Params::from_config(&cfg);
    let j = observation_jacobian(&s, &prm);
    assert!((j[0][0] + 30.0).abs() < 1e-8 && j[0][1].abs() < 1e-8 && (j[1][1] + 30.0).abs() < 1e-8);
    assert!((j[4][4] - 1.0 / 9.81).abs() < 1e-9 && (j[2][2] - 1.0).abs() < 1e-9 && j[6][0].abs() < 1e-9);
}

/// The residual-PD task of `configs/residual-pd.toml` without its kinks (no tension-rate
/// penalty, r1's |.| away from zero), on short moves where no tension saturates.
fn smooth_task() -> Config {
    let mut cfg = Config::default();
    cfg.task.action = ActionMode::PdResidual;
    cfg.task.observation = Observation::Relative;
    cfg.task.obs_error_scale = 30.0;
    cfg.task.residual_scale = 0.2;
    cfg.task.residual_fade = 0.02;
    cfg.task.reward = cspr::config::Reward::R1;
    cfg.control.omega_n = 12.0;
    cfg.control.zeta = 0.8;
    cfg.apg.actor_hidden = vec![16, 16];
    cfg.apg.activation = Activation::Tanh;
    cfg.apg.actor_out_init_scale = 1.0;
    cfg
}

fn starts(prm: &Params) -> Vec<EnvState> {
    [([0.5, 0.0], [0.56, 0.04]), ([0.7, -0.1], [0.62, -0.05]), ([0.4, 0.1], [0.45, 0.02])]
        .iter()
        .map(|(p, t)| state(*p, [0.0, 0.0], *t, prm))
        .collect()
}

/// The gradient's directional derivative along a random direction equals the central
/// difference of the rollout's mean reward along it.
#[test]
fn rollout_gradient_matches_finite_differences_of_the_rollout() {
    let cfg = smooth_task();
    let prm = Params::from_config(&cfg);
    let learner = ApgLearner::new(&cfg.apg, &Device::Cpu, 7).unwrap();
    let actor = learner.actor();
    let s0 = starts(&prm);
    // A terminal weight, so that its term is checked too.
    let cfg_h = ApgConfig { horizon: 60, terminal_steps: 30, ..ApgConfig::default() };
    let pool = pool();
    // Unequal pair weights, so that their part of the gradient is checked too.
    let pw = [1.0, 2.5, 0.5];
    // A fixed pseudo-random direction over every parameter (the log-std head included, whose
    // gradient is zero: the rollout does not use it).
    apg_common::assert_agrees("paper robot", apg_common::directional_derivatives(actor, &s0, &pw, &prm, &cfg_h, &pool, 12345, 1e-3), 1e-6);
}

/// The way into a tail window is the policy's own episode: `advance` from a start reaches the
/// state of `cspr rollout`'s deterministic policy after as many steps.
#[test]
fn advance_follows_the_policys_rollout() {
    let cfg = smooth_task();
    let prm = Params::from_config(&cfg);
    let learner = ApgLearner::new(&cfg.apg, &Device::Cpu, 11).unwrap();
    let (start, target) = ([0.5, 0.0], [0.62, 0.05]);
    let steps = 80;
    let mut states = vec![cspr::env::rng::start_state(V2::from(start), V2::from(target), 0, &prm)];
    let (alive, taken) = advance(learner.actor(), &mut states, steps, &prm, &pool()).unwrap();
    assert_eq!((alive, taken), (vec![true], steps as u64));
    let drive = Drive::Policy { actor: learner.actor(), device: &Device::Cpu };
    let rows = rollout(&cfg, Backend::Cpu, &start, &target, steps as u32, &drive).unwrap();
    let last = rows.last().unwrap();
    // The rollout's rows are 3-vectors (z = 0 in the plane).
    assert_eq!(last.p.z, 0.0);
    let last_p = V2::new(last.p.x, last.p.y);
    // The rollout reports positions through the f32 observation.
    assert!((last_p - states[0].p).norm() < 1e-5, "advance at {:?}, the rollout at {:?}", states[0].p, last_p);
    assert!((last_p - V2::from(start)).norm() > 1e-3, "the policy did not move");
}

/// A saved learner loads to the same parameters, optimizer state and counters, and both then
/// take the same next step.
#[test]
fn learner_round_trips_bit_exactly() {
    let cfg = smooth_task();
    let prm = Params::from_config(&cfg);
    let apg = ApgConfig { horizon: 20, ..cfg.apg.clone() };
    let pool = pool();
    let mut a = ApgLearner::new(&apg, &Device::Cpu, 3).unwrap();
    a.update(&starts(&prm), &[1.0; 3], &prm, &pool).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("apg.safetensors");
    a.save(&path).unwrap();
    let mut b = ApgLearner::load(&path, &apg, &Device::Cpu).unwrap();
    assert_eq!(b.iterations(), 1);
    let sa = a.update(&starts(&prm), &[1.0; 3], &prm, &pool).unwrap();
    let sb = b.update(&starts(&prm), &[1.0; 3], &prm, &pool).unwrap();
    assert_eq!(sa, sb);
    for (x, y) in a.actor().mlp().params().iter().zip(b.actor().mlp().params()) {
        let (x, y) = (x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), y.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(x, y);
    }
}

/// Learning: from the PD controller itself (a zero output layer), a few dozen steps raise the
/// mean reward (lower the mean error) of the rollouts from fixed pairs.
#[test]
fn apg_improves_on_the_pd_controller() {
    let mut cfg = smooth_task();
    cfg.apg.actor_out_init_scale = 0.0;
    cfg.apg.activation = Activation::Relu;
    cfg.task.residual_scale = 0.6;
    let prm = Params::from_config(&cfg);
    let apg = ApgConfig { horizon: 120, lr: 1e-2, ..cfg.apg.clone() };
    let pool = pool();
    let mut l = ApgLearner::new(&apg, &Device::Cpu, 0).unwrap();
    let s0: Vec<EnvState> = (0..16u32).map(|i| cspr::env::rng::reset_state(5, i, 0, &prm)).collect();
    let w = vec![1.0; s0.len()];
    let first = l.update(&s0, &w, &prm, &pool).unwrap();
    let mut last = first;
    for _ in 0..40 {
        last = l.update(&s0, &w, &prm, &pool).unwrap();
    }
    assert!(
        last.error_mean < 0.95 * first.error_mean,
        "mean error {:.3} mm after 40 steps, {:.3} mm for the PD alone",
        last.error_mean * 1e3,
        first.error_mean * 1e3
    );
}
