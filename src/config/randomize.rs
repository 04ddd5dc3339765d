//! `[randomize]`: the robot the controller does not know. Per environment, at every reset, the
//! true robot's parameters are drawn around the nominal model (mass, anchors, each cable's
//! tension gain and offset, the direction of gravity), and the loop between controller and
//! robot gets a real robot's actuators (delay, first-order lag, rate limit) and sensors (noisy
//! positions, a velocity from them, a delay). The controller keeps the nominal model and sees
//! only the measured state; the true state drives the physics and every reported error.
//! The draws and models are in `env/perturb.rs`; here are the fields, defaults and checks.
//!
//! The section is optional: absent (the default), nothing of this runs and every result is
//! what it was without it. A preset file (`cspr eval --perturb FILE`) is a TOML file holding
//! this section alone.
use serde::{Deserialize, Serialize};

use super::ConfigError;

/// How a parameter's deviation from the nominal model is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Dist {
    /// Uniform in [-spread, +spread].
    #[default]
    Uniform,
    /// Normal with standard deviation `spread`, truncated at 3 spreads (so every draw is bounded
    /// and the checks below can hold for all of them).
    Normal,
}

/// One parameter's distribution around its nominal value: its kind and its spread.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Spread {
    pub dist: Dist,
    /// Half-width (uniform) or standard deviation (normal), in the parameter's unit; 0: exact.
    pub spread: f64,
}

impl Spread {
    pub fn uniform(spread: f64) -> Self {
        Self { dist: Dist::Uniform, spread }
    }
    pub fn normal(spread: f64) -> Self {
        Self { dist: Dist::Normal, spread }
    }
    /// The largest deviation a draw can have.
    pub fn bound(&self) -> f64 {
        match self.dist {
            Dist::Uniform => self.spread,
            Dist::Normal => 3.0 * self.spread,
        }
    }
}

/// How the controller's velocity is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum VelocitySensing {
    /// The true velocity (a perfect sensor).
    #[default]
    Exact,
    /// The true velocity plus white noise of `velocity_noise` (m/s) per axis.
    Noisy,
    /// The finite difference of consecutive measured (noisy) positions, through a first-order
    /// low-pass filter of time constant `velocity_filter_s`: what an encoder-based robot has.
    Difference,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizeConfig {
    /// Seed of every draw (with the env's reset seed, the env and the episode): a fixed
    /// perturbation set for an evaluation, a stream of robots for training.
    pub seed: u64,
    /// Relative payload error: true mass = mass (1 + x).
    pub mass_scale: Spread,
    /// Anchor position error (m), drawn per cable and per axis.
    pub anchor_offset: Spread,
    /// Relative tension gain error per cable: applied = (1 + x) commanded + offset.
    pub tension_gain: Spread,
    /// Tension offset per cable (N).
    pub tension_offset: Spread,
    /// Tilt of gravity (rad) about each axis normal to it in the robot's space (one in the
    /// plane, two in space): a frame mounted out of level.
    pub gravity_tilt: Spread,
    /// Time constant (s) of the first-order lag between the (delayed) command and the tension:
    /// 0, none. Applied exactly for a command held over the step.
    pub actuator_lag_s: f64,
    /// Whole control steps a command takes to reach the motors: 0, none.
    pub actuator_delay_steps: u32,
    /// Largest change of a cable's tension (N/s); `inf`: no limit. Must be > 0.
    pub tension_rate_limit: f64,
    /// Standard deviation (m) of the white noise on each measured position axis.
    pub position_noise: f64,
    pub velocity: VelocitySensing,
    /// Standard deviation (m/s) of the velocity noise per axis (`velocity = "noisy"`).
    pub velocity_noise: f64,
    /// Time constant (s) of the low-pass filter on the differenced velocity (`velocity =
    /// "difference"`); 0: the raw difference.
    pub velocity_filter_s: f64,
    /// Whole control steps between a measurement and the controller seeing it: 0, none.
    pub observation_delay_steps: u32,
}

impl Default for RandomizeConfig {
    /// The nominal robot: every spread 0, no delay, no lag, no limit, exact sensing.
    fn default() -> Self {
        Self {
            seed: 0,
            mass_scale: Spread::default(),
            anchor_offset: Spread::default(),
            tension_gain: Spread::default(),
            tension_offset: Spread::default(),
            gravity_tilt: Spread::default(),
            actuator_lag_s: 0.0,
            actuator_delay_steps: 0,
            tension_rate_limit: f64::INFINITY,
            position_noise: 0.0,
            velocity: VelocitySensing::Exact,
            velocity_noise: 0.0,
            velocity_filter_s: 0.0,
            observation_delay_steps: 0,
        }
    }
}

/// The longest delay (`actuator_delay_steps`, `observation_delay_steps`) APG's model of the
/// perturbed robot holds (`apg/robust.rs`: fixed delay lines, so its state is `Copy`).
pub const APG_MAX_DELAY_STEPS: u32 = 4;

/// The perturbations `RandomizeConfig::only` can single out (each a group of fields).
pub const PERTURBATIONS: [&str; 9] =
    ["mass_scale", "anchor_offset", "tension_gain", "tension_offset", "gravity_tilt", "actuator_lag", "actuator_delay", "tension_rate_limit", "sensing"];

impl RandomizeConfig {
    /// Range checks; the message names the field. `episode_steps`: the delays must fit in it.
    pub fn validate(&self, episode_steps: u32) -> Result<(), String> {
        for (name, s) in self.spreads() {
            if !(s.spread.is_finite() && s.spread >= 0.0) {
                return Err(format!("`randomize.{name}.spread` must be a finite number >= 0, got {}", s.spread));
            }
        }
        // Draws stay physical: a positive mass and gain, gravity tilted less than a right angle.
        for (name, s, lim) in [("mass_scale", &self.mass_scale, 1.0), ("tension_gain", &self.tension_gain, 1.0), ("gravity_tilt", &self.gravity_tilt, std::f64::consts::FRAC_PI_2)] {
            if s.bound() >= lim {
                return Err(format!("`randomize.{name}.spread`: draws reach {} (1 spread uniform, 3 normal), which must stay under {lim}", s.bound()));
            }
        }
        for (name, v) in [
            ("actuator_lag_s", self.actuator_lag_s),
            ("position_noise", self.position_noise),
            ("velocity_noise", self.velocity_noise),
            ("velocity_filter_s", self.velocity_filter_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("`randomize.{name}` must be a finite number >= 0, got {v}"));
            }
        }
        if !(self.tension_rate_limit > 0.0) {
            return Err(format!("`randomize.tension_rate_limit` must be > 0 N/s (inf: no limit), got {}", self.tension_rate_limit));
        }
        for (name, k) in [("actuator_delay_steps", self.actuator_delay_steps), ("observation_delay_steps", self.observation_delay_steps)] {
            if k >= episode_steps {
                return Err(format!("`randomize.{name}` = {k} is not shorter than the episode (`task.episode_steps` = {episode_steps})"));
            }
        }
        Ok(())
    }

    fn spreads(&self) -> [(&'static str, &Spread); 5] {
        [
            ("mass_scale", &self.mass_scale),
            ("anchor_offset", &self.anchor_offset),
            ("tension_gain", &self.tension_gain),
            ("tension_offset", &self.tension_offset),
            ("gravity_tilt", &self.gravity_tilt),
        ]
    }

    /// Every magnitude times `k` (spreads, lag, noises; delays rounded to whole steps; the rate
    /// limit divided by k; the velocity filter kept): the preset at another strength, 0 the
    /// nominal robot (exact velocity too), 1 the preset itself. The seed stays.
    pub fn scaled(&self, k: f64) -> Self {
        let s = |x: &Spread| Spread { dist: x.dist, spread: x.spread * k };
        let steps = |n: u32| (n as f64 * k).round() as u32;
        Self {
            seed: self.seed,
            mass_scale: s(&self.mass_scale),
            anchor_offset: s(&self.anchor_offset),
            tension_gain: s(&self.tension_gain),
            tension_offset: s(&self.tension_offset),
            gravity_tilt: s(&self.gravity_tilt),
            actuator_lag_s: self.actuator_lag_s * k,
            actuator_delay_steps: steps(self.actuator_delay_steps),
            tension_rate_limit: if k > 0.0 { self.tension_rate_limit / k } else { f64::INFINITY },
            position_noise: self.position_noise * k,
            // At 0 the velocity too is the true one.
            velocity: if k > 0.0 { self.velocity } else { VelocitySensing::Exact },
            velocity_noise: self.velocity_noise * k,
            velocity_filter_s: self.velocity_filter_s,
            observation_delay_steps: steps(self.observation_delay_steps),
        }
    }

    /// The preset with only the named perturbation (one of [`PERTURBATIONS`]) kept, every other
    /// at its nominal value; `sensing` keeps the noises, the velocity model and the observation delay.
    pub fn only(&self, name: &str) -> Option<Self> {
        let n = Self { seed: self.seed, velocity_filter_s: self.velocity_filter_s, ..Self::default() };
        Some(match name {
            "mass_scale" => Self { mass_scale: self.mass_scale, ..n },
            "anchor_offset" => Self { anchor_offset: self.anchor_offset, ..n },
            "tension_gain" => Self { tension_gain: self.tension_gain, ..n },
            "tension_offset" => Self { tension_offset: self.tension_offset, ..n },
            "gravity_tilt" => Self { gravity_tilt: self.gravity_tilt, ..n },
            "actuator_lag" => Self { actuator_lag_s: self.actuator_lag_s, ..n },
            "actuator_delay" => Self { actuator_delay_steps: self.actuator_delay_steps, ..n },
            "tension_rate_limit" => Self { tension_rate_limit: self.tension_rate_limit, ..n },
            "sensing" => Self {
                position_noise: self.position_noise,
                velocity: self.velocity,
                velocity_noise: self.velocity_noise,
                observation_delay_steps: self.observation_delay_steps,
                ..n
            },
            _ => return None,
        })
    }

    /// Does the preset perturb anything named by `only(name)`?
    pub fn has(&self, name: &str) -> bool {
        self.only(name).is_some_and(|c| !c.is_nominal())
    }

    /// Nothing is perturbed: the true robot, actuators and sensors are the model's.
    pub fn is_nominal(&self) -> bool {
        self.spreads().iter().all(|(_, s)| s.spread == 0.0)
            && self.actuator_lag_s == 0.0
            && self.actuator_delay_steps == 0
            && self.tension_rate_limit == f64::INFINITY
            && self.position_noise == 0.0
            && (self.velocity == VelocitySensing::Exact || self.velocity == VelocitySensing::Noisy && self.velocity_noise == 0.0)
            && self.observation_delay_steps == 0
    }
}

/// A preset file: a TOML file holding `[randomize]` alone. Unknown keys are errors naming the
/// file; the delays are checked against the config it is used with (`Config::validate`).
pub fn read_preset(path: &std::path::Path) -> Result<RandomizeConfig, ConfigError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Preset {
        randomize: RandomizeConfig,
    }
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::new(&name, format!("cannot read: {e}")))?;
    let p: Preset = toml::from_str(&text).map_err(|e| ConfigError::new(&name, e.to_string()))?;
    Ok(p.randomize)
}

impl super::Config {
    /// This config, for an evaluation, with `preset` as its `[randomize]` (None: the nominal
    /// robot), on the cpu backend (the one that runs it). The preset is checked against the
    /// evaluation's episode; what only training refuses (APG, a gpu training backend) does not
    /// apply, so the result is for evaluating, not for `cspr train`. `source` names the preset.
    pub fn with_perturbation(&self, preset: Option<RandomizeConfig>, source: &str) -> Result<Self, ConfigError> {
        let mut cfg = self.clone();
        cfg.randomize = None;
        cfg.validate().map_err(|m| ConfigError::new(source, m))?;
        if let Some(p) = &preset {
            p.validate(cfg.task.episode_steps).map_err(|m| ConfigError::new(source, m))?;
            cfg.eval.backend = super::EvalBackend::Cpu;
        }
        cfg.randomize = preset;
        Ok(cfg)
    }
}

/// `--perturb FILE`, or `none` (the nominal robot, also for a config that has `[randomize]`).
pub fn read_perturb_arg(arg: &std::path::Path) -> Result<Option<RandomizeConfig>, ConfigError> {
    if arg.as_os_str() == "none" {
        return Ok(None);
    }
    read_preset(arg).map(Some)
}
