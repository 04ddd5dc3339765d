//! The SAC actor inside the rollout on the device (issue 30 item 3): `shaders/actor.wgsl`
//! steps every environment K times with the actor's forward, the tanh-squashed Gaussian sample
//! (noise from the counter RNG: `cpu::actor_noise` is its host twin), the action mapping,
//! the physics and the auto-reset of the per-step path, and writes the K steps' transitions to
//! one device buffer read back in one copy (on unified memory, mapped: no copy).
//!
//! The weights live in a storage buffer written when the policy changes ([`GpuEnv::set_actor`]),
//! not per step. The kernel is its own module (the env program, a header of the network's
//! sizes, `actor.wgsl`) with its own bind group 1 beside the env's group 0, so the env's
//! production program is unchanged. The paper robot only (8 observations, 2 actions), an actor
//! of two hidden layers (SAC's shapes); `cpu::rollout_host` is the same schedule with the actor
//! on the host, on any backend.
use super::{program, GpuEnv, Kernel};
use crate::config::Activation;
use crate::env::cpu::Transitions;
use crate::env::{ACT_DIM, OBS_DIM};
use anyhow::{anyhow, bail, ensure, Result};
use bytemuck::{Pod, Zeroable};
use std::collections::HashMap;

/// The shader file of the kernel.
pub const ACTOR_WGSL: &str = include_str!("../../../shaders/actor.wgsl");

/// Entry points of `actor.wgsl`.
const ENTRY_STEP: &str = "actor_step_main";
const ENTRY_FORWARD: &str = "actor_forward_main";

/// vec4s per transition in the device buffer (actor.wgsl `TRANSITION_VEC4S`).
const TRANSITION_VEC4S: u64 = 6;
/// vec4s of an observation (the tail of the buffer: the observations after the block).
const OBS_VEC4S: u64 = 2;

/// The actor's parameters as plain f32 data, in candle's layout (`x @ W + b`, `W: [in, out]`):
/// `[obs_dim, hidden[0], hidden[1], 2 act_dim]`, the last layer `[mean | log_std]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorWeights {
    pub hidden: [usize; 2],
    pub activation: Activation,
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// `(W [in * out], b [out])` of the three layers.
    pub layers: [(Vec<f32>, Vec<f32>); 3],
}

impl ActorWeights {
    /// Checks the sizes: the paper robot's 8 observations and 2 actions, two hidden layers.
    pub fn new(
        sizes: &[usize],
        activation: Activation,
        log_std: (f64, f64),
        layers: Vec<(Vec<f32>, Vec<f32>)>,
    ) -> Result<Self> {
        ensure!(
            sizes.len() == 4 && sizes[0] == OBS_DIM && sizes[3] == 2 * ACT_DIM,
            "the device actor runs the paper robot's actor of two hidden layers, [{OBS_DIM}, h1, h2, {}]; this one is {sizes:?}",
            2 * ACT_DIM
        );
        ensure!(layers.len() == 3, "{} layers given for an actor of 3", layers.len());
        for (l, (w, b)) in layers.iter().enumerate() {
            ensure!(
                w.len() == sizes[l] * sizes[l + 1] && b.len() == sizes[l + 1],
                "layer {l}: {} weights and {} biases for {} x {}",
                w.len(),
                b.len(),
                sizes[l],
                sizes[l + 1]
            );
        }
        let mut it = layers.into_iter();
        let mut next = || it.next().ok_or_else(|| anyhow!("missing layer"));
        Ok(Self {
            hidden: [sizes[1], sizes[2]],
            activation,
            log_std_min: log_std.0 as f32,
            log_std_max: log_std.1 as f32,
            layers: [next()?, next()?, next()?],
        })
    }

    /// The layer sizes, `[obs_dim, h1, h2, 2 act_dim]`.
    pub fn sizes(&self) -> [usize; 4] {
        [OBS_DIM, self.hidden[0], self.hidden[1], 2 * ACT_DIM]
    }

    /// The WGSL module the device actor of these sizes runs (for checks of the program, e.g. the
    /// uniform-branch rule of tests/gpu_wgsl_rules.rs).
    pub fn program_source(&self) -> String {
        self.shape().program_source()
    }

    /// Multiply-adds of one forward pass (one environment step's actor arithmetic).
    pub fn macs(&self) -> usize {
        let s = self.sizes();
        s.windows(2).map(|w| w[0] * w[1]).sum()
    }

    /// The shape the kernel is compiled for.
    fn shape(&self) -> Shape {
        Shape { h14: self.hidden[0].div_ceil(4) as u32, h24: self.hidden[1].div_ceil(4) as u32, tanh: self.activation == Activation::Tanh }
    }

    /// The weights as the kernel reads them (actor.wgsl's header doc): uniform chunks of
    /// [`CHUNK_VEC4S`] vec4s, chunk 0 `w_small`, then layer 2's blocks of four rows; per layer,
    /// row j of output unit j over the inputs padded to whole vec4s. Hidden units are padded to
    /// a multiple of 4 with zero weights and biases (their activation is 0 for relu and tanh, and
    /// their outgoing weights are zero).
    fn packed(&self) -> Vec<f32> {
        let sh = self.shape();
        let (h1p, h2p) = (4 * sh.h14 as usize, 4 * sh.h24 as usize);
        let real = self.sizes();
        // Row j of layer l over its (padded) inputs, as floats.
        let row = |l: usize, j: usize, padded_in: usize| -> Vec<f32> {
            let (w, _) = &self.layers[l];
            let (n_in, n_out) = (real[l], real[l + 1]);
            (0..padded_in).map(|k| if j < n_out && k < n_in { w[k * n_out + j] } else { 0.0 }).collect()
        };
        let bias = |l: usize, padded_out: usize| -> Vec<f32> {
            let (_, b) = &self.layers[l];
            (0..padded_out).map(|j| b.get(j).copied().unwrap_or(0.0)).collect()
        };
        let chunk = 4 * CHUNK_VEC4S as usize;
        let mut small: Vec<f32> = (0..h1p).flat_map(|j| row(0, j, OBS_DIM)).collect();
        small.extend(bias(0, h1p));
        small.extend(bias(1, h2p));
        small.extend((0..2 * ACT_DIM).flat_map(|j| row(2, j, h2p)));
        small.extend(bias(2, 2 * ACT_DIM));
        small.resize(chunk, 0.0);
        let mut v = small;
        let per = sh.blocks_per_chunk() as usize;
        for c in 0..sh.l2_chunks() as usize {
            let mut part: Vec<f32> = (c * per..((c + 1) * per).min(sh.h24 as usize)).flat_map(|j4| (4 * j4..4 * j4 + 4).flat_map(|j| row(1, j, h1p))).collect();
            part.resize(chunk, 0.0);
            v.extend(part);
        }
        v
    }
}

/// vec4s of one uniform binding of weights (64 KiB: lavapipe's limit per binding).
pub const CHUNK_VEC4S: u32 = 4096;

/// What an actor kernel is compiled for: hidden widths in vec4s, the activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Shape {
    h14: u32,
    h24: u32,
    tanh: bool,
}

impl Shape {
    /// Layer-2 blocks (four rows) per uniform chunk.
    fn blocks_per_chunk(self) -> u32 {
        CHUNK_VEC4S / (4 * self.h14)
    }

    /// Uniform chunks of layer 2's rows.
    fn l2_chunks(self) -> u32 {
        self.h24.div_ceil(self.blocks_per_chunk())
    }

    /// vec4s of `w_small`: layer 1's rows and bias, layer 2's bias, layer 3's rows and bias.
    fn small_vec4s(self) -> u32 {
        8 * self.h14 + self.h14 + self.h24 + 4 * self.h24 + 1
    }

    /// Checks that the network fits the kernel's bindings.
    fn check(self, max_uniform_buffers: u32) -> Result<()> {
        ensure!(4 * self.h14 <= CHUNK_VEC4S && self.small_vec4s() <= CHUNK_VEC4S, "the device actor's hidden layers are too wide (at most about 700 units)");
        // Group 0's parameters, the step's parameters, the weights.
        let needed = 2 + 1 + self.l2_chunks();
        ensure!(needed <= max_uniform_buffers, "the device actor needs {needed} uniform buffers, the adapter allows {max_uniform_buffers}: a smaller actor");
        Ok(())
    }

    /// The whole module: the env program, the header, `actor.wgsl`.
    fn program_source(self) -> String {
        let mut source = program::shader_source(None);
        source.push_str("// ---- actor header (src/env/gpu/actor.rs) ----\n");
        source.push_str(&self.header());
        source.push_str("// ---- actor.wgsl ----\n");
        source.push_str(ACTOR_WGSL);
        source
    }

    /// The WGSL header of `actor.wgsl` (its module doc): sizes and offsets as `const`s, the
    /// weights' bindings, and layer 2 as one loop per binding.
    fn header(self) -> String {
        let (h14, h24) = (self.h14, self.h24);
        let w1 = 0;
        let b1 = w1 + 8 * h14;
        let b2 = b1 + h14;
        let w3 = b2 + h24;
        let b3 = w3 + 4 * h24;
        let mut h = format!(
            "const A_H14: u32 = {h14}u;\nconst A_H24: u32 = {h24}u;\nconst A_TANH: bool = {};\n\
             const A_W1: u32 = {w1}u;\nconst A_B1: u32 = {b1}u;\nconst A_B2: u32 = {b2}u;\n\
             const A_W3: u32 = {w3}u;\nconst A_B3: u32 = {b3}u;\n\
             @group(1) @binding(2) var<uniform> w_small: array<vec4f, {CHUNK_VEC4S}>;\n",
            self.tanh
        );
        let per = self.blocks_per_chunk();
        let mut calls = String::new();
        for c in 0..self.l2_chunks() {
            let (lo, hi) = (c * per, ((c + 1) * per).min(h24));
            h.push_str(&format!(
                "@group(1) @binding({b}) var<uniform> w_l2_{c}: array<vec4f, {CHUNK_VEC4S}>;\n\
                 fn actor_layer2_{c}() {{\n\
                 \x20   for (var j4 = {lo}u; j4 < {hi}u; j4 = j4 + 1u) {{\n\
                 \x20       let r = (j4 - {lo}u) * 4u * A_H14;\n\
                 \x20       var acc = vec4f(0.0);\n\
                 \x20       for (var k4 = 0u; k4 < A_H14; k4 = k4 + 1u) {{\n\
                 \x20           let x = h1[k4];\n\
                 \x20           acc = acc + vec4f(dot(w_l2_{c}[r + k4], x), dot(w_l2_{c}[r + A_H14 + k4], x), \
                 dot(w_l2_{c}[r + 2u * A_H14 + k4], x), dot(w_l2_{c}[r + 3u * A_H14 + k4], x));\n\
                 \x20       }}\n\
                 \x20       h2[j4] = hidden_activation(acc + w_small[A_B2 + j4]);\n\
                 \x20   }}\n\
                 }}\n",
                b = 3 + c
            ));
            calls.push_str(&format!("    actor_layer2_{c}();\n"));
        }
        h.push_str(&format!("fn actor_layer2() {{\n{calls}}}\n"));
        h
    }
}

/// The uniform of actor.wgsl (`ActorParams`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
struct ActorParams {
    noise_lo: u32,
    noise_hi: u32,
    step0: u32,
    slot: u32,
    log_std_min: f32,
    log_std_max: f32,
    steps: u32,
    pad0: u32,
}

/// Which exploration noise a block draws: `cpu::actor_noise(seed, env, step0 + t, ..)` at its
/// step t.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Noise {
    pub seed: u64,
    pub step0: u32,
}

/// The actor's kernel, buffers and pipelines of one `GpuEnv`.
pub(super) struct DeviceActor {
    shape: Shape,
    log_std: (f32, f32),
    module: wgpu::ShaderModule,
    bgl: wgpu::BindGroupLayout,
    layout: wgpu::PipelineLayout,
    weights_buf: wgpu::Buffer,
    /// Bytes between two steps' uniforms (the adapter's uniform offset alignment).
    params_stride: u64,
    /// For blocks of up to `.0` steps: the transitions buffer, its staging buffer (None when
    /// mapped), the uniforms of the block's steps and the bind group over them; None until the
    /// first block.
    out: Option<BlockBuffers>,
    /// By (entry point, explore).
    pipelines: HashMap<(&'static str, bool), wgpu::ComputePipeline>,
}

struct BlockBuffers {
    steps: u32,
    transitions: wgpu::Buffer,
    staging: Option<wgpu::Buffer>,
    params: wgpu::Buffer,
    bind: wgpu::BindGroup,
}

/// Bytes of the transitions buffer for `steps` steps of `n` environments.
fn out_bytes(n: u64, steps: u32) -> u64 {
    16 * n * (TRANSITION_VEC4S * steps as u64 + OBS_VEC4S)
}

impl GpuEnv {
    /// Upload the actor's weights (once per policy update); the first call, or one with another
    /// shape, builds the kernel.
    pub fn set_actor(&mut self, w: &ActorWeights) -> Result<()> {
        let shape = w.shape();
        let data = w.packed();
        let ctx = self.ctx.clone();
        shape.check(ctx.device.limits().max_uniform_buffers_per_shader_stage)?;
        if self.actor.as_ref().is_none_or(|a| a.shape != shape) {
            let a = ctx.validated("building the device actor", || self.build_actor(shape, data.len() as u64 * 4))??;
            self.actor = Some(a);
        }
        let a = self.actor.as_mut().ok_or_else(|| anyhow!("device actor missing"))?;
        a.log_std = (w.log_std_min, w.log_std_max);
        ctx.queue.write_buffer(&a.weights_buf, 0, bytemuck::cast_slice(&data));
        Ok(())
    }

    fn build_actor(&self, shape: Shape, weight_bytes: u64) -> Result<DeviceActor> {
        let dev = &self.ctx.device;
        let source = shape.program_source();
        let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("cspr device actor"),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let entry = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        };
        let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("cspr device actor bind group layout"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(std::mem::size_of::<ActorParams>() as u64),
                    },
                    count: None,
                },
                entry(1, wgpu::BufferBindingType::Storage { read_only: false }),
            ]
            .into_iter()
            .chain((0..=shape.l2_chunks()).map(|c| entry(2 + c, wgpu::BufferBindingType::Uniform)))
            .collect::<Vec<_>>(),
        });
        let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("cspr device actor pipeline layout"),
            bind_group_layouts: &[Some(&self.bind_group_layout), Some(&bgl)],
            immediate_size: 0,
        });
        let weights_buf = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("cspr device actor weights (uniform chunks)"),
            size: weight_bytes,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let align = dev.limits().min_uniform_buffer_offset_alignment as u64;
        let params_stride = (std::mem::size_of::<ActorParams>() as u64).div_ceil(align) * align;
        Ok(DeviceActor { shape, log_std: (0.0, 0.0), module, bgl, layout, weights_buf, params_stride, out: None, pipelines: HashMap::new() })
    }

    /// The transitions buffer (and staging, bind group) for at least `steps` steps.
    fn actor_out(&mut self, steps: u32) -> Result<()> {
        let n = self.n as u64;
        let mapped = self.ctx.mappable_primary;
        let limits = self.ctx.device.limits();
        let a = self.actor.as_mut().ok_or_else(|| anyhow!("no actor on the device: set_actor first"))?;
        if a.out.as_ref().is_some_and(|o| o.steps >= steps) {
            return Ok(());
        }
        let size = out_bytes(n, steps);
        if size > limits.max_storage_buffer_binding_size as u64 || size > limits.max_buffer_size {
            bail!(
                "{steps} steps of {n} environments need a {size}-byte transitions buffer, above the adapter's limit ({} bytes): fewer steps per block",
                limits.max_storage_buffer_binding_size.min(limits.max_buffer_size as _)
            );
        }
        let dev = &self.ctx.device;
        let mut usage = wgpu::BufferUsages::STORAGE;
        usage |= if mapped { wgpu::BufferUsages::MAP_READ } else { wgpu::BufferUsages::COPY_SRC };
        let buf = dev.create_buffer(&wgpu::BufferDescriptor { label: Some("cspr device actor transitions"), size, usage, mapped_at_creation: false });
        let staging = (!mapped).then(|| {
            dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("cspr device actor transitions staging"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        let params = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("cspr device actor params (uniform, one per step)"),
            size: a.params_stride * steps as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("cspr device actor bind group"),
            layout: &a.bgl,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &params,
                        offset: 0,
                        size: wgpu::BufferSize::new(std::mem::size_of::<ActorParams>() as u64),
                    }),
                },
                wgpu::BindGroupEntry { binding: 1, resource: buf.as_entire_binding() },
            ]
            .into_iter()
            .chain((0..=a.shape.l2_chunks()).map(|c| wgpu::BindGroupEntry {
                binding: 2 + c,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &a.weights_buf,
                    offset: c as u64 * 16 * CHUNK_VEC4S as u64,
                    size: wgpu::BufferSize::new(16 * CHUNK_VEC4S as u64),
                }),
            }))
            .collect::<Vec<_>>(),
        });
        a.out = Some(BlockBuffers { steps, transitions: buf, staging, params, bind });
        Ok(())
    }

    /// Record `steps` dispatches of `entry` (specialised for `explore`) into `enc`, step t with
    /// the noise of step counter `noise.step0 + t` in slot t.
    fn encode_actor(&mut self, enc: &mut wgpu::CommandEncoder, entry: &'static str, steps: u32, explore: bool, noise: Noise) -> Result<()> {
        self.flush_params();
        let prm = self.prm;
        let spec = self.specialisation(Kernel::StepActions);
        let (groups, ctx) = (self.groups, self.ctx.clone());
        let env_bind = self.bind_group.clone();
        let a = self.actor.as_mut().ok_or_else(|| anyhow!("no actor on the device: set_actor first"))?;
        let blk = a.out.as_ref().ok_or_else(|| anyhow!("no transitions buffer"))?;
        let stride = a.params_stride as usize;
        let mut bytes = vec![0u8; stride * steps as usize];
        for t in 0..steps {
            let ap = ActorParams {
                noise_lo: noise.seed as u32,
                noise_hi: (noise.seed >> 32) as u32,
                step0: noise.step0.wrapping_add(t),
                slot: t,
                log_std_min: a.log_std.0,
                log_std_max: a.log_std.1,
                steps,
                pad0: 0,
            };
            let at = t as usize * stride;
            bytes[at..at + std::mem::size_of::<ActorParams>()].copy_from_slice(bytemuck::bytes_of(&ap));
        }
        // One write per block (not per step): the uniforms of all its steps.
        ctx.queue.write_buffer(&blk.params, 0, &bytes);
        let key = (entry, explore);
        if !a.pipelines.contains_key(&key) {
            let mut consts = program::override_constants(&prm, spec);
            consts.push(("EXPLORE", if explore { 1.0 } else { 0.0 }));
            let p = ctx.validated(&format!("creating the pipeline `{entry}`"), || {
                ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: Some(&a.layout),
                    module: &a.module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions { constants: &consts, zero_initialize_workgroup_memory: false },
                    cache: None,
                })
            })?;
            a.pipelines.insert(key, p);
        }
        let pipeline = a.pipelines.get(&key).ok_or_else(|| anyhow!("pipeline {entry} missing"))?;
        let blk = a.out.as_ref().ok_or_else(|| anyhow!("no transitions buffer"))?;
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(entry), timestamp_writes: None });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &env_bind, &[]);
        for t in 0..steps {
            pass.set_bind_group(1, &blk.bind, &[(t as u64 * a.params_stride) as u32]);
            pass.dispatch_workgroups(groups.0, groups.1, 1);
        }
        Ok(())
    }

    /// Submit `enc`, then map the first `bytes` of the transitions buffer (after one copy into
    /// its staging buffer, unless mapped) and hand them to `f`.
    fn read_actor_out<T>(&self, mut enc: wgpu::CommandEncoder, bytes: u64, f: impl FnOnce(&[f32]) -> T) -> Result<T> {
        let a = self.actor.as_ref().ok_or_else(|| anyhow!("no actor on the device"))?;
        let blk = a.out.as_ref().ok_or_else(|| anyhow!("no transitions buffer"))?;
        let buf = &blk.transitions;
        let src = match &blk.staging {
            Some(st) => {
                enc.copy_buffer_to_buffer(buf, 0, st, 0, bytes);
                st
            }
            None => buf,
        };
        let idx = self.ctx.queue.submit([enc.finish()]);
        self.map_wait(src, 0..bytes, wgpu::MapMode::Read, Some(idx))?;
        let r = {
            let view = src.slice(0..bytes).get_mapped_range().map_err(|e| anyhow!("reading the transitions on {}: {e:?}", self.ctx.adapter_name()))?;
            match bytemuck::try_cast_slice::<u8, f32>(&view) {
                Ok(x) => f(x),
                Err(_) => f(&bytemuck::pod_collect_to_vec::<u8, f32>(&view)),
            }
        };
        src.unmap();
        Ok(r)
    }

    /// `steps` steps of every environment with the actor of [`GpuEnv::set_actor`] choosing the
    /// actions (sampled with `noise` when `explore`, else tanh of the mean), without the host;
    /// their transitions in one read back. The env's state afterwards is what `steps` calls of
    /// `step` would leave (auto-resets included); `last_output` is not updated.
    pub fn actor_rollout(&mut self, steps: u32, explore: bool, noise: Noise) -> Result<Transitions> {
        ensure!(steps >= 1, "actor_rollout needs at least one step");
        let mut tr = Transitions::zeroed(self.n, steps as usize, OBS_DIM, ACT_DIM);
        self.actor_rollout_into(steps, explore, noise, &mut tr)?;
        Ok(tr)
    }

    /// [`GpuEnv::actor_rollout`] into `tr` (sized for `steps` steps of these environments).
    pub fn actor_rollout_into(&mut self, steps: u32, explore: bool, noise: Noise, tr: &mut Transitions) -> Result<()> {
        let n = self.n;
        ensure!(
            tr.envs == n && tr.steps == steps as usize && tr.obs_dim == OBS_DIM && tr.act_dim == ACT_DIM,
            "transitions sized for {} steps of {} environments, not {steps} of {n}",
            tr.steps,
            tr.envs
        );
        self.ctx.clone().scoped("the device actor's rollout", || {
            self.actor_out(steps)?;
            let mut enc = self.encoder("cspr device actor rollout");
            self.encode_actor(&mut enc, ENTRY_STEP, steps, explore, noise)?;
            self.read_actor_out(enc, out_bytes(n as u64, steps), |x| unpack_transitions(x, n, steps as usize, tr))
        })
    }

    /// The actor's head `[N][2 act_dim]` (mean | unclamped log_std) and action `[N][act_dim]` at
    /// every environment's current observation, computed on the device; nothing is stepped
    /// (tests hold it to the candle actor).
    pub fn actor_forward(&mut self, explore: bool, noise: Noise) -> Result<(Vec<f32>, Vec<f32>)> {
        let n = self.n;
        self.ctx.clone().scoped("the device actor's forward", || {
            self.actor_out(1)?;
            let mut enc = self.encoder("cspr device actor forward");
            self.encode_actor(&mut enc, ENTRY_FORWARD, 1, explore, noise)?;
            self.read_actor_out(enc, 32 * n as u64, |x| {
                let head: Vec<f32> = x.chunks_exact(8).flat_map(|r| r[..4].to_vec()).collect();
                let act: Vec<f32> = x.chunks_exact(8).flat_map(|r| r[4..6].to_vec()).collect();
                (head, act)
            })
        })
    }
}

/// The device's `[K][N]` records (actor.wgsl) into `tr`.
fn unpack_transitions(x: &[f32], n: usize, steps: usize, tr: &mut Transitions) {
    let w = 4 * TRANSITION_VEC4S as usize;
    for (r, rec) in x[..steps * n * w].chunks_exact(w).enumerate() {
        tr.obs[r * OBS_DIM..(r + 1) * OBS_DIM].copy_from_slice(&rec[0..8]);
        tr.action[r * ACT_DIM..(r + 1) * ACT_DIM].copy_from_slice(&rec[8..10]);
        tr.reward[r] = rec[10];
        tr.error[r] = rec[11];
        tr.next_obs[r * OBS_DIM..(r + 1) * OBS_DIM].copy_from_slice(&rec[12..20]);
        tr.flags[r] = rec[20] as u32;
    }
    let tail = &x[steps * n * w..steps * n * w + n * OBS_DIM];
    tr.last_obs.copy_from_slice(tail);
}
