//! `cspr plot`: training reward against env steps (mean and spread across the seeds of a group,
//! the paper's Fig. 4) beside the evaluation error against the step of the episode (Fig. 5);
//! groups drawn together compare settings (Fig. 6: Euler against RK4).
//!
//! Three rooms, used by `cspr plot`, `cspr report` and `cspr bench train` alike: [`runs`] loads
//! run directories, [`stats`] computes (pure functions), [`draw`] draws the bands it is given.
pub mod draw;
pub mod runs;
pub mod stats;
pub mod trajectory;

pub use draw::{figure, Band, Panel};
pub use runs::{load_run, RunCurves};
pub use stats::{band, mean_std};

use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `cspr plot`: the runs in `dirs`, grouped, drawn into `out` (PNG or SVG).
pub fn plot_runs(dirs: &[PathBuf], out: &Path) -> Result<()> {
    if dirs.is_empty() {
        bail!("plot needs at least one run directory");
    }
    let runs: Vec<RunCurves> = dirs.iter().map(|d| load_run(d)).collect::<Result<_>>()?;
    let mut groups: BTreeMap<String, Vec<&RunCurves>> = BTreeMap::new();
    for r in &runs {
        groups.entry(r.group.clone()).or_default().push(r);
    }
    let reward_bands: Vec<Band> = groups
        .iter()
        .map(|(g, runs)| (g.clone(), runs.len(), band(&runs.iter().map(|r| &r.reward).collect::<Vec<_>>())))
        .collect();
    let error_bands: Vec<Band> = groups
        .iter()
        .filter(|(_, runs)| runs.iter().all(|r| !r.eval_error.is_empty()))
        .map(|(g, runs)| (g.clone(), runs.len(), band(&runs.iter().map(|r| &r.eval_error).collect::<Vec<_>>())))
        .collect();
    let panels = [
        Panel { title: "Training reward (mean ± std over runs)".into(), xlabel: "environment steps".into(), ylabel: "mean reward per step".into(), bands: reward_bands, log_y: false, y_scale: 1.0 },
        Panel { title: "Evaluation error during the episode".into(), xlabel: "time in episode (s)".into(), ylabel: "mean distance to target (mm)".into(), bands: error_bands, log_y: true, y_scale: 1e3 },
    ];
    figure(out, &panels)
}
