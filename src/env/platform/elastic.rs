//! Elastic cables (`robot.cable = "elastic"`, issue 28 item 4): each cable a spring-damper in
//! series with its winch.
//!
//! Cable j has the unstretched length L0_j that its winch has paid out and the length l_j =
//! |a_j - x_j| of the line from its attachment to its anchor. Its tension is
//!   t_j = max(0, k_j (l_j - L0_j) + c_j (l_j' - L0_j'))  while l_j > L0_j, else 0 (slack),
//! with k_j = EA_j / L0_j and c_j = damping_j / L0_j (Tempel, "Dynamics of cable-driven parallel
//! robots with elastic and flexible, time-varying length cables", Fraunhofer IPA 2019: a linear
//! viscoelastic cable whose stiffness scales with the inverse of its free length).
//!
//! The winch: each control step, the commanded tension t_cmd (an action's or the PD's, the
//! same tensions an ideal cable would take) becomes the winch's rate over the step: the one
//! that brings the cable to t_cmd at the step's end (`winch_rates`), within the speed limit
//! v_max; a reset's winches hold the start pose at its static tensions, L0 = EA l / (EA + t). The step integrates the body and
//! L0 together in `substeps` sub-steps, the tensions recomputed from the state at every stage.
use super::{derivative_at, euler_step, pose_cables, Body, Platform, PoseCables};
use crate::config::Integrator;
use crate::env::allocation::MAX_M;
use crate::env::robot::{Tensions, V3};

/// The cables' elastic parameters, flattened (zeros past `cables`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Elastic {
    pub ea: Tensions,
    pub damping: Tensions,
    pub speed_max: f64,
    pub substeps: u32,
}

/// The winch state of an elastic robot: unstretched lengths and their rate over this step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Winches {
    pub l0: Tensions,
    pub rate: Tensions,
}

/// Each cable's length |a_j - x_j| and its rate of change l_j' = -u_j . x_j'.
pub fn lengths_and_rates(b: &Body, r: &Platform) -> (Tensions, Tensions) {
    lengths_and_rates_at(b, &pose_cables(b.p, &b.q, r), r)
}

/// [`lengths_and_rates`] from the body's pose cables (d_j = a_j - x_j, |d_j| and d_j / |d_j|
/// already taken there).
pub fn lengths_and_rates_at(b: &Body, c: &PoseCables, r: &Platform) -> (Tensions, Tensions) {
    let w_world = c.rot * b.w;
    let (mut len, mut rate) = ([0.0; MAX_M], [0.0; MAX_M]);
    for j in 0..r.cables {
        let l = c.geo.len[j];
        len[j] = l;
        if l > 0.0 {
            let x_dot: V3 = b.v + w_world.cross(&c.rb[j]);
            rate[j] = -c.geo.dir[j].dot(&x_dot);
        }
    }
    (len, rate)
}

/// One cable's tension: the spring-damper while stretched and pulling, else 0 (slack).
pub fn cable_tension(len: f64, len_rate: f64, l0: f64, l0_rate: f64, ea: f64, damping: f64) -> f64 {
    let stretch = len - l0;
    if stretch <= 0.0 || l0 <= 0.0 {
        return 0.0;
    }
    (ea / l0 * stretch + damping / l0 * (len_rate - l0_rate)).max(0.0)
}

/// The cables' tensions at body state `b` with the winches at `w`.
pub fn tensions(b: &Body, w: &Winches, e: &Elastic, r: &Platform) -> Tensions {
    tensions_at(b, &pose_cables(b.p, &b.q, r), w, e, r)
}

/// [`tensions`] from the body's pose cables.
pub fn tensions_at(b: &Body, c: &PoseCables, w: &Winches, e: &Elastic, r: &Platform) -> Tensions {
    let (len, rate) = lengths_and_rates_at(b, c, r);
    let mut t = [0.0; MAX_M];
    for j in 0..r.cables {
        t[j] = cable_tension(len[j], rate[j], w.l0[j], w.rate[j], e.ea[j], e.damping[j]);
    }
    t
}

/// The unstretched length that carries tension `t` at length `len` at rest: EA len / (EA + t).
pub fn length_for_tension(len: f64, t: f64, ea: f64) -> f64 {
    ea * len / (ea + t.max(0.0))
}

/// The winch rates of one control step: the rate r that makes the cable carry its commanded
/// tension at the step's end, its length predicted as l_p = l + l' dt:
///   t_cmd = (EA (l_p - L0 - r dt) + D (l' - r)) / (L0 + r dt),  solved for r,
/// within the speed limit. Exact where the length's rate holds over the step.
pub fn winch_rates(b: &Body, l0: &Tensions, t_cmd: &Tensions, e: &Elastic, r: &Platform) -> Tensions {
    let (len, len_rate) = lengths_and_rates(b, r);
    let dt = r.base.dt;
    let mut rate = [0.0; MAX_M];
    for j in 0..r.cables {
        let (ea, d, t) = (e.ea[j], e.damping[j], t_cmd[j].max(0.0));
        let num = ea * (len[j] + len_rate[j] * dt - l0[j]) + d * len_rate[j] - t * l0[j];
        rate[j] = (num / ((ea + t) * dt + d)).clamp(-e.speed_max, e.speed_max);
    }
    rate
}

/// The winches that hold the body at rest at its pose with tensions `t` (a reset's start).
pub fn winches_at_rest(b: &Body, t: &Tensions, e: &Elastic, r: &Platform) -> Winches {
    let (len, _) = lengths_and_rates(b, r);
    let mut w = Winches::default();
    for j in 0..r.cables {
        w.l0[j] = length_for_tension(len[j], t[j], e.ea[j]);
    }
    w
}

fn advance_winches(w: &Winches, h: f64, r: &Platform) -> Winches {
    let mut out = *w;
    for j in 0..r.cables {
        out.l0[j] += w.rate[j] * h;
    }
    out
}

/// One sub-step of length h: RK4 over (p, q, v, w, L0) with the tensions from each stage's
/// state (L0 moves at its held rate, so its stages are exact); Euler as the ideal cable's with
/// the tensions at the sub-step's start.
pub fn substep(b: &Body, w: &Winches, e: &Elastic, r: &Platform, h: f64) -> (Body, Winches) {
    match r.base.integrator {
        Integrator::Euler => (euler_step(b, &tensions(b, w, e, r), r, h), advance_winches(w, h, r)),
        Integrator::Rk4 => {
            // The stage's pose cables serve both its tensions and its derivative.
            let stage = |body: &Body, frac: f64| {
                let c = pose_cables(body.p, &body.q, r);
                derivative_at(body, &c, &tensions_at(body, &c, &advance_winches(w, frac * h, r), e, r), r)
            };
            let k1 = stage(b, 0.0);
            let b2 = offset(b, &k1, 0.5 * h);
            let k2 = stage(&b2, 0.5);
            let b3 = offset(b, &k2, 0.5 * h);
            let k3 = stage(&b3, 0.5);
            let b4 = offset(b, &k3, h);
            let k4 = stage(&b4, 1.0);
            let s = h / 6.0;
            let q = b.q + (k1.1 + k2.1 * 2.0 + k3.1 * 2.0 + k4.1) * s;
            let next = Body {
                p: b.p + (k1.0 + k2.0 * 2.0 + k3.0 * 2.0 + k4.0) * s,
                q: q.normalize(),
                v: b.v + (k1.2 + k2.2 * 2.0 + k3.2 * 2.0 + k4.2) * s,
                w: b.w + (k1.3 + k2.3 * 2.0 + k3.3 * 2.0 + k4.3) * s,
            };
            (next, advance_winches(w, h, r))
        }
    }
}

fn offset(b: &Body, d: &(V3, nalgebra::Quaternion<f64>, V3, V3), h: f64) -> Body {
    Body { p: b.p + d.0 * h, q: b.q + d.1 * h, v: b.v + d.2 * h, w: b.w + d.3 * h }
}

/// One control step: the winches' rates from the commanded tensions, then `substeps` sub-steps.
/// Returns the body, the winches (their rate the step's) and the tensions at the step's end.
pub fn control_step(b: &Body, l0: &Tensions, t_cmd: &Tensions, e: &Elastic, r: &Platform) -> (Body, Winches, Tensions) {
    let mut w = Winches { l0: *l0, rate: winch_rates(b, l0, t_cmd, e, r) };
    let mut body = *b;
    let h = r.base.dt / e.substeps as f64;
    for _ in 0..e.substeps {
        (body, w) = substep(&body, &w, e, r, h);
    }
    let t = tensions(&body, &w, e, r);
    (body, w, t)
}

/// The energy the undamped cables conserve with the winches stopped: the body's kinetic and
/// potential energy plus each stretched cable's 1/2 k (l - L0)^2.
pub fn energy(b: &Body, l0: &Tensions, e: &Elastic, r: &Platform) -> f64 {
    let (len, _) = lengths_and_rates(b, r);
    let mut en = 0.5 * r.mass * b.v.norm_squared() + 0.5 * b.w.dot(&(r.inertia * b.w)) - r.mass * r.gravity.dot(&b.p);
    for j in 0..r.cables {
        let s = (len[j] - l0[j]).max(0.0);
        en += 0.5 * e.ea[j] / l0[j] * s * s;
    }
    en
}
