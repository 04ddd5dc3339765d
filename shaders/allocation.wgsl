// Tension distribution in f32: the functions of src/env/allocation/mod.rs, name for name (its module
// doc gives the method and its sources). Sizes are the pipeline constants ALLOC_N (rows, <= 6)
// and ALLOC_M (cables, <= 8); arrays are fixed at 8, loops run to those constants, every loop
// has the stated bound (`iteration_bound`), and no condition depends on limits or other inputs
// alone: a caller that reads the limits from a uniform keeps them out of `if`s (lavapipe, see
// ARCHITECTURE.md), since each test here mixes them with per-robot values. (Hence `&`, not `&&`,
// where `movable`, from the limits alone, is an operand: naga lowers `a && b` to `if (a)`.)
// No bindings: a program that includes this file brings its own (tests/gpu_allocation.rs).

override ALLOC_N: u32 = 2u;
override ALLOC_M: u32 = 2u;

// The f64 tolerances scaled to f32 (epsilon 1.2e-7): RANK_TOL drops columns with less than
// 1e-5 of their norm left (a condition number above 1e5, where f32 keeps no digit); KKT_TOL
// and FEAS_TOL sit ~40 and ~100 roundoffs above the scale of the problem.
const ALLOC_RANK_TOL: f32 = 1e-5;
const ALLOC_KKT_TOL: f32 = 5e-6;
const ALLOC_FEAS_TOL: f32 = 1e-5;
// Phase 1's entering test, far below ALLOC_KKT_TOL: cable j leaves its bound when its gradient
// a_j . r exceeds ALLOC_GRAD_TOL |a_j| scale. At ALLOC_KKT_TOL phase 1 stopped on feasible
// wrenches with their residual still 1e-5 to 2e-4 of the force scale (the bound cables' columns
// nearly orthogonal to r), flagging them infeasible: the rigid platforms' PD then applied a halved
// wrench where the f64 reference applied the whole (tests/gpu_platform.rs). Measured on 2.7e6
// wrenches of the platforms' PD paths and on tests/gpu_allocation.rs's families: 1e-7 still
// misses 1 in 6.7e5 (IPAnema 2 with a full inertia tensor), 3e-8 none; 1e-8 cycles to the
// iteration bound on a random 3 x 6 case, 0 on 285 in 6.7e5 (noise-level gradients, the f32
// error of a_j . r being ~1e-7 |a_j| scale, entering and leaving in turn).
const ALLOC_GRAD_TOL: f32 = 3e-8;

// One problem: a[k][j] (row k < ALLOC_N, cable j < ALLOC_M), the wrench f (first ALLOC_N), limits.
struct AllocProblem {
    a: array<array<f32, 8>, 8>,
    f: array<f32, 8>,
    t_min: array<f32, 8>,
    t_max: array<f32, 8>,
}

struct Lstsq {
    x: array<f32, 8>,
    r: array<f32, 8>,
}

struct ActiveSet {
    free: u32,
    upper: u32,
}

struct Phase1 {
    t: array<f32, 8>,
    aset: ActiveSet,
    iters: u32,
    converged: bool,
}

struct Phase2 {
    t: array<f32, 8>,
    iters: u32,
    converged: bool,
}

struct Allocation {
    t: array<f32, 8>,
    feasible: bool,
    residual: f32,
    iterations: vec2u,
    converged: bool,
}

// 8 m + 8 iterations per phase.
fn iteration_bound() -> u32 {
    return 8u * ALLOC_M + 8u;
}

fn bit(mask: u32, j: u32) -> bool {
    return ((mask >> j) & 1u) == 1u;
}

fn dot8(a: array<f32, 8>, b: array<f32, 8>, len: u32) -> f32 {
    var x = a;
    var y = b;
    var s = 0.0;
    for (var k = 0u; k < len; k++) {
        s += x[k] * y[k];
    }
    return s;
}

// min |M x - b| over the columns cols[j], j < ncols with bit j of mask, entries 0..rows:
// modified Gram-Schmidt twice, dependent columns dropped (x = 0), residual b - M x.
fn lstsq(cols_in: array<array<f32, 8>, 8>, ncols: u32, mask: u32, rows: u32, b: array<f32, 8>) -> Lstsq {
    var cols = cols_in;
    var q: array<array<f32, 8>, 8>;
    var rr: array<array<f32, 8>, 8>;
    var kept = 0u;
    for (var j = 0u; j < ncols; j++) {
        if (!bit(mask, j)) {
            continue;
        }
        var v = cols[j];
        let norm0 = sqrt(dot8(v, v, rows));
        for (var sweep = 0u; sweep < 2u; sweep++) {
            for (var i = 0u; i < j; i++) {
                if (bit(kept, i)) {
                    let r = dot8(q[i], v, rows);
                    rr[i][j] += r;
                    for (var k = 0u; k < rows; k++) {
                        v[k] -= r * q[i][k];
                    }
                }
            }
        }
        let nrm = sqrt(dot8(v, v, rows));
        if (nrm > ALLOC_RANK_TOL * norm0) {
            kept |= 1u << j;
            rr[j][j] = nrm;
            for (var k = 0u; k < rows; k++) {
                q[j][k] = v[k] / nrm;
            }
        }
    }
    var res = b;
    var z: array<f32, 8>;
    for (var j = 0u; j < ncols; j++) {
        if (bit(kept, j)) {
            z[j] = dot8(q[j], res, rows);
            for (var k = 0u; k < rows; k++) {
                res[k] -= z[j] * q[j][k];
            }
        }
    }
    var x: array<f32, 8>;
    for (var jj = 0u; jj < ncols; jj++) {
        let j = ncols - 1u - jj;
        if (bit(kept, j)) {
            var s = z[j];
            for (var i = j + 1u; i < ncols; i++) {
                if (bit(kept, i)) {
                    s -= rr[j][i] * x[i];
                }
            }
            x[j] = s / rr[j][j];
        }
    }
    return Lstsq(x, res);
}

// A t over the ALLOC_N rows.
fn alloc_apply(pr: AllocProblem, t_in: array<f32, 8>) -> array<f32, 8> {
    var p = pr;
    var t = t_in;
    var out: array<f32, 8>;
    for (var k = 0u; k < ALLOC_N; k++) {
        var s = 0.0;
        for (var j = 0u; j < ALLOC_M; j++) {
            s += p.a[k][j] * t[j];
        }
        out[k] = s;
    }
    return out;
}

// |A t - f|.
fn alloc_residual(pr: AllocProblem, t: array<f32, 8>) -> f32 {
    var p = pr;
    var at = alloc_apply(pr, t);
    var s = 0.0;
    for (var k = 0u; k < ALLOC_N; k++) {
        s += (at[k] - p.f[k]) * (at[k] - p.f[k]);
    }
    return sqrt(s);
}

fn alloc_columns(pr: AllocProblem) -> array<array<f32, 8>, 8> {
    var p = pr;
    var cols: array<array<f32, 8>, 8>;
    for (var j = 0u; j < ALLOC_M; j++) {
        for (var k = 0u; k < ALLOC_N; k++) {
            cols[j][k] = p.a[k][j];
        }
    }
    return cols;
}

// 1 + |f| + sum_j |a_j| max(|t_min_j|, |t_max_j|).
fn force_scale(pr: AllocProblem) -> f32 {
    var p = pr;
    var cols = alloc_columns(pr);
    var s = 1.0 + sqrt(dot8(p.f, p.f, ALLOC_N));
    for (var j = 0u; j < ALLOC_M; j++) {
        s += sqrt(dot8(cols[j], cols[j], ALLOC_N)) * max(abs(p.t_min[j]), abs(p.t_max[j]));
    }
    return s;
}

struct FastPath {
    t: array<f32, 8>,
    ok: bool,
    // |A t - f|, the check's own (the allocation reports it).
    residual: f32,
}

// The fast path (allocation/mod.rs `interior_optimum`): t = t_mid + d, d the minimum-norm
// solution of A d = f - A t_mid from A^T = Q R (Gram-Schmidt, each row projected twice); the
// QP's optimum where it lies within every limit and gives the force.
fn interior_optimum(pr: AllocProblem) -> FastPath {
    var p = pr;
    var c: array<f32, 8>;
    for (var j = 0u; j < ALLOC_M; j++) {
        c[j] = 0.5 * (p.t_min[j] + p.t_max[j]);
    }
    var ac = alloc_apply(pr, c);
    var q: array<array<f32, 8>, 8>;
    var rr: array<array<f32, 8>, 8>;
    var ok = true;
    for (var i = 0u; i < ALLOC_N; i++) {
        var v = p.a[i];
        let norm0 = sqrt(dot8(v, v, ALLOC_M));
        for (var sweep = 0u; sweep < 2u; sweep++) {
            for (var k = 0u; k < i; k++) {
                let d = dot8(q[k], v, ALLOC_M);
                rr[k][i] += d;
                for (var j = 0u; j < ALLOC_M; j++) {
                    v[j] -= d * q[k][j];
                }
            }
        }
        let nv = sqrt(dot8(v, v, ALLOC_M));
        ok = ok & (nv > ALLOC_RANK_TOL * norm0);
        rr[i][i] = max(nv, 1e-30);
        for (var j = 0u; j < ALLOC_M; j++) {
            q[i][j] = v[j] / rr[i][i];
        }
    }
    var z: array<f32, 8>;
    for (var i = 0u; i < ALLOC_N; i++) {
        var s = p.f[i] - ac[i];
        for (var k = 0u; k < i; k++) {
            s -= rr[k][i] * z[k];
        }
        z[i] = s / rr[i][i];
    }
    var t: array<f32, 8>;
    for (var j = 0u; j < ALLOC_M; j++) {
        var s = c[j];
        for (var i = 0u; i < ALLOC_N; i++) {
            s += q[i][j] * z[i];
        }
        t[j] = s;
        ok = ok & (p.t_min[j] <= s) & (s <= p.t_max[j]);
    }
    let residual = alloc_residual(pr, t);
    ok = ok & (residual <= ALLOC_FEAS_TOL * force_scale(pr));
    return FastPath(t, ok, residual);
}

// Phase 1: bounded-variable least squares (allocation/mod.rs `bounded_least_squares`).
fn bounded_least_squares(pr: AllocProblem) -> Phase1 {
    var p = pr;
    var cols = alloc_columns(pr);
    let scale = force_scale(pr);
    var t = p.t_min;
    var aset = ActiveSet(0u, 0u);
    var inner = false;
    var entered = ALLOC_M;
    var from_upper = false;
    var converged = false;
    var iters = 0u;
    for (var it = 0u; it < iteration_bound(); it++) {
        iters += 1u;
        var r: array<f32, 8>;
        var at = alloc_apply(pr, t);
        for (var k = 0u; k < ALLOC_N; k++) {
            r[k] = p.f[k] - at[k];
        }
        if (!inner) {
            var best = 0.0;
            entered = ALLOC_M;
            for (var j = 0u; j < ALLOC_M; j++) {
                let movable = p.t_max[j] > p.t_min[j];
                let w = dot8(cols[j], r, ALLOC_N);
                let v = select(w, -w, bit(aset.upper, j));
                let tol = ALLOC_GRAD_TOL * sqrt(dot8(cols[j], cols[j], ALLOC_N)) * scale;
                if (!bit(aset.free, j) & movable & (v > tol) & (v > best)) {
                    best = v;
                    entered = j;
                }
            }
            if (entered == ALLOC_M) {
                converged = true;
                break;
            }
            from_upper = bit(aset.upper, entered);
            aset.free |= 1u << entered;
            aset.upper &= ~(1u << entered);
        }
        var d = lstsq(cols, ALLOC_M, aset.free, ALLOC_N, r).x;
        if (entered < ALLOC_M && select(d[entered] <= 0.0, d[entered] >= 0.0, from_upper)) {
            aset.free &= ~(1u << entered);
            aset.upper |= select(0u, 1u, from_upper) << entered;
            converged = true;
            break;
        }
        entered = ALLOC_M;
        var alpha = 1.0;
        var block = ALLOC_M;
        var block_up = false;
        for (var j = 0u; j < ALLOC_M; j++) {
            if (!bit(aset.free, j)) {
                continue;
            }
            let z = t[j] + d[j];
            if (z <= p.t_min[j] || z >= p.t_max[j]) {
                let up = z > p.t_min[j];
                let bound = select(p.t_min[j], p.t_max[j], up);
                let ratio = clamp((bound - t[j]) / d[j], 0.0, 1.0);
                if (ratio < alpha || block == ALLOC_M) {
                    alpha = ratio;
                    block = j;
                    block_up = up;
                }
            }
        }
        for (var j = 0u; j < ALLOC_M; j++) {
            if (bit(aset.free, j)) {
                t[j] = clamp(t[j] + alpha * d[j], p.t_min[j], p.t_max[j]);
            }
        }
        inner = block < ALLOC_M;
        if (inner) {
            for (var j = 0u; j < ALLOC_M; j++) {
                if (bit(aset.free, j) && (j == block || t[j] <= p.t_min[j] || t[j] >= p.t_max[j])) {
                    let up = select(t[j] >= p.t_max[j], block_up, j == block);
                    t[j] = select(p.t_min[j], p.t_max[j], up);
                    aset.free &= ~(1u << j);
                    aset.upper = (aset.upper & ~(1u << j)) | (select(0u, 1u, up) << j);
                }
            }
        }
    }
    return Phase1(t, aset, iters, converged);
}

// Phase 2: the primal active set towards t_mid keeping A t = f (`min_norm_tensions`).
fn min_norm_tensions(pr: AllocProblem, t0: array<f32, 8>, set0: ActiveSet) -> Phase2 {
    var p = pr;
    var c: array<f32, 8>;
    var tscale = 0.0;
    for (var j = 0u; j < ALLOC_M; j++) {
        c[j] = 0.5 * (p.t_min[j] + p.t_max[j]);
        tscale = max(tscale, max(abs(p.t_min[j]), abs(p.t_max[j])));
    }
    tscale += 1.0;
    var t = t0;
    var aset = set0;
    var entered = ALLOC_M;
    var from_upper = false;
    var converged = false;
    var iters = 0u;
    for (var it = 0u; it < iteration_bound(); it++) {
        iters += 1u;
        var rows: array<array<f32, 8>, 8>;
        var g: array<f32, 8>;
        for (var j = 0u; j < ALLOC_M; j++) {
            if (bit(aset.free, j)) {
                for (var k = 0u; k < ALLOC_N; k++) {
                    rows[k][j] = p.a[k][j];
                }
                g[j] = c[j] - t[j];
            }
        }
        let ls = lstsq(rows, ALLOC_N, (1u << ALLOC_N) - 1u, ALLOC_M, g);
        var y = ls.x;
        var step = ls.r;
        var pmax = 0.0;
        for (var j = 0u; j < ALLOC_M; j++) {
            pmax = max(pmax, abs(step[j]));
        }
        if (pmax <= ALLOC_KKT_TOL * tscale) {
            var best = 0.0;
            entered = ALLOC_M;
            for (var j = 0u; j < ALLOC_M; j++) {
                var s = c[j];
                for (var k = 0u; k < ALLOC_N; k++) {
                    s -= p.a[k][j] * y[k];
                }
                let v = select(s - p.t_min[j], p.t_max[j] - s, bit(aset.upper, j));
                let movable = p.t_max[j] > p.t_min[j];
                if (!bit(aset.free, j) & movable & (v > ALLOC_KKT_TOL * tscale) & (v > best)) {
                    best = v;
                    entered = j;
                }
            }
            if (entered == ALLOC_M) {
                converged = true;
                break;
            }
            from_upper = bit(aset.upper, entered);
            aset.free |= 1u << entered;
            aset.upper &= ~(1u << entered);
            continue;
        }
        if (entered < ALLOC_M && select(step[entered] <= 0.0, step[entered] >= 0.0, from_upper)) {
            converged = true;
            break;
        }
        entered = ALLOC_M;
        var alpha = 1.0;
        var block = ALLOC_M;
        for (var j = 0u; j < ALLOC_M; j++) {
            if (bit(aset.free, j) && step[j] != 0.0) {
                let bound = select(p.t_max[j], p.t_min[j], step[j] < 0.0);
                let ratio = clamp((bound - t[j]) / step[j], 0.0, 1.0);
                if (ratio < alpha) {
                    alpha = ratio;
                    block = j;
                }
            }
        }
        for (var j = 0u; j < ALLOC_M; j++) {
            if (bit(aset.free, j)) {
                t[j] = clamp(t[j] + alpha * step[j], p.t_min[j], p.t_max[j]);
            }
        }
        if (block < ALLOC_M) {
            let up = step[block] > 0.0;
            t[block] = select(p.t_min[block], p.t_max[block], up);
            aset.free &= ~(1u << block);
            aset.upper = (aset.upper & ~(1u << block)) | (select(0u, 1u, up) << block);
        }
    }
    return Phase2(t, iters, converged);
}

// The tensions for the problem's wrench: phase 1, and phase 2 where the wrench is feasible.
// (The f64 version's non-finite-input guard is the caller's: the kernel's inputs are checked
// where they are made.)
fn allocate(pr: AllocProblem) -> Allocation {
    let fp = interior_optimum(pr);
    if (fp.ok) {
        return Allocation(fp.t, true, fp.residual, vec2u(0u, 0u), true);
    }
    return allocate_active_set(pr);
}

// `allocate` without its fast path: both phases.
fn allocate_active_set(pr: AllocProblem) -> Allocation {
    let p1 = bounded_least_squares(pr);
    let r1 = alloc_residual(pr, p1.t);
    if (!(r1 <= ALLOC_FEAS_TOL * force_scale(pr))) {
        return Allocation(p1.t, false, r1, vec2u(p1.iters, 0u), p1.converged);
    }
    let p2 = min_norm_tensions(pr, p1.t, p1.aset);
    return Allocation(p2.t, true, alloc_residual(pr, p2.t), vec2u(p1.iters, p2.iters), p1.converged && p2.converged);
}
