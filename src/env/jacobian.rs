//! The derivatives of one step, for learners that differentiate through the physics (`apg`).
//!
//! The step differentiated is [`action::step`] itself, the f64 reference every other path is
//! tested against, so the gradient cannot drift from the physics: its Jacobian is taken by
//! central differences of that very function, one pair of evaluations per input. The kinks of
//! the step (tension clamps, the box-constrained allocation switching faces, the walls) are
//! where no derivative exists; a difference across one gives the mean slope over `FD_STEP`.
//!
//! The state a step depends on is `x = [p, v, a]` (`a`, the acceleration under the last
//! tensions, enters through the tension-rate penalty and the observation); the target is fixed
//! within an episode and the step counter only decides truncation.
use super::action;
use super::dynamics::{observation, EnvState, Params, StepResult, V2};
use crate::env::{ACT_DIM, OBS_DIM};

/// Length of the differentiated state `[p, v, a]`.
pub const STATE_DIM: usize = 6;

/// Half-width of the central differences, in the state's and action's own units (m, m/s,
/// m/s^2, normalized action): the truncation error (h^2) and the rounding error (1e-16 / h) of
/// an O(1) quantity are both near 1e-10 here.
pub const FD_STEP: f64 = 1e-5;

/// `[p.x, p.y, v.x, v.y, a.x, a.y]`.
pub fn state_vector(s: &EnvState) -> [f64; STATE_DIM] {
    [s.p.x, s.p.y, s.v.x, s.v.y, s.a.x, s.a.y]
}

/// `s` with `[p, v, a]` replaced by `x`.
pub fn with_state(s: &EnvState, x: &[f64; STATE_DIM]) -> EnvState {
    EnvState { p: V2::new(x[0], x[1]), v: V2::new(x[2], x[3]), a: V2::new(x[4], x[5]), ..*s }
}

/// One step and its first derivatives with respect to the state before it and the action.
#[derive(Debug, Clone, Copy)]
pub struct StepDerivatives {
    /// The state after the step (as [`action::step`] leaves it).
    pub next: EnvState,
    pub result: StepResult,
    /// `d x' / d x`, row i = component i of the next state.
    pub dnext_dstate: [[f64; STATE_DIM]; STATE_DIM],
    /// `d x' / d u`.
    pub dnext_daction: [[f64; ACT_DIM]; STATE_DIM],
    /// `d r / d x`.
    pub dreward_dstate: [f64; STATE_DIM],
    /// `d r / d u`.
    pub dreward_daction: [f64; ACT_DIM],
}

/// [`action::step`] from `s` under `u`, with its derivatives by central differences.
pub fn step_derivatives(s: &EnvState, u: [f64; ACT_DIM], prm: &Params) -> StepDerivatives {
    let run = |x: &[f64; STATE_DIM], u: [f64; ACT_DIM]| {
        let mut st = with_state(s, x);
        let r = action::step(&mut st, u, prm);
        (state_vector(&st), r.reward)
    };
    let x0 = state_vector(s);
    let mut next = *s;
    let result = action::step(&mut next, u, prm);
    let mut d = StepDerivatives {
        next,
        result,
        dnext_dstate: [[0.0; STATE_DIM]; STATE_DIM],
        dnext_daction: [[0.0; ACT_DIM]; STATE_DIM],
        dreward_dstate: [0.0; STATE_DIM],
        dreward_daction: [0.0; ACT_DIM],
    };
    let inv = 0.5 / FD_STEP;
    for j in 0..STATE_DIM {
        let (mut lo, mut hi) = (x0, x0);
        lo[j] -= FD_STEP;
        hi[j] += FD_STEP;
        let ((xl, rl), (xh, rh)) = (run(&lo, u), run(&hi, u));
        for i in 0..STATE_DIM {
            d.dnext_dstate[i][j] = (xh[i] - xl[i]) * inv;
        }
        d.dreward_dstate[j] = (rh - rl) * inv;
    }
    for j in 0..ACT_DIM {
        let (mut lo, mut hi) = (u, u);
        lo[j] -= FD_STEP;
        hi[j] += FD_STEP;
        let ((xl, rl), (xh, rh)) = (run(&x0, lo), run(&x0, hi));
        for i in 0..STATE_DIM {
            d.dnext_daction[i][j] = (xh[i] - xl[i]) * inv;
        }
        d.dreward_daction[j] = (rh - rl) * inv;
    }
    d
}

/// `d obs / d x` at `s` (`[OBS_DIM][STATE_DIM]`), by the same central differences of
/// [`observation`] (exact for today's observations, which are affine in the state).
pub fn observation_jacobian(s: &EnvState, prm: &Params) -> [[f64; STATE_DIM]; OBS_DIM] {
    let x0 = state_vector(s);
    let obs = |x: &[f64; STATE_DIM]| {
        let t = with_state(s, x);
        observation(t.p, t.v, t.a, t.target, prm)
    };
    let mut j_obs = [[0.0; STATE_DIM]; OBS_DIM];
    let inv = 0.5 / FD_STEP;
    for j in 0..STATE_DIM {
        let (mut lo, mut hi) = (x0, x0);
        lo[j] -= FD_STEP;
        hi[j] += FD_STEP;
        let (ol, oh) = (obs(&lo), obs(&hi));
        for i in 0..OBS_DIM {
            j_obs[i][j] = (oh[i] - ol[i]) * inv;
        }
    }
    j_obs
}
