//! An exported policy (`policy.safetensors`) as a user loads it: the actor and the metadata it
//! was written with, among them the whole training config.
use crate::config::{Config, ConfigError};
use crate::env::{ACT_DIM, OBS_DIM};
use crate::sac::Actor;
use anyhow::{Context, Result};
use candle_core::Device;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The metadata's `format`: the key set of `metadata` (docs/policy-format.md).
pub const POLICY_FORMAT: &str = "cspr-policy-v2";
/// The metadata's `robot`: the only robot cspr models, a point mass on two cables in a plane.
pub const ROBOT: &str = "planar_point_mass_2_cables";

pub struct Policy {
    pub path: PathBuf,
    pub actor: Actor,
    pub metadata: HashMap<String, String>,
}

impl Policy {
    /// Reads an exported policy onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let (actor, metadata) = Actor::load_exported(path, device).with_context(|| format!("cannot load policy {}", path.display()))?;
        Ok(Self { path: path.to_path_buf(), actor, metadata })
    }

    /// The config the policy was trained with (its metadata `config`), with `sets` applied;
    /// None for a file without it.
    pub fn training_config(&self, sets: &[String]) -> Result<Option<Config>, ConfigError> {
        let Some(text) = self.metadata.get("config") else { return Ok(None) };
        let source = format!("the config in {}", self.path.display());
        let base = Config::from_toml(text, &source)?;
        Ok(Some(if sets.is_empty() { base } else { base.with_overrides(sets, &source)? }))
    }
}

/// The `robot` value of a point mass on `cables` cables in `d` dimensions other than the paper's
/// (`point_mass_3d_8_cables`); docs/policy-format.md's program covers `ROBOT` only.
pub fn robot_name(d: usize, cables: usize) -> String {
    format!("point_mass_{d}d_{cables}_cables")
}

/// The `robot` value of a rigid platform: `rigid_platform_planar_4_cables`,
/// `rigid_platform_spatial_8_cables`, with `_elastic` for elastic cables.
pub fn platform_name(d: usize, cables: usize, elastic: bool) -> String {
    let kind = if d == 2 { "planar" } else { "spatial" };
    format!("rigid_platform_{kind}_{cables}_cables{}", if elastic { "_elastic" } else { "" })
}

/// What `policy.safetensors` carries besides the weights (docs/policy-format.md, one row per key):
/// enough to run the policy in closed loop with nothing else (robot, step, observation and action
/// maps), and the whole training config. Values are plain numbers, words, or JSON arrays.
/// `cspr-policy-v2` added `robot`; a robot with more cables gets its own `robot` value.
pub fn metadata(cfg: &Config) -> HashMap<String, String> {
    let (r, t) = (&cfg.robot, &cfg.task);
    let arr = |v: [f64; 2]| format!("[{:?}, {:?}]", v[0], v[1]);
    // The config's own (serde) spelling of an enum value: "pd_residual", "rk4", ...
    fn word<T: serde::Serialize>(v: &T) -> String {
        serde_json::to_value(v).ok().and_then(|j| j.as_str().map(String::from)).unwrap_or_default()
    }
    let walls = match t.workspace {
        crate::config::Workspace::Free => t.free_box,
        _ => t.walls,
    };
    let mut m = HashMap::new();
    m.insert("format".into(), POLICY_FORMAT.into());
    let (d, cables) = (r.dim(), r.cables());
    let planar2 = r.is_planar_two_cable();
    let platform = r.is_platform();
    let elastic = r.cable == crate::config::CableModel::Elastic;
    let name = match (planar2, platform) {
        (_, true) => platform_name(d, cables, elastic),
        (true, false) => ROBOT.into(),
        (false, false) => robot_name(d, cables),
    };
    m.insert("robot".into(), name);
    let act_dim = match t.action {
        crate::config::ActionMode::PdAccelResidual => d,
        _ => cables,
    };
    // A platform's observation: pose errors, velocities, accelerations and the target pose in
    // continuous rotation forms (env/platform/pose.rs `observation`): 14 floats planar, 30 spatial.
    let obs_dim = match (planar2, platform) {
        (_, true) => if d == 2 { 14 } else { 30 },
        (true, false) => OBS_DIM,
        (false, false) => 4 * d,
    };
    m.insert("obs_dim".into(), obs_dim.to_string());
    m.insert("act_dim".into(), if planar2 { ACT_DIM } else { act_dim }.to_string());
    m.insert("dim".into(), d.to_string());
    m.insert("cables".into(), cables.to_string());
    let list = |v: &[f64]| format!("[{}]", v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", "));
    m.insert("anchors".into(), format!("[{}]", r.anchors.iter().map(|a| list(a)).collect::<Vec<_>>().join(", ")));
    m.insert("t_min_each".into(), list(&(0..cables).map(|j| r.t_min.get(j)).collect::<Vec<_>>()));
    m.insert("t_hi_each".into(), list(&(0..cables).map(|j| r.t_hi_of(j)).collect::<Vec<_>>()));
    m.insert("observation".into(), word(&t.observation));
    m.insert("obs_error_scale".into(), format!("{:?}", t.obs_error_scale));
    m.insert("action".into(), word(&t.action));
    m.insert("tension_mapping".into(), word(&r.tension_mapping));
    m.insert("t_max".into(), format!("{:?}", r.t_max.get(0)));
    m.insert("t_hi".into(), format!("{:?}", r.t_hi()));
    m.insert("residual_scale".into(), format!("{:?}", t.residual_scale));
    m.insert("residual_fade".into(), format!("{:?}", t.residual_fade));
    m.insert("residual_fade_speed".into(), format!("{:?}", t.residual_fade_speed));
    m.insert("pd_kp".into(), format!("{:?}", cfg.control.omega_n * cfg.control.omega_n));
    m.insert("pd_kd".into(), format!("{:?}", 2.0 * cfg.control.zeta * cfg.control.omega_n));
    if planar2 {
        m.insert("anchor1".into(), arr([r.anchors[0][0], r.anchors[0][1]]));
        m.insert("anchor2".into(), arr([r.anchors[1][0], r.anchors[1][1]]));
        m.insert("gravity".into(), arr([r.gravity[0], r.gravity[1]]));
        m.insert("workspace_box".into(), format!("[{}, {}]", arr(walls.x), arr(walls.y)));
    } else {
        m.insert("gravity".into(), list(&r.gravity));
        let axes: Vec<String> = (0..d).map(|k| arr(walls.axis(k))).collect();
        m.insert("workspace_box".into(), format!("[{}]", axes.join(", ")));
    }
    m.insert("mass".into(), format!("{:?}", r.mass));
    if platform {
        m.insert("attachments".into(), format!("[{}]", r.attachments.iter().map(|a| list(a)).collect::<Vec<_>>().join(", ")));
        m.insert("inertia".into(), list(&r.inertia));
        m.insert("cable".into(), word(&r.cable));
        let p = &cfg.platform;
        m.insert("angle_weight".into(), format!("{:?}", p.angle_weight));
        m.insert("orientation_tolerance_deg".into(), format!("{:?}", p.orientation_tolerance_deg));
        // Only off the default (absent: "halving"), so every export at the default is as before.
        if p.pd_saturation != crate::config::PdSaturation::Halving {
            m.insert("pd_saturation".into(), word(&p.pd_saturation));
            m.insert("pd_bisections".into(), p.pd_bisections.to_string());
        }
        if elastic {
            let e = r.elastic_params();
            m.insert("cable_ea_each".into(), list(&(0..cables).map(|j| e.ea.get(j)).collect::<Vec<_>>()));
            m.insert("cable_damping_each".into(), list(&(0..cables).map(|j| e.damping.get(j)).collect::<Vec<_>>()));
            m.insert("winch_speed_max".into(), format!("{:?}", e.winch_speed_max));
            m.insert("cable_substeps".into(), e.substeps.to_string());
        }
    }
    m.insert("dt".into(), format!("{:?}", t.dt));
    m.insert("integrator".into(), word(&t.integrator));
    m.insert("workspace".into(), word(&t.workspace));
    m.insert("episode_steps".into(), t.episode_steps.to_string());
    let actor = cfg.actor_shape();
    m.insert("activation".into(), word(&actor.activation));
    m.insert("actor_hidden".into(), format!("{:?}", actor.hidden));
    m.insert("log_std_bounds".into(), format!("[{:?}, {:?}]", actor.log_std_min, actor.log_std_max));
    m.insert("config".into(), cfg.to_toml());
    m
}
