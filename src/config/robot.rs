//! `[robot]`: the cable robot's geometry, mass and tension range (Table 1 for the paper's robot).
//!
//! A robot is a point mass on m cables (2 to 8) in d dimensions (2: a vertical plane, x down,
//! y horizontal; 3: x down, y and z horizontal), one anchor per cable. `anchors` replaced the
//! paper robot's `anchor1` / `anchor2`: a file written before (a config, or the config inside an
//! exported policy) still reads, as `anchors = [anchor1, anchor2]` (`Config::from_toml`); a file
//! that gives both spellings, or a `--set robot.anchor1`, is refused with a message saying so.
use serde::{Deserialize, Serialize};

use super::{require, require_finite, Bound};

/// Most cables a robot may have (the allocation's `MAX_M`).
pub const MAX_CABLES: usize = 8;

/// Equation 10 has two readings (NOTES.md): the literal `t = t_max (a + 1)` in [0, 2 t_max],
/// or `t = t_max (a + 1) / 2` in [0, t_max].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TensionMapping {
    Paper,
    Half,
}

/// A tension limit: one number for every cable, or one per cable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerCable {
    All(f64),
    Each(Vec<f64>),
}

impl PerCable {
    /// The value of cable `j` (an `Each` list is checked to have one per cable by `validate`).
    pub fn get(&self, j: usize) -> f64 {
        match self {
            PerCable::All(x) => *x,
            PerCable::Each(v) => v.get(j).copied().unwrap_or(f64::NAN),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Attachment points of the cables (m), one per cable, each [x, y] or [x, y, z]:
    /// [[0, -0.3], [0, 0.3]] (the paper's).
    pub anchors: Vec<Vec<f64>>,
    /// End-effector mass (kg): 0.5.
    pub mass: f64,
    /// Gravity (m/s^2), as many components as an anchor, x pointing down: [9.81, 0].
    pub gravity: Vec<f64>,
    /// Lowest tension of each cable (N): 0.
    pub t_min: PerCable,
    /// t_max of eq. 10 (N), one number or one per cable: 10.
    pub t_max: PerCable,
    /// Reading of eq. 10: `paper` (tensions up to 2 t_max) or `half` (up to t_max).
    pub tension_mapping: TensionMapping,
    /// Replaced by `anchors`; only read to say so.
    #[serde(default, skip_serializing)]
    pub anchor1: Option<toml::Value>,
    /// Replaced by `anchors`; only read to say so.
    #[serde(default, skip_serializing)]
    pub anchor2: Option<toml::Value>,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            anchors: vec![vec![0.0, -0.3], vec![0.0, 0.3]],
            mass: 0.5,
            gravity: vec![9.81, 0.0],
            t_min: PerCable::All(0.0),
            t_max: PerCable::All(10.0),
            tension_mapping: TensionMapping::Paper,
            anchor1: None,
            anchor2: None,
        }
    }
}

impl RobotConfig {
    /// Dimension of the space (2 or 3, checked by `validate`).
    pub fn dim(&self) -> usize {
        self.anchors.first().map_or(0, |a| a.len())
    }

    /// Number of cables.
    pub fn cables(&self) -> usize {
        self.anchors.len()
    }

    /// Largest tension the mapping can produce from cable `j`'s `t_max` (N).
    pub fn t_hi_of(&self, j: usize) -> f64 {
        let t = self.t_max.get(j);
        match self.tension_mapping {
            TensionMapping::Paper => 2.0 * t,
            TensionMapping::Half => t,
        }
    }

    /// Largest tension of cable 0 (the paper robot's one t_hi).
    pub fn t_hi(&self) -> f64 {
        self.t_hi_of(0)
    }

    /// The paper's robot class: 2 cables in the plane, t_min = 0, one t_max. It runs the exact
    /// 2x2 code path of `env/dynamics.rs` on both backends; every other robot runs `env/robot.rs`.
    pub fn is_planar_two_cable(&self) -> bool {
        self.dim() == 2
            && self.cables() == 2
            && (0..2).all(|j| self.t_min.get(j) == 0.0)
            && self.t_max.get(0) == self.t_max.get(1)
    }

    /// Anchor `j` as [x, y, z] (z = 0 in the plane).
    pub fn anchor3(&self, j: usize) -> [f64; 3] {
        let a = &self.anchors[j];
        [a[0], a[1], a.get(2).copied().unwrap_or(0.0)]
    }

    /// Gravity as [x, y, z] (z = 0 in the plane).
    pub fn gravity3(&self) -> [f64; 3] {
        let g = &self.gravity;
        [g[0], g[1], g.get(2).copied().unwrap_or(0.0)]
    }
}

impl RobotConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("robot.anchor1", &self.anchor1), ("robot.anchor2", &self.anchor2)] {
            if v.is_some() {
                return Err(format!(
                    "`{name}` is replaced by robot.anchors, one point per cable: write anchors = [[x1, y1], [x2, y2]] \
                     with the points of anchor1 and anchor2, in that order"
                ));
            }
        }
        let m = self.cables();
        if !(2..=MAX_CABLES).contains(&m) {
            return Err(format!("`robot.anchors` needs 2 to {MAX_CABLES} points (one per cable), got {m}"));
        }
        let d = self.dim();
        if !(d == 2 || d == 3) {
            return Err(format!("`robot.anchors`: points have 2 (planar) or 3 (spatial) coordinates, the first has {d}"));
        }
        for (j, a) in self.anchors.iter().enumerate() {
            if a.len() != d {
                return Err(format!("`robot.anchors`: point {} has {} coordinates, the first has {d}", j + 1, a.len()));
            }
            require_finite("robot.anchors", a)?;
            for (k, b) in self.anchors[..j].iter().enumerate() {
                if a == b {
                    return Err(format!("`robot.anchors`: points {} and {} coincide ({a:?})", k + 1, j + 1));
                }
            }
        }
        if self.gravity.len() != d {
            return Err(format!("`robot.gravity` has {} components, the anchors {d}", self.gravity.len()));
        }
        require_finite("robot.gravity", &self.gravity)?;
        require(&[("robot.mass", self.mass)], Bound::Positive)?;
        for (name, lim) in [("robot.t_min", &self.t_min), ("robot.t_max", &self.t_max)] {
            if let PerCable::Each(v) = lim {
                if v.len() != m {
                    return Err(format!("`{name}` has {} values for {m} cables (give one number, or one per cable)", v.len()));
                }
            }
        }
        for j in 0..m {
            let (lo, hi) = (self.t_min.get(j), self.t_max.get(j));
            require(&[("robot.t_min", lo)], Bound::NonNegative)?;
            require(&[("robot.t_max", hi)], Bound::Positive)?;
            if lo > hi {
                return Err(format!("`robot.t_min` of cable {} ({lo} N) is above its t_max ({hi} N)", j + 1));
            }
        }
        Ok(())
    }
}
