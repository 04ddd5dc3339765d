//! `cspr plot RUN_DIR... --out FIG.png|FIG.svg`, or `cspr plot --trajectory ROLLOUT.csv --out FIG`.
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub(super) struct Args {
    #[arg(required_unless_present = "trajectory")]
    runs: Vec<PathBuf>,
    /// Draw a `cspr rollout` CSV instead: the robot's trace and the path's reference (three
    /// projections for a 3-D robot).
    #[arg(long, conflicts_with = "runs")]
    trajectory: Option<PathBuf>,
    /// FIG.png or FIG.svg
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run(a: Args) -> Result<()> {
    match &a.trajectory {
        Some(csv) => crate::plot::trajectory::plot_trajectory(csv, &a.out),
        None => crate::plot::plot_runs(&a.runs, &a.out),
    }
}
