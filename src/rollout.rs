//! One episode from a given start toward a given target, driven by open-loop tensions or
//! actions, a policy or the PD controller (`cspr rollout`): one row per step.
use crate::config::{Backend, Config, ConfigError, ControlConfig, Workspace};
use crate::env::dynamics::{self, Params, V2};
use crate::env::robot::{self, Robot, V3};
use crate::env::{self, Input};
use crate::eval::policy_actions;
use crate::sac::Actor;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use std::path::Path;

/// What chooses the tensions of a rollout.
pub enum Drive<'a> {
    /// Tensions in newtons, `[steps * m]`.
    Tensions(Vec<f32>),
    /// Normalized actions in [-1, 1], `[steps * act_dim]`.
    Actions(Vec<f32>),
    /// The deterministic policy.
    Policy { actor: &'a Actor, device: &'a Device },
    /// The computed-tension PD controller.
    Pd(&'a ControlConfig),
}

/// One step of a rollout (after the step).
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutRow {
    pub step: usize,
    pub time: f64,
    /// Position, velocity, acceleration (z = 0 for a planar robot).
    pub p: V3,
    pub v: V3,
    pub a: V3,
    /// One per cable.
    pub tension: Vec<f32>,
    pub error: f32,
    pub reward: f32,
    /// The step ended the episode (a termination, or the last step allowed).
    pub done: bool,
    /// A path (`task.reference` != point): the reference's position and velocity at the row's
    /// time (from the observation, f32).
    pub reference: Option<(V3, V3)>,
    /// A rigid platform: its orientation, body angular velocity and orientation error.
    pub pose: Option<PoseColumns>,
}

/// A rigid platform's columns of a row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseColumns {
    /// Unit quaternion (w, x, y, z), body to world.
    pub q: [f64; 4],
    /// Angular velocity in the body frame (rad/s).
    pub w: V3,
    /// The geodesic angle to the target orientation (degrees).
    pub angle_error_deg: f64,
}

/// Errors (naming `what`, exit code 2) unless `p` lies where an episode can be: inside the walls,
/// or the box of the terminating workspaces.
pub fn check_position(p: &[f64], cfg: &Config, what: &str) -> Result<(), ConfigError> {
    let d = cfg.robot.dim();
    if p.len() != d {
        return Err(ConfigError::new(what, format!("{p:?} has {} coordinates, the robot's points {d}", p.len())));
    }
    let (b, name) = match cfg.task.workspace {
        Workspace::Walls | Workspace::Terminate => (cfg.task.walls, "task.walls"),
        Workspace::Free => (cfg.task.free_box, "task.free_box"),
    };
    let out = if d == 2 {
        dynamics::outside(V2::new(p[0], p[1]), &b)
    } else {
        robot::outside(V3::new(p[0], p[1], p[2]), &robot::Box3::from_config(&b), 3)
    };
    if out {
        let z = b.z.map(|z| format!(", z in {z:?}")).unwrap_or_default();
        return Err(ConfigError::new(what, format!("{:?} lies outside the workspace ({name}: x in {:?}, y in {:?}{z})", p, b.x, b.y)));
    }
    Ok(())
}

/// Runs one episode of at most `steps` steps on a one-environment `backend` env; stops early
/// when the episode terminates. The last row is the final state of the episode (never an
/// auto-reset one).
pub fn rollout(cfg: &Config, backend: Backend, start: &[f64], target: &[f64], steps: u32, drive: &Drive<'_>) -> Result<Vec<RolloutRow>> {
    if steps == 0 {
        return Err(ConfigError::new("--steps", "must be at least 1").into());
    }
    check_position(start, cfg, "--start")?;
    check_position(target, cfg, "--target")?;
    let (m, act_dim) = (cfg.robot.cables(), input_width(cfg, false));
    let open_loop_rows = match drive {
        Drive::Tensions(v) => Some(v.len() / m),
        Drive::Actions(v) => Some(v.len() / act_dim),
        _ => None,
    };
    if let Some(rows) = open_loop_rows {
        if rows < steps as usize {
            bail!("the input has {rows} rows, --steps asks for {steps}");
        }
    }
    let mut cfg = cfg.clone();
    // One episode: no truncation inside the rollout.
    cfg.task.episode_steps = cfg.task.episode_steps.max(steps.saturating_add(1));
    let planar2 = cfg.robot.is_planar_two_cable();
    let prm = Params::from_config(&cfg);
    let track = cfg.task.reference != crate::config::PathKind::Point;
    // A path runs on the general robot's env (`make_env`), the paper's robot included.
    let platform = if cfg.robot.is_platform() { Some(crate::env::platform::Platform::from_config(&cfg)?) } else { None };
    let rob = if (planar2 && !track) || platform.is_some() { None } else { Some(Robot::from_config(&cfg)?) };
    let mut env = env::make_env(&cfg, backend, 1)?;
    env.set_record_tension(true);
    let od = env.obs_dim();
    let lift = |p: &[f64]| [p[0], p[1], p.get(2).copied().unwrap_or(0.0)];
    let mut obs = env.reset_to3(&[lift(start)], &[lift(target)])?;
    let mut rows = Vec::with_capacity(steps as usize);
    for k in 0..steps as usize {
        let out = match drive {
            Drive::Tensions(v) => env.step(Input::Tensions(&v[k * m..(k + 1) * m]))?,
            Drive::Actions(v) => env.step(Input::Actions(&v[k * act_dim..(k + 1) * act_dim]))?,
            Drive::Policy { actor, device } => {
                let a = policy_actions(actor, device, &obs).context("policy inference")?;
                env.step(Input::Actions(&a))?
            }
            Drive::Pd(ctrl) => env.step_pd(ctrl)?,
        };
        let done = out.done(0);
        // At the end of an episode the env has reset already: its final state is final_obs.
        let o = if done { &out.final_obs[..od] } else { &out.obs[..od] };
        let o: Vec<f64> = o.iter().map(|&x| x as f64).collect();
        let mut pose = None;
        let (p, v, a) = match (&rob, &platform) {
            (_, Some(r)) => {
                let o = crate::env::platform::pose::decode_observation(&o, r);
                let c = o.q.quaternion();
                let angle = crate::env::platform::pose::angle_between(&o.q, &o.target_q).to_degrees();
                pose = Some(PoseColumns { q: [c.w, c.i, c.j, c.k], w: o.w, angle_error_deg: angle });
                (o.p, o.v, o.a)
            }
            (None, None) => {
                let (p, v, a) = dynamics::decode_observation(&o, &prm);
                let z = |u: V2| V3::new(u.x, u.y, 0.0);
                (z(p), z(v), z(a))
            }
            (Some(r), None) => robot::decode_observation(&o, r),
        };
        let d = cfg.robot.dim();
        let part = |k: usize| V3::from_fn(|i, _| if i < d { o[k * d + i] } else { 0.0 });
        let reference = track.then(|| (part(3), part(4)));
        rows.push(RolloutRow {
            step: k + 1,
            time: (k + 1) as f64 * cfg.task.dt,
            p,
            v,
            a,
            tension: out.tension[..m].to_vec(),
            error: out.error[0],
            reward: out.reward[0],
            done,
            reference,
            pose,
        });
        obs = out.obs.clone();
        if done {
            break;
        }
    }
    Ok(rows)
}

/// Floats per row of an open-loop input: m tensions, or the action's width.
pub fn input_width(cfg: &Config, tensions: bool) -> usize {
    match (tensions, cfg.task.action) {
        (false, crate::config::ActionMode::PdAccelResidual) => cfg.robot.dim(),
        _ => cfg.robot.cables(),
    }
}

/// The rows as CSV, columns per dimension and cable: `step,time,x,y[,z],vx,vy[,vz],ax,ay[,az],
/// t1,..,tm,error,reward` (the paper's robot: `step,time,x,y,vx,vy,ax,ay,t1,t2,error,reward`);
/// a path adds `ref_x,ref_y[,ref_z],ref_vx,ref_vy[,ref_vz]` before `error`; a rigid platform
/// adds `theta,wz,angle_error_deg` (planar) or `qw,qx,qy,qz,wx,wy,wz,angle_error_deg` after the
/// accelerations.
pub fn write_csv(rows: &[RolloutRow], dim: usize, path: &Path) -> Result<()> {
    let axes = &["x", "y", "z"][..dim];
    let m = rows.first().map_or(0, |r| r.tension.len());
    let mut cols: Vec<String> = vec!["step".into(), "time".into()];
    for prefix in ["", "v", "a"] {
        cols.extend(axes.iter().map(|a| format!("{prefix}{a}")));
    }
    let pose = rows.first().is_some_and(|r| r.pose.is_some());
    if pose {
        let names: &[&str] = if dim == 2 { &["theta", "wz", "angle_error_deg"] } else { &["qw", "qx", "qy", "qz", "wx", "wy", "wz", "angle_error_deg"] };
        cols.extend(names.iter().map(|s| s.to_string()));
    }
    cols.extend((1..=m).map(|j| format!("t{j}")));
    let track = rows.first().is_some_and(|r| r.reference.is_some());
    if track {
        for prefix in ["ref_", "ref_v"] {
            cols.extend(axes.iter().map(|a| format!("{prefix}{a}")));
        }
    }
    cols.extend(["error".into(), "reward".into()]);
    let mut text = cols.join(",") + "\n";
    for r in rows {
        text.push_str(&format!("{},{:.6}", r.step, r.time));
        for vec in [r.p, r.v, r.a] {
            for k in 0..dim {
                text.push_str(&format!(",{:.9}", vec[k]));
            }
        }
        if let Some(c) = r.pose {
            let vals: Vec<f64> = if dim == 2 {
                vec![2.0 * c.q[3].atan2(c.q[0]), c.w.z, c.angle_error_deg]
            } else {
                vec![c.q[0], c.q[1], c.q[2], c.q[3], c.w.x, c.w.y, c.w.z, c.angle_error_deg]
            };
            for x in vals {
                text.push_str(&format!(",{x:.9}"));
            }
        }
        for t in &r.tension {
            text.push_str(&format!(",{t:.6}"));
        }
        if let Some((p, v)) = r.reference {
            for vec in [p, v] {
                for k in 0..dim {
                    text.push_str(&format!(",{:.9}", vec[k]));
                }
            }
        }
        text.push_str(&format!(",{:.9},{:.9}\n", r.error, r.reward));
    }
    crate::io::write_atomic(path, text.as_bytes())
}

/// A CSV of `width` numbers per row (`a,b`; a header line allowed first), at least `steps` rows:
/// the first `steps` rows, flattened.
pub fn read_rows_csv(path: &Path, steps: u32, width: usize) -> Result<Vec<f32>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut v = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(|c| c.trim()).collect();
        let parsed: Option<Vec<f32>> = cols.iter().map(|c| c.parse::<f32>().ok()).collect();
        match parsed {
            Some(p) if p.len() == width => v.extend(p),
            None if v.is_empty() && ln == 0 => continue,
            _ if width == 2 => bail!("{}:{}: expected two numbers `a,b`, got `{line}`", path.display(), ln + 1),
            _ => bail!("{}:{}: expected {width} numbers (one per column), got `{line}`", path.display(), ln + 1),
        }
    }
    let rows = v.len() / width;
    if rows < steps as usize {
        bail!("{} has {rows} rows, --steps asks for {steps}", path.display());
    }
    v.truncate(steps as usize * width);
    Ok(v)
}
