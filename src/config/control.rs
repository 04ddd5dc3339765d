//! `[control]`: the computed-tension PD controller (`cspr eval --controller pd`, `cspr tune-pd`,
//! the `pd_*` actions).
use serde::{Deserialize, Serialize};

use super::{require, Bound};

/// Reference the PD controller tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reference {
    /// Jump to the target at t = 0.
    Step,
    /// Minimum-jerk quintic from the start to the target over `reference_time`, with feed-forward.
    Quintic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Natural frequency (rad/s): Kp = omega_n^2.
    pub omega_n: f64,
    /// Damping ratio: Kd = 2 zeta omega_n.
    pub zeta: f64,
    pub reference: Reference,
    /// Duration of the quintic reference (s).
    pub reference_time: f64,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self { omega_n: 8.0, zeta: 1.0, reference: Reference::Step, reference_time: 1.0 }
    }
}

impl ControlConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        require(&[("control.omega_n", self.omega_n), ("control.reference_time", self.reference_time)], Bound::Positive)?;
        require(&[("control.zeta", self.zeta)], Bound::Finite)
    }
}
