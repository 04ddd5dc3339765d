//! `cspr plot --trajectory ROLLOUT.csv`: the robot's trace and, for a path, the reference beside
//! it (`rollout::write_csv`'s columns), one panel per projection (three for a 3-D robot).
use super::draw::{figure, Panel};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// Reads the named columns of a rollout CSV; the error names the line.
fn columns(path: &Path) -> Result<(Vec<String>, Vec<Vec<f64>>)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().context("empty rollout file")?.split(',').map(|s| s.trim().to_string()).collect();
    let mut cols = vec![Vec::new(); header.len()];
    for (i, line) in lines.enumerate() {
        let vals: Vec<&str> = line.split(',').collect();
        if vals.len() != header.len() {
            bail!("{} line {}: {} fields, the header has {}", path.display(), i + 2, vals.len(), header.len());
        }
        for (c, v) in cols.iter_mut().zip(vals) {
            c.push(v.trim().parse::<f64>().with_context(|| format!("{} line {}: not a number: {v}", path.display(), i + 2))?);
        }
    }
    Ok((header, cols))
}

pub fn plot_trajectory(csv: &Path, out: &Path) -> Result<()> {
    let (header, cols) = columns(csv)?;
    let col = |name: &str| header.iter().position(|h| h == name).map(|i| &cols[i]);
    let Some(_) = col("x") else { bail!("{}: no `x` column (a `cspr rollout` CSV?)", csv.display()) };
    let axes: Vec<&str> = ["x", "y", "z"].into_iter().filter(|a| col(a).is_some()).collect();
    // x is down: the horizontal axes go across; for 3-D, the top view and two side views.
    let views: Vec<(&str, &str)> = if axes.len() == 3 { vec![("y", "z"), ("y", "x"), ("z", "x")] } else { vec![("y", "x")] };
    let mut panels = Vec::new();
    for (h, v) in views {
        let trace = |prefix: &str| -> Option<Vec<(f64, f64, f64)>> {
            let (a, b) = (col(&format!("{prefix}{h}"))?, col(&format!("{prefix}{v}"))?);
            Some(a.iter().zip(b).map(|(&p, &q)| (p, q, 0.0)).collect())
        };
        let mut bands = Vec::new();
        if let Some(r) = trace("ref_") {
            bands.push(("reference".to_string(), 1, r));
        }
        bands.push(("robot".to_string(), 1, trace("").expect("the position columns")));
        panels.push(Panel { title: format!("{v} over {h}"), xlabel: format!("{h} (m)"), ylabel: format!("{v} (m)"), bands, log_y: false, y_scale: 1.0 });
    }
    figure(out, &panels)
}
