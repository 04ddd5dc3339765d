//! Loading runs: a run directory's curves (metrics.csv, eval_steps.csv) and its group (run.json).
use crate::metrics::{read_metrics, MetricsRow};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// One run directory's curves.
pub struct RunCurves {
    pub dir: PathBuf,
    pub group: String,
    /// (env_steps, reward_mean)
    pub reward: Vec<(f64, f64)>,
    /// (time s, mean error m) of the final evaluation.
    pub eval_error: Vec<(f64, f64)>,
    /// (env steps, final error m) of each evaluation during training.
    pub evals: Vec<(f64, f64)>,
    /// `seed` in its run.json.
    pub seed: Option<u64>,
    /// The last row of metrics.csv (None: no rows).
    pub last: Option<MetricsRow>,
}

/// The group of a run: `group` in its run.json (`info`; the config's name), else its directory
/// name with a trailing `seed-N` stripped to the parent's name.
fn group_of(dir: &Path, info: Option<&serde_json::Value>) -> String {
    if let Some(g) = info.and_then(|v| v.get("group")).and_then(|g| g.as_str()) {
        return g.to_string();
    }
    let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    if name.starts_with("seed-") {
        if let Some(parent) = dir.parent().and_then(|p| p.file_name()) {
            return parent.to_string_lossy().to_string();
        }
    }
    name
}

pub fn load_run(dir: &Path) -> Result<RunCurves> {
    let metrics = dir.join("metrics.csv");
    if !metrics.exists() {
        bail!("{} is not a run directory (no metrics.csv)", dir.display());
    }
    let mut rows = read_metrics(&metrics)?;
    let reward = rows.iter().map(|r| (r.env_steps as f64, r.reward_mean)).collect();
    let evals = crate::metrics::evaluations(&rows);
    let mut eval_error = vec![];
    let steps = dir.join("eval_steps.csv");
    if steps.exists() {
        let mut rdr = csv::Reader::from_path(&steps).with_context(|| format!("cannot read {}", steps.display()))?;
        for rec in rdr.records() {
            let rec = rec.with_context(|| format!("malformed {}", steps.display()))?;
            let t: f64 = rec.get(1).unwrap_or("nan").parse().unwrap_or(f64::NAN);
            let e: f64 = rec.get(2).unwrap_or("nan").parse().unwrap_or(f64::NAN);
            if t.is_finite() && e.is_finite() {
                eval_error.push((t, e));
            }
        }
    }
    let info = std::fs::read_to_string(dir.join("run.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    Ok(RunCurves {
        dir: dir.to_path_buf(),
        group: group_of(dir, info.as_ref()),
        reward,
        eval_error,
        evals,
        seed: info.as_ref().and_then(|v| v.get("seed")).and_then(|s| s.as_u64()),
        last: rows.pop(),
    })
}
