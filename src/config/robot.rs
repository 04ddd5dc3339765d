//! `[robot]`: the cable robot's geometry, mass and tension range (Table 1).
use serde::{Deserialize, Serialize};

use super::{require, require_finite, Bound};

/// Equation 10 has two readings (NOTES.md): the literal `t = t_max (a + 1)` in [0, 2 t_max],
/// or `t = t_max (a + 1) / 2` in [0, t_max].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TensionMapping {
    Paper,
    Half,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Attachment point of cable 1 (m): [0, -0.3].
    pub anchor1: [f64; 2],
    /// Attachment point of cable 2 (m): [0, 0.3].
    pub anchor2: [f64; 2],
    /// End-effector mass (kg): 0.5.
    pub mass: f64,
    /// Gravity (m/s^2), x pointing down: [9.81, 0].
    pub gravity: [f64; 2],
    /// t_max of eq. 10 (N): 10.
    pub t_max: f64,
    /// Reading of eq. 10: `paper` (tensions in [0, 2 t_max]) or `half` ([0, t_max]).
    pub tension_mapping: TensionMapping,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            anchor1: [0.0, -0.3],
            anchor2: [0.0, 0.3],
            mass: 0.5,
            gravity: [9.81, 0.0],
            t_max: 10.0,
            tension_mapping: TensionMapping::Paper,
        }
    }
}

impl RobotConfig {
    /// Largest tension the mapping can produce (N).
    pub fn t_hi(&self) -> f64 {
        match self.tension_mapping {
            TensionMapping::Paper => 2.0 * self.t_max,
            TensionMapping::Half => self.t_max,
        }
    }
}

impl RobotConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        require(&[("robot.mass", self.mass), ("robot.t_max", self.t_max)], Bound::Positive)?;
        require_finite("robot.anchor1", &self.anchor1)?;
        require_finite("robot.anchor2", &self.anchor2)?;
        require_finite("robot.gravity", &self.gravity)?;
        if self.anchor1 == self.anchor2 {
            return Err("`robot.anchor1` and `robot.anchor2` must differ".into());
        }
        Ok(())
    }
}
