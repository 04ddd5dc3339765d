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

/// Central differences of `f` at `x0`: column j of the result is
/// `(f(x0 + h e_j) - f(x0 - h e_j)) / 2h`, `h = FD_STEP`; row i is output i.
fn central_differences<const N: usize, const M: usize>(x0: [f64; N], f: impl Fn([f64; N]) -> [f64; M]) -> [[f64; N]; M] {
    let inv = 0.5 / FD_STEP;
    let mut jac = [[0.0; N]; M];
    for j in 0..N {
        let (mut lo, mut hi) = (x0, x0);
        lo[j] -= FD_STEP;
        hi[j] += FD_STEP;
        let (fl, fh) = (f(lo), f(hi));
        for i in 0..M {
            jac[i][j] = (fh[i] - fl[i]) * inv;
        }
    }
    jac
}

/// The next state `[p, v, a]` and the reward, as one vector (the step's differentiated outputs).
const STEP_OUT: usize = STATE_DIM + 1;

/// [`action::step`] from `s` under `u`, with its derivatives by central differences.
pub fn step_derivatives(s: &EnvState, u: [f64; ACT_DIM], prm: &Params) -> StepDerivatives {
    let run = |x: &[f64; STATE_DIM], u: [f64; ACT_DIM]| -> [f64; STEP_OUT] {
        let mut st = with_state(s, x);
        let r = action::step(&mut st, u, prm);
        let mut out = [0.0; STEP_OUT];
        out[..STATE_DIM].copy_from_slice(&state_vector(&st));
        out[STATE_DIM] = r.reward;
        out
    };
    let x0 = state_vector(s);
    let mut next = *s;
    let result = action::step(&mut next, u, prm);
    let jx = central_differences(x0, |x| run(&x, u));
    let ju = central_differences(u, |u| run(&x0, u));
    StepDerivatives {
        next,
        result,
        dnext_dstate: std::array::from_fn(|i| jx[i]),
        dnext_daction: std::array::from_fn(|i| ju[i]),
        dreward_dstate: jx[STATE_DIM],
        dreward_daction: ju[STATE_DIM],
    }
}

/// `d obs / d x` at `s` (`[OBS_DIM][STATE_DIM]`), by the same central differences of
/// [`observation`] (exact for today's observations, which are affine in the state).
pub fn observation_jacobian(s: &EnvState, prm: &Params) -> [[f64; STATE_DIM]; OBS_DIM] {
    central_differences(state_vector(s), |x| {
        let t = with_state(s, &x);
        observation(t.p, t.v, t.a, t.target, prm)
    })
}
