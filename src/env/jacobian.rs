//! The derivatives of one step, for learners that differentiate through the physics (`apg`).
//!
//! The step differentiated is the f64 reference itself, [`action::step`] for the paper's robot
//! and [`robot::step`] for any point-mass robot: both are generic over the scalar
//! (`allocation::Real`), and here they run once on forward-mode dual numbers
//! (`allocation::Dual<N>`, a value and N partial derivatives in a plain array; the same code on
//! `num_dual::DualSVec64<N>`, `*_num_dual` below, is what the tests hold it to), seeded with one
//! unit derivative per input. The result is the exact Jacobian of the code that steps the
//! environments (to roundoff), with no second copy of the equations and in one evaluation
//! instead of the two per input of central differences. The state and result a step reports
//! are those of the plain f64 step (a dual number's value divides by multiplying with the
//! reciprocal, which can differ in the last bit).
//!
//! At the kinks, where no derivative exists, the derivative is that of the branch the value
//! takes (one-sided): a clamped tension or action is constant; a wall that stops the mass makes
//! that position component constant and the outward velocity 0; the paper's 2-cable allocation
//! differentiates the candidate (interior or edge) it picks; the m-cable allocation is
//! differentiated at the active set it ends on (`allocation::Real`: a cable exactly on a limit
//! counts as bound); a norm at 0 (the distance at the target, a speed of 0 in the fade) has
//! derivative 0; `|x|` of the rate penalty has sign(x) (+1 at 0). Central
//! differences across a kink give the mean slope over the difference's width instead;
//! `tests/jacobian.rs` shows both.
//!
//! Inputs and outputs. Paper: `x = [p, v, a]` (`a`, the acceleration under the last tensions,
//! enters through the tension-rate penalty and the observation), 2 actions. Robot:
//! `x = [p, v, a, t_prev]` (3d + m: `t_prev`, the tensions of the step before, enters through
//! the rate penalty; `a` only through the observation, so its columns are 0), `act_dim`
//! actions. The target is fixed within an episode and the step counter only decides truncation.
use nalgebra::{Vector2, Vector3};
use num_dual::DualSVec64;

use super::action;
use super::allocation::{Dual, Real, MAX_M};
use super::dynamics::{observation, EnvState, Params, StepResult, V2};
use super::reference::RefPoint;
use super::robot::{self, RState, RStepResult, Robot, V3};
use crate::env::{ACT_DIM, OBS_DIM};

/// Length of the paper's differentiated state `[p, v, a]`.
pub const STATE_DIM: usize = 6;

/// Half-width of the central differences ([`step_derivatives_fd`]), in the state's and action's
/// own units (m, m/s, m/s^2, normalized action): the truncation error (h^2) and the rounding
/// error (1e-16 / h) of an O(1) quantity are both near 1e-10 here.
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

/// A forward-mode dual number of `WIDTH` derivatives: how to seed one and read it back.
pub trait Forward: Real {
    const WIDTH: usize;
    /// Value `x`, derivative 1 along input `i`.
    fn variable(x: f64, i: usize) -> Self;
    /// The derivative along input `i`.
    fn partial(&self, i: usize) -> f64;
}

impl<const N: usize> Forward for Dual<N> {
    const WIDTH: usize = N;
    #[inline]
    fn variable(x: f64, i: usize) -> Self {
        Dual::variable(x, i)
    }
    #[inline]
    fn partial(&self, i: usize) -> f64 {
        self.eps[i]
    }
}

impl<const N: usize> Forward for DualSVec64<N> {
    const WIDTH: usize = N;
    fn variable(x: f64, i: usize) -> Self {
        DualSVec64::from_re(x).derivative(i)
    }
    fn partial(&self, i: usize) -> f64 {
        self.eps.0.as_ref().map_or(0.0, |m| m[i])
    }
}

#[inline]
fn seed<D: Forward>(x: f64, i: usize) -> D {
    D::variable(x, i)
}

/// The first N partial derivatives of `x`.
#[inline]
fn partials<D: Forward, const N: usize>(x: &D) -> [f64; N] {
    std::array::from_fn(|i| x.partial(i))
}

/// Central differences of `f` at `x0`: column j of the result is
/// `(f(x0 + h e_j) - f(x0 - h e_j)) / 2h`; row i is output i.
fn central_differences<const N: usize, const M: usize>(x0: [f64; N], h: f64, f: impl Fn([f64; N]) -> [f64; M]) -> [[f64; N]; M] {
    let inv = 0.5 / h;
    let mut jac = [[0.0; N]; M];
    for j in 0..N {
        let (mut lo, mut hi) = (x0, x0);
        lo[j] -= h;
        hi[j] += h;
        let (fl, fh) = (f(lo), f(hi));
        for i in 0..M {
            jac[i][j] = (fh[i] - fl[i]) * inv;
        }
    }
    jac
}

/// The next state `[p, v, a]` and the reward, as one vector (the step's differentiated outputs).
const STEP_OUT: usize = STATE_DIM + 1;
/// The paper step's inputs: the state and the action.
const PAPER_IN: usize = STATE_DIM + ACT_DIM;

/// [`action::step`] from `s` under `u`, with its exact derivatives (dual numbers).
pub fn step_derivatives(s: &EnvState, u: [f64; ACT_DIM], prm: &Params) -> StepDerivatives {
    step_derivatives_in::<Dual<PAPER_IN>>(s, u, prm)
}

/// [`step_derivatives`] computed with num-dual's `DualSVec64` (the reference for the tests).
pub fn step_derivatives_num_dual(s: &EnvState, u: [f64; ACT_DIM], prm: &Params) -> StepDerivatives {
    step_derivatives_in::<DualSVec64<PAPER_IN>>(s, u, prm)
}

fn step_derivatives_in<D: Forward>(s: &EnvState, u: [f64; ACT_DIM], prm: &Params) -> StepDerivatives {
    let x = state_vector(s);
    let v2 = |i: usize| Vector2::new(seed::<D>(x[i], i), seed(x[i + 1], i + 1));
    let mut sd: EnvState<D> = EnvState { p: v2(0), v: v2(2), a: v2(4), target: s.target.map(D::cst), step: s.step, episode: s.episode };
    let rd = action::step(&mut sd, [seed(u[0], STATE_DIM), seed(u[1], STATE_DIM + 1)], prm);
    let out = [sd.p.x, sd.p.y, sd.v.x, sd.v.y, sd.a.x, sd.a.y, rd.reward];
    let rows: [[f64; PAPER_IN]; STEP_OUT] = std::array::from_fn(|i| partials(&out[i]));
    let mut next = *s;
    let result = action::step(&mut next, u, prm);
    StepDerivatives {
        next,
        result,
        dnext_dstate: std::array::from_fn(|i| std::array::from_fn(|j| rows[i][j])),
        dnext_daction: std::array::from_fn(|i| std::array::from_fn(|j| rows[i][STATE_DIM + j])),
        dreward_dstate: std::array::from_fn(|j| rows[STATE_DIM][j]),
        dreward_daction: std::array::from_fn(|j| rows[STATE_DIM][STATE_DIM + j]),
    }
}

/// [`step_derivatives`] by central differences of half-width `h` (the derivatives before they
/// were exact; for tests and `cspr bench apg`).
pub fn step_derivatives_fd(s: &EnvState, u: [f64; ACT_DIM], prm: &Params, h: f64) -> StepDerivatives {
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
    let jx = central_differences(x0, h, |x| run(&x, u));
    let ju = central_differences(u, h, |u| run(&x0, u));
    StepDerivatives {
        next,
        result,
        dnext_dstate: std::array::from_fn(|i| jx[i]),
        dnext_daction: std::array::from_fn(|i| ju[i]),
        dreward_dstate: jx[STATE_DIM],
        dreward_daction: ju[STATE_DIM],
    }
}

/// `d obs / d x` at `s` (`[OBS_DIM][STATE_DIM]`), exact (dual numbers). Both observations are
/// affine in the state, so this is the same at every state.
pub fn observation_jacobian(s: &EnvState, prm: &Params) -> [[f64; STATE_DIM]; OBS_DIM] {
    type D = Dual<STATE_DIM>;
    let x = state_vector(s);
    let v2 = |i: usize| Vector2::new(seed::<D>(x[i], i), seed(x[i + 1], i + 1));
    let o = observation(v2(0), v2(2), v2(4), s.target.map(D::cst), prm);
    std::array::from_fn(|i| partials(&o[i]))
}

/// The Jacobians of one step of any size, row-major: `dx` is `d x' / d x` (`state_dim` rows and
/// columns), `du` is `d x' / d u` (`state_dim` x `act_dim`), `rx`, `ru` the reward's.
#[derive(Debug, Clone, PartialEq)]
pub struct StepJacobian {
    pub state_dim: usize,
    pub act_dim: usize,
    pub dx: Vec<f64>,
    pub du: Vec<f64>,
    pub rx: Vec<f64>,
    pub ru: Vec<f64>,
}

impl StepJacobian {
    pub fn zeros(state_dim: usize, act_dim: usize) -> Self {
        Self { state_dim, act_dim, dx: vec![0.0; state_dim * state_dim], du: vec![0.0; state_dim * act_dim], rx: vec![0.0; state_dim], ru: vec![0.0; act_dim] }
    }

    /// The largest absolute difference of any entry from `other`'s (same sizes).
    pub fn max_abs_diff(&self, other: &Self) -> f64 {
        let pairs = [(&self.dx, &other.dx), (&self.du, &other.du), (&self.rx, &other.rx), (&self.ru, &other.ru)];
        pairs.iter().flat_map(|(a, b)| a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs())).fold(0.0, f64::max)
    }

    /// The largest absolute entry.
    pub fn max_abs(&self) -> f64 {
        [&self.dx, &self.du, &self.rx, &self.ru].iter().flat_map(|v| v.iter()).fold(0.0f64, |m, x| m.max(x.abs()))
    }
}

impl From<&StepDerivatives> for StepJacobian {
    fn from(d: &StepDerivatives) -> Self {
        Self {
            state_dim: STATE_DIM,
            act_dim: ACT_DIM,
            dx: d.dnext_dstate.iter().flatten().copied().collect(),
            du: d.dnext_daction.iter().flatten().copied().collect(),
            rx: d.dreward_dstate.to_vec(),
            ru: d.dreward_daction.to_vec(),
        }
    }
}

/// Length of a robot's differentiated state `[p, v, a, t_prev]`: 3d + m.
pub fn robot_state_dim(r: &Robot) -> usize {
    3 * r.dim + r.cables
}

/// `[p, v, a, t_prev]` of a robot state (d, d, d and m entries).
pub fn robot_state_vector(s: &RState, r: &Robot) -> Vec<f64> {
    let d = r.dim;
    let mut x = Vec::with_capacity(robot_state_dim(r));
    for v in [&s.p, &s.v, &s.a] {
        x.extend_from_slice(&v.as_slice()[..d]);
    }
    x.extend_from_slice(&s.t_prev[..r.cables]);
    x
}

/// `s` with `[p, v, a, t_prev]` replaced by `x`.
pub fn robot_with_state(s: &RState, x: &[f64], r: &Robot) -> RState {
    let d = r.dim;
    let part = |k: usize| {
        let mut v = V3::zeros();
        for i in 0..d {
            v[i] = x[k * d + i];
        }
        v
    };
    let mut t_prev = [0.0; MAX_M];
    t_prev[..r.cables].copy_from_slice(&x[3 * d..3 * d + r.cables]);
    RState { p: part(0), v: part(1), a: part(2), t_prev, ..*s }
}

/// One robot step and its Jacobians.
#[derive(Debug, Clone)]
pub struct RobotStepDerivatives {
    /// The state after the step (as [`robot::step`] leaves it).
    pub next: RState,
    pub result: RStepResult,
    pub jac: StepJacobian,
}

/// The robot step's outputs in the scalar `T`: `[p', v', a', t_prev']` then the reward.
fn robot_outputs<T: Real>(s: &RState<T>, reward: T, r: &Robot) -> Vec<T> {
    let d = r.dim;
    let mut out = Vec::with_capacity(robot_state_dim(r) + 1);
    for v in [&s.p, &s.v, &s.a] {
        out.extend_from_slice(&v.as_slice()[..d]);
    }
    out.extend_from_slice(&s.t_prev[..r.cables]);
    out.push(reward);
    out
}

/// The reference a tracking step moves to: the path's point at a time (s). It depends on time
/// alone, not on the state, so it enters the Jacobians as a constant.
pub type ReferenceAt<'a> = &'a dyn Fn(f64) -> RefPoint;

/// Move `s`'s reference to its step's time (`path(s.step dt)`), in any scalar.
fn move_reference<T: Real>(s: &mut RState<T>, path: ReferenceAt<'_>, dt: f64) {
    let q = path(s.step as f64 * dt);
    s.target = q.p.map(T::cst);
    s.target_v = q.v.map(T::cst);
    s.target_a = q.a.map(T::cst);
}

/// [`robot::step`], or with `path` its tracking step (`robot::step_with`, the reference moved
/// to the next step's time before the reward reads it): the step APG's tracking model takes
/// and the one its Jacobians differentiate.
pub fn robot_step_on<T: Real>(s: &mut RState<T>, u: &[T], r: &Robot, path: Option<ReferenceAt<'_>>) -> RStepResult<T> {
    match path {
        None => robot::step(s, u, r),
        Some(f) => robot::step_with(s, u, r, &mut |s: &mut RState<T>| move_reference(s, f, r.base.dt)),
    }
}

/// The Jacobians of [`robot::step`] with dual numbers D (WIDTH >= 2d + m + act_dim): inputs
/// p, v, t_prev and the action seeded in that order (the step does not read `a`).
fn robot_jacobian_dual<D: Forward>(s: &RState, u: &[f64], r: &Robot, path: Option<ReferenceAt<'_>>) -> StepJacobian {
    let (d, m, na) = (r.dim, r.cables, r.act_dim());
    let ns = robot_state_dim(r);
    assert!(2 * d + m + na <= D::WIDTH, "dual numbers of {} lanes for {} inputs", D::WIDTH, 2 * d + m + na);
    let seeded = |v: &V3, first: usize| {
        let mut out = v.map(D::cst);
        for i in 0..d {
            out[i] = seed(v[i], first + i);
        }
        out
    };
    let c = |v: &V3| v.map(D::cst);
    let t_prev: [D; MAX_M] = std::array::from_fn(|j| if j < m { seed(s.t_prev[j], 2 * d + j) } else { D::cst(s.t_prev[j]) });
    let mut sd: RState<D> = RState {
        p: seeded(&s.p, 0),
        v: seeded(&s.v, d),
        a: c(&s.a),
        target: c(&s.target),
        target_v: c(&s.target_v),
        target_a: c(&s.target_a),
        start: c(&s.start),
        t_prev,
        step: s.step,
        episode: s.episode,
    };
    let ud: Vec<D> = (0..na).map(|j| seed(u[j], 2 * d + m + j)).collect();
    let res = robot_step_on(&mut sd, &ud, r, path);
    let out = robot_outputs(&sd, res.reward, r);
    // Input index of state column k ([p, v, a, t_prev]); `a` is not read.
    let input_of = |k: usize| -> Option<usize> {
        match k {
            k if k < 2 * d => Some(k),
            k if k < 3 * d => None,
            k => Some(k - d),
        }
    };
    let mut jac = StepJacobian::zeros(ns, na);
    for (i, o) in out.iter().enumerate() {
        let g: Vec<f64> = (0..2 * d + m + na).map(|q| o.partial(q)).collect();
        let (xrow, urow) = if i < ns { (&mut jac.dx[i * ns..(i + 1) * ns], &mut jac.du[i * na..(i + 1) * na]) } else { (&mut jac.rx[..], &mut jac.ru[..]) };
        for (k, x) in xrow.iter_mut().enumerate() {
            *x = input_of(k).map_or(0.0, |q| g[q]);
        }
        for (j, x) in urow.iter_mut().enumerate() {
            *x = g[2 * d + m + j];
        }
    }
    jac
}

/// [`robot::step`] from `s` under `u` (`act_dim` entries), with its exact Jacobians (dual
/// numbers of the smallest width of 8, 12, 16, 24 that holds the 2d + m + act_dim inputs).
pub fn robot_step_derivatives(s: &RState, u: &[f64], r: &Robot) -> RobotStepDerivatives {
    robot_step_derivatives_on(s, u, r, None)
}

/// [`robot_step_derivatives`] of the tracking step: the reference moved along `path` (a
/// function of time; `None`: the point task's fixed target).
pub fn robot_step_derivatives_on(s: &RState, u: &[f64], r: &Robot, path: Option<ReferenceAt<'_>>) -> RobotStepDerivatives {
    let inputs = 2 * r.dim + r.cables + r.act_dim();
    let jac = match inputs {
        0..=8 => robot_jacobian_dual::<Dual<8>>(s, u, r, path),
        9..=12 => robot_jacobian_dual::<Dual<12>>(s, u, r, path),
        13..=16 => robot_jacobian_dual::<Dual<16>>(s, u, r, path),
        _ => robot_jacobian_dual::<Dual<24>>(s, u, r, path),
    };
    let mut next = *s;
    let result = robot_step_on(&mut next, u, r, path);
    RobotStepDerivatives { next, result, jac }
}

/// [`robot_step_derivatives`] computed with num-dual's `DualSVec64` (the reference for the tests).
pub fn robot_step_derivatives_num_dual(s: &RState, u: &[f64], r: &Robot) -> RobotStepDerivatives {
    let jac = robot_jacobian_dual::<DualSVec64<24>>(s, u, r, None);
    let mut next = *s;
    let result = robot::step(&mut next, u, r);
    RobotStepDerivatives { next, result, jac }
}

/// [`robot_step_derivatives`] by central differences of half-width `h` (for tests and the bench).
pub fn robot_step_derivatives_fd(s: &RState, u: &[f64], r: &Robot, h: f64) -> RobotStepDerivatives {
    robot_step_derivatives_fd_on(s, u, r, h, None)
}

/// [`robot_step_derivatives_fd`] of the tracking step (see [`robot_step_derivatives_on`]).
pub fn robot_step_derivatives_fd_on(s: &RState, u: &[f64], r: &Robot, h: f64, path: Option<ReferenceAt<'_>>) -> RobotStepDerivatives {
    let (ns, na) = (robot_state_dim(r), r.act_dim());
    let run = |x: &[f64], u: &[f64]| -> Vec<f64> {
        let mut st = robot_with_state(s, x, r);
        let res = robot_step_on(&mut st, u, r, path);
        robot_outputs(&st, res.reward, r)
    };
    let x0 = robot_state_vector(s, r);
    let mut jac = StepJacobian::zeros(ns, na);
    let inv = 0.5 / h;
    let mut column = |k: usize, of_action: bool| {
        let (mut xl, mut xh, mut ul, mut uh) = (x0.clone(), x0.clone(), u[..na].to_vec(), u[..na].to_vec());
        if of_action {
            ul[k] -= h;
            uh[k] += h;
        } else {
            xl[k] -= h;
            xh[k] += h;
        }
        let (fl, fh) = (run(&xl, &ul), run(&xh, &uh));
        for i in 0..=ns {
            let g = (fh[i] - fl[i]) * inv;
            match (i < ns, of_action) {
                (true, false) => jac.dx[i * ns + k] = g,
                (true, true) => jac.du[i * na + k] = g,
                (false, false) => jac.rx[k] = g,
                (false, true) => jac.ru[k] = g,
            }
        }
    };
    for k in 0..ns {
        column(k, false);
    }
    for k in 0..na {
        column(k, true);
    }
    let mut next = *s;
    let result = robot_step_on(&mut next, u, r, path);
    RobotStepDerivatives { next, result, jac }
}

/// `d obs / d x` of a robot (`obs_dim` rows, [`robot_state_dim`] columns, row-major), exact.
/// Both observations are affine in the state, so this is the same at every state.
pub fn robot_observation_jacobian(s: &RState, r: &Robot) -> Vec<f64> {
    type D = Dual<9>;
    let d = r.dim;
    let seeded = |v: &V3, first: usize| -> Vector3<D> {
        let mut out = v.map(D::cst);
        for i in 0..d {
            out[i] = seed(v[i], first + i);
        }
        out
    };
    let c = |v: &V3| v.map(D::cst);
    let sd: RState<D> = RState {
        p: seeded(&s.p, 0),
        v: seeded(&s.v, d),
        a: seeded(&s.a, 2 * d),
        target: c(&s.target),
        target_v: c(&s.target_v),
        target_a: c(&s.target_a),
        start: c(&s.start),
        t_prev: s.t_prev.map(D::cst),
        step: s.step,
        episode: s.episode,
    };
    let (no, ns) = (r.obs_dim(), robot_state_dim(r));
    let mut o = vec![D::cst(0.0); no];
    robot::observation(&sd, r, &mut o);
    let mut jac = vec![0.0; no * ns];
    for (i, oi) in o.iter().enumerate() {
        let g: [f64; 9] = partials(oi);
        jac[i * ns..i * ns + 3 * d].copy_from_slice(&g[..3 * d]);
    }
    jac
}
