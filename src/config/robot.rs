//! `[robot]`: the cable robot's geometry, mass and tension range (Table 1 for the paper's robot).
//!
//! A robot is a point mass on m cables (2 to 8) in d dimensions (2: a vertical plane, x down,
//! y horizontal; 3: x down, y and z horizontal), one anchor per cable. `anchors` replaced the
//! paper robot's `anchor1` / `anchor2`: a file written before (a config, or the config inside an
//! exported policy) still reads, as `anchors = [anchor1, anchor2]` (`Config::from_toml`); a file
//! that gives both spellings, or a `--set robot.anchor1`, is refused with a message saying so.
use super::ElasticConfig;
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

/// How a cable turns the command into a force (issue 28): `ideal` (the tension is what is
/// commanded) or `elastic` (a spring-damper in series with its winch, `[robot.elastic]`; the
/// commanded tension becomes the winch's length set point, `env/platform/elastic.rs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CableModel {
    #[default]
    Ideal,
    Elastic,
}

impl CableModel {
    pub fn is_ideal(&self) -> bool {
        *self == CableModel::Ideal
    }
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
    /// A rigid platform (issue 28, `env/platform`): where each cable meets it, in the body frame
    /// relative to the centre of mass (m), one point per anchor, as many coordinates. [] (the
    /// default, not written out): a point mass.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub attachments: Vec<Vec<f64>>,
    /// The platform's inertia about its centre of mass in the body frame (kg m^2): planar
    /// `[I_zz]` (about the plane's normal); spatial `[I_xx, I_yy, I_zz]` or
    /// `[I_xx, I_yy, I_zz, I_xy, I_xz, I_yz]`. [] for a point mass.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inertia: Vec<f64>,
    /// `ideal` (the default, not written out for a point mass) or `elastic`.
    #[serde(default, skip_serializing_if = "CableModel::is_ideal")]
    pub cable: CableModel,
    /// The elastic cable's parameters (`[robot.elastic]`, with `cable = "elastic"`; absent: its
    /// defaults). Not written out when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elastic: Option<ElasticConfig>,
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
            attachments: Vec::new(),
            inertia: Vec::new(),
            cable: CableModel::Ideal,
            elastic: None,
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
        !self.is_platform()
            && self.dim() == 2
            && self.cables() == 2
            && (0..2).all(|j| self.t_min.get(j) == 0.0)
            && self.t_max.get(0) == self.t_max.get(1)
    }

    /// A rigid platform (attachments given): runs `env/platform` (cpu) or `env/gpu_platform` (gpu).
    pub fn is_platform(&self) -> bool {
        !self.attachments.is_empty()
    }

    /// Attachment `j` as [x, y, z] in the body frame (z = 0 in the plane).
    pub fn attachment3(&self, j: usize) -> [f64; 3] {
        let a = &self.attachments[j];
        [a[0], a[1], a.get(2).copied().unwrap_or(0.0)]
    }

    /// The inertia tensor (body frame, row-major 3 x 3); a planar platform's one value on the
    /// diagonal (only I_zz acts in the plane). Zero for a point mass.
    pub fn inertia3(&self) -> [[f64; 3]; 3] {
        let i = &self.inertia;
        match i.len() {
            1 => [[i[0], 0.0, 0.0], [0.0, i[0], 0.0], [0.0, 0.0, i[0]]],
            3 => [[i[0], 0.0, 0.0], [0.0, i[1], 0.0], [0.0, 0.0, i[2]]],
            6 => [[i[0], i[3], i[4]], [i[3], i[1], i[5]], [i[4], i[5], i[2]]],
            _ => [[0.0; 3]; 3],
        }
    }

    /// Anchor `j` as [x, y, z] (z = 0 in the plane).
    pub fn anchor3(&self, j: usize) -> [f64; 3] {
        let a = &self.anchors[j];
        [a[0], a[1], a.get(2).copied().unwrap_or(0.0)]
    }

    /// The elastic cable's parameters: `[robot.elastic]`, or its defaults where absent.
    pub fn elastic_params(&self) -> ElasticConfig {
        self.elastic.clone().unwrap_or_default()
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
        self.validate_platform()
    }

    /// The platform's fields: one attachment per anchor, an inertia of the right size that is
    /// positive definite; an elastic cable's parameters (on a platform only).
    fn validate_platform(&self) -> Result<(), String> {
        if self.cable == CableModel::Elastic {
            if !self.is_platform() {
                return Err("`robot.cable` = \"elastic\" is built for rigid platforms (`robot.attachments`) only so far: use \"ideal\" for a point mass".into());
            }
            self.elastic_params().validate(self.cables())?;
        } else if self.elastic.is_some() {
            return Err("`robot.elastic` is set but `robot.cable` is \"ideal\": set `robot.cable` = \"elastic\", or drop the section".into());
        }
        if !self.is_platform() {
            if !self.inertia.is_empty() {
                return Err("`robot.inertia` is given but `robot.attachments` is not: a point mass has no inertia tensor (give the attachments, or drop the inertia)".into());
            }
            return Ok(());
        }
        let (m, d) = (self.cables(), self.dim());
        if self.attachments.len() != m {
            return Err(format!("`robot.attachments` has {} points for {m} anchors (one per cable)", self.attachments.len()));
        }
        for (j, b) in self.attachments.iter().enumerate() {
            if b.len() != d {
                return Err(format!("`robot.attachments`: point {} has {} coordinates, the anchors {d}", j + 1, b.len()));
            }
            require_finite("robot.attachments", b)?;
        }
        let sizes: &[usize] = if d == 2 { &[1] } else { &[3, 6] };
        if !sizes.contains(&self.inertia.len()) {
            let want = if d == 2 { "[I_zz] (1 value)" } else { "[I_xx, I_yy, I_zz] or [I_xx, I_yy, I_zz, I_xy, I_xz, I_yz]" };
            return Err(format!("`robot.inertia` of a {d}-D platform is {want}, got {} values", self.inertia.len()));
        }
        require_finite("robot.inertia", &self.inertia)?;
        if !positive_definite(&self.inertia3()) {
            return Err(format!("`robot.inertia` must be positive definite (every principal moment > 0), got {:?}", self.inertia));
        }
        Ok(())
    }
}

/// Is the symmetric 3 x 3 matrix positive definite (Sylvester: leading minors > 0)?
fn positive_definite(a: &[[f64; 3]; 3]) -> bool {
    let m1 = a[0][0];
    let m2 = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    let m3 = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    m1 > 0.0 && m2 > 0.0 && m3 > 0.0
}
