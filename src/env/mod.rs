//! The physics and the batched environments the trainer drives.
//!
//! Physics (uses only `config`): [`dynamics`] (the f64 reference, one function per equation),
//! [`rng`] (the counter-based reset RNG), [`control`] (the PD controller), [`action`] (how an
//! action becomes tensions, and the step it drives), each mirrored in WGSL in `shaders/`;
//! [`jacobian`] (the step's derivatives, for learners that differentiate through it). Batched
//! envs (use the physics): the [`BatchedEnv`] API with two backends, [`cpu`] (the reference
//! stepping N environments) and [`gpu`] (the WGSL kernels through wgpu, on the context of
//! `crate::gpu`).
pub mod action;
pub mod allocation;
pub mod control;
pub mod cpu;
pub mod cpu_robot;
pub mod dynamics;
pub mod gpu;
pub mod gpu_platform;
pub mod gpu_robot;
pub mod jacobian;
pub mod platform;
pub mod perturb;
pub mod reference;
pub mod rng;
pub mod robot;

pub use cpu::CpuEnv;
pub use cpu_robot::RobotEnv;
pub use dynamics::Params;
pub use gpu::GpuEnv;

use crate::config::{Backend, Config, ControlConfig};

/// Observation floats per environment of the paper's robot: [p, v, a, p_d] (or the relative
/// layout); a robot of d dimensions has 4d ([`BatchedEnv::obs_dim`], `robot::Robot::obs_dim`).
pub const OBS_DIM: usize = 8;
/// Action floats per environment of the paper's robot: two normalized tensions (m cables: m,
/// [`BatchedEnv::act_dim`]).
pub const ACT_DIM: usize = 2;

/// Bits of `StepOutput::flags`.
pub const FLAG_TERMINATED: u32 = 1;
pub const FLAG_TRUNCATED: u32 = 2;
/// The action held a NaN (replaced by 0 before use).
pub const FLAG_INVALID_ACTION: u32 = 4;
/// The step's commanded force had no tension set within the limits: the allocation applied the
/// nearest force the limits allow (robots of `env/robot.rs`; the paper path's box least squares
/// does not flag).
pub const FLAG_INFEASIBLE: u32 = 8;

/// The `StepOutput::flags` bits of one environment's step, from what the step reported.
pub fn step_flags(terminated: bool, truncated: bool, invalid_action: bool, infeasible: bool) -> u32 {
    (terminated as u32) * FLAG_TERMINATED
        | (truncated as u32) * FLAG_TRUNCATED
        | (invalid_action as u32) * FLAG_INVALID_ACTION
        | (infeasible as u32) * FLAG_INFEASIBLE
}

/// What one batched step returns, row-major over environments.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepOutput {
    /// [N * OBS_DIM] observation after the step (after an auto-reset where an episode ended).
    pub obs: Vec<f32>,
    /// [N] reward of the step.
    pub reward: Vec<f32>,
    /// [N] FLAG_* bits.
    pub flags: Vec<u32>,
    /// [N] distance to the target after the step (before any reset).
    pub error: Vec<f32>,
    /// [N * ACT_DIM] tensions applied (N); filled only when `record_tension` is on.
    pub tension: Vec<f32>,
    /// [N * OBS_DIM] last observation of an episode that just ended (rows of other envs: unspecified).
    pub final_obs: Vec<f32>,
}

impl StepOutput {
    /// Zeroed outputs for `n` environments (tensions empty until recording is on).
    pub fn zeroed(n: usize) -> Self {
        Self {
            obs: vec![0.0; n * OBS_DIM],
            reward: vec![0.0; n],
            flags: vec![0; n],
            error: vec![0.0; n],
            tension: Vec::new(),
            final_obs: vec![0.0; n * OBS_DIM],
        }
    }

    pub fn done(&self, i: usize) -> bool {
        self.flags[i] & (FLAG_TERMINATED | FLAG_TRUNCATED) != 0
    }
    pub fn invalid_actions(&self) -> usize {
        self.flags.iter().filter(|f| *f & FLAG_INVALID_ACTION != 0).count()
    }
    pub fn infeasible(&self) -> usize {
        self.flags.iter().filter(|f| *f & FLAG_INFEASIBLE != 0).count()
    }
}

/// How the step's input is read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input<'a> {
    /// Normalized actions in [-1, 1] ([N * ACT_DIM]), mapped to tensions by `task.action`.
    Actions(&'a [f32]),
    /// Tensions in newtons ([N * ACT_DIM]), applied as given (clamped to [0, t_hi]).
    Tensions(&'a [f32]),
}

/// All environment state, exact (f32 GPU state is widened losslessly), for checkpoints.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EnvSnapshot {
    pub seed: u64,
    /// [N * 8]: p, v, a, target.
    pub state: Vec<f64>,
    pub step: Vec<u32>,
    pub episode: Vec<u32>,
}

pub trait BatchedEnv {
    fn num_envs(&self) -> usize;
    /// Dimension of the robot's space (2: the plane, 3: space).
    fn dim(&self) -> usize {
        2
    }
    /// Observation floats per environment (4 d).
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }
    /// Action floats per environment (m, or d for `pd_accel_residual`).
    fn act_dim(&self) -> usize {
        ACT_DIM
    }
    /// Tensions per environment (m): the width of `Input::Tensions` and `StepOutput::tension`.
    fn tension_dim(&self) -> usize {
        ACT_DIM
    }
    /// `reset_to` with points of 3 coordinates (z = 0 for a planar robot, whose backends take
    /// the first two).
    fn reset_to3(&mut self, starts: &[[f64; 3]], targets: &[[f64; 3]]) -> anyhow::Result<Vec<f32>> {
        let flat = |v: &[[f64; 3]]| v.iter().map(|p| [p[0], p[1]]).collect::<Vec<_>>();
        self.reset_to(&flat(starts), &flat(targets))
    }
    /// Steps so far whose commanded force had no tension set in the limits (`FLAG_INFEASIBLE`).
    fn infeasible_steps(&self) -> u64 {
        0
    }
    /// A rigid platform's orientation error after the last step, one per environment (rad; the
    /// geodesic angle to the target orientation); None for point masses.
    fn angle_errors(&self) -> Option<&[f64]> {
        None
    }
    /// "cpu" or "gpu (<adapter name>, <backend>)".
    fn describe(&self) -> String;
    /// Start every environment's episode 0 from `seed`; returns the observations.
    fn reset(&mut self, seed: u64) -> anyhow::Result<Vec<f32>>;
    /// Put environment i at rest at starts[i] heading for targets[i] (evaluation sets); later
    /// auto-resets continue from the seed of the last `reset`.
    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> anyhow::Result<Vec<f32>>;
    /// Step all environments once, auto-resetting those whose episode ended.
    fn step(&mut self, input: Input<'_>) -> anyhow::Result<&StepOutput>;
    /// Fill `StepOutput::tension` from now on (costs a readback on the GPU).
    fn set_record_tension(&mut self, on: bool);
    fn snapshot(&mut self) -> anyhow::Result<EnvSnapshot>;
    fn restore(&mut self, snap: &EnvSnapshot) -> anyhow::Result<()>;
    /// Step all environments once under the computed-tension PD controller (`control.rs`;
    /// `shaders/control.wgsl` on the gpu), computed inside the env: the same as stepping with
    /// `Input::Tensions` from a `control::PdController` refreshed every step. The default
    /// implementation says the backend does not have it.
    fn step_pd(&mut self, ctrl: &ControlConfig) -> anyhow::Result<&StepOutput> {
        let _ = ctrl;
        anyhow::bail!("{}: step_pd (the PD controller inside the env) is not implemented for this backend", self.describe())
    }
}

/// `reset_to`'s check, the same for every env: one start and one target per environment.
pub fn check_reset_pairs(n: usize, starts: usize, targets: usize) -> anyhow::Result<()> {
    anyhow::ensure!(starts == n && targets == n, "reset_to needs {n} starts and targets, got {starts} and {targets}");
    Ok(())
}

/// Planar starts or targets as 3-D points (z = 0): `reset_to` of the envs that reset in 3-D.
pub fn lift_planar(v: &[[f64; 2]]) -> Vec<[f64; 3]> {
    v.iter().map(|p| [p[0], p[1], 0.0]).collect()
}

/// Build the backend named by `backend` for `num_envs` environments.
pub fn make_env(cfg: &Config, backend: Backend, num_envs: usize) -> anyhow::Result<Box<dyn BatchedEnv>> {
    // A rigid platform (issue 28): env/platform, or its WGSL twin.
    if cfg.robot.is_platform() {
        return match backend {
            Backend::Cpu => Ok(Box::new(platform::cpu::PlatformEnv::new(cfg, num_envs)?)),
            Backend::Gpu => Ok(Box::new(gpu_platform::GpuPlatformEnv::new(cfg, num_envs)?)),
        };
    }
    // A path runs on the general robot's code (the paper's robot included: the same equations),
    // so the paper's exact path stays as it is for point targets.
    // `[randomize]` too: its true robots, actuators and sensors are wired in `RobotEnv` alone.
    if !cfg.robot.is_planar_two_cable() || cfg.task.reference != crate::config::PathKind::Point || cfg.randomize.is_some() {
        return match backend {
            Backend::Gpu if cfg.randomize.is_some() => Err(crate::config::ConfigError::new(
                "--backend",
                "`[randomize]` runs on the cpu backend only so far (the gpu kernels have no true robot, actuators or sensors): use the cpu backend",
            )
            .into()),
            Backend::Cpu => Ok(Box::new(RobotEnv::new(cfg, num_envs)?)),
            Backend::Gpu => Ok(Box::new(gpu_robot::GpuRobotEnv::new(cfg, num_envs)?)),
        };
    }
    match backend {
        Backend::Cpu => Ok(Box::new(CpuBackend::new(CpuEnv::new(cfg, num_envs)?))),
        Backend::Gpu => make_gpu_env(cfg, num_envs),
    }
}

/// The `cpu` backend as `make_env` builds it: a `CpuEnv` plus, for `step_pd`, the controller of
/// `control.rs` (`PdController` -> `Input::Tensions`). Its episode starts are refreshed at step 0
/// and re-taken from the current positions after `reset`, `reset_to` and `restore`, as the gpu
/// backend does (shaders/control.wgsl).
pub struct CpuBackend {
    env: CpuEnv,
    pd: Option<control::PdController>,
}

impl CpuBackend {
    pub fn new(env: CpuEnv) -> Self {
        Self { env, pd: None }
    }
    pub fn inner(&self) -> &CpuEnv {
        &self.env
    }
}

impl BatchedEnv for CpuBackend {
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }
    fn describe(&self) -> String {
        self.env.describe()
    }
    fn reset(&mut self, seed: u64) -> anyhow::Result<Vec<f32>> {
        self.pd = None;
        self.env.reset(seed)
    }
    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> anyhow::Result<Vec<f32>> {
        self.pd = None;
        self.env.reset_to(starts, targets)
    }
    fn step(&mut self, input: Input<'_>) -> anyhow::Result<&StepOutput> {
        self.env.step(input)
    }
    fn set_record_tension(&mut self, on: bool) {
        self.env.set_record_tension(on)
    }
    fn snapshot(&mut self) -> anyhow::Result<EnvSnapshot> {
        self.env.snapshot()
    }
    fn restore(&mut self, snap: &EnvSnapshot) -> anyhow::Result<()> {
        self.pd = None;
        self.env.restore(snap)
    }
    fn step_pd(&mut self, ctrl: &ControlConfig) -> anyhow::Result<&StepOutput> {
        let states = self.env.states();
        let pd = self.pd.get_or_insert_with(|| control::PdController::new(ctrl, states));
        if pd.ctrl != *ctrl {
            pd.ctrl = ctrl.clone();
        }
        let prm = *self.env.params();
        let t = pd.tensions(self.env.states(), &prm);
        self.env.step(Input::Tensions(&t))
    }
}

/// Why `GpuEnv` (the paper robot's kernels) refuses this robot: `make_env` builds
/// `gpu_robot::GpuRobotEnv` for every other robot.
pub fn gpu_refusal(cfg: &Config) -> String {
    format!(
        "GpuEnv runs the 2-cable planar robot (t_min = 0) only; this robot has {} cables in {} dimensions (gpu_robot::GpuRobotEnv runs it)",
        cfg.robot.cables(),
        cfg.robot.dim()
    )
}

fn make_gpu_env(cfg: &Config, num_envs: usize) -> anyhow::Result<Box<dyn BatchedEnv>> {
    Ok(Box::new(GpuEnv::new(cfg, num_envs)?))
}
