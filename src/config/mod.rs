//! Every parameter of a run, with the paper's defaults (Table 1 and `shared/paper/NOTES.md`).
//!
//! One `Config` is read from TOML (`configs/*.toml`), overridden by `--set key=value`, validated,
//! and written back out as `config.toml` in the run directory. Unknown fields are errors.
use serde::{Deserialize, Serialize};
use std::path::Path;

// One file per section: its fields, their defaults and its `validate`, side by side.
mod apg;
mod control;
mod elastic;
mod eval;
mod path;
mod platform;
mod randomize;
mod robot;
mod sac;
mod task;
mod train;
pub use apg::*;
pub use control::*;
pub use elastic::*;
pub use eval::*;
pub use path::*;
pub use platform::*;
pub use randomize::*;
pub use robot::*;
pub use sac::*;
pub use task::*;
pub use train::*;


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
    pub path: PathConfig,
    /// The pose task of a rigid platform (issue 28); not written out for a point mass.
    #[serde(default, skip_serializing_if = "PlatformConfig::is_default")]
    pub platform: PlatformConfig,
    /// The true robot apart from the nominal model (`randomize.rs`); absent: the model is exact,
    /// and nothing is written for it (a config without it reads and writes as before).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub randomize: Option<RandomizeConfig>,
}

/// What makes an actor's network, from the section of the learner that trains it
/// ([`Config::actor_shape`]): its hidden layers, their activation, the scale of the output
/// layer's initialisation and the clamp of its log-std.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActorShape<'a> {
    pub hidden: &'a [usize],
    pub activation: Activation,
    pub out_init_scale: f64,
    pub log_std_min: f64,
    pub log_std_max: f64,
}

/// The embedded default configuration (`configs/fast.toml`).
pub const DEFAULT_CONFIG: &str = include_str!("../../configs/fast.toml");

impl Config {
    /// Parse TOML text; `source_name` names the file in errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let cfg: Config = match legacy_anchors(text, source_name)? {
            Some(doc) => doc.try_into().map_err(|e: toml::de::Error| ConfigError::new(source_name, e.to_string()))?,
            None => toml::from_str(text).map_err(|e| ConfigError::new(source_name, e.to_string()))?,
        };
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
                    // In an optional section, deserializing (deny_unknown_fields) names a wrong field.
                    let in_optional = i > 0 && is_optional_section(&parts[..i].join("."));
                    if !table.contains_key(*part) && !is_optional_field(key) && !in_optional {
                        return Err(ConfigError::new("--set", format!("unknown field `{key}`")));
                    }
                    table.insert(part.to_string(), value.clone());
                    break;
                }
                // An optional section absent from the written TOML (`robot.elastic` at its defaults).
                if !table.contains_key(*part) && is_optional_section(&parts[..=i].join(".")) {
                    table.insert(part.to_string(), toml::Value::Table(toml::Table::new()));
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

    /// The shape of the actor this config trains (and exports): `[apg]`'s for
    /// `train.algorithm = "apg"`, `[sac]`'s otherwise.
    pub fn actor_shape(&self) -> ActorShape<'_> {
        match self.train.algorithm {
            Algorithm::Apg => self.apg.actor_shape(),
            Algorithm::Sac => self.sac.actor_shape(),
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Range checks the type system cannot express, section by section (each section's
    /// `validate`, beside its fields). The message names the field.
    pub fn validate(&self) -> Result<(), String> {
        self.robot.validate()?;
        self.task.validate()?;
        self.task.validate_for_robot(self.robot.dim())?;
        self.path.validate(self.task.reference, &self.task, self.robot.dim())?;
        if self.task.reference != PathKind::Point && self.control.reference == Reference::Quintic {
            return Err("`control.reference` = \"quintic\" plans a point-to-point move; a path (`task.reference`) is its own reference: use \"step\"".into());
        }
        if self.task.reference != PathKind::Point {
            if self.train.algorithm == Algorithm::Apg && matches!(self.task.reference, PathKind::Csv | PathKind::Waypoints) {
                return Err("`train.algorithm` = \"apg\" tracks the periodic paths (circle, helix, figure8): a timed CSV or untimed waypoints (`task.reference`) train with \"sac\"".into());
            }
        }
        if self.robot.is_platform() && self.train.algorithm == Algorithm::Apg {
            return Err("`train.algorithm` = \"apg\" differentiates point-mass steps only so far (its exact Jacobians are not built for rigid platforms): use \"sac\"".into());
        }
        self.validate_platform()?;
        self.validate_randomize()?;
        self.sac.validate()?;
        self.train.validate()?;
        self.eval.validate()?;
        self.control.validate()?;
        self.apg.validate()
    }
}

impl Config {
    /// `[randomize]`'s own checks (its delays against the shortest episode it runs in), and
    /// what does not run it yet: the gpu backends, platforms, and APG on paths or long delays.
    fn validate_randomize(&self) -> Result<(), String> {
        let Some(r) = &self.randomize else { return Ok(()) };
        let train_steps = if self.train.episode_steps > 0 { self.train.episode_steps } else { self.task.episode_steps };
        r.validate(self.task.episode_steps.min(train_steps))?;
        if self.train.backend == Backend::Gpu || self.eval_backend() == Backend::Gpu {
            let field = if self.train.backend == Backend::Gpu { "train.backend" } else { "eval.backend" };
            return Err(format!("`{field}` = \"gpu\": `[randomize]` runs on the cpu backend only so far; set it to \"cpu\""));
        }
        if self.robot.is_platform() {
            return Err("`[randomize]` perturbs point-mass robots only so far; a rigid platform (`robot.attachments`) runs without it".into());
        }
        if self.train.algorithm == Algorithm::Apg {
            // APG differentiates the perturbed closed loop (`apg/robust.rs`) at a point target,
            // with delay lines of a fixed length.
            if self.task.reference != PathKind::Point {
                return Err("`task.reference`: `train.algorithm` = \"apg\" with `[randomize]` trains at a point target only so far (\"point\"); a path trains with \"sac\"".into());
            }
            for (field, k) in [("actuator_delay_steps", r.actuator_delay_steps), ("observation_delay_steps", r.observation_delay_steps)] {
                if k > APG_MAX_DELAY_STEPS {
                    return Err(format!("`randomize.{field}` = {k}: `train.algorithm` = \"apg\" holds delays of at most {APG_MAX_DELAY_STEPS} steps; longer ones train with \"sac\""));
                }
            }
        }
        Ok(())
    }
}

/// What [`require`] asks of a number.
#[derive(Clone, Copy)]
enum Bound {
    Finite,
    Positive,
    NonNegative,
}

/// `Err` naming the first of `fields` (config key, value) that is not finite or not within `bound`.
fn require(fields: &[(&str, f64)], bound: Bound) -> Result<(), String> {
    for &(name, v) in fields {
        match bound {
            Bound::Finite if !v.is_finite() => return Err(format!("`{name}` must be finite, got {v}")),
            Bound::Positive if !(v.is_finite() && v > 0.0) => return Err(format!("`{name}` must be a positive finite number, got {v}")),
            Bound::NonNegative if !(v.is_finite() && v >= 0.0) => return Err(format!("`{name}` must be a finite number >= 0, got {v}")),
            _ => {}
        }
    }
    Ok(())
}

/// `Err` naming `name` unless every component of the vector is finite.
fn require_finite(name: &str, v: &[f64]) -> Result<(), String> {
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("`{name}` must be finite, got {v:?}"));
    }
    Ok(())
}

/// `Err` naming `name` unless each axis of the box is a finite `[lo, hi]` with `lo <= hi`.
fn check_box(name: &str, b: &Box2) -> Result<(), String> {
    let z = b.z.unwrap_or([0.0, 0.0]);
    if !(b.x[0] <= b.x[1] && b.y[0] <= b.y[1] && z[0] <= z[1]) || b.x.iter().chain(b.y.iter()).chain(z.iter()).any(|v| !v.is_finite()) {
        return Err(format!("`{name}`: each axis must be [lo, hi] with lo <= hi"));
    }
    Ok(())
}

/// `Err` naming `name` unless the hidden layers are at least one, each of width >= 1.
fn check_layers(name: &str, hidden: &[usize]) -> Result<(), String> {
    if hidden.is_empty() || hidden.contains(&0) {
        return Err(format!("`{name}` needs at least one layer, each of width >= 1"));
    }
    Ok(())
}

/// A file written before `robot.anchors` (its `anchor1` / `anchor2`: every config and exported
/// policy of the paper's robot until then) reads as the same two cables, in that order: the
/// document with `anchors` in their place; None when the text has neither key.
fn legacy_anchors(text: &str, source_name: &str) -> Result<Option<toml::Value>, ConfigError> {
    if !(text.contains("anchor1") || text.contains("anchor2")) {
        return Ok(None);
    }
    let mut doc: toml::Table = toml::from_str(text).map_err(|e| ConfigError::new(source_name, e.to_string()))?;
    let Some(robot) = doc.get_mut("robot").and_then(|r| r.as_table_mut()) else { return Ok(None) };
    let (a1, a2) = (robot.remove("anchor1"), robot.remove("anchor2"));
    if a1.is_none() && a2.is_none() {
        return Ok(None);
    }
    if robot.contains_key("anchors") {
        return Err(ConfigError::new(source_name, "`robot.anchors` replaces anchor1 and anchor2: give the anchors only"));
    }
    let defaults = RobotConfig::default().anchors;
    let point = |v: Option<toml::Value>, j: usize| v.unwrap_or_else(|| toml::Value::try_from(&defaults[j]).expect("two floats"));
    robot.insert("anchors".into(), toml::Value::Array(vec![point(a1, 0), point(a2, 1)]));
    Ok(Some(toml::Value::Table(doc)))
}

/// Fields whose default is absent (`Option`) and may be set although the written TOML lacks them.
fn is_optional_field(key: &str) -> bool {
    matches!(key, "sac.target_entropy" | "robot.attachments" | "robot.inertia" | "robot.cable")
}

/// Sections not written out at their defaults, which `--set` may still reach into (`platform`:
/// the shipped platforms' sections are at their defaults, so not in the written TOML).
fn is_optional_section(key: &str) -> bool {
    matches!(key, "robot.elastic" | "platform")
}

fn parse_toml_value(raw: &str) -> toml::Value {
    let wrapped = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&wrapped) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}
