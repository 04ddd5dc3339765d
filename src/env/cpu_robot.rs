//! The `cpu` backend for any point-mass robot (`env/robot.rs`): N environments of d dimensions
//! and m cables. The paper's robot keeps `CpuEnv` (its exact 2x2 path); `make_env` picks.
//!
//! With `[randomize]` each environment also has a true robot, actuators and sensors
//! (`perturb.rs`): the controller (the policy's action, the `pd_*` actions' PD, `step_pd`)
//! works from the measured state and the nominal robot, the actuators turn its command into
//! the applied tensions, the true robot moves the true state, and the reward and error are the
//! true state's. Observations are the measured state's.
use super::allocation::MAX_M;
use super::perturb::{self, Actuator, ActuatorModel, Plant, Sensor};
use super::reference::{Cursor, Path, PathSpec};
use super::robot::{self, RState, Robot, V3};
use super::{BatchedEnv, EnvSnapshot, Input, StepOutput};
use super::step_flags;
use crate::config::{Config, ControlConfig, RandomizeConfig};
use anyhow::{bail, Result};

pub struct RobotEnv {
    r: Robot,
    seed: u64,
    states: Vec<RState>,
    out: StepOutput,
    record_tension: bool,
    /// Steps whose commanded force no tension set in the limits could give, since construction.
    infeasible_steps: u64,
    /// The path family (`task.reference` != point), each environment's path this episode and
    /// its waypoint cursor.
    spec: Option<PathSpec>,
    paths: Vec<Path>,
    cursors: Vec<Cursor>,
    /// Each episode's target draw: the centre a drawn path is built around.
    drawn: Vec<V3>,
    /// `[randomize]`: the true robots, actuators and sensors.
    perturb: Option<Perturbed>,
}

/// Each environment's robot apart from the nominal model (`[randomize]`, `perturb.rs`).
struct Perturbed {
    cfg: RandomizeConfig,
    model: ActuatorModel,
    plants: Vec<Plant>,
    actuators: Vec<Actuator>,
    sensors: Vec<Sensor>,
    /// The controller's last command (its model's acceleration in the next reading).
    t_cmd: Vec<robot::Tensions>,
}

impl Perturbed {
    /// Floats per environment in a snapshot: t_cmd, the motors' y, the delay line and its
    /// head; the sensor's head, last position, filtered velocity and delay line (9 a reading).
    fn snap_floats(&self) -> usize {
        2 * MAX_M + 1 + self.model.delay_steps * MAX_M + 1 + 6 + 9 * (self.cfg.observation_delay_steps as usize + 1)
    }

    /// Environment i's actuator and sensor state, `snap_floats` of them (the plant is redrawn).
    fn write(&self, i: usize, out: &mut Vec<f64>) {
        let (a, sn) = (&self.actuators[i], &self.sensors[i]);
        out.extend_from_slice(&self.t_cmd[i]);
        out.extend_from_slice(&a.y);
        out.push(a.head as f64);
        for t in &a.queue {
            out.extend_from_slice(t);
        }
        out.push(sn.head as f64);
        out.extend_from_slice(sn.p_prev.as_slice());
        out.extend_from_slice(sn.v_filt.as_slice());
        for rd in &sn.ring {
            for v in [rd.p, rd.v, rd.a] {
                out.extend_from_slice(v.as_slice());
            }
        }
    }

    /// The inverse of `write`.
    fn read(&mut self, i: usize, x: &[f64]) {
        let v = |k: usize| V3::new(x[k], x[k + 1], x[k + 2]);
        let tens = |k: usize| {
            let mut t = [0.0; MAX_M];
            t.copy_from_slice(&x[k..k + MAX_M]);
            t
        };
        self.t_cmd[i] = tens(0);
        let a = &mut self.actuators[i];
        a.y = tens(MAX_M);
        a.head = x[2 * MAX_M] as usize;
        let mut k = 2 * MAX_M + 1;
        for q in a.queue.iter_mut() {
            *q = tens(k);
            k += MAX_M;
        }
        let sn = &mut self.sensors[i];
        sn.head = x[k] as usize;
        sn.p_prev = v(k + 1);
        sn.v_filt = v(k + 4);
        k += 7;
        for rd in sn.ring.iter_mut() {
            *rd = perturb::Reading { p: v(k), v: v(k + 3), a: v(k + 6) };
            k += 9;
        }
    }
}

/// How a step's tensions are chosen.
#[derive(Clone, Copy)]
enum Drive<'a> {
    /// Normalized actions, `w` per environment.
    Actions(&'a [f32], usize),
    /// Tensions in newtons, `w` per environment.
    Tensions(&'a [f32], usize),
    /// The computed-tension PD of `[control]`.
    Pd(&'a ControlConfig),
}

/// The raw inputs of environment i.
fn inputs(data: &[f32], w: usize, i: usize) -> [f64; MAX_M] {
    let mut raw = [0.0f64; MAX_M];
    for k in 0..w {
        raw[k] = data[w * i + k] as f64;
    }
    raw
}

/// Move the state's reference to its step's time on the path (waypoints: the cursor's point).
fn set_reference(s: &mut RState, path: &Path, cur: &Cursor, dt: f64) {
    let q = path.at(s.step as f64 * dt, cur);
    s.target = q.p;
    s.target_v = q.v;
    s.target_a = q.a;
}

/// The path of an episode that `s` (just reset) begins, drawn around its target by the family
/// of `spec`: the state moved onto the path at rest (`path.start_on_path`) and its reference set
/// to step 0's. One home for every learner that starts episodes on paths (this env, APG).
pub fn begin_episode_path(spec: &PathSpec, seed: u64, env: u32, s: &mut RState, r: &Robot) -> Path {
    let path = spec.episode_path(seed, env, s.episode, s.target);
    let start = Cursor::default();
    if spec.cfg.start_on_path {
        let p0 = path.at(0.0, &start).p;
        *s = robot::start_state(p0, p0, s.episode, r);
    }
    set_reference(s, &path, &start, r.base.dt);
    path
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
        let spec = PathSpec::from_config(cfg).map_err(anyhow::Error::msg)?;
        let states = (0..num_envs as u32).map(|i| robot::reset_state(0, i, 0, &r)).collect();
        let perturb = cfg.randomize.as_ref().map(|c| {
            let model = ActuatorModel::new(c, r.base.dt);
            Perturbed {
                cfg: c.clone(),
                model,
                plants: Vec::new(),
                actuators: vec![Actuator::new(&model); num_envs],
                sensors: Vec::new(),
                t_cmd: vec![[0.0; MAX_M]; num_envs],
            }
        });
        let mut env = Self { r, seed: 0, states, out, record_tension: false, infeasible_steps: 0, spec, paths: Vec::new(), cursors: vec![Cursor::default(); num_envs], drawn: vec![V3::zeros(); num_envs], perturb };
        for i in 0..num_envs {
            env.begin_episode(i);
        }
        Ok(env)
    }

    /// Each environment's path this episode (empty for a point target).
    pub fn paths(&self) -> &[Path] {
        &self.paths
    }

    pub fn cursors(&self) -> &[Cursor] {
        &self.cursors
    }

    /// After environment i's state was reset: its path and its true robot for the episode.
    fn begin_episode(&mut self, i: usize) {
        self.begin_path(i);
        self.begin_plant(i);
    }

    /// `[randomize]`: environment i's true robot drawn for its episode, its actuators at rest,
    /// its sensor's first reading.
    fn begin_plant(&mut self, i: usize) {
        let Some(p) = &mut self.perturb else { return };
        let seed = perturb::stream_seed(p.cfg.seed, self.seed);
        let (plant, actuator, sensor) = perturb::begin(&p.cfg, &p.model, &self.r, &self.states[i], seed, i as u32);
        p.actuators[i] = actuator;
        p.t_cmd[i] = [0.0; MAX_M];
        if p.plants.len() <= i {
            p.plants.resize(i + 1, plant);
            p.sensors.resize(i + 1, sensor);
        } else {
            p.plants[i] = plant;
            p.sensors[i] = sensor;
        }
    }

    /// What environment i's controller sees: the true state, or its measured view.
    fn view(&self, i: usize) -> RState {
        match &self.perturb {
            Some(p) => perturb::view(&self.states[i], &perturb::seen(&p.sensors[i])),
            None => self.states[i],
        }
    }

    /// Environment i's true robot this episode (the nominal one without `[randomize]`).
    pub fn true_robot(&self, i: usize) -> Robot {
        self.perturb.as_ref().map_or(self.r, |p| p.plants[i].robot)
    }

    /// Its path for the episode (drawn around the episode's target), the start on the path
    /// (`path.start_on_path`), the reference at step 0.
    fn begin_path(&mut self, i: usize) {
        let Some(spec) = &self.spec else { return };
        let s = &mut self.states[i];
        self.drawn[i] = s.target;
        self.cursors[i] = Cursor::default();
        let path = begin_episode_path(spec, self.seed, i as u32, s, &self.r);
        if self.paths.len() <= i {
            self.paths.resize(i + 1, path);
        } else {
            self.paths[i] = path;
        }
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
        let mut row = [0.0f64; 15];
        let mut out = Vec::with_capacity(self.states.len() * od);
        for i in 0..self.states.len() {
            robot::observation(&self.view(i), &self.r, &mut row[..od]);
            out.extend(row[..od].iter().map(|x| *x as f32));
        }
        out
    }

    /// One step of every environment, each from its own tensions or actions (`per_env`).
    fn step_with(&mut self, drive: Drive<'_>) -> Result<&StepOutput> {
        let n = self.states.len();
        let (od, m) = (self.r.obs_dim(), self.r.cables);
        if self.record_tension {
            self.out.tension.resize(n * m, 0.0);
        }
        let (r, seed) = (self.r, self.seed);
        let mut row = [0.0f64; 15];
        for i in 0..n {
            let s = &mut self.states[i];
            let mut pert = self.perturb.as_mut();
            let mut one = |s: &mut RState, next: &mut dyn FnMut(&mut RState)| match pert.as_deref_mut() {
                None => nominal_step(drive, i, s, &r, next),
                Some(p) => perturbed_step(p, seed, drive, i, s, &r, next),
            };
            let res = match self.paths.get(i) {
                Some(path) => {
                    let cur = &mut self.cursors[i];
                    one(s, &mut |s: &mut RState| {
                        path.advance_cursor(s.p, cur);
                        set_reference(s, path, cur, r.base.dt);
                    })
                }
                None => one(s, &mut |_| {}),
            };
            let flags = step_flags(res.terminated, res.truncated, res.invalid_action, res.infeasible);
            self.infeasible_steps += res.infeasible as u64;
            self.out.reward[i] = res.reward as f32;
            self.out.error[i] = res.error as f32;
            self.out.flags[i] = flags;
            if self.record_tension {
                for j in 0..m {
                    self.out.tension[m * i + j] = res.tension[j] as f32;
                }
            }
            if res.terminated || res.truncated {
                robot::observation(&self.view(i), &r, &mut row[..od]);
                for k in 0..od {
                    self.out.final_obs[i * od + k] = row[k] as f32;
                }
                let s = &mut self.states[i];
                *s = robot::reset_state(self.seed, i as u32, s.episode + 1, &r);
                self.begin_episode(i);
            }
            robot::observation(&self.view(i), &r, &mut row[..od]);
            for k in 0..od {
                self.out.obs[i * od + k] = row[k] as f32;
            }
        }
        Ok(&self.out)
    }
}

/// One step of environment i on the nominal robot (no `[randomize]`): the controller sees the
/// true state.
fn nominal_step(drive: Drive<'_>, i: usize, s: &mut RState, r: &Robot, next: &mut dyn FnMut(&mut RState)) -> robot::RStepResult {
    match drive {
        Drive::Actions(data, w) => robot::step_with(s, &inputs(data, w, i)[..w], r, next),
        Drive::Tensions(data, w) => robot::step_tensions_with(s, &inputs(data, w, i)[..w], r, next),
        Drive::Pd(ctrl) => {
            let al = robot::pd_tensions(s, r, ctrl);
            let mut res = robot::advance_with(s, &al.t, r, next);
            res.infeasible = !al.feasible;
            res
        }
    }
}

/// One step of environment i under `[randomize]`: the command from the measured view and the
/// nominal robot `r`, through the actuators, applied to the true robot; then the sensor reads
/// the true state it reached.
fn perturbed_step(p: &mut Perturbed, reset_seed: u64, drive: Drive<'_>, i: usize, s: &mut RState, r: &Robot, next: &mut dyn FnMut(&mut RState)) -> robot::RStepResult {
    let seen = perturb::view(s, &perturb::seen(&p.sensors[i]));
    let (t_cmd, infeasible, bad) = match drive {
        Drive::Actions(data, w) => perturb::command_from_actions(&inputs(data, w, i)[..w], &seen, r),
        Drive::Tensions(data, w) => {
            let (t, bad) = perturb::command_from_tensions(&inputs(data, w, i)[..w], r);
            (t, false, bad)
        }
        Drive::Pd(ctrl) => {
            let al = robot::pd_tensions(&seen, r, ctrl);
            (al.t, !al.feasible, false)
        }
    };
    let seed = perturb::stream_seed(p.cfg.seed, reset_seed);
    let mut res = perturb::close_loop(&mut p.actuators[i], &mut p.sensors[i], s, &t_cmd, (&p.model, &p.plants[i], &p.cfg), r, (seed, i as u32), next);
    res.infeasible = infeasible;
    res.invalid_action = bad;
    p.t_cmd[i] = t_cmd;
    res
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
        for i in 0..self.states.len() {
            self.begin_episode(i);
        }
        Ok(self.all_obs())
    }

    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> Result<Vec<f32>> {
        self.reset_to3(&crate::env::lift_planar(starts), &crate::env::lift_planar(targets))
    }

    fn reset_to3(&mut self, starts: &[[f64; 3]], targets: &[[f64; 3]]) -> Result<Vec<f32>> {
        let n = self.states.len();
        crate::env::check_reset_pairs(n, starts.len(), targets.len())?;
        let r = self.r;
        for (i, s) in self.states.iter_mut().enumerate() {
            *s = robot::start_state(V3::from(starts[i]), V3::from(targets[i]), 0, &r);
        }
        for i in 0..n {
            self.begin_episode(i);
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
        self.step_with(if is_tension { Drive::Tensions(data, w) } else { Drive::Actions(data, w) })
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
            if self.spec.is_some() {
                let (c, t) = (self.cursors[snap.step.len()], self.drawn[snap.step.len()]);
                snap.state.extend_from_slice(&[c.index as f64, c.held as f64, t[0], t[1], t[2]]);
            }
            if let Some(p) = &self.perturb {
                p.write(snap.step.len(), &mut snap.state);
            }
            snap.step.push(s.step);
            snap.episode.push(s.episode);
        }
        Ok(snap)
    }

    fn restore(&mut self, snap: &EnvSnapshot) -> Result<()> {
        let n = self.states.len();
        // A path's environments carry their waypoint cursor and the target drawn for the episode.
        // `[randomize]`: then each environment's actuator and sensor state.
        let w_path = SNAP_FLOATS + 5 * self.spec.is_some() as usize;
        let w = w_path + self.perturb.as_ref().map_or(0, |p| p.snap_floats());
        if snap.state.len() != n * w || snap.step.len() != n || snap.episode.len() != n {
            bail!("snapshot holds {} environments of {} floats, this env has {n} of {w}", snap.step.len(), snap.state.len() / snap.step.len().max(1));
        }
        self.seed = snap.seed;
        for (i, s) in self.states.iter_mut().enumerate() {
            let x = &snap.state[i * w..(i + 1) * w];
            let v = |k: usize| V3::new(x[3 * k], x[3 * k + 1], x[3 * k + 2]);
            let mut t_prev = [0.0; MAX_M];
            t_prev.copy_from_slice(&x[18..SNAP_FLOATS]);
            *s = RState { p: v(0), v: v(1), a: v(2), target: v(3), target_v: v(4), target_a: V3::zeros(), start: v(5), t_prev, step: snap.step[i], episode: snap.episode[i] };
            if w_path > SNAP_FLOATS {
                self.cursors[i] = Cursor { index: x[SNAP_FLOATS] as u32, held: x[SNAP_FLOATS + 1] as u32 };
                self.drawn[i] = V3::new(x[SNAP_FLOATS + 2], x[SNAP_FLOATS + 3], x[SNAP_FLOATS + 4]);
            }
        }
        // The episode's path is a function of (seed, env, episode, drawn target): rebuilt, not stored.
        if let Some(spec) = &self.spec {
            for i in 0..n {
                let s = &mut self.states[i];
                let path = spec.episode_path(self.seed, i as u32, s.episode, self.drawn[i]);
                set_reference(s, &path, &self.cursors[i], self.r.base.dt);
                self.paths[i] = path;
            }
        }
        // The true robot is a function of (seed, env, episode): redrawn, then the actuator and
        // sensor state put back.
        if self.perturb.is_some() {
            for i in 0..n {
                self.begin_plant(i);
                if let Some(p) = &mut self.perturb {
                    p.read(i, &snap.state[i * w + w_path..(i + 1) * w]);
                }
            }
        }
        Ok(())
    }

    fn step_pd(&mut self, ctrl: &ControlConfig) -> Result<&StepOutput> {
        self.step_with(Drive::Pd(ctrl))
    }

    fn infeasible_steps(&self) -> u64 {
        self.infeasible_steps
    }
}
