//! Host/WGSL agreement that needs no adapter (runs everywhere, CI included): the shader program
//! parses and validates (naga, as wgpu does), the uniform `Params` and the storage `EnvState`
//! have exactly the Rust layouts, the WGSL files carry the functions of their Rust twins name for
//! name, and the buffer-size planning refuses what an adapter cannot serve.
use cspr::bench::env::BENCH_WGSL;
use cspr::env::gpu::{dispatch_size, max_envs_for_limits};
use cspr::env::gpu::{layout as shader, program, GpuEnvState, GpuParams};
use wgpu::naga;

/// The production program, or with the bench and test kernels appended.
fn source(with_bench: bool) -> String {
    program::shader_source(with_bench.then_some(BENCH_WGSL))
}

fn module() -> naga::Module {
    module_of(&source(false))
}

fn module_of(src: &str) -> naga::Module {
    let src = src.to_string();
    match naga::front::wgsl::parse_str(&src) {
        Ok(m) => m,
        Err(e) => panic!("shader does not parse:\n{}", e.emit_to_string(&src)),
    }
}

#[test]
fn shader_parses_and_validates() {
    for with_bench in [false, true] {
        let src = source(with_bench);
        let m = module_of(&src);
        let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all());
        if let Err(e) = v.validate(&m) {
            panic!("shader (bench kernels: {with_bench}) does not validate:\n{}", e.emit_to_string(&src));
        }
        let entries: Vec<&str> = m.entry_points.iter().map(|e| e.name.as_str()).collect();
        for want in [program::ENTRY_STEP, program::ENTRY_RESET_DONE, program::ENTRY_RESET, program::ENTRY_STARTS] {
            assert!(entries.contains(&want), "entry point {want} missing: {entries:?}");
        }
        // The bench and test kernels exist only where they were asked for.
        for extra in ["bench_main", "rng_main"] {
            assert_eq!(entries.contains(&extra), with_bench, "entry point {extra} (bench kernels: {with_bench}): {entries:?}");
        }
        let overrides: Vec<String> = m.overrides.iter().filter_map(|(_, o)| o.name.clone()).collect();
        let prm = cspr::env::Params::from_config(&cspr::config::Config::default());
        let spec = program::Specialisation { workgroup_size: 64, input_mode: 0, record_tension: false, reference: 0 };
        for (name, _) in program::override_constants(&prm, spec) {
            assert!(overrides.iter().any(|o| o == name), "override {name} not declared in WGSL: {overrides:?}");
        }
    }
}

/// (member name, offset) of the WGSL struct `name`, and its size.
fn wgsl_struct(m: &naga::Module, name: &str) -> (Vec<(String, u32)>, u32) {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(m.to_ctx()).expect("layout");
    for (h, ty) in m.types.iter() {
        if ty.name.as_deref() == Some(name) {
            if let naga::TypeInner::Struct { members, span } = &ty.inner {
                let _ = &layouter[h];
                let ms = members.iter().map(|mm| (mm.name.clone().unwrap_or_default(), mm.offset)).collect();
                return (ms, *span);
            }
        }
    }
    panic!("struct {name} not found in the WGSL module");
}

fn check_struct(name: &str, rust: &[(&str, usize)], rust_size: usize) {
    let m = module();
    let (wgsl, span) = wgsl_struct(&m, name);
    let w: Vec<(String, usize)> = wgsl.iter().map(|(n, o)| (n.clone(), *o as usize)).collect();
    let r: Vec<(String, usize)> = rust.iter().map(|(n, o)| (n.to_string(), *o)).collect();
    assert_eq!(w, r, "{name}: WGSL members/offsets (left) differ from Rust (right)");
    assert_eq!(span as usize, rust_size, "{name}: WGSL size {span} != Rust size {rust_size}");
}

#[test]
fn params_uniform_layout_matches_wgsl() {
    check_struct("Params", &shader::gpu_params_offsets(), std::mem::size_of::<GpuParams>());
    // Uniform buffers need a size that is a multiple of 16.
    assert_eq!(std::mem::size_of::<GpuParams>() % 16, 0);
}

#[test]
fn env_row_layout_matches_wgsl() {
    let m = module();
    let (wgsl, span) = wgsl_struct(&m, "EnvRow");
    assert_eq!(span as usize, std::mem::size_of::<GpuEnvState>(), "EnvRow size vs GpuEnvState");
    assert_eq!(std::mem::size_of::<GpuEnvState>(), 48);
    let layout = shader::gpu_env_state_layout();
    assert_eq!(wgsl.len(), layout.len());
    for ((name, off), (want, want_off, fields)) in wgsl.iter().zip(&layout) {
        assert_eq!((name.as_str(), *off as usize), (*want, *want_off), "EnvRow member");
        // Each vec4 member holds its Rust fields contiguously.
        let mut at = *want_off;
        for (field, o, size) in fields {
            assert_eq!(*o, at, "GpuEnvState::{field} is not where EnvRow.{want} holds it");
            at += size;
        }
        assert_eq!(at, want_off + 16, "EnvRow.{want} is a vec4");
    }
}

/// `pub fn` names of a Rust source file (top level and impl blocks alike).
fn rust_fns(src: &str) -> Vec<String> {
    src.lines()
        .filter_map(|l| l.trim_start().strip_prefix("pub fn "))
        .map(|rest| rest.split(|c: char| c == '(' || c == '<').next().unwrap_or("").to_string())
        .collect()
}

fn wgsl_fns(m: &naga::Module) -> Vec<String> {
    m.functions.iter().filter_map(|(_, f)| f.name.clone()).collect()
}

#[test]
fn wgsl_mirrors_the_rust_functions_name_for_name() {
    let m = module();
    let have = wgsl_fns(&m);
    // Rust-only by nature: constructors, batch helpers, host bookkeeping.
    let host_only = [
        "from_config", "new", "pd_tensions_batch", "refresh_starts", "starts", "tensions_of", "classify_targets",
        "draw_unit_f64", "decode_observation",
    ];
    let files = [
        ("src/env/dynamics.rs", include_str!("../src/env/dynamics.rs")),
        ("src/env/rng.rs", include_str!("../src/env/rng.rs")),
        ("src/env/control.rs", include_str!("../src/env/control.rs")),
        ("src/env/action.rs", include_str!("../src/env/action.rs")),
    ];
    let mut missing = Vec::new();
    for (file, src) in files {
        for f in rust_fns(src) {
            // `step` is a WGSL builtin: the kernel's twin of dynamics::step is `env_step`.
            let wgsl_name = if f == "step" { "env_step".to_string() } else { f.clone() };
            if host_only.contains(&f.as_str()) || (file == "src/env/control.rs" && f == "tensions") {
                continue;
            }
            if !have.contains(&wgsl_name) {
                missing.push(format!("{file}: {f}"));
            }
        }
    }
    assert!(missing.is_empty(), "functions without a WGSL twin: {missing:?}");
}

#[test]
fn dispatch_goes_2d_past_the_per_dimension_limit() {
    assert_eq!(dispatch_size(1, 64, 65535), Some((1, 1)));
    assert_eq!(dispatch_size(64, 64, 65535), Some((1, 1)));
    assert_eq!(dispatch_size(65, 64, 65535), Some((2, 1)));
    assert_eq!(dispatch_size(1 << 20, 64, 65535), Some((16384, 1)));
    // 70000 workgroups of 1: two rows.
    let (x, y) = dispatch_size(70_000, 1, 65535).unwrap();
    assert_eq!((x, y), (35_000, 2));
    assert!(x as u64 * y as u64 >= 70_000);
    // Covering, never more than one extra row's worth.
    for n in [65_535u64 * 64 + 1, 10_000_000, 123_456_789] {
        let (x, y) = dispatch_size(n, 64, 65535).unwrap();
        assert!(x <= 65535 && y <= 65535);
        assert!((x as u64 * y as u64) * 64 >= n);
        assert!(((x as u64) * (y as u64 - 1)) * 64 < n);
    }
    assert_eq!(dispatch_size(u64::MAX / 2, 1, 65535), None);
}

#[test]
fn env_count_is_limited_by_the_binding_size() {
    let mut l = wgpu::Limits::default();
    l.max_storage_buffer_binding_size = 128 << 20; // lavapipe
    l.max_buffer_size = (1 << 31) - 1;
    l.max_storage_buffers_per_shader_stage = 8;
    // The 48-byte state rows are the largest binding per environment.
    assert_eq!(max_envs_for_limits(&l), (128 << 20) / 48);
    assert!(max_envs_for_limits(&l) >= 1 << 20, "lavapipe must serve 1,048,576 environments");
    l.max_storage_buffers_per_shader_stage = 3;
    assert_eq!(max_envs_for_limits(&l), 0, "4 storage bindings cannot run on 3");
}
