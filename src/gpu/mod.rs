//! The wgpu context: instance, adapter, device and queue, created once per process.
//!
//! Adapter choice, in order:
//! 1. `WGPU_BACKEND` (e.g. `vulkan`, `gl`, `vulkan,gl`) restricts the backends searched;
//! 2. `WGPU_ADAPTER_NAME` (case-insensitive substring of the adapter name) picks that adapter,
//!    and it is an error when none matches;
//! 3. otherwise the highest-performance adapter (discrete, then integrated, virtual, cpu
//!    (software), other), Vulkan/Metal/DX12 before GL within a kind. Software adapters (lavapipe, llvmpipe,
//!    WARP) are allowed as the fallback.
//!
//! The work itself (`env::gpu::GpuEnv`) takes a `&Device` and `&Queue` (through [`GpuContext`]),
//! so a test can hand in its own. This module knows nothing of the environments.
//!
//! Errors belong to the work that caused them: every env operation runs inside its own error
//! scopes ([`GpuContext::scoped`], thread-local in wgpu), so a failed dispatch fails that call
//! only. Errors outside any scope reach the uncaptured-error slot, which is reported once.
use anyhow::{anyhow, bail, Context as _, Result};
use std::fmt::Write as _;
use std::sync::{Arc, Mutex, OnceLock};

/// Everything needed to run kernels on one adapter.
#[derive(Debug)]
pub struct GpuContext {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    /// Why this adapter was chosen (one line).
    pub reason: String,
    /// Buffers may be both mapped and used as storage (`MAPPABLE_PRIMARY_BUFFERS`, enabled only
    /// on unified-memory adapters: cpu and integrated): kernels then write straight into memory
    /// the host reads, without a copy.
    pub mappable_primary: bool,
    /// The first uncaptured device error (outside every error scope) not yet reported; taken by
    /// [`GpuContext::check_errors`] so a failure surfaces once as an `Err`, not a panic.
    errors: Arc<Mutex<Option<String>>>,
}

/// One adapter as found: what `info_report` lists.
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: wgpu::Backend,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    pub driver_info: String,
}

impl AdapterSummary {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        Self {
            name: info.name.clone(),
            backend: info.backend,
            device_type: info.device_type,
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
        }
    }
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({:?}, {:?}", self.name, self.backend, self.device_type)?;
        if !self.driver.is_empty() {
            write!(f, ", {} {}", self.driver, self.driver_info)?;
        }
        write!(f, ")")
    }
}

/// Rank for the high-performance default (lower is better).
fn type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn backend_rank(b: wgpu::Backend) -> u32 {
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        wgpu::Backend::Gl => 1,
        _ => 2,
    }
}

/// The backends to search: `WGPU_BACKEND` if set, else all.
pub fn backends_from_env() -> wgpu::Backends {
    wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all())
}

/// The instance and backends to choose from: `WGPU_BACKEND` if set; else the primary backends
/// (Vulkan, Metal, DX12) and only if they have no adapter all of them, GL included. Probing GL
/// initialises EGL, which prints warnings (XDG_RUNTIME_DIR) and finds nothing better where
/// Vulkan works.
fn instance_with_adapters() -> (wgpu::Instance, wgpu::Backends) {
    if let Some(b) = wgpu::Backends::from_env() {
        return (make_instance(b), b);
    }
    let primary = wgpu::Backends::PRIMARY;
    let instance = make_instance(primary);
    if !pollster::block_on(instance.enumerate_adapters(primary)).is_empty() {
        return (instance, primary);
    }
    let all = wgpu::Backends::all();
    (make_instance(all), all)
}

fn make_instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends;
    desc.flags = wgpu::InstanceFlags::default().with_env();
    desc.backend_options = wgpu::BackendOptions::default().with_env();
    wgpu::Instance::new(desc)
}

/// All adapters on `backends` and the index of the one to use, with the reason.
fn choose(instance: &wgpu::Instance, backends: wgpu::Backends) -> Result<(Vec<wgpu::Adapter>, usize, String)> {
    let adapters = pollster::block_on(instance.enumerate_adapters(backends));
    let env_note = match std::env::var("WGPU_BACKEND") {
        Ok(v) => format!("WGPU_BACKEND={v}"),
        Err(_) => format!("{backends:?} (WGPU_BACKEND unset: the primary backends, GL only if they have no adapter)"),
    };
    if adapters.is_empty() {
        bail!(
            "no GPU adapter found on {env_note} (backends {backends:?}); install a Vulkan driver \
             (e.g. Mesa lavapipe: `mesa-vulkan-drivers`) or set WGPU_BACKEND"
        );
    }
    if let Ok(want) = std::env::var("WGPU_ADAPTER_NAME") {
        let want_lc = want.to_lowercase();
        let mut matches: Vec<usize> = (0..adapters.len())
            .filter(|&i| adapters[i].get_info().name.to_lowercase().contains(&want_lc))
            .collect();
        matches.sort_by_key(|&i| backend_rank(adapters[i].get_info().backend));
        let Some(&i) = matches.first() else {
            let names: Vec<String> = adapters.iter().map(|a| AdapterSummary::of(&a.get_info()).to_string()).collect();
            bail!("WGPU_ADAPTER_NAME={want:?} matches none of the adapters found on {env_note}: {}", names.join("; "));
        };
        return Ok((adapters, i, format!("WGPU_ADAPTER_NAME={want:?} matches its name ({env_note})")));
    }
    let mut order: Vec<usize> = (0..adapters.len()).collect();
    order.sort_by_key(|&i| {
        let info = adapters[i].get_info();
        (type_rank(info.device_type), backend_rank(info.backend))
    });
    let i = order[0];
    let info = adapters[i].get_info();
    let kind = match info.device_type {
        wgpu::DeviceType::Cpu => "no hardware GPU found: software adapter as fallback",
        wgpu::DeviceType::DiscreteGpu => "discrete GPU (high-performance default)",
        wgpu::DeviceType::IntegratedGpu => "integrated GPU (high-performance default: no discrete GPU)",
        wgpu::DeviceType::VirtualGpu => "virtual GPU (high-performance default: no physical GPU)",
        wgpu::DeviceType::Other => "only adapter of unknown type",
    };
    Ok((adapters, i, format!("{kind}; {env_note}")))
}

impl GpuContext {
    /// Create the context from the environment (see the module doc).
    pub fn from_env() -> Result<Self> {
        Self::from_env_with(std::env::var("CSPR_GPU_NO_MAPPED").is_err())
    }

    /// As `from_env`; `allow_mapped = false` forces the staging-copy path even on unified memory
    /// (tests compare both paths; `CSPR_GPU_NO_MAPPED=1` does it for `from_env`).
    pub fn from_env_with(allow_mapped: bool) -> Result<Self> {
        let (instance, backends) = instance_with_adapters();
        let (mut adapters, i, reason) = choose(&instance, backends)?;
        let adapter = adapters.swap_remove(i);
        Self::from_adapter(instance, adapter, reason, allow_mapped)
    }

    /// Open a device on `adapter` with all the limits the adapter offers; buffers are mapped
    /// directly (no staging copies) when `allow_mapped` and the adapter has unified memory.
    pub fn from_adapter(instance: wgpu::Instance, adapter: wgpu::Adapter, reason: String, allow_mapped: bool) -> Result<Self> {
        let info = adapter.get_info();
        let unified = matches!(info.device_type, wgpu::DeviceType::Cpu | wgpu::DeviceType::IntegratedGpu);
        let mappable_primary =
            allow_mapped && unified && adapter.features().contains(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS);
        let required_features = if mappable_primary {
            wgpu::Features::MAPPABLE_PRIMARY_BUFFERS
        } else {
            wgpu::Features::empty()
        };
        let desc = wgpu::DeviceDescriptor {
            label: Some("cspr device"),
            required_features,
            required_limits: adapter.limits(),
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .with_context(|| format!("cannot open a device on adapter {}", AdapterSummary::of(&info)))?;
        let errors: Arc<Mutex<Option<String>>> = Arc::new(Mutex::new(None));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut slot) = sink.lock() {
                if slot.is_none() {
                    *slot = Some(e.to_string());
                }
            }
        }));
        Ok(Self { instance, adapter, device, queue, info, reason, mappable_primary, errors })
    }

    /// The process-wide context, created on first use (device creation is not cheap).
    pub fn shared() -> Result<Arc<GpuContext>> {
        static SHARED: OnceLock<std::result::Result<Arc<GpuContext>, String>> = OnceLock::new();
        SHARED
            .get_or_init(|| GpuContext::from_env().map(Arc::new).map_err(|e| format!("{e:#}")))
            .clone()
            .map_err(|e| anyhow!(e))
    }

    /// "<name> (<backend>)", for messages.
    pub fn adapter_name(&self) -> String {
        format!("{} ({:?})", self.info.name, self.info.backend)
    }

    /// Error (once) if the device reported an uncaptured error since the last check.
    pub fn check_errors(&self) -> Result<()> {
        let mut slot = self.errors.lock().map_err(|_| anyhow!("gpu error slot poisoned"))?;
        match slot.take() {
            Some(e) => bail!("gpu device error on {}: {e}", self.adapter_name()),
            None => Ok(()),
        }
    }

    /// Wait until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .with_context(|| format!("waiting for the device {}", self.adapter_name()))
    }

    /// Wait until submission `idx` is done (not for later ones, e.g. other threads').
    pub fn wait_for(&self, idx: wgpu::SubmissionIndex) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: Some(idx), timeout: None })
            .map(|_| ())
            .with_context(|| format!("waiting for the device {}", self.adapter_name()))
    }

    /// Run ready callbacks without blocking.
    pub fn poll(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Poll)
            .map(|_| ())
            .with_context(|| format!("polling the device {}", self.adapter_name()))
    }

    /// Run `f` inside a validation error scope; a validation error becomes an `Err` naming `what`.
    pub fn validated<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T> {
        self.scoped(what, || Ok(f()))
    }

    /// Run `f` inside validation and out-of-memory error scopes of this thread: an error raised
    /// by the work `f` records and submits becomes its `Err`, naming `what`, and nobody else's.
    pub fn scoped<T>(&self, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        if let Some(e) = v.or(o) {
            bail!("{what} failed on {}: {e}", self.adapter_name());
        }
        out
    }
}

/// The limits that matter for the batched env, one per line.
fn limits_report(l: &wgpu::Limits, out: &mut String) {
    let rows: [(&str, u64); 9] = [
        ("max_buffer_size", l.max_buffer_size),
        ("max_storage_buffer_binding_size", l.max_storage_buffer_binding_size),
        ("max_uniform_buffer_binding_size", l.max_uniform_buffer_binding_size),
        ("max_storage_buffers_per_shader_stage", l.max_storage_buffers_per_shader_stage as u64),
        ("max_compute_workgroups_per_dimension", l.max_compute_workgroups_per_dimension as u64),
        ("max_compute_invocations_per_workgroup", l.max_compute_invocations_per_workgroup as u64),
        ("max_compute_workgroup_size_x", l.max_compute_workgroup_size_x as u64),
        ("min_storage_buffer_offset_alignment", l.min_storage_buffer_offset_alignment as u64),
        ("max_bind_groups", l.max_bind_groups as u64),
    ];
    for (name, v) in rows {
        let _ = writeln!(out, "    {name:<40} {v}");
    }
}

/// What `cspr info` prints about the GPU: every adapter found, the chosen one and why, its
/// limits; and the chosen adapter's limits (None when there is no adapter).
pub fn info_report() -> Result<(String, Option<wgpu::Limits>)> {
    let (instance, backends) = instance_with_adapters();
    let mut s = String::new();
    let _ = writeln!(s, "gpu: searched backends {backends:?}");
    let (adapters, i, reason) = match choose(&instance, backends) {
        Ok(c) => c,
        Err(e) => {
            let _ = writeln!(s, "  no adapter: {e:#}");
            return Ok((s, None));
        }
    };
    let _ = writeln!(s, "  adapters found: {}", adapters.len());
    for (k, a) in adapters.iter().enumerate() {
        let mark = if k == i { "*" } else { " " };
        let _ = writeln!(s, "  {mark} [{k}] {}", AdapterSummary::of(&a.get_info()));
    }
    let chosen = &adapters[i];
    let info = chosen.get_info();
    let _ = writeln!(s, "  chosen: [{i}] {} ({:?})", info.name, info.backend);
    let _ = writeln!(s, "  why: {reason}");
    let l = chosen.limits();
    let _ = writeln!(s, "  limits:");
    limits_report(&l, &mut s);
    let mappable = chosen.features().contains(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS);
    let _ = writeln!(s, "  MAPPABLE_PRIMARY_BUFFERS: {mappable}");
    Ok((s, Some(l)))
}
