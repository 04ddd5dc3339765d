//! Config files parse, defaults are the paper's, and bad input is named.
use cspr::config::{ActionMode, Config, Integrator, Observation, PerCable, Reward, TensionMapping};

fn shipped() -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

/// Every key of `v` as a dotted path (`task.start_box.x`); arrays are leaves.
fn dotted_keys(v: &toml::Value, prefix: &str, out: &mut std::collections::BTreeSet<String>) {
    match v.as_table() {
        Some(t) => {
            for (k, child) in t {
                let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                dotted_keys(child, &path, out);
            }
        }
        None => {
            out.insert(prefix.to_string());
        }
    }
}

#[test]
fn every_shipped_config_parses_and_is_complete() {
    let files = shipped();
    assert!(files.len() >= 7, "expected the paper and fast configs, found {files:?}");
    let mut all = std::collections::BTreeSet::new();
    dotted_keys(&toml::Value::try_from(Config::default()).unwrap(), "", &mut all);
    // Sections and a nested table's fields alike: the set is more than the sections' names.
    assert!(all.contains("apg.horizon") && all.contains("control.zeta") && all.contains("task.start_box.x"), "{all:?}");
    for f in files {
        let cfg = Config::from_file(&f).unwrap_or_else(|e| panic!("{e}"));
        // Complete: every field is written in the file, so the file alone says what runs.
        let text = std::fs::read_to_string(&f).unwrap();
        let mut have = std::collections::BTreeSet::new();
        dotted_keys(&toml::Value::Table(toml::from_str(&text).unwrap()), "", &mut have);
        let missing: Vec<_> = all.difference(&have).collect();
        assert!(missing.is_empty(), "{} does not set {missing:?}", f.display());
        assert!(cfg.validate().is_ok());
    }
}

#[test]
fn defaults_are_the_papers_table_1() {
    let c = Config::default();
    assert_eq!(c.robot.anchors, vec![vec![0.0, -0.3], vec![0.0, 0.3]]);
    assert_eq!(c.robot.mass, 0.5);
    assert_eq!(c.robot.t_max, PerCable::All(10.0));
    assert_eq!(c.robot.t_min, PerCable::All(0.0));
    assert_eq!(c.robot.tension_mapping, TensionMapping::Paper);
    assert_eq!(c.robot.t_hi(), 20.0);
    assert_eq!(c.task.dt, 0.005);
    assert_eq!(c.task.episode_steps, 4000);
    assert_eq!(c.sac.lr_actor, 1e-4);
    assert_eq!(c.sac.actor_hidden, vec![256, 256]);
    assert_eq!(c.train.batch_size, 256);
    assert_eq!(c.train.total_env_steps, 200_000);
    assert_eq!(c.train.num_envs, 1);
    assert_eq!(c.task.k4, 10.0);
    let paper = Config::from_file(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/paper-r3.toml"))).unwrap();
    assert_eq!(paper.robot, c.robot);
    assert_eq!(paper.task, c.task);
    assert_eq!(paper.task.observation, Observation::Paper);
    assert_eq!(paper.task.action, ActionMode::Absolute);
}

#[test]
fn fig6_configs_differ_only_in_the_integrator() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/");
    let e = Config::from_file(std::path::Path::new(&format!("{dir}paper-euler-dt0.01.toml"))).unwrap();
    let mut r = Config::from_file(std::path::Path::new(&format!("{dir}paper-rk4-dt0.01.toml"))).unwrap();
    assert_eq!(e.task.integrator, Integrator::Euler);
    assert_eq!(r.task.integrator, Integrator::Rk4);
    assert_eq!(e.task.dt, 0.01);
    assert_eq!(e.task.reward, Reward::R3);
    assert_eq!(e.train.total_env_steps, 100_000);
    // Eq. 18: the episode lasts tau = 20 s whatever the step, n = tau / dt.
    assert_eq!(e.task.episode_steps as f64 * e.task.dt, 20.0);
    r.task.integrator = Integrator::Euler;
    assert_eq!(e, r);
}

#[test]
fn unknown_field_is_named_with_the_file() {
    let err = Config::from_toml("[task]\nintegrater = \"rk4\"\n", "my.toml").unwrap_err().to_string();
    assert!(err.contains("my.toml") && err.contains("integrater"), "{err}");
    let err = Config::from_toml("[trian]\n", "x.toml").unwrap_err().to_string();
    assert!(err.contains("trian"), "{err}");
}

#[test]
fn invalid_values_are_named() {
    let err = Config::from_toml("[task]\ndt = -1.0\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("task.dt"), "{err}");
    let err = Config::from_toml("[task]\nintegrator = \"rk5\"\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("rk5"), "{err}");
    let err = Config::from_toml("[train]\nnum_envs = 0\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("train.num_envs"), "{err}");
    let err = Config::from_toml("[robot]\nmass = \"heavy\"\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("mass"), "{err}");
    let err = Config::from_toml("[task]\nresidual_fade = -0.01\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("task.residual_fade"), "{err}");
    let err = Config::from_toml("[sac]\nactor_out_init_scale = -1.0\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("sac.actor_out_init_scale"), "{err}");
}

#[test]
fn overrides_apply_and_unknown_keys_fail() {
    let c = Config::default();
    let sets = vec!["train.num_envs=64".to_string(), "task.integrator=euler".to_string(), "sac.actor_hidden=[64,64]".to_string()];
    let o = c.with_overrides(&sets, "test").unwrap();
    assert_eq!(o.train.num_envs, 64);
    assert_eq!(o.task.integrator, Integrator::Euler);
    assert_eq!(o.sac.actor_hidden, vec![64, 64]);
    let err = c.with_overrides(&["train.num_env=3".to_string()], "test").unwrap_err().to_string();
    assert!(err.contains("train.num_env"), "{err}");
    let err = c.with_overrides(&["task.dt=0".to_string()], "test").unwrap_err().to_string();
    assert!(err.contains("task.dt"), "{err}");
    let o = c.with_overrides(&["sac.target_entropy=-1.5".to_string()], "test").unwrap();
    assert_eq!(o.sac.target_entropy, Some(-1.5));
}

#[test]
fn resolved_config_round_trips_through_toml() {
    let c = Config::embedded_default().unwrap();
    let back = Config::from_toml(&c.to_toml(), "round trip").unwrap();
    assert_eq!(c, back);
}

#[test]
fn free_configs_differ_from_the_paper_ones_only_in_the_workspace() {
    use cspr::config::Workspace;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/");
    for r in ["r1", "r2", "r3"] {
        let walls = Config::from_file(std::path::Path::new(&format!("{dir}paper-{r}.toml"))).unwrap();
        let mut free = Config::from_file(std::path::Path::new(&format!("{dir}paper-free-{r}.toml"))).unwrap();
        assert_eq!(walls.task.workspace, Workspace::Walls);
        assert_eq!(free.task.workspace, Workspace::Free);
        assert_eq!(free.task.terminate_penalty, 0.0, "no penalty unless configured");
        assert_eq!(free.task.free_box.x, [-3.0, 3.0]);
        assert_eq!(free.task.free_box.y, [-3.0, 3.0]);
        free.task.workspace = Workspace::Walls;
        free.task.terminate_penalty = walls.task.terminate_penalty;
        assert_eq!(free, walls, "paper-free-{r} and paper-{r} differ beyond the workspace");
    }
}

#[test]
fn each_message_names_its_own_field() {
    // One field each, where one message once stood for several ("task.k1" for k1, k2, k3, ...).
    for (toml, field) in [
        ("[task]\nk3 = nan\n", "task.k3"),
        ("[task]\nk_rate = inf\n", "task.k_rate"),
        ("[task]\nk2 = -inf\n", "task.k2"),
        ("[robot]\ngravity = [nan, 0.0]\n", "robot.gravity"),
        ("[eval]\nselect_episodes = 0\n", "eval.select_episodes"),
        ("[eval]\nepisodes = 0\n", "eval.episodes"),
        ("[train]\nstop_success = 2.0\n", "train.stop_success"),
        ("[train]\nstop_final_error = -1.0\n", "train.stop_final_error"),
        ("[sac]\ntau = 2.0\n", "sac.tau"),
        ("[sac]\ngamma = 1.0\n", "sac.gamma"),
        ("[control]\nzeta = nan\n", "control.zeta"),
        ("[apg]\ngrad_discount = 0.0\n", "apg.grad_discount"),
    ] {
        let err = Config::from_toml(toml, "f.toml").unwrap_err().to_string();
        assert!(err.contains(&format!("`{field}`")), "{toml:?}: {err}");
        // Only that field: no other key of its section is named.
        assert_eq!(err.matches('`').count(), 2, "{toml:?} names more than one field: {err}");
    }
    let err = Config::default().with_overrides(&["task.k3=nan".to_string()], "test").unwrap_err().to_string();
    assert!(err.contains("`task.k3`"), "{err}");
}

#[test]
fn the_trained_actor_takes_its_shape_from_the_learners_section() {
    let mut c = Config::default();
    c.apg.actor_hidden = vec![8];
    c.apg.actor_out_init_scale = 0.0;
    assert_eq!(c.actor_shape().hidden, &[256, 256]);
    c.train.algorithm = cspr::config::Algorithm::Apg;
    assert_eq!(c.actor_shape().hidden, &[8]);
    assert_eq!(c.actor_shape().out_init_scale, 0.0);
    let apg = Config::from_file(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/apg-pd.toml"))).unwrap();
    assert_eq!(apg.actor_shape().hidden, &[128, 128]);
    let err = Config::from_toml("[apg]\nactor_hidden = []\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("`apg.actor_hidden`"), "{err}");
    let err = Config::from_toml("[apg]\nlog_std_min = 3.0\n", "a.toml").unwrap_err().to_string();
    assert!(err.contains("`apg.log_std_min`"), "{err}");
}
