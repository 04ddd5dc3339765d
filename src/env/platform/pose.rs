//! The pose task on a rigid platform: start and target poses, the errors (position in m,
//! orientation as the geodesic angle), the computed-torque PD, how an action becomes tensions,
//! the observation and the step (reward, walls, termination).
//!
//! Orientations of an episode are a pure function of its drawn position: the counter RNG keyed
//! on the position's bits (`orientation_for`). So an evaluation set of positions fixes the whole
//! poses, `cspr eval`'s holdability is decided on the pose the env runs, and nothing else is stored.
use super::elastic::{self, Winches};
use super::{accelerations, allocate_wrench, allocate_wrench_at, apply_walls, gyroscopic, holdable, integrate, rotation, Body, Platform, UQ};
use crate::config::{ActionMode, ControlConfig, PdSaturation, Workspace};
use crate::env::allocation::Structure;
use crate::env::allocation::{Allocation, MAX_M};
use crate::env::control::PdGains;
use crate::env::dynamics::{self, sanitize_action};
use crate::env::rng::draw_unit;
use crate::env::robot::{self, Tensions, V3};
use nalgebra::Quaternion;

/// One environment's state between steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PState {
    pub body: Body,
    pub target_p: V3,
    pub target_q: UQ,
    pub start_p: V3,
    /// Tensions of the step before (0 after a reset): the rate penalty's `t'`. With elastic
    /// cables, the commanded ones (what the action chose).
    pub t_prev: Tensions,
    /// Elastic cables: the winches' unstretched lengths and the last step's rates (zero for
    /// ideal cables).
    pub winches: Winches,
    pub step: u32,
    pub episode: u32,
}

/// What one step reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PStepResult {
    pub reward: f64,
    /// Position error after the step (m).
    pub error: f64,
    /// Orientation error after the step: the geodesic angle (rad).
    pub angle_error: f64,
    pub tension: Tensions,
    pub terminated: bool,
    pub truncated: bool,
    pub invalid_action: bool,
    pub infeasible: bool,
}

/// Which of an episode's orientations a draw is for (the RNG's `env` word).
const SALT_START: u32 = 0x5354_4152;
const SALT_TARGET: u32 = 0x5441_5247;

/// A rotation of angle uniform in [0, range] about an axis uniform on the sphere (planar: about
/// z, angle uniform in [-range, range]), keyed on the bits of `point`.
pub fn orientation_for(point: V3, range: f64, salt: u32, r: &Platform) -> UQ {
    if range == 0.0 {
        return UQ::identity();
    }
    let key = point.x.to_bits() ^ point.y.to_bits().rotate_left(21) ^ point.z.to_bits().rotate_left(42);
    let u = |k: u32| draw_unit(key, salt, 0, k);
    if r.dim == 2 {
        return UQ::from_scaled_axis(V3::z() * (range * (2.0 * u(0) - 1.0)));
    }
    let (cz, phi) = (2.0 * u(0) - 1.0, std::f64::consts::TAU * u(1));
    let s = (1.0 - cz * cz).max(0.0).sqrt();
    UQ::from_scaled_axis(V3::new(s * phi.cos(), s * phi.sin(), cz) * (range * u(2)))
}

pub fn target_orientation(target: V3, r: &Platform) -> UQ {
    orientation_for(target, r.target_range, SALT_TARGET, r)
}

pub fn start_orientation(start: V3, r: &Platform) -> UQ {
    orientation_for(start, r.start_range, SALT_START, r)
}

/// Is the target pose at `target` (its orientation from `target_orientation`) holdable?
pub fn holdable_target(target: V3, r: &Platform, margin: f64) -> bool {
    holdable(target, target_orientation(target, r).quaternion(), r, margin)
}

/// The rotation from the current to the target orientation as a rotation vector in the body
/// frame (the shortest way: |e| <= pi), and its length, the geodesic angle.
pub fn orientation_error(q: &UQ, target: &UQ) -> V3 {
    (q.inverse() * target).scaled_axis()
}

pub fn angle_between(q: &UQ, target: &UQ) -> f64 {
    q.angle_to(target)
}

/// The planar angle theta of an orientation about z.
pub fn theta(q: &UQ) -> f64 {
    let c = q.quaternion();
    2.0 * c.k.atan2(c.w)
}

/// The computed-torque PD's wrench (world frame): f = m (Kp e_p - Kd v - g),
/// tau = R (I (Kp e_r - Kd w) + w x I w), the target at rest.
pub fn pd_wrench(s: &PState, r: &Platform, g: &PdGains) -> (V3, V3) {
    let b = &s.body;
    let a_d = (s.target_p - b.p) * g.kp - b.v * g.kd;
    let f = (a_d - r.gravity) * r.mass;
    let e_r = orientation_error(&b.orientation(), &s.target_q);
    let alpha = e_r * g.kp - b.w * g.kd;
    let tau_b = r.inertia * alpha + gyroscopic(b.w, r);
    (f, rotation(&b.q) * tau_b)
}

/// Halvings of the PD's dynamic wrench tried when the limits cannot give all of it.
const SCALE_HALVINGS: u32 = 6;

/// The PD's tensions: its wrench allocated at the current pose. Where no tension set gives it
/// (flagged infeasible), the largest share s of the dynamic part, s in {1/2, 1/4, ...}
/// (`SCALE_HALVINGS` of them), on top of the gravity compensation that is feasible: so a saturated
/// move keeps the direction of both its force and its torque (the nearest-wrench answer trades
/// torque, in N m, against force, in N, and can spin the platform away on long moves).
/// `platform.pd_saturation = "bisection"`: the largest share to 2^-N instead ([`pd_bisection`]).
pub fn pd_tensions(s: &PState, r: &Platform, g: &PdGains) -> Allocation {
    let (f, tau) = pd_wrench(s, r, g);
    // One structure matrix for the pose, whichever wrenches are tried on it.
    let a = super::structure(s.body.p, &s.body.q, r);
    let full = allocate_wrench_at(&a, f, tau, r);
    if full.feasible {
        return full;
    }
    if r.pd_saturation == PdSaturation::Bisection {
        return pd_bisection(&a, f, tau, r).0;
    }
    let f_static = -r.gravity * r.mass;
    let mut k = 0.5;
    for _ in 0..SCALE_HALVINGS {
        let al = allocate_wrench_at(&a, f_static + (f - f_static) * k, tau * k, r);
        if al.feasible {
            return Allocation { feasible: false, ..al };
        }
        k *= 0.5;
    }
    full
}

/// `platform.pd_saturation = "bisection"` where the PD's wrench (f, tau) is infeasible at the
/// pose of structure `a`: the static wrench (-m g, 0) alone if even it is infeasible (its nearest
/// tensions), else the share s of the dynamic part bisected in [0, 1] for `pd_bisections`
/// iterations (lo feasible, hi infeasible) and the allocation at lo; flagged infeasible either
/// way; and the share applied (0: the static wrench). The feasible shares are an interval [0, s*] (a line through a convex set), so the answer
/// is within 2^-N below s* wherever the tests near s* fall: two backends that disagree about one
/// test point still end in overlapping brackets, and the tensions are continuous up to 2^-N.
pub fn pd_bisection(a: &Structure, f: V3, tau: V3, r: &Platform) -> (Allocation, f64) {
    let f_static = -r.gravity * r.mass;
    let mut best = allocate_wrench_at(a, f_static, V3::zeros(), r);
    let (mut lo, mut hi) = (0.0, 1.0);
    if best.feasible {
        for _ in 0..r.pd_bisections {
            let mid = 0.5 * (lo + hi);
            let al = allocate_wrench_at(a, f_static + (f - f_static) * mid, tau * mid, r);
            if al.feasible {
                (lo, best) = (mid, al);
            } else {
                hi = mid;
            }
        }
    }
    (Allocation { feasible: false, ..best }, lo)
}

pub fn pd_tensions_ctrl(s: &PState, r: &Platform, ctrl: &ControlConfig) -> Allocation {
    pd_tensions(s, r, &PdGains::from_config(ctrl))
}

/// The static tensions at the current pose: the allocation of (-m g, 0).
pub fn compensating_tensions(s: &PState, r: &Platform) -> Allocation {
    allocate_wrench(s.body.p, &s.body.q, -r.gravity * r.mass, V3::zeros(), r)
}

/// The residual's fade near the target (position error) and at low speed.
fn residual_fade_factor(s: &PState, r: &Platform) -> f64 {
    let fade = |x: f64, scale: f64| if scale > 0.0 { x / (x + scale) } else { 1.0 };
    fade(pose_error(s, r), r.base.residual_fade) * fade(s.body.v.norm(), r.base.residual_fade_speed)
}

/// |e_p| + angle_weight * angle: the reward's error.
pub fn pose_error(s: &PState, r: &Platform) -> f64 {
    (s.target_p - s.body.p).norm() + r.angle_weight * angle_between(&s.body.orientation(), &s.target_q)
}

/// Tensions for a sanitized normalized action: absolute (eq. 10 per cable), or a residual of
/// half each range around the static tensions (`residual`) or the PD's (`pd_residual`); and
/// whether the allocation used was infeasible.
pub fn tensions(action: &[f64], s: &PState, r: &Platform) -> (Tensions, bool) {
    // The fade (an atan2 and two norms) only where a residual is taken: absolute never reads it.
    let around = |base: Allocation| {
        let fade = r.base.residual_scale * residual_fade_factor(s, r);
        let mut t = [0.0; MAX_M];
        for j in 0..r.cables {
            t[j] = (base.t[j] + fade * r.t_half(j) * action[j]).clamp(r.t_lo[j], r.t_hi[j]);
        }
        (t, !base.feasible)
    };
    match r.base.action {
        ActionMode::Residual => around(compensating_tensions(s, r)),
        ActionMode::PdResidual => around(pd_tensions(s, r, &PdGains { kp: r.base.pd_kp, kd: r.base.pd_kd })),
        // `pd_accel_residual` is refused for platforms by the config; absolute for any other.
        _ => {
            let mut t = [0.0; MAX_M];
            for j in 0..r.cables {
                t[j] = r.t_lo[j] + r.t_half(j) * (action[j] + 1.0);
            }
            (t, false)
        }
    }
}

/// Floats of the observation: planar 14, spatial 30 (see `observation`).
pub fn obs_dim(r: &Platform) -> usize {
    if r.dim == 2 {
        14
    } else {
        30
    }
}

/// An orientation in a continuous form: planar (cos theta, sin theta); spatial the first two
/// columns of R (Zhou et al., "On the continuity of rotation representations", CVPR 2019).
fn push_orientation(q: &UQ, r: &Platform, out: &mut Vec<f64>) {
    if r.dim == 2 {
        let th = theta(q);
        out.extend([th.cos(), th.sin()]);
    } else {
        let m = q.to_rotation_matrix().into_inner();
        out.extend([m[(0, 0)], m[(1, 0)], m[(2, 0)], m[(0, 1)], m[(1, 1)], m[(2, 1)]]);
    }
}

/// The observation: [s e_p, orientation error (R^T R_d, continuous), v, w, a / |g|, w' / |g|
/// (the last tensions' accelerations), p_d, the target orientation], d or the rotation's size
/// each; `s` = `task.obs_error_scale`. The planar angular terms are the z components.
pub fn observation(s: &PState, r: &Platform, t_last: &Tensions, out: &mut Vec<f64>) {
    out.clear();
    let b = &s.body;
    let q = b.orientation();
    let d = r.dim;
    let g = r.gravity.norm().max(1e-12);
    let (a, dw) = accelerations(b, t_last, r);
    let ang = |v: V3, out: &mut Vec<f64>| if d == 2 { out.push(v.z) } else { out.extend(v.iter()) };
    out.extend(((s.target_p - b.p) * r.base.obs_error_scale).iter().take(d));
    push_orientation(&(q.inverse() * s.target_q), r, out);
    out.extend(b.v.iter().take(d));
    ang(b.w, out);
    out.extend((a / g).iter().take(d));
    ang(dw / g, out);
    out.extend(s.target_p.iter().take(d));
    push_orientation(&s.target_q, r, out);
}

/// The state an observation describes (`observation`'s inverse): position, orientation,
/// velocity, body angular velocity, acceleration and the target pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservedPose {
    pub p: V3,
    pub q: UQ,
    pub v: V3,
    pub w: V3,
    pub a: V3,
    /// The target pose the observation carries.
    pub target_p: V3,
    pub target_q: UQ,
}

/// An orientation from `push_orientation`'s numbers: the angle (cos, sin) about z, or the first
/// two columns of R (the third their cross product, after Gram-Schmidt for f32 input).
fn read_orientation(o: &[f64], r: &Platform) -> UQ {
    if r.dim == 2 {
        return UQ::from_scaled_axis(V3::z() * o[1].atan2(o[0]));
    }
    let c0 = V3::new(o[0], o[1], o[2]).normalize();
    let c1 = V3::new(o[3], o[4], o[5]);
    let c1 = (c1 - c0 * c0.dot(&c1)).normalize();
    let m = nalgebra::Matrix3::from_columns(&[c0, c1, c0.cross(&c1)]);
    UQ::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

/// Decodes an observation: p = p_d - e_p / s, R = R_d (R^T R_d)^T, a = (a / |g|) |g|.
pub fn decode_observation(o: &[f64], r: &Platform) -> ObservedPose {
    let d = r.dim;
    let (rot, ang) = if d == 2 { (2, 1) } else { (6, 3) };
    let vec_at = |k: usize, n: usize| V3::from_fn(|i, _| if i < n { o[k + i] } else { 0.0 });
    let ang_at = |k: usize| if d == 2 { V3::new(0.0, 0.0, o[k]) } else { vec_at(k, 3) };
    let mut k = 0;
    let e_p = vec_at(k, d);
    k += d;
    let err = read_orientation(&o[k..k + rot], r);
    k += rot;
    let v = vec_at(k, d);
    k += d;
    let w = ang_at(k);
    k += ang;
    let a = vec_at(k, d) * r.gravity.norm().max(1e-12);
    k += d + ang;
    let p_d = vec_at(k, d);
    k += d;
    let q_d = read_orientation(&o[k..k + rot], r);
    ObservedPose { p: p_d - e_p / r.base.obs_error_scale, q: q_d * err.inverse(), v, w, a, target_p: p_d, target_q: q_d }
}

/// The tensions acting on the body now: the last commanded ones (ideal cables) or the elastic
/// cables' at the present state.
pub fn acting_tensions(s: &PState, r: &Platform) -> Tensions {
    match &r.elastic {
        None => s.t_prev,
        Some(e) => elastic::tensions(&s.body, &s.winches, e, r),
    }
}

/// integrate -> walls -> reward -> termination/truncation under commanded tensions t (in the
/// limits): the tensions themselves (ideal cables) or the winches' set points (elastic).
pub fn advance(s: &mut PState, t: &Tensions, r: &Platform) -> PStepResult {
    let rate = if r.base.k_rate == 0.0 { 0.0 } else { r.base.k_rate * (0..r.cables).map(|j| (t[j] - s.t_prev[j]).abs()).sum::<f64>() };
    let (next, acting) = match &r.elastic {
        None => (integrate(&s.body, t, r), *t),
        Some(e) => {
            let (body, winches, acting) = elastic::control_step(&s.body, &s.winches.l0, t, e, r);
            s.winches = winches;
            (body, acting)
        }
    };
    let mut terminated = false;
    let finite = next.p.iter().chain(next.v.iter()).chain(next.w.iter()).all(|x| x.is_finite());
    s.body = match r.base.workspace {
        Workspace::Walls => apply_walls(&next, r),
        Workspace::Terminate => {
            terminated = robot::outside(next.p, &r.walls, r.dim);
            apply_walls(&next, r)
        }
        Workspace::Free => {
            terminated = !finite || robot::outside(next.p, &r.walls, r.dim);
            if finite {
                next
            } else {
                s.body
            }
        }
    };
    s.t_prev = *t;
    s.step += 1;
    let error = (s.target_p - s.body.p).norm();
    let angle_error = angle_between(&s.body.orientation(), &s.target_q);
    let mut reward = dynamics::reward(error + r.angle_weight * angle_error, &r.base) - rate;
    if terminated {
        reward -= r.base.terminate_penalty;
    }
    PStepResult {
        reward,
        error,
        angle_error,
        tension: acting,
        terminated,
        truncated: !terminated && s.step >= r.base.episode_steps,
        invalid_action: false,
        infeasible: false,
    }
}

/// action -> tensions -> advance.
pub fn step(s: &mut PState, action: &[f64], r: &Platform) -> PStepResult {
    let mut a = [0.0; MAX_M];
    let mut bad = false;
    for (j, x) in action.iter().enumerate().take(r.cables) {
        let (v, b) = sanitize_action(*x);
        a[j] = v;
        bad |= b;
    }
    let (t, infeasible) = tensions(&a[..r.cables], s, r);
    let mut out = advance(s, &t, r);
    out.invalid_action = bad;
    out.infeasible = infeasible;
    out
}

/// A step driven by tensions in newtons, clamped to each cable's limits (NaN: t_min, flagged).
pub fn step_tensions(s: &mut PState, tension: &[f64], r: &Platform) -> PStepResult {
    let mut t = [0.0; MAX_M];
    let mut bad = false;
    for j in 0..r.cables {
        if tension[j].is_nan() {
            t[j] = r.t_lo[j];
            bad = true;
        } else {
            t[j] = tension[j].clamp(r.t_lo[j], r.t_hi[j]);
        }
    }
    let mut out = advance(s, &t, r);
    out.invalid_action = bad;
    out
}

/// At rest at `start` (clamped onto the walls) in its start orientation, heading for the target
/// pose at `target`; elastic cables stretched to hold it there.
pub fn start_state(start: V3, target: V3, episode: u32, r: &Platform) -> PState {
    let (p, _) = robot::apply_walls(start, V3::zeros(), &r.walls, r.dim);
    let mut s = PState {
        body: Body::at_rest(p, start_orientation(start, r)),
        target_p: target,
        target_q: target_orientation(target, r),
        start_p: p,
        t_prev: [0.0; MAX_M],
        winches: Winches::default(),
        step: 0,
        episode,
    };
    // Elastic cables start stretched to the static tensions at the start pose: the winches hold it.
    if let Some(e) = &r.elastic {
        s.winches = elastic::winches_at_rest(&s.body, &compensating_tensions(&s, r).t, e, r);
    }
    s
}

/// Start and target positions, uniform in their boxes: `robot::sample_pair`'s draws on the
/// point mass with the platform's geometry and boxes.
pub fn sample_pair(seed: u64, env: u32, episode: u32, r: &Platform) -> (V3, V3) {
    robot::sample_pair(seed, env, episode, &point_mass(r))
}

/// The point mass of the platform's mass on the same anchors, boxes and limits.
pub fn point_mass(r: &Platform) -> robot::Robot {
    robot::Robot {
        base: r.base,
        dim: r.dim,
        cables: r.cables,
        anchors: r.anchors,
        gravity: r.gravity,
        limits: r.limits,
        t_lo: r.t_lo,
        t_hi: r.t_hi,
        start_box: r.start_box,
        target_box: r.target_box,
        walls: r.walls,
        track: false,
    }
}

pub fn reset_state(seed: u64, env: u32, episode: u32, r: &Platform) -> PState {
    let (s, t) = sample_pair(seed, env, episode, r);
    start_state(s, t, episode, r)
}

/// A quaternion from its four numbers (w, x, y, z), for snapshots.
pub fn quat(w: f64, x: f64, y: f64, z: f64) -> Quaternion<f64> {
    Quaternion::new(w, x, y, z)
}

/// Final pose errors over a subset of an evaluation's episodes (each episode's errors averaged
/// over the final window, as `eval`'s final error is).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct PoseMetrics {
    pub episodes: usize,
    pub final_position_error_mm: f64,
    pub final_position_error_mm_max: f64,
    pub final_orientation_error_deg: f64,
    pub final_orientation_error_deg_max: f64,
    /// Both under their tolerances: position under `eval.success_threshold`, orientation under
    /// `platform.orientation_tolerance_deg`.
    pub success_rate: f64,
    /// The lowest tension of any cable over the episodes' final windows (N); NaN for an episode
    /// that terminated before it.
    pub final_min_tension_n: f64,
    /// Episodes with a slack cable (zero tension) in their final window: at rest, none should.
    pub slack_episodes: usize,
}

/// A platform's pose figures in `cspr eval`'s report: all episodes and the holdable targets.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct PoseReport {
    pub position_tolerance_mm: f64,
    pub orientation_tolerance_deg: f64,
    pub all: PoseMetrics,
    pub holdable: PoseMetrics,
}

/// The report from each episode's final position error (m) and orientation error (rad).
/// `final_min_tension`: each episode's lowest cable tension over the final window (N).
pub fn pose_report(final_pos: &[f64], final_angle: &[f64], final_min_tension: &[f64], holdable: &[bool], r: &Platform) -> PoseReport {
    let subset = |keep: &dyn Fn(usize) -> bool| {
        let idx: Vec<usize> = (0..final_pos.len()).filter(|&i| keep(i)).collect();
        if idx.is_empty() {
            return PoseMetrics::default();
        }
        let n = idx.len() as f64;
        let ok = idx.iter().filter(|&&i| final_pos[i] < r.pos_tolerance && final_angle[i] < r.angle_tolerance).count();
        PoseMetrics {
            episodes: idx.len(),
            final_position_error_mm: idx.iter().map(|&i| final_pos[i]).sum::<f64>() / n * 1e3,
            final_position_error_mm_max: idx.iter().map(|&i| final_pos[i]).fold(0.0, f64::max) * 1e3,
            final_orientation_error_deg: idx.iter().map(|&i| final_angle[i]).sum::<f64>() / n * 180.0 / std::f64::consts::PI,
            final_orientation_error_deg_max: idx.iter().map(|&i| final_angle[i]).fold(0.0, f64::max).to_degrees(),
            success_rate: ok as f64 / n,
            final_min_tension_n: idx.iter().map(|&i| final_min_tension[i]).fold(f64::INFINITY, f64::min),
            slack_episodes: idx.iter().filter(|&&i| final_min_tension[i] <= 0.0).count(),
        }
    };
    PoseReport {
        position_tolerance_mm: r.pos_tolerance * 1e3,
        orientation_tolerance_deg: r.angle_tolerance.to_degrees(),
        all: subset(&|_| true),
        holdable: subset(&|i| holdable[i]),
    }
}
