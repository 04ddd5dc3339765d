// The computed-tension PD controller in f32: the same functions as src/control.rs, name for name.
// Gains and reference duration come from `prm` (kp, kd, ref_time), set from the ControlConfig of
// each `step_pd` call; the reference kind is the pipeline constant REFERENCE. The episode start for the quintic reference is
// kept per environment in `starts` (declared in step.wgsl), refreshed whenever a state is at its
// step 0, as `control::refresh_starts` does.

// control.reference: 0 step, 1 quintic.
override REFERENCE: u32 = 0u;

// Relative threshold on det(M) / (|e1| |e2|) below which M is treated as singular.
const SINGULAR_DET: f32 = 1e-12;

struct PdGains {
    kp: f32,
    kd: f32,
}

// Kp = omega_n^2, Kd = 2 zeta omega_n, computed in f64 on the host (`GpuParams::set_control`).
fn pd_gains() -> PdGains {
    return PdGains(prm.kp, prm.kd);
}

struct Jerk {
    s: f32,
    ds: f32,
    dds: f32,
}

// Minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and its first two derivatives,
// for tau clamped to [0, 1] (s' = s'' = 0 outside).
fn min_jerk(tau: f32) -> Jerk {
    if (!(tau > 0.0)) {
        return Jerk(0.0, 0.0, 0.0);
    }
    if (tau >= 1.0) {
        return Jerk(1.0, 0.0, 0.0);
    }
    let t2 = tau * tau;
    let t3 = t2 * tau;
    let s = t3 * (10.0 + tau * (-15.0 + 6.0 * tau));
    let ds = t2 * (30.0 + tau * (-60.0 + 30.0 * tau));
    let dds = tau * (60.0 + tau * (-180.0 + 120.0 * tau));
    return Jerk(s, ds, dds);
}

struct Ref {
    p: vec2f,
    v: vec2f,
    a: vec2f,
}

// Quintic (minimum-jerk) reference from `start` (at rest, t = 0) to `p_d` (at rest, t = T).
// A duration <= 0 (which a validated config never has) gives the target at rest, as in the
// Rust, through selects: a branch on a uniform alone makes lavapipe recompile the shader at
// every dispatch.
fn quintic_reference(start: vec2f, p_d: vec2f, t: f32, duration: f32) -> Ref {
    let d = p_d - start;
    let ok = duration > 0.0;
    let dur = select(1.0, duration, ok);
    let j = min_jerk(select(2.0, t / dur, ok));
    return Ref(select(p_d, start + d * j.s, ok), d * (j.ds / dur), d * (j.dds / (dur * dur)));
}

// The reference `control.reference` asks for at time `t` since the episode began.
fn reference(start: vec2f, p_d: vec2f, t: f32) -> Ref {
    if (REFERENCE == 0u) {
        return Ref(p_d, vec2f(0.0), vec2f(0.0));
    }
    return quintic_reference(start, p_d, t, prm.ref_time);
}

// a_d = a_ref + Kp (p_ref - p) + Kd (v_ref - v).
fn desired_acceleration(p: vec2f, v: vec2f, p_ref: vec2f, v_ref: vec2f, a_ref: vec2f, gains: PdGains) -> vec2f {
    return a_ref + (p_ref - p) * gains.kp + (v_ref - v) * gains.kd;
}

// The force the cables must supply for acceleration `a_d`: f = m (a_d - g).
fn required_force(a_d: vec2f) -> vec2f {
    return (a_d - prm.gravity) * prm.mass;
}

// |t1 e1 + t2 e2 - f|^2.
fn residual_sq(e: Units, t: vec2f, f: vec2f) -> f32 {
    let r = e.e1 * t.x + e.e2 * t.y - f;
    return dot(r, r);
}

// argmin_{0 <= t <= t_hi} |t_fixed e_fixed + t e_free - f|^2; 0 for a zero e_free.
fn edge_tension(e_fixed: vec2f, t_fixed: f32, e_free: vec2f, f: vec2f, t_hi: f32) -> f32 {
    let n2 = dot(e_free, e_free);
    if (!(n2 > 0.0)) {
        return 0.0;
    }
    let r = f - e_fixed * t_fixed;
    return clamp(dot(e_free, r) / n2, 0.0, t_hi);
}

// Unconstrained solution of M t = f, M = [e1 e2]; ok = false where M is (nearly) singular.
fn solve_2x2(e: Units, f: vec2f) -> MaybeTensions {
    let det = e.e1.x * e.e2.y - e.e2.x * e.e1.y;
    let scale = length(e.e1) * length(e.e2);
    if (!(abs(det) > SINGULAR_DET * scale)) {
        return MaybeTensions(vec2f(0.0), false);
    }
    let inv_det = 1.0 / det;
    return MaybeTensions(vec2f((f.x * e.e2.y - e.e2.x * f.y) * inv_det, (e.e1.x * f.y - f.x * e.e1.y) * inv_det), true);
}

// The exact solution of min |M t - f|^2 subject to 0 <= t_i <= t_hi: the interior solution if
// it is in the box, else the best of the four edges (first strictly smaller residual wins:
// interior, then t1 = 0, t1 = t_hi, t2 = 0, t2 = t_hi). Non-finite results give [0, 0].
fn box_lsq_tensions(e: Units, f: vec2f, t_hi: f32) -> vec2f {
    var best = vec2f(0.0);
    var best_r = bitcast<f32>(0x7f800000u);
    let s = solve_2x2(e, f);
    if (s.ok && s.t.x >= 0.0 && s.t.x <= t_hi && s.t.y >= 0.0 && s.t.y <= t_hi) {
        best = s.t;
        best_r = residual_sq(e, s.t, f);
    }
    let c0 = vec2f(0.0, edge_tension(e.e1, 0.0, e.e2, f, t_hi));
    let c1 = vec2f(t_hi, edge_tension(e.e1, t_hi, e.e2, f, t_hi));
    let c2 = vec2f(edge_tension(e.e2, 0.0, e.e1, f, t_hi), 0.0);
    let c3 = vec2f(edge_tension(e.e2, t_hi, e.e1, f, t_hi), t_hi);
    let r0 = residual_sq(e, c0, f);
    if (r0 < best_r) {
        best = c0;
        best_r = r0;
    }
    let r1 = residual_sq(e, c1, f);
    if (r1 < best_r) {
        best = c1;
        best_r = r1;
    }
    let r2 = residual_sq(e, c2, f);
    if (r2 < best_r) {
        best = c2;
        best_r = r2;
    }
    let r3 = residual_sq(e, c3, f);
    if (r3 < best_r) {
        best = c3;
        best_r = r3;
    }
    if (is_finite_f32(best.x) && is_finite_f32(best.y)) {
        return best;
    }
    return vec2f(0.0);
}

// For comparison only: solve M t = f and clamp each tension (falls back to box_lsq_tensions).
fn clamped_tensions(e: Units, f: vec2f, t_hi: f32) -> vec2f {
    let s = solve_2x2(e, f);
    if (s.ok && is_finite_f32(s.t.x) && is_finite_f32(s.t.y)) {
        return clamp(s.t, vec2f(0.0), vec2f(t_hi));
    }
    return box_lsq_tensions(e, f, t_hi);
}

// The controller's tensions (N) for a robot at (p, v) heading for `target`, `time` seconds
// into an episode that began at rest at `start`.
fn pd_tensions(p: vec2f, v: vec2f, p_d: vec2f, start: vec2f, time: f32) -> vec2f {
    let gains = pd_gains();
    let r = reference(start, p_d, time);
    let a_d = desired_acceleration(p, v, r.p, r.v, r.a, gains);
    let f = required_force(a_d);
    return box_lsq_tensions(cable_units(p), f, prm.t_hi);
}

// `pd_tensions` of one state (time = step * dt).
fn pd_tensions_state(s: EnvState, start: vec2f) -> vec2f {
    return pd_tensions(s.p, s.v, s.p_d, start, f32(s.step) * prm.dt);
}

// One step of environment i under the controller: refresh its start (step 0), compute the
// tensions, then step with them exactly as `Input::Tensions` does.
fn step_pd(s: ptr<function, EnvState>, i: u32) -> StepResult {
    if ((*s).step == 0u) {
        starts[i] = (*s).p;
    }
    let t = pd_tensions_state(*s, starts[i]);
    return step_tensions(s, t);
}
