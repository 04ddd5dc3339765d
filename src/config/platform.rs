//! `[platform]`: the pose task of a rigid-platform robot (issue 28; `robot.attachments` makes a
//! robot a platform). Not written out for a point-mass robot (all defaults), so the point-mass
//! configs need not carry it; every shipped platform config writes every field.
use serde::{Deserialize, Serialize};

use super::{check_stability, require, ActionMode, CableModel, Bound, Config, PathKind, Reference, RobotConfig, TaskConfig};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlatformConfig {
    /// Largest rotation of an episode's target orientation from the identity (degrees): a
    /// rotation about a uniformly drawn axis (planar: about the normal, either sign) by an angle
    /// uniform in [0, this]: 10.
    pub target_orientation_range_deg: f64,
    /// The same for the start orientation (degrees): 10.
    pub start_orientation_range_deg: f64,
    /// Success needs the final orientation error (the geodesic angle between the orientations)
    /// under this (degrees), beside the position error under `eval.success_threshold`: 0.1.
    pub orientation_tolerance_deg: f64,
    /// The reward's error is |e_p| + angle_weight * angle (m per rad): 0.5, so 0.1 degree
    /// weighs like 0.87 mm.
    pub angle_weight: f64,
    /// How the computed-torque PD (`control.*`, and `pd_residual`'s base) saturates where the
    /// tension limits cannot give its whole wrench: "halving" tries the shares 1/2, 1/4, ...
    /// (6 of them) of its dynamic part on top of gravity compensation and takes the first
    /// feasible one (the tensions jump where a wrench crosses the feasible set's boundary);
    /// "bisection" bisects the share in [0, 1] for `pd_bisections` iterations (continuous up to
    /// 2^-pd_bisections). Default "halving" (every trained figure used it).
    pub pd_saturation: PdSaturation,
    /// "bisection"'s iterations: the applied share is within 2^-this below the largest feasible
    /// one; 1 to 30 (f32 resolves a share to 2^-24): 12. Unused by "halving".
    pub pd_bisections: u32,
}

/// `platform.pd_saturation`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PdSaturation {
    Halving,
    Bisection,
}

/// `platform.pd_bisections`' range.
pub const PD_BISECTIONS_MAX: u32 = 30;

impl Default for PlatformConfig {
    fn default() -> Self {
        Self { target_orientation_range_deg: 10.0, start_orientation_range_deg: 10.0, orientation_tolerance_deg: 0.1, angle_weight: 0.5, pd_saturation: PdSaturation::Halving, pd_bisections: 12 }
    }
}

impl PlatformConfig {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    pub fn validate(&self, robot: &RobotConfig, task: &TaskConfig) -> Result<(), String> {
        if !robot.is_platform() {
            if !self.is_default() {
                return Err("`platform` is set but `robot.attachments` is not: the pose task is for rigid platforms".into());
            }
            return Ok(());
        }
        require(&[("platform.orientation_tolerance_deg", self.orientation_tolerance_deg)], Bound::Positive)?;
        require(
            &[
                ("platform.target_orientation_range_deg", self.target_orientation_range_deg),
                ("platform.start_orientation_range_deg", self.start_orientation_range_deg),
                ("platform.angle_weight", self.angle_weight),
            ],
            Bound::NonNegative,
        )?;
        for (name, v) in [("platform.target_orientation_range_deg", self.target_orientation_range_deg), ("platform.start_orientation_range_deg", self.start_orientation_range_deg)] {
            if v > 180.0 {
                return Err(format!("`{name}` is at most 180 degrees, got {v}"));
            }
        }
        if !(1..=PD_BISECTIONS_MAX).contains(&self.pd_bisections) {
            return Err(format!("`platform.pd_bisections` is 1 to {PD_BISECTIONS_MAX} (the bisection's iterations), got {}", self.pd_bisections));
        }
        if everywhere_rank_deficient(robot, task) {
            return Err(format!(
                "`robot.attachments`: the structure matrix (rows u_i, b_i x u_i) has rank below {} at every pose sampled in task.start_box \
                 (its corners and centre, at the identity orientation): these cables cannot steer the platform",
                if robot.dim() == 2 { 3 } else { 6 }
            ));
        }
        Ok(())
    }
}

/// The structure matrix's rank at the identity orientation on the start box's corners and
/// centre: true when it is below the platform's degrees of freedom at all of them (the columns
/// from `elastic::structure_rows`, the config layer's copy of `env::platform::structure`).
fn everywhere_rank_deficient(robot: &RobotConfig, task: &TaskConfig) -> bool {
    let need = if robot.dim() == 2 { 3 } else { 6 };
    super::elastic::box_points(&task.start_box)
        .iter()
        .all(|&p| rank(super::elastic::structure_rows(robot, p).into_iter().map(|(col, _)| col).collect()) < need)
}

/// Rank of the matrix whose columns are `cols` (Gram-Schmidt, twice, relative tolerance 1e-9).
fn rank(cols: Vec<Vec<f64>>) -> usize {
    let mut basis: Vec<Vec<f64>> = Vec::new();
    for c in cols {
        let norm0 = c.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mut v = c;
        for _ in 0..2 {
            for q in &basis {
                let d: f64 = v.iter().zip(q).map(|(a, b)| a * b).sum();
                for (x, y) in v.iter_mut().zip(q) {
                    *x -= d * y;
                }
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > 1e-9 * norm0.max(1e-300) {
            basis.push(v.iter().map(|x| x / n).collect());
        }
    }
    basis.len()
}

impl Config {
    /// A rigid platform's section, and what its envs (`env/platform`, `env/gpu_platform`) run.
    pub(super) fn validate_platform(&self) -> Result<(), String> {
        self.platform.validate(&self.robot, &self.task)?;
        if !self.robot.is_platform() {
            return Ok(());
        }
        if self.task.reference != PathKind::Point {
            return Err("`task.reference`: rigid platforms (`robot.attachments`) take pose targets only so far; use \"point\"".into());
        }
        if matches!(self.task.action, ActionMode::PdAccelResidual) {
            return Err("`task.action` = \"pd_accel_residual\" is not built for rigid platforms: use \"absolute\", \"residual\" or \"pd_residual\"".into());
        }
        if self.control.reference == Reference::Quintic {
            return Err("`control.reference` = \"quintic\" is not built for rigid platforms: use \"step\"".into());
        }
        if self.robot.cable == CableModel::Elastic {
            check_stability(&self.robot, &self.robot.elastic_params(), &self.task)?;
        }
        Ok(())
    }
}
