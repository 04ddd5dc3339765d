//! The WGSL program of the batched env and the host structs shared with it.
//!
//! `shaders/{rng,physics,control,step}.wgsl` are concatenated into one module. Mode choices
//! (integrator, reward, workspace, observation, action mode, input) are pipeline-overridable
//! constants; numbers live in the uniform [`GpuParams`]; state in storage buffers of
//! [`GpuEnvState`]. `tests/gpu_layout.rs` checks both structs against the WGSL layout (naga).
use crate::config::{ActionMode, ControlConfig, Integrator, Observation, Reference, Reward, Workspace};
use crate::env::dynamics::Params;
use bytemuck::{Pod, Zeroable};

/// The shader files, in concatenation order.
pub const SHADER_FILES: [(&str, &str); 4] = [
    ("rng.wgsl", include_str!("../../shaders/rng.wgsl")),
    ("physics.wgsl", include_str!("../../shaders/physics.wgsl")),
    ("control.wgsl", include_str!("../../shaders/control.wgsl")),
    ("step.wgsl", include_str!("../../shaders/step.wgsl")),
];

/// The whole program: every file of [`SHADER_FILES`], each after a comment naming it.
pub fn shader_source() -> String {
    let mut s = String::new();
    for (name, text) in SHADER_FILES {
        s.push_str("// ---- ");
        s.push_str(name);
        s.push_str(" ----\n");
        s.push_str(text);
        s.push('\n');
    }
    s
}

/// Invocations per workgroup of every kernel (the WGSL `override WG`), unless an env is built
/// with another (`GpuEnvOptions::workgroup_size`).
pub const WORKGROUP_SIZE: u32 = 64;

/// Entry points of the program.
pub const ENTRY_STEP: &str = "step_main";
pub const ENTRY_RESET_DONE: &str = "reset_done_main";
pub const ENTRY_RESET: &str = "reset_main";
pub const ENTRY_STARTS: &str = "starts_main";
pub const ENTRY_BENCH: &str = "bench_main";
pub const ENTRY_RNG: &str = "rng_main";

/// Values of `override INPUT_MODE` (what drives `step_main`).
pub const INPUT_ACTIONS: u32 = 0;
pub const INPUT_TENSIONS: u32 = 1;
pub const INPUT_PD: u32 = 2;

/// Bindings of group 0 (step.wgsl).
pub const BINDING_PARAMS: u32 = 0;
pub const BINDING_STATES: u32 = 1;
pub const BINDING_INPUTS: u32 = 2;
pub const BINDING_TENSION: u32 = 3;
pub const BINDING_STARTS: u32 = 4;
/// Storage bindings per kernel (all of group 0 but the uniform).
pub const STORAGE_BINDINGS: u32 = 4;

/// The uniform `Params` of physics.wgsl (f32; derived values computed in f64 first).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GpuParams {
    pub anchor1: [f32; 2],
    pub anchor2: [f32; 2],
    pub gravity: [f32; 2],
    pub mass: f32,
    pub inv_mass: f32,
    pub t_hi: f32,
    pub t_scale: f32,
    pub dt: f32,
    pub half_dt: f32,
    pub half_dt_sq: f32,
    pub sixth_dt: f32,
    pub terminate_penalty: f32,
    pub residual_scale: f32,
    pub k: [f32; 4],
    pub start_lo: [f32; 2],
    pub start_span: [f32; 2],
    pub target_lo: [f32; 2],
    pub target_span: [f32; 2],
    pub walls_lo: [f32; 2],
    pub walls_hi: [f32; 2],
    pub walls_centre: [f32; 2],
    pub inv_g_norm: f32,
    pub n: u32,
    pub episode_steps: u32,
    pub seed_lo: u32,
    pub seed_hi: u32,
    /// bench_main: steps per invocation; rng_main: the episode.
    pub aux: u32,
    pub kp: f32,
    pub kd: f32,
    pub ref_time: f32,
    pub inv_ref_time: f32,
    /// The relative observation's scale of the position error.
    pub obs_error_scale: f32,
    pub _pad0: u32,
    pub _pad1: u32,
    pub _pad2: u32,
}

/// Field names and offsets of [`GpuParams`], for the layout test.
pub fn gpu_params_offsets() -> Vec<(&'static str, usize)> {
    macro_rules! offs {
        ($($f:ident),* $(,)?) => { vec![$((stringify!($f), std::mem::offset_of!(GpuParams, $f))),*] };
    }
    offs!(
        anchor1, anchor2, gravity, mass, inv_mass, t_hi, t_scale, dt, half_dt, half_dt_sq, sixth_dt,
        terminate_penalty, residual_scale, k, start_lo, start_span, target_lo, target_span, walls_lo,
        walls_hi, walls_centre, inv_g_norm, n, episode_steps, seed_lo, seed_hi, aux, kp, kd, ref_time,
        inv_ref_time, obs_error_scale, _pad0, _pad1, _pad2,
    )
}

fn v2(v: nalgebra::Vector2<f64>) -> [f32; 2] {
    [v.x as f32, v.y as f32]
}

impl GpuParams {
    /// The uniform for `n` environments of a robot and task.
    pub fn new(prm: &Params, n: u32) -> Self {
        let dt = prm.dt;
        let lo = |b: [f64; 2]| b[0] as f32;
        let span = |b: [f64; 2]| (b[1] - b[0]) as f32;
        let ctrl = ControlConfig::default();
        let mut g = Self {
            anchor1: v2(prm.anchors[0]),
            anchor2: v2(prm.anchors[1]),
            gravity: v2(prm.gravity),
            mass: prm.mass as f32,
            inv_mass: (1.0 / prm.mass) as f32,
            t_hi: prm.t_hi as f32,
            t_scale: prm.t_scale as f32,
            dt: dt as f32,
            half_dt: (0.5 * dt) as f32,
            half_dt_sq: (0.5 * dt * dt) as f32,
            sixth_dt: (dt / 6.0) as f32,
            terminate_penalty: prm.terminate_penalty as f32,
            residual_scale: prm.residual_scale as f32,
            k: prm.k.map(|x| x as f32),
            start_lo: [lo(prm.start_box.x), lo(prm.start_box.y)],
            start_span: [span(prm.start_box.x), span(prm.start_box.y)],
            target_lo: [lo(prm.target_box.x), lo(prm.target_box.y)],
            target_span: [span(prm.target_box.x), span(prm.target_box.y)],
            walls_lo: [prm.walls.x[0] as f32, prm.walls.y[0] as f32],
            walls_hi: [prm.walls.x[1] as f32, prm.walls.y[1] as f32],
            walls_centre: [
                (0.5 * (prm.walls.x[0] + prm.walls.x[1])) as f32,
                (0.5 * (prm.walls.y[0] + prm.walls.y[1])) as f32,
            ],
            inv_g_norm: (1.0 / prm.gravity.norm().max(1e-12)) as f32,
            n,
            episode_steps: prm.episode_steps,
            seed_lo: 0,
            seed_hi: 0,
            aux: 0,
            kp: 0.0,
            kd: 0.0,
            ref_time: 1.0,
            inv_ref_time: 1.0,
            obs_error_scale: prm.obs_error_scale as f32,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        };
        g.set_control(&ctrl);
        g
    }

    pub fn set_seed(&mut self, seed: u64) {
        self.seed_lo = seed as u32;
        self.seed_hi = (seed >> 32) as u32;
    }

    /// Gains and reference duration of the PD controller (`control::PdGains::from_config`, in
    /// f64); the reference kind is a pipeline constant (`reference_constant`).
    pub fn set_control(&mut self, ctrl: &ControlConfig) {
        let g = crate::control::PdGains::from_config(ctrl);
        self.kp = g.kp as f32;
        self.kd = g.kd as f32;
        self.ref_time = ctrl.reference_time as f32;
        self.inv_ref_time = (1.0 / ctrl.reference_time) as f32;
    }
}

/// Bits of `GpuEnvState::step_flags` above the step counter (step.wgsl FLAG_SHIFT).
pub const FLAG_SHIFT: u32 = 29;
/// Largest episode length the packed step counter holds.
pub const MAX_EPISODE_STEPS: u32 = (1 << FLAG_SHIFT) - 1;

/// One environment as stored on the device (step.wgsl `EnvRow`, 48 bytes = 3 vec4): the state
/// (p, v, target, step, episode, a) and the last step's flags, reward and error.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GpuEnvState {
    pub p: [f32; 2],
    pub v: [f32; 2],
    pub target: [f32; 2],
    /// Steps taken in this episode | FLAG_* bits of the last step << FLAG_SHIFT.
    pub step_flags: u32,
    pub episode: u32,
    pub a: [f32; 2],
    /// Reward of the last step.
    pub reward: f32,
    /// Distance to the target after the last step.
    pub error: f32,
}

impl GpuEnvState {
    pub fn step(&self) -> u32 {
        self.step_flags & MAX_EPISODE_STEPS
    }
    pub fn flags(&self) -> u32 {
        self.step_flags >> FLAG_SHIFT
    }
}

/// (WGSL `EnvRow` member, its offset, the Rust fields it holds with their offsets and sizes),
/// for the layout test.
pub fn gpu_env_state_layout() -> Vec<(&'static str, usize, Vec<(&'static str, usize, usize)>)> {
    use std::mem::offset_of;
    vec![
        ("pv", 0, vec![("p", offset_of!(GpuEnvState, p), 8), ("v", offset_of!(GpuEnvState, v), 8)]),
        (
            "tsk",
            16,
            vec![
                ("target", offset_of!(GpuEnvState, target), 8),
                ("step_flags", offset_of!(GpuEnvState, step_flags), 4),
                ("episode", offset_of!(GpuEnvState, episode), 4),
            ],
        ),
        (
            "out",
            32,
            vec![
                ("a", offset_of!(GpuEnvState, a), 8),
                ("reward", offset_of!(GpuEnvState, reward), 4),
                ("error", offset_of!(GpuEnvState, error), 4),
            ],
        ),
    ]
}

/// physics.wgsl `observation` of a device state, evaluated on the host in f32 with the same
/// operations (a copy, or a subtraction and a multiplication per component), hence what the
/// kernel would write, from the uniform's constants.
pub fn observe(s: &GpuEnvState, observation: Observation, gp: &GpuParams) -> [f32; 8] {
    let [px, py] = s.p;
    let [vx, vy] = s.v;
    let [ax, ay] = s.a;
    let [tx, ty] = s.target;
    let (k, g) = (gp.obs_error_scale, gp.inv_g_norm);
    match observation {
        Observation::Paper => [px, py, vx, vy, ax, ay, tx, ty],
        Observation::Relative => [k * (tx - px), k * (ty - py), vx, vy, ax * g, ay * g, tx, ty],
    }
}

/// The WGSL `REFERENCE` of a control reference.
pub fn reference_constant(r: Reference) -> u32 {
    match r {
        Reference::Step => 0,
        Reference::Quintic => 1,
    }
}

/// What a pipeline is specialised for beyond the Config: workgroup size, input, recording,
/// the PD reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Specialisation {
    pub workgroup_size: u32,
    pub input_mode: u32,
    pub record_tension: bool,
    pub reference: u32,
}

/// The pipeline-overridable constants of a pipeline: modes from `prm`, the rest from `spec`.
pub fn override_constants(prm: &Params, spec: Specialisation) -> Vec<(&'static str, f64)> {
    let integrator = match prm.integrator {
        Integrator::Euler => 0.0,
        Integrator::Rk4 => 1.0,
    };
    let reward = match prm.reward {
        Reward::R1 => 0.0,
        Reward::R2 => 1.0,
        Reward::R3 => 2.0,
    };
    let workspace = match prm.workspace {
        Workspace::Walls => 0.0,
        Workspace::Terminate => 1.0,
    };
    let observation = match prm.observation {
        Observation::Paper => 0.0,
        Observation::Relative => 1.0,
    };
    let action = match prm.action {
        ActionMode::Absolute => 0.0,
        ActionMode::Residual => 1.0,
    };
    vec![
        ("WG", spec.workgroup_size as f64),
        ("INPUT_MODE", spec.input_mode as f64),
        ("RECORD_TENSION", if spec.record_tension { 1.0 } else { 0.0 }),
        ("REFERENCE", spec.reference as f64),
        ("INTEGRATOR", integrator),
        ("REWARD", reward),
        ("WORKSPACE", workspace),
        ("OBSERVATION", observation),
        ("ACTION_MODE", action),
    ]
}
