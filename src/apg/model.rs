//! What the rollout needs of a robot's physics: its sizes, the observation, one step, and one
//! step with its Jacobians (`env::jacobian`). The paper's robot (`Params`: `action::step`, the
//! path every paper config evaluates on) and any point-mass robot (`Robot`: `robot::step`) are
//! both models, so one rollout and one backward pass serve every robot.
use crate::env::dynamics::{observation, EnvState, Params, StepResult};
use crate::env::jacobian::{
    observation_jacobian, robot_observation_jacobian, robot_state_dim, robot_step_derivatives, robot_step_derivatives_fd, step_derivatives,
    step_derivatives_fd, StepJacobian, STATE_DIM,
};
use crate::env::robot::{self, RState, RStepResult, Robot};
use crate::env::{action, ACT_DIM, OBS_DIM};

/// What one step reports to the learner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    pub reward: f64,
    pub error: f64,
    pub terminated: bool,
    pub invalid_action: bool,
}

impl From<&StepResult> for StepInfo {
    fn from(r: &StepResult) -> Self {
        Self { reward: r.reward, error: r.error, terminated: r.terminated, invalid_action: r.invalid_action }
    }
}

impl From<&RStepResult> for StepInfo {
    fn from(r: &RStepResult) -> Self {
        Self { reward: r.reward, error: r.error, terminated: r.terminated, invalid_action: r.invalid_action }
    }
}

/// A robot's physics as the rollout sees it.
pub trait Model: Sync {
    type State: Copy + Send + Sync;
    /// Observation floats (the actor's input).
    fn obs_dim(&self) -> usize;
    /// Action floats (the actor's output).
    fn act_dim(&self) -> usize;
    /// Length of the differentiated state (`env::jacobian`).
    fn state_dim(&self) -> usize;
    /// The observation of `s` into `out` (`obs_dim` entries).
    fn observe(&self, s: &Self::State, out: &mut [f32]);
    /// `d obs / d x`, `obs_dim` x `state_dim` row-major (the same at every state: both
    /// observations are affine in the state).
    fn obs_jacobian(&self, s: &Self::State) -> Vec<f64>;
    /// One step, in place, without derivatives.
    fn step(&self, s: &mut Self::State, u: &[f64]) -> StepInfo;
    /// One step and its exact Jacobians.
    fn step_jacobian(&self, s: &Self::State, u: &[f64]) -> (Self::State, StepInfo, StepJacobian);
    /// One step and its Jacobians by central differences of half-width `h` (for comparison).
    fn step_jacobian_fd(&self, s: &Self::State, u: &[f64], h: f64) -> (Self::State, StepInfo, StepJacobian);
    /// [`Model::step_jacobian`] with the Jacobians written into `out`: `dx`, `du`, `rx`, `ru`
    /// one after the other, row-major (`state_dim (state_dim + act_dim + 1) + act_dim` values),
    /// so the rollout's hot loop allocates nothing where a model can avoid it.
    fn step_jacobian_into(&self, s: &Self::State, u: &[f64], out: &mut [f64]) -> (Self::State, StepInfo) {
        let (next, info, j) = self.step_jacobian(s, u);
        let (dx, rest) = out.split_at_mut(j.dx.len());
        let (du, rest) = rest.split_at_mut(j.du.len());
        let (rx, ru) = rest.split_at_mut(j.rx.len());
        dx.copy_from_slice(&j.dx);
        du.copy_from_slice(&j.du);
        rx.copy_from_slice(&j.rx);
        ru.copy_from_slice(&j.ru);
        (next, info)
    }
}

impl Model for Params {
    type State = EnvState;
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }
    fn act_dim(&self) -> usize {
        ACT_DIM
    }
    fn state_dim(&self) -> usize {
        STATE_DIM
    }
    fn observe(&self, s: &EnvState, out: &mut [f32]) {
        for (o, x) in out.iter_mut().zip(observation(s.p, s.v, s.a, s.target, self)) {
            *o = x as f32;
        }
    }
    fn obs_jacobian(&self, s: &EnvState) -> Vec<f64> {
        observation_jacobian(s, self).iter().flatten().copied().collect()
    }
    fn step(&self, s: &mut EnvState, u: &[f64]) -> StepInfo {
        StepInfo::from(&action::step(s, [u[0], u[1]], self))
    }
    fn step_jacobian(&self, s: &EnvState, u: &[f64]) -> (EnvState, StepInfo, StepJacobian) {
        let d = step_derivatives(s, [u[0], u[1]], self);
        (d.next, StepInfo::from(&d.result), (&d).into())
    }
    fn step_jacobian_fd(&self, s: &EnvState, u: &[f64], h: f64) -> (EnvState, StepInfo, StepJacobian) {
        let d = step_derivatives_fd(s, [u[0], u[1]], self, h);
        (d.next, StepInfo::from(&d.result), (&d).into())
    }
    fn step_jacobian_into(&self, s: &EnvState, u: &[f64], out: &mut [f64]) -> (EnvState, StepInfo) {
        let d = step_derivatives(s, [u[0], u[1]], self);
        let (ns, na) = (STATE_DIM, ACT_DIM);
        for (i, row) in d.dnext_dstate.iter().enumerate() {
            out[i * ns..(i + 1) * ns].copy_from_slice(row);
        }
        let du = ns * ns;
        for (i, row) in d.dnext_daction.iter().enumerate() {
            out[du + i * na..du + (i + 1) * na].copy_from_slice(row);
        }
        let rx = du + ns * na;
        out[rx..rx + ns].copy_from_slice(&d.dreward_dstate);
        out[rx + ns..rx + ns + na].copy_from_slice(&d.dreward_daction);
        (d.next, StepInfo::from(&d.result))
    }
}

impl Model for Robot {
    type State = RState;
    fn obs_dim(&self) -> usize {
        Robot::obs_dim(self)
    }
    fn act_dim(&self) -> usize {
        Robot::act_dim(self)
    }
    fn state_dim(&self) -> usize {
        robot_state_dim(self)
    }
    fn observe(&self, s: &RState, out: &mut [f32]) {
        let mut o = [0.0f64; 24];
        let n = Robot::obs_dim(self);
        robot::observation(s, self, &mut o[..n]);
        for (dst, x) in out.iter_mut().zip(&o[..n]) {
            *dst = *x as f32;
        }
    }
    fn obs_jacobian(&self, s: &RState) -> Vec<f64> {
        robot_observation_jacobian(s, self)
    }
    fn step(&self, s: &mut RState, u: &[f64]) -> StepInfo {
        StepInfo::from(&robot::step(s, u, self))
    }
    fn step_jacobian(&self, s: &RState, u: &[f64]) -> (RState, StepInfo, StepJacobian) {
        let d = robot_step_derivatives(s, u, self);
        (d.next, StepInfo::from(&d.result), d.jac)
    }
    fn step_jacobian_fd(&self, s: &RState, u: &[f64], h: f64) -> (RState, StepInfo, StepJacobian) {
        let d = robot_step_derivatives_fd(s, u, self, h);
        (d.next, StepInfo::from(&d.result), d.jac)
    }
}

/// A model whose step Jacobians are central differences of half-width `h` (the derivatives
/// APG used before they were exact): for `cspr bench apg` and the tests' comparisons.
pub struct CentralDifferences<'a, M: Model> {
    pub model: &'a M,
    pub h: f64,
}

impl<M: Model> Model for CentralDifferences<'_, M> {
    type State = M::State;
    fn obs_dim(&self) -> usize {
        self.model.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.model.act_dim()
    }
    fn state_dim(&self) -> usize {
        self.model.state_dim()
    }
    fn observe(&self, s: &M::State, out: &mut [f32]) {
        self.model.observe(s, out)
    }
    fn obs_jacobian(&self, s: &M::State) -> Vec<f64> {
        self.model.obs_jacobian(s)
    }
    fn step(&self, s: &mut M::State, u: &[f64]) -> StepInfo {
        self.model.step(s, u)
    }
    fn step_jacobian(&self, s: &M::State, u: &[f64]) -> (M::State, StepInfo, StepJacobian) {
        self.model.step_jacobian_fd(s, u, self.h)
    }
    fn step_jacobian_fd(&self, s: &M::State, u: &[f64], h: f64) -> (M::State, StepInfo, StepJacobian) {
        self.model.step_jacobian_fd(s, u, h)
    }
}
