//! `cspr rollout`: one episode from a given start, one CSV row per step.
use super::{BackendArg, ConfigArgs, Controller, IntegratorArg};
use crate::config::{Backend, ConfigError};
use crate::policy::Policy;
use crate::rollout::{self, Drive};
use anyhow::{bail, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub(super) struct Args {
    #[command(flatten)]
    cfg: ConfigArgs,
    #[arg(long, value_parser = parse_point)]
    start: Point,
    #[arg(long, value_parser = parse_point)]
    target: Point,
    #[arg(long)]
    steps: u32,
    /// CSV of tensions in newtons, one row `t1,t2` per step.
    #[arg(long, group = "input")]
    tensions: Option<PathBuf>,
    /// CSV of normalized actions in [-1, 1], one row per step.
    #[arg(long, group = "input")]
    actions: Option<PathBuf>,
    #[arg(long, group = "input")]
    policy: Option<PathBuf>,
    #[arg(long, value_enum, group = "input")]
    controller: Option<Controller>,
    #[arg(long, value_enum)]
    backend: Option<BackendArg>,
    #[arg(long, value_enum)]
    integrator: Option<IntegratorArg>,
    #[arg(long)]
    dt: Option<f64>,
    #[arg(long)]
    out: PathBuf,
}

/// A point of 2 or 3 coordinates (one clap value, not a list of values).
#[derive(Clone, Debug)]
struct Point(Vec<f64>);

/// `X,Y` (a planar robot) or `X,Y,Z` (a spatial one; the robot's dimension is checked later).
fn parse_point(s: &str) -> Result<Point, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if !(parts.len() == 2 || parts.len() == 3) {
        return Err(format!("expected X,Y or X,Y,Z, got `{s}`"));
    }
    let mut v = Vec::with_capacity(parts.len());
    for p in &parts {
        let x: f64 = p.trim().parse().map_err(|_| format!("`{p}` is not a number"))?;
        v.push(x);
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("`{s}` is not finite"));
    }
    Ok(Point(v))
}

pub(super) fn run(a: Args) -> Result<()> {
    let device = candle_core::Device::Cpu;
    let policy = a.policy.as_deref().map(|p| Policy::load(p, &device)).transpose()?;
    let mut cfg = a.cfg.for_policy(policy.as_ref())?;
    if let Some(i) = a.integrator {
        cfg.task.integrator = i.into();
    }
    if let Some(dt) = a.dt {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ConfigError::new("--dt", format!("must be a positive number, got {dt}")).into());
        }
        cfg.task.dt = dt;
    }
    let drive = match (&a.tensions, &a.actions, &policy, a.controller) {
        (Some(p), _, _, _) => Drive::Tensions(rollout::read_rows_csv(p, a.steps, rollout::input_width(&cfg, true))?),
        (_, Some(p), _, _) => Drive::Actions(rollout::read_rows_csv(p, a.steps, rollout::input_width(&cfg, false))?),
        (_, _, Some(p), _) => Drive::Policy { actor: &p.actor, device: &device },
        (_, _, _, Some(Controller::Pd)) => Drive::Pd(&cfg.control),
        _ => bail!("rollout needs one of --tensions, --actions, --policy, --controller"),
    };
    let backend = a.backend.map(Backend::from).unwrap_or(cfg.train.backend);
    let rows = rollout::rollout(&cfg, backend, &a.start.0, &a.target.0, a.steps, &drive)?;
    rollout::write_csv(&rows, cfg.robot.dim(), &a.out)
}
