//! The `gpu` backend: the batched env as WGSL compute kernels through wgpu, f32 state.
//!
//! Semantics are those of `CpuEnv` (same counter-based reset RNG, auto-reset, `reset_to`,
//! snapshot/restore), at f32 precision. Buffers and pipelines are created once (pipelines on
//! first use of a kernel); a step writes the inputs, dispatches one kernel and reads back:
//!
//! * one io buffer holds, in 256-byte aligned sections, the rows [N] (48 bytes: the state and the
//!   last step's flags, reward, error) | tension [N*2] f32;
//! * every step reads back the rows in one range (and tension when recording); the observation
//!   is built on the host from the state (`shader::observe`, the WGSL `observation` in the same
//!   f32 operations), which keeps the kernel's storage traffic (a loop over the SIMD lanes per
//!   access on lavapipe) to 3 vec4 loads and 3 stores;
//! * only when some flag says an episode ended: the final observations are those rows, then
//!   `reset_done_main` resets those environments and their new states are read back.
//!
//! On unified-memory adapters (cpu, integrated; `GpuContext::mappable_primary`) the io and input
//! buffers are themselves mappable: the host writes the inputs and reads the rows where the
//! kernel reads and writes them, no copy. Elsewhere the inputs go through a mapped upload buffer
//! and the rows through a staging buffer, one `copy_buffer_to_buffer` each way, in the step's
//! single submission. Nothing is allocated per step (`queue.write_buffer` would allocate a
//! staging buffer per call).
use super::dynamics::{Params, V2};
use super::rng;
use super::{BatchedEnv, EnvSnapshot, Input, StepOutput, ACT_DIM, FLAG_TERMINATED, FLAG_TRUNCATED, OBS_DIM};
use crate::config::{Config, ControlConfig, Observation};
use crate::gpu::shader::{self, GpuEnvState, GpuParams, Specialisation};
use crate::gpu::GpuContext;
use anyhow::{anyhow, bail, Context as _, Result};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

/// Bytes per environment of each binding.
const STATE_BYTES: u64 = std::mem::size_of::<GpuEnvState>() as u64;
const INPUT_BYTES: u64 = (ACT_DIM * 4) as u64;
const TENSION_BYTES: u64 = (ACT_DIM * 4) as u64;
const START_BYTES: u64 = 8;
/// Section alignment inside the io buffer (>= every adapter's storage offset alignment).
const SECTION_ALIGN: u64 = 256;

const DONE: u32 = FLAG_TERMINATED | FLAG_TRUNCATED;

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

/// Knobs of a `GpuEnv` that are not physics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GpuEnvOptions {
    /// Invocations per workgroup (the WGSL `override WG`); 64 unless tuned.
    pub workgroup_size: u32,
}

impl Default for GpuEnvOptions {
    fn default() -> Self {
        Self { workgroup_size: shader::WORKGROUP_SIZE }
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
fn check_limits(n: u64, limits: &wgpu::Limits, wg: u32) -> std::result::Result<(), String> {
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
    if limits.max_storage_buffers_per_shader_stage < shader::STORAGE_BINDINGS {
        return Err(format!(
            "the kernels bind {} storage buffers, above max_storage_buffers_per_shader_stage = {}",
            shader::STORAGE_BINDINGS,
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
    let wg = shader::WORKGROUP_SIZE.min(limits.max_compute_invocations_per_workgroup).max(1);
    if check_limits(1, limits, wg).is_err() {
        return 0;
    }
    let (mut lo, mut hi) = (1u64, u32::MAX as u64);
    while lo < hi {
        let mid = lo + (hi - lo + 1) / 2;
        if check_limits(mid, limits, wg).is_ok() {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    lo as usize
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kernel {
    StepActions,
    StepTensions,
    StepPd,
    ResetDone,
    Reset,
    Starts,
    Bench,
    Rng,
}

impl Kernel {
    fn is_step(self) -> bool {
        matches!(self, Kernel::StepActions | Kernel::StepTensions | Kernel::StepPd)
    }
    fn entry(self) -> &'static str {
        match self {
            Kernel::StepActions | Kernel::StepTensions | Kernel::StepPd => shader::ENTRY_STEP,
            Kernel::ResetDone => shader::ENTRY_RESET_DONE,
            Kernel::Reset => shader::ENTRY_RESET,
            Kernel::Starts => shader::ENTRY_STARTS,
            Kernel::Bench => shader::ENTRY_BENCH,
            Kernel::Rng => shader::ENTRY_RNG,
        }
    }
    fn input_mode(self) -> u32 {
        match self {
            Kernel::StepTensions => shader::INPUT_TENSIONS,
            Kernel::StepPd => shader::INPUT_PD,
            _ => shader::INPUT_ACTIONS,
        }
    }
    fn label(self) -> &'static str {
        match self {
            Kernel::StepActions => "cspr step (actions)",
            Kernel::StepTensions => "cspr step (tensions)",
            Kernel::StepPd => "cspr step (pd controller)",
            Kernel::ResetDone => "cspr auto-reset",
            Kernel::Reset => "cspr reset",
            Kernel::Starts => "cspr episode starts",
            Kernel::Bench => "cspr bench step loop",
            Kernel::Rng => "cspr rng draws",
        }
    }
}

fn entry(binding: u32, resource: wgpu::BindingResource<'_>) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource }
}

/// Output slices of a range of environments.
struct OutRows<'a> {
    obs: &'a mut [f32],
    reward: &'a mut [f32],
    error: &'a mut [f32],
    flags: &'a mut [u32],
    final_obs: &'a mut [f32],
}

/// Observations, rewards, errors and flags of the rows read back; the final observation of
/// every environment whose episode ended. True if some episode ended.
fn unpack_rows(st: &[GpuEnvState], out: OutRows<'_>, obs_mode: Observation, gp: &GpuParams) -> bool {
    let mut any_done = false;
    for (i, (s, row)) in st.iter().zip(out.obs.chunks_exact_mut(OBS_DIM)).enumerate() {
        row.copy_from_slice(&shader::observe(s, obs_mode, gp));
        out.reward[i] = s.reward;
        out.error[i] = s.error;
        let flags = s.flags();
        out.flags[i] = flags;
        if flags & DONE != 0 {
            out.final_obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(row);
            any_done = true;
        }
    }
    any_done
}

fn unpack_all(st: &[GpuEnvState], out: &mut StepOutput, obs_mode: Observation, gp: &GpuParams) -> bool {
    let rows = OutRows {
        obs: &mut out.obs,
        reward: &mut out.reward,
        error: &mut out.error,
        flags: &mut out.flags,
        final_obs: &mut out.final_obs,
    };
    unpack_rows(st, rows, obs_mode, gp)
}

/// Copy `src` bytes into the f32/u32 slice `dst` (same length in bytes).
fn fill<T: bytemuck::Pod>(dst: &mut [T], src: &[u8]) {
    bytemuck::cast_slice_mut::<T, u8>(dst).copy_from_slice(src);
}

/// The device states in `bytes` (a mapped range), without a copy when aligned.
fn with_states<R>(bytes: &[u8], f: impl FnOnce(&[GpuEnvState]) -> R) -> R {
    match bytemuck::try_cast_slice::<u8, GpuEnvState>(bytes) {
        Ok(states) => f(states),
        Err(_) => f(&bytemuck::pod_collect_to_vec::<u8, GpuEnvState>(bytes)),
    }
}

pub struct GpuEnv {
    ctx: Arc<GpuContext>,
    prm: Params,
    gp: GpuParams,
    params_dirty: bool,
    n: usize,
    wg: u32,
    groups: (u32, u32),
    layout: IoLayout,
    params_buf: wgpu::Buffer,
    input_buf: wgpu::Buffer,
    /// Mappable staging buffer the inputs are written into on the copy path (on the mapped path
    /// the input buffer itself is mapped: None).
    upload: Option<wgpu::Buffer>,
    /// Rows | error | tension (sections bound separately).
    io_buf: wgpu::Buffer,
    /// Staging buffer of the copy path (None on the mapped path).
    readback: Option<wgpu::Buffer>,
    _starts_buf: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    module: wgpu::ShaderModule,
    pipeline_layout: wgpu::PipelineLayout,
    pipelines: HashMap<(Kernel, Specialisation), wgpu::ComputePipeline>,
    out: StepOutput,
    seed: u64,
    record_tension: bool,
    /// REFERENCE of the PD pipeline for the ControlConfig of the last `step_pd`.
    pd_reference: u32,
}

impl GpuEnv {
    /// `num_envs` environments on the process-wide context (`GpuContext::shared`).
    pub fn new(cfg: &Config, num_envs: usize) -> Result<Self> {
        Self::with_context(GpuContext::shared()?, cfg, num_envs, GpuEnvOptions::default())
    }

    /// On a given context (tests hand in their own).
    pub fn with_context(ctx: Arc<GpuContext>, cfg: &Config, num_envs: usize, opts: GpuEnvOptions) -> Result<Self> {
        let adapter = ctx.adapter_name();
        if num_envs == 0 {
            bail!("num_envs must be at least 1");
        }
        let limits = ctx.device.limits();
        let wg = opts.workgroup_size;
        if wg == 0 {
            bail!("workgroup_size must be at least 1");
        }
        let n = num_envs as u64;
        if let Err(why) = check_limits(n, &limits, wg) {
            bail!(
                "the gpu backend cannot serve {num_envs} environments on {adapter}: {why}; at most {} fit here",
                max_envs_for_limits(&limits)
            );
        }
        let groups = dispatch_size(n, wg, limits.max_compute_workgroups_per_dimension)
            .ok_or_else(|| anyhow!("{num_envs} environments exceed the dispatch grid of {adapter}"))?;
        let prm = Params::from_config(cfg);
        if prm.episode_steps > shader::MAX_EPISODE_STEPS {
            bail!(
                "task.episode_steps = {} is above the gpu backend's {} (its step counter shares a word with the flags)",
                prm.episode_steps,
                shader::MAX_EPISODE_STEPS
            );
        }
        let mut gp = GpuParams::new(&prm, num_envs as u32);
        gp.set_control(&cfg.control);
        let layout = IoLayout::new(n, SECTION_ALIGN.max(limits.min_storage_buffer_offset_alignment as u64));
        let dev = &ctx.device;
        let mapped = ctx.mappable_primary;

        let created = ctx.validated("creating the gpu env buffers and pipeline layout", || {
            let params_buf = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("cspr params (uniform)"),
                size: std::mem::size_of::<GpuParams>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            // Inputs are written through a persistent mapping every step (queue.write_buffer
            // would allocate a staging buffer per call).
            let input_usage = if mapped {
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::MAP_WRITE
            } else {
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST
            };
            let input_buf = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("cspr step inputs"),
                size: INPUT_BYTES * n,
                usage: input_usage,
                mapped_at_creation: false,
            });
            let upload = (!mapped).then(|| {
                dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("cspr input upload staging"),
                    size: INPUT_BYTES * n,
                    usage: wgpu::BufferUsages::MAP_WRITE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                })
            });
            let mut io_usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
            if mapped {
                io_usage |= wgpu::BufferUsages::MAP_READ;
            }
            let io_buf = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("cspr states and step outputs"),
                size: layout.total,
                usage: io_usage,
                mapped_at_creation: false,
            });
            let readback = (!mapped).then(|| {
                dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("cspr readback staging"),
                    size: layout.tension_end(),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            });
            let starts_buf = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("cspr episode starts"),
                size: START_BYTES * n,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            });
            let storage = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            };
            let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("cspr env bind group layout"),
                entries: &[
                    wgpu::BindGroupLayoutEntry {
                        binding: shader::BINDING_PARAMS,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: wgpu::BindingType::Buffer {
                            ty: wgpu::BufferBindingType::Uniform,
                            has_dynamic_offset: false,
                            min_binding_size: wgpu::BufferSize::new(std::mem::size_of::<GpuParams>() as u64),
                        },
                        count: None,
                    },
                    storage(shader::BINDING_STATES, false),
                    storage(shader::BINDING_INPUTS, true),
                    storage(shader::BINDING_TENSION, false),
                    storage(shader::BINDING_STARTS, false),
                ],
            });
            let section = |offset: u64, size: u64| {
                wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &io_buf,
                    offset,
                    size: wgpu::BufferSize::new(size),
                })
            };
            let bind_group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("cspr env bind group"),
                layout: &bgl,
                entries: &[
                    entry(shader::BINDING_PARAMS, params_buf.as_entire_binding()),
                    entry(shader::BINDING_STATES, section(layout.states, STATE_BYTES * n)),
                    entry(shader::BINDING_INPUTS, input_buf.as_entire_binding()),
                    entry(shader::BINDING_TENSION, section(layout.tension, TENSION_BYTES * n)),
                    entry(shader::BINDING_STARTS, starts_buf.as_entire_binding()),
                ],
            });
            let pipeline_layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("cspr env pipeline layout"),
                bind_group_layouts: &[Some(&bgl)],
                immediate_size: 0,
            });
            (params_buf, input_buf, upload, io_buf, readback, starts_buf, bind_group, pipeline_layout)
        })?;
        let (params_buf, input_buf, upload, io_buf, readback, starts_buf, bind_group, pipeline_layout) = created;
        let source = shader::shader_source();
        let module = ctx.validated("compiling shaders/{rng,physics,control,step}.wgsl", || {
            dev.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("cspr env shaders"),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            })
        })?;
        let out = StepOutput::zeroed(num_envs);
        let mut env = Self {
            ctx,
            prm,
            gp,
            params_dirty: true,
            n: num_envs,
            wg,
            groups,
            layout,
            params_buf,
            input_buf,
            upload,
            io_buf,
            readback,
            _starts_buf: starts_buf,
            bind_group,
            module,
            pipeline_layout,
            pipelines: HashMap::new(),
            out,
            seed: 0,
            record_tension: false,
            pd_reference: shader::reference_constant(cfg.control.reference),
        };
        env.reset(0)?;
        Ok(env)
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    pub fn params(&self) -> &Params {
        &self.prm
    }

    /// The uniform as uploaded.
    pub fn gpu_params(&self) -> &GpuParams {
        &self.gp
    }

    /// True when the kernel writes straight into host-mapped memory (no staging copy).
    pub fn is_mapped_path(&self) -> bool {
        self.readback.is_none()
    }

    pub fn workgroup_size(&self) -> u32 {
        self.wg
    }

    /// The specialisation kernel `k` runs with now.
    fn specialisation(&self, k: Kernel) -> Specialisation {
        Specialisation {
            workgroup_size: self.wg,
            input_mode: k.input_mode(),
            record_tension: k.is_step() && self.record_tension,
            reference: if k == Kernel::StepPd { self.pd_reference } else { 0 },
        }
    }

    /// The pipeline of kernel `k` as specialised now, created on first use.
    fn pipeline(&mut self, k: Kernel) -> Result<&wgpu::ComputePipeline> {
        let key = (k, self.specialisation(k));
        if !self.pipelines.contains_key(&key) {
            let consts = shader::override_constants(&self.prm, key.1);
            let ctx = self.ctx.clone();
            let (module, layout) = (&self.module, &self.pipeline_layout);
            let p = ctx.validated(&format!("creating the pipeline `{}` ({})", k.label(), k.entry()), || {
                ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(k.label()),
                    layout: Some(layout),
                    module,
                    entry_point: Some(k.entry()),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &consts,
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
            })?;
            self.pipelines.insert(key, p);
        }
        self.pipelines.get(&key).ok_or_else(|| anyhow!("pipeline {} missing", k.label()))
    }

    fn flush_params(&mut self) {
        if self.params_dirty {
            self.ctx.queue.write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&self.gp));
            self.params_dirty = false;
        }
    }

    /// Record `dispatches` dispatches of kernel `k` over `invocations` into `enc`.
    fn encode(&mut self, enc: &mut wgpu::CommandEncoder, k: Kernel, invocations: u64, dispatches: u32) -> Result<()> {
        let groups = if invocations == self.n as u64 {
            self.groups
        } else {
            dispatch_size(invocations, self.wg, self.ctx.device.limits().max_compute_workgroups_per_dimension)
                .ok_or_else(|| anyhow!("{invocations} invocations exceed the dispatch grid"))?
        };
        let pipeline = self.pipeline(k)?.clone();
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(k.label()), timestamp_writes: None });
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        for _ in 0..dispatches {
            pass.dispatch_workgroups(groups.0, groups.1, 1);
        }
        Ok(())
    }

    fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// Map `range` of `buf` and wait for it, after submission `after` if given (the buffer is
    /// idle otherwise). Waits for this env's own work only, not for other threads' sharing the
    /// device.
    fn map_wait(
        &self,
        buf: &wgpu::Buffer,
        range: std::ops::Range<u64>,
        mode: wgpu::MapMode,
        after: Option<wgpu::SubmissionIndex>,
    ) -> Result<()> {
        let state = Arc::new(AtomicU8::new(0));
        let s2 = state.clone();
        buf.slice(range).map_async(mode, move |r| {
            s2.store(if r.is_ok() { 1 } else { 2 }, Ordering::Release);
        });
        if let Some(idx) = after {
            self.ctx.wait_for(idx)?;
        }
        // Callbacks run in whichever thread polls: with envs sharing the device across threads,
        // another thread's poll may have taken this callback and not run it yet, so poll again
        // until it has.
        let t0 = std::time::Instant::now();
        loop {
            if state.load(Ordering::Acquire) == 0 {
                self.ctx.poll()?;
            }
            match state.load(Ordering::Acquire) {
                1 => return Ok(()),
                2 => {
                    self.ctx.check_errors()?;
                    bail!("mapping a buffer failed on {}", self.ctx.adapter_name())
                }
                _ if t0.elapsed() > std::time::Duration::from_secs(120) => {
                    bail!("mapping a buffer did not complete in 120 s on {}", self.ctx.adapter_name())
                }
                _ => std::thread::yield_now(),
            }
        }
    }

    /// Submit `enc` (after copying io[range] into the staging buffer on the copy path), map the
    /// bytes of `range` and hand them to `f`.
    fn submit_and_read<T>(
        &self,
        mut enc: wgpu::CommandEncoder,
        range: std::ops::Range<u64>,
        f: impl FnOnce(&[u8]) -> T,
    ) -> Result<T> {
        let (buf, map_range) = match &self.readback {
            Some(rb) => {
                enc.copy_buffer_to_buffer(&self.io_buf, range.start, rb, 0, range.end - range.start);
                (rb, 0..range.end - range.start)
            }
            None => (&self.io_buf, range),
        };
        let idx = self.ctx.queue.submit([enc.finish()]);
        self.map_wait(buf, map_range.clone(), wgpu::MapMode::Read, Some(idx))?;
        let result = {
            let view = buf
                .slice(map_range)
                .get_mapped_range()
                .map_err(|e| anyhow!("reading mapped gpu memory on {}: {e:?}", self.ctx.adapter_name()))?;
            f(&view)
        };
        buf.unmap();
        self.ctx.check_errors()?;
        Ok(result)
    }

    fn states_range(&self) -> std::ops::Range<u64> {
        self.layout.states..self.layout.states_end()
    }

    /// Dispatch `k` once over all environments, then read back the states and build all
    /// observations.
    fn dispatch_and_observe(&mut self, k: Kernel) -> Result<Vec<f32>> {
        self.flush_params();
        let mut enc = self.encoder(k.label());
        self.encode(&mut enc, k, self.n as u64, 1)?;
        let (obs_mode, gp) = (self.prm.observation, self.gp);
        self.submit_and_read(enc, self.states_range(), |b| {
            with_states(b, |st| st.iter().flat_map(|s| shader::observe(s, obs_mode, &gp)).collect())
        })
    }

    /// One step with kernel `k` on `inputs` (none for the PD controller), read back into
    /// `self.out`.
    fn run_step(&mut self, k: Kernel, inputs: Option<&[f32]>) -> Result<&StepOutput> {
        self.flush_params();
        let n = self.n;
        let mut enc = self.encoder("cspr step");
        if let Some(data) = inputs {
            self.write_inputs(data, &mut enc)?;
        }
        self.encode(&mut enc, k, n as u64, 1)?;
        let lay = self.layout;
        let end = if self.record_tension { lay.tension_end() } else { lay.main_end() };
        let record = self.record_tension;
        let (obs_mode, gp) = (self.prm.observation, self.gp);
        let mut out = std::mem::take(&mut self.out);
        let res = self.submit_and_read(enc, 0..end, |b| {
            if record {
                let t = lay.tension as usize;
                out.tension.resize(n * ACT_DIM, 0.0);
                fill(&mut out.tension, &b[t..t + n * ACT_DIM * 4]);
            }
            with_states(&b[..lay.states_end() as usize], |st| unpack_all(st, &mut out, obs_mode, &gp))
        });
        let res = res.and_then(|any_done| if any_done { self.auto_reset(&mut out) } else { Ok(()) });
        self.out = out;
        res.map(|_| &self.out)
    }

    /// Reset the environments whose episode ended (flags in `out`) and put their new
    /// observations into `out.obs`.
    fn auto_reset(&mut self, out: &mut StepOutput) -> Result<()> {
        let mut enc = self.encoder("cspr auto-reset");
        self.encode(&mut enc, Kernel::ResetDone, self.n as u64, 1)?;
        let (obs_mode, gp) = (self.prm.observation, self.gp);
        self.submit_and_read(enc, self.states_range(), |b| {
            with_states(b, |st| {
                for (i, f) in out.flags.iter().enumerate() {
                    if f & DONE != 0 {
                        out.obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&shader::observe(&st[i], obs_mode, &gp));
                    }
                }
            })
        })
    }

    /// Write the step inputs through the mapped input (or upload) buffer; on the copy path the
    /// copy into the input buffer is recorded into `enc`.
    fn write_inputs(&self, data: &[f32], enc: &mut wgpu::CommandEncoder) -> Result<()> {
        let size = INPUT_BYTES * self.n as u64;
        let buf = self.upload.as_ref().unwrap_or(&self.input_buf);
        self.map_wait(buf, 0..size, wgpu::MapMode::Write, None)?;
        {
            let mut view = buf
                .slice(0..size)
                .get_mapped_range_mut()
                .map_err(|e| anyhow!("writing mapped gpu memory on {}: {e:?}", self.ctx.adapter_name()))?;
            view.copy_from_slice(bytemuck::cast_slice(data));
        }
        buf.unmap();
        if let Some(up) = &self.upload {
            enc.copy_buffer_to_buffer(up, 0, &self.input_buf, 0, size);
        }
        Ok(())
    }

    fn check_inputs(&self, data: &[f32]) -> Result<()> {
        let n = self.n;
        if data.len() != n * ACT_DIM {
            bail!("step needs {} inputs ({} envs x {}), got {}", n * ACT_DIM, n, ACT_DIM, data.len());
        }
        Ok(())
    }

    /// The f32 state of every environment as stored on the device.
    pub fn read_states(&mut self) -> Result<Vec<GpuEnvState>> {
        let enc = self.encoder("cspr read states");
        self.submit_and_read(enc, self.states_range(), bytemuck::pod_collect_to_vec::<u8, GpuEnvState>)
    }

    /// Overwrite every environment's f32 state (tests, restore); returns the observations.
    /// The PD controller's episode starts become the current positions.
    pub fn write_states(&mut self, states: &[GpuEnvState]) -> Result<Vec<f32>> {
        if states.len() != self.n {
            bail!("write_states needs {} states, got {}", self.n, states.len());
        }
        self.ctx.queue.write_buffer(&self.io_buf, self.layout.states, bytemuck::cast_slice(states));
        self.dispatch_and_observe(Kernel::Starts)
    }

    /// Draws `draw_u32(seed, env, episode, k)` computed on the device for every env and
    /// k = 0..4, in that order (tests hold them against `env::rng`). The env's state is kept.
    pub fn rng_draws(&mut self, seed: u64, episode: u32) -> Result<Vec<u32>> {
        let keep = self.read_states()?;
        let saved = self.gp;
        self.gp.set_seed(seed);
        self.gp.aux = episode;
        self.params_dirty = true;
        self.flush_params();
        let n = self.n as u64;
        let mut enc = self.encoder("cspr rng draws");
        let range = self.states_range();
        let r = self.encode(&mut enc, Kernel::Rng, n, 1).and_then(|_| {
            self.submit_and_read(enc, range, |b| {
                with_states(b, |st| {
                    st.iter().flat_map(|s| [s.target[0].to_bits(), s.target[1].to_bits(), s.step_flags, s.episode]).collect()
                })
            })
        });
        self.gp = saved;
        self.params_dirty = true;
        self.ctx.queue.write_buffer(&self.io_buf, self.layout.states, bytemuck::cast_slice(&keep));
        r
    }

    /// Benchmark entry: `steps` steps of every environment with actions generated on the
    /// device (`bench_action` in step.wgsl), `steps_per_dispatch` steps per invocation with the
    /// state in registers, all dispatches in one submission per chunk size, nothing read back;
    /// waits for the device at the end. Full step semantics (walls, reward, auto-reset). The
    /// step outputs on the device hold the sums of the last dispatch afterwards.
    pub fn step_kernel_only(&mut self, steps: u32, steps_per_dispatch: u32) -> Result<()> {
        let k = steps_per_dispatch.clamp(1, steps.max(1));
        let full = steps / k;
        let rem = steps % k;
        let saved = self.gp.aux;
        let mut last = None;
        for (count, per) in [(full, k), (u32::from(rem > 0), rem)] {
            if count == 0 {
                continue;
            }
            self.gp.aux = per;
            self.params_dirty = true;
            self.flush_params();
            let mut enc = self.encoder("cspr bench steps");
            self.encode(&mut enc, Kernel::Bench, self.n as u64, count)?;
            last = Some(self.ctx.queue.submit([enc.finish()]));
        }
        self.gp.aux = saved;
        self.params_dirty = true;
        if let Some(idx) = last {
            self.ctx.wait_for(idx)?;
        }
        self.ctx.check_errors()
    }

    /// Benchmark entry: `steps` dispatches of the per-step kernel (`step_main` on the actions in
    /// the input buffer, no auto-reset), one submission, nothing read back; waits at the end.
    pub fn step_dispatch_only(&mut self, steps: u32) -> Result<()> {
        self.flush_params();
        let mut enc = self.encoder("cspr step dispatches");
        self.encode(&mut enc, Kernel::StepActions, self.n as u64, steps)?;
        let idx = self.ctx.queue.submit([enc.finish()]);
        self.ctx.wait_for(idx)?;
        self.ctx.check_errors()
    }

    /// The outputs of the last step.
    pub fn last_output(&self) -> &StepOutput {
        &self.out
    }
}

impl BatchedEnv for GpuEnv {
    fn num_envs(&self) -> usize {
        self.n
    }

    fn describe(&self) -> String {
        format!("gpu ({}, {:?})", self.ctx.info.name, self.ctx.info.backend)
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f32>> {
        self.seed = seed;
        self.gp.set_seed(seed);
        self.params_dirty = true;
        self.dispatch_and_observe(Kernel::Reset).context("gpu reset")
    }

    fn reset_to(&mut self, starts: &[[f64; 2]], targets: &[[f64; 2]]) -> Result<Vec<f32>> {
        let n = self.n;
        if starts.len() != n || targets.len() != n {
            bail!("reset_to needs {n} starts and targets, got {} and {}", starts.len(), targets.len());
        }
        let prm = self.prm;
        let states: Vec<GpuEnvState> = (0..n)
            .map(|i| to_gpu_state(&rng::start_state(V2::from(starts[i]), V2::from(targets[i]), 0, &prm)))
            .collect();
        self.write_states(&states)
    }

    fn step(&mut self, input: Input<'_>) -> Result<&StepOutput> {
        let (data, k) = match input {
            Input::Actions(a) => (a, Kernel::StepActions),
            Input::Tensions(t) => (t, Kernel::StepTensions),
        };
        self.check_inputs(data)?;
        self.run_step(k, Some(data))
    }

    fn step_pd(&mut self, ctrl: &ControlConfig) -> Result<&StepOutput> {
        self.pd_reference = shader::reference_constant(ctrl.reference);
        let mut gp = self.gp;
        gp.set_control(ctrl);
        if gp != self.gp {
            self.gp = gp;
            self.params_dirty = true;
        }
        self.run_step(Kernel::StepPd, None)
    }

    fn set_record_tension(&mut self, on: bool) {
        self.record_tension = on;
        if !on {
            self.out.tension.clear();
        }
    }

    fn snapshot(&mut self) -> Result<EnvSnapshot> {
        let states = self.read_states()?;
        let mut snap = EnvSnapshot { seed: self.seed, ..Default::default() };
        snap.state.reserve(states.len() * 8);
        for s in &states {
            let e = from_gpu_state(s);
            snap.state.extend_from_slice(&[e.p.x, e.p.y, e.v.x, e.v.y, e.a.x, e.a.y, e.target.x, e.target.y]);
            snap.step.push(s.step());
            snap.episode.push(s.episode);
        }
        Ok(snap)
    }

    /// Exact for snapshots of a `GpuEnv` (their f64 values are f32 values widened); others are
    /// rounded to f32.
    fn restore(&mut self, snap: &EnvSnapshot) -> Result<()> {
        let n = self.n;
        if snap.state.len() != n * 8 || snap.step.len() != n || snap.episode.len() != n {
            bail!("snapshot holds {} environments, this env has {n}", snap.step.len());
        }
        if let Some(s) = snap.step.iter().find(|&&s| s > shader::MAX_EPISODE_STEPS) {
            bail!("snapshot step counter {s} above the gpu backend's {}", shader::MAX_EPISODE_STEPS);
        }
        self.seed = snap.seed;
        self.gp.set_seed(snap.seed);
        self.params_dirty = true;
        let states: Vec<GpuEnvState> = (0..n)
            .map(|i| {
                let x = &snap.state[i * 8..(i + 1) * 8];
                let f = |k: usize| x[k] as f32;
                GpuEnvState {
                    p: [f(0), f(1)],
                    v: [f(2), f(3)],
                    target: [f(6), f(7)],
                    step_flags: snap.step[i],
                    episode: snap.episode[i],
                    a: [f(4), f(5)],
                    reward: 0.0,
                    error: 0.0,
                }
            })
            .collect();
        self.write_states(&states).map(|_| ())
    }
}

/// An f64 reference state rounded to the device's f32 state.
pub fn to_gpu_state(s: &super::dynamics::EnvState) -> GpuEnvState {
    let f = |v: V2| [v.x as f32, v.y as f32];
    GpuEnvState {
        p: f(s.p),
        v: f(s.v),
        target: f(s.target),
        step_flags: s.step & shader::MAX_EPISODE_STEPS,
        episode: s.episode,
        a: f(s.a),
        reward: 0.0,
        error: 0.0,
    }
}

/// A device state widened to the f64 reference state (exact).
pub fn from_gpu_state(s: &GpuEnvState) -> super::dynamics::EnvState {
    let w = |v: [f32; 2]| V2::new(v[0] as f64, v[1] as f64);
    super::dynamics::EnvState {
        p: w(s.p),
        v: w(s.v),
        a: w(s.a),
        target: w(s.target),
        step: s.step(),
        episode: s.episode,
    }
}

/// The observation the gpu backend reports for a device state (`shader::observe`).
pub fn observe_state(s: &GpuEnvState, observation: Observation, gp: &GpuParams) -> [f32; OBS_DIM] {
    shader::observe(s, observation, gp)
}
