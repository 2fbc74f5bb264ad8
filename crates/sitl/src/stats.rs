//! Order statistics the daemons report (the autopilot's WORK_P50 / WORK_P99).

/// The `p` quantile of `v` by nearest rank (sorting `v`); NaN for none.
pub fn quantile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    nearest_rank(v, p)
}

/// The 50th and 99th percentiles of `v` by nearest rank (sorting `v` once); NaN for none.
pub fn percentiles(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (nearest_rank(v, 0.5), nearest_rank(v, 0.99))
}

/// The `p` quantile of the sorted `v` by nearest rank; NaN for none.
fn nearest_rank(v: &[f64], p: f64) -> f64 {
    match v.len() {
        0 => f64::NAN,
        n => v[((n as f64 - 1.0) * p).round() as usize],
    }
}
