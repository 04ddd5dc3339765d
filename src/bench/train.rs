//! `cspr bench train`: the scaling study. Batch-size scaling is about wall time to a quality
//! threshold, not updates per second: every cell of a grid of config overrides (envs, batch,
//! updates per step, ...) is a short training run, cut at a wall-time budget, that stops at the
//! first evaluation reaching the threshold (final error on the holdable targets and success on
//! them, `train.stop_final_error` / `train.stop_success`). Per cell and seed: wall time to the
//! threshold (or none), final error, updates, env steps; JSON lines, a table, a plot.
use crate::config::{Config, ConfigError};
use crate::metrics::read_metrics;
use crate::plot::{band, figure, Band, Panel};
use crate::trainer::{AnyTrainer, NoProgress};
use anyhow::{Context, Result};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One axis of the grid: `key` (a config field) over `values` (TOML values as written).
#[derive(Debug, Clone)]
pub struct Axis {
    pub key: String,
    pub values: Vec<String>,
}

impl Axis {
    /// `key=v1,v2,...`.
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        let (k, v) = s.split_once('=').ok_or_else(|| ConfigError::new("--grid", format!("`{s}` is not key=v1,v2,...")))?;
        let values: Vec<String> = v.split(',').map(|x| x.trim().to_string()).filter(|x| !x.is_empty()).collect();
        if values.is_empty() {
            return Err(ConfigError::new("--grid", format!("`{s}` has no values")));
        }
        Ok(Axis { key: k.trim().to_string(), values })
    }
}

/// What the study runs.
#[derive(Debug, Clone)]
pub struct StudySpec {
    pub axes: Vec<Axis>,
    pub seeds: Vec<u64>,
    /// Final error on the holdable targets to reach (m), and the success on them.
    pub final_error: f64,
    pub success: f64,
    /// Wall-time budget of each run (s).
    pub max_wall_s: f64,
    /// Run directories go under this one (one per cell and seed).
    pub out: PathBuf,
    /// End each run at the first evaluation meeting the threshold (else: the whole budget).
    pub stop_at_threshold: bool,
}

/// One cell and seed.
#[derive(Debug, Clone, Serialize)]
pub struct StudyRow {
    pub cell: Vec<(String, String)>,
    pub seed: u64,
    /// Wall seconds to the first evaluation that met the threshold (None: not within the budget).
    pub time_to_threshold_s: Option<f64>,
    /// The same without the time spent evaluating.
    pub train_time_to_threshold_s: Option<f64>,
    pub env_steps_to_threshold: Option<u64>,
    pub updates_to_threshold: Option<u64>,
    /// The run's end: wall, env steps, updates, final evaluation of the exported policy.
    pub wall_s: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub final_error_holdable: f64,
    pub success_holdable: f64,
    pub mean_error: f64,
    pub dir: PathBuf,
}

/// Every combination of the axes' values, as `--set` overrides.
pub fn cells(axes: &[Axis]) -> Vec<Vec<(String, String)>> {
    let mut out = vec![vec![]];
    for a in axes {
        out = out
            .into_iter()
            .flat_map(|c: Vec<(String, String)>| {
                a.values.iter().map(move |v| {
                    let mut c = c.clone();
                    c.push((a.key.clone(), v.clone()));
                    c
                })
            })
            .collect();
    }
    out
}

fn cell_name(cell: &[(String, String)], seed: u64) -> String {
    let mut s: String = cell
        .iter()
        .map(|(k, v)| format!("{}={}", k.rsplit('.').next().unwrap_or(k), v.replace(['[', ']', ' ', ','], "_")))
        .collect::<Vec<_>>()
        .join("-");
    if s.is_empty() {
        s = "base".into();
    }
    format!("{s}-seed{seed}")
}

/// Runs the study on `base`; writes one JSON line per run to `out` (and study.jsonl in
/// `spec.out`). Rows whose run fails are reported and skipped.
pub fn run_study(base: &Config, group: &str, spec: &StudySpec, out: &mut dyn Write) -> Result<Vec<StudyRow>> {
    std::fs::create_dir_all(&spec.out).with_context(|| format!("cannot create {}", spec.out.display()))?;
    let mut rows = Vec::new();
    let mut lines = String::new();
    for cell in cells(&spec.axes) {
        let sets: Vec<String> = cell.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let mut cfg = base.with_overrides(&sets, "--grid")?;
        cfg.train.max_wall_s = spec.max_wall_s;
        cfg.train.stop_final_error = if spec.stop_at_threshold { spec.final_error } else { 0.0 };
        cfg.train.stop_success = spec.success;
        for &seed in &spec.seeds {
            cfg.train.seed = seed;
            let dir = spec.out.join(cell_name(&cell, seed));
            let row = run_cell(&cfg, group, &dir, &cell, seed, (spec.final_error, spec.success));
            match row {
                Ok(r) => {
                    let line = serde_json::to_string(&r)?;
                    writeln!(out, "{line}")?;
                    out.flush()?;
                    lines.push_str(&line);
                    lines.push('\n');
                    rows.push(r);
                }
                Err(e) => eprintln!("cell {} seed {seed} failed: {e:#}", sets.join(" ")),
            }
        }
    }
    crate::io::write_atomic(&spec.out.join("study.jsonl"), lines.as_bytes())?;
    Ok(rows)
}

fn run_cell(cfg: &Config, group: &str, dir: &Path, cell: &[(String, String)], seed: u64, (thr, ok): (f64, f64)) -> Result<StudyRow> {
    let mut t = AnyTrainer::create(cfg, dir, group)?;
    let s = t.run(&mut NoProgress)?;
    // The first logged evaluation that met the threshold (the trainer logs a row after each).
    let rows = read_metrics(&dir.join("metrics.csv"))?;
    let hit = rows.iter().find(|r| {
        matches!((r.eval_holdable_final_error, r.eval_holdable_success),
            (Some(f), Some(s)) if f <= thr && s >= ok)
    });
    Ok(StudyRow {
        cell: cell.to_vec(),
        seed,
        time_to_threshold_s: hit.map(|r| r.wall_s),
        train_time_to_threshold_s: hit.map(|r| r.wall_s - r.time_eval_s),
        env_steps_to_threshold: hit.map(|r| r.env_steps),
        updates_to_threshold: hit.map(|r| r.updates),
        wall_s: s.wall_s,
        env_steps: s.env_steps,
        updates: s.updates,
        final_error_holdable: s.eval.holdable.final_error,
        success_holdable: s.eval.holdable.success_rate,
        mean_error: s.eval.all.mean_error,
        dir: dir.to_path_buf(),
    })
}

/// The rows as a Markdown table (cells in order, seeds side by side as mean and range).
pub fn table(rows: &[StudyRow]) -> String {
    let mut s = String::from("| cell | seeds | time to threshold (s) | train time to threshold (s) | env steps | updates | final error, holdable (mm) | success, holdable |\n|---|---|---|---|---|---|---|---|\n");
    let mut keys: Vec<Vec<(String, String)>> = Vec::new();
    for r in rows {
        if !keys.contains(&r.cell) {
            keys.push(r.cell.clone());
        }
    }
    let stat = |v: Vec<f64>| -> String {
        if v.is_empty() {
            return "-".into();
        }
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        if v.len() == 1 { format!("{m:.0}") } else { format!("{m:.0} ({lo:.0}-{hi:.0})") }
    };
    for k in keys {
        let rs: Vec<&StudyRow> = rows.iter().filter(|r| r.cell == k).collect();
        let reached = rs.iter().filter(|r| r.time_to_threshold_s.is_some()).count();
        let name: Vec<String> = k.iter().map(|(a, b)| format!("{a}={b}")).collect();
        s.push_str(&format!(
            "| {} | {}/{} reached | {} | {} | {} | {} | {:.2} | {:.0}% |\n",
            name.join(", "),
            reached,
            rs.len(),
            stat(rs.iter().filter_map(|r| r.time_to_threshold_s).collect()),
            stat(rs.iter().filter_map(|r| r.train_time_to_threshold_s).collect()),
            stat(rs.iter().filter_map(|r| r.env_steps_to_threshold.map(|x| x as f64)).collect()),
            stat(rs.iter().filter_map(|r| r.updates_to_threshold.map(|x| x as f64)).collect()),
            rs.iter().map(|r| r.final_error_holdable).sum::<f64>() / rs.len() as f64 * 1e3,
            rs.iter().map(|r| r.success_holdable).sum::<f64>() / rs.len() as f64 * 100.0
        ));
    }
    s
}

/// The scaling study's figure: final error on the holdable targets against wall time, one curve
/// per cell (mean and spread over its seeds).
pub fn plot_study(rows: &[StudyRow], out: &Path) -> Result<()> {
    let mut cells: std::collections::BTreeMap<String, Vec<Vec<(f64, f64)>>> = Default::default();
    for r in rows {
        let name: Vec<String> = r.cell.iter().map(|(k, v)| format!("{}={v}", k.rsplit('.').next().unwrap_or(k))).collect();
        let curve: Vec<(f64, f64)> = read_metrics(&r.dir.join("metrics.csv"))?
            .iter()
            .filter_map(|m| m.eval_holdable_final_error.map(|e| (m.wall_s, e)))
            .collect();
        cells.entry(name.join(" ")).or_default().push(curve);
    }
    let bands: Vec<Band> = cells.iter().map(|(k, cs)| (k.clone(), cs.len(), band(&cs.iter().collect::<Vec<_>>()))).collect();
    figure(
        out,
        &[Panel {
            title: "Scaling study: quality against wall time".into(),
            xlabel: "wall time (s)".into(),
            ylabel: "final error, holdable targets (mm)".into(),
            bands,
            log_y: true,
            y_scale: 1e3,
        }],
    )
}
