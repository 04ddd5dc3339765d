//! `[randomize]` (`config/randomize.rs`, `env/perturb.rs`, `RobotEnv`): each actuator and sensor
//! model against its closed form, the draws' statistics, the true state behind every reported
//! error, determinism (batch size, thread count, snapshot and restore), the absent and the
//! all-zero section leaving results as they were, and bad input (exit 2, nothing written).
use cspr::config::{Config, Dist, RandomizeConfig, Spread, VelocitySensing};
use cspr::env::perturb::{self, Actuator, ActuatorModel};
use cspr::env::robot::{Robot, Tensions, V3};
use cspr::env::{make_env, BatchedEnv, Input, RobotEnv};
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn config(name: &str) -> Config {
    Config::from_file(&std::path::Path::new(ROOT).join("configs").join(format!("{name}.toml"))).unwrap_or_else(|e| panic!("{e}"))
}

fn lab() -> RandomizeConfig {
    cspr::config::read_preset(&std::path::Path::new(ROOT).join("configs/randomize/lab.toml")).unwrap()
}

/// `cfg` with `r` as its `[randomize]`, for evaluating (as `cspr eval --perturb` makes it).
fn with(cfg: &Config, r: Option<RandomizeConfig>) -> Config {
    cfg.with_perturbation(r, "test").unwrap_or_else(|e| panic!("{e}"))
}

fn nominal_plant(r: &Robot) -> perturb::Plant {
    perturb::draw(&RandomizeConfig::default(), r, 1, 0, 0)
}

fn paper_robot() -> Robot {
    Robot::from_config(&config("apg-pd")).unwrap()
}

fn tens(x: f64) -> Tensions {
    let mut t = [0.0; 8];
    t[0] = x;
    t[1] = x;
    t
}

#[test]
fn the_lag_follows_its_step_response() {
    let r = paper_robot();
    let cfg = RandomizeConfig { actuator_lag_s: 0.01, ..Default::default() };
    let m = ActuatorModel::new(&cfg, r.base.dt);
    let mut a = Actuator::new(&m);
    for k in 1..=40 {
        let y = perturb::actuate(&mut a, &tens(5.0), &m, &nominal_plant(&r));
        let exact = 5.0 * (1.0 - (-(k as f64) * r.base.dt / 0.01).exp());
        assert!((y[0] - exact).abs() < 1e-12, "step {k}: {} vs {exact}", y[0]);
    }
}

#[test]
fn the_delay_shifts_by_exactly_k_steps() {
    let r = paper_robot();
    for k in [1u32, 3, 7] {
        let cfg = RandomizeConfig { actuator_delay_steps: k, ..Default::default() };
        let m = ActuatorModel::new(&cfg, r.base.dt);
        let mut a = Actuator::new(&m);
        let cmds: Vec<f64> = (0..50).map(|t| (t as f64 * 0.37).sin().abs() * 15.0).collect();
        for (t, &c) in cmds.iter().enumerate() {
            let y = perturb::actuate(&mut a, &tens(c), &m, &nominal_plant(&r));
            let want = if t >= k as usize { cmds[t - k as usize] } else { 0.0 };
            assert_eq!(y[0], want, "delay {k}, step {t}");
        }
    }
}

#[test]
fn the_rate_limit_bounds_every_change_and_then_reaches_the_command() {
    let r = paper_robot();
    let cfg = RandomizeConfig { tension_rate_limit: 200.0, ..Default::default() };
    let m = ActuatorModel::new(&cfg, r.base.dt);
    let mut a = Actuator::new(&m);
    let (mut last, bound) = (0.0, 200.0 * r.base.dt);
    for t in 0..100 {
        let c = if t < 40 { 18.0 } else { 2.0 };
        let y = perturb::actuate(&mut a, &tens(c), &m, &nominal_plant(&r))[0];
        assert!((y - last).abs() <= bound + 1e-12, "step {t}: {last} -> {y}");
        if t == 39 || t == 99 {
            assert!((y - c).abs() < 1e-9, "step {t}: {y} has not reached {c}");
        }
        last = y;
    }
}

#[test]
fn gain_and_offset_act_on_each_cable_and_the_limits_hold() {
    let r = paper_robot();
    let mut plant = nominal_plant(&r);
    plant.gain[0] = 1.1;
    plant.offset[1] = -0.5;
    let m = ActuatorModel::new(&RandomizeConfig::default(), r.base.dt);
    let y = perturb::actuate(&mut Actuator::new(&m), &tens(4.0), &m, &plant);
    assert!((y[0] - 4.4).abs() < 1e-12 && (y[1] - 3.5).abs() < 1e-12, "{y:?}");
    let y = perturb::actuate(&mut Actuator::new(&m), &tens(r.t_hi[0]), &m, &plant);
    assert_eq!(y[0], r.t_hi[0], "gain past the cable's limit is clamped");
}

#[test]
fn draws_have_their_distributions() {
    let n = 40_000u32;
    let z: Vec<f64> = (0..n).map(|e| perturb::normal(7, e, 3, 11)).collect();
    let mean = z.iter().sum::<f64>() / n as f64;
    let sd = (z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    // Standard errors: 1/sqrt(n) = 0.005 for the mean, about 0.0035 for the std.
    assert!(mean.abs() < 0.025 && (sd - 1.0).abs() < 0.02, "mean {mean}, sd {sd}");
    let u = Spread { dist: Dist::Uniform, spread: 0.2 };
    let d: Vec<f64> = (0..n).map(|e| perturb::deviation(&u, 7, e, 0, 0)).collect();
    assert!(d.iter().all(|x| x.abs() <= 0.2), "uniform draws stay in the spread");
    let sd_u = (d.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt();
    assert!((sd_u - 0.2 / 3f64.sqrt()).abs() < 0.003, "uniform sd {sd_u}");
    let g = Spread { dist: Dist::Normal, spread: 0.005 };
    let d: Vec<f64> = (0..n).map(|e| perturb::deviation(&g, 7, e, 0, 5)).collect();
    assert!(d.iter().all(|x| x.abs() <= 0.015), "normal draws are clipped at 3 spreads");
    let sd_g = (d.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt();
    assert!((sd_g - 0.005).abs() < 0.0002, "normal sd {sd_g}");
    assert_eq!(perturb::deviation(&Spread::normal(0.0), 7, 1, 0, 0), 0.0);
}

#[test]
fn position_noise_has_its_std_and_is_independent_per_step() {
    let cfg = RandomizeConfig { position_noise: 0.0005, ..Default::default() };
    let xs: Vec<V3> = (0..20_000u32).map(|k| perturb::noise(&cfg, 3, 0, 0, k, 2).0).collect();
    let sd = (xs.iter().map(|v| v[0] * v[0]).sum::<f64>() / xs.len() as f64).sqrt();
    assert!((sd - 0.0005).abs() < 0.00002, "sd {sd}");
    let lag1 = xs.windows(2).map(|w| w[0][0] * w[1][0]).sum::<f64>() / (xs.len() as f64 * sd * sd);
    let cross = xs.iter().map(|v| v[0] * v[1]).sum::<f64>() / (xs.len() as f64 * sd * sd);
    assert!(lag1.abs() < 0.03 && cross.abs() < 0.03, "correlations {lag1} {cross}");
    assert!(xs.iter().all(|v| v[2] == 0.0), "a planar robot's z is never perturbed");
}

#[test]
fn the_drawn_robot_moves_each_parameter_and_tilts_gravity_without_changing_its_size() {
    let r = Robot::from_config(&config("spatial-4cable")).unwrap();
    let cfg = lab();
    for env in 0..50 {
        let p = perturb::draw(&cfg, &r, 9, env, 2);
        let s = p.robot.base.mass / r.base.mass - 1.0;
        assert!(s.abs() <= 0.2 && s != 0.0, "mass scale {s}");
        assert!((p.robot.gravity.norm() - r.gravity.norm()).abs() < 1e-12);
        let tilt = p.robot.gravity.angle(&r.gravity);
        assert!(tilt > 0.0 && tilt <= 0.003 * 2f64.sqrt() + 1e-12, "tilt {tilt}");
        for j in 0..r.cables {
            let d = p.robot.anchors[j] - r.anchors[j];
            assert!(d.iter().all(|x| x.abs() <= 0.015 + 1e-12) && d.norm() > 0.0, "anchor {j}: {d:?}");
            assert!((p.gain[j] - 1.0).abs() <= 0.05);
        }
        assert_eq!(p, perturb::draw(&cfg, &r, 9, env, 2), "a draw is a function of (seed, env, episode)");
        assert_ne!(p, perturb::draw(&cfg, &r, 9, env, 3), "another episode, another robot");
    }
    let zero = perturb::draw(&RandomizeConfig::default(), &r, 9, 0, 0);
    assert_eq!(zero.robot, r, "all spreads 0: the nominal robot to the last bit");
}

#[test]
fn velocity_by_difference_is_the_difference_of_the_measured_positions() {
    let cfg = with(&config("apg-pd"), Some(RandomizeConfig { velocity: VelocitySensing::Difference, ..Default::default() }));
    let mut env = RobotEnv::new(&cfg, 3).unwrap();
    env.reset(4).unwrap();
    let r = *env.robot();
    let mut prev: Vec<V3> = env.states().iter().map(|s| s.p).collect();
    for _ in 0..200 {
        let out = env.step_pd(&cfg.control).unwrap().clone();
        for i in 0..3 {
            let p = env.states()[i].p;
            let v_obs = V3::new(out.obs[8 * i + 2] as f64, out.obs[8 * i + 3] as f64, 0.0);
            let v_diff = (p - prev[i]) / r.base.dt;
            assert!((v_obs - v_diff).norm() < 1e-5 * (1.0 + v_diff.norm()), "{v_obs:?} vs {v_diff:?}");
            prev[i] = p;
        }
    }
}

#[test]
fn the_true_state_drives_the_reported_error_and_the_controller_sees_the_measured_one() {
    let r = RandomizeConfig { position_noise: 0.01, mass_scale: Spread::uniform(0.2), ..Default::default() };
    let cfg = with(&config("apg-pd"), Some(r));
    let mut env = RobotEnv::new(&cfg, 8).unwrap();
    env.reset(1).unwrap();
    let (mut far, mut n) = (0.0, 0);
    for _ in 0..300 {
        let out = env.step_pd(&cfg.control).unwrap().clone();
        for (i, s) in env.states().iter().enumerate() {
            // `paper` observation: [p, v, a, target]; relative: target - p first (obs_error_scale 1).
            assert_eq!(out.error[i], (s.target - s.p).norm() as f32, "env {i}: the error is the true state's");
            let k = cfg.task.obs_error_scale;
            let seen_err = V3::new(out.obs[8 * i] as f64 / k, out.obs[8 * i + 1] as f64 / k, 0.0);
            far += ((s.target - s.p) - seen_err).norm();
            n += 1;
        }
    }
    // Noise of 1 cm per axis: the seen error differs from the true one by about 1.25 cm on average.
    let mean = far / n as f64;
    assert!(mean > 0.008 && mean < 0.02, "mean gap {mean}");
    // A heavier payload sags under the nominal PD: the true robot moves the mass.
    let sag: Vec<f64> = env.states().iter().enumerate().map(|(i, s)| (env.true_robot(i).base.mass / env.robot().base.mass, (s.target - s.p)[0])).map(|(k, e)| (k - 1.0) * e).collect();
    assert!(sag.iter().sum::<f64>() < 0.0, "heavier robots sit below their target (x down), lighter above: {sag:?}");
}

/// Runs `steps` steps of `env` under PD (even k) and fixed actions (odd k); every output's bits.
fn trace(env: &mut dyn BatchedEnv, cfg: &Config, steps: usize) -> Vec<u32> {
    let mut bits = Vec::new();
    let act = vec![0.3f32; env.num_envs() * env.act_dim()];
    for k in 0..steps {
        let out = if k % 2 == 0 { env.step_pd(&cfg.control).unwrap() } else { env.step(Input::Actions(&act)).unwrap() };
        bits.extend(out.obs.iter().chain(&out.reward).chain(&out.error).map(|x| x.to_bits()));
        bits.extend(&out.flags);
    }
    bits
}

#[test]
fn an_all_zero_section_is_the_nominal_env_to_the_last_bit() {
    let base = config("apg-pd");
    let zero = with(&base, Some(RandomizeConfig { seed: 5, ..Default::default() }));
    let (mut a, mut b) = (RobotEnv::new(&base, 6).unwrap(), RobotEnv::new(&zero, 6).unwrap());
    a.reset(2).unwrap();
    b.reset(2).unwrap();
    assert_eq!(trace(&mut a, &base, 900), trace(&mut b, &zero, 900));
}

#[test]
fn an_absent_section_changes_nothing() {
    // The paper robot keeps its exact env, and a config writes and reads as before.
    let base = config("paper-r3");
    assert!(base.randomize.is_none());
    assert!(!base.to_toml().contains("randomize"));
    assert_eq!(Config::from_toml(&base.to_toml(), "t").unwrap(), base);
    let env = make_env(&base, cspr::config::Backend::Cpu, 2).unwrap();
    assert_eq!(env.describe(), "cpu (f64 reference)", "the paper path, not the general robot's");
    let env = make_env(&with(&base, Some(lab())), cspr::config::Backend::Cpu, 2).unwrap();
    assert!(env.describe().contains("2 cables"), "[randomize] runs on RobotEnv: {}", env.describe());
}

#[test]
fn an_env_is_the_same_whatever_the_batch_and_resumes_bit_for_bit() {
    let cfg = with(&config("apg-pd"), Some(RandomizeConfig { observation_delay_steps: 2, ..lab() }));
    let (mut small, mut big) = (RobotEnv::new(&cfg, 3).unwrap(), RobotEnv::new(&cfg, 7).unwrap());
    small.reset(11).unwrap();
    big.reset(11).unwrap();
    for _ in 0..400 {
        let (s, b) = (small.step_pd(&cfg.control).unwrap().clone(), big.step_pd(&cfg.control).unwrap().clone());
        assert_eq!(s.obs[..], b.obs[..3 * 8]);
        assert_eq!(s.error[..], b.error[..3]);
    }
    // Snapshot mid-episode, run on; restore into a fresh env, run on: the same bits.
    let snap = small.snapshot().unwrap();
    let after = trace(&mut small, &cfg, 300);
    let mut fresh = RobotEnv::new(&cfg, 3).unwrap();
    fresh.restore(&snap).unwrap();
    assert_eq!(trace(&mut fresh, &cfg, 300), after);
}

#[test]
fn the_robustness_sweep_is_the_same_on_one_thread_and_on_two() {
    use cspr::robustness::{self, Controller, Entry};
    let mut cfg = config("apg-pd");
    cfg.task.episode_steps = 300;
    let entries = vec![Entry { name: "pd".into(), cfg: cfg.clone(), controller: Controller::Pd }];
    let sets = robustness::perturbations(&lab(), true);
    assert!(sets.len() > 5, "the lab preset perturbs many groups");
    let one = robustness::sweep(&entries, &sets, &[0.0, 1.0], 6, 1).unwrap();
    let two = robustness::sweep(&entries, &sets, &[0.0, 1.0], 6, 2).unwrap();
    assert_eq!(serde_json::to_string(&one).unwrap(), serde_json::to_string(&two).unwrap());
    // Scale 0 is the nominal robot for every set; the preset makes the PD worse.
    let nominal: Vec<_> = one.iter().filter(|r| r.scale == 0.0).map(|r| r.mean_error).collect();
    assert!(nominal.windows(2).all(|w| w[0] == w[1]));
    let all = one.iter().find(|r| r.scale == 1.0 && r.perturbation == "all").unwrap();
    assert!(all.mean_error > nominal[0], "{} vs {}", all.mean_error, nominal[0]);
}

#[test]
fn scaling_and_singling_out_a_preset() {
    let p = lab();
    for name in cspr::config::PERTURBATIONS {
        assert!(p.has(name), "the lab preset perturbs {name}");
        assert!(!p.scaled(0.0).has(name), "scale 0 leaves {name} nominal");
    }
    assert!(p.scaled(0.0).is_nominal() && !p.is_nominal());
    assert_eq!(p.scaled(1.0), p);
    let two = p.scaled(2.0);
    assert_eq!(two.mass_scale.spread, 0.4);
    assert_eq!(two.actuator_delay_steps, 2);
    assert_eq!(two.tension_rate_limit, p.tension_rate_limit / 2.0);
    let m = p.only("mass_scale").unwrap();
    assert_eq!(m.mass_scale, p.mass_scale);
    assert_eq!(m.anchor_offset.spread, 0.0);
    assert_eq!(m.actuator_delay_steps, 0);
    assert!(p.only("payload").is_none());
}

#[test]
fn the_lab_preset_writes_every_field() {
    let text = std::fs::read_to_string(std::path::Path::new(ROOT).join("configs/randomize/lab.toml")).unwrap();
    let file: toml::Table = toml::from_str(&text).unwrap();
    let all = toml::Value::try_from(RandomizeConfig::default()).unwrap();
    let have = file["randomize"].as_table().unwrap();
    for k in all.as_table().unwrap().keys() {
        assert!(have.contains_key(k), "configs/randomize/lab.toml does not set {k}");
    }
    let p = lab();
    assert!(p.mass_scale.spread >= 0.2 && p.anchor_offset.spread >= 0.005 && p.tension_gain.spread >= 0.05);
    assert!(p.actuator_delay_steps >= 1 && p.actuator_lag_s >= 0.01 && p.position_noise >= 0.0005, "issue 29's minimum");
}

/// `cspr` with `args`; asserts exit 2, a message naming `field`, and that `out` was not created.
fn refused(args: &[&str], field: &str, out: &std::path::Path) {
    let o = Command::new(env!("CARGO_BIN_EXE_cspr")).args(args).current_dir(ROOT).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(err.contains(field), "{args:?}: the message does not name {field}: {err}");
    assert!(!out.exists(), "{args:?} wrote {}", out.display());
}

#[test]
fn bad_presets_exit_2_naming_the_field_and_write_nothing() {
    let dir = std::env::temp_dir().join(format!("cspr-randomize-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lab_text = std::fs::read_to_string(std::path::Path::new(ROOT).join("configs/randomize/lab.toml")).unwrap();
    let cases = [
        ("mass_scale = { dist = \"uniform\", spread = 0.2 }", "mass_scale = { dist = \"uniform\", spread = -0.1 }", "randomize.mass_scale.spread"),
        ("actuator_delay_steps = 1", "actuator_delay_steps = 4000", "randomize.actuator_delay_steps"),
        ("observation_delay_steps = 0", "observation_delay_steps = 9000", "randomize.observation_delay_steps"),
        ("tension_rate_limit = 1000.0", "tension_rate_limit = 0.0", "randomize.tension_rate_limit"),
        ("position_noise = 0.0005", "position_noise = 0.0005\npayload = 0.3", "payload"),
        ("mass_scale = { dist = \"uniform\", spread = 0.2 }", "mass_scale = { dist = \"uniform\", spread = 1.5 }", "randomize.mass_scale.spread"),
    ];
    for (k, (from, to, field)) in cases.iter().enumerate() {
        assert!(lab_text.contains(from), "{from}");
        let file = dir.join(format!("bad-{k}.toml"));
        std::fs::write(&file, lab_text.replace(from, to)).unwrap();
        let out = dir.join(format!("out-{k}"));
        let f = file.to_str().unwrap();
        let o = out.to_str().unwrap();
        refused(&["eval", "--config", "configs/apg-pd.toml", "--controller", "pd", "--episodes", "2", "--perturb", f, "--out", o], field, &out);
        refused(&["robustness", "--config", "configs/apg-pd.toml", "--perturb", f, "--episodes", "2", "--out", o], field, &out);
        refused(&["tune-pd", "--config", "configs/apg-pd.toml", "--perturb", f, "--episodes", "2", "--out", o], field, &out);
    }
    let out = dir.join("out-gpu");
    let o = out.to_str().unwrap();
    refused(&["eval", "--config", "configs/apg-pd.toml", "--controller", "pd", "--episodes", "2", "--perturb", "configs/randomize/lab.toml", "--backend", "gpu", "--out", o], "cpu backend only", &out);
    refused(&["train", "--config", "configs/robust-sac.toml", "--set", "train.backend=gpu", "--out", o], "train.backend", &out);
    // APG trains under [randomize] at a point target (tests/apg_robust.rs); a path it refuses.
    refused(&["train", "--config", "configs/robust-sac.toml", "--set", "train.algorithm=apg", "--set", "task.reference=circle", "--out", o], "task.reference", &out);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn robustness_writes_its_table_json_and_figures() {
    let out = std::env::temp_dir().join(format!("cspr-robustness-{}", std::process::id()));
    let o = Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["robustness", "--config", "configs/apg-pd.toml", "--set", "task.episode_steps=200", "--perturb", "configs/randomize/lab.toml"])
        .args(["--scales", "0,1", "--pd", "12:0.8", "--pd", "20:1", "--each", "--episodes", "4", "--threads", "1", "--out", out.to_str().unwrap()])
        .current_dir(ROOT)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("robustness.json")).unwrap()).unwrap();
    let rows = j["rows"].as_array().unwrap();
    // 2 controllers x (all + 9 single perturbations) x 2 scales.
    assert_eq!(rows.len(), 2 * 10 * 2);
    let md = std::fs::read_to_string(out.join("robustness.md")).unwrap();
    assert_eq!(md.lines().count(), 2 + rows.len());
    for f in ["robustness.png", "robustness.svg", "robustness-each-1.png", "robustness-each-3.svg"] {
        assert!(std::fs::metadata(out.join(f)).map(|m| m.len() > 1000).unwrap_or(false), "{f}");
    }
    std::fs::remove_dir_all(&out).ok();
}
