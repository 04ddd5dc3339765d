//! `cspr report`: figures and a summary of many runs (a seed sweep, the paper's experiments, an
//! array job's results copied together). Run directories are found under the given paths (any
//! directory holding `metrics.csv`), grouped by the group in their `run.json` (the config's name);
//! one that cannot be read is named on stderr and left out, and the rest are still drawn.
//!
//! What is drawn comes from a spec (`configs/report/paper.toml` for the paper's Fig. 4, 5 and 6):
//! each figure names its kind (`reward`: training reward against env steps, mean and spread over
//! the seeds of each group, smoothed over `smooth` log rows; `error`: the evaluation error against
//! time within the episode, mean over the evaluation set and spread over seeds) and its groups.
//! Without a spec: one reward and one error figure of every group. Each figure is written as PNG
//! and SVG; `summary.md` and `summary.json` hold every group's and every run's final numbers (the
//! final evaluation, and the mean final error of the evaluations over the last `tail_steps`), and
//! the training-reward curve statistics of `curve` (the spec's `[curves]`).
pub mod curve;

use curve::{curve_stats, tail_mean, CurveSpec, CurveStats};
use crate::plot::{band, figure, mean_std, Band, Panel};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What to draw (`--spec FILE`).
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ReportSpec {
    #[serde(default)]
    pub figure: Vec<FigureSpec>,
    /// Settings of the training-reward curve statistics in the summary.
    #[serde(default)]
    pub curves: CurveSpec,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FigureSpec {
    /// File name (without extension).
    pub name: String,
    pub kind: FigureKind,
    pub title: String,
    /// Groups drawn, in order (a missing one is reported and skipped).
    pub groups: Vec<String>,
    /// Moving average over this many log rows (reward figures; 1: none).
    #[serde(default = "one")]
    pub smooth: usize,
}

fn one() -> usize {
    1
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FigureKind {
    Reward,
    Error,
}

impl ReportSpec {
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        toml::from_str(&text).map_err(|e| crate::config::ConfigError::new(path.display().to_string(), e.to_string()).into())
    }
}

/// One run as the report reads it.
#[derive(Debug, Clone, Serialize)]
pub struct RunResult {
    pub dir: PathBuf,
    pub group: String,
    pub seed: Option<u64>,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    /// The final evaluation (eval.json): all pairs and the holdable targets (m, fraction).
    pub final_error: f64,
    pub final_error_median: f64,
    pub mean_error: f64,
    pub success: f64,
    pub holdable_final_error: f64,
    pub holdable_success: f64,
    /// Mean final error (m) of the evaluations within the run's last `CurveSpec::tail_steps`
    /// env steps, the final evaluation included.
    pub tail_final_error: f64,
    /// Statistics of the training-reward curve (None: no rows).
    pub curve: Option<CurveStats>,
    /// What made the run (its run.json); every field None for a run written before provenance.
    pub provenance: RunProvenance,
    /// Training reward per log row: (env steps, mean reward per step).
    #[serde(skip)]
    pub reward: Vec<(f64, f64)>,
    /// The final evaluation's mean error at every step: (time s, m).
    #[serde(skip)]
    pub error: Vec<(f64, f64)>,
}

/// The provenance columns of a run as the summary shows them, from its run.json: the process
/// that created it (`provenance`), what ended it from the last record (a resume's, if any).
/// Fields a record lacks or holds as null (a backfilled run) are None.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct RunProvenance {
    pub source: Option<String>,
    pub cspr_version: Option<String>,
    pub git_commit: Option<String>,
    pub git_dirty: Option<bool>,
    pub cpu_model: Option<String>,
    pub matmul_requested: Option<String>,
    pub matmul_ran: Option<String>,
    pub threads: Option<u64>,
    pub env_backend: Option<String>,
    pub adapter: Option<String>,
    pub learner_device: Option<String>,
    pub started_utc: Option<String>,
    pub ended_utc: Option<String>,
    pub stopped_by: Option<String>,
    /// Processes that continued the run (`resumes`).
    pub resumes: usize,
}

impl RunProvenance {
    /// From run.json's object (`Null`: no run.json).
    pub fn from_run_json(run: &serde_json::Value) -> Self {
        let p = &run["provenance"];
        let resumes = run["resumes"].as_array().map(|r| r.as_slice()).unwrap_or(&[]);
        let last = resumes.last().unwrap_or(p);
        let text = |v: &serde_json::Value| v.as_str().map(String::from);
        Self {
            source: text(&p["source"]),
            cspr_version: text(&p["cspr_version"]),
            git_commit: text(&p["git_commit"]),
            git_dirty: p["git_dirty"].as_bool(),
            cpu_model: text(&p["cpu_model"]),
            matmul_requested: text(&p["matmul_requested"]),
            matmul_ran: text(&p["matmul_ran"]),
            threads: p["threads"].as_u64(),
            env_backend: text(&p["env_backend"]),
            adapter: text(&p["adapter"]),
            learner_device: text(&p["learner_device"]),
            started_utc: text(&p["started_utc"]),
            ended_utc: text(&last["ended_utc"]),
            stopped_by: text(&last["stopped_by"]),
            resumes: resumes.len(),
        }
    }

    /// "0.1.0 (1a2b3c4d)", "0.1.0 (1a2b3c4d, dirty)", "-" when nothing is known.
    fn version_cell(&self) -> String {
        let commit = self.git_commit.as_deref().map(|c| {
            let short: String = c.chars().take(10).collect();
            if self.git_dirty == Some(true) { format!("{short}, dirty") } else { short }
        });
        let cell = match (&self.cspr_version, commit) {
            (Some(v), Some(c)) => format!("{v} ({c})"),
            (Some(v), None) => v.clone(),
            (None, Some(c)) => c,
            (None, None) => "-".into(),
        };
        // Facts gathered after the run, not by it: say so.
        match &self.source {
            Some(src) if src.starts_with("backfilled") && cell != "-" => format!("{cell} [backfilled]"),
            _ => cell,
        }
    }
}

/// Every run directory under `roots` (a root may itself be one), sorted.
pub fn find_runs(roots: &[PathBuf]) -> Vec<PathBuf> {
    fn walk(p: &Path, out: &mut Vec<PathBuf>) {
        if p.join("metrics.csv").is_file() {
            out.push(p.to_path_buf());
            return;
        }
        if let Ok(rd) = std::fs::read_dir(p) {
            let mut subs: Vec<PathBuf> = rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
            subs.sort();
            for s in subs {
                walk(&s, out);
            }
        }
    }
    let mut out = Vec::new();
    for r in roots {
        walk(r, &mut out);
    }
    out.sort();
    out.dedup();
    out
}

/// Reads one finished run (metrics.csv, eval.json, eval_steps.csv, run.json); its reward curve's
/// statistics under `curves`.
pub fn read_run(dir: &Path, curves_spec: &CurveSpec) -> Result<RunResult> {
    let curves = crate::plot::load_run(dir)?;
    let run_json_path = dir.join("run.json");
    let run_json: serde_json::Value = match std::fs::read_to_string(&run_json_path) {
        Ok(t) => serde_json::from_str(&t).with_context(|| format!("malformed {}", run_json_path.display()))?,
        Err(_) => serde_json::Value::Null,
    };
    let eval_path = dir.join("eval.json");
    let text = std::fs::read_to_string(&eval_path).with_context(|| format!("{}: no final evaluation", eval_path.display()))?;
    let e: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("malformed {}", eval_path.display()))?;
    let num = |v: &serde_json::Value, what: &str| -> Result<f64> {
        v.as_f64().with_context(|| format!("{}: `{what}` missing", eval_path.display()))
    };
    let last = curves.last.as_ref().with_context(|| format!("{}: metrics.csv has no rows", dir.display()))?;
    let env_steps = e["env_steps"].as_u64().unwrap_or(last.env_steps);
    let final_error = num(&e["all"]["final_error"], "all.final_error")?;
    // The final evaluation closes the series where the log's last row was written before it (a
    // peer's log; cspr's last row carries it already).
    let mut evals = curves.evals;
    if evals.last().is_none_or(|p| p.0 < env_steps as f64) {
        evals.push((env_steps as f64, final_error));
    }
    Ok(RunResult {
        dir: dir.to_path_buf(),
        group: curves.group.clone(),
        seed: curves.seed,
        env_steps,
        updates: e["updates"].as_u64().unwrap_or(last.updates),
        wall_s: e["wall_s"].as_f64().unwrap_or(last.wall_s),
        final_error,
        final_error_median: num(&e["all"]["final_error_median"], "all.final_error_median")?,
        mean_error: num(&e["all"]["mean_error"], "all.mean_error")?,
        success: num(&e["all"]["success_rate"], "all.success_rate")?,
        holdable_final_error: num(&e["holdable"]["final_error"], "holdable.final_error")?,
        holdable_success: num(&e["holdable"]["success_rate"], "holdable.success_rate")?,
        tail_final_error: tail_mean(&evals, curves_spec.tail_steps),
        curve: curve_stats(&curves.reward, curves_spec),
        provenance: {
            let mut p = RunProvenance::from_run_json(&run_json);
            // The same fact in eval.json, for a run whose run.json does not hold it.
            p.stopped_by = p.stopped_by.or_else(|| e["stopped_by"].as_str().map(String::from));
            p
        },
        reward: curves.reward,
        error: curves.eval_error,
    })
}

/// Moving average over `w` points (trailing, shorter at the start).
pub fn smooth(c: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let w = w.max(1);
    (0..c.len())
        .map(|i| {
            let lo = (i + 1).saturating_sub(w);
            let s = &c[lo..=i];
            (c[i].0, s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64)
        })
        .collect()
}

/// A group's summary line.
#[derive(Debug, Clone, Serialize)]
pub struct GroupSummary {
    pub group: String,
    pub runs: usize,
    pub seeds: Vec<Option<u64>>,
    pub final_error_mean: f64,
    pub final_error_std: f64,
    pub mean_error_mean: f64,
    pub mean_error_std: f64,
    pub success_mean: f64,
    pub holdable_final_error_mean: f64,
    pub holdable_final_error_std: f64,
    pub tail_final_error_mean: f64,
    pub tail_final_error_std: f64,
    pub wall_s_mean: f64,
    pub wall_s_std: f64,
    /// Mean and std over the runs of each curve statistic (runs without the value left out).
    pub curve: CurveSummary,
}

/// (mean, std) over a group's runs of each `CurveStats` field; `at` as (step, mean, std, runs).
#[derive(Debug, Clone, Serialize)]
pub struct CurveSummary {
    pub at: Vec<(u64, f64, f64, usize)>,
    pub last: (f64, f64),
    pub mean: (f64, f64),
    pub converged_at: (f64, f64),
    pub max_drop: (f64, f64),
    pub tail_std: (f64, f64),
}

fn summarize_curves(runs: &[&RunResult], spec: &CurveSpec) -> CurveSummary {
    let stats: Vec<&CurveStats> = runs.iter().filter_map(|r| r.curve.as_ref()).collect();
    let ms = |f: &dyn Fn(&CurveStats) -> f64| mean_std(&stats.iter().map(|c| f(c)).collect::<Vec<_>>());
    let at = spec
        .at
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let v: Vec<f64> = stats.iter().filter_map(|c| c.at.get(i).and_then(|a| a.1)).collect();
            let (m, s) = mean_std(&v);
            (x, m, s, v.len())
        })
        .collect();
    CurveSummary {
        at,
        last: ms(&|c| c.last),
        mean: ms(&|c| c.mean),
        converged_at: ms(&|c| c.converged_at),
        max_drop: ms(&|c| c.max_drop),
        tail_std: ms(&|c| c.tail_std),
    }
}

fn summarize(group: &str, runs: &[&RunResult], curves: &CurveSpec) -> GroupSummary {
    let col = |f: &dyn Fn(&RunResult) -> f64| runs.iter().map(|r| f(r)).collect::<Vec<_>>();
    let (fe, fs) = mean_std(&col(&|r| r.final_error));
    let (me, ms) = mean_std(&col(&|r| r.mean_error));
    let (he, hs) = mean_std(&col(&|r| r.holdable_final_error));
    let (we, ws) = mean_std(&col(&|r| r.wall_s));
    let (te, ts) = mean_std(&col(&|r| r.tail_final_error));
    GroupSummary {
        group: group.to_string(),
        runs: runs.len(),
        seeds: runs.iter().map(|r| r.seed).collect(),
        final_error_mean: fe,
        final_error_std: fs,
        mean_error_mean: me,
        mean_error_std: ms,
        success_mean: mean_std(&col(&|r| r.success)).0,
        holdable_final_error_mean: he,
        holdable_final_error_std: hs,
        tail_final_error_mean: te,
        tail_final_error_std: ts,
        wall_s_mean: we,
        wall_s_std: ws,
        curve: summarize_curves(runs, curves),
    }
}

/// Reads the runs under `roots`, draws `spec`'s figures (or the default two) into `out`, and
/// writes summary.md / summary.json. Returns the paths written.
pub fn report(roots: &[PathBuf], spec: Option<&ReportSpec>, out: &Path) -> Result<Vec<PathBuf>> {
    let dirs = find_runs(roots);
    if dirs.is_empty() {
        bail!("no run directories (with metrics.csv) under {:?}", roots);
    }
    let curves_spec = spec.map(|s| s.curves.clone()).unwrap_or_default();
    let mut runs = Vec::new();
    for d in &dirs {
        match read_run(d, &curves_spec) {
            Ok(r) => runs.push(r),
            Err(e) => eprintln!("report: skipping {}: {e:#}", d.display()),
        }
    }
    if runs.is_empty() {
        bail!("none of the {} run directories could be read", dirs.len());
    }
    let mut groups: BTreeMap<String, Vec<&RunResult>> = BTreeMap::new();
    for r in &runs {
        groups.entry(r.group.clone()).or_default().push(r);
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let default_figures = ReportSpec {
        curves: curves_spec,
        figure: vec![
            FigureSpec { name: "reward".into(), kind: FigureKind::Reward, title: "Training reward".into(), groups: groups.keys().cloned().collect(), smooth: 1 },
            FigureSpec { name: "error".into(), kind: FigureKind::Error, title: "Evaluation error during the episode".into(), groups: groups.keys().cloned().collect(), smooth: 1 },
        ],
    };
    let spec = spec.unwrap_or(&default_figures);
    let mut written = Vec::new();
    for f in &spec.figure {
        let mut bands: Vec<Band> = Vec::new();
        for g in &f.groups {
            let Some(rs) = groups.get(g) else {
                eprintln!("report: figure {}: no runs of group {g}", f.name);
                continue;
            };
            let curves: Vec<Vec<(f64, f64)>> = match f.kind {
                FigureKind::Reward => rs.iter().map(|r| smooth(&r.reward, f.smooth)).collect(),
                FigureKind::Error => rs.iter().filter(|r| !r.error.is_empty()).map(|r| r.error.clone()).collect(),
            };
            if !curves.is_empty() {
                bands.push((g.clone(), curves.len(), band(&curves)));
            }
        }
        if bands.is_empty() {
            eprintln!("report: figure {}: none of its groups has a run, not drawn", f.name);
            continue;
        }
        let panel = match f.kind {
            FigureKind::Reward => Panel {
                title: f.title.clone(),
                xlabel: "environment steps".into(),
                ylabel: if f.smooth > 1 { format!("mean reward per step ({}-row moving average)", f.smooth) } else { "mean reward per step".into() },
                bands,
                log_y: false,
                y_scale: 1.0,
            },
            FigureKind::Error => Panel {
                title: f.title.clone(),
                xlabel: "time in episode (s)".into(),
                ylabel: "mean distance to target (mm)".into(),
                bands,
                log_y: true,
                y_scale: 1e3,
            },
        };
        for ext in ["png", "svg"] {
            let p = out.join(format!("{}.{ext}", f.name));
            figure(&p, std::slice::from_ref(&panel)).with_context(|| format!("drawing {}", p.display()))?;
            written.push(p);
        }
    }
    let summaries: Vec<GroupSummary> = groups.iter().map(|(g, rs)| summarize(g, rs, &spec.curves)).collect();
    let json = serde_json::json!({ "groups": summaries, "runs": runs });
    let p = out.join("summary.json");
    crate::io::write_atomic(&p, serde_json::to_string_pretty(&json)?.as_bytes())?;
    written.push(p);
    let p = out.join("summary.md");
    crate::io::write_atomic(&p, summary_markdown(&summaries, &runs, &spec.curves).as_bytes())?;
    written.push(p);
    Ok(written)
}

fn summary_markdown(groups: &[GroupSummary], runs: &[RunResult], curves: &CurveSpec) -> String {
    let mm = |x: f64| x * 1e3;
    let tail_head = format!("final error over the last {}k steps, mm (mean of its evaluations)", curves.tail_steps / 1000);
    let mut s = format!(
        "| group | runs | final error, mm (mean ± std over seeds) | holdable final error, mm | mean error over the episode, mm | success | {tail_head} | wall time per run, s |\n|---|---|---|---|---|---|---|---|\n",
    );
    for g in groups {
        s.push_str(&format!(
            "| {} | {} | {:.1} ± {:.1} | {:.1} ± {:.1} | {:.1} ± {:.1} | {:.0}% | {:.1} ± {:.1} | {:.0} ± {:.0} |\n",
            g.group,
            g.runs,
            mm(g.final_error_mean),
            mm(g.final_error_std),
            mm(g.holdable_final_error_mean),
            mm(g.holdable_final_error_std),
            mm(g.mean_error_mean),
            mm(g.mean_error_std),
            100.0 * g.success_mean,
            mm(g.tail_final_error_mean),
            mm(g.tail_final_error_std),
            g.wall_s_mean,
            g.wall_s_std
        ));
    }
    s.push_str(&format!(
        "\n| run | group | seed | env steps | updates | wall s | final error, mm (median) | mean error, mm | success | {tail_head} |\n|---|---|---|---|---|---|---|---|---|---|\n"
    ));
    for r in runs {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.0} | {:.1} ({:.1}) | {:.1} | {:.0}% | {:.1} |\n",
            r.dir.display(),
            r.group,
            r.seed.map(|x| x.to_string()).unwrap_or_else(|| "-".into()),
            r.env_steps,
            r.updates,
            r.wall_s,
            mm(r.final_error),
            mm(r.final_error_median),
            mm(r.mean_error),
            100.0 * r.success,
            mm(r.tail_final_error)
        ));
    }
    s.push_str(&curve_markdown(groups, runs, curves));
    s.push_str(&provenance_markdown(runs));
    s
}

/// Which binary, machine and settings made each run (run.json); "-" where it is not recorded.
fn provenance_markdown(runs: &[RunResult]) -> String {
    let cell = |v: &Option<String>| v.as_deref().filter(|s| !s.is_empty()).map(|s| s.replace('|', "/")).unwrap_or_else(|| "-".into());
    let mut s = String::from(
        "\nProvenance (run.json; the process that created each run, how the last one ended):\n\n\
         | run | group | seed | cspr (commit) | cpu | matmul asked / ran | threads | adapter | backend | learner | started (UTC) | stopped by | resumes |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in runs {
        let p = &r.provenance;
        let matmul = match (&p.matmul_requested, &p.matmul_ran) {
            (None, None) => "-".to_string(),
            (a, b) => format!("{} / {}", cell(a), cell(b)),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.dir.display(),
            r.group,
            r.seed.map(|x| x.to_string()).unwrap_or_else(|| "-".into()),
            p.version_cell(),
            cell(&p.cpu_model),
            matmul,
            p.threads.map(|t| t.to_string()).unwrap_or_else(|| "-".into()),
            cell(&p.adapter),
            cell(&p.env_backend),
            cell(&p.learner_device),
            cell(&p.started_utc),
            cell(&p.stopped_by),
            p.resumes
        ));
    }
    s
}

/// The curve statistics: one table of groups (mean ± std over runs), one of runs.
fn curve_markdown(groups: &[GroupSummary], runs: &[RunResult], spec: &CurveSpec) -> String {
    let f = |x: f64| if x.is_finite() { format!("{x:.3}") } else { "-".into() };
    let pm = |(m, s): (f64, f64)| if m.is_finite() { format!("{m:.3} ± {s:.3}") } else { "-".into() };
    let steps = |(m, s): (f64, f64)| if m.is_finite() { format!("{m:.0} ± {s:.0}") } else { "-".into() };
    let at_cols: String = spec.at.iter().map(|x| format!(" reward at {}k |", x / 1000)).collect();
    let head = format!(
        "|{at_cols} reward at the end | mean reward over the run (unsmoothed) | converged at (env steps) | largest drop after | std over the last {}k steps (unsmoothed) |",
        spec.tail_steps / 1000
    );
    let rule = "|---".repeat(spec.at.len() + 5);
    let mut s = format!(
        "\nTraining-reward curves ({}-row trailing mean; converged = {:.0}% of the way from the first to the last value):\n\n| group | runs {head}\n|---|---{rule}|\n",
        spec.smooth,
        100.0 * spec.converged_fraction
    );
    for g in groups {
        let c = &g.curve;
        let at: String = c.at.iter().map(|a| if a.3 > 0 { format!(" {} |", pm((a.1, a.2))) } else { " - |".into() }).collect();
        s.push_str(&format!(
            "| {} | {} |{at} {} | {} | {} | {} | {} |\n",
            g.group, g.runs, pm(c.last), pm(c.mean), steps(c.converged_at), pm(c.max_drop), pm(c.tail_std)
        ));
    }
    s.push_str(&format!("\n| run {head}\n|---{rule}|\n"));
    for r in runs {
        let Some(c) = &r.curve else { continue };
        let at: String = c.at.iter().map(|a| format!(" {} |", a.1.map(f).unwrap_or_else(|| "-".into()))).collect();
        s.push_str(&format!(
            "| {} |{at} {} | {} | {:.0} | {} | {} |\n",
            r.dir.display(), f(c.last), f(c.mean), c.converged_at, f(c.max_drop), f(c.tail_std)
        ));
    }
    s
}
