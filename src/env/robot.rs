//! The f64 reference of any point-mass cable robot: d = 2 (a vertical plane) or 3 dimensions,
//! m = 2..8 cables, per-cable limits [t_min, t_hi], the tensions distributed by
//! `allocation::allocate` wherever a force is commanded (m > d: many tension sets give it).
//!
//! The paper's robot (2 cables in the plane, t_min = 0) keeps its own exact code path,
//! `dynamics.rs` with its 2x2 solve and `control::box_lsq_tensions`, which every shipped paper
//! config runs bit for bit as before; this module is the same equations, function for function,
//! on 3-vectors (z = 0 and zero-length third components in the plane) and m cables.
//! `tests/robots.rs` holds the two together on the paper's robot (the absolute action's states
//! equal to the last bit, the allocating actions within 1e-9 N).
//!
//! The state carries a reference (`target`, `target_v`): today a point at rest (`target_v` = 0);
//! a path sets both per step, and the PD law already reads `target_v` as its velocity reference.
//!
//! The functions a step runs are generic over the scalar (`allocation::Real`, as in
//! `dynamics.rs`): f64 for the environments, a dual number for the exact step Jacobians of
//! `jacobian.rs` (the allocation then differentiated at its active set: `allocation::Real`).
use super::allocation::{self, norm, Allocation, Limits, Real, Structure, MAX_M, MAX_N};
use super::control::{min_jerk, PdGains};
use super::dynamics::{self, Params, MIN_CABLE_LENGTH};
use super::rng::draw_unit;
use crate::config::{ActionMode, Box2, Config, ControlConfig, Integrator, Observation, Reference, Workspace};
use nalgebra::Vector3;

pub type V3 = Vector3<f64>;

/// Tensions of up to `MAX_M` cables (N); entries past m are 0.
pub type Tensions<T = f64> = [T; MAX_M];

/// A constant vector in the scalar `T`.
#[inline]
fn c3<T: Real>(v: V3) -> Vector3<T> {
    v.map(T::cst)
}

/// An axis-aligned box in 3-D (a planar box has z = [0, 0]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3 {
    pub lo: V3,
    pub hi: V3,
}

impl Box3 {
    pub fn from_config(b: &Box2) -> Self {
        let z = b.z.unwrap_or([0.0, 0.0]);
        Self { lo: V3::new(b.x[0], b.y[0], z[0]), hi: V3::new(b.x[1], b.y[1], z[1]) }
    }
    pub fn centre(&self) -> V3 {
        (self.lo + self.hi) * 0.5
    }
}

/// One robot and task, flattened from `Config`: the task's constants (`base`, shared with the
/// paper path) and the robot's geometry and limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Robot {
    pub base: Params,
    /// d: 2 or 3.
    pub dim: usize,
    /// m: 2..=8.
    pub cables: usize,
    pub anchors: [V3; MAX_M],
    pub gravity: V3,
    pub limits: Limits,
    /// Per cable: t_min and the mapping's largest tension.
    pub t_lo: Tensions,
    pub t_hi: Tensions,
    pub start_box: Box3,
    pub target_box: Box3,
    /// The workspace's box (`task.walls`, or `task.free_box` for the free workspace).
    pub walls: Box3,
    /// A path is tracked (`task.reference` != point): the observation ends with its velocity.
    pub track: bool,
}

impl Robot {
    /// The robot of a validated config.
    pub fn from_config(cfg: &Config) -> anyhow::Result<Self> {
        let r = &cfg.robot;
        let (dim, cables) = (r.dim(), r.cables());
        anyhow::ensure!((2..=3).contains(&dim) && (2..=MAX_M).contains(&cables), "robot: d = {dim}, m = {cables} (validate the config first)");
        let base = Params::from_config(cfg);
        let mut anchors = [V3::zeros(); MAX_M];
        let (mut t_lo, mut t_hi) = ([0.0; MAX_M], [0.0; MAX_M]);
        for j in 0..cables {
            anchors[j] = V3::from(r.anchor3(j));
            t_lo[j] = r.t_min.get(j);
            t_hi[j] = r.t_hi_of(j);
        }
        let limits = Limits::new(&t_lo[..cables], &t_hi[..cables])?;
        let walls = match cfg.task.workspace {
            Workspace::Free => &cfg.task.free_box,
            Workspace::Walls | Workspace::Terminate => &cfg.task.walls,
        };
        Ok(Self {
            base,
            dim,
            cables,
            anchors,
            gravity: V3::from(r.gravity3()),
            limits,
            t_lo,
            t_hi,
            start_box: Box3::from_config(&cfg.task.start_box),
            target_box: Box3::from_config(&cfg.task.target_box),
            walls: Box3::from_config(walls),
            track: cfg.task.reference != crate::config::PathKind::Point,
        })
    }

    /// Observation floats: [p, v, a, p_d], d each, and v_d (d more) when a path is tracked.
    pub fn obs_dim(&self) -> usize {
        (4 + self.track as usize) * self.dim
    }

    /// Action floats: one per cable, or d for `pd_accel_residual` (an acceleration correction).
    pub fn act_dim(&self) -> usize {
        match self.base.action {
            ActionMode::PdAccelResidual => self.dim,
            _ => self.cables,
        }
    }

    /// Half of each cable's range (the residual actions' unit, as `t_scale` is the paper's).
    pub fn t_half(&self, j: usize) -> f64 {
        0.5 * (self.t_hi[j] - self.t_lo[j])
    }
}

/// One robot's state between steps (`T`: the scalar, f64 but for the Jacobians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RState<T = f64> {
    pub p: Vector3<T>,
    pub v: Vector3<T>,
    /// Acceleration under the tensions last applied (g after a reset).
    pub a: Vector3<T>,
    /// The reference position (the target point today).
    pub target: Vector3<T>,
    /// The reference velocity (0 for a point target).
    pub target_v: Vector3<T>,
    /// The reference acceleration: the PD's feed-forward (0 for a point target).
    pub target_a: Vector3<T>,
    /// Where the episode began (the quintic PD reference's start).
    pub start: Vector3<T>,
    /// Tensions of the step before (0 after a reset): the rate penalty's `t'`.
    pub t_prev: Tensions<T>,
    pub step: u32,
    pub episode: u32,
}

/// What one step reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RStepResult<T = f64> {
    pub reward: T,
    pub error: T,
    pub tension: Tensions<T>,
    pub terminated: bool,
    pub truncated: bool,
    pub invalid_action: bool,
    /// The commanded force had no tension set in the limits (the nearest force was applied).
    pub infeasible: bool,
}

/// Unit vectors from the mass toward each anchor (zero for a cable of zero length).
#[inline]
pub fn cable_units<T: Real>(p: Vector3<T>, r: &Robot) -> [Vector3<T>; MAX_M] {
    T::cable_units(p, r)
}

/// [`cable_units`] in f64, by [`unit_vectors`].
#[inline]
pub fn cable_units_f64(p: V3, r: &Robot) -> [V3; MAX_M] {
    unit_vectors(&r.anchors, &[p; MAX_M], r.cables)
}

/// The unit vectors from `from[j]` toward `to[j]` for the cables j < m, zero past m and for a
/// cable of zero length (|d| <= `MIN_CABLE_LENGTH`): [`cable_geometry`]'s `units` alone (the
/// hot loop of every point-mass step: no lengths or directions to build and hand back).
#[inline]
pub fn unit_vectors(to: &[V3; MAX_M], from: &[V3; MAX_M], m: usize) -> [V3; MAX_M] {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked just above).
        return unsafe { unit_vectors_avx(to, from, m) };
    }
    unit_vectors_body(to, from, m)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn unit_vectors_avx(to: &[V3; MAX_M], from: &[V3; MAX_M], m: usize) -> [V3; MAX_M] {
    unit_vectors_body(to, from, m)
}

#[inline(always)]
fn unit_vectors_body(to: &[V3; MAX_M], from: &[V3; MAX_M], m: usize) -> [V3; MAX_M] {
    let (mut x, mut y, mut z) = ([0.0; MAX_M], [0.0; MAX_M], [0.0; MAX_M]);
    for j in 0..MAX_M {
        let (a, b) = (&to[j], &from[j]);
        let (dx, dy, dz) = (a.x - b.x, a.y - b.y, a.z - b.z);
        let len = (dx * dx + dy * dy + dz * dz).sqrt();
        let keep = j < m && len > MIN_CABLE_LENGTH;
        x[j] = if keep { dx / len } else { 0.0 };
        y[j] = if keep { dy / len } else { 0.0 };
        z[j] = if keep { dz / len } else { 0.0 };
    }
    std::array::from_fn(|j| V3::new(x[j], y[j], z[j]))
}

/// The cables' lines d_j = to_j - from_j for j < m: their lengths, their directions d / |d| (zero
/// where |d| is not above 0) and their unit vectors (`dir`, zero where |d| <= `MIN_CABLE_LENGTH`);
/// zero past m.
#[derive(Debug, Clone, Copy)]
pub struct CableGeometry {
    pub len: [f64; MAX_M],
    pub dir: [V3; MAX_M],
    pub units: [V3; MAX_M],
}

/// [`CableGeometry`] by the generic code's operations bit for bit (d = to - from, |d| =
/// sqrt((dx dx + dy dy) + dz dz) as nalgebra's dot and norm, d / |d| per component), each done
/// over all `MAX_M` cables at once so that they vectorise, with AVX where the CPU has it (the
/// square roots and divisions are most of a step's time; IEEE rounds each of them the same in
/// every width, and nothing here is fused).
#[inline]
pub fn cable_geometry(to: &[V3; MAX_M], from: &[V3; MAX_M], m: usize) -> CableGeometry {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked just above).
        return unsafe { cable_geometry_avx(to, from, m) };
    }
    cable_geometry_body(to, from, m)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn cable_geometry_avx(to: &[V3; MAX_M], from: &[V3; MAX_M], m: usize) -> CableGeometry {
    cable_geometry_body(to, from, m)
}

#[inline(always)]
fn cable_geometry_body(to: &[V3; MAX_M], from: &[V3; MAX_M], m: usize) -> CableGeometry {
    let (mut l, mut x, mut y, mut z) = ([0.0; MAX_M], [0.0; MAX_M], [0.0; MAX_M], [0.0; MAX_M]);
    let mut unit = [false; MAX_M];
    for j in 0..MAX_M {
        let (a, b) = (&to[j], &from[j]);
        let (dx, dy, dz) = (a.x - b.x, a.y - b.y, a.z - b.z);
        let len = (dx * dx + dy * dy + dz * dz).sqrt();
        let on = j < m && len > 0.0;
        l[j] = if j < m { len } else { 0.0 };
        x[j] = if on { dx / len } else { 0.0 };
        y[j] = if on { dy / len } else { 0.0 };
        z[j] = if on { dz / len } else { 0.0 };
        unit[j] = j < m && len > MIN_CABLE_LENGTH;
    }
    let dir: [V3; MAX_M] = std::array::from_fn(|j| V3::new(x[j], y[j], z[j]));
    CableGeometry { len: l, dir, units: std::array::from_fn(|j| if unit[j] { dir[j] } else { V3::zeros() }) }
}

/// [`cable_units`] for any scalar: the definition, which `cable_units_f64` follows bit for bit.
pub fn cable_units_generic<T: Real>(p: Vector3<T>, r: &Robot) -> [Vector3<T>; MAX_M] {
    let mut e = [Vector3::zeros(); MAX_M];
    for j in 0..r.cables {
        let d = c3::<T>(r.anchors[j]) - p;
        let len = norm(&d);
        if len.value() > MIN_CABLE_LENGTH {
            e[j] = d / len;
        }
    }
    e
}

/// Forward dynamics: p'' = (1/m) sum_j e_j t_j + g.
pub fn acceleration<T: Real>(p: Vector3<T>, t: &Tensions<T>, r: &Robot) -> Vector3<T> {
    let e = cable_units(p, r);
    let mut f = e[0] * t[0];
    for j in 1..r.cables {
        f += e[j] * t[j];
    }
    f / T::cst(r.base.mass) + c3(r.gravity)
}

/// The structure matrix at p: column j is e_j (d rows).
pub fn structure(p: V3, r: &Robot) -> Structure {
    let e = cable_units(p, r);
    let cols: Vec<&[f64]> = (0..r.cables).map(|j| &e[j].as_slice()[..r.dim]).collect();
    Structure::from_columns(&cols).expect("2..=8 columns of 2 or 3 rows")
}

/// The tensions in the limits that give force `f` at `p` (closest to the middle of the
/// ranges), or the nearest force the limits allow, flagged infeasible.
pub fn allocate_force(p: V3, f: V3, r: &Robot) -> Allocation {
    allocated(p, f, r).1
}

/// [`allocate_force`] in the scalar `T`: the tensions (with their derivatives at the active set
/// for a dual number, `allocation::Real`) and the f64 allocation's flags.
pub fn allocated<T: Real>(p: Vector3<T>, f: Vector3<T>, r: &Robot) -> (Tensions<T>, Allocation) {
    let e = cable_units(p, r);
    let mut cols = [[T::zero(); MAX_N]; MAX_M];
    for j in 0..r.cables {
        for k in 0..r.dim {
            cols[j][k] = e[j][k];
        }
    }
    let mut w = [T::zero(); MAX_N];
    for k in 0..r.dim {
        w[k] = f[k];
    }
    T::allocate(&cols, r.dim, r.cables, &w, &r.limits)
}

/// The force the cables must supply for acceleration `a_d`: m (a_d - g).
pub fn required_force<T: Real>(a_d: Vector3<T>, r: &Robot) -> Vector3<T> {
    (a_d - c3(r.gravity)) * T::cst(r.base.mass)
}

/// Can the mass be held at rest at p with tensions in [t_min, t_hi - margin (t_hi - t_min)]?
/// Decided by the allocation every step uses.
pub fn holdable(p: V3, r: &Robot, margin: f64) -> bool {
    let f = -r.gravity * r.base.mass;
    allocation::holdable(&structure(p, r), &allocation::wrench(&f.as_slice()[..r.dim]), &r.limits.with_margin(margin))
}

/// Gravity-compensating tensions at p (the residual action's base): the allocation of -m g.
pub fn compensating_tensions(p: V3, r: &Robot) -> Allocation {
    allocate_force(p, -r.gravity * r.base.mass, r)
}

/// Eq. 10 per cable, for a sanitized action: t_min + (t_hi - t_min) (a + 1) / 2.
pub fn tension_from_action<T: Real>(a: T, j: usize, r: &Robot) -> T {
    (a + 1.0) * r.t_half(j) + r.t_lo[j]
}

pub fn euler_step<T: Real>(p: Vector3<T>, v: Vector3<T>, t: &Tensions<T>, r: &Robot) -> (Vector3<T>, Vector3<T>) {
    let a = acceleration(p, t, r);
    let dt = r.base.dt;
    (p + v * T::cst(dt) + a * T::cst(0.5 * dt * dt), v + a * T::cst(dt))
}

pub fn rk4_step<T: Real>(p: Vector3<T>, v: Vector3<T>, t: &Tensions<T>, r: &Robot) -> (Vector3<T>, Vector3<T>) {
    let h = r.base.dt;
    let (half, two, sixth) = (T::cst(0.5 * h), T::cst(2.0), T::cst(h / 6.0));
    let k1v = acceleration(p, t, r);
    let k1p = v;
    let k2v = acceleration(p + k1p * half, t, r);
    let k2p = v + k1v * half;
    let k3v = acceleration(p + k2p * half, t, r);
    let k3p = v + k2v * half;
    let k4v = acceleration(p + k3p * T::cst(h), t, r);
    let k4p = v + k3v * T::cst(h);
    (
        p + (k1p + k2p * two + k3p * two + k4p) * sixth,
        v + (k1v + k2v * two + k3v * two + k4v) * sixth,
    )
}

pub fn integrate<T: Real>(p: Vector3<T>, v: Vector3<T>, t: &Tensions<T>, r: &Robot) -> (Vector3<T>, Vector3<T>) {
    match r.base.integrator {
        Integrator::Euler => euler_step(p, v, t, r),
        Integrator::Rk4 => rk4_step(p, v, t, r),
    }
}

fn finite<T: Real>(x: Vector3<T>) -> bool {
    x.iter().all(|c| c.value().is_finite())
}

/// Is p outside the box in its d axes? (NaN counts as outside.)
pub fn outside<T: Real>(p: Vector3<T>, b: &Box3, dim: usize) -> bool {
    !(0..dim).all(|k| p[k].value() >= b.lo[k] && p[k].value() <= b.hi[k])
}

/// Inelastic walls in d axes (`dynamics::apply_walls`); a non-finite state goes to the centre.
pub fn apply_walls<T: Real>(p: Vector3<T>, v: Vector3<T>, b: &Box3, dim: usize) -> (Vector3<T>, Vector3<T>) {
    if !(finite(p) && finite(v)) {
        return (c3(b.centre()), Vector3::zeros());
    }
    let (mut q, mut w) = (p, v);
    for k in 0..dim {
        if q[k].value() < b.lo[k] {
            q[k] = T::cst(b.lo[k]);
            w[k] = w[k].max_of(0.0);
        } else if q[k].value() > b.hi[k] {
            q[k] = T::cst(b.hi[k]);
            w[k] = w[k].min_of(0.0);
        }
    }
    (q, w)
}

/// `task.k_rate sum_j |t_j - t'_j|`.
pub fn rate_penalty<T: Real>(s: &RState<T>, t: &Tensions<T>, r: &Robot) -> T {
    if r.base.k_rate == 0.0 {
        return T::zero();
    }
    (0..r.cables).map(|j| (t[j] - s.t_prev[j]).abs()).sum::<T>() * r.base.k_rate
}

/// Total energy under constant tensions: 1/2 m |v|^2 - m g.p + sum_j t_j |a_j - p|.
pub fn energy(p: V3, v: V3, t: &Tensions, r: &Robot) -> f64 {
    let mut u = 0.5 * r.base.mass * v.norm_squared() - r.base.mass * r.gravity.dot(&p);
    for j in 0..r.cables {
        u += t[j] * (r.anchors[j] - p).norm();
    }
    u
}

/// The observation, 4d floats: [p, v, a, p_d] (`paper`) or [s (p_d - p), v, a / |g|, p_d];
/// then v_d (d floats) when a path is tracked.
pub fn observation<T: Real>(s: &RState<T>, r: &Robot, out: &mut [T]) {
    let d = r.dim;
    let (first, acc) = match r.base.observation {
        Observation::Paper => (s.p, s.a),
        Observation::Relative => {
            let g = r.gravity.norm().max(1e-12);
            ((s.target - s.p) * T::cst(r.base.obs_error_scale), s.a / T::cst(g))
        }
    };
    for k in 0..d {
        out[k] = first[k];
        out[d + k] = s.v[k];
        out[2 * d + k] = acc[k];
        out[3 * d + k] = s.target[k];
    }
    if r.track {
        for k in 0..d {
            out[4 * d + k] = s.target_v[k];
        }
    }
}

/// Position, velocity and acceleration back from an observation (the inverse of `observation`).
pub fn decode_observation(o: &[f64], r: &Robot) -> (V3, V3, V3) {
    let d = r.dim;
    let part = |k: usize| {
        let mut x = V3::zeros();
        for i in 0..d {
            x[i] = o[k * d + i];
        }
        x
    };
    let (first, v, acc, target) = (part(0), part(1), part(2), part(3));
    match r.base.observation {
        Observation::Paper => (first, v, acc),
        Observation::Relative => (target - first / r.base.obs_error_scale, v, acc * r.gravity.norm().max(1e-12)),
    }
}

/// The PD reference at the state's time: the target at rest (`step`; a path's reference with
/// its velocity), or the quintic from the episode's start.
pub fn pd_reference<T: Real>(s: &RState<T>, r: &Robot, ctrl: &ControlConfig) -> (Vector3<T>, Vector3<T>, Vector3<T>) {
    match ctrl.reference {
        Reference::Step => (s.target, s.target_v, s.target_a),
        Reference::Quintic => {
            let dur = ctrl.reference_time;
            let d = s.target - s.start;
            if !(dur > 0.0) {
                return (s.target, Vector3::zeros(), Vector3::zeros());
            }
            let (x, dx, ddx) = min_jerk(s.step as f64 * r.base.dt / dur);
            (s.start + d * T::cst(x), d * T::cst(dx / dur), d * T::cst(ddx / (dur * dur)))
        }
    }
}

/// a_d = a_ref + Kp (p_ref - p) + Kd (v_ref - v).
pub fn desired_acceleration<T: Real>(s: &RState<T>, p_ref: Vector3<T>, v_ref: Vector3<T>, a_ref: Vector3<T>, g: &PdGains) -> Vector3<T> {
    a_ref + (p_ref - s.p) * T::cst(g.kp) + (v_ref - s.v) * T::cst(g.kd)
}

/// The computed-tension PD controller's tensions (the allocation of m (a_d - g)).
pub fn pd_tensions(s: &RState, r: &Robot, ctrl: &ControlConfig) -> Allocation {
    let (p_ref, v_ref, a_ref) = pd_reference(s, r, ctrl);
    let a_d = desired_acceleration(s, p_ref, v_ref, a_ref, &PdGains::from_config(ctrl));
    allocate_force(s.p, required_force(a_d, r), r)
}

/// The `pd_*` actions' PD: the step reference toward the target with `task`'s gains.
fn action_pd_acceleration<T: Real>(s: &RState<T>, r: &Robot) -> Vector3<T> {
    let g = PdGains { kp: r.base.pd_kp, kd: r.base.pd_kd };
    desired_acceleration(s, s.target, s.target_v, s.target_a, &g)
}

/// The residual's fade near the target and at low speed (`action::residual_fade_factor`).
pub fn residual_fade_factor<T: Real>(s: &RState<T>, r: &Robot) -> T {
    let fade = |x: T, scale: f64| if scale > 0.0 { x / (x + scale) } else { T::one() };
    fade(norm(&(s.target - s.p)), r.base.residual_fade) * fade(norm(&s.v), r.base.residual_fade_speed)
}

/// Tensions for a sanitized normalized action (`action::tensions` for m cables), and whether
/// the allocation it used (if any) was infeasible.
pub fn tensions<T: Real>(action: &[T], s: &RState<T>, r: &Robot) -> (Tensions<T>, bool) {
    // The fade only where a residual is taken: the absolute action never reads it.
    let fade = || residual_fade_factor(s, r) * r.base.residual_scale;
    let around = |(base, al): (Tensions<T>, Allocation)| {
        let fade = fade();
        let mut t = [T::zero(); MAX_M];
        for j in 0..r.cables {
            t[j] = (base[j] + fade * r.t_half(j) * action[j]).clamp_to(r.t_lo[j], r.t_hi[j]);
        }
        (t, !al.feasible)
    };
    match r.base.action {
        ActionMode::Absolute => {
            let mut t = [T::zero(); MAX_M];
            for j in 0..r.cables {
                t[j] = tension_from_action(action[j], j, r);
            }
            (t, false)
        }
        ActionMode::Residual => around(allocated(s.p, c3(-r.gravity * r.base.mass), r)),
        ActionMode::PdResidual => around(allocated(s.p, required_force(action_pd_acceleration(s, r), r), r)),
        ActionMode::PdAccelResidual => {
            // The acceleration this fraction of the mean half-range gives the mass.
            let half = (0..r.cables).map(|j| r.t_half(j)).sum::<f64>() / r.cables as f64;
            let k = fade() * half / r.base.mass;
            let mut a_d = action_pd_acceleration(s, r);
            for i in 0..r.dim {
                a_d[i] += k * action[i];
            }
            let (t, al) = allocated(s.p, required_force(a_d, r), r);
            (t, !al.feasible)
        }
    }
}

/// integrate -> walls -> reward -> termination/truncation under tensions t (in the limits).
pub fn advance<T: Real>(s: &mut RState<T>, t: &Tensions<T>, r: &Robot) -> RStepResult<T> {
    advance_with(s, t, r, &mut |_| {})
}

/// `advance`, with `next_ref` moving the state's reference to the new step's time before the
/// error and reward are taken (a path: the error is to where the reference is now).
pub fn advance_with<T: Real>(s: &mut RState<T>, t: &Tensions<T>, r: &Robot, next_ref: &mut dyn FnMut(&mut RState<T>)) -> RStepResult<T> {
    let b = &r.base;
    let rate = rate_penalty(s, t, r);
    let (p, v) = integrate(s.p, s.v, t, r);
    let mut terminated = false;
    let (p, v) = match b.workspace {
        Workspace::Walls => apply_walls(p, v, &r.walls, r.dim),
        Workspace::Terminate => {
            if outside(p, &r.walls, r.dim) {
                terminated = true;
                apply_walls(p, v, &r.walls, r.dim)
            } else {
                (p, v)
            }
        }
        Workspace::Free => {
            if !(finite(p) && finite(v)) {
                terminated = true;
                (s.p, s.v)
            } else {
                terminated = outside(p, &r.walls, r.dim);
                (p, v)
            }
        }
    };
    s.p = p;
    s.v = v;
    s.a = acceleration(p, t, r);
    s.t_prev = *t;
    s.step += 1;
    next_ref(s);
    let error = norm(&(s.target - p));
    let mut reward = dynamics::reward(error, b) - rate;
    if terminated {
        reward -= b.terminate_penalty;
    }
    RStepResult {
        reward,
        error,
        tension: *t,
        terminated,
        truncated: !terminated && s.step >= b.episode_steps,
        invalid_action: false,
        infeasible: false,
    }
}

/// action -> tensions -> advance. No reset here.
pub fn step<T: Real>(s: &mut RState<T>, action: &[T], r: &Robot) -> RStepResult<T> {
    step_with(s, action, r, &mut |_| {})
}

/// `step` with `advance_with`'s reference update.
pub fn step_with<T: Real>(s: &mut RState<T>, action: &[T], r: &Robot, next_ref: &mut dyn FnMut(&mut RState<T>)) -> RStepResult<T> {
    let mut a = [T::zero(); MAX_M];
    let mut bad = false;
    for (i, x) in action.iter().enumerate().take(r.act_dim()) {
        let (v, b) = dynamics::sanitize_action(*x);
        a[i] = v;
        bad |= b;
    }
    let (t, infeasible) = tensions(&a[..r.act_dim()], s, r);
    let mut out = advance_with(s, &t, r, next_ref);
    out.invalid_action = bad;
    out.infeasible = infeasible;
    out
}

/// A step driven by tensions in newtons, each clamped to its cable's limits (NaN: t_min, flagged).
pub fn step_tensions(s: &mut RState, tension: &[f64], r: &Robot) -> RStepResult {
    step_tensions_with(s, tension, r, &mut |_| {})
}

/// `step_tensions` with `advance_with`'s reference update.
pub fn step_tensions_with(s: &mut RState, tension: &[f64], r: &Robot, next_ref: &mut dyn FnMut(&mut RState)) -> RStepResult {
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
    let mut out = advance_with(s, &t, r, next_ref);
    out.invalid_action = bad;
    out
}

/// Draw index of axis k of the start (target: `+ 2`): 0, 1 for x, y as in `rng::sample_pair`
/// (the planar draws unchanged), 4 (start z) and 5 (target z) for a spatial robot.
fn draw_index(axis: usize, target: bool) -> u32 {
    match axis {
        0 | 1 => axis as u32 + 2 * target as u32,
        _ => 4 + target as u32,
    }
}

/// Start and target of an episode, uniform in their boxes (`rng::sample_pair` in d axes).
pub fn sample_pair(seed: u64, env: u32, episode: u32, r: &Robot) -> (V3, V3) {
    let mut out = [V3::zeros(), V3::zeros()];
    for (i, b) in [&r.start_box, &r.target_box].into_iter().enumerate() {
        for k in 0..r.dim {
            let u = draw_unit(seed, env, episode, draw_index(k, i == 1));
            out[i][k] = b.lo[k] + u * (b.hi[k] - b.lo[k]);
        }
    }
    (out[0], out[1])
}

/// A state at rest at `start` (clamped onto the walls) heading for `target`, zero tension.
pub fn start_state(start: V3, target: V3, episode: u32, r: &Robot) -> RState {
    let (p, v) = apply_walls(start, V3::zeros(), &r.walls, r.dim);
    RState { p, v, a: r.gravity, target, target_v: V3::zeros(), target_a: V3::zeros(), start: p, t_prev: [0.0; MAX_M], step: 0, episode }
}

/// The state at the beginning of `episode` (`rng::reset_state`).
pub fn reset_state(seed: u64, env: u32, episode: u32, r: &Robot) -> RState {
    let (start, target) = sample_pair(seed, env, episode, r);
    start_state(start, target, episode, r)
}
