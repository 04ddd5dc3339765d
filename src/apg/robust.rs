//! The robot the controller does not know (`[randomize]`) as an APG model: the rollout runs,
//! and differentiates, the closed loop the `cpu` env steps (`env/cpu_robot.rs`): the policy's
//! residual and the PD inside it work from the MEASURED state and the nominal robot, the
//! actuators (delay, lag, rate limit, gain, offset, limits) turn that command into the applied
//! tensions, the TRUE robot of the pair (drawn at the rollout's start) moves the true state,
//! and the sensors (noise, differenced and filtered velocity, delay) measure it for the next
//! step. Reward and error are the true state's.
//!
//! One source of truth: every equation is `env/perturb.rs`'s (`begin`, `command_from_actions`,
//! `close_loop`, `seen`, `view`), generic over the scalar and over the delay lines' storage;
//! this file holds the state (fixed arrays, so it is `Copy`), its layout as a vector, and the
//! seeding of dual numbers. A rollout start is an env reset: the same `robot::reset_state`,
//! the same `perturb::begin` with the stream `perturb::stream_seed(randomize.seed, seed)`, the
//! same (env, episode) indices.
//!
//! The differentiated state (`x`, [`Robust::state_vector`]), `ns` floats:
//! `[p, v, a, t_prev | y | queue | p_prev, v_filt | ring]`: the true state as `env::jacobian`
//! lays it out (t_prev: the applied tensions of the step before, the rate penalty's), the
//! motors' tensions before gain and offset, the commands in flight oldest first, the sensor's
//! last measured position and filtered velocity, and the readings in the observation delay
//! line oldest (the one the controller sees) first, `[p, v, a]` each. Laid out from each
//! line's head, so the reading observed is always at the same place and the observation stays
//! affine in `x` with one Jacobian for every state (what `rollout_gradient` assumes).
//!
//! Not differentiated: the pair's true robot (drawn, then fixed: a constant of the step), the
//! noise (exogenous: a constant added, derivative 0), the target and the step counter. The
//! kinks are the env's clamps, each differentiated on the branch its value takes
//! (`perturb::actuate`, `env::jacobian`).
use anyhow::{bail, Result};
use nalgebra::Vector3;

use super::model::{Model, StepInfo};
use crate::config::{RandomizeConfig, APG_MAX_DELAY_STEPS};
use crate::env::allocation::{Dual, Real, MAX_M};
use crate::env::jacobian::{robot_observation_jacobian, Forward, StepJacobian};
use crate::env::perturb::{self, Actuator, ActuatorModel, Plant, Reading, Sensor};
use crate::env::robot::{self, RState, RStepResult, Robot, Tensions, V3};

/// The longest actuator or observation delay the model's fixed delay lines hold (steps).
pub const MAX_DELAY: usize = APG_MAX_DELAY_STEPS as usize;

/// The commands in flight (the first `actuator_delay_steps` used).
pub type Queue<T> = [Tensions<T>; MAX_DELAY];
/// The observation delay line (the first `observation_delay_steps + 1` used).
pub type Ring<T> = [Reading<T>; MAX_DELAY + 1];

/// A rollout pair's augmented state: the true robot's, its actuators' and sensors', its true
/// robot, and where its noise comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustState<T = f64> {
    /// The true state (reward and error are its).
    pub s: RState<T>,
    pub act: Actuator<T, Queue<T>>,
    pub sn: Sensor<T, Ring<T>>,
    /// The pair's true robot this episode.
    pub plant: Plant,
    /// The noise's stream (`perturb::stream_seed`) and the pair's environment index.
    pub stream: u64,
    pub env: u32,
}

/// The nominal robot the controller knows, and `[randomize]`'s true robots, actuators and
/// sensors.
#[derive(Debug, Clone)]
pub struct Robust {
    pub robot: Robot,
    pub cfg: RandomizeConfig,
    pub model: ActuatorModel,
}

/// Where each part of the augmented state sits in `x`.
#[derive(Debug, Clone, Copy)]
struct Layout {
    d: usize,
    m: usize,
    /// Commands in flight, readings in the delay line.
    nq: usize,
    nr: usize,
    y: usize,
    queue: usize,
    p_prev: usize,
    v_filt: usize,
    ring: usize,
    len: usize,
}

/// Component `i < d` of `v`, the rest as they are.
fn part<T: Real>(x: &[T], at: usize, d: usize, orig: &V3) -> Vector3<T> {
    let mut v = orig.map(T::cst);
    for i in 0..d {
        v[i] = x[at + i];
    }
    v
}

impl Robust {
    /// The model of `robot` under `cfg`; delays beyond the fixed delay lines are refused.
    pub fn new(robot: Robot, cfg: &RandomizeConfig) -> Result<Self> {
        for (field, k) in [("actuator_delay_steps", cfg.actuator_delay_steps), ("observation_delay_steps", cfg.observation_delay_steps)] {
            if k > APG_MAX_DELAY_STEPS {
                bail!("`randomize.{field}` = {k}: APG's model of the perturbed robot holds delays of at most {APG_MAX_DELAY_STEPS} steps");
            }
        }
        Ok(Self { model: ActuatorModel::new(cfg, robot.base.dt), robot, cfg: cfg.clone() })
    }

    fn layout(&self) -> Layout {
        let (d, m) = (self.robot.dim, self.robot.cables);
        let (nq, nr) = (self.model.delay_steps, self.cfg.observation_delay_steps as usize + 1);
        let y = 3 * d + m;
        let queue = y + m;
        let p_prev = queue + nq * m;
        let v_filt = p_prev + d;
        let ring = v_filt + d;
        Layout { d, m, nq, nr, y, queue, p_prev, v_filt, ring, len: ring + nr * 3 * d }
    }

    /// Pair `env`'s start of `episode` (`seed`: `train.seed`): the env's reset of that
    /// environment and episode, bit for bit.
    pub fn begin(&self, seed: u64, env: u32, episode: u32) -> RobustState {
        self.begin_at(robot::reset_state(seed, env, episode, &self.robot), seed, env)
    }

    /// The start from the state `s` just reset (its pair, its episode), as the env's
    /// `begin_plant` makes it.
    pub fn begin_at(&self, s: RState, seed: u64, env: u32) -> RobustState {
        let stream = perturb::stream_seed(self.cfg.seed, seed);
        let (plant, a, sn) = perturb::begin(&self.cfg, &self.model, &self.robot, &s, stream, env);
        let mut queue = [[0.0; MAX_M]; MAX_DELAY];
        queue[..a.queue.len()].copy_from_slice(&a.queue);
        let mut ring = [sn.ring[0]; MAX_DELAY + 1];
        ring[..sn.ring.len()].copy_from_slice(&sn.ring);
        RobustState {
            s,
            act: Actuator { queue, head: a.head, y: a.y },
            sn: Sensor { ring, head: sn.head, p_prev: sn.p_prev, v_filt: sn.v_filt },
            plant,
            stream,
            env,
        }
    }

    /// What the controller sees of `st`: the true state's reference with the reading's p, v, a.
    pub fn seen(&self, st: &RobustState) -> RState {
        perturb::view(&st.s, &perturb::seen(&st.sn))
    }

    /// One step of the closed loop in any scalar: `cpu_robot.rs`'s `perturbed_step` for
    /// normalized actions `u`, on a point target.
    fn step_in<T: Real>(&self, st: &mut RobustState<T>, u: &[T]) -> RStepResult<T> {
        let r = &self.robot;
        let seen = perturb::view(&st.s, &perturb::seen(&st.sn));
        let (t_cmd, infeasible, bad) = perturb::command_from_actions(&u[..r.act_dim()], &seen, r);
        let plant = st.plant;
        let (stream, env) = (st.stream, st.env);
        let mut res = perturb::close_loop(&mut st.act, &mut st.sn, &mut st.s, &t_cmd, (&self.model, &plant, &self.cfg), r, (stream, env), &mut |_| {});
        res.infeasible = infeasible;
        res.invalid_action = bad;
        res
    }

    /// `x` of `st` (any scalar), each delay line from its head.
    fn flatten<T: Real>(&self, st: &RobustState<T>) -> Vec<T> {
        let l = self.layout();
        let (d, m) = (l.d, l.m);
        let mut x = Vec::with_capacity(l.len + 1);
        for v in [&st.s.p, &st.s.v, &st.s.a] {
            x.extend_from_slice(&v.as_slice()[..d]);
        }
        x.extend_from_slice(&st.s.t_prev[..m]);
        x.extend_from_slice(&st.act.y[..m]);
        for k in 0..l.nq {
            x.extend_from_slice(&st.act.queue[(st.act.head + k) % l.nq][..m]);
        }
        x.extend_from_slice(&st.sn.p_prev.as_slice()[..d]);
        x.extend_from_slice(&st.sn.v_filt.as_slice()[..d]);
        for k in 0..l.nr {
            let rd = &st.sn.ring[(st.sn.head + k) % l.nr];
            for v in [&rd.p, &rd.v, &rd.a] {
                x.extend_from_slice(&v.as_slice()[..d]);
            }
        }
        x
    }

    /// The augmented state's vector `x` (`state_dim` floats).
    pub fn state_vector(&self, st: &RobustState) -> Vec<f64> {
        self.flatten(st)
    }

    /// `st` with its vector replaced by `x` (any scalar: dual numbers seeded on it), each
    /// delay line laid from index 0; what `x` does not hold is `st`'s, constant.
    fn lift<T: Real>(&self, st: &RobustState, x: &[T]) -> RobustState<T> {
        let l = self.layout();
        let (d, m) = (l.d, l.m);
        let c = |v: &V3| v.map(T::cst);
        let tens = |at: usize, orig: &Tensions| -> Tensions<T> { std::array::from_fn(|j| if j < m { x[at + j] } else { T::cst(orig[j]) }) };
        let s = &st.s;
        let ts = RState {
            p: part(x, 0, d, &s.p),
            v: part(x, d, d, &s.v),
            a: part(x, 2 * d, d, &s.a),
            target: c(&s.target),
            target_v: c(&s.target_v),
            target_a: c(&s.target_a),
            start: c(&s.start),
            t_prev: tens(3 * d, &s.t_prev),
            step: s.step,
            episode: s.episode,
        };
        let mut queue = [[T::zero(); MAX_M]; MAX_DELAY];
        for (k, q) in queue.iter_mut().enumerate().take(l.nq) {
            *q = tens(l.queue + k * m, &st.act.queue[(st.act.head + k) % l.nq]);
        }
        let reading = |k: usize| {
            let o = &st.sn.ring[(st.sn.head + k) % l.nr];
            let at = l.ring + 3 * d * k;
            Reading { p: part(x, at, d, &o.p), v: part(x, at + d, d, &o.v), a: part(x, at + 2 * d, d, &o.a) }
        };
        let first = reading(0);
        let mut ring = [first; MAX_DELAY + 1];
        for (k, rd) in ring.iter_mut().enumerate().take(l.nr) {
            *rd = reading(k);
        }
        RobustState {
            s: ts,
            act: Actuator { queue, head: 0, y: tens(l.y, &st.act.y) },
            sn: Sensor { ring, head: 0, p_prev: part(x, l.p_prev, d, &st.sn.p_prev), v_filt: part(x, l.v_filt, d, &st.sn.v_filt) },
            plant: st.plant,
            stream: st.stream,
            env: st.env,
        }
    }

    /// The step's Jacobians with dual numbers D (WIDTH >= state_dim + act_dim): every entry of
    /// `x` and every action seeded.
    fn jacobian_dual<D: Forward>(&self, st: &RobustState, u: &[f64]) -> StepJacobian {
        let (ns, na) = (self.layout().len, self.robot.act_dim());
        assert!(ns + na <= D::WIDTH, "dual numbers of {} lanes for {} inputs", D::WIDTH, ns + na);
        let x: Vec<D> = self.flatten(st).iter().enumerate().map(|(k, v)| D::variable(*v, k)).collect();
        let ud: Vec<D> = (0..na).map(|j| D::variable(u[j], ns + j)).collect();
        let mut sd = self.lift(st, &x);
        let res = self.step_in(&mut sd, &ud);
        let mut out = self.flatten(&sd);
        out.push(res.reward);
        let mut jac = StepJacobian::zeros(ns, na);
        for (i, o) in out.iter().enumerate() {
            let (xrow, urow) = if i < ns { (&mut jac.dx[i * ns..(i + 1) * ns], &mut jac.du[i * na..(i + 1) * na]) } else { (&mut jac.rx[..], &mut jac.ru[..]) };
            for (k, v) in xrow.iter_mut().enumerate() {
                *v = o.partial(k);
            }
            for (j, v) in urow.iter_mut().enumerate() {
                *v = o.partial(ns + j);
            }
        }
        jac
    }
}

impl Model for Robust {
    type State = RobustState;
    fn obs_dim(&self) -> usize {
        self.robot.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.robot.act_dim()
    }
    fn state_dim(&self) -> usize {
        self.layout().len
    }
    /// The observation of the measured state, as the env's.
    fn observe(&self, st: &RobustState, out: &mut [f32]) {
        Model::observe(&self.robot, &self.seen(st), out)
    }
    /// The nominal observation's Jacobian in the seen reading's columns (`x`'s ring, first).
    fn obs_jacobian(&self, st: &RobustState) -> Vec<f64> {
        let l = self.layout();
        let (no, ns, nr) = (self.robot.obs_dim(), l.len, 3 * l.d + l.m);
        let inner = robot_observation_jacobian(&self.seen(st), &self.robot);
        let mut jac = vec![0.0; no * ns];
        for i in 0..no {
            jac[i * ns + l.ring..i * ns + l.ring + 3 * l.d].copy_from_slice(&inner[i * nr..i * nr + 3 * l.d]);
        }
        jac
    }
    fn step(&self, st: &mut RobustState, u: &[f64]) -> StepInfo {
        StepInfo::from(&self.step_in(st, u))
    }
    /// The exact Jacobians (dual numbers of the smallest width of 16, 24, 32, 64, 128 holding
    /// `state_dim + act_dim` inputs); the next state and the result are the f64 step's.
    fn step_jacobian(&self, st: &RobustState, u: &[f64]) -> (RobustState, StepInfo, StepJacobian) {
        let jac = match self.layout().len + self.robot.act_dim() {
            0..=16 => self.jacobian_dual::<Dual<16>>(st, u),
            17..=24 => self.jacobian_dual::<Dual<24>>(st, u),
            25..=32 => self.jacobian_dual::<Dual<32>>(st, u),
            33..=64 => self.jacobian_dual::<Dual<64>>(st, u),
            _ => self.jacobian_dual::<Dual<128>>(st, u),
        };
        let mut next = *st;
        let info = self.step(&mut next, u);
        (next, info, jac)
    }
    fn step_jacobian_fd(&self, st: &RobustState, u: &[f64], h: f64) -> (RobustState, StepInfo, StepJacobian) {
        let (ns, na) = (self.layout().len, self.robot.act_dim());
        let run = |x: &[f64], u: &[f64]| -> Vec<f64> {
            let mut s = self.lift(st, x);
            let res = self.step_in(&mut s, u);
            let mut out = self.flatten(&s);
            out.push(res.reward);
            out
        };
        let x0 = self.flatten(st);
        let mut jac = StepJacobian::zeros(ns, na);
        let inv = 0.5 / h;
        for k in 0..ns + na {
            let (mut xl, mut xh, mut ul, mut uh) = (x0.clone(), x0.clone(), u[..na].to_vec(), u[..na].to_vec());
            if k < ns {
                xl[k] -= h;
                xh[k] += h;
            } else {
                ul[k - ns] -= h;
                uh[k - ns] += h;
            }
            let (fl, fh) = (run(&xl, &ul), run(&xh, &uh));
            for i in 0..=ns {
                let g = (fh[i] - fl[i]) * inv;
                match (i < ns, k < ns) {
                    (true, true) => jac.dx[i * ns + k] = g,
                    (true, false) => jac.du[i * na + k - ns] = g,
                    (false, true) => jac.rx[k] = g,
                    (false, false) => jac.ru[k - ns] = g,
                }
            }
        }
        let mut next = *st;
        let info = self.step(&mut next, u);
        (next, info, jac)
    }
}
