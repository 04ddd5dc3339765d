//! One episode from a given start toward a given target, driven by open-loop tensions or
//! actions, a policy or the PD controller (`cspr rollout`): one row per step.
use crate::config::{Backend, Config, ConfigError, ControlConfig, Workspace};
use crate::env::dynamics::{self, Params, V2};
use crate::env::{self, Input, ACT_DIM, OBS_DIM};
use crate::eval::policy_actions;
use crate::sac::Actor;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use std::path::Path;

/// What chooses the tensions of a rollout.
pub enum Drive<'a> {
    /// Tensions in newtons, `[steps * 2]`.
    Tensions(Vec<f32>),
    /// Normalized actions in [-1, 1], `[steps * 2]`.
    Actions(Vec<f32>),
    /// The deterministic policy.
    Policy { actor: &'a Actor, device: &'a Device },
    /// The computed-tension PD controller.
    Pd(&'a ControlConfig),
}

/// One step of a rollout (after the step).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutRow {
    pub step: usize,
    pub time: f64,
    pub p: V2,
    pub v: V2,
    pub a: V2,
    pub tension: [f32; 2],
    pub error: f32,
    pub reward: f32,
    /// The step ended the episode (a termination, or the last step allowed).
    pub done: bool,
}

/// Errors (naming `what`, exit code 2) unless `p` lies where an episode can be: inside the walls,
/// or the box of the terminating workspaces.
pub fn check_position(p: [f64; 2], cfg: &Config, what: &str) -> Result<(), ConfigError> {
    let (b, name) = match cfg.task.workspace {
        Workspace::Walls | Workspace::Terminate => (cfg.task.walls, "task.walls"),
        Workspace::Free => (cfg.task.free_box, "task.free_box"),
    };
    if dynamics::outside(V2::from(p), &b) {
        return Err(ConfigError::new(
            what,
            format!("{:?} lies outside the workspace ({name}: x in {:?}, y in {:?})", p, b.x, b.y),
        ));
    }
    Ok(())
}

/// Runs one episode of at most `steps` steps on a one-environment `backend` env; stops early
/// when the episode terminates. The last row is the final state of the episode (never an
/// auto-reset one).
pub fn rollout(cfg: &Config, backend: Backend, start: [f64; 2], target: [f64; 2], steps: u32, drive: &Drive<'_>) -> Result<Vec<RolloutRow>> {
    if steps == 0 {
        return Err(ConfigError::new("--steps", "must be at least 1").into());
    }
    if !cfg.robot.is_planar_two_cable() {
        let m = format!("cspr rollout runs the 2-cable planar robot only so far; this one has {} cables in {} dimensions", cfg.robot.cables(), cfg.robot.dim());
        return Err(ConfigError::new("robot.anchors", m).into());
    }
    check_position(start, cfg, "--start")?;
    check_position(target, cfg, "--target")?;
    let open_loop_rows = match drive {
        Drive::Tensions(v) | Drive::Actions(v) => Some(v.len() / ACT_DIM),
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
    let prm = Params::from_config(&cfg);
    let mut env = env::make_env(&cfg, backend, 1)?;
    env.set_record_tension(true);
    let mut obs = env.reset_to(&[start], &[target])?;
    let mut rows = Vec::with_capacity(steps as usize);
    for k in 0..steps as usize {
        let out = match drive {
            Drive::Tensions(v) => env.step(Input::Tensions(&v[k * ACT_DIM..(k + 1) * ACT_DIM]))?,
            Drive::Actions(v) => env.step(Input::Actions(&v[k * ACT_DIM..(k + 1) * ACT_DIM]))?,
            Drive::Policy { actor, device } => {
                let a = policy_actions(actor, device, &obs).context("policy inference")?;
                env.step(Input::Actions(&a))?
            }
            Drive::Pd(ctrl) => env.step_pd(ctrl)?,
        };
        let done = out.done(0);
        // At the end of an episode the env has reset already: its final state is final_obs.
        let o = if done { &out.final_obs[..OBS_DIM] } else { &out.obs[..OBS_DIM] };
        let o: Vec<f64> = o.iter().map(|&x| x as f64).collect();
        let (p, v, a) = dynamics::decode_observation(&o, &prm);
        rows.push(RolloutRow {
            step: k + 1,
            time: (k + 1) as f64 * cfg.task.dt,
            p,
            v,
            a,
            tension: [out.tension[0], out.tension[1]],
            error: out.error[0],
            reward: out.reward[0],
            done,
        });
        obs = out.obs.clone();
        if done {
            break;
        }
    }
    Ok(rows)
}

/// The rows as CSV: `step,time,x,y,vx,vy,ax,ay,t1,t2,error,reward`.
pub fn write_csv(rows: &[RolloutRow], path: &Path) -> Result<()> {
    let mut text = String::from("step,time,x,y,vx,vy,ax,ay,t1,t2,error,reward\n");
    for r in rows {
        text.push_str(&format!(
            "{},{:.6},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.6},{:.6},{:.9},{:.9}\n",
            r.step, r.time, r.p.x, r.p.y, r.v.x, r.v.y, r.a.x, r.a.y, r.tension[0], r.tension[1], r.error, r.reward
        ));
    }
    crate::io::write_atomic(path, text.as_bytes())
}

/// A CSV of two numbers per row (`a,b`; a header line allowed first), at least `steps` rows:
/// the first `steps` rows, flattened.
pub fn read_pairs_csv(path: &Path, steps: u32) -> Result<Vec<f32>> {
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
            Some(p) if p.len() == 2 => v.extend(p),
            None if v.is_empty() && ln == 0 => continue,
            _ => bail!("{}:{}: expected two numbers `a,b`, got `{line}`", path.display(), ln + 1),
        }
    }
    let rows = v.len() / 2;
    if rows < steps as usize {
        bail!("{} has {rows} rows, --steps asks for {steps}", path.display());
    }
    v.truncate(steps as usize * 2);
    Ok(v)
}
