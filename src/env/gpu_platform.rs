//! The `gpu` backend of rigid-platform robots (`env/platform` in WGSL, `shaders/platform.wgsl`
//! and `platform_elastic.wgsl` after `shaders/allocation.wgsl`): one invocation steps one environment; planar or spatial,
//! the cable count, the cable model and its sub-steps, the integrator and every mode are pipeline
//! constants. `PlatformEnv` (the cpu backend) is the contract.
//!
//! Per step, as `GpuRobotEnv`: the inputs are written, the step kernel runs, the rows come back;
//! the observation is `pose::observation` of the row on the host (with the acting tensions:
//! the last commanded ones, or the elastic cables' at the row's state), and environments whose
//! episode ended are reset on the host (the f64 `pose::reset_state`, rounded to f32) and their
//! rows written back with the next step's inputs.
use super::allocation::{ALLOCATION_WGSL, MAX_M};
use super::platform::pose::{self, PState};
use super::platform::Platform;
use super::robot::V3;
use super::{BatchedEnv, EnvSnapshot, Input, StepOutput, FLAG_INFEASIBLE, FLAG_TERMINATED, FLAG_TRUNCATED};
use crate::config::{ActionMode, Config, ControlConfig, Integrator, PdSaturation, Reward, Workspace};
use crate::gpu::GpuContext;
use anyhow::{anyhow, bail, Result};
use bytemuck::Zeroable;
use std::collections::HashMap;
use std::sync::Arc;

/// The kernel's source: the allocation, then the platform's step and its elastic cables.
pub const PLATFORM_WGSL: &str = include_str!("../../shaders/platform.wgsl");
pub const PLATFORM_ELASTIC_WGSL: &str = include_str!("../../shaders/platform_elastic.wgsl");
const WG: u32 = 64;

mod layout;
pub use layout::{from_row, to_row, GpuPlatformParams, GpuPlatformRow};

/// Floats per environment in a snapshot: `PlatformEnv`'s layout (p, q as (w, x, y, z), v, w,
/// target_p, target_q, start_p, t_prev, the winches' lengths and rates), so the two backends'
/// snapshots restore into each other.
const SNAP_FLOATS: usize = 23 + 3 * MAX_M;

pub struct GpuPlatformEnv {
    ctx: Arc<GpuContext>,
    r: Platform,
    gp: GpuPlatformParams,
    n: usize,
    params_buf: wgpu::Buffer,
    rows_buf: wgpu::Buffer,
    input_buf: wgpu::Buffer,
    tension_buf: wgpu::Buffer,
    readback: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    module: wgpu::ShaderModule,
    layout: wgpu::PipelineLayout,
    /// By (input mode, record tension).
    pipelines: HashMap<(u32, bool), wgpu::ComputePipeline>,
    rows: Vec<GpuPlatformRow>,
    rows_dirty: bool,
    out: StepOutput,
    seed: u64,
    record_tension: bool,
    infeasible_steps: u64,
    /// Each environment's orientation error after the last step (rad; before any reset).
    angle_error: Vec<f64>,
    obs_row: Vec<f64>,
}

impl GpuPlatformEnv {
    pub fn new(cfg: &Config, num_envs: usize) -> Result<Self> {
        Self::with_context(GpuContext::shared()?, cfg, num_envs)
    }

    pub fn with_context(ctx: Arc<GpuContext>, cfg: &Config, num_envs: usize) -> Result<Self> {
        if num_envs == 0 || num_envs > (1 << 22) {
            bail!("the platform gpu backend serves 1 to 4194304 environments, got {num_envs}");
        }
        let r = Platform::from_config(cfg)?;
        let n = num_envs;
        let dev = &ctx.device;
        let gp = GpuPlatformParams::new(&r, n as u32, &cfg.control);
        let row_bytes = (n * std::mem::size_of::<GpuPlatformRow>()) as u64;
        let t_bytes = (n * MAX_M * 4) as u64;
        let buf = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            dev.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false })
        };
        use wgpu::BufferUsages as U;
        let (params_buf, rows_buf, input_buf, tension_buf, readback) = ctx.validated("creating the platform gpu buffers", || {
            (
                buf("platform params", std::mem::size_of::<GpuPlatformParams>() as u64, U::STORAGE | U::COPY_DST),
                buf("platform rows", row_bytes, U::STORAGE | U::COPY_SRC | U::COPY_DST),
                buf("platform inputs", t_bytes, U::STORAGE | U::COPY_DST),
                buf("platform tensions", t_bytes, U::STORAGE | U::COPY_SRC),
                buf("platform readback", row_bytes + t_bytes, U::MAP_READ | U::COPY_DST),
            )
        })?;
        let entry = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        };
        let storage = |read_only| wgpu::BufferBindingType::Storage { read_only };
        let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("platform bind group layout"),
            entries: &[entry(0, storage(true)), entry(1, storage(false)), entry(2, storage(true)), entry(3, storage(false))],
        });
        let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("platform pipeline layout"),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let bind_group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("platform bind group"),
            layout: &bgl,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: params_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: rows_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 2, resource: input_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 3, resource: tension_buf.as_entire_binding() },
            ],
        });
        let module = ctx.validated("compiling shaders/{allocation,platform,platform_elastic}.wgsl", || {
            dev.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("cspr platform shaders"), source: wgpu::ShaderSource::Wgsl(program().into()) })
        })?;
        ctx.queue.write_buffer(&params_buf, 0, bytemuck::bytes_of(&gp));
        let od = pose::obs_dim(&r);
        let mut out = StepOutput::zeroed(n);
        out.obs = vec![0.0; n * od];
        out.final_obs = vec![0.0; n * od];
        let mut env = Self {
            ctx,
            r,
            gp,
            n,
            params_buf,
            rows_buf,
            input_buf,
            tension_buf,
            readback,
            bind_group,
            module,
            layout,
            pipelines: HashMap::new(),
            rows: vec![GpuPlatformRow::zeroed(); n],
            rows_dirty: true,
            out,
            seed: 0,
            record_tension: false,
            infeasible_steps: 0,
            angle_error: vec![0.0; n],
            obs_row: Vec::with_capacity(od),
        };
        env.reset(0)?;
        Ok(env)
    }

    pub fn platform(&self) -> &Platform {
        &self.r
    }

    /// Every environment's state, widened from its f32 row.
    pub fn states(&self) -> Vec<PState> {
        self.rows.iter().map(from_row).collect()
    }

    /// Orientation errors after the last step (rad), one per environment.
    pub fn angle_errors(&self) -> &[f64] {
        &self.angle_error
    }

    /// The override constants of a step pipeline.
    fn constants(&self, input_mode: u32, record: bool) -> Vec<(&'static str, f64)> {
        let b = &self.r.base;
        vec![
            ("WG", WG as f64),
            ("PLANAR", if self.r.dim == 2 { 1.0 } else { 0.0 }),
            ("M", self.r.cables as f64),
            ("ALLOC_N", self.r.wrench_rows() as f64),
            ("ALLOC_M", self.r.cables as f64),
            ("INPUT_MODE", input_mode as f64),
            // `pd_accel_residual` is refused for platforms by the config (`validate_platform`);
            // absolute for anything else, as `pose::tensions`.
            ("ACTION_MODE", match b.action {
                ActionMode::Residual => 1.0,
                ActionMode::PdResidual => 2.0,
                _ => 0.0,
            }),
            ("INTEGRATOR", match b.integrator {
                Integrator::Euler => 0.0,
                Integrator::Rk4 => 1.0,
            }),
            ("REWARD", match b.reward {
                Reward::R1 => 0.0,
                Reward::R2 => 1.0,
                Reward::R3 => 2.0,
            }),
            ("WORKSPACE", match b.workspace {
                Workspace::Walls => 0.0,
                Workspace::Terminate => 1.0,
                Workspace::Free => 2.0,
            }),
            ("RATE_PENALTY", if b.k_rate != 0.0 { 1.0 } else { 0.0 }),
            ("RECORD_TENSION", if record { 1.0 } else { 0.0 }),
            ("ELASTIC", if self.r.elastic.is_some() { 1.0 } else { 0.0 }),
            ("SUBSTEPS", self.r.elastic.map_or(1, |e| e.substeps) as f64),
            ("PD_SATURATION", match self.r.pd_saturation {
                PdSaturation::Halving => 0.0,
                PdSaturation::Bisection => 1.0,
            }),
            ("PD_BISECTIONS", self.r.pd_bisections as f64),
        ]
    }

    fn pipeline(&mut self, input_mode: u32) -> Result<wgpu::ComputePipeline> {
        let key = (input_mode, self.record_tension);
        if let Some(p) = self.pipelines.get(&key) {
            return Ok(p.clone());
        }
        let consts = self.constants(key.0, key.1);
        let ctx = self.ctx.clone();
        let what = format!("creating the platform step pipeline (input {input_mode}, d {}, m {})", self.r.dim, self.r.cables);
        let p = ctx.validated(&what, || {
            ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some("cspr platform step"),
                layout: Some(&self.layout),
                module: &self.module,
                entry_point: Some("platform_step_main"),
                compilation_options: wgpu::PipelineCompilationOptions { constants: &consts, zero_initialize_workgroup_memory: false },
                cache: None,
            })
        })?;
        self.pipelines.insert(key, p.clone());
        Ok(p)
    }

    fn write_obs(row: &mut Vec<f64>, s: &PState, r: &Platform, dst: &mut [f32]) {
        pose::observation(s, r, &pose::acting_tensions(s, r), row);
        for (d, x) in dst.iter_mut().zip(row.iter()) {
            *d = *x as f32;
        }
    }

    fn all_obs(&mut self) -> Vec<f32> {
        let od = pose::obs_dim(&self.r);
        let mut out = vec![0.0f32; self.n * od];
        for (i, row) in self.rows.iter().enumerate() {
            Self::write_obs(&mut self.obs_row, &from_row(row), &self.r, &mut out[i * od..(i + 1) * od]);
        }
        out
    }

    fn set_state(&mut self, i: usize, s: &PState) {
        self.rows[i] = to_row(s);
        self.rows_dirty = true;
    }

    /// One dispatch of the step kernel, the rows (and tensions) read back, outputs filled,
    /// finished episodes reset on the host.
    fn run_step(&mut self, input_mode: u32, inputs: Option<&[f32]>) -> Result<&StepOutput> {
        let pipeline = self.pipeline(input_mode)?;
        if self.rows_dirty {
            self.ctx.queue.write_buffer(&self.rows_buf, 0, bytemuck::cast_slice(&self.rows));
            self.rows_dirty = false;
        }
        if let Some(x) = inputs {
            self.ctx.queue.write_buffer(&self.input_buf, 0, bytemuck::cast_slice(x));
        }
        let row_bytes = (self.n * std::mem::size_of::<GpuPlatformRow>()) as u64;
        let t_bytes = (self.n * MAX_M * 4) as u64;
        let groups = (self.n as u32).div_ceil(WG);
        let ctx = self.ctx.clone();
        ctx.scoped("the platform step", || {
            let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("cspr platform step") });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("platform step"), timestamp_writes: None });
                pass.set_pipeline(&pipeline);
                pass.set_bind_group(0, &self.bind_group, &[]);
                pass.dispatch_workgroups(groups, 1, 1);
            }
            enc.copy_buffer_to_buffer(&self.rows_buf, 0, &self.readback, 0, row_bytes);
            if self.record_tension {
                enc.copy_buffer_to_buffer(&self.tension_buf, 0, &self.readback, row_bytes, t_bytes);
            }
            ctx.queue.submit([enc.finish()]);
            Ok(())
        })?;
        let (tx, rx) = std::sync::mpsc::channel();
        self.readback.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        ctx.wait()?;
        rx.recv()?.map_err(|e| anyhow!("mapping the platform rows on {}: {e:?}", ctx.adapter_name()))?;
        {
            let view = self.readback.slice(..).get_mapped_range().map_err(|e| anyhow!("reading the platform rows: {e:?}"))?;
            self.rows.copy_from_slice(bytemuck::cast_slice(&view[..row_bytes as usize]));
            if self.record_tension {
                let m = self.r.cables;
                let t: &[f32] = bytemuck::cast_slice(&view[row_bytes as usize..]);
                self.out.tension.resize(self.n * m, 0.0);
                self.out.tension.copy_from_slice(&t[..self.n * m]);
            }
        }
        self.readback.unmap();
        let od = pose::obs_dim(&self.r);
        let r = self.r;
        for i in 0..self.n {
            let row = self.rows[i];
            let flags = row.info[2];
            self.out.flags[i] = flags;
            self.out.reward[i] = row.out[0];
            self.out.error[i] = row.out[1];
            self.infeasible_steps += (flags & FLAG_INFEASIBLE != 0) as u64;
            let mut s = from_row(&row);
            // In f64 from the row, as `PlatformEnv` reports it from its state.
            self.angle_error[i] = pose::angle_between(&s.body.orientation(), &s.target_q);
            if flags & (FLAG_TERMINATED | FLAG_TRUNCATED) != 0 {
                Self::write_obs(&mut self.obs_row, &s, &r, &mut self.out.final_obs[i * od..(i + 1) * od]);
                s = pose::reset_state(self.seed, i as u32, s.episode + 1, &r);
                self.set_state(i, &s);
                self.rows[i].info[2] = flags;
                self.rows[i].out = row.out;
                s = from_row(&self.rows[i]);
            }
            Self::write_obs(&mut self.obs_row, &s, &r, &mut self.out.obs[i * od..(i + 1) * od]);
        }
        Ok(&self.out)
    }
}

/// The program `GpuPlatformEnv` compiles: allocation.wgsl, platform.wgsl, platform_elastic.wgsl.
pub fn program() -> String {
    format!("{ALLOCATION_WGSL}\n// ---- platform.wgsl ----\n{PLATFORM_WGSL}\n// ---- platform_elastic.wgsl ----\n{PLATFORM_ELASTIC_WGSL}")
}

impl BatchedEnv for GpuPlatformEnv {
    fn num_envs(&self) -> usize {
        self.n
    }

    fn describe(&self) -> String {
        format!("gpu ({}, {} rigid platform, {} cables)", self.ctx.adapter_name(), if self.r.dim == 2 { "planar" } else { "spatial" }, self.r.cables)
    }

    fn dim(&self) -> usize {
        self.r.dim
    }

    fn obs_dim(&self) -> usize {
        pose::obs_dim(&self.r)
    }

    fn act_dim(&self) -> usize {
        self.r.cables
    }

    fn tension_dim(&self) -> usize {
        self.r.cables
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f32>> {
        self.seed = seed;
        for i in 0..self.n {
            let s = pose::reset_state(seed, i as u32, 0, &self.r);
            self.set_state(i, &s);
        }
        Ok(self.all_obs())
    }

    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> Result<Vec<f32>> {
        self.reset_to3(&crate::env::lift_planar(starts), &crate::env::lift_planar(targets))
    }

    fn reset_to3(&mut self, starts: &[[f64; 3]], targets: &[[f64; 3]]) -> Result<Vec<f32>> {
        crate::env::check_reset_pairs(self.n, starts.len(), targets.len())?;
        for i in 0..self.n {
            let s = pose::start_state(V3::from(starts[i]), V3::from(targets[i]), 0, &self.r);
            self.set_state(i, &s);
        }
        Ok(self.all_obs())
    }

    fn step(&mut self, input: Input<'_>) -> Result<&StepOutput> {
        let (data, mode) = match input {
            Input::Actions(a) => (a, 0),
            Input::Tensions(t) => (t, 1),
        };
        let w = self.r.cables;
        if data.len() != self.n * w {
            bail!("step needs {} inputs ({} envs x {w}), got {}", self.n * w, self.n, data.len());
        }
        self.run_step(mode, Some(data))
    }

    fn set_record_tension(&mut self, on: bool) {
        self.record_tension = on;
        if !on {
            self.out.tension.clear();
        }
    }

    /// `PlatformEnv`'s layout, every f32 of the row widened exactly (so a restore gives back the
    /// same row, bit for bit).
    fn snapshot(&mut self) -> Result<EnvSnapshot> {
        let mut snap = EnvSnapshot { seed: self.seed, ..Default::default() };
        let wide = |x: &[f32]| x.iter().map(|v| *v as f64).collect::<Vec<_>>();
        for row in &self.rows {
            let q = |c: [f32; 4]| [c[3], c[0], c[1], c[2]];
            snap.state.extend(wide(&row.p[..3]));
            snap.state.extend(wide(&q(row.q)));
            snap.state.extend(wide(&row.v[..3]));
            snap.state.extend(wide(&row.w[..3]));
            snap.state.extend(wide(&row.target_p[..3]));
            snap.state.extend(wide(&q(row.target_q)));
            snap.state.extend(wide(&row.start_p[..3]));
            snap.state.extend(wide(&row.t_prev));
            snap.state.extend(wide(&row.l0));
            snap.state.extend(wide(&row.l0_rate));
            snap.step.push(row.info[0]);
            snap.episode.push(row.info[1]);
        }
        Ok(snap)
    }

    fn restore(&mut self, snap: &EnvSnapshot) -> Result<()> {
        let n = self.n;
        if snap.state.len() != n * SNAP_FLOATS || snap.step.len() != n || snap.episode.len() != n {
            bail!("snapshot holds {} environments of {} floats, this platform env has {n} of {SNAP_FLOATS}", snap.step.len(), snap.state.len() / snap.step.len().max(1));
        }
        self.seed = snap.seed;
        for i in 0..n {
            let x = &snap.state[i * SNAP_FLOATS..(i + 1) * SNAP_FLOATS];
            let f = |k: usize| x[k] as f32;
            let v = |k: usize| [f(k), f(k + 1), f(k + 2), 0.0];
            let q = |k: usize| [f(k + 1), f(k + 2), f(k + 3), f(k)];
            let cables = |k: usize| -> [f32; 8] { std::array::from_fn(|j| f(k + j)) };
            self.rows[i] = GpuPlatformRow {
                p: v(0),
                q: q(3),
                v: v(7),
                w: v(10),
                target_p: v(13),
                target_q: q(16),
                start_p: v(20),
                t_prev: cables(23),
                l0: cables(23 + MAX_M),
                l0_rate: cables(23 + 2 * MAX_M),
                info: [snap.step[i], snap.episode[i], 0, 0],
                out: [0.0; 4],
            };
        }
        self.rows_dirty = true;
        Ok(())
    }

    fn step_pd(&mut self, ctrl: &ControlConfig) -> Result<&StepOutput> {
        let mut gp = self.gp;
        gp.set_control(ctrl);
        if gp != self.gp {
            self.gp = gp;
            self.ctx.queue.write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&self.gp));
        }
        self.run_step(2, None)
    }

    fn infeasible_steps(&self) -> u64 {
        self.infeasible_steps
    }

    fn angle_errors(&self) -> Option<&[f64]> {
        Some(&self.angle_error)
    }
}
