//! `metrics.csv`: one row per log interval, appended and flushed as the run goes.
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

/// One log row. Timing columns (`wall_s`, `*_per_s`, `time_*`) vary between machines and runs;
/// every other column is a pure function of the config and seed. Reading, only `env_steps`,
/// `updates`, `wall_s` and `reward_mean` must be there: a peer's log with fewer columns (SB3's, by
/// scripts/sb3-peer.py) is read with the others empty or zero.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct MetricsRow {
    pub env_steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    #[serde(default)]
    pub env_steps_per_s: f64,
    #[serde(default)]
    pub updates_per_s: f64,
    /// Mean reward per env step over the interval.
    pub reward_mean: f64,
    /// Mean undiscounted return of the episodes that ended in the interval (empty if none).
    #[serde(default)]
    pub episode_return: Option<f64>,
    /// Mean distance to the target over the interval's training steps (m).
    #[serde(default)]
    pub train_error: f64,
    #[serde(default)]
    pub critic_loss: Option<f64>,
    #[serde(default)]
    pub actor_loss: Option<f64>,
    #[serde(default)]
    pub alpha: Option<f64>,
    /// -E[log pi(a|s)] of the latest update's batch.
    #[serde(default)]
    pub entropy: Option<f64>,
    #[serde(default)]
    pub q_mean: Option<f64>,
    #[serde(default)]
    pub eval_mean_error: Option<f64>,
    #[serde(default)]
    pub eval_final_error: Option<f64>,
    #[serde(default)]
    pub eval_success: Option<f64>,
    /// Final error and success of the latest evaluation on the holdable targets.
    #[serde(default)]
    pub eval_holdable_final_error: Option<f64>,
    #[serde(default)]
    pub eval_holdable_success: Option<f64>,
    /// Latest score on the selection set (holdable final error + mean error, m; lower is better).
    #[serde(default)]
    pub select_score: Option<f64>,
    /// Env steps of the policy kept as the best so far.
    #[serde(default)]
    pub best_env_steps: Option<u64>,
    /// Actions with a NaN in the interval (replaced by 0 in the env).
    #[serde(default)]
    pub invalid_actions: u64,
    /// Seconds in each stage since the start of the run.
    #[serde(default)]
    pub time_env_s: f64,
    #[serde(default)]
    pub time_transfer_s: f64,
    #[serde(default)]
    pub time_actor_s: f64,
    #[serde(default)]
    pub time_update_s: f64,
    #[serde(default)]
    pub time_eval_s: f64,
    #[serde(default)]
    pub time_checkpoint_s: f64,
    /// Norm of the last update's gradient before clipping (`apg`; empty for SAC).
    #[serde(default)]
    pub grad_norm: Option<f64>,
}

/// The distinct evaluations in a run's log, `(env steps, final error m)` in order. A row carries
/// the latest evaluation until the next one, so an evaluation is the first row at which
/// `eval_final_error` or the cumulative `time_eval_s` changes.
pub fn evaluations(rows: &[MetricsRow]) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut prev: Option<(f64, f64)> = None;
    for r in rows {
        let Some(e) = r.eval_final_error.filter(|e| e.is_finite()) else { continue };
        if prev != Some((e, r.time_eval_s)) {
            out.push((r.env_steps as f64, e));
            prev = Some((e, r.time_eval_s));
        }
    }
    out
}

pub struct MetricsLog {
    path: PathBuf,
    writer: csv::Writer<File>,
}

impl MetricsLog {
    /// Open for appending; with `keep_up_to`, rows past that many env steps (written after the
    /// checkpoint being resumed) are dropped first, atomically.
    pub fn open(path: &Path, keep_up_to: Option<u64>) -> Result<Self> {
        if let Some(limit) = keep_up_to {
            let rows = if path.exists() { read_metrics(path)? } else { vec![] };
            let mut w = csv::Writer::from_writer(vec![]);
            for r in rows.iter().filter(|r| r.env_steps <= limit) {
                w.serialize(r)?;
            }
            let bytes = w.into_inner().context("metrics buffer")?;
            crate::io::write_atomic(path, &bytes)?;
        }
        let header = std::fs::metadata(path).map(|m| m.len() == 0).unwrap_or(true);
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .truncate(false)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let writer = csv::WriterBuilder::new().has_headers(header).from_writer(file);
        Ok(Self { path: path.to_path_buf(), writer })
    }

    pub fn write(&mut self, row: &MetricsRow) -> Result<()> {
        self.writer.serialize(row).with_context(|| format!("cannot write {}", self.path.display()))?;
        self.writer.flush().with_context(|| format!("cannot flush {}", self.path.display()))?;
        Ok(())
    }
}

pub fn read_metrics(path: &Path) -> Result<Vec<MetricsRow>> {
    let mut r = csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let recs: Vec<csv::Result<MetricsRow>> = r.deserialize().collect();
    let last = recs.len().saturating_sub(1);
    let mut rows = vec![];
    for (i, rec) in recs.into_iter().enumerate() {
        match rec {
            Ok(row) => rows.push(row),
            // A last row cut short by a crash ends the file.
            Err(_) if i == last => break,
            Err(e) => return Err(e).with_context(|| format!("{}: data row {} is not a metrics row", path.display(), i + 1)),
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(env_steps: u64, eval: Option<f64>, time_eval_s: f64) -> MetricsRow {
        MetricsRow { env_steps, eval_final_error: eval, time_eval_s, ..Default::default() }
    }

    #[test]
    fn an_evaluation_carried_over_rows_counts_once_at_its_first_row() {
        let rows = [
            row(4000, None, 0.0),
            row(8000, Some(0.5), 1.0),
            row(12000, Some(0.5), 1.0),
            row(16000, Some(0.3), 2.0),
            row(20000, Some(0.3), 2.0),
            // The same error again, but a new evaluation (its time adds up).
            row(24000, Some(0.3), 3.0),
            row(28000, Some(f64::NAN), 4.0),
        ];
        assert_eq!(evaluations(&rows), vec![(8000.0, 0.5), (16000.0, 0.3), (24000.0, 0.3)]);
    }
}
