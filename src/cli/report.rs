//! `cspr report RUNS... --out DIR [--spec FILE]`: figures (PNG and SVG) and a summary of many runs.
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub(super) struct Args {
    /// Run directories, or folders holding them (searched recursively).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Where the figures, summary.md and summary.json go.
    #[arg(long)]
    out: PathBuf,
    /// What to draw (e.g. configs/report/paper.toml); default: a reward and an error figure of every group.
    #[arg(long)]
    spec: Option<PathBuf>,
}

pub(super) fn run(a: Args) -> Result<()> {
    let spec = a.spec.as_deref().map(crate::report::ReportSpec::from_file).transpose()?;
    for p in crate::report::report(&a.runs, spec.as_ref(), &a.out)? {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
