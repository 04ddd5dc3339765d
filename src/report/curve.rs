//! Learning-curve statistics: what the reproduction's claims are judged on (how fast a training
//! reward rises, whether it drops again, how much it scatters at the end). Each is a pure function
//! of one run's curve, `(env steps, value)` per log row in order; `CurveSpec` holds their settings.
use super::smooth;
use crate::plot::mean_std;
use serde::{Deserialize, Serialize};

/// Settings of the curve statistics (`[curves]` in a report spec).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CurveSpec {
    /// Trailing moving average over this many log rows before the statistics (1: none).
    pub smooth: usize,
    /// Env steps at which the smoothed reward is reported.
    pub at: Vec<u64>,
    /// "Converged": the first step at which the smoothed reward has gone this fraction of the way
    /// from its first to its last value.
    pub converged_fraction: f64,
    /// The spread of the unsmoothed reward, and the mean of the evaluations' final error, over
    /// the last this many env steps.
    pub tail_steps: u64,
}

impl Default for CurveSpec {
    fn default() -> Self {
        Self { smooth: 1, at: Vec::new(), converged_fraction: 0.9, tail_steps: 50_000 }
    }
}

/// One run's curve statistics.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CurveStats {
    /// The smoothed value at each of `CurveSpec::at` (None past the curve's end).
    pub at: Vec<(u64, Option<f64>)>,
    /// The smoothed value at the last row.
    pub last: f64,
    /// The unsmoothed mean over the whole run.
    pub mean: f64,
    pub converged_at: f64,
    /// The largest fall of the smoothed curve below its running maximum after `converged_at`.
    pub max_drop: f64,
    /// Population standard deviation of the unsmoothed values over the last `tail_steps`.
    pub tail_std: f64,
}

/// The first point at or after `step` (None if the curve ends before).
pub fn value_at(c: &[(f64, f64)], step: f64) -> Option<f64> {
    c.iter().find(|p| p.0 >= step).map(|p| p.1)
}

/// Index of the first point that has gone `fraction` of the way from the first value to the last
/// (rising or falling curves alike); None for an empty curve.
pub fn converged_index(c: &[(f64, f64)], fraction: f64) -> Option<usize> {
    let (first, last) = (c.first()?.1, c.last()?.1);
    let goal = first + fraction * (last - first);
    c.iter().position(|p| if last >= first { p.1 >= goal } else { p.1 <= goal })
}

/// The largest fall below the running maximum from index `from` on (0 for a curve that never falls).
pub fn max_drop_from(c: &[(f64, f64)], from: usize) -> f64 {
    let mut peak = f64::NEG_INFINITY;
    let mut drop = 0.0f64;
    for p in c.iter().skip(from) {
        peak = peak.max(p.1);
        drop = drop.max(peak - p.1);
    }
    drop
}

/// The values whose step lies within the last `steps` env steps of the curve.
fn tail(c: &[(f64, f64)], steps: u64) -> Vec<f64> {
    let Some(end) = c.last().map(|p| p.0) else { return Vec::new() };
    c.iter().filter(|p| p.0 > end - steps as f64).map(|p| p.1).collect()
}

/// Standard deviation of the values whose step lies within the last `steps` env steps.
pub fn tail_std(c: &[(f64, f64)], steps: u64) -> f64 {
    mean_std(&tail(c, steps)).1
}

/// Mean of the values whose step lies within the last `steps` env steps (NaN for an empty curve):
/// of a run's evaluations, a final error less at the mercy of where the last one happens to fall.
pub fn tail_mean(c: &[(f64, f64)], steps: u64) -> f64 {
    mean_std(&tail(c, steps)).0
}

/// All of one curve's statistics; None for an empty curve.
pub fn curve_stats(raw: &[(f64, f64)], spec: &CurveSpec) -> Option<CurveStats> {
    let s = smooth(raw, spec.smooth);
    let k = converged_index(&s, spec.converged_fraction)?;
    Some(CurveStats {
        at: spec.at.iter().map(|&x| (x, value_at(&s, x as f64))).collect(),
        last: s.last()?.1,
        mean: mean_std(&raw.iter().map(|p| p.1).collect::<Vec<_>>()).0,
        converged_at: s[k].0,
        max_drop: max_drop_from(&s, k),
        tail_std: tail_std(raw, spec.tail_steps),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(ys: &[f64]) -> Vec<(f64, f64)> {
        ys.iter().enumerate().map(|(i, &y)| (1000.0 * (i + 1) as f64, y)).collect()
    }

    #[test]
    fn a_ramp_converges_where_it_passes_the_fraction_and_never_drops() {
        let c = curve(&(0..=10).map(|i| i as f64).collect::<Vec<_>>());
        assert_eq!(converged_index(&c, 0.9), Some(9));
        assert_eq!(max_drop_from(&c, 0), 0.0);
        // Falling curves converge the same way.
        let f: Vec<(f64, f64)> = c.iter().map(|p| (p.0, -p.1)).collect();
        assert_eq!(converged_index(&f, 0.9), Some(9));
    }

    #[test]
    fn a_dip_after_convergence_is_the_drop() {
        let c = curve(&[0.0, 5.0, 10.0, 9.0, 4.0, 8.0, 10.0]);
        let k = converged_index(&c, 0.9).unwrap();
        assert_eq!(k, 2);
        assert_eq!(max_drop_from(&c, k), 6.0);
        // The same dip before the convergence point does not count.
        assert_eq!(max_drop_from(&c, 5), 0.0);
    }

    #[test]
    fn value_at_takes_the_first_point_at_or_after_the_step() {
        let c = curve(&[1.0, 2.0, 3.0]);
        assert_eq!(value_at(&c, 1500.0), Some(2.0));
        assert_eq!(value_at(&c, 2000.0), Some(2.0));
        assert_eq!(value_at(&c, 3001.0), None);
    }

    #[test]
    fn tail_spread_covers_only_the_last_steps() {
        let c = curve(&[100.0, -100.0, 1.0, 3.0, 1.0, 3.0]);
        assert_eq!(tail_std(&c, 4000), 1.0);
        assert!(tail_std(&c, 6000) > 10.0);
    }

    #[test]
    fn the_tail_mean_averages_only_the_last_steps() {
        // Evaluations every 20k steps: the last 50k steps hold 160k, 180k and 200k.
        let evals: Vec<(f64, f64)> = (1..=10).map(|i| (20000.0 * i as f64, 1.0 / i as f64)).collect();
        let want = (1.0 / 8.0 + 1.0 / 9.0 + 1.0 / 10.0) / 3.0;
        assert!((tail_mean(&evals, 50_000) - want).abs() < 1e-15);
        assert_eq!(tail_mean(&evals, 1), 0.1);
        assert!(tail_mean(&[], 50_000).is_nan());
    }

    #[test]
    fn stats_smooth_before_judging_and_average_unsmoothed() {
        let raw = curve(&[0.0, 0.0, 3.0, 3.0, 3.0]);
        let spec = CurveSpec { smooth: 3, at: vec![2000, 9000], ..CurveSpec::default() };
        let st = curve_stats(&raw, &spec).unwrap();
        // Smoothed: 0, 0, 1, 2, 3.
        assert_eq!(st.at, vec![(2000, Some(0.0)), (9000, None)]);
        assert_eq!(st.last, 3.0);
        assert!((st.mean - 1.8).abs() < 1e-12);
        assert_eq!(st.converged_at, 5000.0);
        assert!(curve_stats(&[], &spec).is_none());
    }
}
