//! `shaders/allocation.wgsl` (f32) against `env::allocation` (f64) on the same random cases as
//! tests/allocation.rs, every family, one pipeline per size (the constants ALLOC_N, ALLOC_M).
//!
//! Both see the same inputs (the f64 function is given the f32-rounded problem), so what differs
//! is the arithmetic alone. The tolerance on tensions is 2e-4 of the case's largest t_max. What
//! the f32 kernel can be off by: f32 roundoff (1.2e-7 relative) in each of the O(n m) operations
//! of a solve, times the condition number of the free columns (below ~10 on these geometries;
//! the worst case's is printed), accumulated over up to ~20 active-set steps that each keep
//! A t = f only to that roundoff; and the kernel's stopping tolerance ALLOC_KKT_TOL, 5e-6 of the
//! tension scale, which lets it stop that far from stationarity or leave a cable on a limit whose
//! multiplier is within it. Together ~1e-4 of t_max at most; 4.4e-6 is seen (6.5e-5 before phase
//! 1's entering test, `ALLOC_GRAD_TOL`, was tightened), so 2e-4 leaves a wide margin. Residuals |A t - f| are compared within the same fraction of the force scale.
//! Wrenches on the border of the reachable set (f64 residual within the f32 feasibility test's
//! reach, 1e-4 of the force scale) may get either flag: counted (at most 1%), not failed.
mod allocation_common;
mod gpu_common;

use allocation_common::{draw, padded, Family};
use cspr::env::allocation::{allocate, force_scale, Limits, Structure, ALLOCATION_WGSL, MAX_N};
use cspr::gpu::GpuContext;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use wgpu::util::DeviceExt;

const WG: u32 = 64;

/// The test's kernel: one problem per invocation, packed as a (row-major N x M), f (N), t_min
/// (M), t_max (M); out: t (M), feasible, residual, iterations (2), converged.
const KERNEL: &str = r#"
@group(0) @binding(0) var<storage, read> cases: array<f32>;
@group(0) @binding(1) var<storage, read_write> results: array<f32>;

@compute @workgroup_size(64)
fn allocation_main(@builtin(global_invocation_id) gid: vec3u) {
    let stride = ALLOC_N * ALLOC_M + ALLOC_N + 2u * ALLOC_M;
    let i = gid.x;
    if (i >= arrayLength(&cases) / stride) {
        return;
    }
    var pr: AllocProblem;
    let base = i * stride;
    for (var k = 0u; k < ALLOC_N; k++) {
        for (var j = 0u; j < ALLOC_M; j++) {
            pr.a[k][j] = cases[base + k * ALLOC_M + j];
        }
        pr.f[k] = cases[base + ALLOC_N * ALLOC_M + k];
    }
    for (var j = 0u; j < ALLOC_M; j++) {
        pr.t_min[j] = cases[base + ALLOC_N * ALLOC_M + ALLOC_N + j];
        pr.t_max[j] = cases[base + ALLOC_N * ALLOC_M + ALLOC_N + ALLOC_M + j];
    }
    var al = allocate(pr);
    let ob = i * (ALLOC_M + 5u);
    for (var j = 0u; j < ALLOC_M; j++) {
        results[ob + j] = al.t[j];
    }
    results[ob + ALLOC_M] = select(0.0, 1.0, al.feasible);
    results[ob + ALLOC_M + 1u] = al.residual;
    results[ob + ALLOC_M + 2u] = f32(al.iterations.x);
    results[ob + ALLOC_M + 3u] = f32(al.iterations.y);
    results[ob + ALLOC_M + 4u] = select(0.0, 1.0, al.converged);
}
"#;

/// One case as the kernel reads it, and the f64 problem rounded the same way.
fn pack(a: &Structure, f: &[f64; MAX_N], lim: &Limits) -> (Vec<f32>, Structure, [f64; MAX_N], Limits) {
    let (n, m) = (a.n(), a.m());
    let r = |x: f64| x as f32;
    let mut out = vec![];
    for k in 0..n {
        out.extend((0..m).map(|j| r(a.get(k, j))));
    }
    out.extend(f[..n].iter().map(|&x| r(x)));
    out.extend(lim.t_min()[..m].iter().map(|&x| r(x)));
    out.extend(lim.t_max()[..m].iter().map(|&x| r(x)));
    let rows: Vec<Vec<f64>> = (0..n).map(|k| out[k * m..(k + 1) * m].iter().map(|&x| x as f64).collect()).collect();
    let refs: Vec<&[f64]> = rows.iter().map(|x| x.as_slice()).collect();
    let a64 = Structure::from_rows(&refs).expect("structure");
    let f64s: Vec<f64> = out[n * m..n * m + n].iter().map(|&x| x as f64).collect();
    let lo: Vec<f64> = out[n * m + n..n * m + n + m].iter().map(|&x| x as f64).collect();
    let hi: Vec<f64> = out[n * m + n + m..].iter().map(|&x| x as f64).collect();
    let mut fw = [0.0; MAX_N];
    fw[..n].copy_from_slice(&f64s);
    (out, a64, fw, Limits::new(&lo, &hi).expect("limits"))
}

/// Runs the kernel on `cases` (packed, all of size n x m); the result rows.
fn dispatch(ctx: &GpuContext, n: usize, m: usize, cases: &[f32]) -> anyhow::Result<Vec<f32>> {
    let count = cases.len() / (n * m + n + 2 * m);
    let out_len = count * (m + 5);
    let dev = &ctx.device;
    let src = format!("{ALLOCATION_WGSL}\n{KERNEL}");
    let module = ctx.validated("creating the allocation module", || {
        dev.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("allocation test"), source: wgpu::ShaderSource::Wgsl(src.into()) })
    })?;
    let storage = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Storage { read_only }, has_dynamic_offset: false, min_binding_size: None },
        count: None,
    };
    let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("allocation test layout"),
        entries: &[storage(0, true), storage(1, false)],
    });
    let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("allocation test pipeline layout"),
        bind_group_layouts: &[Some(&bgl)],
        immediate_size: 0,
    });
    let consts = [("ALLOC_N", n as f64), ("ALLOC_M", m as f64)];
    let pipeline = ctx.validated(&format!("creating the allocation pipeline ({n} x {m})"), || {
        dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("allocation test pipeline"),
            layout: Some(&layout),
            module: &module,
            entry_point: Some("allocation_main"),
            compilation_options: wgpu::PipelineCompilationOptions { constants: &consts, zero_initialize_workgroup_memory: false },
            cache: None,
        })
    })?;
    let input = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("allocation cases"),
        contents: bytemuck::cast_slice(cases),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let bytes = (out_len * 4) as u64;
    let output = dev.create_buffer(&wgpu::BufferDescriptor {
        label: Some("allocation results"),
        size: bytes,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    let readback = dev.create_buffer(&wgpu::BufferDescriptor {
        label: Some("allocation readback"),
        size: bytes,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let bind_group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("allocation test bind group"),
        layout: &bgl,
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: input.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 1, resource: output.as_entire_binding() },
        ],
    });
    ctx.scoped("dispatching the allocation kernel", || {
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("allocation test") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("allocation"), timestamp_writes: None });
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups((count as u32).div_ceil(WG), 1, 1);
        }
        enc.copy_buffer_to_buffer(&output, 0, &readback, 0, bytes);
        ctx.queue.submit([enc.finish()]);
        Ok(())
    })?;
    let (tx, rx) = std::sync::mpsc::channel();
    readback.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.wait()?;
    rx.recv()?.map_err(|e| anyhow::anyhow!("mapping the results on {}: {e:?}", ctx.adapter_name()))?;
    let out = {
        let view = readback.slice(..).get_mapped_range().map_err(|e| anyhow::anyhow!("reading the results: {e:?}"))?;
        bytemuck::cast_slice::<u8, f32>(&view).to_vec()
    };
    readback.unmap();
    ctx.check_errors()?;
    Ok(out)
}

/// sigma_max / sigma_min of the columns of A whose cables are strictly inside their limits in
/// `t` (the matrix the solution's sensitivity to roundoff goes with).
fn free_condition_number(a: &Structure, t: &[f64], lim: &Limits) -> f64 {
    let free: Vec<usize> = (0..a.m()).filter(|&j| t[j] > lim.t_min()[j] && t[j] < lim.t_max()[j]).collect();
    let m = nalgebra::DMatrix::from_fn(a.n(), free.len(), |k, c| a.get(k, free[c]));
    let sv = m.singular_values();
    sv.max() / sv.min()
}

/// Tensions: |t_gpu - t_f64| at most this fraction of the case's largest t_max (module doc).
const T_TOL: f64 = 2e-4;

#[test]
fn wgsl_allocation_matches_the_f64_reference() {
    let Some(ctx) = gpu_common::gpu_or_skip("gpu_allocation") else { return };
    let fams = [Family::Planar2, Family::Planar4, Family::Spatial4, Family::Spatial8, Family::Random3, Family::Random6x8];
    // Cases grouped by size: one pipeline each.
    type Case = (Structure, [f64; MAX_N], Limits);
    let mut groups: BTreeMap<(usize, usize), (Vec<f32>, Vec<Case>)> = BTreeMap::new();
    for (i, fam) in fams.into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + i as u64);
        for _ in 0..1000 {
            let (a, lim, f) = draw(fam, &mut rng);
            let (packed, a64, f64s, lim64) = pack(&a, &f, &lim);
            let g = groups.entry((a.n(), a.m())).or_default();
            g.0.extend(packed);
            g.1.push((a64, f64s, lim64));
        }
    }
    let (mut worst_t, mut worst_res, mut border, mut total, mut feasible) = (0.0f64, 0.0f64, 0, 0, 0);
    let mut worst_cond = 0.0;
    let mut max_iters = [0.0f32; 2];
    for ((n, m), (packed, cases)) in &groups {
        let out = dispatch(&ctx, *n, *m, packed).expect("allocation kernel");
        for (c, (a, f, lim)) in cases.iter().enumerate() {
            let row = &out[c * (m + 5)..(c + 1) * (m + 5)];
            let want = allocate(a, f, lim);
            let t_gpu: Vec<f64> = row[..*m].iter().map(|&x| x as f64).collect();
            let (gpu_feasible, converged) = (row[*m] == 1.0, row[m + 4] == 1.0);
            max_iters = [max_iters[0].max(row[m + 2]), max_iters[1].max(row[m + 3])];
            assert!(converged, "{n} x {m} case {c}: the kernel hit its iteration bound: {row:?}");
            assert!(t_gpu.iter().all(|t| t.is_finite()), "{n} x {m} case {c}: {row:?}");
            let scale = lim.t_max()[..*m].iter().fold(1.0f64, |a, &b| a.max(b));
            let fscale = force_scale(a, f, lim);
            total += 1;
            if gpu_feasible != want.feasible {
                // On the border: the f64 residual is within the f32 feasibility test's reach.
                assert!(want.residual <= 1e-4 * fscale, "{n} x {m} case {c}: flag {gpu_feasible} against f64 {want:?}, gpu {row:?}");
                border += 1;
                continue;
            }
            let res_gpu = a.residual(&padded(&t_gpu), f);
            if want.feasible {
                feasible += 1;
                let dev = (0..*m).map(|j| (t_gpu[j] - want.t[j]).abs()).fold(0.0, f64::max) / scale;
                assert!(dev <= T_TOL, "{n} x {m} case {c}: |t_gpu - t| = {dev:e} t_max: gpu {row:?}, f64 {:?}", &want.t[..*m]);
                if dev > worst_t {
                    worst_t = dev;
                    worst_cond = free_condition_number(a, &want.t[..*m], lim);
                }
            }
            // Feasible or not: the GPU's force error is the f64 one's within the same tolerance.
            let extra = (res_gpu - want.residual) / fscale;
            assert!(extra <= T_TOL, "{n} x {m} case {c}: residual {res_gpu:e} against f64 {:e}", want.residual);
            worst_res = worst_res.max(extra);
        }
    }
    println!(
        "wgsl allocation: {total} cases over {} sizes, {feasible} feasible: max |t_gpu - t_f64| {worst_t:.2e} of t_max (condition number of that case's free columns: {worst_cond:.1}); \
         max (residual_gpu - residual_f64) {worst_res:.2e} of the force scale; {border} on the border; max iterations {max_iters:?}",
        groups.len()
    );
    assert!(feasible >= 2000 && border <= total / 100, "{feasible} feasible, {border} on the border of {total}");
}

/// Every free `pub fn` of src/env/allocation/mod.rs that the kernel needs has its WGSL twin (as
/// tests/gpu_layout.rs holds the physics files to theirs); no GPU needed.
#[test]
fn wgsl_mirrors_the_rust_functions_name_for_name() {
    let module = wgpu::naga::front::wgsl::parse_str(ALLOCATION_WGSL).unwrap_or_else(|e| panic!("{}", e.emit_to_string(ALLOCATION_WGSL)));
    let have: Vec<String> = module.functions.iter().filter_map(|(_, f)| f.name.clone()).collect();
    // Host only: the decision on top of `allocate`, array helpers, the method kept for comparison.
    let host_only = ["holdable", "wrench", "improved_closed_form"];
    let src = include_str!("../src/env/allocation/mod.rs");
    let rust: Vec<&str> = src.lines().filter_map(|l| l.strip_prefix("pub fn ")).map(|r| r.split(['(', '<']).next().unwrap_or("")).collect();
    assert!(rust.len() >= 6, "{rust:?}");
    let missing: Vec<&&str> = rust.iter().filter(|f| !host_only.contains(f) && !have.iter().any(|h| h == *f)).collect();
    assert!(missing.is_empty(), "functions of allocation/mod.rs without a WGSL twin: {missing:?}");
}
