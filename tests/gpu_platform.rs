//! The platform kernel (shaders/platform.wgsl, f32) against the f64 reference (`env/platform`)
//! on the four shipped platforms: KNTU planar (4 cables) and IPAnema 2 (8 cables), ideal and
//! elastic cables, from the evaluation set's starts.
//!
//! What is compared, and why these tolerances. The closed loops (the PD inside the env, and
//! `pd_residual` under a fixed smooth action sequence) are stable, so f32 rounding (6e-8
//! relative: 1e-7 m on positions of a few metres) does not grow: every environment is held to
//! 1e-4 m and 1e-4 rad at every step of a 4000-step episode, the aim, up to its first
//! border step (below). The open loops (absolute and residual actions, tensions in newtons) are
//! compared one step at a time, the CPU put on the GPU's state before each step (the chaotic
//! growth of a free swing is the physics', not the port's).
//!
//! Parting steps. The reference's PD (`pose::pd_tensions`) applies its wrench where the limits
//! allow it, else the largest share 1/2, 1/4, ... of its dynamic part that they allow: the
//! tensions jump where a wrench crosses the boundary of the feasible set. The f64 allocation
//! calls a wrench feasible with a residual up to 1e-11 of the force scale, the f32 one up to
//! 1e-5 (its roundoff is ~1e-7 of it: a tighter test would flag feasible wrenches); a wrench
//! infeasible by less than that is applied whole on the GPU and halved on the CPU, and the two
//! trajectories part there. So do two states a rounding apart on either side of such a jump,
//! a wrench feasible by a margin below f32's reach (the f32 tensions then jump, `JUMP_N`), and,
//! with elastic cables, a wrench no tension set gives (its nearest tensions need not be unique,
//! and the winches follow the tensions). Which steps those are is decided in f64 on both
//! backends' states (`parting`): an environment is held to the tolerance until its first
//! parting step, and the infeasible flag may differ at parting steps only. Per-step
//! resynchronised runs found every one-step deviation above 1e-6 m at such a step (the rest:
//! 1e-7 m on ideal cables, 1e-6 m on elastic ones). The unholdable targets of KNTU (the PD
//! saturated for the whole episode, sliding along the boundary) and long saturated moves meet
//! them; the counts are printed.
//!
//! `platform.pd_saturation = "bisection"` (`pose::pd_bisection`): the PD's share bisected to
//! 2^-12 instead of halved. Its whole episodes are held with no exemption (`whole_episode`): the
//! counts within the tolerances are printed beside halving's whole-episode counts, and asserted
//! at their measured floors. The bisection applies a wrench on the feasible set's boundary at
//! every saturated step, where the f32 and f64 feasibility tests differ and the allocation's
//! tensions are steepest, so it parts more environments than halving, not fewer.
//!
//! That the tolerances bite (measured once by editing the kernel): with the gyroscopic term
//! dropped from Newton-Euler, IPAnema 2 with a full inertia tensor under the PD fails at step 9
//! (1.03e-4 rad, no infeasible step yet; the shipped inertias make the term vanish, hence that
//! test); with the elastic cables' damper dropped, IPAnema 2 elastic fails at step 3 (1.06e-3 m)
//! and KNTU elastic at step 1 (1.75e-4 m).
mod gpu_common;

use cspr::config::{ActionMode, Config, Integrator, Workspace};
use cspr::env::allocation::{self, force_scale, FEAS_TOL};
use cspr::env::control::PdGains;
use cspr::env::gpu_platform::GpuPlatformEnv;
use cspr::env::platform::cpu::PlatformEnv;
use cspr::env::platform::pose::{self, PState};
use cspr::env::platform::{structure, wrench_for, Platform};
use cspr::env::robot::V3;
use cspr::env::{BatchedEnv, Input, StepOutput, FLAG_INFEASIBLE};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N: usize = 64;
const STEPS: usize = 4000;
const SHIPPED: [&str; 4] = ["platform-kntu-planar", "platform-ipanema2", "platform-kntu-planar-elastic", "platform-ipanema2-elastic"];
/// The aim: position (m) and orientation (rad) at every step.
const TOL_P: f64 = 1e-4;
const TOL_Q: f64 = 1e-4;
/// The f32 allocation's feasibility tolerance (`ALLOC_FEAS_TOL`, of the force scale), doubled:
/// the GPU's state is a roundoff away from the CPU's on which border steps are decided.
const F32_FEASIBLE: f64 = 2e-5;
/// Commanded tensions further apart than this (N) are another choice of the reference's
/// sequence, not rounding (the f32 allocation's tensions are within 2e-4 of t_max: 0.04 N).
const JUMP_N: f64 = 2.0;

fn config(name: &str) -> Config {
    let path = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs")).join(format!("{name}.toml"));
    Config::from_file(&path).unwrap_or_else(|e| panic!("{e}"))
}

/// What drives the step.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Drive {
    /// `step_pd`: the computed-torque PD inside the env.
    Pd,
    /// `Input::Actions` in the config's action mode.
    Actions,
    /// `Input::Tensions` in newtons.
    Tensions,
}

/// Per environment: position deviation (m) and orientation deviation (rad: the angle between
/// the two orientations).
fn devs(g: &GpuPlatformEnv, c: &PlatformEnv) -> Vec<(f64, f64)> {
    g.states()
        .iter()
        .zip(c.states())
        .map(|(a, b)| ((a.body.p - b.body.p).norm(), pose::angle_between(&a.body.orientation(), &b.body.orientation())))
        .collect()
}

/// The allocation's residual for wrench (f, tau) at the state's pose, as a fraction of its force
/// scale (the quantity both allocations' feasibility tests compare).
fn residual_ratio(s: &PState, f: V3, tau: V3, r: &Platform) -> f64 {
    let a = structure(s.body.p, &s.body.q, r);
    let w = wrench_for(f, tau, r);
    allocation::allocate(&a, &w, &r.limits).residual / force_scale(&a, &w, &r.limits)
}

fn on_border(x: f64) -> bool {
    x > FEAS_TOL && x <= F32_FEASIBLE
}

/// What the reference's tensions are at a state, where an allocation chooses them.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Choice {
    /// The wrench of the PD's sequence the f64 allocation calls feasible first: 0 the whole (or
    /// the static wrench of `residual`), 1..=6 the halved shares, 7 none (the nearest wrench to
    /// the whole one).
    stage: usize,
    /// A wrench before it is infeasible by less than the f32 test's reach (module doc).
    window: bool,
}

/// The choice of the PD of gains `g` at state s (`pose::pd_tensions`'s sequence).
fn pd_choice(s: &PState, r: &Platform, g: &PdGains) -> Choice {
    let (f, tau) = pose::pd_wrench(s, r, g);
    let f_static = -r.gravity * r.mass;
    let (mut k, mut window) = (1.0, false);
    for stage in 0..7 {
        let x = if stage == 0 { residual_ratio(s, f, tau, r) } else { residual_ratio(s, f_static + (f - f_static) * k, tau * k, r) };
        if x <= FEAS_TOL {
            return Choice { stage, window };
        }
        window |= x <= F32_FEASIBLE;
        k = if stage == 0 { 0.5 } else { k * 0.5 };
    }
    Choice { stage: 7, window }
}

/// The choice of this drive at state s (None: no allocation chooses the tensions).
fn choice(drive: Drive, s: &PState, r: &Platform, cfg: &Config) -> Option<Choice> {
    match (drive, r.base.action) {
        (Drive::Pd, _) => Some(pd_choice(s, r, &PdGains::from_config(&cfg.control))),
        (Drive::Actions, ActionMode::PdResidual) => Some(pd_choice(s, r, &PdGains { kp: r.base.pd_kp, kd: r.base.pd_kd })),
        (Drive::Actions, ActionMode::Residual) => {
            let x = residual_ratio(s, -r.gravity * r.mass, V3::zeros(), r);
            Some(Choice { stage: if x <= FEAS_TOL { 0 } else { 7 }, window: on_border(x) })
        }
        _ => None,
    }
}

/// Where the two backends may apply different tensions with no error in either: a border step
/// (the f32 test can call a wrench feasible that f64 does not, or the two states, apart by
/// rounding, are on either side of a jump of the reference's choice), or, with elastic cables,
/// a wrench no tension set gives, whose nearest tensions need not be unique (phase 1's answer,
/// `env::allocation`'s doc: the same wrench, but the winches' rates follow the tensions).
fn parting(drive: Drive, cpu: &PState, gpu: &PState, r: &Platform, cfg: &Config) -> bool {
    match (choice(drive, cpu, r, cfg), choice(drive, gpu, r, cfg)) {
        (Some(c), Some(g)) => c.window || g.window || c.stage != g.stage || (r.elastic.is_some() && c.stage == 7),
        _ => false,
    }
}

/// `pd_residual`'s fixed action sequence: a slow sine per environment and cable, amplitude 0.2.
fn smooth_actions(k: usize, m: usize) -> Vec<f32> {
    (0..N * m).map(|x| 0.2 * (0.013 * k as f32 + 0.7 * x as f32).sin()).collect()
}

fn both(g: &mut GpuPlatformEnv, c: &mut PlatformEnv, drive: Drive, cfg: &Config, data: &[f32]) -> (StepOutput, StepOutput) {
    match drive {
        Drive::Pd => (g.step_pd(&cfg.control).unwrap().clone(), c.step_pd(&cfg.control).unwrap().clone()),
        Drive::Actions => (g.step(Input::Actions(data)).unwrap().clone(), c.step(Input::Actions(data)).unwrap().clone()),
        Drive::Tensions => (g.step(Input::Tensions(data)).unwrap().clone(), c.step(Input::Tensions(data)).unwrap().clone()),
    }
}

fn pair(name: &str, cfg: &Config) -> Option<(GpuPlatformEnv, PlatformEnv)> {
    let ctx = gpu_common::gpu_or_skip(name)?;
    Some((GpuPlatformEnv::with_context(ctx, cfg, N).unwrap(), PlatformEnv::new(cfg, N).unwrap()))
}

/// A whole episode of a closed loop from the evaluation set's first N pairs (module doc): every
/// environment within (TOL_P, TOL_Q) up to its first parting step or, with `tol_all`, 99% of
/// them within it and all within `tol_all` (m and rad).
fn closed_loop(name: &str, drive: Drive, tol_all: Option<f64>) {
    closed_loop_of(name, &config(name), drive, tol_all)
}

fn closed_loop_of(name: &str, cfg: &Config, drive: Drive, tol_all: Option<f64>) {
    let cfg = cfg.clone();
    let Some((mut g, mut c)) = pair(name, &cfg) else { return };
    let set = cspr::eval::EvalSet::from_config(&cfg, N, cfg.eval.seed);
    let og = g.reset_to3(&set.starts3, &set.targets3).unwrap();
    let oc = c.reset_to3(&set.starts3, &set.targets3).unwrap();
    // The same states to f32 rounding. With elastic cables the accelerations carry the cables'
    // stiffness times the f32 rounding of their lengths (EA / L0 x 2.4e-7 m: ~0.01 N a cable
    // on IPAnema 2; 9.4e-4 g measured).
    obs_agree(name, &og, &oc, c.platform(), &[true; N], 1e-5, if c.platform().elastic.is_some() { 5e-3 } else { 1e-5 });
    let r = *c.platform();
    let m = r.cables;
    // Per environment: the step of its first border step, its worst deviation up to it and after.
    let mut parted: Vec<Option<usize>> = vec![None; N];
    let (mut held, mut after) = (vec![(0.0f64, 0.0f64); N], vec![(0.0f64, 0.0f64); N]);
    let (mut toggles, mut final_dev) = (0usize, vec![(0.0, 0.0); N]);
    let mut flagged_steps = vec![0usize; N];
    for k in 0..STEPS {
        let (before, before_g) = (c.states().to_vec(), g.states());
        let (a, b) = both(&mut g, &mut c, drive, &cfg, &smooth_actions(k, m));
        let d = devs(&g, &c);
        let (sg, sc) = (g.snapshot().unwrap(), c.snapshot().unwrap());
        let sw = sg.state.len() / N;
        for i in 0..N {
            assert_eq!(a.flags[i] & !FLAG_INFEASIBLE, b.flags[i] & !FLAG_INFEASIBLE, "{name} {drive:?}: flags of env {i} at step {k}");
            let flagged = (a.flags[i] | b.flags[i]) & FLAG_INFEASIBLE != 0;
            // The commanded tensions (t_prev, snapshot floats 23..) apart by more than the states'
            // deviation explains (elastic IPAnema 2: up to 0.4 N from 1e-3 m/s through Kd): the
            // f32 allocation took another wrench of the PD's sequence, one that f64 calls feasible
            // with a margin below f32's reach (its phase 1 left 1.2e-5 of the scale where f64's
            // reached 0, once in 6.4e4 env-steps of IPAnema 2 with a full inertia tensor).
            let jump = (23..23 + m).map(|x| (sg.state[i * sw + x] - sc.state[i * sw + x]).abs()).fold(0.0, f64::max) > JUMP_N;
            let at_border = flagged && (jump || parting(drive, &before[i], &before_g[i], &r, &cfg));
            if parted[i].is_none() && (a.flags[i] ^ b.flags[i]) & FLAG_INFEASIBLE != 0 {
                toggles += 1;
                assert!(at_border, "{name} {drive:?}: the infeasible flag of env {i} differs at step {k}, not a parting step");
            }
            if parted[i].is_none() && at_border {
                parted[i] = Some(k);
            }
            flagged_steps[i] += flagged as usize;
            let w = if parted[i].is_some() { &mut after[i] } else { &mut held[i] };
            *w = (w.0.max(d[i].0), w.1.max(d[i].1));
            if parted[i].is_none() {
                let (tp, tq) = tol_all.map_or((TOL_P, TOL_Q), |t| (t, t));
                assert!(d[i].0 <= tp && d[i].1 <= tq, "{name} {drive:?}: env {i} at step {k} deviates by {:.2e} m, {:.2e} rad ({} infeasible steps so far)", d[i].0, d[i].1, flagged_steps[i]);
            }
        }
        // The last step truncates and resets: the episode's end is the step before.
        if k == STEPS - 2 {
            final_dev = d;
        }
    }
    let worst = |v: &[(f64, f64)], keep: &dyn Fn(usize) -> bool| (0..N).filter(|&i| keep(i)).fold((0.0f64, 0.0f64), |w, i| (w.0.max(v[i].0), w.1.max(v[i].1)));
    let clean = parted.iter().filter(|p| p.is_none()).count();
    let (hp, hq) = worst(&held, &|_| true);
    let (ap, aq) = worst(&after, &|i| parted[i].is_some());
    let (fp, fq) = worst(&final_dev, &|i| parted[i].is_some());
    let first = parted.iter().flatten().min();
    let within = held.iter().filter(|(p, q)| *p <= TOL_P && *q <= TOL_Q).count();
    // With no exemption: the count `whole_episode` reports for `platform.pd_saturation = "bisection"`.
    let whole = (0..N).filter(|&i| held[i].0.max(after[i].0) <= TOL_P && held[i].1.max(after[i].1) <= TOL_Q).count();
    println!(
        "{name} {drive:?}: worst deviation {hp:.2e} m, {hq:.2e} rad over {STEPS} steps, {within} of {N} environments within 1e-4 ({clean} never at a parting step; the others up to their first), {whole} over the whole episode; \
         {} parted at a parting step (first at step {first:?}): after it up to {ap:.2e} m, {aq:.2e} rad, at the episode's end {fp:.2e} m, {fq:.2e} rad; \
         infeasible flag differing on {toggles} env-steps (all parting steps); infeasible steps gpu {} cpu {}",
        N - clean,
        g.infeasible_steps(),
        c.infeasible_steps()
    );
    // The exemption must leave most of the batch to the strict check.
    assert!(clean >= N / 2, "{name} {drive:?}: only {clean} of {N} environments never met a parting step");
    let mut sorted: Vec<f64> = held.iter().map(|(p, q)| (p / TOL_P).max(q / TOL_Q)).collect();
    sorted.sort_by(f64::total_cmp);
    let p99 = sorted[N * 99 / 100 - 1];
    assert!(p99 <= 1.0, "{name} {drive:?}: 99% of the environments within {p99} of the tolerances");
}

/// `platform.pd_saturation = "bisection"`: the config `name` with the PD's share bisected.
fn bisecting(name: &str) -> Config {
    let mut cfg = config(name);
    cfg.platform.pd_saturation = cspr::config::PdSaturation::Bisection;
    cfg.validate().unwrap();
    cfg
}

/// A whole episode of a closed loop with no parting-step exemption: per environment its worst
/// deviation over all STEPS steps; returns how many stay within (TOL_P, TOL_Q), printing the
/// count and the worst deviations.
fn whole_episode(name: &str, cfg: &Config, drive: Drive) -> Option<usize> {
    let (mut g, mut c) = pair(name, cfg)?;
    let set = cspr::eval::EvalSet::from_config(cfg, N, cfg.eval.seed);
    let og = g.reset_to3(&set.starts3, &set.targets3).unwrap();
    let oc = c.reset_to3(&set.starts3, &set.targets3).unwrap();
    obs_agree(name, &og, &oc, c.platform(), &[true; N], 1e-5, if c.platform().elastic.is_some() { 5e-3 } else { 1e-5 });
    let m = c.platform().cables;
    let mut worst = vec![(0.0f64, 0.0f64); N];
    let mut toggles = 0usize;
    // The last step truncates and resets: the episode is the steps before it.
    for k in 0..STEPS - 1 {
        let (a, b) = both(&mut g, &mut c, drive, cfg, &smooth_actions(k, m));
        for (i, d) in devs(&g, &c).into_iter().enumerate() {
            assert_eq!(a.flags[i] & !FLAG_INFEASIBLE, b.flags[i] & !FLAG_INFEASIBLE, "{name} {drive:?}: flags of env {i} at step {k}");
            toggles += ((a.flags[i] ^ b.flags[i]) & FLAG_INFEASIBLE != 0) as usize;
            worst[i] = (worst[i].0.max(d.0), worst[i].1.max(d.1));
        }
    }
    let within = worst.iter().filter(|(p, q)| *p <= TOL_P && *q <= TOL_Q).count();
    let (wp, wq) = worst.iter().fold((0.0f64, 0.0f64), |w, d| (w.0.max(d.0), w.1.max(d.1)));
    let mut ratio: Vec<f64> = worst.iter().map(|(p, q)| (p / TOL_P).max(q / TOL_Q)).collect();
    ratio.sort_by(f64::total_cmp);
    println!(
        "{name} {drive:?}, pd_saturation = bisection: {within} of {N} environments within 1e-4 m and 1e-4 rad over the whole episode ({} steps, no exemption); \
         worst {wp:.2e} m, {wq:.2e} rad; median env {:.2e} of the tolerance; infeasible flag differing on {toggles} env-steps; infeasible steps gpu {} cpu {}",
        STEPS - 1,
        ratio[N / 2],
        g.infeasible_steps(),
        c.infeasible_steps()
    );
    Some(within)
}

/// The PD and `pd_residual` closed loops with the share bisected, each environment held over the
/// whole episode: at least `floor` (PD, pd_residual) of N within the tolerances. The floors are
/// the counts measured on lavapipe (PD, pd_residual: KNTU 28, 27; IPAnema 2 26, 13; KNTU elastic
/// 36, 30; IPAnema 2 elastic 23, 14) less 3; halving's whole-episode counts are 48-62 (module doc).
fn bisection_parity(name: &str, floor: (usize, usize)) {
    let cfg = bisecting(name);
    for (drive, least) in [(Drive::Pd, floor.0), (Drive::Actions, floor.1)] {
        if let Some(within) = whole_episode(name, &cfg, drive) {
            assert!(within >= least, "{name} {drive:?}, bisection: {within} of {N} environments within the tolerances over the whole episode, {least} expected");
        }
    }
}

#[test]
fn kntu_planar_with_bisection_tracks_the_reference_over_whole_episodes() {
    bisection_parity("platform-kntu-planar", (25, 24));
}

#[test]
fn ipanema2_with_bisection_tracks_the_reference_over_whole_episodes() {
    bisection_parity("platform-ipanema2", (23, 10));
}

#[test]
fn kntu_planar_elastic_with_bisection_tracks_the_reference_over_whole_episodes() {
    bisection_parity("platform-kntu-planar-elastic", (33, 27));
}

#[test]
fn ipanema2_elastic_with_bisection_tracks_the_reference_over_whole_episodes() {
    bisection_parity("platform-ipanema2-elastic", (20, 11));
}

/// Observations agree within `tol` relative to 1 + |x| on the environments `keep` names; the
/// accelerations (a / |g|, w' / |g|, under the last tensions) within `acc_tol`.
fn obs_agree(name: &str, g: &[f32], c: &[f32], r: &Platform, keep: &[bool], tol: f32, acc_tol: f32) {
    let od = pose::obs_dim(r);
    let (d, rot) = (r.dim, if r.dim == 2 { 2 } else { 6 });
    let ang = if r.dim == 2 { 1 } else { 3 };
    let accel = (d + rot + d + ang)..(d + rot + d + ang + d + ang);
    let (mut worst, mut worst_acc) = (0.0f32, 0.0f32);
    for (k, (x, y)) in g.iter().zip(c).enumerate() {
        if !keep[k / od] {
            continue;
        }
        let e = (x - y).abs() / (1.0 + y.abs());
        if accel.contains(&(k % od)) {
            worst_acc = worst_acc.max(e);
        } else {
            worst = worst.max(e);
        }
    }
    assert!(worst <= tol && worst_acc <= acc_tol, "{name}: observations differ by {worst:e} ({worst_acc:e} in the accelerations)");
}

#[test]
fn kntu_planar_tracks_the_reference_over_an_episode() {
    closed_loop("platform-kntu-planar", Drive::Pd, None);
    closed_loop("platform-kntu-planar", Drive::Actions, None);
}

#[test]
fn ipanema2_tracks_the_reference_over_an_episode() {
    closed_loop("platform-ipanema2", Drive::Pd, None);
    closed_loop("platform-ipanema2", Drive::Actions, None);
}

#[test]
fn kntu_planar_elastic_tracks_the_reference_over_an_episode() {
    closed_loop("platform-kntu-planar-elastic", Drive::Pd, None);
    closed_loop("platform-kntu-planar-elastic", Drive::Actions, None);
}

/// The shipped platforms' inertias make the gyroscopic term w x I w vanish (IPAnema 2's is
/// isotropic, KNTU turns about z alone): IPAnema 2 with a full inertia tensor (principal moments
/// apart, products of inertia) exercises it, in the dynamics and in the PD's torque.
fn anisotropic(name: &str) -> Config {
    let mut cfg = config(name);
    cfg.robot.inertia = vec![0.6, 1.0, 1.5, 0.05, -0.04, 0.03];
    cfg.validate().unwrap();
    cfg
}

#[test]
fn ipanema2_with_a_full_inertia_tensor_tracks_the_reference() {
    closed_loop_of("platform-ipanema2, full inertia", &anisotropic("platform-ipanema2"), Drive::Pd, None);
    closed_loop_of("platform-ipanema2, full inertia", &anisotropic("platform-ipanema2"), Drive::Actions, None);
    closed_loop_of("platform-ipanema2-elastic, full inertia", &anisotropic("platform-ipanema2-elastic"), Drive::Pd, Some(1e-3));
}

/// IPAnema 2's elastic cables (EA / L0 = 25 kN/m on 4 m cables) turn the f32 rounding of their
/// lengths (2.4e-7 m) into ~0.01 N a cable at every stage, 6e-5 rad/s of angular velocity a
/// step (ideal cables: 8e-7): 2e-5 m and 2e-5 rad typical over the episode. On a long saturated
/// move (the PD's wrench cut to 1/16 for 200 steps) the loop barely corrects it, and one of the
/// 64 environments reached 9.8e-5 m and 5.2e-4 rad, the reference itself started a rounding
/// apart parting from itself by 9.6e-7 m and 2.7e-6 rad there; so 99% within the tolerances.
#[test]
fn ipanema2_elastic_tracks_the_reference_over_an_episode() {
    closed_loop("platform-ipanema2-elastic", Drive::Pd, Some(1e-3));
    closed_loop("platform-ipanema2-elastic", Drive::Actions, Some(1e-3));
}

/// One step at a time from the GPU's state, `STEPS_OPEN` steps of random inputs: positions,
/// orientations, velocities, rewards, flags and observations.
const STEPS_OPEN: usize = 300;

fn one_step(label: &str, cfg: &Config, drive: Drive, seed: u64) {
    let Some((mut g, mut c)) = pair(label, cfg) else { return };
    g.reset(seed).unwrap();
    c.reset(seed).unwrap();
    let r = *c.platform();
    let m = r.cables;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // One step's f32 rounding: 1e-7 m measured on ideal cables, 1e-6 m on elastic ones (their
    // stiffness times the rounding of the lengths); a factor 10 above.
    let tol_p = if r.elastic.is_some() { 1e-5 } else { 1e-6 };
    let (mut wp, mut wq, mut wv, mut borders, mut jumps, mut invalid) = (0.0f64, 0.0f64, 0.0f64, 0usize, 0usize, 0usize);
    for k in 0..STEPS_OPEN {
        c.restore(&g.snapshot().unwrap()).unwrap();
        let before = c.states().to_vec();
        let data: Vec<f32> = match drive {
            // Tensions from below t_min to above t_hi, one in 50 NaN (t_min, flagged).
            Drive::Tensions => (0..N * m).map(|j| if rng.random_range(0..50) == 0 { f32::NAN } else { rng.random_range(r.t_lo[j % m] as f32 - 5.0..r.t_hi[j % m] as f32 + 5.0) }).collect(),
            _ => (0..N * m).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
        };
        let (a, b) = both(&mut g, &mut c, drive, cfg, &data);
        let (sg, sc) = (g.snapshot().unwrap(), c.snapshot().unwrap());
        let w = sg.state.len() / N;
        let d = devs(&g, &c);
        let mut keep = [true; N];
        for i in 0..N {
            assert_eq!(a.flags[i] & !FLAG_INFEASIBLE, b.flags[i] & !FLAG_INFEASIBLE, "{label}: flags of env {i} at step {k}");
            invalid += (a.flags[i] & cspr::env::FLAG_INVALID_ACTION != 0) as usize;
            let flagged = (a.flags[i] | b.flags[i]) & FLAG_INFEASIBLE != 0;
            // The same state on both before the step: `parting` is the window or, with elastic
            // cables, the nearest tensions of an infeasible wrench.
            if flagged && parting(drive, &before[i], &before[i], &r, cfg) {
                borders += 1;
                keep[i] = false;
                continue;
            }
            // Another wrench of the sequence taken by f32 (module doc): rare, or a defect.
            if flagged && (23..23 + m).map(|x| (sg.state[i * w + x] - sc.state[i * w + x]).abs()).fold(0.0, f64::max) > JUMP_N {
                jumps += 1;
                keep[i] = false;
                continue;
            }
            assert!(a.flags[i] == b.flags[i], "{label}: the infeasible flag of env {i} differs at step {k}, not a parting step");
            // v and w: snapshot floats 7..13.
            let dv = (7..13).map(|x| (sg.state[i * w + x] - sc.state[i * w + x]).abs()).fold(0.0, f64::max);
            (wp, wq, wv) = (wp.max(d[i].0), wq.max(d[i].1), wv.max(dv));
            // Where the wrench is infeasible (flagged on both), the nearest wrench's tensions need
            // not be unique (phase 1's answer, `env::allocation`'s doc): the two backends' sets
            // can differ, the wrench not, and so can the rate penalty.
            let (x, y) = (a.reward[i], b.reward[i]);
            assert!(flagged || (x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{label}: reward {x} vs {y} of env {i} at step {k}, flags {} {}", a.flags[i], b.flags[i]);
        }
        // The error term is 30 times the position's one-step deviation; the accelerations
        // carry the f32 allocation's tensions (within 2e-4 of t_max, tests/gpu_allocation.rs:
        // 3e-3 g on IPAnema 2 at most) or the elastic cables' stiffness (above).
        let acc_tol = if r.elastic.is_some() { 5e-3 } else { 1e-3 };
        obs_agree(label, &a.obs, &b.obs, &r, &keep, 30.0 * tol_p as f32, acc_tol);
    }
    assert!(wp <= tol_p && wq <= 10.0 * tol_p && wv <= 1e-3, "{label}: one step deviates by {wp:.2e} m, {wq:.2e} rad, {wv:.2e} m/s or rad/s");
    assert!(jumps <= N * STEPS_OPEN / 1000, "{label}: the f32 allocation took another wrench of the sequence on {jumps} env-steps");
    if drive == Drive::Tensions {
        assert!(invalid > 0, "{label}: no NaN tension drawn");
    }
    println!("{label}: one step within {wp:.2e} m, {wq:.2e} rad, {wv:.2e} (m or rad)/s over {STEPS_OPEN} steps of {N} envs; {borders} parting steps and {jumps} other choices of f32 skipped, {invalid} invalid inputs flagged alike");
}

#[test]
fn the_open_loop_step_is_the_references_step() {
    for name in SHIPPED {
        let base = config(name);
        for action in [ActionMode::Absolute, ActionMode::Residual, ActionMode::PdResidual] {
            let mut cfg = base.clone();
            cfg.task.action = action;
            one_step(&format!("{name} {action:?}"), &cfg, Drive::Actions, 5);
        }
        one_step(&format!("{name} tensions"), &base, Drive::Tensions, 6);
        one_step(&format!("{name} pd"), &base, Drive::Pd, 7);
    }
    one_step("platform-ipanema2 full inertia tensions", &anisotropic("platform-ipanema2"), Drive::Tensions, 8);
}

#[test]
fn euler_and_the_other_workspaces_step_as_the_reference() {
    for name in ["platform-ipanema2", "platform-kntu-planar-elastic"] {
        for (integrator, workspace) in [(Integrator::Euler, Workspace::Walls), (Integrator::Rk4, Workspace::Terminate), (Integrator::Euler, Workspace::Free)] {
            let mut cfg = config(name);
            cfg.task.integrator = integrator;
            cfg.task.workspace = workspace;
            cfg.task.action = ActionMode::Absolute;
            one_step(&format!("{name} {integrator:?} {workspace:?}"), &cfg, Drive::Actions, 11);
        }
    }
}

/// A snapshot taken mid-episode and restored gives the same steps again, bit for bit; it is
/// `PlatformEnv`'s layout, so the cpu env restores it (and its snapshot is the same numbers).
#[test]
fn gpu_snapshots_round_trip() {
    for name in ["platform-ipanema2-elastic", "platform-kntu-planar"] {
        let cfg = config(name);
        let Some((mut g, mut c)) = pair(name, &cfg) else { return };
        g.set_record_tension(true);
        g.reset(3).unwrap();
        for _ in 0..50 {
            g.step_pd(&cfg.control).unwrap();
        }
        let snap = g.snapshot().unwrap();
        let m = g.act_dim();
        let run = |g: &mut GpuPlatformEnv| -> Vec<StepOutput> {
            (0..30).map(|k| if k % 2 == 0 { g.step_pd(&cfg.control).unwrap().clone() } else { g.step(Input::Actions(&smooth_actions(k, m))).unwrap().clone() }).collect()
        };
        let first = run(&mut g);
        let angles = g.angle_errors().to_vec();
        let end = g.snapshot().unwrap();
        g.restore(&snap).unwrap();
        assert_eq!(g.snapshot().unwrap(), snap, "{name}: restore then snapshot");
        let again = run(&mut g);
        assert_eq!(first, again, "{name}: the steps after a restore differ");
        assert_eq!(g.angle_errors(), &angles[..], "{name}: angle errors");
        assert_eq!(g.snapshot().unwrap(), end, "{name}: the state after the replay");
        c.restore(&snap).unwrap();
        assert_eq!(c.snapshot().unwrap(), snap, "{name}: the cpu env restores the gpu's snapshot exactly");
        // The winches are in it: elastic cables at rest on their start pose keep their tensions.
        let l0 = snap.state[23 + 8..23 + 16].iter().any(|x| *x != 0.0);
        assert_eq!(l0, cfg.robot.cable == cspr::config::CableModel::Elastic, "{name}: winch lengths in the snapshot");
        let wrong = cspr::env::EnvSnapshot { state: snap.state[1..].to_vec(), ..snap.clone() };
        assert!(g.restore(&wrong).is_err(), "{name}: a snapshot of the wrong size is refused");
    }
}

/// `cspr eval --backend gpu` on IPAnema 2 gives the cpu backend's figures to f32 rounding.
#[test]
fn eval_on_the_gpu_gives_the_cpu_figures() {
    if gpu_common::gpu_or_skip("eval on the gpu").is_none() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("cspr-gpu-platform-eval-{}", std::process::id()));
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/platform-ipanema2.toml");
    let run = |backend: &str| -> serde_json::Value {
        let out = dir.join(backend);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
            .args(["eval", "--config", cfg, "--controller", "pd", "--episodes", "20", "--backend", backend, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{backend}: {}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap()
    };
    let (c, g) = (run("cpu"), run("gpu"));
    assert!(g["backend"].as_str().unwrap().contains("rigid platform"), "{}", g["backend"]);
    let num = |v: &serde_json::Value, path: &str| path.split('.').fold(v, |x, k| &x[k]).as_f64().unwrap_or_else(|| panic!("{path} in {v}"));
    // (field, absolute tolerance): errors in m or mm or degrees, fractions, newtons. At rest an
    // f32 position stalls where the PD's velocity, Kp e / Kd, moves it by less than half an ulp a
    // step: |e| < ulp(p) / 2 x Kd / (Kp dt), 1.6e-3 mm for p in [1, 2) m, 3.2e-3 mm in [2, 4) (one
    // of these 20 episodes ends 1.3e-3 mm off; the cpu at 3e-12 mm); the orientation likewise
    // within ~1e-4 degrees.
    for (path, tol) in [
        ("all.mean_error", 1e-5),
        ("all.final_error", 1e-6),
        ("all.success_rate", 0.0),
        ("holdable.success_rate", 0.0),
        ("unholdable_count", 0.0),
        ("pose.all.final_position_error_mm", 5e-3),
        ("pose.all.final_position_error_mm_max", 5e-3),
        ("pose.all.final_orientation_error_deg", 1e-3),
        ("pose.all.final_orientation_error_deg_max", 1e-3),
        ("pose.all.success_rate", 0.0),
        ("pose.holdable.success_rate", 0.0),
        ("pose.all.final_min_tension_n", 1e-2),
        ("infeasible_step_fraction", 1e-3),
    ] {
        let (x, y) = (num(&g, path), num(&c, path));
        assert!((x - y).abs() <= tol, "{path}: gpu {x} vs cpu {y}");
    }
    println!(
        "eval, 20 episodes of IPAnema 2 under the PD: mean error gpu {:.6e} cpu {:.6e} m; final pose error gpu {:.3e} mm {:.3e} deg, cpu {:.3e} mm {:.3e} deg; infeasible fraction gpu {} cpu {}",
        num(&g, "all.mean_error"),
        num(&c, "all.mean_error"),
        num(&g, "pose.all.final_position_error_mm"),
        num(&g, "pose.all.final_orientation_error_deg"),
        num(&c, "pose.all.final_position_error_mm"),
        num(&c, "pose.all.final_orientation_error_deg"),
        num(&g, "infeasible_step_fraction"),
        num(&c, "infeasible_step_fraction")
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Member offsets and size of a WGSL struct (naga's layouter, as wgpu lays it out).
fn wgsl_struct(src: &str, name: &str) -> (Vec<(String, u32)>, u32) {
    use wgpu::naga;
    let m = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("platform.wgsl does not parse:\n{}", e.emit_to_string(src)));
    let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all());
    v.validate(&m).unwrap_or_else(|e| panic!("platform.wgsl does not validate:\n{}", e.emit_to_string(src)));
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(m.to_ctx()).unwrap();
    for (_, ty) in m.types.iter() {
        if ty.name.as_deref() == Some(name) {
            if let naga::TypeInner::Struct { members, span } = &ty.inner {
                return (members.iter().map(|mb| (mb.name.clone().unwrap_or_default(), mb.offset)).collect(), *span);
            }
        }
    }
    panic!("no struct {name}");
}

#[test]
fn the_rust_structs_are_the_kernels_layout() {
    use cspr::env::gpu_platform::{program, GpuPlatformParams, GpuPlatformRow};
    use std::mem::{offset_of, size_of};
    let src = program();
    let (members, span) = wgsl_struct(&src, "PlatformParams");
    assert_eq!(span as usize, size_of::<GpuPlatformParams>());
    for (name, off) in [
        ("anchors", offset_of!(GpuPlatformParams, anchors)),
        ("attach", offset_of!(GpuPlatformParams, attach)),
        ("t_lo", offset_of!(GpuPlatformParams, t_lo)),
        ("t_hi", offset_of!(GpuPlatformParams, t_hi)),
        ("ea", offset_of!(GpuPlatformParams, ea)),
        ("damping", offset_of!(GpuPlatformParams, damping)),
        ("inertia", offset_of!(GpuPlatformParams, inertia)),
        ("inertia_inv", offset_of!(GpuPlatformParams, inertia_inv)),
        ("gravity", offset_of!(GpuPlatformParams, gravity)),
        ("walls_lo", offset_of!(GpuPlatformParams, walls_lo)),
        ("walls_hi", offset_of!(GpuPlatformParams, walls_hi)),
        ("walls_centre", offset_of!(GpuPlatformParams, walls_centre)),
        ("k", offset_of!(GpuPlatformParams, k)),
        ("mass", offset_of!(GpuPlatformParams, mass)),
        ("h", offset_of!(GpuPlatformParams, h)),
        ("sixth_h", offset_of!(GpuPlatformParams, sixth_h)),
        ("act_kp", offset_of!(GpuPlatformParams, act_kp)),
        ("ctrl_kp", offset_of!(GpuPlatformParams, ctrl_kp)),
        ("angle_weight", offset_of!(GpuPlatformParams, angle_weight)),
        ("speed_max", offset_of!(GpuPlatformParams, speed_max)),
        ("n", offset_of!(GpuPlatformParams, n)),
        ("episode_steps", offset_of!(GpuPlatformParams, episode_steps)),
    ] {
        let w = members.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("PlatformParams.{name} missing"));
        assert_eq!(w.1 as usize, off, "PlatformParams.{name}");
    }
    let (members, span) = wgsl_struct(&src, "PlatformRow");
    assert_eq!(span as usize, size_of::<GpuPlatformRow>());
    for (name, off) in [
        ("p", offset_of!(GpuPlatformRow, p)),
        ("q", offset_of!(GpuPlatformRow, q)),
        ("v", offset_of!(GpuPlatformRow, v)),
        ("w", offset_of!(GpuPlatformRow, w)),
        ("target_p", offset_of!(GpuPlatformRow, target_p)),
        ("target_q", offset_of!(GpuPlatformRow, target_q)),
        ("start_p", offset_of!(GpuPlatformRow, start_p)),
        ("t_prev", offset_of!(GpuPlatformRow, t_prev)),
        ("l0", offset_of!(GpuPlatformRow, l0)),
        ("l0_rate", offset_of!(GpuPlatformRow, l0_rate)),
        ("info", offset_of!(GpuPlatformRow, info)),
        ("out", offset_of!(GpuPlatformRow, out)),
    ] {
        let w = members.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("PlatformRow.{name} missing"));
        assert_eq!(w.1 as usize, off, "PlatformRow.{name}");
    }
}

/// Every `pub fn` of the reference that a step runs has its WGSL twin by name (or the one named
/// here); the rest are the host's (resets, draws, the observation, reports). No GPU needed.
#[test]
fn wgsl_mirrors_the_reference_name_for_name() {
    let src = cspr::env::gpu_platform::program();
    let module = wgpu::naga::front::wgsl::parse_str(&src).unwrap_or_else(|e| panic!("{}", e.emit_to_string(&src)));
    let mut have: Vec<String> = module.functions.iter().filter_map(|(_, f)| f.name.clone()).collect();
    have.extend(module.entry_points.iter().map(|e| e.name.clone()));
    // Rust name -> WGSL name where they differ (the WGSL returns what several Rust functions do).
    let renamed = [("attachments_world", "cable_units"), ("wrench_columns", "cable_units"), ("active_rows", "wrench_row"), ("wrench_for", "with_wrench"), ("cable_wrench", "cable_wrench_rot"), ("allocate_wrench", "with_wrench"), ("accelerations", "derivative"), ("orientation_error", "scaled_axis"), ("compensating_tensions", "action_tensions"), ("tensions", "action_tensions"), ("step", "platform_step_main"), ("step_tensions", "platform_step_main"), ("advance", "platform_step_main"), ("substep", "elastic_substep"), ("pd_tensions_ctrl", "pd_tensions"), ("derivative_at", "derivative"), ("allocate_wrench_at", "with_wrench"), ("lengths_and_rates_at", "lengths_and_rates"), ("tensions_at", "elastic_tensions"), ("pose_cables", "cable_units")];
    let host_only = [
        "from_config", "wrench_rows", "t_half", "at_rest", "orientation", "holdable", "energy", "angular_momentum", "orientation_for", "target_orientation", "start_orientation", "holdable_target",
        "theta", "pose_error", "obs_dim", "observation", "acting_tensions", "start_state", "sample_pair", "point_mass", "reset_state", "quat", "pose_report", "length_for_tension", "winches_at_rest", "decode_observation", "cable_units_reference",
    ];
    let mut missing = vec![];
    for (file, text) in [
        ("mod.rs", include_str!("../src/env/platform/mod.rs")),
        ("pose.rs", include_str!("../src/env/platform/pose.rs")),
        ("elastic.rs", include_str!("../src/env/platform/elastic.rs")),
    ] {
        for f in text.lines().filter_map(|l| l.trim_start().strip_prefix("pub fn ")).map(|r| r.split(['(', '<']).next().unwrap_or("")) {
            let want = renamed.iter().find(|(r, _)| *r == f).map_or(f, |(_, w)| *w);
            if !host_only.contains(&f) && !have.iter().any(|h| h == want) {
                missing.push(format!("{file}: {f}"));
            }
        }
    }
    assert!(missing.is_empty(), "functions of env/platform without a WGSL twin: {missing:?}");
}
