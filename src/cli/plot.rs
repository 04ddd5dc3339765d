//! `cspr plot RUN_DIR... --out FIG.png|FIG.svg`.
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub(super) struct Args {
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// FIG.png or FIG.svg
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run(a: Args) -> Result<()> {
    crate::plot::plot_runs(&a.runs, &a.out)
}
