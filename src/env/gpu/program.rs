//! The WGSL program of the batched env: its source files, entry points, bindings and the
//! pipeline-overridable constants each pipeline is specialised with.
//!
//! `shaders/{rng,physics,control,step}.wgsl` are concatenated into one module. Mode choices
//! (integrator, reward, workspace, observation, action mode, input) are pipeline-overridable
//! constants; numbers live in the uniform `GpuParams` (`layout.rs`). Extra WGSL (kernels for
//! benchmarks and tests, e.g. `shaders/bench.wgsl`) can be appended to an env's module through
//! `GpuEnvOptions::extra_wgsl`; the production program never contains it.
use crate::config::{ActionMode, Integrator, Observation, Reference, Reward, Workspace};
use crate::env::dynamics::Params;

/// The shader files, in concatenation order.
pub const SHADER_FILES: [(&str, &str); 4] = [
    ("rng.wgsl", include_str!("../../../shaders/rng.wgsl")),
    ("physics.wgsl", include_str!("../../../shaders/physics.wgsl")),
    ("control.wgsl", include_str!("../../../shaders/control.wgsl")),
    ("step.wgsl", include_str!("../../../shaders/step.wgsl")),
];

/// The whole program: every file of [`SHADER_FILES`], each after a comment naming it, then
/// `extra` if given.
pub fn shader_source(extra: Option<(&str, &str)>) -> String {
    let mut s = String::new();
    for (name, text) in SHADER_FILES.iter().copied().chain(extra) {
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
        Workspace::Free => 2.0,
    };
    let observation = match prm.observation {
        Observation::Paper => 0.0,
        Observation::Relative => 1.0,
    };
    let action = match prm.action {
        ActionMode::Absolute => 0.0,
        ActionMode::Residual => 1.0,
        ActionMode::PdResidual => 2.0,
        ActionMode::PdAccelResidual => 3.0,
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
        ("RATE_PENALTY", if prm.k_rate != 0.0 { 1.0 } else { 0.0 }),
    ]
}
