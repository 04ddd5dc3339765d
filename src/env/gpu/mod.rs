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
pub mod actor;
pub mod layout;
pub mod program;
mod resources;
mod transfer;

pub use layout::{
    check_limits, dispatch_size, from_gpu_state, max_envs_for_limits, to_gpu_state, GpuEnvState, GpuParams, IoLayout,
    MAX_EPISODE_STEPS,
};

use super::dynamics::{Params, V2};
use super::rng;
use super::{BatchedEnv, EnvSnapshot, Input, StepOutput, ACT_DIM, FLAG_TERMINATED, FLAG_TRUNCATED, OBS_DIM};
use crate::config::{Config, ControlConfig};
use crate::gpu::GpuContext;
use layout::SECTION_ALIGN;
use resources::{create_resources, Resources};
use transfer::{fill, unpack_all, with_states};
use program::Specialisation;
use anyhow::{anyhow, bail, Context as _, Result};
use std::collections::HashMap;
use std::sync::Arc;

const DONE: u32 = FLAG_TERMINATED | FLAG_TRUNCATED;

/// Knobs of a `GpuEnv` that are not physics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GpuEnvOptions {
    /// Invocations per workgroup (the WGSL `override WG`); 64 unless tuned.
    pub workgroup_size: u32,
    /// Extra WGSL `(file name, source)` appended to the program, whose entry points
    /// [`GpuEnv::dispatch_extra`] runs on the env's buffers (benchmark and test kernels, e.g.
    /// `shaders/bench.wgsl`). None in production.
    pub extra_wgsl: Option<(&'static str, &'static str)>,
}

impl Default for GpuEnvOptions {
    fn default() -> Self {
        Self { workgroup_size: program::WORKGROUP_SIZE, extra_wgsl: None }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kernel {
    StepActions,
    StepTensions,
    StepPd,
    ResetDone,
    Reset,
    Starts,
    /// An entry point of `GpuEnvOptions::extra_wgsl`.
    Extra(&'static str),
}

impl Kernel {
    fn is_step(self) -> bool {
        matches!(self, Kernel::StepActions | Kernel::StepTensions | Kernel::StepPd)
    }
    fn entry(self) -> &'static str {
        match self {
            Kernel::StepActions | Kernel::StepTensions | Kernel::StepPd => program::ENTRY_STEP,
            Kernel::ResetDone => program::ENTRY_RESET_DONE,
            Kernel::Reset => program::ENTRY_RESET,
            Kernel::Starts => program::ENTRY_STARTS,
            Kernel::Extra(entry) => entry,
        }
    }
    fn input_mode(self) -> u32 {
        match self {
            Kernel::StepTensions => program::INPUT_TENSIONS,
            Kernel::StepPd => program::INPUT_PD,
            _ => program::INPUT_ACTIONS,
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
            Kernel::Extra(entry) => entry,
        }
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
    bind_group_layout: wgpu::BindGroupLayout,
    pipeline_layout: wgpu::PipelineLayout,
    pipelines: HashMap<(Kernel, Specialisation), wgpu::ComputePipeline>,
    out: StepOutput,
    seed: u64,
    record_tension: bool,
    /// REFERENCE of the PD pipeline for the ControlConfig of the last `step_pd`.
    pd_reference: u32,
    /// The actor on the device (`actor.rs`), once weights were uploaded.
    actor: Option<actor::DeviceActor>,
}

impl GpuEnv {
    /// `num_envs` environments on the process-wide context (`GpuContext::shared`).
    pub fn new(cfg: &Config, num_envs: usize) -> Result<Self> {
        Self::with_context(GpuContext::shared()?, cfg, num_envs, GpuEnvOptions::default())
    }

    /// On a given context (tests hand in their own).
    pub fn with_context(ctx: Arc<GpuContext>, cfg: &Config, num_envs: usize, opts: GpuEnvOptions) -> Result<Self> {
        if !cfg.robot.is_planar_two_cable() {
            bail!("{}", crate::env::gpu_refusal(cfg));
        }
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
        if prm.episode_steps > MAX_EPISODE_STEPS {
            bail!(
                "task.episode_steps = {} is above the gpu backend's {} (its step counter shares a word with the flags)",
                prm.episode_steps,
                MAX_EPISODE_STEPS
            );
        }
        let mut gp = GpuParams::new(&prm, num_envs as u32);
        gp.set_control(&cfg.control);
        let layout = IoLayout::new(n, SECTION_ALIGN.max(limits.min_storage_buffer_offset_alignment as u64));
        let dev = &ctx.device;
        let mapped = ctx.mappable_primary;

        let Resources { params_buf, input_buf, upload, io_buf, readback, starts_buf, bind_group, bind_group_layout, pipeline_layout } =
            ctx.validated("creating the gpu env buffers and pipeline layout", || create_resources(dev, layout, n, mapped))?;
        let source = program::shader_source(opts.extra_wgsl);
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
            bind_group_layout,
            pipeline_layout,
            pipelines: HashMap::new(),
            out,
            seed: 0,
            record_tension: false,
            pd_reference: program::reference_constant(cfg.control.reference),
            actor: None,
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
            let consts = program::override_constants(&self.prm, key.1);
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

    fn states_range(&self) -> std::ops::Range<u64> {
        self.layout.states..self.layout.states_end()
    }

    /// Dispatch `k` once over all environments, then read back the states and build all
    /// observations.
    fn dispatch_and_observe(&mut self, k: Kernel) -> Result<Vec<f32>> {
        self.ctx.clone().scoped(k.label(), || self.dispatch_and_observe_unscoped(k))
    }

    fn dispatch_and_observe_unscoped(&mut self, k: Kernel) -> Result<Vec<f32>> {
        self.flush_params();
        let mut enc = self.encoder(k.label());
        self.encode(&mut enc, k, self.n as u64, 1)?;
        let (obs_mode, gp) = (self.prm.observation, self.gp);
        self.submit_and_read(enc, self.states_range(), |b| {
            with_states(b, |st| st.iter().flat_map(|s| layout::observe(s, obs_mode, &gp)).collect())
        })
    }

    /// One step with kernel `k` on `inputs` (none for the PD controller), read back into
    /// `self.out`.
    fn run_step(&mut self, k: Kernel, inputs: Option<&[f32]>) -> Result<&StepOutput> {
        self.ctx.clone().scoped(k.label(), || self.run_step_unscoped(k, inputs))?;
        Ok(&self.out)
    }

    fn run_step_unscoped(&mut self, k: Kernel, inputs: Option<&[f32]>) -> Result<()> {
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
        res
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
                        out.obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&layout::observe(&st[i], obs_mode, &gp));
                    }
                }
            })
        })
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
        self.ctx.clone().scoped("reading the env states", || {
            let enc = self.encoder("cspr read states");
            self.submit_and_read(enc, self.states_range(), bytemuck::pod_collect_to_vec::<u8, GpuEnvState>)
        })
    }

    /// Overwrite every environment's f32 state (tests, restore); returns the observations.
    /// The PD controller's episode starts become the current positions.
    pub fn write_states(&mut self, states: &[GpuEnvState]) -> Result<Vec<f32>> {
        if states.len() != self.n {
            bail!("write_states needs {} states, got {}", self.n, states.len());
        }
        self.ctx.clone().scoped("writing the env states", || {
            self.ctx.queue.write_buffer(&self.io_buf, self.layout.states, bytemuck::cast_slice(states));
            self.dispatch_and_observe_unscoped(Kernel::Starts)
        })
    }

    /// Runs entry point `entry` of `GpuEnvOptions::extra_wgsl` over all environments,
    /// `dispatches` times in one submission, with the uniform's `aux` word set to `aux` (and
    /// restored after); waits for the device. Benchmark and test kernels use this; the production
    /// program has none.
    pub fn dispatch_extra(&mut self, entry: &'static str, aux: u32, dispatches: u32) -> Result<()> {
        let saved = self.gp.aux;
        self.gp.aux = aux;
        self.params_dirty = true;
        let r = self.ctx.clone().scoped(&format!("the extra kernel `{entry}`"), || {
            self.flush_params();
            let mut enc = self.encoder(entry);
            self.encode(&mut enc, Kernel::Extra(entry), self.n as u64, dispatches)?;
            let idx = self.ctx.queue.submit([enc.finish()]);
            self.ctx.wait_for(idx)
        });
        self.gp.aux = saved;
        self.params_dirty = true;
        r
    }

    /// Sets the uniform's seed (for extra kernels that read it); the env's own seed, used by
    /// auto-resets, is restored by the next `reset` or `restore`.
    pub fn set_uniform_seed(&mut self, seed: u64) {
        self.gp.set_seed(seed);
        self.params_dirty = true;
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
        crate::env::check_reset_pairs(n, starts.len(), targets.len())?;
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
        self.pd_reference = program::reference_constant(ctrl.reference);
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
        if let Some(s) = snap.step.iter().find(|&&s| s > MAX_EPISODE_STEPS) {
            bail!("snapshot step counter {s} above the gpu backend's {}", MAX_EPISODE_STEPS);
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

