// Rigid-platform cable robots in f32: the functions of src/env/platform/mod.rs and pose.rs, name
// for name (elastic.rs's in shaders/platform_elastic.wgsl, which follows this file). Concatenated
// after shaders/allocation.wgsl, whose ALLOC_N (3 planar rows f_x, f_y, tau_z, or 6) and
// ALLOC_M = M the host sets (src/env/gpu_platform.rs).
//
// The planar platform is the spatial body confined to its plane, as in the reference: the same
// equations run with every z component 0 (the out-of-plane terms are exact zeros), only the
// wrench rows and the walls' axes differ (PLANAR). Quaternions are vec4f (x, y, z, w): nalgebra's
// `coords` order, w the scalar. The angular velocity w is in the body frame.
//
// One invocation per environment steps it once. Resets happen on the host (the f64
// `pose::reset_state`, rounded to f32), and the observation is computed there from the row: the
// kernel needs no RNG and writes no observation.
//
// As in shaders/robot.wgsl, no `if` depends on the parameters alone: modes are pipeline
// constants, numbers are read through `select` (ARCHITECTURE.md); the parameters are a storage
// buffer, not a uniform, for the same reason.

override WG: u32 = 64u;
override PLANAR: bool = false;
override M: u32 = 8u;
// What drives the step: 0 normalized actions, 1 tensions (N), 2 the computed-torque PD.
override INPUT_MODE: u32 = 0u;
// task.action: 0 absolute, 1 residual, 2 pd_residual.
override ACTION_MODE: u32 = 0u;
// 0 Euler, 1 RK4.
override INTEGRATOR: u32 = 1u;
// 0 r1, 1 r2, 2 r3.
override REWARD: u32 = 0u;
// 0 walls, 1 terminate, 2 free.
override WORKSPACE: u32 = 0u;
override RATE_PENALTY: bool = false;
override RECORD_TENSION: bool = false;
// robot.cable = "elastic": a spring-damper per cable in series with its winch, SUBSTEPS
// sub-steps per control step.
override ELASTIC: bool = false;
override SUBSTEPS: u32 = 1u;
// platform.pd_saturation: 0 halving, 1 bisection (PD_BISECTIONS iterations).
override PD_SATURATION: u32 = 0u;
override PD_BISECTIONS: u32 = 12u;

const P_FLAG_TERMINATED: u32 = 1u;
const P_FLAG_TRUNCATED: u32 = 2u;
const P_FLAG_INVALID_ACTION: u32 = 4u;
const P_FLAG_INFEASIBLE: u32 = 8u;
const P_MIN_CABLE_LENGTH: f32 = 1e-9;
// `pose::SCALE_HALVINGS`.
const SCALE_HALVINGS: u32 = 6u;

// `GpuPlatformParams` of src/env/gpu_platform/layout.rs.
struct PlatformParams {
    anchors: array<vec4f, 8>,
    attach: array<vec4f, 8>,
    t_lo: array<vec4f, 2>,
    t_hi: array<vec4f, 2>,
    ea: array<vec4f, 2>,
    damping: array<vec4f, 2>,
    inertia: mat3x3f,
    inertia_inv: mat3x3f,
    gravity: vec4f,
    walls_lo: vec4f,
    walls_hi: vec4f,
    walls_centre: vec4f,
    k: vec4f,
    mass: f32,
    inv_mass: f32,
    dt: f32,
    // The integrator's step h: dt (ideal cables) or dt / SUBSTEPS (elastic), and its fractions.
    h: f32,
    half_h: f32,
    half_h_sq: f32,
    sixth_h: f32,
    terminate_penalty: f32,
    residual_scale: f32,
    residual_fade: f32,
    residual_fade_speed: f32,
    k_distance: f32,
    k_rate: f32,
    act_kp: f32,
    act_kd: f32,
    ctrl_kp: f32,
    ctrl_kd: f32,
    angle_weight: f32,
    speed_max: f32,
    n: u32,
    episode_steps: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// `GpuPlatformRow` of src/env/gpu_platform/layout.rs: `pose::PState` and the last step's outputs.
struct PlatformRow {
    p: vec4f,
    q: vec4f,
    v: vec4f,
    w: vec4f,
    target_p: vec4f,
    target_q: vec4f,
    start_p: vec4f,
    t_prev: array<vec4f, 2>,
    // Elastic cables: the winches' unstretched lengths and their rates this step.
    l0: array<vec4f, 2>,
    l0_rate: array<vec4f, 2>,
    // step, episode, flags of the last step, unused
    info: vec4u,
    // reward, position error, orientation error of the last step, unused
    out: vec4f,
}

@group(0) @binding(0) var<storage, read> pp: PlatformParams;
@group(0) @binding(1) var<storage, read_write> rows: array<PlatformRow>;
@group(0) @binding(2) var<storage, read> inputs: array<f32>;
@group(0) @binding(3) var<storage, read_write> tension_out: array<f32>;

fn p_is_nan(x: f32) -> bool {
    let b = bitcast<u32>(x) & 0x7fffffffu;
    return b > 0x7f800000u;
}

fn p_finite3(x: vec3f) -> bool {
    let b = bitcast<vec3u>(x) & vec3u(0x7fffffffu);
    return max(max(b.x, b.y), b.z) < 0x7f800000u;
}

fn p_finite4(x: vec4f) -> bool {
    let b = bitcast<vec4u>(x) & vec4u(0x7fffffffu);
    return max(max(b.x, b.y), max(b.z, b.w)) < 0x7f800000u;
}

fn t_lo(j: u32) -> f32 {
    return pp.t_lo[j / 4u][j % 4u];
}

fn t_hi(j: u32) -> f32 {
    return pp.t_hi[j / 4u][j % 4u];
}

fn t_half(j: u32) -> f32 {
    return 0.5 * (t_hi(j) - t_lo(j));
}

fn lane(a: array<vec4f, 2>, j: u32) -> f32 {
    return a[j / 4u][j % 4u];
}

fn pack8(t: array<f32, 8>) -> array<vec4f, 2> {
    return array<vec4f, 2>(vec4f(t[0], t[1], t[2], t[3]), vec4f(t[4], t[5], t[6], t[7]));
}

fn unpack8(a: array<vec4f, 2>) -> array<f32, 8> {
    return array<f32, 8>(a[0].x, a[0].y, a[0].z, a[0].w, a[1].x, a[1].y, a[1].z, a[1].w);
}

// ---- quaternions (x, y, z, w) ----

fn quat_mul(a: vec4f, b: vec4f) -> vec4f {
    return vec4f(a.w * b.xyz + b.w * a.xyz + cross(a.xyz, b.xyz), a.w * b.w - dot(a.xyz, b.xyz));
}

fn quat_conj(a: vec4f) -> vec4f {
    return vec4f(-a.xyz, a.w);
}

// R(q), body to world, for any nonzero q (normalised first): nalgebra's `to_rotation_matrix`.
fn rotation(q_in: vec4f) -> mat3x3f {
    let q = normalize(q_in);
    let ww = q.w * q.w;
    let ii = q.x * q.x;
    let jj = q.y * q.y;
    let kk = q.z * q.z;
    let ij = q.x * q.y * 2.0;
    let wk = q.w * q.z * 2.0;
    let wj = q.w * q.y * 2.0;
    let ik = q.x * q.z * 2.0;
    let jk = q.y * q.z * 2.0;
    let wi = q.w * q.x * 2.0;
    return mat3x3f(
        vec3f(ww + ii - jj - kk, wk + ij, ik - wj),
        vec3f(ij - wk, ww - ii + jj - kk, wi + jk),
        vec3f(wj + ik, jk - wi, ww - ii - jj + kk),
    );
}

// `UnitQuaternion::scaled_axis`: the rotation vector of the shorter way round (|angle| <= pi).
// The angle as 2 atan2(|v|, |w|), which f32 keeps accurate near 0 (2 acos|w| does not).
fn scaled_axis(q: vec4f) -> vec3f {
    let v = select(-q.xyz, q.xyz, q.w >= 0.0);
    let s = length(v);
    let angle = 2.0 * atan2(s, abs(q.w));
    return select(vec3f(0.0), v * (angle / s), s > 0.0);
}

// The geodesic angle between two orientations (`pose::angle_between`).
fn angle_between(q: vec4f, target_q: vec4f) -> f32 {
    let d = quat_mul(quat_conj(normalize(q)), target_q);
    return 2.0 * atan2(length(d.xyz), abs(d.w));
}

// `UnitQuaternion::from_scaled_axis`: exp((0, v / 2)). sin(th / 2) / th by its series below
// 1e-2, where it is exact in f32 (and GPU sin is not required to be, relatively, near 0).
fn from_scaled_axis(v: vec3f) -> vec4f {
    let th = length(v);
    let half = 0.5 * th;
    let h2 = half * half;
    let small = th < 1e-2;
    let s = select(sin(half) / th, 0.5 * (1.0 - h2 / 6.0 * (1.0 - h2 / 20.0)), small);
    let c = select(cos(half), 1.0 - 0.5 * h2 * (1.0 - h2 / 12.0), small);
    return vec4f(v * s, c);
}

// ---- the body (platform/mod.rs) ----

struct Body {
    p: vec3f,
    q: vec4f,
    v: vec3f,
    w: vec3f,
}

// The attachments in the world frame (R b_i), and the unit vectors from each to its anchor
// (zero for a cable of zero length).
struct Cables {
    rb: array<vec3f, 8>,
    u: array<vec3f, 8>,
}

fn cable_units(p: vec3f, rot: mat3x3f) -> Cables {
    var c: Cables;
    for (var j = 0u; j < M; j++) {
        c.rb[j] = rot * pp.attach[j].xyz;
        let d = pp.anchors[j].xyz - (p + c.rb[j]);
        let len = length(d);
        c.u[j] = select(vec3f(0.0), d / len, len > P_MIN_CABLE_LENGTH);
    }
    return c;
}

struct Wrench {
    f: vec3f,
    tau: vec3f,
}

// `cable_wrench_rot`: the cables' force and torque about the centre of mass (world frame).
fn cable_wrench_rot(p: vec3f, rot: mat3x3f, t: array<f32, 8>) -> Wrench {
    let c = cable_units(p, rot);
    var f = vec3f(0.0);
    var tau = vec3f(0.0);
    for (var j = 0u; j < M; j++) {
        f += c.u[j] * t[j];
        tau += cross(c.rb[j], c.u[j]) * t[j];
    }
    return Wrench(f, tau);
}

// Row k of a wrench (f, tau) as the allocation takes it (`active_rows`): planar (f_x, f_y,
// tau_z), spatial all six.
fn wrench_row(f: vec3f, tau: vec3f, k: u32) -> f32 {
    if (PLANAR) {
        return select(tau.z, f[k % 3u], k < 2u);
    }
    return select(tau[k % 3u], f[k % 3u], k < 3u);
}

// `structure`: the 3 x m or 6 x m structure matrix at the pose, with the limits; no wrench yet.
fn structure(p: vec3f, rot: mat3x3f) -> AllocProblem {
    let c = cable_units(p, rot);
    var pr: AllocProblem;
    for (var j = 0u; j < M; j++) {
        let tau = cross(c.rb[j], c.u[j]);
        for (var k = 0u; k < ALLOC_N; k++) {
            pr.a[k][j] = wrench_row(c.u[j], tau, k);
        }
        pr.t_min[j] = t_lo(j);
        pr.t_max[j] = t_hi(j);
    }
    return pr;
}

// `wrench_for`: the problem's wrench set to (f, tau) cut to the platform's rows.
fn with_wrench(pr: AllocProblem, f: vec3f, tau: vec3f) -> AllocProblem {
    var out = pr;
    for (var k = 0u; k < ALLOC_N; k++) {
        out.f[k] = wrench_row(f, tau, k);
    }
    return out;
}

// The gyroscopic term of Euler's equation, w x (I w) (body frame).
fn gyroscopic(w: vec3f) -> vec3f {
    return cross(w, pp.inertia * w);
}

struct Deriv {
    dp: vec3f,
    dq: vec4f,
    dv: vec3f,
    dw: vec3f,
}

// The state's time derivative under constant tensions: (v, q (0, w) / 2, f / m + g,
// I^-1 (R^T tau - w x I w)).
fn derivative(b: Body, t: array<f32, 8>) -> Deriv {
    let rot = rotation(b.q);
    let wr = cable_wrench_rot(b.p, rot, t);
    let a = wr.f * pp.inv_mass + pp.gravity.xyz;
    let dw = pp.inertia_inv * (transpose(rot) * wr.tau - gyroscopic(b.w));
    let dq = quat_mul(b.q, vec4f(b.w, 0.0)) * 0.5;
    return Deriv(b.v, dq, a, dw);
}

fn offset(b: Body, d: Deriv, h: f32) -> Body {
    return Body(b.p + d.dp * h, b.q + d.dq * h, b.v + d.dv * h, b.w + d.dw * h);
}

// Classical RK4 over (p, q, v, w) with the tensions held; q renormalised after the step.
fn rk4_step(b: Body, t: array<f32, 8>) -> Body {
    let k1 = derivative(b, t);
    let k2 = derivative(offset(b, k1, pp.half_h), t);
    let k3 = derivative(offset(b, k2, pp.half_h), t);
    let k4 = derivative(offset(b, k3, pp.h), t);
    return rk4_combine(b, k1, k2, k3, k4);
}

fn rk4_combine(b: Body, k1: Deriv, k2: Deriv, k3: Deriv, k4: Deriv) -> Body {
    let s = pp.sixth_h;
    let q = b.q + (k1.dq + k2.dq * 2.0 + k3.dq * 2.0 + k4.dq) * s;
    return Body(
        b.p + (k1.dp + k2.dp * 2.0 + k3.dp * 2.0 + k4.dp) * s,
        normalize(q),
        b.v + (k1.dv + k2.dv * 2.0 + k3.dv * 2.0 + k4.dv) * s,
        b.w + (k1.dw + k2.dw * 2.0 + k3.dw * 2.0 + k4.dw) * s,
    );
}

// Euler: p + v h + a h^2 / 2, v + a h, the orientation turned by the step's w, w + w' h.
fn euler_step(b: Body, t: array<f32, 8>) -> Body {
    let d = derivative(b, t);
    let turn = from_scaled_axis(b.w * pp.h);
    return Body(b.p + b.v * pp.h + d.dv * pp.half_h_sq, quat_mul(normalize(b.q), turn), b.v + d.dv * pp.h, b.w + d.dw * pp.h);
}

// One step of the config's integrator (ideal cables: h = dt).
fn integrate(b: Body, t: array<f32, 8>) -> Body {
    if (INTEGRATOR == 0u) {
        return euler_step(b, t);
    }
    return rk4_step(b, t);
}

fn outside(p: vec3f) -> bool {
    let dims = select(3u, 2u, PLANAR);
    var out = false;
    for (var k = 0u; k < dims; k++) {
        out = out | !(p[k] >= pp.walls_lo[k] && p[k] <= pp.walls_hi[k]);
    }
    return out;
}

// Inelastic walls on the position (`robot::apply_walls`); a non-finite state goes to the walls'
// centre at rest, at the identity orientation.
fn apply_walls(b: Body) -> Body {
    let dims = select(3u, 2u, PLANAR);
    var q = b.p;
    var w = b.v;
    for (var k = 0u; k < dims; k++) {
        let below = q[k] < pp.walls_lo[k];
        let above = q[k] > pp.walls_hi[k];
        w[k] = select(select(w[k], min(w[k], 0.0), above), max(w[k], 0.0), below);
        q[k] = select(select(q[k], pp.walls_hi[k], above), pp.walls_lo[k], below);
    }
    let ok = p_finite3(b.p) && p_finite3(b.v) && p_finite3(b.w) && p_finite4(b.q);
    return Body(
        select(pp.walls_centre.xyz, q, ok),
        select(vec4f(0.0, 0.0, 0.0, 1.0), b.q, ok),
        select(vec3f(0.0), w, ok),
        select(vec3f(0.0), b.w, ok),
    );
}

// ---- the pose task (pose.rs) ----

// The computed-torque PD's wrench (world frame): f = m (Kp e_p - Kd v - g),
// tau = R (I (Kp e_r - Kd w) + w x I w), the target at rest.
fn pd_wrench(b: Body, rot: mat3x3f, target_p: vec3f, target_q: vec4f, kp: f32, kd: f32) -> Wrench {
    let a_d = (target_p - b.p) * kp - b.v * kd;
    let f = (a_d - pp.gravity.xyz) * pp.mass;
    let e_r = scaled_axis(quat_mul(quat_conj(normalize(b.q)), target_q));
    let alpha = e_r * kp - b.w * kd;
    let tau_b = pp.inertia * alpha + gyroscopic(b.w);
    return Wrench(f, rot * tau_b);
}

// pd_saturation = "bisection" where the PD's wrench is infeasible: the static wrench's
// allocation if even it is infeasible, else the share of the dynamic part bisected in [0, 1]
// (lo feasible, hi infeasible) for PD_BISECTIONS iterations, the allocation at lo; flagged
// infeasible either way.
fn pd_bisection(pr: AllocProblem, f: vec3f, tau: vec3f) -> Allocation {
    let f_static = -pp.gravity.xyz * pp.mass;
    var best = allocate(with_wrench(pr, f_static, vec3f(0.0)));
    if (best.feasible) {
        var lo = 0.0;
        var hi = 1.0;
        for (var i = 0u; i < PD_BISECTIONS; i++) {
            let mid = 0.5 * (lo + hi);
            let al = allocate(with_wrench(pr, f_static + (f - f_static) * mid, tau * mid));
            if (al.feasible) {
                lo = mid;
                best = al;
            } else {
                hi = mid;
            }
        }
    }
    best.feasible = false;
    return best;
}

// The PD's tensions: its wrench allocated at the current pose; where no tension set gives it
// (flagged infeasible), the largest share 1/2, 1/4, ... (SCALE_HALVINGS) of its dynamic part on
// top of the gravity compensation that is feasible; else the nearest wrench to the full one.
// PD_SATURATION 1: pd_bisection.
fn pd_tensions(b: Body, target_p: vec3f, target_q: vec4f, kp: f32, kd: f32) -> Allocation {
    let rot = rotation(b.q);
    let pw = pd_wrench(b, rot, target_p, target_q, kp, kd);
    let pr = structure(b.p, rot);
    let full = allocate(with_wrench(pr, pw.f, pw.tau));
    if (full.feasible) {
        return full;
    }
    if (PD_SATURATION == 1u) {
        return pd_bisection(pr, pw.f, pw.tau);
    }
    let f_static = -pp.gravity.xyz * pp.mass;
    var k = 0.5;
    for (var i = 0u; i < SCALE_HALVINGS; i++) {
        var al = allocate(with_wrench(pr, f_static + (pw.f - f_static) * k, pw.tau * k));
        if (al.feasible) {
            al.feasible = false;
            return al;
        }
        k *= 0.5;
    }
    return full;
}

fn fade(x: f32, scale: f32) -> f32 {
    return select(1.0, x / (x + scale), scale > 0.0);
}

struct Tensions {
    t: array<f32, 8>,
    infeasible: bool,
}

// `pose::tensions` for a sanitized action: absolute (eq. 10 per cable), or a residual of half
// each range around the static tensions (residual) or the PD's (pd_residual), faded near the
// target (|e_p| + angle_weight * angle) and at low speed.
fn action_tensions(u: array<f32, 8>, b: Body, target_p: vec3f, target_q: vec4f) -> Tensions {
    var out: Tensions;
    out.infeasible = false;
    if (ACTION_MODE == 0u) {
        for (var j = 0u; j < M; j++) {
            out.t[j] = t_lo(j) + t_half(j) * (u[j] + 1.0);
        }
        return out;
    }
    let pose_error = length(target_p - b.p) + pp.angle_weight * angle_between(b.q, target_q);
    let k = pp.residual_scale * fade(pose_error, pp.residual_fade) * fade(length(b.v), pp.residual_fade_speed);
    var base: Allocation;
    if (ACTION_MODE == 2u) {
        base = pd_tensions(b, target_p, target_q, pp.act_kp, pp.act_kd);
    } else {
        let pr = structure(b.p, rotation(b.q));
        base = allocate(with_wrench(pr, -pp.gravity.xyz * pp.mass, vec3f(0.0)));
    }
    for (var j = 0u; j < M; j++) {
        out.t[j] = clamp(base.t[j] + k * t_half(j) * u[j], t_lo(j), t_hi(j));
    }
    out.infeasible = !base.feasible;
    return out;
}

fn reward(eps: f32) -> f32 {
    var r: f32;
    if (REWARD == 0u) {
        r = -pp.k.x * eps;
    } else if (REWARD == 1u) {
        r = -pp.k.y * eps * eps;
    } else {
        r = pp.k.z / (1.0 + pp.k.w * eps);
    }
    return r - pp.k_distance * eps;
}

@compute @workgroup_size(WG)
fn platform_step_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= pp.n) {
        return;
    }
    var row = rows[i];
    let b = Body(row.p.xyz, row.q, row.v.xyz, row.w.xyz);
    let target_p = row.target_p.xyz;
    let target_q = row.target_q;
    var flags = 0u;
    var t: array<f32, 8>;
    if (INPUT_MODE == 2u) {
        let al = pd_tensions(b, target_p, target_q, pp.ctrl_kp, pp.ctrl_kd);
        t = al.t;
        flags |= select(0u, P_FLAG_INFEASIBLE, !al.feasible);
    } else {
        var u: array<f32, 8>;
        for (var k = 0u; k < M; k++) {
            let x = inputs[i * M + k];
            let bad = p_is_nan(x);
            flags |= select(0u, P_FLAG_INVALID_ACTION, bad);
            if (INPUT_MODE == 0u) {
                u[k] = select(clamp(x, -1.0, 1.0), 0.0, bad);
            } else {
                u[k] = select(clamp(x, t_lo(k), t_hi(k)), t_lo(k), bad);
            }
        }
        if (INPUT_MODE == 0u) {
            let ts = action_tensions(u, b, target_p, target_q);
            t = ts.t;
            flags |= select(0u, P_FLAG_INFEASIBLE, ts.infeasible);
        } else {
            t = u;
        }
    }
    // `pose::advance`: integrate -> walls -> reward -> termination / truncation.
    var rate = 0.0;
    if (RATE_PENALTY) {
        for (var j = 0u; j < M; j++) {
            rate += abs(t[j] - lane(row.t_prev, j));
        }
        rate *= pp.k_rate;
    }
    var next: Body;
    var acting = t;
    if (ELASTIC) {
        let cs = control_step(b, unpack8(row.l0), t);
        next = cs.body;
        acting = cs.t;
        row.l0 = pack8(cs.winches.l0);
        row.l0_rate = pack8(cs.winches.rate);
    } else {
        next = integrate(b, t);
    }
    var terminated = false;
    if (WORKSPACE == 0u) {
        next = apply_walls(next);
    } else if (WORKSPACE == 1u) {
        terminated = outside(next.p);
        next = apply_walls(next);
    } else {
        let ok = p_finite3(next.p) && p_finite3(next.v) && p_finite3(next.w);
        terminated = !ok || outside(next.p);
        next = Body(select(b.p, next.p, ok), select(b.q, next.q, ok), select(b.v, next.v, ok), select(b.w, next.w, ok));
    }
    let nstep = row.info.x + 1u;
    let error = length(target_p - next.p);
    let angle = angle_between(next.q, target_q);
    var rew = reward(error + pp.angle_weight * angle) - rate;
    rew -= select(0.0, pp.terminate_penalty, terminated);
    let truncated = !terminated && nstep >= pp.episode_steps;
    flags |= select(0u, P_FLAG_TERMINATED, terminated) | select(0u, P_FLAG_TRUNCATED, truncated);
    row.p = vec4f(next.p, 0.0);
    row.q = next.q;
    row.v = vec4f(next.v, 0.0);
    row.w = vec4f(next.w, 0.0);
    row.t_prev = pack8(t);
    row.info = vec4u(nstep, row.info.y, flags, 0u);
    row.out = vec4f(rew, error, angle, 0.0);
    rows[i] = row;
    if (RECORD_TENSION) {
        for (var j = 0u; j < M; j++) {
            tension_out[i * M + j] = acting[j];
        }
    }
}
