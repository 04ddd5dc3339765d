// The CSPR physics in f32: the same functions as src/env/dynamics.rs, name for name (the Rust
// `step` is `env_step` here: `step` is a WGSL builtin). Frame: x vertical pointing down, y
// horizontal (NOTES.md). Concatenated with rng.wgsl, control.wgsl and step.wgsl (which declares
// the uniform `prm: Params` and the storage buffers).

// Choices fixed for a pipeline (pipeline-overridable constants, set from the Config at pipeline
// creation so the compiler removes the branches not taken). No kernel branches on a uniform
// value alone: lavapipe (Mesa 22) inlines such uniforms and recompiles the shader at every
// dispatch (measured: 2-7 ms per dispatch, and the compiled shaders are never freed);
// tests/gpu_wgsl_rules.rs finds any such branch.
override INTEGRATOR: u32 = 1u;   // 0 euler, 1 rk4
override REWARD: u32 = 2u;       // 0 r1, 1 r2, 2 r3
override WORKSPACE: u32 = 0u;    // 0 walls, 1 terminate, 2 free
override OBSERVATION: u32 = 0u;  // 0 paper, 1 relative
override ACTION_MODE: u32 = 0u;  // 0 absolute, 1 residual, 2 pd_residual, 3 pd_accel_residual
override RATE_PENALTY: bool = false;  // task.k_rate != 0: the step reads the last acceleration

// The constants of one robot and task (src/env/gpu/layout.rs `GpuParams`, same layout: a test
// checks every offset). Derived values (inv_mass, half_dt, ...) are computed once in f64.
struct Params {
    anchor1: vec2f,
    anchor2: vec2f,
    gravity: vec2f,
    mass: f32,
    inv_mass: f32,
    t_hi: f32,
    t_scale: f32,
    dt: f32,
    half_dt: f32,
    half_dt_sq: f32,
    sixth_dt: f32,
    terminate_penalty: f32,
    residual_scale: f32,
    k: vec4f,
    start_lo: vec2f,
    start_span: vec2f,
    target_lo: vec2f,
    target_span: vec2f,
    walls_lo: vec2f,
    walls_hi: vec2f,
    walls_centre: vec2f,
    inv_g_norm: f32,
    n: u32,
    episode_steps: u32,
    seed_lo: u32,
    seed_hi: u32,
    aux: u32,
    kp: f32,
    kd: f32,
    ref_time: f32,
    inv_ref_time: f32,
    obs_error_scale: f32,
    k_distance: f32,
    k_rate: f32,
    residual_fade: f32,
    residual_fade_speed: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// Below this cable length the unit vector is taken as zero (the mass sits on the anchor).
const MIN_CABLE_LENGTH: f32 = 1e-9;

// NaN / finiteness tests on the bits: a compiler may assume floats are never NaN, not bits.
fn is_nan_f32(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

fn is_finite_f32(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// All four components finite: the largest magnitude's bits are below the infinity's.
fn all_finite4(x: vec4f) -> bool {
    let b = bitcast<vec4u>(x) & vec4u(0x7fffffffu);
    return max(max(b.x, b.y), max(b.z, b.w)) < 0x7f800000u;
}

// One robot's state between steps (src/env/dynamics.rs `EnvState`; stored as step.wgsl `EnvRow`).
struct EnvState {
    p: vec2f,
    v: vec2f,
    // Acceleration under the tension last applied (g after a reset).
    a: vec2f,
    p_d: vec2f, // the target (Rust `target`; `target` is reserved in WGSL)
    // Steps taken in this episode.
    step: u32,
    // Episodes begun by this environment since the seed (drives the reset RNG).
    episode: u32,
}

struct Units {
    e1: vec2f,
    e2: vec2f,
}

struct PV {
    p: vec2f,
    v: vec2f,
}

struct Sanitized {
    value: f32,
    bad: bool,
}

struct MaybeTensions {
    t: vec2f,
    ok: bool,
}

struct StepResult {
    reward: f32,
    error: f32,
    tension: vec2f,
    terminated: bool,
    truncated: bool,
    invalid_action: bool,
}

struct Obs {
    lo: vec4f,
    hi: vec4f,
}

// Both cables from the end-effector: d_i = a_i - p and r_i = 1 / |d_i| (0 for a cable shorter
// than MIN_CABLE_LENGTH), the two inverses from one division (a division or square root costs
// several times a multiplication on every adapter; lavapipe computes inverseSqrt as 1 / sqrt).
struct Cables {
    d1: vec2f,
    d2: vec2f,
    r1: f32,
    r2: f32,
}

fn cables(p: vec2f) -> Cables {
    let d1 = prm.anchor1 - p;
    let d2 = prm.anchor2 - p;
    let l1 = sqrt(dot(d1, d1));
    let l2 = sqrt(dot(d2, d2));
    let l1s = max(l1, MIN_CABLE_LENGTH);
    let l2s = max(l2, MIN_CABLE_LENGTH);
    let q = 1.0 / (l1s * l2s);
    return Cables(d1, d2, select(0.0, l2s * q, l1 > MIN_CABLE_LENGTH), select(0.0, l1s * q, l2 > MIN_CABLE_LENGTH));
}

// Unit vectors from the end-effector toward each attachment point: e_i = (a_i - p) / |a_i - p|.
fn cable_units(p: vec2f) -> Units {
    let c = cables(p);
    return Units(c.d1 * c.r1, c.d2 * c.r2);
}

// Forward dynamics (eq. 4-5): p'' = (1/m) M t + g, M = [e1 e2], as d_i (r_i t_i / m) + g.
fn acceleration(p: vec2f, t: vec2f) -> vec2f {
    return acceleration_at(cables(p), t);
}

// `acceleration` with the cables of p already known (the `_at` functions below take them: the
// cables of the state after a step are those its acceleration was computed with, and those
// the next step starts from, so a loop of steps computes them once per step, not twice).
fn acceleration_at(c: Cables, t: vec2f) -> vec2f {
    let tm = t * prm.inv_mass;
    return c.d1 * (c.r1 * tm.x) + c.d2 * (c.r2 * tm.y) + prm.gravity;
}

// Clamp an action component to [-1, 1]; a NaN becomes 0 and is reported.
fn sanitize_action(a: f32) -> Sanitized {
    if (is_nan_f32(a)) {
        return Sanitized(0.0, true);
    }
    return Sanitized(clamp(a, -1.0, 1.0), false);
}

// Eq. 10 (`paper`: t = t_max (a + 1); `half`: t = t_max (a + 1) / 2), for a sanitized action.
fn tension_from_action(a: f32) -> f32 {
    return prm.t_scale * (a + 1.0);
}

// Tensions holding the mass at rest at p: solve M t = -m g. ok = false where M is singular.
fn static_tensions(p: vec2f) -> MaybeTensions {
    return static_tensions_at(cables(p));
}

fn static_tensions_at(c: Cables) -> MaybeTensions {
    let u = Units(c.d1 * c.r1, c.d2 * c.r2);
    let det = u.e1.x * u.e2.y - u.e2.x * u.e1.y;
    if (abs(det) < 1e-12) {
        return MaybeTensions(vec2f(0.0), false);
    }
    let f = -prm.mass * prm.gravity;
    let inv_det = 1.0 / det;
    let t1 = (f.x * u.e2.y - u.e2.x * f.y) * inv_det;
    let t2 = (u.e1.x * f.y - f.x * u.e1.y) * inv_det;
    return MaybeTensions(vec2f(t1, t2), true);
}

// Can the mass be held at rest at p with tensions in [0, (1 - margin) t_hi]?
fn holdable(p: vec2f, margin: f32) -> bool {
    let s = static_tensions(p);
    let hi = (1.0 - margin) * prm.t_hi;
    return s.ok && all(s.t >= vec2f(0.0)) && all(s.t <= vec2f(hi));
}

// Gravity-compensating tensions at p, limited to [0, t_hi] (the residual action's base).
fn compensating_tensions(p: vec2f) -> vec2f {
    return compensating_tensions_at(cables(p));
}

fn compensating_tensions_at(c: Cables) -> vec2f {
    let s = static_tensions_at(c);
    if (!s.ok) {
        return vec2f(prm.t_hi);
    }
    return clamp(s.t, vec2f(0.0), vec2f(prm.t_hi));
}

// The PD controller's desired acceleration toward p_d at rest (step reference, prm.kp / prm.kd:
// control.wgsl).
fn pd_desired_acceleration(p: vec2f, v: vec2f, p_d: vec2f) -> vec2f {
    return desired_acceleration(p, v, p_d, vec2f(0.0), vec2f(0.0), pd_gains());
}

// Tensions that give the mass at p the acceleration a_d as nearly as [0, t_hi] allows.
fn allocate(p: vec2f, a_d: vec2f) -> vec2f {
    return box_lsq_tensions(cable_units(p), required_force(a_d), prm.t_hi);
}

// The PD controller's tensions: the base of the pd_residual action (src/env/action.rs).
fn pd_residual_base(p: vec2f, v: vec2f, p_d: vec2f) -> vec2f {
    return allocate(p, pd_desired_acceleration(p, v, p_d));
}

// The residual's fade near the target and at low speed (src/env/action.rs), each factor 1 where
// its parameter is 0, through selects: a branch on the uniform alone is what lavapipe inlines
// (tests/gpu_wgsl_rules.rs).
fn residual_fade_factor(s: EnvState) -> f32 {
    let eps = length(s.p_d - s.p);
    let speed = length(s.v);
    let near = select(1.0, eps / (eps + prm.residual_fade), prm.residual_fade > 0.0);
    let moving = select(1.0, speed / (speed + prm.residual_fade_speed), prm.residual_fade_speed > 0.0);
    return near * moving;
}

// Tensions (N) for a sanitized normalized action at state s, per `task.action` (src/env/action.rs).
fn tensions(action: vec2f, s: EnvState) -> vec2f {
    return tensions_at(action, s, cables(s.p));
}

fn tensions_at(action: vec2f, s: EnvState, c: Cables) -> vec2f {
    if (ACTION_MODE == 0u) {
        return vec2f(tension_from_action(action.x), tension_from_action(action.y));
    }
    let k = prm.residual_scale * prm.t_scale * residual_fade_factor(s);
    if (ACTION_MODE == 3u) {
        return allocate(s.p, pd_desired_acceleration(s.p, s.v, s.p_d) + action * (k * prm.inv_mass));
    }
    var base: vec2f;
    if (ACTION_MODE == 1u) {
        base = compensating_tensions_at(c);
    } else {
        base = pd_residual_base(s.p, s.v, s.p_d);
    }
    return clamp(base + k * action, vec2f(0.0), vec2f(prm.t_hi));
}

// The paper's Euler step (eq. 7-8): both updates use the old velocity and acceleration.
fn euler_step(p: vec2f, v: vec2f, t: vec2f) -> PV {
    return euler_step_at(p, v, t, cables(p));
}

fn euler_step_at(p: vec2f, v: vec2f, t: vec2f, c: Cables) -> PV {
    let a = acceleration_at(c, t);
    return PV(p + v * prm.dt + a * prm.half_dt_sq, v + a * prm.dt);
}

// Classic RK4 on the state (p, v), tension held constant over the step.
fn rk4_step(p: vec2f, v: vec2f, t: vec2f) -> PV {
    return rk4_step_at(p, v, t, cables(p));
}

fn rk4_step_at(p: vec2f, v: vec2f, t: vec2f, c: Cables) -> PV {
    let h = prm.dt;
    let hh = prm.half_dt;
    let k1v = acceleration_at(c, t);
    let k1p = v;
    let k2v = acceleration(p + k1p * hh, t);
    let k2p = v + k1v * hh;
    let k3v = acceleration(p + k2p * hh, t);
    let k3p = v + k2v * hh;
    let k4v = acceleration(p + k3p * h, t);
    let k4p = v + k3v * h;
    return PV(
        p + (k1p + k2p * 2.0 + k3p * 2.0 + k4p) * prm.sixth_dt,
        v + (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * prm.sixth_dt,
    );
}

fn integrate(p: vec2f, v: vec2f, t: vec2f) -> PV {
    return integrate_at(p, v, t, cables(p));
}

fn integrate_at(p: vec2f, v: vec2f, t: vec2f, c: Cables) -> PV {
    if (INTEGRATOR == 0u) {
        return euler_step_at(p, v, t, c);
    }
    return rk4_step_at(p, v, t, c);
}

// Is p outside the wall box? (NaN counts as outside.)
fn outside(p: vec2f) -> bool {
    if (!(is_finite_f32(p.x) && is_finite_f32(p.y))) {
        return true;
    }
    return p.x < prm.walls_lo.x || p.x > prm.walls_hi.x || p.y < prm.walls_lo.y || p.y > prm.walls_hi.y;
}

// Inelastic walls: clamp the position into the box and zero the velocity component pointing
// further out. A non-finite state is put back at the box centre at rest.
fn apply_walls(p: vec2f, v: vec2f) -> PV {
    if (!all_finite4(vec4f(p, v))) {
        return PV(prm.walls_centre, vec2f(0.0));
    }
    var q = p;
    var w = v;
    if (q.x < prm.walls_lo.x) {
        q.x = prm.walls_lo.x;
        w.x = max(w.x, 0.0);
    } else if (q.x > prm.walls_hi.x) {
        q.x = prm.walls_hi.x;
        w.x = min(w.x, 0.0);
    }
    if (q.y < prm.walls_lo.y) {
        q.y = prm.walls_lo.y;
        w.y = max(w.y, 0.0);
    } else if (q.y > prm.walls_hi.y) {
        q.y = prm.walls_hi.y;
        w.y = min(w.y, 0.0);
    }
    return PV(q, w);
}

// Rewards r1 (eq. 15), r2 (eq. 16), r3 (eq. 17) of the position error eps, minus k_distance eps.
fn reward(eps: f32) -> f32 {
    var r: f32;
    if (REWARD == 0u) {
        r = -prm.k.x * eps;
    } else if (REWARD == 1u) {
        r = -prm.k.y * eps * eps;
    } else {
        r = prm.k.z / (1.0 + prm.k.w * eps);
    }
    return r - prm.k_distance * eps;
}

// The tensions that gave acceleration a at p: [e1 e2] t = m (a - g); zero where M is singular.
fn previous_tensions(p: vec2f, a: vec2f) -> vec2f {
    return previous_tensions_at(cables(p), a);
}

fn previous_tensions_at(c: Cables, a: vec2f) -> vec2f {
    let u = Units(c.d1 * c.r1, c.d2 * c.r2);
    let det = u.e1.x * u.e2.y - u.e2.x * u.e1.y;
    let f = (a - prm.gravity) * prm.mass;
    let inv_det = 1.0 / select(1.0, det, abs(det) >= 1e-12);
    let t = vec2f((f.x * u.e2.y - u.e2.x * f.y) * inv_det, (u.e1.x * f.y - f.x * u.e1.y) * inv_det);
    return select(vec2f(0.0), t, abs(det) >= 1e-12);
}

// k_rate (|t1 - t1'| + |t2 - t2'|): the tension-rate penalty of applying t in state s (cables c of
// s.p); only where the pipeline constant RATE_PENALTY says k_rate is set (a branch on the uniform
// alone would recompile the shader at every dispatch on lavapipe).
fn rate_penalty(s: EnvState, t: vec2f) -> f32 {
    return rate_penalty_at(s, t, cables(s.p));
}

fn rate_penalty_at(s: EnvState, t: vec2f, c: Cables) -> f32 {
    if (!RATE_PENALTY) {
        return 0.0;
    }
    let tp = previous_tensions_at(c, s.a);
    return prm.k_rate * (abs(t.x - tp.x) + abs(t.y - tp.y));
}

// Total energy under constant tension t (diagnostic; the same potential as the reference).
fn energy(p: vec2f, v: vec2f, t: vec2f) -> f32 {
    return 0.5 * prm.mass * dot(v, v) - prm.mass * dot(prm.gravity, p)
        + t.x * length(prm.anchor1 - p) + t.y * length(prm.anchor2 - p);
}

// The observation (8 floats) of a state whose last applied acceleration is `a`.
fn observation(p: vec2f, v: vec2f, a: vec2f, p_d: vec2f) -> Obs {
    if (OBSERVATION == 0u) {
        return Obs(vec4f(p, v), vec4f(a, p_d));
    }
    return Obs(vec4f(prm.obs_error_scale * (p_d - p), v), vec4f(a * prm.inv_g_norm, p_d));
}

// Clamp raw tensions (N) to [0, t_hi]; a NaN becomes 0 and is reported.
fn sanitize_tension(t: f32) -> Sanitized {
    if (is_nan_f32(t)) {
        return Sanitized(0.0, true);
    }
    return Sanitized(clamp(t, 0.0, prm.t_hi), false);
}

// integrate -> walls -> reward -> termination/truncation under tensions t. No reset here.
fn advance(s: ptr<function, EnvState>, t: vec2f) -> StepResult {
    var c = cables((*s).p);
    return advance_at(s, t, &c);
}

// `advance` from the cables `c` of the state; leaves in `c` those of the new state.
fn advance_at(s: ptr<function, EnvState>, t: vec2f, c: ptr<function, Cables>) -> StepResult {
    let rate = rate_penalty_at(*s, t, *c);
    let next = integrate_at((*s).p, (*s).v, t, *c);
    var terminated = false;
    var pv = next;
    if (WORKSPACE == 0u) {
        pv = apply_walls(next.p, next.v);
    } else if (WORKSPACE == 1u) {
        if (outside(next.p)) {
            terminated = true;
            pv = apply_walls(next.p, next.v);
        }
    } else if (!all_finite4(vec4f(next.p, next.v))) {
        // free: the episode ends on the last finite state.
        terminated = true;
        pv = PV((*s).p, (*s).v);
    } else {
        terminated = outside(next.p);
    }
    (*s).p = pv.p;
    (*s).v = pv.v;
    *c = cables(pv.p);
    (*s).a = acceleration_at(*c, t);
    (*s).step = (*s).step + 1u;
    let error = length((*s).p_d - pv.p);
    var r = reward(error) - rate;
    if (terminated) {
        r = r - prm.terminate_penalty;
    }
    let truncated = !terminated && (*s).step >= prm.episode_steps;
    return StepResult(r, error, t, terminated, truncated, false);
}

// action -> tension -> integrate -> walls -> reward -> termination/truncation (Rust `step`).
fn env_step(s: ptr<function, EnvState>, action: vec2f) -> StepResult {
    var c = cables((*s).p);
    return env_step_at(s, action, &c);
}

// `env_step` from the cables `c` of the state; leaves in `c` those of the new state.
fn env_step_at(s: ptr<function, EnvState>, action: vec2f, c: ptr<function, Cables>) -> StepResult {
    let a0 = sanitize_action(action.x);
    let a1 = sanitize_action(action.y);
    let t = tensions_at(vec2f(a0.value, a1.value), *s, *c);
    var r = advance_at(s, t, c);
    r.invalid_action = a0.bad || a1.bad;
    return r;
}

// A step driven by tensions in newtons (open-loop files, classical controllers).
fn step_tensions(s: ptr<function, EnvState>, tension: vec2f) -> StepResult {
    let t0 = sanitize_tension(tension.x);
    let t1 = sanitize_tension(tension.y);
    var r = advance(s, vec2f(t0.value, t1.value));
    r.invalid_action = t0.bad || t1.bad;
    return r;
}
