//! The classical yardstick at its best: a grid search over the PD controller's gains (and the
//! quintic reference's duration) on a selection set of start/target pairs, apart from the
//! evaluation set the result is then reported on (`cspr tune-pd`).
//!
//! A point is kept only if it keeps the precision: success on the holdable targets (a rigid
//! platform's needs the orientation within its tolerance too) at least the
//! default gains', and a final error on them under `eval.success_threshold / 10` (1 mm). Among
//! those, the best is the one with the lowest mean error over the episode (getting there fast).
//!
//! Under `[randomize]` (`cspr tune-pd --perturb`: the robust tuned PD) no gain removes the sag of
//! a payload the model does not know, so the final-error bar is the default gains' own holdable
//! final error under the same perturbations ([`PrecisionBar::for_config`]).
use crate::config::{Backend, Config, ControlConfig, Reference};
use crate::eval::{self, Driver, EvalReport, EvalSet};
use anyhow::Result;
use serde::Serialize;

/// The grid: every omega_n x zeta, for the step reference and for the quintic reference at every
/// `reference_time`.
#[derive(Debug, Clone)]
pub struct PdGrid {
    pub omega_n: Vec<f64>,
    pub zeta: Vec<f64>,
    pub references: Vec<Reference>,
    pub reference_time: Vec<f64>,
}

impl PdGrid {
    /// The controller settings of the grid, `base` for everything else.
    pub fn points(&self, base: &ControlConfig) -> Vec<ControlConfig> {
        let mut out = Vec::new();
        for &reference in &self.references {
            let times: Vec<f64> = match reference {
                Reference::Step => vec![base.reference_time],
                Reference::Quintic => self.reference_time.clone(),
            };
            for &reference_time in &times {
                for &omega_n in &self.omega_n {
                    for &zeta in &self.zeta {
                        out.push(ControlConfig { omega_n, zeta, reference, reference_time });
                    }
                }
            }
        }
        out
    }
}

/// One grid point's result on the selection set.
#[derive(Debug, Clone, Serialize)]
pub struct PdPoint {
    pub reference: String,
    pub reference_time: f64,
    pub omega_n: f64,
    pub zeta: f64,
    /// Mean error over the episode, all pairs (m).
    pub mean_error: f64,
    pub final_error: f64,
    pub holdable_final_error: f64,
    pub holdable_success: f64,
    /// Mean |tension change| per step (N).
    pub tension_change: f64,
    pub at_limit_fraction: f64,
    /// Keeps the precision (module doc).
    pub kept: bool,
}

fn reference_name(r: Reference) -> String {
    format!("{r:?}").to_lowercase()
}

/// What a grid point must keep to be chosen (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PrecisionBar {
    /// Holdable success at least this.
    pub success: f64,
    /// Holdable final error under this (m); at most this when not `strict`.
    pub final_error: f64,
    pub strict: bool,
}

impl PrecisionBar {
    /// The bar of `cfg` from `baseline`, the default gains' report on the selection set.
    pub fn for_config(cfg: &Config, baseline: &EvalReport) -> Self {
        let success = holdable_success(baseline);
        match cfg.randomize {
            None => Self { success, final_error: cfg.eval.success_threshold / 10.0, strict: true },
            Some(_) => Self { success, final_error: baseline.holdable.final_error, strict: false },
        }
    }

    pub fn keeps(&self, r: &EvalReport) -> bool {
        let e = r.holdable.final_error;
        holdable_success(r) >= self.success && if self.strict { e < self.final_error } else { e <= self.final_error }
    }
}

/// Success on the holdable targets: a rigid platform's counts the orientation too (`pose`).
fn holdable_success(r: &EvalReport) -> f64 {
    r.pose.as_ref().map_or(r.holdable.success_rate, |p| p.holdable.success_rate)
}

/// Evaluates the controller `ctrl` on `set` (a fresh env of `backend`).
pub fn evaluate_pd(cfg: &Config, ctrl: &ControlConfig, set: &EvalSet, backend: Backend) -> Result<EvalReport> {
    let mut c = cfg.clone();
    c.control = ctrl.clone();
    let mut env = crate::env::make_env(&c, backend, set.len())?;
    eval::evaluate(&c, env.as_mut(), &Driver::Pd(ctrl), set)
}

/// Every point of `grid` on `set`, side by side on `threads` threads (each its own env); the
/// precision bar from `baseline` (the default gains' report on the same set).
pub fn sweep(cfg: &Config, grid: &PdGrid, set: &EvalSet, backend: Backend, threads: usize, baseline: &EvalReport) -> Result<Vec<PdPoint>> {
    let bar = PrecisionBar::for_config(cfg, baseline);
    use rayon::prelude::*;
    let points = grid.points(&cfg.control);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| anyhow::anyhow!("cannot start {threads} threads: {e}"))?;
    pool.install(|| {
        points
            .par_iter()
            .map(|ctrl| {
                let r = evaluate_pd(cfg, ctrl, set, backend)?;
                Ok(PdPoint {
                    reference: reference_name(ctrl.reference),
                    reference_time: ctrl.reference_time,
                    omega_n: ctrl.omega_n,
                    zeta: ctrl.zeta,
                    mean_error: r.all.mean_error,
                    final_error: r.all.final_error,
                    holdable_final_error: r.holdable.final_error,
                    holdable_success: holdable_success(&r),
                    tension_change: r.all.tension_change,
                    at_limit_fraction: r.all.at_limit_fraction,
                    kept: bar.keeps(&r),
                })
            })
            .collect()
    })
}

/// The kept point with the lowest mean error, per reference (step first), as controller settings.
pub fn best(points: &[PdPoint]) -> Vec<(ControlConfig, &PdPoint)> {
    let mut out = Vec::new();
    for (name, reference) in [("step", Reference::Step), ("quintic", Reference::Quintic)] {
        let b = points
            .iter()
            .filter(|p| p.kept && p.reference == name)
            .min_by(|a, b| a.mean_error.total_cmp(&b.mean_error));
        if let Some(p) = b {
            out.push((ControlConfig { omega_n: p.omega_n, zeta: p.zeta, reference, reference_time: p.reference_time }, p));
        }
    }
    out
}
