//! The `cpu` backend for any point-mass robot (`env/robot.rs`): N environments of d dimensions
//! and m cables. The paper's robot keeps `CpuEnv` (its exact 2x2 path); `make_env` picks.
use super::allocation::MAX_M;
use super::robot::{self, RState, Robot, V3};
use super::{BatchedEnv, EnvSnapshot, Input, StepOutput};
use super::{FLAG_INFEASIBLE, FLAG_INVALID_ACTION, FLAG_TERMINATED, FLAG_TRUNCATED};
use crate::config::{Config, ControlConfig};
use anyhow::{bail, Result};

pub struct RobotEnv {
    r: Robot,
    seed: u64,
    states: Vec<RState>,
    out: StepOutput,
    record_tension: bool,
    /// Steps whose commanded force no tension set in the limits could give, since construction.
    infeasible_steps: u64,
}

/// Floats per environment in a snapshot: p, v, a, target, target_v, start (3 each), t_prev (8).
const SNAP_FLOATS: usize = 18 + MAX_M;

impl RobotEnv {
    pub fn new(cfg: &Config, num_envs: usize) -> Result<Self> {
        if num_envs == 0 || num_envs > u32::MAX as usize {
            bail!("num_envs must be in 1..=2^32-1, got {num_envs}");
        }
        let r = Robot::from_config(cfg)?;
        let mut out = StepOutput::zeroed(num_envs);
        out.obs = vec![0.0; num_envs * r.obs_dim()];
        out.final_obs = vec![0.0; num_envs * r.obs_dim()];
        let states = (0..num_envs as u32).map(|i| robot::reset_state(0, i, 0, &r)).collect();
        Ok(Self { r, seed: 0, states, out, record_tension: false, infeasible_steps: 0 })
    }

    pub fn robot(&self) -> &Robot {
        &self.r
    }

    pub fn states(&self) -> &[RState] {
        &self.states
    }

    pub fn infeasible_steps(&self) -> u64 {
        self.infeasible_steps
    }

    fn all_obs(&self) -> Vec<f32> {
        let od = self.r.obs_dim();
        let mut row = [0.0f64; 12];
        let mut out = Vec::with_capacity(self.states.len() * od);
        for s in &self.states {
            robot::observation(s, &self.r, &mut row[..od]);
            out.extend(row[..od].iter().map(|x| *x as f32));
        }
        out
    }

    /// One step of every environment, each from its own tensions or actions (`per_env`).
    fn step_with(&mut self, mut per_env: impl FnMut(usize, &mut RState, &Robot) -> robot::RStepResult) -> Result<&StepOutput> {
        let n = self.states.len();
        let (od, m) = (self.r.obs_dim(), self.r.cables);
        if self.record_tension {
            self.out.tension.resize(n * m, 0.0);
        }
        let r = self.r;
        let mut row = [0.0f64; 12];
        for i in 0..n {
            let s = &mut self.states[i];
            let res = per_env(i, s, &r);
            let mut flags = 0;
            if res.terminated {
                flags |= FLAG_TERMINATED;
            }
            if res.truncated {
                flags |= FLAG_TRUNCATED;
            }
            if res.invalid_action {
                flags |= FLAG_INVALID_ACTION;
            }
            if res.infeasible {
                flags |= FLAG_INFEASIBLE;
                self.infeasible_steps += 1;
            }
            self.out.reward[i] = res.reward as f32;
            self.out.error[i] = res.error as f32;
            self.out.flags[i] = flags;
            if self.record_tension {
                for j in 0..m {
                    self.out.tension[m * i + j] = res.tension[j] as f32;
                }
            }
            if res.terminated || res.truncated {
                robot::observation(s, &r, &mut row[..od]);
                for k in 0..od {
                    self.out.final_obs[i * od + k] = row[k] as f32;
                }
                *s = robot::reset_state(self.seed, i as u32, s.episode + 1, &r);
            }
            robot::observation(s, &r, &mut row[..od]);
            for k in 0..od {
                self.out.obs[i * od + k] = row[k] as f32;
            }
        }
        Ok(&self.out)
    }
}

impl BatchedEnv for RobotEnv {
    fn num_envs(&self) -> usize {
        self.states.len()
    }

    fn describe(&self) -> String {
        format!("cpu (f64 reference, {}-D, {} cables)", self.r.dim, self.r.cables)
    }

    fn dim(&self) -> usize {
        self.r.dim
    }

    fn obs_dim(&self) -> usize {
        self.r.obs_dim()
    }

    fn act_dim(&self) -> usize {
        self.r.act_dim()
    }

    fn tension_dim(&self) -> usize {
        self.r.cables
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f32>> {
        self.seed = seed;
        let r = self.r;
        for (i, s) in self.states.iter_mut().enumerate() {
            *s = robot::reset_state(seed, i as u32, 0, &r);
        }
        Ok(self.all_obs())
    }

    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> Result<Vec<f32>> {
        let lift = |v: &[[f64; 2]]| v.iter().map(|p| [p[0], p[1], 0.0]).collect::<Vec<_>>();
        self.reset_to3(&lift(starts), &lift(targets))
    }

    fn reset_to3(&mut self, starts: &[[f64; 3]], targets: &[[f64; 3]]) -> Result<Vec<f32>> {
        let n = self.states.len();
        if starts.len() != n || targets.len() != n {
            bail!("reset_to needs {n} starts and targets, got {} and {}", starts.len(), targets.len());
        }
        let r = self.r;
        for (i, s) in self.states.iter_mut().enumerate() {
            *s = robot::start_state(V3::from(starts[i]), V3::from(targets[i]), 0, &r);
        }
        Ok(self.all_obs())
    }

    fn step(&mut self, input: Input<'_>) -> Result<&StepOutput> {
        let n = self.states.len();
        let (data, is_tension) = match input {
            Input::Actions(a) => (a, false),
            Input::Tensions(t) => (t, true),
        };
        let w = if is_tension { self.r.cables } else { self.r.act_dim() };
        if data.len() != n * w {
            bail!("step needs {} inputs ({} envs x {}), got {}", n * w, n, w, data.len());
        }
        self.step_with(|i, s, r| {
            let mut raw = [0.0f64; MAX_M];
            for k in 0..w {
                raw[k] = data[w * i + k] as f64;
            }
            if is_tension {
                robot::step_tensions(s, &raw[..w], r)
            } else {
                robot::step(s, &raw[..w], r)
            }
        })
    }

    fn set_record_tension(&mut self, on: bool) {
        self.record_tension = on;
        if !on {
            self.out.tension.clear();
        }
    }

    fn snapshot(&mut self) -> Result<EnvSnapshot> {
        let mut snap = EnvSnapshot { seed: self.seed, ..Default::default() };
        for s in &self.states {
            for v in [s.p, s.v, s.a, s.target, s.target_v, s.start] {
                snap.state.extend_from_slice(v.as_slice());
            }
            snap.state.extend_from_slice(&s.t_prev);
            snap.step.push(s.step);
            snap.episode.push(s.episode);
        }
        Ok(snap)
    }

    fn restore(&mut self, snap: &EnvSnapshot) -> Result<()> {
        let n = self.states.len();
        if snap.state.len() != n * SNAP_FLOATS || snap.step.len() != n || snap.episode.len() != n {
            bail!("snapshot holds {} environments of {} floats, this env has {n} of {SNAP_FLOATS}", snap.step.len(), snap.state.len() / snap.step.len().max(1));
        }
        self.seed = snap.seed;
        for (i, s) in self.states.iter_mut().enumerate() {
            let x = &snap.state[i * SNAP_FLOATS..(i + 1) * SNAP_FLOATS];
            let v = |k: usize| V3::new(x[3 * k], x[3 * k + 1], x[3 * k + 2]);
            let mut t_prev = [0.0; MAX_M];
            t_prev.copy_from_slice(&x[18..]);
            *s = RState { p: v(0), v: v(1), a: v(2), target: v(3), target_v: v(4), start: v(5), t_prev, step: snap.step[i], episode: snap.episode[i] };
        }
        Ok(())
    }

    fn step_pd(&mut self, ctrl: &ControlConfig) -> Result<&StepOutput> {
        let ctrl = ctrl.clone();
        self.step_with(|_, s, r| {
            let al = robot::pd_tensions(s, r, &ctrl);
            let mut res = robot::advance(s, &al.t, r);
            res.infeasible = !al.feasible;
            res
        })
    }

    fn infeasible_steps(&self) -> u64 {
        self.infeasible_steps
    }
}
