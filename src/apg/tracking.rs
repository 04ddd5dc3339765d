//! A point-mass robot tracking a periodic path (circle, helix, figure-eight) as an APG model:
//! each rollout pair carries its own path (drawn from the config's family at reset), and every
//! step moves the reference to the next step's time on it. The reference depends on time only,
//! so the step's Jacobians treat it as a constant (`env::jacobian::robot_step_derivatives_on`):
//! the gradient is that of the tracking error of the path the pair was given.
//!
//! Timed splines (`path.file` CSV) and untimed waypoints are not models here: the first would
//! carry a knot vector in every state, the second switches its target on the state (a cursor
//! with no derivative); both train with SAC.
use super::model::{Model, StepInfo};
use crate::env::cpu_robot::begin_episode_path;
use crate::env::jacobian::{robot_observation_jacobian, robot_state_dim, robot_step_derivatives_fd_on, robot_step_derivatives_on, robot_step_on, StepJacobian};
use crate::env::reference::{Path, PathSpec, Periodic, RefPoint};
use crate::env::robot::{self, RState, Robot};

/// A rollout pair's state: the robot's, and the path it tracks this episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackState {
    pub s: RState,
    pub path: Periodic,
}

impl TrackState {
    /// Pair `env`'s start of `episode` on a path of `spec`'s family: the draws the batched
    /// environments make (`robot::reset_state`, then `begin_episode_path`). None where the
    /// family is not periodic.
    pub fn begin(spec: &PathSpec, seed: u64, env: u32, episode: u32, r: &Robot) -> Option<Self> {
        let mut s = robot::reset_state(seed, env, episode, r);
        match begin_episode_path(spec, seed, env, &mut s, r) {
            Path::Periodic(path) => Some(Self { s, path }),
            _ => None,
        }
    }
}

/// The robot of the config, tracking each pair's own path.
#[derive(Debug, Clone, Copy)]
pub struct Tracking {
    pub robot: Robot,
}

impl Model for Tracking {
    type State = TrackState;
    fn obs_dim(&self) -> usize {
        Model::obs_dim(&self.robot)
    }
    fn act_dim(&self) -> usize {
        Model::act_dim(&self.robot)
    }
    fn state_dim(&self) -> usize {
        robot_state_dim(&self.robot)
    }
    fn observe(&self, st: &TrackState, out: &mut [f32]) {
        Model::observe(&self.robot, &st.s, out)
    }
    fn obs_jacobian(&self, st: &TrackState) -> Vec<f64> {
        robot_observation_jacobian(&st.s, &self.robot)
    }
    fn step(&self, st: &mut TrackState, u: &[f64]) -> StepInfo {
        let path = st.path;
        let at = |t: f64| -> RefPoint { path.at(t) };
        StepInfo::from(&robot_step_on(&mut st.s, u, &self.robot, Some(&at)))
    }
    fn step_jacobian(&self, st: &TrackState, u: &[f64]) -> (TrackState, StepInfo, StepJacobian) {
        let at = |t: f64| -> RefPoint { st.path.at(t) };
        let d = robot_step_derivatives_on(&st.s, u, &self.robot, Some(&at));
        (TrackState { s: d.next, path: st.path }, StepInfo::from(&d.result), d.jac)
    }
    fn step_jacobian_fd(&self, st: &TrackState, u: &[f64], h: f64) -> (TrackState, StepInfo, StepJacobian) {
        let at = |t: f64| -> RefPoint { st.path.at(t) };
        let d = robot_step_derivatives_fd_on(&st.s, u, &self.robot, h, Some(&at));
        (TrackState { s: d.next, path: st.path }, StepInfo::from(&d.result), d.jac)
    }
}
