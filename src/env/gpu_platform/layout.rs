//! The memory layouts `shaders/platform.wgsl` shares with `GpuPlatformEnv` (`PlatformParams`,
//! `PlatformRow`; tests/gpu_platform.rs checks every offset against naga's layout) and the
//! conversions between a row and the f64 `PState`.
use crate::config::ControlConfig;
use crate::env::allocation::MAX_M;
use crate::env::control::PdGains;
use crate::env::platform::elastic::Winches;
use crate::env::platform::pose::{self, PState};
use crate::env::platform::{Body, Platform, M3, UQ};
use crate::env::robot::V3;
use bytemuck::{Pod, Zeroable};

/// `PlatformParams` of shaders/platform.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GpuPlatformParams {
    pub anchors: [[f32; 4]; 8],
    pub attach: [[f32; 4]; 8],
    pub t_lo: [f32; 8],
    pub t_hi: [f32; 8],
    pub ea: [f32; 8],
    pub damping: [f32; 8],
    /// Columns of the body-frame inertia and of its inverse (WGSL `mat3x3f`: vec3 columns
    /// padded to 16 bytes).
    pub inertia: [[f32; 4]; 3],
    pub inertia_inv: [[f32; 4]; 3],
    pub gravity: [f32; 4],
    pub walls_lo: [f32; 4],
    pub walls_hi: [f32; 4],
    pub walls_centre: [f32; 4],
    pub k: [f32; 4],
    pub mass: f32,
    pub inv_mass: f32,
    pub dt: f32,
    /// The integrator's step: dt, or dt / substeps with elastic cables.
    pub h: f32,
    pub half_h: f32,
    pub half_h_sq: f32,
    pub sixth_h: f32,
    pub terminate_penalty: f32,
    pub residual_scale: f32,
    pub residual_fade: f32,
    pub residual_fade_speed: f32,
    pub k_distance: f32,
    pub k_rate: f32,
    pub act_kp: f32,
    pub act_kd: f32,
    pub ctrl_kp: f32,
    pub ctrl_kd: f32,
    pub angle_weight: f32,
    pub speed_max: f32,
    pub n: u32,
    pub episode_steps: u32,
    pub pad: [u32; 3],
}

/// `PlatformRow` of shaders/platform.wgsl: a `PState` and the last step's outputs (240 bytes).
/// Quaternions in nalgebra's `coords` order (x, y, z, w).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GpuPlatformRow {
    pub p: [f32; 4],
    pub q: [f32; 4],
    pub v: [f32; 4],
    pub w: [f32; 4],
    pub target_p: [f32; 4],
    pub target_q: [f32; 4],
    pub start_p: [f32; 4],
    pub t_prev: [f32; 8],
    pub l0: [f32; 8],
    pub l0_rate: [f32; 8],
    /// step, episode, flags of the last step, unused.
    pub info: [u32; 4],
    /// reward, position error, orientation error of the last step, unused.
    pub out: [f32; 4],
}

fn v4(v: V3) -> [f32; 4] {
    [v.x as f32, v.y as f32, v.z as f32, 0.0]
}

fn w3(v: [f32; 4]) -> V3 {
    V3::new(v[0] as f64, v[1] as f64, v[2] as f64)
}

fn columns(m: &M3) -> [[f32; 4]; 3] {
    std::array::from_fn(|c| [m[(0, c)] as f32, m[(1, c)] as f32, m[(2, c)] as f32, 0.0])
}

fn q4(q: &nalgebra::Quaternion<f64>) -> [f32; 4] {
    [q.i as f32, q.j as f32, q.k as f32, q.w as f32]
}

fn wq(q: [f32; 4]) -> nalgebra::Quaternion<f64> {
    pose::quat(q[3] as f64, q[0] as f64, q[1] as f64, q[2] as f64)
}

fn f32s(x: &[f64; MAX_M]) -> [f32; 8] {
    x.map(|v| v as f32)
}

fn f64s(x: &[f32; 8]) -> [f64; MAX_M] {
    x.map(|v| v as f64)
}

impl GpuPlatformParams {
    pub fn new(r: &Platform, n: u32, ctrl: &ControlConfig) -> Self {
        let b = &r.base;
        let (mut anchors, mut attach) = ([[0.0; 4]; 8], [[0.0; 4]; 8]);
        for j in 0..r.cables {
            anchors[j] = v4(r.anchors[j]);
            attach[j] = v4(r.attach[j]);
        }
        let (ea, damping, speed_max, substeps) = match &r.elastic {
            Some(e) => (f32s(&e.ea), f32s(&e.damping), e.speed_max as f32, e.substeps),
            None => ([0.0; 8], [0.0; 8], 0.0, 1),
        };
        // Computed in f64 and rounded once, as `elastic::control_step` forms dt / substeps.
        let h = b.dt / substeps as f64;
        let mut p = Self {
            anchors,
            attach,
            t_lo: f32s(&r.t_lo),
            t_hi: f32s(&r.t_hi),
            ea,
            damping,
            inertia: columns(&r.inertia),
            inertia_inv: columns(&r.inertia_inv),
            gravity: v4(r.gravity),
            walls_lo: v4(r.walls.lo),
            walls_hi: v4(r.walls.hi),
            walls_centre: v4(r.walls.centre()),
            k: b.k.map(|x| x as f32),
            mass: r.mass as f32,
            inv_mass: (1.0 / r.mass) as f32,
            dt: b.dt as f32,
            h: h as f32,
            half_h: (0.5 * h) as f32,
            half_h_sq: (0.5 * h * h) as f32,
            sixth_h: (h / 6.0) as f32,
            terminate_penalty: b.terminate_penalty as f32,
            residual_scale: b.residual_scale as f32,
            residual_fade: b.residual_fade as f32,
            residual_fade_speed: b.residual_fade_speed as f32,
            k_distance: b.k_distance as f32,
            k_rate: b.k_rate as f32,
            act_kp: b.pd_kp as f32,
            act_kd: b.pd_kd as f32,
            ctrl_kp: 0.0,
            ctrl_kd: 0.0,
            angle_weight: r.angle_weight as f32,
            speed_max,
            n,
            episode_steps: b.episode_steps,
            pad: [0; 3],
        };
        p.set_control(ctrl);
        p
    }

    pub fn set_control(&mut self, ctrl: &ControlConfig) {
        let g = PdGains::from_config(ctrl);
        self.ctrl_kp = g.kp as f32;
        self.ctrl_kd = g.kd as f32;
    }
}

/// A state as its f32 row (zero outputs).
pub fn to_row(s: &PState) -> GpuPlatformRow {
    let b = &s.body;
    GpuPlatformRow {
        p: v4(b.p),
        q: q4(&b.q),
        v: v4(b.v),
        w: v4(b.w),
        target_p: v4(s.target_p),
        target_q: q4(s.target_q.quaternion()),
        start_p: v4(s.start_p),
        t_prev: f32s(&s.t_prev),
        l0: f32s(&s.winches.l0),
        l0_rate: f32s(&s.winches.rate),
        info: [s.step, s.episode, 0, 0],
        out: [0.0; 4],
    }
}

/// A row's state, widened losslessly to f64 (the target orientation renormalised: its f32
/// rounding is unit to 1e-7 only).
pub fn from_row(r: &GpuPlatformRow) -> PState {
    PState {
        body: Body { p: w3(r.p), q: wq(r.q), v: w3(r.v), w: w3(r.w) },
        target_p: w3(r.target_p),
        target_q: UQ::new_normalize(wq(r.target_q)),
        start_p: w3(r.start_p),
        t_prev: f64s(&r.t_prev),
        winches: Winches { l0: f64s(&r.l0), rate: f64s(&r.l0_rate) },
        step: r.info[0],
        episode: r.info[1],
    }
}
