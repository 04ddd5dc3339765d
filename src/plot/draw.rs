//! Drawing: panels of mean ± std bands side by side in one PNG or SVG (plotters), with log axes
//! that keep the spread visible. Knows nothing of runs: it draws the bands it is given.
use anyhow::{bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// One curve of a panel: its name, how many runs it averages, and (x, mean, std) points.
pub type Band = (String, usize, Vec<(f64, f64, f64)>);

/// One chart of a figure.
pub struct Panel {
    pub title: String,
    pub xlabel: String,
    pub ylabel: String,
    pub bands: Vec<Band>,
    pub log_y: bool,
    /// Factor on the y values (1e3: metres to millimetres).
    pub y_scale: f64,
}

/// The panels side by side in one PNG or SVG (by `out`'s extension), written atomically.
pub fn figure(out: &Path, panels: &[Panel]) -> Result<()> {
    if panels.is_empty() {
        bail!("a figure needs at least one panel");
    }
    // ab_glyph needs the font registered once; a second registration is harmless.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let size = (750 * panels.len() as u32, 560u32);
    let tmp = out.with_extension(format!("tmp.{ext}"));
    match ext.as_str() {
        "png" => {
            let root = BitMapBackend::new(&tmp, size).into_drawing_area();
            draw(&root, panels)?;
            root.present().map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
        }
        "svg" => {
            let root = SVGBackend::new(&tmp, size).into_drawing_area();
            draw(&root, panels)?;
            root.present().map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
        }
        _ => bail!("--out must end in .png or .svg, got {}", out.display()),
    }
    std::fs::rename(&tmp, out).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[Panel]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    for (area, p) in root.split_evenly((1, panels.len())).iter().zip(panels) {
        panel(area, &p.title, &p.xlabel, &p.ylabel, &p.bands, p.log_y, p.y_scale)?;
    }
    Ok(())
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    bands: &[Band],
    log_y: bool,
    y_scale: f64,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e}");
    let (x0, x1, y0, y1) = axis_range(bands, log_y, y_scale);
    let pad = if log_y { 0.0 } else { 0.05 * (y1 - y0) };
    let big_x = x1 >= 1000.0;
    let mut builder = ChartBuilder::on(area);
    builder.caption(title, ("sans-serif", 22)).margin(12).x_label_area_size(48).y_label_area_size(70);
    let colors = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189), RGBColor(255, 127, 14), RGBColor(23, 190, 207)];
    macro_rules! series {
        ($chart:expr) => {{
            let chart = &mut $chart;
            chart
                .configure_mesh()
                .x_label_formatter(&|x| if big_x { si(*x) } else { format!("{x:.1}") })
                .y_label_formatter(&|y| format!("{}", trim(*y)))
                .x_desc(xlabel)
                .y_desc(ylabel)
                .label_style(("sans-serif", 15))
                .axis_desc_style(("sans-serif", 17))
                .draw()
                .map_err(err)?;
            for (k, (name, nruns, b)) in bands.iter().enumerate() {
                let c = colors[k % colors.len()];
                if *nruns > 1 {
                    let mut poly: Vec<(f64, f64)> = b.iter().map(|&(x, m, s)| (x, ((m + s) * y_scale).max(if log_y { y0 } else { f64::MIN }))).collect();
                    poly.extend(b.iter().rev().map(|&(x, m, s)| (x, ((m - s) * y_scale).max(if log_y { y0 } else { f64::MIN }))));
                    chart.draw_series(std::iter::once(Polygon::new(poly, c.mix(0.18)))).map_err(err)?;
                }
                let label = format!("{name} ({nruns} run{})", if *nruns == 1 { "" } else { "s" });
                chart
                    .draw_series(LineSeries::new(b.iter().map(|&(x, m, _)| (x, (m * y_scale).max(if log_y { y0 } else { f64::MIN }))), c.stroke_width(2)))
                    .map_err(err)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 15))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(err)?;
        }};
    }
    if log_y {
        let (lo, hi) = (y0 * 0.8, y1 * 1.25);
        let mut chart = builder.build_cartesian_2d(x0..x1, (lo..hi).log_scale().with_key_points(log_ticks(lo, hi))).map_err(err)?;
        series!(chart);
    } else {
        let mut chart = builder.build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad)).map_err(err)?;
        series!(chart);
    }
    Ok(())
}

/// Ticks at 1, 2 and 5 of every decade within [lo, hi] (plotters' own log ticks label decades,
/// which leaves a curve between two of them unreadable).
pub fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        return Vec::new();
    }
    let mut out = Vec::new();
    for e in lo.log10().floor() as i32..=hi.log10().ceil() as i32 {
        for m in [1.0, 2.0, 5.0] {
            let v = m * 10f64.powi(e);
            if v >= lo && v <= hi {
                out.push(v);
            }
        }
    }
    out
}

/// 1200 -> "1.2k", 3000000 -> "3M".
fn si(x: f64) -> String {
    let (v, unit) = if x.abs() >= 1e6 { (x / 1e6, "M") } else if x.abs() >= 1e3 { (x / 1e3, "k") } else { (x, "") };
    format!("{}{unit}", trim(v))
}

/// A tick value without trailing zeros.
fn trim(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.to_string() }
}

/// The axes' extent (x0, x1, y0, y1) over every band's mean ± std, y times `y_scale`. On a log
/// axis the floor is the lowest positive lower edge (mean - std), so that the spread below the
/// lowest curve is drawn; where a band reaches zero or below, its mean stands in for its edge.
fn axis_range(bands: &[Band], log_y: bool, y_scale: f64) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, m, s) in bands.iter().flat_map(|b| b.2.iter()) {
        x0 = x0.min(x);
        x1 = x1.max(x);
        let (lo, hi) = ((m - s) * y_scale, (m + s) * y_scale);
        if log_y {
            if m > 0.0 {
                let floor = if lo > 0.0 { lo } else { m * y_scale };
                y0 = y0.min(floor.max(1e-6));
                y1 = y1.max(hi);
            }
        } else {
            y0 = y0.min(lo);
            y1 = y1.max(hi);
        }
    }
    if !(x0 < x1) {
        x0 = 0.0;
        x1 = x1.max(1.0);
    }
    if !(y0 < y1) {
        y0 = if log_y { 1e-3 } else { 0.0 };
        y1 = y0 + 1.0;
    }
    (x0, x1, y0, y1)
}

#[cfg(test)]
mod tests {
    use super::{axis_range, log_ticks};

    #[test]
    fn a_log_axis_reaches_down_to_the_lowest_positive_band_edge() {
        // Band a: mean 0.05 m, std 0.02 (lower edge 30 mm); band b reaches below zero, so its
        // mean (100 mm) stands in for its edge.
        let a = ("a".to_string(), 3, vec![(0.0, 0.05, 0.02), (1.0, 0.06, 0.02)]);
        let b = ("b".to_string(), 3, vec![(0.0, 0.1, 0.3), (1.0, 0.1, 0.3)]);
        let (x0, x1, y0, y1) = axis_range(&[a.clone(), b], true, 1e3);
        assert_eq!((x0, x1), (0.0, 1.0));
        assert!((y0 - 30.0).abs() < 1e-9, "floor {y0}");
        assert!((y1 - 400.0).abs() < 1e-9, "top {y1}");
        let (_, _, y0, y1) = axis_range(&[a], false, 1e3);
        assert!((y0 - 30.0).abs() < 1e-9 && (y1 - 80.0).abs() < 1e-9);
    }

    #[test]
    fn log_ticks_are_one_two_five_per_decade_inside_the_range() {
        assert_eq!(log_ticks(0.3, 60.0), vec![0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0]);
        assert_eq!(log_ticks(1.0, 1.0), Vec::<f64>::new());
        assert!(log_ticks(0.0, 10.0).is_empty());
    }
}
