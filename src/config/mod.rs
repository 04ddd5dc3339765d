//! Every parameter of a run, with the paper's defaults (Table 1 and `shared/paper/NOTES.md`).
//!
//! One `Config` is read from TOML (`configs/*.toml`), overridden by `--set key=value`, validated,
//! and written back out as `config.toml` in the run directory. Unknown fields are errors.
use serde::{Deserialize, Serialize};
use std::path::Path;

mod parts;
pub use parts::*;


/// A configuration error: which field, which file, what is wrong. The CLI exits with code 2.
#[derive(Debug, thiserror::Error)]
#[error("config error in {source_name}: {message}")]
pub struct ConfigError {
    pub source_name: String,
    pub message: String,
}

impl ConfigError {
    pub fn new(source_name: impl Into<String>, message: impl Into<String>) -> Self {
        Self { source_name: source_name.into(), message: message.into() }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub robot: RobotConfig,
    pub task: TaskConfig,
    pub sac: SacConfig,
    pub train: TrainConfig,
    pub eval: EvalConfig,
    pub control: ControlConfig,
    pub apg: ApgConfig,
}

/// The embedded default configuration (`configs/fast.toml`).
pub const DEFAULT_CONFIG: &str = include_str!("../../configs/fast.toml");

impl Config {
    /// Parse TOML text; `source_name` names the file in errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::new(source_name, e.to_string()))?;
        cfg.validate().map_err(|m| ConfigError::new(source_name, m))?;
        Ok(cfg)
    }

    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::new(&name, format!("cannot read: {e}")))?;
        Self::from_toml(&text, &name)
    }

    pub fn embedded_default() -> Result<Self, ConfigError> {
        Self::from_toml(DEFAULT_CONFIG, "embedded default (configs/fast.toml)")
    }

    /// Apply `key=value` overrides (`train.num_envs=64`, `task.integrator="euler"` or `task.integrator=euler`).
    /// The value is parsed as TOML; a bare word that is not valid TOML is taken as a string.
    pub fn with_overrides(&self, sets: &[String], source_name: &str) -> Result<Self, ConfigError> {
        let mut doc = toml::Value::try_from(self).map_err(|e| ConfigError::new(source_name, e.to_string()))?;
        for set in sets {
            let (key, raw) = set
                .split_once('=')
                .ok_or_else(|| ConfigError::new("--set", format!("`{set}` is not key=value")))?;
            let key = key.trim();
            let value = parse_toml_value(raw.trim());
            let mut node = &mut doc;
            let parts: Vec<&str> = key.split('.').collect();
            for (i, part) in parts.iter().enumerate() {
                let table = node
                    .as_table_mut()
                    .ok_or_else(|| ConfigError::new("--set", format!("`{key}`: `{part}` is not inside a table")))?;
                if i + 1 == parts.len() {
                    if !table.contains_key(*part) && !is_optional_field(key) {
                        return Err(ConfigError::new("--set", format!("unknown field `{key}`")));
                    }
                    table.insert(part.to_string(), value.clone());
                    break;
                }
                node = table
                    .get_mut(*part)
                    .ok_or_else(|| ConfigError::new("--set", format!("unknown field `{key}`")))?;
            }
        }
        let text = toml::to_string(&doc).map_err(|e| ConfigError::new(source_name, e.to_string()))?;
        let cfg: Config = toml::from_str(&text).map_err(|e| ConfigError::new("--set", e.to_string()))?;
        cfg.validate().map_err(|m| ConfigError::new("--set", m))?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Range checks the type system cannot express. The message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let r = &self.robot;
        let t = &self.task;
        let positive = [
            ("robot.mass", r.mass),
            ("robot.t_max", r.t_max),
            ("task.dt", t.dt),
            ("task.k4", t.k4),
            ("sac.gamma", self.sac.gamma),
            ("sac.tau", self.sac.tau),
            ("sac.lr_actor", self.sac.lr_actor),
            ("sac.lr_critic", self.sac.lr_critic),
            ("sac.lr_alpha", self.sac.lr_alpha),
            ("sac.alpha_init", self.sac.alpha_init),
            ("control.omega_n", self.control.omega_n),
            ("control.reference_time", self.control.reference_time),
            ("eval.success_threshold", self.eval.success_threshold),
        ];
        require(&positive, Bound::Positive)?;
        let finite = [
            ("robot.anchor1", r.anchor1.to_vec()),
            ("robot.anchor2", r.anchor2.to_vec()),
            ("robot.gravity", r.gravity.to_vec()),
            ("task.k1", vec![t.k1, t.k2, t.k3, t.k_distance, t.k_rate]),
            ("task.terminate_penalty", vec![t.terminate_penalty]),
            ("task.residual_scale", vec![t.residual_scale]),
            ("task.obs_error_scale", vec![t.obs_error_scale]),
            ("control.zeta", vec![self.control.zeta]),
        ];
        for (name, v) in finite {
            if v.iter().any(|x| !x.is_finite()) {
                return Err(format!("`{name}` must be finite"));
            }
        }
        let non_negative = [
            ("sac.actor_out_init_scale", self.sac.actor_out_init_scale),
            ("task.residual_fade", t.residual_fade),
            ("task.residual_fade_speed", t.residual_fade_speed),
        ];
        require(&non_negative, Bound::NonNegative)?;
        if !(t.obs_error_scale > 0.0) {
            return Err("`task.obs_error_scale` must be positive".into());
        }
        if r.anchor1 == r.anchor2 {
            return Err("`robot.anchor1` and `robot.anchor2` must differ".into());
        }
        for (name, b) in [("task.start_box", t.start_box), ("task.target_box", t.target_box), ("task.walls", t.walls), ("task.free_box", t.free_box)] {
            if !(b.x[0] <= b.x[1] && b.y[0] <= b.y[1]) || b.x.iter().chain(b.y.iter()).any(|v| !v.is_finite()) {
                return Err(format!("`{name}`: each axis must be [lo, hi] with lo <= hi"));
            }
        }
        if t.episode_steps == 0 {
            return Err("`task.episode_steps` must be at least 1".into());
        }
        if !(self.sac.gamma < 1.0) || !(self.sac.tau <= 1.0) {
            return Err("`sac.gamma` must be < 1 and `sac.tau` <= 1".into());
        }
        if self.sac.log_std_min >= self.sac.log_std_max {
            return Err("`sac.log_std_min` must be below `sac.log_std_max`".into());
        }
        if self.sac.actor_hidden.is_empty() || self.sac.actor_hidden.contains(&0) {
            return Err("`sac.actor_hidden` needs at least one layer, each of width >= 1".into());
        }
        if self.sac.critic_hidden.is_empty() || self.sac.critic_hidden.contains(&0) {
            return Err("`sac.critic_hidden` needs at least one layer, each of width >= 1".into());
        }
        if !(1..=1000).contains(&self.sac.n_step) {
            return Err(format!("`sac.n_step` must be in 1..=1000, got {}", self.sac.n_step));
        }
        if self.sac.target_update_interval == 0 {
            return Err("`sac.target_update_interval` must be at least 1".into());
        }
        let tr = &self.train;
        if tr.num_envs == 0 {
            return Err("`train.num_envs` must be at least 1".into());
        }
        if tr.batch_size == 0 {
            return Err("`train.batch_size` must be at least 1".into());
        }
        if tr.buffer_size < tr.num_envs {
            return Err(format!(
                "`train.buffer_size` ({}) must hold at least one step of all `train.num_envs` ({})",
                tr.buffer_size, tr.num_envs
            ));
        }
        if tr.buffer_size < tr.batch_size {
            return Err(format!(
                "`train.buffer_size` ({}) is smaller than `train.batch_size` ({}): a batch would repeat transitions",
                tr.buffer_size, tr.batch_size
            ));
        }
        if (tr.buffer_size as u64) < tr.learning_starts {
            return Err(format!(
                "`train.buffer_size` ({}) is smaller than `train.learning_starts` ({}): the random warm-up would overwrite itself",
                tr.buffer_size, tr.learning_starts
            ));
        }
        if tr.log_interval == 0 {
            return Err("`train.log_interval` must be at least 1".into());
        }
        if !(tr.lr_final_fraction >= 0.0 && tr.lr_final_fraction <= 1.0) {
            return Err("`train.lr_final_fraction` must be in [0, 1]".into());
        }
        if !(tr.max_wall_s >= 0.0) {
            return Err("`train.max_wall_s` must be >= 0".into());
        }
        if !(tr.stop_final_error.is_finite() && tr.stop_final_error >= 0.0 && (0.0..=1.0).contains(&tr.stop_success)) {
            return Err("`train.stop_final_error` must be >= 0 and `train.stop_success` in [0, 1]".into());
        }
        let a = &self.apg;
        if a.horizon == 0 {
            return Err("`apg.horizon` must be at least 1".into());
        }
        require(&[("apg.lr", a.lr)], Bound::Positive)?;
        require(&[("apg.grad_clip", a.grad_clip)], Bound::NonNegative)?;
        if !(a.grad_discount > 0.0 && a.grad_discount <= 1.0) {
            return Err(format!("`apg.grad_discount` must be in (0, 1], got {}", a.grad_discount));
        }
        require(&[("apg.tail_weight", a.tail_weight)], Bound::NonNegative)?;
        let e = &self.eval;
        if e.episodes == 0 || e.select_episodes == 0 {
            return Err("`eval.episodes` and `eval.select_episodes` must be at least 1".into());
        }
        if !(e.final_fraction > 0.0 && e.final_fraction <= 1.0) {
            return Err("`eval.final_fraction` must be in (0, 1]".into());
        }
        if !(e.hold_margin >= 0.0 && e.hold_margin < 1.0) {
            return Err("`eval.hold_margin` must be in [0, 1)".into());
        }
        Ok(())
    }
}

/// What [`require`] asks of a number, besides being finite.
#[derive(Clone, Copy)]
enum Bound {
    Positive,
    NonNegative,
}

/// `Err` naming the first of `fields` (config key, value) that is not finite or not within `bound`.
fn require(fields: &[(&str, f64)], bound: Bound) -> Result<(), String> {
    for &(name, v) in fields {
        match bound {
            Bound::Positive if !(v.is_finite() && v > 0.0) => return Err(format!("`{name}` must be a positive finite number, got {v}")),
            Bound::NonNegative if !(v.is_finite() && v >= 0.0) => return Err(format!("`{name}` must be a finite number >= 0, got {v}")),
            _ => {}
        }
    }
    Ok(())
}

/// Fields whose default is absent (`Option`) and may be set although the written TOML lacks them.
fn is_optional_field(key: &str) -> bool {
    matches!(key, "sac.target_entropy")
}

fn parse_toml_value(raw: &str) -> toml::Value {
    let wrapped = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&wrapped) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}
