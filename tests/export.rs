//! The exported policy runs from its documented format alone: a forward pass written here from
//! docs/policy-format.md (raw safetensors, f64) gives the trainer's deterministic actions. The
//! whole closed loop is the page's own Python program, run against cspr by tests/policy_example.rs.
use candle_core::{Device, Tensor};
use cspr::config::Config;
use cspr::env::{ACT_DIM, OBS_DIM};
use cspr::sac::{Actor, Learner};
use rand::{Rng, SeedableRng};

/// docs/policy-format.md: h = relu(W h + b) for actor.fc0, actor.fc1, ...; mean = actor.mean;
/// action = tanh(mean).
fn documented_forward(bytes: &[u8], obs: &[f64]) -> Vec<f64> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let get = |name: &str| {
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        let v: Vec<f64> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect();
        (t.shape().to_vec(), v)
    };
    let dense = |name: &str, x: &[f64]| -> Vec<f64> {
        let (ws, w) = get(&format!("{name}.weight"));
        let (_, b) = get(&format!("{name}.bias"));
        assert_eq!(ws[1], x.len(), "{name}: [out, in]");
        (0..ws[0]).map(|o| b[o] + (0..ws[1]).map(|i| w[o * ws[1] + i] * x[i]).sum::<f64>()).collect()
    };
    let mut h = obs.to_vec();
    let mut l = 0;
    while st.tensor(&format!("actor.fc{l}.weight")).is_ok() {
        h = dense(&format!("actor.fc{l}"), &h).into_iter().map(|v| v.max(0.0)).collect();
        l += 1;
    }
    assert!(l >= 1, "no hidden layers found under the documented names");
    dense("actor.mean", &h).into_iter().map(f64::tanh).collect()
}

/// Exports a fresh actor for `cfg` (observation and action sizes given), reloads it, and checks
/// that the reload and the documented forward pass both give the trainer's actions; returns the
/// reloaded metadata.
fn round_trip(cfg: &Config, obs_dim: usize, act_dim: usize) -> std::collections::HashMap<String, String> {
    let mut sac = cfg.sac.clone();
    sac.actor_hidden = vec![48, 32];
    sac.actor_out_init_scale = 1.0;
    let dev = Device::Cpu;
    let learner = Learner::new(obs_dim, act_dim, &sac, &dev, 3).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    let meta = cspr::policy::metadata(cfg);
    learner.export_actor(&path, meta.clone()).unwrap();

    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let n = 64;
    let obs: Vec<f32> = (0..n * obs_dim).map(|_| rng.random_range(-1.5f32..1.5)).collect();
    let x = Tensor::from_slice(&obs, (n, obs_dim), &dev).unwrap();
    let trained: Vec<f32> = learner.actor().deterministic(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(trained.iter().any(|a| a.abs() > 0.05), "the actions must be far from 0 to test anything");

    let (loaded, loaded_meta) = Actor::load_exported(&path, &dev).unwrap();
    let again: Vec<f32> = loaded.deterministic(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(trained, again, "the loaded actor must give the trainer's actions exactly");
    for (k, v) in &meta {
        assert_eq!(loaded_meta.get(k), Some(v), "metadata {k}");
    }

    let bytes = std::fs::read(&path).unwrap();
    for i in 0..n {
        let o: Vec<f64> = obs[i * obs_dim..(i + 1) * obs_dim].iter().map(|&v| v as f64).collect();
        let a = documented_forward(&bytes, &o);
        assert_eq!(a.len(), act_dim);
        for j in 0..act_dim {
            let d = (a[j] - trained[i * act_dim + j] as f64).abs();
            assert!(d < 1e-5, "env {i} dim {j}: documented {} vs trainer {}", a[j], trained[i * act_dim + j]);
        }
    }
    loaded_meta
}

#[test]
fn export_round_trips_and_matches_the_documented_forward_pass() {
    round_trip(&Config::embedded_default().unwrap(), OBS_DIM, ACT_DIM);
}

/// A spatial robot on eight cables: 4 d = 12 observations, 8 actions, and the metadata that
/// says which robot it is (read back as numbers equal to the config's).
#[test]
fn a_spatial_robot_export_round_trips_with_its_geometry() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/spatial-8cable.toml");
    let cfg = Config::from_file(&path).unwrap();
    let meta = round_trip(&cfg, 12, 8);
    assert_eq!(meta["robot"], "point_mass_3d_8_cables");
    assert_eq!((meta["dim"].as_str(), meta["cables"].as_str(), meta["obs_dim"].as_str(), meta["act_dim"].as_str()), ("3", "8", "12", "8"));
    let anchors: Vec<Vec<f64>> = serde_json::from_str(&meta["anchors"]).unwrap();
    assert_eq!(anchors, cfg.robot.anchors, "anchors");
    let gravity: Vec<f64> = serde_json::from_str(&meta["gravity"]).unwrap();
    assert_eq!(gravity, cfg.robot.gravity, "gravity");
    let t_hi: Vec<f64> = serde_json::from_str(&meta["t_hi_each"]).unwrap();
    assert_eq!(t_hi, (0..8).map(|j| cfg.robot.t_hi_of(j)).collect::<Vec<_>>(), "t_hi_each");
    let walls: Vec<[f64; 2]> = serde_json::from_str(&meta["workspace_box"]).unwrap();
    assert_eq!(walls, (0..3).map(|k| cfg.task.walls.axis(k)).collect::<Vec<_>>(), "workspace_box");
}

#[test]
fn malformed_policy_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.safetensors");
    std::fs::write(&p, b"not a safetensors file").unwrap();
    assert!(Actor::load_exported(&p, &Device::Cpu).is_err());
    assert!(Actor::load_exported(&dir.path().join("missing.safetensors"), &Device::Cpu).is_err());
    // A learner checkpoint is not a policy export.
    let cfg = Config::default();
    let l = Learner::new(OBS_DIM, ACT_DIM, &cfg.sac, &Device::Cpu, 0).unwrap();
    let ck = dir.path().join("learner.safetensors");
    l.save(&ck).unwrap();
    let err = Actor::load_exported(&ck, &Device::Cpu).err().expect("a checkpoint is not an export");
    assert!(format!("{err:#}").contains(ck.to_str().unwrap()));
}

#[test]
fn exports_are_byte_for_byte_reproducible_and_name_their_format_and_robot() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::embedded_default().unwrap();
    let learner = Learner::new(OBS_DIM, ACT_DIM, &cfg.sac, &Device::Cpu, 4).unwrap();
    let (a, b) = (dir.path().join("a.safetensors"), dir.path().join("b.safetensors"));
    // Two exports of the same actor from two metadata maps (HashMap order differs run to run).
    learner.export_actor(&a, cspr::policy::metadata(&cfg)).unwrap();
    learner.export_actor(&b, cspr::policy::metadata(&cfg)).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "same actor and config, same bytes");
    let (_, meta) = Actor::load_exported(&a, &Device::Cpu).unwrap();
    assert_eq!(meta.get("format").map(String::as_str), Some(cspr::policy::POLICY_FORMAT));
    assert_eq!(meta.get("robot").map(String::as_str), Some(cspr::policy::ROBOT));
}

/// Rigid platforms, ideal and elastic: the observation size is the env's (14 planar, 30
/// spatial), and the metadata carries the attachments, inertia, cable model and the elastic
/// cable's parameters, read back equal to the config's.
#[test]
fn a_platform_export_carries_its_pose_task_and_cables() {
    use cspr::env::BatchedEnv;
    for (name, want_robot) in [
        ("platform-kntu-planar.toml", "rigid_platform_planar_4_cables"),
        ("platform-ipanema2.toml", "rigid_platform_spatial_8_cables"),
        ("platform-ipanema2-elastic.toml", "rigid_platform_spatial_8_cables_elastic"),
    ] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(name);
        let cfg = Config::from_file(&path).unwrap();
        let env = cspr::env::make_env(&cfg, cspr::config::Backend::Cpu, 1).unwrap();
        let meta = round_trip(&cfg, env.obs_dim(), env.act_dim());
        assert_eq!(meta["robot"], want_robot, "{name}");
        assert_eq!(meta["obs_dim"], env.obs_dim().to_string(), "{name}");
        assert_eq!(meta["act_dim"], env.act_dim().to_string(), "{name}");
        let att: Vec<Vec<f64>> = serde_json::from_str(&meta["attachments"]).unwrap();
        assert_eq!(att, cfg.robot.attachments, "{name}: attachments");
        let inertia: Vec<f64> = serde_json::from_str(&meta["inertia"]).unwrap();
        assert_eq!(inertia, cfg.robot.inertia, "{name}: inertia");
        assert_eq!(meta["angle_weight"].parse::<f64>().unwrap(), cfg.platform.angle_weight);
        if cfg.robot.cable == cspr::config::CableModel::Elastic {
            assert_eq!(meta["cable"], "elastic");
            let e = cfg.robot.elastic_params();
            let ea: Vec<f64> = serde_json::from_str(&meta["cable_ea_each"]).unwrap();
            assert_eq!(ea, (0..8).map(|j| e.ea.get(j)).collect::<Vec<_>>(), "{name}: cable_ea_each");
            assert_eq!(meta["cable_substeps"], e.substeps.to_string());
            assert_eq!(meta["winch_speed_max"].parse::<f64>().unwrap(), e.winch_speed_max);
        } else {
            assert_eq!(meta["cable"], "ideal");
            assert!(!meta.contains_key("cable_ea_each"), "{name}: an ideal cable has no stiffness");
        }
    }
}
