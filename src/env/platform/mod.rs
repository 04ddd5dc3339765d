//! The f64 reference of a rigid-platform cable robot (issue 28): a body of mass m and inertia
//! tensor I (body frame, about the centre of mass) on m = 2..8 cables, cable i running from its
//! attachment b_i (body frame) to its anchor a_i. One implementation serves both kinds:
//! - spatial: position p and unit quaternion q (body to world), wrench rows (f, tau), 6 x m;
//! - planar: the same body confined to the x-y plane (x down), rotating about z by theta
//!   (q = (cos theta/2, 0, 0, sin theta/2)); with z = 0 everywhere the out-of-plane force and
//!   torque terms are exact zeros and the gyroscopic term w x I w vanishes (w is along z), so
//!   the wrench is the rows (f_x, f_y, tau_z), 3 x m.
//!
//! Conventions: u_i = (a_i - x_i) / |a_i - x_i|, x_i = p + R b_i (the cable's pull on the
//! platform); structure matrix column i = (u_i, (R b_i) x u_i), so A t is the cables' wrench
//! about the centre of mass, in the world frame. Newton-Euler with the angular velocity w in the
//! body frame: m p'' = A_f t + m g; I w' = R^T (A_tau t) - w x (I w); q' = q (0, w) / 2.
//! RK4 (the quaternion renormalised after the step) or Euler (p as `robot::euler_step`, q by the
//! exact rotation of the step's w); walls act on the position only.
//!
//! `elastic.rs`: elastic cables (a spring-damper per cable in series with its winch).
//! `pose.rs`: the pose task on top (orientation draws, errors, the computed-torque PD, actions,
//! observation, step); `cpu.rs`: `PlatformEnv`, the `cpu` backend. The `gpu` backend is
//! `env::gpu_platform` (`shaders/platform.wgsl`, the same functions in f32).
pub mod cpu;
pub mod elastic;
pub mod pose;

use super::allocation::{self, Allocation, Limits, Structure, MAX_M};
use super::dynamics::{Params, MIN_CABLE_LENGTH};
use super::robot::{Box3, CableGeometry, Tensions, V3};
use crate::config::{CableModel, Config, Integrator, PdSaturation, Workspace};
use nalgebra::{Matrix3, Quaternion, UnitQuaternion};

pub type M3 = Matrix3<f64>;
pub type UQ = UnitQuaternion<f64>;

/// One platform robot and its task, flattened from `Config`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Platform {
    /// The task's constants, shared with the point-mass paths (dt, rewards, action, PD gains).
    pub base: Params,
    /// 2 (planar: x, y, theta) or 3 (spatial: position and quaternion).
    pub dim: usize,
    pub cables: usize,
    pub anchors: [V3; MAX_M],
    /// Attachment points, body frame, relative to the centre of mass.
    pub attach: [V3; MAX_M],
    pub mass: f64,
    /// Body-frame inertia about the centre of mass, and its inverse.
    pub inertia: M3,
    pub inertia_inv: M3,
    pub gravity: V3,
    pub limits: Limits,
    pub t_lo: Tensions,
    pub t_hi: Tensions,
    pub start_box: Box3,
    pub target_box: Box3,
    pub walls: Box3,
    /// Largest start and target rotation from the identity (rad).
    pub start_range: f64,
    pub target_range: f64,
    /// Success: final orientation error under this (rad); position under `pos_tolerance` (m).
    pub angle_tolerance: f64,
    pub pos_tolerance: f64,
    /// The reward's error: |e_p| + angle_weight * angle (m per rad).
    pub angle_weight: f64,
    /// How the PD saturates (`platform.pd_saturation`) and the bisection's iterations.
    pub pd_saturation: PdSaturation,
    pub pd_bisections: u32,
    /// Elastic cables (`robot.cable = "elastic"`); None: ideal (the tension is what is commanded).
    pub elastic: Option<elastic::Elastic>,
}

impl Platform {
    /// The platform of a validated config (`robot.attachments` given).
    pub fn from_config(cfg: &Config) -> anyhow::Result<Self> {
        let r = &cfg.robot;
        anyhow::ensure!(r.is_platform(), "robot: no `robot.attachments`, so not a platform");
        let (dim, cables) = (r.dim(), r.cables());
        anyhow::ensure!((2..=3).contains(&dim) && (2..=MAX_M).contains(&cables) && r.attachments.len() == cables, "robot: d = {dim}, m = {cables} (validate the config first)");
        let mut anchors = [V3::zeros(); MAX_M];
        let mut attach = [V3::zeros(); MAX_M];
        let (mut t_lo, mut t_hi) = ([0.0; MAX_M], [0.0; MAX_M]);
        for j in 0..cables {
            anchors[j] = V3::from(r.anchor3(j));
            attach[j] = V3::from(r.attachment3(j));
            t_lo[j] = r.t_min.get(j);
            t_hi[j] = r.t_hi_of(j);
        }
        let i3 = r.inertia3();
        let inertia = M3::from_fn(|a, b| i3[a][b]);
        let inertia_inv = inertia.try_inverse().ok_or_else(|| anyhow::anyhow!("`robot.inertia` is singular"))?;
        let walls = match cfg.task.workspace {
            Workspace::Free => &cfg.task.free_box,
            Workspace::Walls | Workspace::Terminate => &cfg.task.walls,
        };
        let p = &cfg.platform;
        let elastic = (r.cable == CableModel::Elastic).then(|| {
            let e = r.elastic_params();
            let (mut ea, mut damping) = ([0.0; MAX_M], [0.0; MAX_M]);
            for j in 0..cables {
                ea[j] = e.ea.get(j);
                damping[j] = e.damping.get(j);
            }
            elastic::Elastic { ea, damping, speed_max: e.winch_speed_max, substeps: e.substeps }
        });
        Ok(Self {
            base: Params::from_config(cfg),
            dim,
            cables,
            anchors,
            attach,
            mass: r.mass,
            inertia,
            inertia_inv,
            gravity: V3::from(r.gravity3()),
            limits: Limits::new(&t_lo[..cables], &t_hi[..cables])?,
            t_lo,
            t_hi,
            start_box: Box3::from_config(&cfg.task.start_box),
            target_box: Box3::from_config(&cfg.task.target_box),
            walls: Box3::from_config(walls),
            start_range: p.start_orientation_range_deg.to_radians(),
            target_range: p.target_orientation_range_deg.to_radians(),
            angle_tolerance: p.orientation_tolerance_deg.to_radians(),
            pos_tolerance: cfg.eval.success_threshold,
            angle_weight: p.angle_weight,
            pd_saturation: p.pd_saturation,
            pd_bisections: p.pd_bisections,
            elastic,
        })
    }

    /// Rows of the wrench: 3 (f_x, f_y, tau_z) in the plane, 6 (f, tau) in space.
    pub fn wrench_rows(&self) -> usize {
        if self.dim == 2 {
            3
        } else {
            6
        }
    }

    /// Half of each cable's range (the residual actions' unit).
    pub fn t_half(&self, j: usize) -> f64 {
        0.5 * (self.t_hi[j] - self.t_lo[j])
    }
}

/// The rigid body's state: the quaternion is kept unit between steps (RK4's stages use it
/// unnormalised; `rotation` normalises).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Body {
    pub p: V3,
    pub q: Quaternion<f64>,
    pub v: V3,
    /// Angular velocity in the body frame (rad/s).
    pub w: V3,
}

impl Body {
    pub fn at_rest(p: V3, q: UQ) -> Self {
        Self { p, q: *q.quaternion(), v: V3::zeros(), w: V3::zeros() }
    }

    pub fn orientation(&self) -> UQ {
        UQ::new_normalize(self.q)
    }
}

/// R(q), body to world, for any nonzero q (normalised first).
pub fn rotation(q: &Quaternion<f64>) -> M3 {
    UQ::new_normalize(*q).to_rotation_matrix().into_inner()
}

/// The attachment points in the world frame relative to the centre of mass: R b_i.
pub fn attachments_world(rot: &M3, r: &Platform) -> [V3; MAX_M] {
    let mut out = [V3::zeros(); MAX_M];
    for j in 0..r.cables {
        out[j] = rot * r.attach[j];
    }
    out
}

/// Unit vectors from each attachment to its anchor (zero for a cable of zero length).
pub fn cable_units(p: V3, rb: &[V3; MAX_M], r: &Platform) -> [V3; MAX_M] {
    let x: [V3; MAX_M] = std::array::from_fn(|j| p + rb[j]);
    super::robot::unit_vectors(&r.anchors, &x, r.cables)
}

/// The cables from x_j = p + R b_j to a_j (`robot::cable_geometry`: this file's loop over the
/// cables, vectorised, bit for bit).
fn cable_geometry(p: V3, rb: &[V3; MAX_M], r: &Platform) -> CableGeometry {
    let x: [V3; MAX_M] = std::array::from_fn(|j| p + rb[j]);
    super::robot::cable_geometry(&r.anchors, &x, r.cables)
}

/// What a pose fixes of its cables: R, the attachments R b_j (world frame) and the lines to the
/// anchors. One of these serves every quantity taken at the same pose (an elastic stage's
/// tensions and its derivative).
#[derive(Debug, Clone, Copy)]
pub struct PoseCables {
    pub rot: M3,
    pub rb: [V3; MAX_M],
    pub geo: CableGeometry,
}

pub fn pose_cables(p: V3, q: &Quaternion<f64>, r: &Platform) -> PoseCables {
    let rot = rotation(q);
    let rb = attachments_world(&rot, r);
    PoseCables { rot, rb, geo: cable_geometry(p, &rb, r) }
}

/// [`cable_units`] as written before `robot::unit_vectors` (its tests hold the two together).
pub fn cable_units_reference(p: V3, rb: &[V3; MAX_M], r: &Platform) -> [V3; MAX_M] {
    let mut e = [V3::zeros(); MAX_M];
    for j in 0..r.cables {
        let d = r.anchors[j] - (p + rb[j]);
        let len = d.norm();
        if len > MIN_CABLE_LENGTH {
            e[j] = d / len;
        }
    }
    e
}

/// Column i of the structure matrix in 6 rows: (u_i, (R b_i) x u_i).
pub fn wrench_columns(p: V3, q: &Quaternion<f64>, r: &Platform) -> [[f64; 6]; MAX_M] {
    wrench_columns_rot(p, &rotation(q), r)
}

/// `wrench_columns` for a rotation matrix already at hand.
fn wrench_columns_rot(p: V3, rot: &M3, r: &Platform) -> [[f64; 6]; MAX_M] {
    let rb = attachments_world(rot, r);
    let u = cable_units(p, &rb, r);
    let mut cols = [[0.0; 6]; MAX_M];
    for j in 0..r.cables {
        let tau = rb[j].cross(&u[j]);
        cols[j] = [u[j].x, u[j].y, u[j].z, tau.x, tau.y, tau.z];
    }
    cols
}

/// The rows a wrench has for this platform, out of (f_x, f_y, f_z, tau_x, tau_y, tau_z).
pub fn active_rows(r: &Platform) -> &'static [usize] {
    if r.dim == 2 {
        &[0, 1, 5]
    } else {
        &[0, 1, 2, 3, 4, 5]
    }
}

/// The structure matrix at pose (p, q): 3 x m (planar) or 6 x m.
pub fn structure(p: V3, q: &Quaternion<f64>, r: &Platform) -> Structure {
    let cols = wrench_columns(p, q, r);
    let rows = active_rows(r);
    let mut picked = [[0.0; 6]; MAX_M];
    for j in 0..r.cables {
        for (i, &k) in rows.iter().enumerate() {
            picked[j][i] = cols[j][k];
        }
    }
    let refs: [&[f64]; MAX_M] = std::array::from_fn(|j| &picked[j][..rows.len()]);
    Structure::from_columns(&refs[..r.cables]).expect("2..=8 columns of 3 or 6 rows")
}

/// A 6-wrench (f, tau) cut to this platform's rows, as the allocation takes it.
pub fn wrench_for(f: V3, tau: V3, r: &Platform) -> [f64; allocation::MAX_N] {
    let full = [f.x, f.y, f.z, tau.x, tau.y, tau.z];
    let mut out = [0.0; allocation::MAX_N];
    for (i, &k) in active_rows(r).iter().enumerate() {
        out[i] = full[k];
    }
    out
}

/// The cables' force and torque about the centre of mass (world frame) under tensions t.
pub fn cable_wrench(p: V3, q: &Quaternion<f64>, t: &Tensions, r: &Platform) -> (V3, V3) {
    cable_wrench_rot(p, &rotation(q), t, r)
}

fn cable_wrench_rot(p: V3, rot: &M3, t: &Tensions, r: &Platform) -> (V3, V3) {
    let rb = attachments_world(rot, r);
    cable_wrench_of(&rb, &cable_units(p, &rb, r), t, r)
}

/// The cables' wrench from the attachments and unit vectors: column j (u_j, R b_j x u_j) times t_j,
/// summed in cable order (`wrench_columns_rot`'s columns).
fn cable_wrench_of(rb: &[V3; MAX_M], u: &[V3; MAX_M], t: &Tensions, r: &Platform) -> (V3, V3) {
    let (mut f, mut tau) = (V3::zeros(), V3::zeros());
    for j in 0..r.cables {
        f += u[j] * t[j];
        tau += rb[j].cross(&u[j]) * t[j];
    }
    (f, tau)
}

/// The tensions in the limits that give wrench (f, tau) at the pose, nearest the middle of the
/// ranges; else the nearest wrench the limits allow, flagged infeasible.
pub fn allocate_wrench(p: V3, q: &Quaternion<f64>, f: V3, tau: V3, r: &Platform) -> Allocation {
    allocate_wrench_at(&structure(p, q, r), f, tau, r)
}

/// [`allocate_wrench`] with the pose's structure matrix at hand (one matrix for several wrenches).
pub fn allocate_wrench_at(a: &Structure, f: V3, tau: V3, r: &Platform) -> Allocation {
    allocation::allocate(a, &wrench_for(f, tau, r), &r.limits)
}

/// Can the platform be held at rest at this pose with tensions in [t_min, t_hi - margin (t_hi -
/// t_min)]: is the wrench (-m g, 0) feasible under the allocation every step uses?
pub fn holdable(p: V3, q: &Quaternion<f64>, r: &Platform, margin: f64) -> bool {
    let w = wrench_for(-r.gravity * r.mass, V3::zeros(), r);
    allocation::holdable(&structure(p, q, r), &w, &r.limits.with_margin(margin))
}

/// The gyroscopic term of Euler's equation, w x (I w) (body frame).
pub fn gyroscopic(w: V3, r: &Platform) -> V3 {
    w.cross(&(r.inertia * w))
}

/// The state's time derivative under constant tensions: (p', q', v', w').
pub fn derivative(b: &Body, t: &Tensions, r: &Platform) -> (V3, Quaternion<f64>, V3, V3) {
    derivative_at(b, &pose_cables(b.p, &b.q, r), t, r)
}

/// [`derivative`] with the body's pose cables at hand.
pub fn derivative_at(b: &Body, c: &PoseCables, t: &Tensions, r: &Platform) -> (V3, Quaternion<f64>, V3, V3) {
    let (f, tau) = cable_wrench_of(&c.rb, &c.geo.units, t, r);
    let a = f / r.mass + r.gravity;
    let dw = r.inertia_inv * (c.rot.transpose() * tau - gyroscopic(b.w, r));
    let dq = b.q * Quaternion::from_parts(0.0, b.w) * 0.5;
    (b.v, dq, a, dw)
}

/// Acceleration and body angular acceleration under tensions t (after a step: the observation's).
pub fn accelerations(b: &Body, t: &Tensions, r: &Platform) -> (V3, V3) {
    let (_, _, a, dw) = derivative(b, t, r);
    (a, dw)
}

fn offset(b: &Body, d: &(V3, Quaternion<f64>, V3, V3), h: f64) -> Body {
    Body { p: b.p + d.0 * h, q: b.q + d.1 * h, v: b.v + d.2 * h, w: b.w + d.3 * h }
}

/// Classical RK4 over (p, q, v, w) with the tensions held; q renormalised after the step.
pub fn rk4_step(b: &Body, t: &Tensions, r: &Platform, h: f64) -> Body {
    let k1 = derivative(b, t, r);
    let k2 = derivative(&offset(b, &k1, 0.5 * h), t, r);
    let k3 = derivative(&offset(b, &k2, 0.5 * h), t, r);
    let k4 = derivative(&offset(b, &k3, h), t, r);
    let s = h / 6.0;
    let q = b.q + (k1.1 + k2.1 * 2.0 + k3.1 * 2.0 + k4.1) * s;
    Body {
        p: b.p + (k1.0 + k2.0 * 2.0 + k3.0 * 2.0 + k4.0) * s,
        q: q.normalize(),
        v: b.v + (k1.2 + k2.2 * 2.0 + k3.2 * 2.0 + k4.2) * s,
        w: b.w + (k1.3 + k2.3 * 2.0 + k3.3 * 2.0 + k4.3) * s,
    }
}

/// Euler: the position as `robot::euler_step` (p + v h + a h^2 / 2, v + a h), the orientation
/// turned by the step's w (exact for a constant w), w + w' h.
pub fn euler_step(b: &Body, t: &Tensions, r: &Platform, h: f64) -> Body {
    let (_, _, a, dw) = derivative(b, t, r);
    let turn = UQ::from_scaled_axis(b.w * h);
    Body { p: b.p + b.v * h + a * (0.5 * h * h), q: (b.orientation() * turn).into_inner(), v: b.v + a * h, w: b.w + dw * h }
}

/// One step of the config's integrator at its dt.
pub fn integrate(b: &Body, t: &Tensions, r: &Platform) -> Body {
    match r.base.integrator {
        Integrator::Euler => euler_step(b, t, r, r.base.dt),
        Integrator::Rk4 => rk4_step(b, t, r, r.base.dt),
    }
}

/// Total energy under constant tensions: 1/2 m |v|^2 + 1/2 w.I w - m g.p + sum_i t_i |a_i - x_i|
/// (each cable's pull t_i u_i is minus the gradient of t_i |a_i - x_i|, so this is conserved).
pub fn energy(b: &Body, t: &Tensions, r: &Platform) -> f64 {
    let rb = attachments_world(&rotation(&b.q), r);
    let mut e = 0.5 * r.mass * b.v.norm_squared() + 0.5 * b.w.dot(&(r.inertia * b.w)) - r.mass * r.gravity.dot(&b.p);
    for j in 0..r.cables {
        e += t[j] * (r.anchors[j] - (b.p + rb[j])).norm();
    }
    e
}

/// Angular momentum about the centre of mass in the world frame: R I w.
pub fn angular_momentum(b: &Body, r: &Platform) -> V3 {
    rotation(&b.q) * (r.inertia * b.w)
}

/// Inelastic walls on the position (`robot::apply_walls`); a non-finite state goes to the walls'
/// centre at rest, at the identity orientation.
pub fn apply_walls(b: &Body, r: &Platform) -> Body {
    let finite = b.p.iter().chain(b.v.iter()).chain(b.w.iter()).all(|x| x.is_finite()) && b.q.coords.iter().all(|x| x.is_finite());
    if !finite {
        return Body::at_rest(r.walls.centre(), UQ::identity());
    }
    let (p, v) = super::robot::apply_walls(b.p, b.v, &r.walls, r.dim);
    Body { p, v, ..*b }
}
