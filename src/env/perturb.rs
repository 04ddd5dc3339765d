//! The robot the controller does not know (`[randomize]`): pure functions for the true robot
//! drawn at a reset ([`draw`]), the actuators between a commanded and an applied tension
//! ([`actuate`]) and the sensors between the true and the measured state ([`measure`]).
//! `cpu_robot.rs` wires them: the controller's tensions come from the measured state and the
//! nominal robot; the actuators turn them into the applied ones; the true robot moves the true
//! state, from which every error is taken.
//!
//! Every draw is the counter RNG's (`rng.rs`): a function of (seed, env, episode, index), so
//! the robots and the noise are the same for any thread count or batch order. With every
//! magnitude 0 each function is the identity to the last bit (lag and rate limit skipped,
//! gains exactly 1), which `tests/randomize.rs` checks against the nominal env.
//!
//! The actuator, the sensor and the step they make with the true robot ([`close_loop`]) are
//! generic over the scalar (`allocation::Real`) and over the storage of their delay lines, so
//! APG's model of the perturbed robot (`apg/robust.rs`: fixed arrays, dual numbers for its
//! Jacobian) runs these very functions, not a copy of them.
use nalgebra::Vector3;

use super::allocation::{Real, MAX_M};
use super::rng::draw_unit;
use super::robot::{self, RState, RStepResult, Robot, Tensions, V3};
use crate::config::{Dist, RandomizeConfig, Spread, VelocitySensing};

/// The draw indices of a reset's parameters: each a pair (2k, 2k + 1) for Box-Muller.
const K_MASS: u32 = 0;
const K_ANCHOR: u32 = 1; // + 3 j + axis
const K_GAIN: u32 = K_ANCHOR + 3 * MAX_M as u32; // + j
const K_OFFSET: u32 = K_GAIN + MAX_M as u32; // + j
const K_TILT: u32 = K_OFFSET + MAX_M as u32; // + 0, 1
/// Per-step noise: index K_NOISE + 8 step + slot (slots 0-2 position, 3-5 velocity).
const K_NOISE: u32 = 64;

/// The stream the draws of `[randomize]` come from, for a preset's seed and the env's reset
/// seed: apart from the reset draws' own stream (which takes the reset seed alone).
pub fn stream_seed(preset_seed: u64, reset_seed: u64) -> u64 {
    preset_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ reset_seed ^ 0x5EED_0F_7AB1E
}

/// A standard normal from draws (2k, 2k + 1) (Box-Muller; |z| < 5.8 with 24-bit uniforms).
pub fn normal(seed: u64, env: u32, episode: u32, k: u32) -> f64 {
    let u1 = 1.0 - draw_unit(seed, env, episode, k.wrapping_mul(2));
    let u2 = draw_unit(seed, env, episode, k.wrapping_mul(2).wrapping_add(1));
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// One deviation of distribution `s` (uniform in [-spread, spread], or normal clipped at 3
/// spreads); exactly 0 for a spread of 0.
pub fn deviation(s: &Spread, seed: u64, env: u32, episode: u32, k: u32) -> f64 {
    if s.spread == 0.0 {
        return 0.0;
    }
    match s.dist {
        Dist::Uniform => s.spread * (2.0 * draw_unit(seed, env, episode, k.wrapping_mul(2)) - 1.0),
        Dist::Normal => s.spread * normal(seed, env, episode, k).clamp(-3.0, 3.0),
    }
}

/// One environment's true robot and actuator for an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plant {
    /// The nominal robot with the drawn mass, anchors and gravity (limits as the nominal's).
    pub robot: Robot,
    /// applied = gain commanded + offset, per cable.
    pub gain: Tensions,
    pub offset: Tensions,
}

/// `g` turned by the rotation vector `w` (Rodrigues); `g` itself, bit for bit, when w = 0.
fn rotate(g: V3, w: V3) -> V3 {
    let phi = w.norm();
    if phi == 0.0 {
        return g;
    }
    let k = w / phi;
    g * phi.cos() + k.cross(&g) * phi.sin() + k * (k.dot(&g) * (1.0 - phi.cos()))
}

/// Unit axes normal to `g` in the robot's space: z in the plane; two in space.
fn tilt_axes(g: V3, dim: usize) -> [V3; 2] {
    if dim == 2 {
        return [V3::z(), V3::zeros()];
    }
    let gh = g / g.norm().max(1e-300);
    let e = [V3::x(), V3::y(), V3::z()].into_iter().min_by(|a, b| a.dot(&gh).abs().total_cmp(&b.dot(&gh).abs())).unwrap_or(V3::x());
    let u1 = (e - gh * e.dot(&gh)).normalize();
    [u1, gh.cross(&u1)]
}

/// The true robot of environment `env` in `episode`: mass, anchors, gains, offsets and gravity
/// drawn around `nominal` from the stream `seed` ([`stream_seed`]).
pub fn draw(cfg: &RandomizeConfig, nominal: &Robot, seed: u64, env: u32, episode: u32) -> Plant {
    let dev = |s: &Spread, k: u32| deviation(s, seed, env, episode, k);
    let mut r = *nominal;
    r.base.mass = nominal.base.mass * (1.0 + dev(&cfg.mass_scale, K_MASS));
    let (mut gain, mut offset) = ([0.0; MAX_M], [0.0; MAX_M]);
    for j in 0..r.cables {
        for k in 0..r.dim {
            r.anchors[j][k] = nominal.anchors[j][k] + dev(&cfg.anchor_offset, K_ANCHOR + 3 * j as u32 + k as u32);
        }
        gain[j] = 1.0 + dev(&cfg.tension_gain, K_GAIN + j as u32);
        offset[j] = dev(&cfg.tension_offset, K_OFFSET + j as u32);
    }
    let axes = tilt_axes(nominal.gravity, r.dim);
    let w = axes[0] * dev(&cfg.gravity_tilt, K_TILT) + if r.dim == 3 { axes[1] * dev(&cfg.gravity_tilt, K_TILT + 1) } else { V3::zeros() };
    r.gravity = rotate(nominal.gravity, w);
    Plant { robot: r, gain, offset }
}

/// The actuators' fixed constants, from the config and the step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorModel {
    pub delay_steps: usize,
    /// The lag's step in one control step: 1 - exp(-dt / tau) (1: no lag).
    pub alpha: f64,
    /// The largest change in one step (N): rate limit x dt (inf: none).
    pub max_step: f64,
}

impl ActuatorModel {
    pub fn new(cfg: &RandomizeConfig, dt: f64) -> Self {
        let alpha = if cfg.actuator_lag_s > 0.0 { 1.0 - (-dt / cfg.actuator_lag_s).exp() } else { 1.0 };
        Self { delay_steps: cfg.actuator_delay_steps as usize, alpha, max_step: cfg.tension_rate_limit * dt }
    }
}

/// One environment's actuator state: the commands in flight and the motors' tensions. `Q`
/// holds at least `delay_steps` commands (the env's: a `Vec` of exactly that many).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuator<T = f64, Q = Vec<Tensions<T>>> {
    /// The last `delay_steps` commands, oldest at `head`.
    pub queue: Q,
    pub head: usize,
    /// The motors' tension before gain and offset (0 at a reset, as the nominal env's).
    pub y: Tensions<T>,
}

impl Actuator {
    /// At rest: no tension, every command in flight 0.
    pub fn new(m: &ActuatorModel) -> Self {
        Self { queue: vec![[0.0; MAX_M]; m.delay_steps], head: 0, y: [0.0; MAX_M] }
    }
}

/// Commanded tensions -> applied ones: the command `delay_steps` steps old, through the lag,
/// the rate limit, then each cable's gain and offset, clamped to the cable's limits.
///
/// Derivatives (a dual `T`): the rate limit and the limits are clamps decided on the value, so
/// a change clamped to the rate limit is the constant limit (the motors' tension then follows
/// its last value with slope 1 and the command with 0), and a tension clamped to a cable's
/// limit is constant; exactly at a kink (a value equal to the bound) the unclamped branch.
pub fn actuate<T: Real, Q: AsMut<[Tensions<T>]>>(a: &mut Actuator<T, Q>, cmd: &Tensions<T>, m: &ActuatorModel, plant: &Plant) -> Tensions<T> {
    let delayed = if m.delay_steps == 0 {
        *cmd
    } else {
        let q = a.queue.as_mut();
        let old = q[a.head];
        q[a.head] = *cmd;
        a.head = (a.head + 1) % m.delay_steps;
        old
    };
    let r = &plant.robot;
    let mut out = [T::zero(); MAX_M];
    for j in 0..r.cables {
        // `x * c` for the f64 `c * x`: the same product bit for bit (IEEE products commute).
        let mut y = if m.alpha == 1.0 { delayed[j] } else { a.y[j] + (delayed[j] - a.y[j]) * m.alpha };
        if m.max_step.is_finite() {
            y = a.y[j] + (y - a.y[j]).clamp_to(-m.max_step, m.max_step);
        }
        a.y[j] = y;
        out[j] = (y * plant.gain[j] + plant.offset[j]).clamp_to(r.t_lo[j], r.t_hi[j]);
    }
    out
}

/// What the controller sees of one state: position, velocity, and the acceleration its own
/// model gives for them under its last command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading<T = f64> {
    pub p: Vector3<T>,
    pub v: Vector3<T>,
    pub a: Vector3<T>,
}

/// One environment's sensor state. `R` holds at least `observation_delay_steps + 1` readings
/// (the env's: a `Vec` of exactly that many).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensor<T = f64, R = Vec<Reading<T>>> {
    /// The last `observation_delay_steps + 1` readings, oldest at `head`.
    pub ring: R,
    pub head: usize,
    /// The last measured position and the filtered difference (`velocity = "difference"`).
    pub p_prev: Vector3<T>,
    pub v_filt: Vector3<T>,
}

/// The noise of one step: position and velocity, per axis (0 where the spread is 0).
pub fn noise(cfg: &RandomizeConfig, seed: u64, env: u32, episode: u32, step: u32, dim: usize) -> (V3, V3) {
    let (mut np, mut nv) = (V3::zeros(), V3::zeros());
    let base = K_NOISE.wrapping_add(step.wrapping_mul(8));
    for k in 0..dim {
        if cfg.position_noise > 0.0 {
            np[k] = cfg.position_noise * normal(seed, env, episode, base.wrapping_add(k as u32));
        }
        if cfg.velocity == VelocitySensing::Noisy && cfg.velocity_noise > 0.0 {
            nv[k] = cfg.velocity_noise * normal(seed, env, episode, base.wrapping_add(3 + k as u32));
        }
    }
    (np, nv)
}

/// The reading of a true state (`s.p`, `s.v`) with this step's noise; `velocity = "difference"`
/// updates the sensor's filter. `t_cmd`: the controller's last command, for its model's
/// acceleration. The noise is exogenous: a constant added (derivative 0).
fn read<T: Real, R>(sn: &mut Sensor<T, R>, s: &RState<T>, n: (V3, V3), t_cmd: &Tensions<T>, cfg: &RandomizeConfig, nominal: &Robot) -> Reading<T> {
    // Noise-free axes are the true ones bit for bit (no `+ 0.0` that would turn -0 into +0).
    let p = if cfg.position_noise > 0.0 { s.p + n.0.map(T::cst) } else { s.p };
    let v = match cfg.velocity {
        VelocitySensing::Exact => s.v,
        VelocitySensing::Noisy => s.v + n.1.map(T::cst),
        VelocitySensing::Difference => {
            let raw = (p - sn.p_prev) / T::cst(nominal.base.dt);
            let beta = if cfg.velocity_filter_s > 0.0 { 1.0 - (-nominal.base.dt / cfg.velocity_filter_s).exp() } else { 1.0 };
            sn.v_filt = if beta == 1.0 { raw } else { sn.v_filt + (raw - sn.v_filt) * T::cst(beta) };
            sn.v_filt
        }
    };
    sn.p_prev = p;
    Reading { p, v, a: robot::acceleration(p, t_cmd, nominal) }
}

/// A sensor at a reset: every reading in the delay line is the first one (the mass at rest).
pub fn start_sensor(s: &RState, n: (V3, V3), cfg: &RandomizeConfig) -> Sensor {
    let p = if cfg.position_noise > 0.0 { s.p + n.0 } else { s.p };
    let mut sn = Sensor { ring: Vec::new(), head: 0, p_prev: p, v_filt: V3::zeros() };
    let first = Reading { p, v: if cfg.velocity == VelocitySensing::Noisy { s.v + n.1 } else { s.v }, a: s.a };
    sn.ring = vec![first; cfg.observation_delay_steps as usize + 1];
    sn
}

/// Measure the true state `s` and return what the controller sees now: the reading of
/// `observation_delay_steps` steps ago.
pub fn measure<T: Real, R: AsRef<[Reading<T>]> + AsMut<[Reading<T>]>>(
    sn: &mut Sensor<T, R>,
    s: &RState<T>,
    n: (V3, V3),
    t_cmd: &Tensions<T>,
    cfg: &RandomizeConfig,
    nominal: &Robot,
) -> Reading<T> {
    let now = read(sn, s, n, t_cmd, cfg, nominal);
    sn.ring.as_mut()[sn.head] = now;
    sn.head = (sn.head + 1) % (cfg.observation_delay_steps as usize + 1);
    seen(sn)
}

/// The reading the controller sees now: after a write, `head` holds the oldest in the delay
/// line (the newest when there is no delay).
pub fn seen<T: Real, R: AsRef<[Reading<T>]>>(sn: &Sensor<T, R>) -> Reading<T> {
    sn.ring.as_ref()[sn.head]
}

/// The state the controller works from: the true state's reference and counters with the
/// reading's position, velocity and acceleration.
pub fn view<T: Real>(s: &RState<T>, r: &Reading<T>) -> RState<T> {
    RState { p: r.p, v: r.v, a: r.a, ..*s }
}

/// An environment's start of an episode under `[randomize]` (`s` just reset, `seed` the
/// stream of [`stream_seed`]): its true robot, its actuators at rest, its sensor's first
/// reading. The env and APG's model begin every episode here.
pub fn begin(cfg: &RandomizeConfig, m: &ActuatorModel, nominal: &Robot, s: &RState, seed: u64, env: u32) -> (Plant, Actuator, Sensor) {
    let plant = draw(cfg, nominal, seed, env, s.episode);
    let n = noise(cfg, seed, env, s.episode, s.step, nominal.dim);
    (plant, Actuator::new(m), start_sensor(s, n, cfg))
}

/// The normalized actions `raw` (NaN: 0, flagged) as the controller's command from the state it
/// sees and the nominal robot `r`: (tensions, the allocation was infeasible, an action was NaN).
pub fn command_from_actions<T: Real>(raw: &[T], seen: &RState<T>, r: &Robot) -> (Tensions<T>, bool, bool) {
    let (mut a, mut bad) = ([T::zero(); MAX_M], false);
    for (k, x) in raw.iter().enumerate() {
        let (v, b) = super::dynamics::sanitize_action(*x);
        a[k] = v;
        bad |= b;
    }
    let (t, infeasible) = robot::tensions(&a[..raw.len()], seen, r);
    (t, infeasible, bad)
}

/// The rest of a step once the controller commanded `t_cmd`: the actuators turn it into the
/// applied tensions (a NaN one: the cable's t_min, as `robot::step_tensions` reads it), the
/// true robot (`plant`) moves the true state `s` (`next`: the reference's update), and the
/// sensor reads the state reached with the step's noise from the stream `seed` for `env`. The
/// result is the true robot's (reward, error, applied tensions).
#[allow(clippy::too_many_arguments)]
pub fn close_loop<T: Real, Q: AsMut<[Tensions<T>]>, R: AsRef<[Reading<T>]> + AsMut<[Reading<T>]>>(
    act: &mut Actuator<T, Q>,
    sn: &mut Sensor<T, R>,
    s: &mut RState<T>,
    t_cmd: &Tensions<T>,
    (m, plant, cfg): (&ActuatorModel, &Plant, &RandomizeConfig),
    nominal: &Robot,
    (seed, env): (u64, u32),
    next: &mut dyn FnMut(&mut RState<T>),
) -> RStepResult<T> {
    let applied = actuate(act, t_cmd, m, plant);
    let r = &plant.robot;
    let mut t = [T::zero(); MAX_M];
    for j in 0..r.cables {
        t[j] = if applied[j].value().is_nan() { T::cst(r.t_lo[j]) } else { applied[j].clamp_to(r.t_lo[j], r.t_hi[j]) };
    }
    let res = robot::advance_with(s, &t, r, next);
    let n = noise(cfg, seed, env, s.episode, s.step, nominal.dim);
    measure(sn, s, n, t_cmd, cfg, nominal);
    res
}

/// A commanded tension vector from tensions in newtons (NaN: t_min, flagged), each clamped to
/// its cable's limits, as `robot::step_tensions` reads them.
pub fn command_from_tensions(raw: &[f64], r: &Robot) -> (Tensions, bool) {
    let (mut t, mut bad) = ([0.0; MAX_M], false);
    for j in 0..r.cables {
        if raw[j].is_nan() {
            t[j] = r.t_lo[j];
            bad = true;
        } else {
            t[j] = raw[j].clamp(r.t_lo[j], r.t_hi[j]);
        }
    }
    (t, bad)
}
