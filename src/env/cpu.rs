//! The `cpu` backend: the f64 reference stepping many environments.
use super::dynamics::{self, EnvState, Params, V2};
use super::rng;
use super::{BatchedEnv, EnvSnapshot, Input, StepOutput, ACT_DIM, OBS_DIM};
use super::step_flags;
use crate::config::Config;
use anyhow::{bail, Result};

pub struct CpuEnv {
    prm: Params,
    seed: u64,
    states: Vec<EnvState>,
    out: StepOutput,
    record_tension: bool,
}

impl CpuEnv {
    pub fn new(cfg: &Config, num_envs: usize) -> Result<Self> {
        if num_envs == 0 || num_envs > u32::MAX as usize {
            bail!("num_envs must be in 1..=2^32-1, got {num_envs}");
        }
        let prm = Params::from_config(cfg);
        let mut env = Self {
            prm,
            seed: 0,
            states: Vec::with_capacity(num_envs),
            out: StepOutput::zeroed(num_envs),
            record_tension: false,
        };
        env.states = (0..num_envs as u32).map(|i| rng::reset_state(0, i, 0, &prm)).collect();
        Ok(env)
    }

    pub fn params(&self) -> &Params {
        &self.prm
    }

    pub fn states(&self) -> &[EnvState] {
        &self.states
    }

    fn observe(&self, s: &EnvState) -> [f64; OBS_DIM] {
        dynamics::observation(s.p, s.v, s.a, s.target, &self.prm)
    }

    fn all_obs(&self) -> Vec<f32> {
        self.states.iter().flat_map(|s| self.observe(s).map(|x| x as f32)).collect()
    }
}

fn write_row(dst: &mut [f32], i: usize, row: &[f64; OBS_DIM]) {
    for (d, s) in dst[i * OBS_DIM..(i + 1) * OBS_DIM].iter_mut().zip(row) {
        *d = *s as f32;
    }
}

impl BatchedEnv for CpuEnv {
    fn num_envs(&self) -> usize {
        self.states.len()
    }

    fn describe(&self) -> String {
        "cpu (f64 reference)".into()
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f32>> {
        self.seed = seed;
        let prm = self.prm;
        for (i, s) in self.states.iter_mut().enumerate() {
            *s = rng::reset_state(seed, i as u32, 0, &prm);
        }
        Ok(self.all_obs())
    }

    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> Result<Vec<f32>> {
        let n = self.states.len();
        crate::env::check_reset_pairs(n, starts.len(), targets.len())?;
        let prm = self.prm;
        for (i, s) in self.states.iter_mut().enumerate() {
            *s = rng::start_state(V2::from(starts[i]), V2::from(targets[i]), 0, &prm);
        }
        Ok(self.all_obs())
    }

    fn step(&mut self, input: Input<'_>) -> Result<&StepOutput> {
        let n = self.states.len();
        let (data, is_tension) = match input {
            Input::Actions(a) => (a, false),
            Input::Tensions(t) => (t, true),
        };
        if data.len() != n * ACT_DIM {
            bail!("step needs {} inputs ({} envs x {}), got {}", n * ACT_DIM, n, ACT_DIM, data.len());
        }
        if self.record_tension {
            self.out.tension.resize(n * ACT_DIM, 0.0);
        }
        let prm = self.prm;
        for i in 0..n {
            let s = &mut self.states[i];
            let raw = [data[2 * i] as f64, data[2 * i + 1] as f64];
            let r = if is_tension {
                dynamics::step_tensions(s, raw, &prm)
            } else {
                super::action::step(s, raw, &prm)
            };
            let flags = step_flags(r.terminated, r.truncated, r.invalid_action, false);
            self.out.reward[i] = r.reward as f32;
            self.out.error[i] = r.error as f32;
            self.out.flags[i] = flags;
            if self.record_tension {
                self.out.tension[2 * i] = r.tension[0] as f32;
                self.out.tension[2 * i + 1] = r.tension[1] as f32;
            }
            if r.terminated || r.truncated {
                let last = dynamics::observation(s.p, s.v, s.a, s.target, &prm);
                write_row(&mut self.out.final_obs, i, &last);
                *s = rng::reset_state(self.seed, i as u32, s.episode + 1, &prm);
            }
            let obs = dynamics::observation(s.p, s.v, s.a, s.target, &prm);
            write_row(&mut self.out.obs, i, &obs);
        }
        Ok(&self.out)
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
            snap.state.extend_from_slice(&[s.p.x, s.p.y, s.v.x, s.v.y, s.a.x, s.a.y, s.target.x, s.target.y]);
            snap.step.push(s.step);
            snap.episode.push(s.episode);
        }
        Ok(snap)
    }

    fn restore(&mut self, snap: &EnvSnapshot) -> Result<()> {
        let n = self.states.len();
        if snap.state.len() != n * 8 || snap.step.len() != n || snap.episode.len() != n {
            bail!("snapshot holds {} environments, this env has {n}", snap.step.len());
        }
        self.seed = snap.seed;
        for (i, s) in self.states.iter_mut().enumerate() {
            let x = &snap.state[i * 8..(i + 1) * 8];
            *s = EnvState {
                p: V2::new(x[0], x[1]),
                v: V2::new(x[2], x[3]),
                a: V2::new(x[4], x[5]),
                target: V2::new(x[6], x[7]),
                step: snap.step[i],
                episode: snap.episode[i],
            };
        }
        Ok(())
    }
}

// ---- The K-step schedule of the actor inside the rollout (issue 30 item 3), on the host ----
//
// `env/gpu/actor.rs` runs K steps with the actor on the device; this is the same schedule with
// the actor on the host, one `BatchedEnv::step` per step, on any backend: the reference the
// device path is held to (tests/device_actor.rs) and the trainer's host path. The exploration
// noise is the counter RNG's, so both draw the same.

/// The transitions of K steps of N environments, step-major (`[K][N][..]`), as the replay ring
/// stores them: the next observation of an episode that ended is its real last one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    pub envs: usize,
    pub steps: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[K][N][obs_dim]`: the observation the action was taken at.
    pub obs: Vec<f32>,
    /// `[K][N][act_dim]` in [-1, 1].
    pub action: Vec<f32>,
    /// `[K][N]`.
    pub reward: Vec<f32>,
    /// `[K][N]`: distance to the target after the step.
    pub error: Vec<f32>,
    /// `[K][N][obs_dim]`: after the step (before an auto-reset).
    pub next_obs: Vec<f32>,
    /// `[K][N]`: FLAG_* bits of the step.
    pub flags: Vec<u32>,
    /// `[N][obs_dim]`: every environment's observation after the K steps (auto-resets applied):
    /// where the next block starts.
    pub last_obs: Vec<f32>,
}

impl Transitions {
    /// Empty, sized for `steps` steps of `envs` environments.
    pub fn zeroed(envs: usize, steps: usize, obs_dim: usize, act_dim: usize) -> Self {
        let m = envs * steps;
        Self {
            envs,
            steps,
            obs_dim,
            act_dim,
            obs: vec![0.0; m * obs_dim],
            action: vec![0.0; m * act_dim],
            reward: vec![0.0; m],
            error: vec![0.0; m],
            next_obs: vec![0.0; m * obs_dim],
            flags: vec![0; m],
            last_obs: vec![0.0; envs * obs_dim],
        }
    }
}

/// Uniform in [0, 1) in f32 from a 32-bit draw (the top 24 bits: rng.wgsl `unit_from_u32`).
fn unit_f32(x: u32) -> f32 {
    (x >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Standard normal exploration noise of environment `env` at step counter `step`: `act_dim`
/// values, Box-Muller pairs from draws (2j, 2j + 1) of `rng::draw_u32(seed, env, step, .)`, in
/// f32 (shaders/actor.wgsl `actor_noise`, the same operations; the device's `log`, `cos` and
/// `sin` may differ from the host's in the last bits).
pub fn actor_noise(seed: u64, env: u32, step: u32, out: &mut [f32]) {
    for (j, pair) in out.chunks_mut(2).enumerate() {
        let u1 = unit_f32(rng::draw_u32(seed, env, step, 2 * j as u32));
        let u2 = unit_f32(rng::draw_u32(seed, env, step, 2 * j as u32 + 1));
        let r = (-2.0f32 * (1.0f32 - u1).ln()).sqrt();
        let th = 6.283_185_5f32 * u2;
        pair[0] = r * th.cos();
        if let Some(second) = pair.get_mut(1) {
            *second = r * th.sin();
        }
    }
}

/// The noise of every environment at step counter `step`: `[n][act_dim]`.
pub fn actor_noise_batch(seed: u64, step: u32, n: usize, act_dim: usize) -> Vec<f32> {
    let mut eps = vec![0.0f32; n * act_dim];
    for (i, row) in eps.chunks_mut(act_dim).enumerate() {
        actor_noise(seed, i as u32, step, row);
    }
    eps
}

/// `steps` steps of `env` from the observations `obs` (`[N][obs_dim]`, the env's current ones),
/// the actions of step t from `policy(obs, t)`; the transitions, `obs` left at the last ones.
pub fn rollout_host(
    env: &mut dyn BatchedEnv,
    obs: &mut Vec<f32>,
    steps: usize,
    policy: &mut dyn FnMut(&[f32], usize) -> Result<Vec<f32>>,
) -> Result<Transitions> {
    let (n, od, ad) = (env.num_envs(), env.obs_dim(), env.act_dim());
    if obs.len() != n * od {
        bail!("rollout_host: {} observations for {n} environments x {od}", obs.len());
    }
    let mut tr = Transitions::zeroed(n, steps, od, ad);
    for t in 0..steps {
        let actions = policy(obs, t)?;
        if actions.len() != n * ad {
            bail!("rollout_host: the policy gave {} actions for {n} environments x {ad}", actions.len());
        }
        let out = env.step(Input::Actions(&actions))?;
        let (ro, ra, r1) = (t * n * od..(t + 1) * n * od, t * n * ad..(t + 1) * n * ad, t * n..(t + 1) * n);
        tr.obs[ro.clone()].copy_from_slice(obs);
        tr.action[ra].copy_from_slice(&actions);
        tr.reward[r1.clone()].copy_from_slice(&out.reward);
        tr.error[r1.clone()].copy_from_slice(&out.error);
        tr.flags[r1].copy_from_slice(&out.flags);
        let next = &mut tr.next_obs[ro];
        next.copy_from_slice(&out.obs);
        for i in 0..n {
            if out.done(i) {
                next[i * od..(i + 1) * od].copy_from_slice(&out.final_obs[i * od..(i + 1) * od]);
            }
        }
        obs.copy_from_slice(&out.obs);
    }
    tr.last_obs.copy_from_slice(obs);
    Ok(tr)
}
