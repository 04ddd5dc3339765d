//! The buffers, bind group and pipeline layout of a `GpuEnv`, created once (module doc of
//! `env/gpu/mod.rs` for the io buffer's sections and the two transfer paths).
use super::layout::{IoLayout, GpuParams, INPUT_BYTES, START_BYTES, STATE_BYTES, TENSION_BYTES};
use super::program;

/// Everything a `GpuEnv` binds.
pub(super) struct Resources {
    pub params_buf: wgpu::Buffer,
    pub input_buf: wgpu::Buffer,
    pub upload: Option<wgpu::Buffer>,
    pub io_buf: wgpu::Buffer,
    pub readback: Option<wgpu::Buffer>,
    pub starts_buf: wgpu::Buffer,
    pub bind_group: wgpu::BindGroup,
    /// Group 0's layout (the actor's pipelines add their own group 1: `actor.rs`).
    pub bind_group_layout: wgpu::BindGroupLayout,
    pub pipeline_layout: wgpu::PipelineLayout,
}

fn entry(binding: u32, resource: wgpu::BindingResource<'_>) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource }
}

/// The resources for `n` environments laid out as `layout`; `mapped`: the host maps the input
/// and io buffers themselves (unified memory), else staging buffers carry the copies.
pub(super) fn create_resources(dev: &wgpu::Device, layout: IoLayout, n: u64, mapped: bool) -> Resources {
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
                binding: program::BINDING_PARAMS,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: wgpu::BufferSize::new(std::mem::size_of::<GpuParams>() as u64),
                },
                count: None,
            },
            storage(program::BINDING_STATES, false),
            storage(program::BINDING_INPUTS, true),
            storage(program::BINDING_TENSION, false),
            storage(program::BINDING_STARTS, false),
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
            entry(program::BINDING_PARAMS, params_buf.as_entire_binding()),
            entry(program::BINDING_STATES, section(layout.states, STATE_BYTES * n)),
            entry(program::BINDING_INPUTS, input_buf.as_entire_binding()),
            entry(program::BINDING_TENSION, section(layout.tension, TENSION_BYTES * n)),
            entry(program::BINDING_STARTS, starts_buf.as_entire_binding()),
        ],
    });
    let pipeline_layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("cspr env pipeline layout"),
        bind_group_layouts: &[Some(&bgl)],
        immediate_size: 0,
    });
    Resources { params_buf, input_buf, upload, io_buf, readback, starts_buf, bind_group, bind_group_layout: bgl, pipeline_layout }
}
