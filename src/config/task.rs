//! `[task]`: the episode, the integrator, the reward, the workspace, the observation and the
//! action. Each field documents its default (the paper's where it has one, `shared/paper/NOTES.md`
//! otherwise).
use serde::{Deserialize, Serialize};

use super::{check_box, require, Bound};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// The paper's eq. 7-8: position and velocity both from the old velocity.
    Euler,
    /// Classic 4-stage Runge-Kutta, tension held over the step.
    Rk4,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reward {
    /// r1 = -K1 eps (eq. 15)
    R1,
    /// r2 = -K2 eps^2 (eq. 16)
    R2,
    /// r3 = K3 / (1 + K4 eps) (eq. 17)
    R3,
}

/// What keeps the mass inside the workspace.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Workspace {
    /// Inelastic walls: position clamped, velocity into the wall zeroed.
    Walls,
    /// Leaving the wall box terminates the episode with `terminate_penalty` subtracted.
    Terminate,
    /// No walls: the episode terminates (no bootstrap; `terminate_penalty` subtracted, 0 unless
    /// configured) when the mass leaves `task.free_box` or its state stops being finite. The
    /// stored state is then the real one (or, if not finite, the last finite one).
    Free,
}

/// Observation layout (8 floats either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Observation {
    /// [p, v, a, p_d] (NOTES.md).
    Paper,
    /// [p_d - p, v, a / |g|, p_d]: the error is given directly, accelerations in units of g.
    Relative,
}

/// How the normalized action becomes cable tensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// Eq. 10 through `tension_mapping`.
    Absolute,
    /// Residual around the gravity-compensating (static) tensions at the current position:
    /// t = clamp(t_static(p) + residual_scale * t_hi / 2 * a, 0, t_hi).
    Residual,
    /// Residual around the PD controller's tensions (`control.omega_n`, `control.zeta`, step
    /// reference toward the target): t = clamp(t_pd(p, v, p_d) + residual_scale * t_hi / 2 * a,
    /// 0, t_hi). The policy learns a correction of a classical controller (residual RL).
    #[serde(rename = "pd_residual")]
    PdResidual,
    /// Residual on the PD controller's desired acceleration, before the tension allocation:
    /// t = box_lsq(m (a_pd + residual_scale * t_hi / (2 m) * a - g)). The allocation keeps every
    /// tension in [0, t_hi] and reaches the box's corners (free fall, full braking) where the
    /// corrected acceleration asks for them, which a residual added to saturated tensions cannot.
    #[serde(rename = "pd_accel_residual")]
    PdAccelResidual,
}

/// An axis-aligned box, `x = [lo, hi]`, `y = [lo, hi]` and, for a spatial robot, `z = [lo, hi]`
/// (metres, x down). Planar robots leave `z` out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Box2 {
    pub x: [f64; 2],
    pub y: [f64; 2],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<[f64; 2]>,
}

impl Box2 {
    /// A planar box.
    pub const fn xy(x: [f64; 2], y: [f64; 2]) -> Self {
        Self { x, y, z: None }
    }

    /// Axis k's [lo, hi] (k = 2 is `z`, [0, 0] when absent).
    pub fn axis(&self, k: usize) -> [f64; 2] {
        match k {
            0 => self.x,
            1 => self.y,
            _ => self.z.unwrap_or([0.0, 0.0]),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Integration time step (s): 0.005.
    pub dt: f64,
    /// Episode length (steps) before truncation: 4000 (20 s).
    pub episode_steps: u32,
    pub integrator: Integrator,
    pub reward: Reward,
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    pub k4: f64,
    /// Box the start position is sampled from (uniform).
    pub start_box: Box2,
    /// Box the target is sampled from (uniform).
    pub target_box: Box2,
    pub workspace: Workspace,
    /// Wall box: x in [0.005, 1.5], y in [-0.6, 0.6].
    pub walls: Box2,
    /// A distance penalty added to any reward: `- k_distance * eps` per step (0: the paper's
    /// rewards as they are). It makes getting there sooner pay under r3, whose gain far from the
    /// target is small.
    pub k_distance: f64,
    /// A tension-rate penalty added to any reward: `- k_rate (|t1 - t1'| + |t2 - t2'|)` per step,
    /// `t'` the tensions of the step before (recovered from the state's acceleration, which they
    /// gave: `[e1 e2] t' = m (a - g)`; zero after a reset). 0: none. Smooth tensions spare cables
    /// and motors.
    pub k_rate: f64,
    /// The box whose leaving ends an episode of the `free` workspace: |x|, |y| <= 3 m.
    pub free_box: Box2,
    /// Subtracted from the reward of the step that leaves the box (workspace = terminate, free).
    pub terminate_penalty: f64,
    pub observation: Observation,
    pub action: ActionMode,
    /// Scale of the residual action (fraction of t_hi / 2; `pd_accel_residual`: the acceleration
    /// that this fraction of t_hi / 2 gives the mass).
    pub residual_scale: f64,
    /// Fades the residual (`residual`, `pd_residual`, `pd_accel_residual`) near the target: its scale times
    /// eps / (eps + residual_fade), eps = |p_d - p| in m (0: no fade). With `pd_residual` the
    /// controller alone holds the target, so a small bias of the policy cannot cost precision.
    pub residual_fade: f64,
    /// Fades the residual also at low speed: its scale times |v| / (|v| + residual_fade_speed),
    /// |v| in m/s (0: no such fade). At rest, wherever that is (a target the cables cannot hold
    /// included), the base controller alone decides; in motion the residual keeps its authority.
    pub residual_fade_speed: f64,
    /// Factor on p_d - p in the relative observation.
    pub obs_error_scale: f64,
    /// What is tracked: `point` (a target at rest, the paper's task) or a path of `[path]`
    /// (`circle`, `helix`, `figure8`, `csv`, `waypoints`). A path adds its velocity (d floats)
    /// to the end of the observation and its acceleration to the PD as feed-forward.
    pub reference: super::PathKind,
}

impl Default for TaskConfig {
    fn default() -> Self {
        let paper_box = Box2::xy([0.0, 1.0], [-0.3, 0.3]);
        Self {
            dt: 0.005,
            episode_steps: 4000,
            integrator: Integrator::Rk4,
            reward: Reward::R3,
            k1: 1.0,
            k2: 1.0,
            k3: 1.0,
            k4: 10.0,
            start_box: paper_box,
            target_box: paper_box,
            workspace: Workspace::Walls,
            walls: Box2::xy([0.005, 1.5], [-0.6, 0.6]),
            k_distance: 0.0,
            k_rate: 0.0,
            free_box: Box2::xy([-3.0, 3.0], [-3.0, 3.0]),
            terminate_penalty: 100.0,
            observation: Observation::Paper,
            action: ActionMode::Absolute,
            residual_scale: 1.0,
            residual_fade: 0.0,
            residual_fade_speed: 0.0,
            obs_error_scale: 1.0,
            reference: super::PathKind::Point,
        }
    }
}

impl TaskConfig {
    /// Range checks the type system cannot express; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        require(&[("task.dt", self.dt), ("task.k4", self.k4)], Bound::Positive)?;
        require(
            &[
                ("task.k1", self.k1),
                ("task.k2", self.k2),
                ("task.k3", self.k3),
                ("task.k_distance", self.k_distance),
                ("task.k_rate", self.k_rate),
                ("task.terminate_penalty", self.terminate_penalty),
                ("task.residual_scale", self.residual_scale),
            ],
            Bound::Finite,
        )?;
        require(&[("task.residual_fade", self.residual_fade), ("task.residual_fade_speed", self.residual_fade_speed)], Bound::NonNegative)?;
        require(&[("task.obs_error_scale", self.obs_error_scale)], Bound::Positive)?;
        check_box("task.start_box", &self.start_box)?;
        check_box("task.target_box", &self.target_box)?;
        check_box("task.walls", &self.walls)?;
        check_box("task.free_box", &self.free_box)?;
        if self.episode_steps == 0 {
            return Err("`task.episode_steps` must be at least 1".into());
        }
        Ok(())
    }

    /// The boxes in the robot's dimension `d` (`z` given exactly when d = 3), and a target box
    /// that meets the workspace (the paper's reaches 5 mm past its walls: overlap is asked, not
    /// containment). The message names the field.
    pub fn validate_for_robot(&self, d: usize) -> Result<(), String> {
        let boxes = [
            ("task.start_box", &self.start_box),
            ("task.target_box", &self.target_box),
            ("task.walls", &self.walls),
            ("task.free_box", &self.free_box),
        ];
        for (name, b) in boxes {
            match (d, b.z.is_some()) {
                (3, false) => return Err(format!("`{name}` needs z = [lo, hi]: the robot's anchors are 3-D")),
                (2, true) => return Err(format!("`{name}` has z, but the robot's anchors are 2-D")),
                _ => {}
            }
        }
        let ws = match self.workspace {
            Workspace::Free => &self.free_box,
            Workspace::Walls | Workspace::Terminate => &self.walls,
        };
        let t = &self.target_box;
        let meets = (0..d).all(|k| t.axis(k)[0] <= ws.axis(k)[1] && t.axis(k)[1] >= ws.axis(k)[0]);
        if !meets {
            return Err("`task.target_box` lies outside the workspace (task.walls, or task.free_box when workspace = free)".into());
        }
        Ok(())
    }
}
