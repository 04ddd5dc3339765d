//! Memory shared with the WGSL kernels: the uniform [`GpuParams`], the per-environment row
//! [`GpuEnvState`], the io buffer's sections ([`IoLayout`]), and the limits that decide how many
//! environments an adapter can serve. `tests/gpu_layout.rs` checks both structs against the WGSL
//! layout (naga).
use super::program::{STORAGE_BINDINGS, WORKGROUP_SIZE};
use crate::config::{ControlConfig, Observation};
use crate::env::control::PdGains;
use crate::env::dynamics::{Params, V2};
use crate::env::ACT_DIM;
use bytemuck::{Pod, Zeroable};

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
    /// `task.k_distance`.
    pub k_distance: f32,
    /// `task.k_rate`.
    pub k_rate: f32,
    /// `task.residual_fade`.
    pub residual_fade: f32,
    /// `task.residual_fade_speed`.
    pub residual_fade_speed: f32,
    /// To the uniform's 16-byte multiple.
    pub pad0: u32,
    pub pad1: u32,
    pub pad2: u32,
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
        inv_ref_time, obs_error_scale, k_distance, k_rate, residual_fade, residual_fade_speed, pad0, pad1, pad2,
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
            k_distance: prm.k_distance as f32,
            k_rate: prm.k_rate as f32,
            residual_fade: prm.residual_fade as f32,
            residual_fade_speed: prm.residual_fade_speed as f32,
            pad0: 0,
            pad1: 0,
            pad2: 0,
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
        let g = PdGains::from_config(ctrl);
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

/// A WGSL member, its offset, and the Rust fields it holds (name, offset, size).
pub type MemberLayout = (&'static str, usize, Vec<(&'static str, usize, usize)>);

/// Every `EnvRow` member of the WGSL with the Rust fields it holds, for the layout test.
pub fn gpu_env_state_layout() -> Vec<MemberLayout> {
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

/// Bytes per environment of each binding.
pub const STATE_BYTES: u64 = std::mem::size_of::<GpuEnvState>() as u64;
pub const INPUT_BYTES: u64 = (ACT_DIM * 4) as u64;
pub const TENSION_BYTES: u64 = (ACT_DIM * 4) as u64;
pub const START_BYTES: u64 = 8;
/// Section alignment inside the io buffer (>= every adapter's storage offset alignment).
pub const SECTION_ALIGN: u64 = 256;

fn align_up(x: u64, a: u64) -> u64 {
    x.div_ceil(a) * a
}

/// Byte offsets of the sections of the io buffer for `n` environments.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IoLayout {
    pub n: u64,
    pub states: u64,
    pub tension: u64,
    pub total: u64,
}

impl IoLayout {
    pub fn new(n: u64, align: u64) -> Self {
        let states = 0;
        let tension = align_up(states + STATE_BYTES * n, align);
        let total = align_up(tension + TENSION_BYTES * n, align);
        Self { n, states, tension, total }
    }
    pub fn states_end(&self) -> u64 {
        self.states + STATE_BYTES * self.n
    }
    /// End of what every step reads back: the rows (state, flags, reward, error).
    pub fn main_end(&self) -> u64 {
        self.states_end()
    }
    /// End of what a recording step reads back (tension too).
    pub fn tension_end(&self) -> u64 {
        self.tension + TENSION_BYTES * self.n
    }
}

/// Workgroup counts (x, y) covering `invocations`, 2-D when one dimension is not enough.
pub fn dispatch_size(invocations: u64, wg: u32, max_per_dim: u32) -> Option<(u32, u32)> {
    let groups = invocations.div_ceil(wg as u64).max(1);
    let max = max_per_dim as u64;
    if groups <= max {
        return Some((groups as u32, 1));
    }
    let y = groups.div_ceil(max);
    let x = groups.div_ceil(y);
    (y <= max).then_some((x as u32, y as u32))
}

/// Why `n` environments cannot be served under `limits`, if they cannot.
pub fn check_limits(n: u64, limits: &wgpu::Limits, wg: u32) -> std::result::Result<(), String> {
    let max_bind = limits.max_storage_buffer_binding_size;
    let bindings = [
        ("state", STATE_BYTES * n),
        ("input", INPUT_BYTES * n),
        ("tension", TENSION_BYTES * n),
        ("episode start", START_BYTES * n),
    ];
    for (what, bytes) in bindings {
        if bytes > max_bind {
            return Err(format!(
                "the {what} binding needs {bytes} bytes, above max_storage_buffer_binding_size = {max_bind}"
            ));
        }
    }
    let io = IoLayout::new(n, SECTION_ALIGN).total;
    if io > limits.max_buffer_size {
        return Err(format!("the io buffer needs {io} bytes, above max_buffer_size = {}", limits.max_buffer_size));
    }
    if limits.max_storage_buffers_per_shader_stage < STORAGE_BINDINGS {
        return Err(format!(
            "the kernels bind {} storage buffers, above max_storage_buffers_per_shader_stage = {}",
            STORAGE_BINDINGS,
            limits.max_storage_buffers_per_shader_stage
        ));
    }
    if wg > limits.max_compute_invocations_per_workgroup || wg > limits.max_compute_workgroup_size_x {
        return Err(format!(
            "workgroup size {wg} above max_compute_invocations_per_workgroup = {} / max_compute_workgroup_size_x = {}",
            limits.max_compute_invocations_per_workgroup, limits.max_compute_workgroup_size_x
        ));
    }
    // u32 indices (2n + 1 for the vec2 arrays), 2-D dispatch.
    if 2 * n + 1 > u32::MAX as u64 || dispatch_size(n, wg, limits.max_compute_workgroups_per_dimension).is_none() {
        return Err(format!("{n} environments exceed the dispatch grid (u32 indices, 2-D workgroups)"));
    }
    Ok(())
}

/// The largest number of environments a `GpuEnv` serves under `limits` (default workgroup size).
pub fn max_envs_for_limits(limits: &wgpu::Limits) -> usize {
    let wg = WORKGROUP_SIZE.min(limits.max_compute_invocations_per_workgroup).max(1);
    if check_limits(1, limits, wg).is_err() {
        return 0;
    }
    let (mut lo, mut hi) = (1u64, u32::MAX as u64);
    while lo < hi {
        let mid = lo + (hi - lo).div_ceil(2);
        if check_limits(mid, limits, wg).is_ok() {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    lo as usize
}

/// An f64 reference state rounded to the device's f32 state.
pub fn to_gpu_state(s: &crate::env::dynamics::EnvState) -> GpuEnvState {
    let f = |v: V2| [v.x as f32, v.y as f32];
    GpuEnvState {
        p: f(s.p),
        v: f(s.v),
        target: f(s.target),
        step_flags: s.step & MAX_EPISODE_STEPS,
        episode: s.episode,
        a: f(s.a),
        reward: 0.0,
        error: 0.0,
    }
}

/// A device state widened to the f64 reference state (exact).
pub fn from_gpu_state(s: &GpuEnvState) -> crate::env::dynamics::EnvState {
    let w = |v: [f32; 2]| V2::new(v[0] as f64, v[1] as f64);
    crate::env::dynamics::EnvState {
        p: w(s.p),
        v: w(s.v),
        a: w(s.a),
        target: w(s.target),
        step: s.step(),
        episode: s.episode,
    }
}
