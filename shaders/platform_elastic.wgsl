// Elastic cables in f32 (robot.cable = "elastic"): the functions of src/env/platform/elastic.rs,
// name for name: a spring-damper per cable in series with its winch, the winch rate law, the
// sub-steps. Follows shaders/platform.wgsl (its body, derivative and step functions, and the
// pipeline constants ELASTIC and SUBSTEPS); src/env/gpu_platform.rs concatenates them.

struct Winches {
    l0: array<f32, 8>,
    rate: array<f32, 8>,
}

struct Lengths {
    len: array<f32, 8>,
    rate: array<f32, 8>,
}

// Each cable's length |a_j - x_j| and its rate l_j' = -u_j . (v + (R w) x R b_j).
fn lengths_and_rates(b: Body) -> Lengths {
    let rot = rotation(b.q);
    let w_world = rot * b.w;
    var out: Lengths;
    for (var j = 0u; j < M; j++) {
        let rb = rot * pp.attach[j].xyz;
        let d = pp.anchors[j].xyz - (b.p + rb);
        let l = length(d);
        out.len[j] = l;
        let x_dot = b.v + cross(w_world, rb);
        out.rate[j] = select(0.0, -dot(d / l, x_dot), l > 0.0);
    }
    return out;
}

// One cable's tension: the spring-damper while stretched and pulling, else 0 (slack).
fn cable_tension(len: f32, len_rate: f32, l0: f32, l0_rate: f32, ea: f32, damping: f32) -> f32 {
    let stretch = len - l0;
    let t = max(ea / l0 * stretch + damping / l0 * (len_rate - l0_rate), 0.0);
    return select(t, 0.0, (stretch <= 0.0) | (l0 <= 0.0));
}

fn elastic_tensions(b: Body, w: Winches) -> array<f32, 8> {
    let lr = lengths_and_rates(b);
    var t: array<f32, 8>;
    for (var j = 0u; j < M; j++) {
        t[j] = cable_tension(lr.len[j], lr.rate[j], w.l0[j], w.rate[j], lane(pp.ea, j), lane(pp.damping, j));
    }
    return t;
}

// The winch rates of one control step: the rate r that makes the cable carry its commanded
// tension at the step's end, its length predicted as l + l' dt (`elastic::winch_rates`; the
// stretch l - L0 formed first, which f32 keeps to the ulp of l).
fn winch_rates(b: Body, l0: array<f32, 8>, t_cmd: array<f32, 8>) -> array<f32, 8> {
    let lr = lengths_and_rates(b);
    var rate: array<f32, 8>;
    for (var j = 0u; j < M; j++) {
        let ea = lane(pp.ea, j);
        let d = lane(pp.damping, j);
        let t = max(t_cmd[j], 0.0);
        let num = ea * ((lr.len[j] - l0[j]) + lr.rate[j] * pp.dt) + d * lr.rate[j] - t * l0[j];
        rate[j] = clamp(num / ((ea + t) * pp.dt + d), -pp.speed_max, pp.speed_max);
    }
    return rate;
}

fn advance_winches(w: Winches, h: f32) -> Winches {
    var out = w;
    for (var j = 0u; j < M; j++) {
        out.l0[j] += w.rate[j] * h;
    }
    return out;
}

// The body's derivative with the tensions of a stage's state and the winches `frac` of the way
// through the sub-step.
fn elastic_stage(b: Body, w: Winches, frac: f32) -> Deriv {
    return derivative(b, elastic_tensions(b, advance_winches(w, frac * pp.h)));
}

// One sub-step of length h: RK4 over (p, q, v, w, L0), tensions from each stage's state; Euler
// as the ideal cable's with the tensions at the sub-step's start.
fn elastic_substep(b: Body, w: Winches) -> Body {
    if (INTEGRATOR == 0u) {
        return euler_step(b, elastic_tensions(b, w));
    }
    let k1 = elastic_stage(b, w, 0.0);
    let k2 = elastic_stage(offset(b, k1, pp.half_h), w, 0.5);
    let k3 = elastic_stage(offset(b, k2, pp.half_h), w, 0.5);
    let k4 = elastic_stage(offset(b, k3, pp.h), w, 1.0);
    return rk4_combine(b, k1, k2, k3, k4);
}

struct ControlStep {
    body: Body,
    winches: Winches,
    t: array<f32, 8>,
}

// One control step: the winches' rates from the commanded tensions, then SUBSTEPS sub-steps;
// the tensions at the step's end.
fn control_step(b: Body, l0: array<f32, 8>, t_cmd: array<f32, 8>) -> ControlStep {
    var w = Winches(l0, winch_rates(b, l0, t_cmd));
    var body = b;
    for (var s = 0u; s < SUBSTEPS; s++) {
        body = elastic_substep(body, w);
        w = advance_winches(w, pp.h);
    }
    return ControlStep(body, w, elastic_tensions(body, w));
}
