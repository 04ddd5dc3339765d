//! How a normalized action in [-1, 1] becomes cable tensions (`task.action`), and the step it
//! drives: the task's action maps on top of the physics (`dynamics`) and the PD law (`control`),
//! mirrored by `tensions_at` / `env_step` in `shaders/physics.wgsl`.
use super::control::{box_lsq_tensions, desired_acceleration, required_force, PdGains};
use super::dynamics::{
    advance, cable_units, compensating_tensions, sanitize_action, tension_from_action, EnvState, Params, StepResult, V2,
};
use crate::config::ActionMode;

/// The PD controller's desired acceleration at `s` toward its target at rest (the step
/// reference, gains `prm.pd_kp`, `prm.pd_kd` from `control`).
pub fn pd_desired_acceleration(s: &EnvState, prm: &Params) -> V2 {
    let gains = PdGains { kp: prm.pd_kp, kd: prm.pd_kd };
    desired_acceleration(s.p, s.v, s.target, V2::zeros(), V2::zeros(), &gains)
}

/// Tensions that give the mass at `s` the acceleration `a_d` as nearly as [0, t_hi] allows.
pub fn allocate(s: &EnvState, a_d: V2, prm: &Params) -> [f64; 2] {
    box_lsq_tensions(cable_units(s.p, prm), required_force(a_d, prm), prm.t_hi)
}

/// The PD controller's tensions at `s`: the base the `pd_residual` action adds to.
pub fn pd_residual_base(s: &EnvState, prm: &Params) -> [f64; 2] {
    allocate(s, pd_desired_acceleration(s, prm), prm)
}

/// The residual's fade near the target and at low speed:
/// eps / (eps + residual_fade) x |v| / (|v| + residual_fade_speed), each factor 1 where its
/// parameter is 0.
pub fn residual_fade_factor(s: &EnvState, prm: &Params) -> f64 {
    let fade = |x: f64, scale: f64| if scale > 0.0 { x / (x + scale) } else { 1.0 };
    fade((s.target - s.p).norm(), prm.residual_fade) * fade(s.v.norm(), prm.residual_fade_speed)
}

/// Tensions (N) for a sanitized normalized action at state `s`, per `task.action`:
/// `absolute` (eq. 10), `residual` (around the gravity-compensating tensions at `p`),
/// `pd_residual` (around the PD controller's tensions), each clipped to [0, t_hi];
/// `pd_accel_residual` (on the PD's desired acceleration, then allocated within [0, t_hi]).
pub fn tensions(action: [f64; 2], s: &EnvState, prm: &Params) -> [f64; 2] {
    let k = prm.residual_scale * prm.t_scale * residual_fade_factor(s, prm);
    let around = |base: [f64; 2]| {
        [(base[0] + k * action[0]).clamp(0.0, prm.t_hi), (base[1] + k * action[1]).clamp(0.0, prm.t_hi)]
    };
    match prm.action {
        ActionMode::Absolute => action.map(|a| tension_from_action(a, prm)),
        ActionMode::Residual => around(compensating_tensions(s.p, prm)),
        ActionMode::PdResidual => around(pd_residual_base(s, prm)),
        ActionMode::PdAccelResidual => {
            let a_d = pd_desired_acceleration(s, prm) + V2::new(action[0], action[1]) * (k / prm.mass);
            allocate(s, a_d, prm)
        }
    }
}

/// action -> tension -> integrate -> walls -> reward -> termination/truncation. No reset here.
pub fn step(s: &mut EnvState, action: [f64; 2], prm: &Params) -> StepResult {
    let (a0, bad0) = sanitize_action(action[0]);
    let (a1, bad1) = sanitize_action(action[1]);
    let t = tensions([a0, a1], s, prm);
    let mut r = advance(s, t, prm);
    r.invalid_action = bad0 || bad1;
    r
}
