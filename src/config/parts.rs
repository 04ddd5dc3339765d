//! The sections of a `Config` and their choices: robot, task, sac, train, eval, control. Each field
//! documents its default (the paper's where it has one, `shared/paper/NOTES.md` otherwise).
use serde::{Deserialize, Serialize};

/// Equation 10 has two readings (NOTES.md): the literal `t = t_max (a + 1)` in [0, 2 t_max],
/// or `t = t_max (a + 1) / 2` in [0, t_max].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TensionMapping {
    Paper,
    Half,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// The paper's eq. 7-8: position and velocity both from the old velocity.
    Euler,
    /// Classic 4-stage Runge-Kutta, tension held over the step.
    Rk4,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reward {
    /// r1 = -K1 eps (eq. 15)
    R1,
    /// r2 = -K2 eps^2 (eq. 16)
    R2,
    /// r3 = K3 / (1 + K4 eps) (eq. 17)
    R3,
}

/// What keeps the mass inside the workspace.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Workspace {
    /// Inelastic walls: position clamped, velocity into the wall zeroed.
    Walls,
    /// Leaving the wall box terminates the episode with `terminate_penalty` subtracted.
    Terminate,
    /// No walls: the episode terminates (no bootstrap; `terminate_penalty` subtracted, 0 unless
    /// configured) when the mass leaves `task.free_box` or its state stops being finite. The
    /// stored state is then the real one (or, if not finite, the last finite one).
    Free,
}

/// Observation layout (8 floats either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Observation {
    /// [p, v, a, p_d] (NOTES.md).
    Paper,
    /// [p_d - p, v, a / |g|, p_d]: the error is given directly, accelerations in units of g.
    Relative,
}

/// How the normalized action becomes cable tensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// Eq. 10 through `tension_mapping`.
    Absolute,
    /// Residual around the gravity-compensating (static) tensions at the current position:
    /// t = clamp(t_static(p) + residual_scale * t_hi / 2 * a, 0, t_hi).
    Residual,
    /// Residual around the PD controller's tensions (`control.omega_n`, `control.zeta`, step
    /// reference toward the target): t = clamp(t_pd(p, v, p_d) + residual_scale * t_hi / 2 * a,
    /// 0, t_hi). The policy learns a correction of a classical controller (residual RL).
    #[serde(rename = "pd_residual")]
    PdResidual,
    /// Residual on the PD controller's desired acceleration, before the tension allocation:
    /// t = box_lsq(m (a_pd + residual_scale * t_hi / (2 m) * a - g)). The allocation keeps every
    /// tension in [0, t_hi] and reaches the box's corners (free fall, full braking) where the
    /// corrected acceleration asks for them, which a residual added to saturated tensions cannot.
    #[serde(rename = "pd_accel_residual")]
    PdAccelResidual,
}

/// An axis-aligned box, `x = [lo, hi]`, `y = [lo, hi]` (metres, x down).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Box2 {
    pub x: [f64; 2],
    pub y: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Attachment point of cable 1 (m): [0, -0.3].
    pub anchor1: [f64; 2],
    /// Attachment point of cable 2 (m): [0, 0.3].
    pub anchor2: [f64; 2],
    /// End-effector mass (kg): 0.5.
    pub mass: f64,
    /// Gravity (m/s^2), x pointing down: [9.81, 0].
    pub gravity: [f64; 2],
    /// t_max of eq. 10 (N): 10.
    pub t_max: f64,
    /// Reading of eq. 10: `paper` (tensions in [0, 2 t_max]) or `half` ([0, t_max]).
    pub tension_mapping: TensionMapping,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            anchor1: [0.0, -0.3],
            anchor2: [0.0, 0.3],
            mass: 0.5,
            gravity: [9.81, 0.0],
            t_max: 10.0,
            tension_mapping: TensionMapping::Paper,
        }
    }
}

impl RobotConfig {
    /// Largest tension the mapping can produce (N).
    pub fn t_hi(&self) -> f64 {
        match self.tension_mapping {
            TensionMapping::Paper => 2.0 * self.t_max,
            TensionMapping::Half => self.t_max,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Integration time step (s): 0.005.
    pub dt: f64,
    /// Episode length (steps) before truncation: 4000 (20 s).
    pub episode_steps: u32,
    pub integrator: Integrator,
    pub reward: Reward,
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    pub k4: f64,
    /// Box the start position is sampled from (uniform).
    pub start_box: Box2,
    /// Box the target is sampled from (uniform).
    pub target_box: Box2,
    pub workspace: Workspace,
    /// Wall box: x in [0.005, 1.5], y in [-0.6, 0.6].
    pub walls: Box2,
    /// A distance penalty added to any reward: `- k_distance * eps` per step (0: the paper's
    /// rewards as they are). It makes getting there sooner pay under r3, whose gain far from the
    /// target is small.
    pub k_distance: f64,
    /// A tension-rate penalty added to any reward: `- k_rate (|t1 - t1'| + |t2 - t2'|)` per step,
    /// `t'` the tensions of the step before (recovered from the state's acceleration, which they
    /// gave: `[e1 e2] t' = m (a - g)`; zero after a reset). 0: none. Smooth tensions spare cables
    /// and motors.
    pub k_rate: f64,
    /// The box whose leaving ends an episode of the `free` workspace: |x|, |y| <= 3 m.
    pub free_box: Box2,
    /// Subtracted from the reward of the step that leaves the box (workspace = terminate, free).
    pub terminate_penalty: f64,
    pub observation: Observation,
    pub action: ActionMode,
    /// Scale of the residual action (fraction of t_hi / 2; `pd_accel_residual`: the acceleration
    /// that this fraction of t_hi / 2 gives the mass).
    pub residual_scale: f64,
    /// Fades the residual (`residual`, `pd_residual`, `pd_accel_residual`) near the target: its scale times
    /// eps / (eps + residual_fade), eps = |p_d - p| in m (0: no fade). With `pd_residual` the
    /// controller alone holds the target, so a small bias of the policy cannot cost precision.
    pub residual_fade: f64,
    /// Fades the residual also at low speed: its scale times |v| / (|v| + residual_fade_speed),
    /// |v| in m/s (0: no such fade). At rest, wherever that is (a target the cables cannot hold
    /// included), the base controller alone decides; in motion the residual keeps its authority.
    pub residual_fade_speed: f64,
    /// Factor on p_d - p in the relative observation.
    pub obs_error_scale: f64,
}

impl Default for TaskConfig {
    fn default() -> Self {
        let paper_box = Box2 { x: [0.0, 1.0], y: [-0.3, 0.3] };
        Self {
            dt: 0.005,
            episode_steps: 4000,
            integrator: Integrator::Rk4,
            reward: Reward::R3,
            k1: 1.0,
            k2: 1.0,
            k3: 1.0,
            k4: 10.0,
            start_box: paper_box,
            target_box: paper_box,
            workspace: Workspace::Walls,
            walls: Box2 { x: [0.005, 1.5], y: [-0.6, 0.6] },
            k_distance: 0.0,
            k_rate: 0.0,
            free_box: Box2 { x: [-3.0, 3.0], y: [-3.0, 3.0] },
            terminate_penalty: 100.0,
            observation: Observation::Paper,
            action: ActionMode::Absolute,
            residual_scale: 1.0,
            residual_fade: 0.0,
            residual_fade_speed: 0.0,
            obs_error_scale: 1.0,
        }
    }
}

/// Which batched environment implementation steps the robots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// WGSL compute shader through wgpu (any adapter, lavapipe included).
    Gpu,
    /// The f64 CPU reference.
    Cpu,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    Constant,
    Linear,
}

/// Where candle runs the learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LearnerDevice {
    Cpu,
    Cuda,
}

/// What learns the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Soft Actor-Critic from replayed transitions (the paper's; `sac`).
    #[default]
    Sac,
    /// Analytic policy gradients: the deterministic actor trained by backpropagation through
    /// the differentiated physics over `apg.horizon` steps (`apg`; Brax's APG).
    Apg,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// `sac` (the paper) or `apg`.
    pub algorithm: Algorithm,
    /// Environments stepped in lockstep (N). The paper: 1.
    pub num_envs: usize,
    /// Gradient updates per iteration (G). The paper: 1.
    pub updates_per_iter: usize,
    /// Batch size of each update (B). Table 1: 256.
    pub batch_size: usize,
    /// Total environment steps (all environments together). Table 1: 200k.
    pub total_env_steps: u64,
    /// Env steps collected with uniform random actions before learning starts. stable-baselines: 100.
    pub learning_starts: u64,
    /// Replay capacity (transitions). stable-baselines: 50 000.
    pub buffer_size: usize,
    pub backend: Backend,
    pub device: LearnerDevice,
    pub seed: u64,
    /// Log a metrics row every this many env steps.
    pub log_interval: u64,
    /// Evaluate every this many env steps (0: only at the end).
    pub eval_interval: u64,
    /// Checkpoint every this many env steps (0: only at the end).
    pub checkpoint_interval: u64,
    /// Keep the replay buffer in checkpoints (exact resume).
    pub checkpoint_replay: bool,
    /// Stop after this many seconds of wall time (0: no limit); the run ends with a final eval.
    pub max_wall_s: f64,
    /// Keep the policy that scores best on the selection set (`eval.select_episodes` pairs drawn
    /// with seed `eval.seed + 1`, apart from the evaluation set) at each evaluation; export it as
    /// policy.safetensors (the last one as last_policy.safetensors). SB3's EvalCallback does the same.
    pub select_best: bool,
    /// Learning-rate schedule over `total_env_steps`: `constant` (the paper) or `linear` decay
    /// from the configured rates to `lr_final_fraction` of them.
    pub lr_schedule: LrSchedule,
    pub lr_final_fraction: f64,
    /// Episode length of the training environments (0: `task.episode_steps`). Shorter training
    /// episodes see more start/target pairs; evaluation always runs `task.episode_steps`.
    pub episode_steps: u32,
    /// End the run at the first evaluation whose final error on the holdable targets is at most
    /// this (m) and whose success on them is at least `stop_success` (0: never; the run then
    /// ends at `total_env_steps` or `max_wall_s`).
    pub stop_final_error: f64,
    /// The success on the holdable targets `stop_final_error` also asks for (fraction).
    pub stop_success: f64,
    /// Threads each gradient update is split over (its rows, CPU learner): 0 for every core this
    /// process may run on; more than that is clamped to it (with a note). For a given count a
    /// run is deterministic; the count changes the order of the gradient sums.
    pub threads: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Sac,
            num_envs: 1,
            updates_per_iter: 1,
            batch_size: 256,
            total_env_steps: 200_000,
            learning_starts: 100,
            buffer_size: 50_000,
            backend: Backend::Cpu,
            device: LearnerDevice::Cpu,
            seed: 0,
            log_interval: 4000,
            eval_interval: 20_000,
            checkpoint_interval: 20_000,
            checkpoint_replay: true,
            max_wall_s: 0.0,
            select_best: false,
            lr_schedule: LrSchedule::Constant,
            lr_final_fraction: 0.1,
            episode_steps: 0,
            stop_final_error: 0.0,
            stop_success: 0.0,
            threads: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Start/target pairs of the fixed evaluation set.
    pub episodes: usize,
    /// Seed of the evaluation set (apart from the training seed: every run sees the same pairs).
    pub seed: u64,
    /// Success threshold on the final error (m): 1 cm.
    pub success_threshold: f64,
    /// Fraction of the episode, at its end, the final error is averaged over: 10%.
    pub final_fraction: f64,
    /// Tension margin for a target to count as holdable at rest (fraction of t_hi kept free).
    pub hold_margin: f64,
    /// Pairs of the selection set (`train.select_best`), drawn with seed `seed + 1`.
    pub select_episodes: usize,
    /// The env the evaluations during and after training run on: `train` (the training
    /// backend), `cpu` (the f64 reference: for a hundred pairs far cheaper than a dispatch per
    /// step on a software adapter) or `gpu`.
    pub backend: EvalBackend,
}

/// Where evaluations run (`eval.backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum EvalBackend {
    /// The training backend (`train.backend`).
    #[default]
    Train,
    Cpu,
    Gpu,
}

impl super::Config {
    /// The backend evaluations run on (`eval.backend`, resolved).
    pub fn eval_backend(&self) -> Backend {
        match self.eval.backend {
            EvalBackend::Train => self.train.backend,
            EvalBackend::Cpu => Backend::Cpu,
            EvalBackend::Gpu => Backend::Gpu,
        }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes: 100,
            seed: 12345,
            success_threshold: 0.01,
            final_fraction: 0.1,
            hold_margin: 0.0,
            select_episodes: 50,
            backend: EvalBackend::Train,
        }
    }
}

/// Reference the PD controller tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reference {
    /// Jump to the target at t = 0.
    Step,
    /// Minimum-jerk quintic from the start to the target over `reference_time`, with feed-forward.
    Quintic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Natural frequency (rad/s): Kp = omega_n^2.
    pub omega_n: f64,
    /// Damping ratio: Kd = 2 zeta omega_n.
    pub zeta: f64,
    pub reference: Reference,
    /// Duration of the quintic reference (s).
    pub reference_time: f64,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self { omega_n: 8.0, zeta: 1.0, reference: Reference::Step, reference_time: 1.0 }
    }
}

// SAC hyperparameters. Defaults are the stable-baselines SAC defaults the paper ran (NOTES.md),
// with Table 1's learning rate and network sizes.

/// The arithmetic of the networks' matrix products on the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    /// f32 throughout (`gemm`).
    #[default]
    F32,
    /// Products of bf16-rounded inputs accumulated in f32 on the AMX tiles (Sapphire Rapids and
    /// later), where the shapes pay; f32 elsewhere, and everywhere on CPUs without AMX (detected
    /// at run time). Weights, gradients and optimizer state stay f32.
    Bf16,
}

/// Hidden-layer activation of the MLPs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Tanh,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Actor hidden layers (Table 1: [256, 256]).
    pub actor_hidden: Vec<usize>,
    /// Critic hidden layers, each of the twin critics (stable-baselines default: like the actor).
    pub critic_hidden: Vec<usize>,
    /// Hidden activation of actor and critics.
    pub activation: Activation,
    /// Lower clamp of the actor's log-std output.
    pub log_std_min: f64,
    /// Upper clamp of the actor's log-std output.
    pub log_std_max: f64,
    /// Discount factor.
    pub gamma: f64,
    /// Steps of reward summed before each bootstrap (n-step returns; 1: the one-step target of
    /// stable-baselines). The bootstrap is then discounted by gamma^n.
    pub n_step: usize,
    /// Polyak coefficient of the target critics.
    pub tau: f64,
    /// Adam learning rate of the actor (Table 1: 1e-4).
    pub lr_actor: f64,
    /// Adam learning rate of the critics (Table 1: 1e-4).
    pub lr_critic: f64,
    /// Adam learning rate of log-alpha (Table 1: 1e-4).
    pub lr_alpha: f64,
    /// Adam beta1.
    pub adam_beta1: f64,
    /// Adam beta2.
    pub adam_beta2: f64,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Learn the entropy temperature (true, 'auto') or keep `alpha_init` fixed.
    pub auto_alpha: bool,
    /// Initial (or fixed) entropy temperature.
    pub alpha_init: f64,
    /// Target entropy; None means -dim(A).
    pub target_entropy: Option<f64>,
    /// Update the target critics every this many gradient steps.
    pub target_update_interval: usize,
    /// On the CPU, run each loss over blocks of this many rows (accumulating the gradients) so
    /// that activations stay in cache; the result is the same up to summation order. 0: the
    /// whole batch at once. Other devices always take the whole batch.
    pub cpu_chunk_rows: usize,
    /// Compute with stock candle ops only (the path non-CPU devices take), even on the CPU,
    /// instead of the fused CPU kernels. For testing that path; slower.
    pub generic_kernels: bool,
    /// Matmul arithmetic on the CPU: `f32` or `bf16` (AMX tiles, f32 accumulation).
    pub matmul: MatmulPrecision,
    /// The actor's output layer starts uniform in `±scale / sqrt(fan_in)` (1: PyTorch's
    /// `nn.Linear`; 0: exactly zero, so the first policy's mean action is 0, which with a residual
    /// action is the base controller itself).
    pub actor_out_init_scale: f64,
    /// The first this many updates train the critics alone (actor and temperature fixed), so the
    /// actor starts from critics that have learned the initial policy's values (residual policy
    /// learning's burn-in; 0: none, as stable-baselines).
    pub actor_delay_updates: u64,
}

impl SacConfig {
    /// The discount of the critics' bootstrap: gamma^n_step.
    pub fn bootstrap_discount(&self) -> f64 {
        self.gamma.powi(self.n_step as i32)
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            activation: Activation::Relu,
            log_std_min: -20.0,
            log_std_max: 2.0,
            gamma: 0.99,
            n_step: 1,
            tau: 0.005,
            lr_actor: 1e-4,
            lr_critic: 1e-4,
            lr_alpha: 1e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            auto_alpha: true,
            alpha_init: 1.0,
            target_entropy: None,
            target_update_interval: 1,
            cpu_chunk_rows: 512,
            generic_kernels: false,
            matmul: MatmulPrecision::F32,
            actor_out_init_scale: 1.0,
            actor_delay_updates: 0,
        }
    }
}


/// Analytic policy gradients (`train.algorithm = "apg"`): each iteration rolls the deterministic
/// actor out from `train.num_envs` fresh start/target pairs for `horizon` steps on the f64
/// reference physics, backpropagates the mean reward (the task's reward, `task.reward` and its
/// penalties) through the steps (their Jacobians, `env::jacobian`) and the actor, and takes one
/// Adam step. The actor's shape is `sac.actor_hidden` / `sac.activation` /
/// `sac.actor_out_init_scale`, the network SAC trains and `cspr eval` runs; its log-std head is
/// not trained. An iteration counts `num_envs * horizon` env steps against `train.*`'s
/// intervals and limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApgConfig {
    /// Steps of each rollout (the gradient's horizon).
    pub horizon: usize,
    /// Adam learning rate of the actor (scaled by `train.lr_schedule`).
    pub lr: f64,
    /// Largest global norm of a gradient; longer ones are scaled down to it (0: no clipping).
    pub grad_clip: f64,
    /// Factor on the gradient carried back through each step (1: the exact gradient). Below 1,
    /// a reward k steps later weighs grad_discount^k in an action's gradient: an effective
    /// credit horizon of 1 / (1 - grad_discount) steps, trading bias for the variance that
    /// long backpropagated products of step Jacobians carry.
    pub grad_discount: f64,
    /// The reward of the horizon's last step counts this many more times: the value of the rest
    /// of an episode spent where the rollout ended, exact for a robot at rest there (0: none;
    /// `task.episode_steps - horizon`: the evaluation's whole remaining episode).
    pub terminal_steps: usize,
    /// Extra rollout pairs that first run `horizon` steps under the actor without a gradient,
    /// then roll out like the others: windows from later in the episode (where a robot settles,
    /// or fails to), which fresh pairs never reach (0: none).
    pub tail_envs: usize,
    /// Weight of a tail pair's rewards against a fresh pair's 1 (the rest of the episode that
    /// its window stands for, over the pairs that sample it).
    pub tail_weight: f64,
}

impl Default for ApgConfig {
    fn default() -> Self {
        Self { horizon: 400, lr: 1e-3, grad_clip: 1.0, grad_discount: 1.0, terminal_steps: 0, tail_envs: 0, tail_weight: 1.0 }
    }
}
