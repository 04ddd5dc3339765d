//! Statistics of curves: pure functions.

/// Mean and (population) standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (m, (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt())
}

/// Mean and standard deviation (population) across curves, point by point over their common length.
pub fn band<C: AsRef<[(f64, f64)]>>(curves: &[C]) -> Vec<(f64, f64, f64)> {
    let len = curves.iter().map(|c| c.as_ref().len()).min().unwrap_or(0);
    (0..len)
        .map(|i| {
            let (m, s) = mean_std(&curves.iter().map(|c| c.as_ref()[i].1).collect::<Vec<_>>());
            (curves[0].as_ref()[i].0, m, s)
        })
        .collect()
}
