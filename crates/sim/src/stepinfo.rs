//! Step-response figures (as MATLAB's `stepinfo`): rise time, overshoot, settling time and
//! steady-state error of one axis' response to one step.

use serde::Serialize;

/// The figures of one step on one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepInfo {
    /// Time from 10 % to 90 % of the step, s (`None` if never reached).
    pub rise_time_s: Option<f64>,
    /// Largest excursion past the target, % of the step size (0 if none).
    pub overshoot_pct: f64,
    /// Time after the step after which the response stays within `band` of the target, s
    /// (`None` if it never settles in the window).
    pub settling_time_s: Option<f64>,
    /// Target minus the mean response over the last 10 % of the window, same unit as the
    /// samples.
    pub steady_state_error: f64,
}

/// Figures of the response `(t, y)` (t from the step's instant, ascending) to a step from
/// `y0` to `target`; the settling band is `max(band_frac × |step|, band_abs)`. `None` when
/// there is no step (|target − y0| below `band_abs`) or fewer than two samples.
pub fn step_info(
    samples: &[(f64, f64)],
    y0: f64,
    target: f64,
    band_frac: f64,
    band_abs: f64,
) -> Option<StepInfo> {
    let step = target - y0;
    if step.abs() < band_abs || samples.len() < 2 {
        return None;
    }
    let dir = step.signum();
    let progress = |y: f64| (y - y0) / step;
    let cross = |level: f64| -> Option<f64> {
        samples.windows(2).find_map(|w| {
            let (a, b) = (progress(w[0].1), progress(w[1].1));
            if a < level && b >= level {
                let f = (level - a) / (b - a);
                Some(w[0].0 + f * (w[1].0 - w[0].0))
            } else if a >= level && w[0].0 == samples[0].0 {
                Some(w[0].0)
            } else {
                None
            }
        })
    };
    let rise_time_s = match (cross(0.1), cross(0.9)) {
        (Some(a), Some(b)) => Some(b - a),
        _ => None,
    };
    let peak = samples
        .iter()
        .map(|s| (s.1 - target) * dir)
        .fold(0.0f64, f64::max);
    let band = (band_frac * step.abs()).max(band_abs);
    let last_out = samples.iter().rposition(|s| (s.1 - target).abs() > band);
    let settling_time_s = match last_out {
        None => Some(samples[0].0),
        Some(i) if i + 1 < samples.len() => Some(samples[i + 1].0),
        Some(_) => None,
    };
    let t_end = samples[samples.len() - 1].0;
    let t_tail = t_end - 0.1 * (t_end - samples[0].0);
    let tail: Vec<f64> = samples
        .iter()
        .filter(|s| s.0 >= t_tail)
        .map(|s| s.1)
        .collect();
    let mean_tail = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
    Some(StepInfo {
        rise_time_s,
        overshoot_pct: 100.0 * peak / step.abs(),
        settling_time_s,
        steady_state_error: target - mean_tail,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_order_response_matches_its_closed_form() {
        // y = 1 − e^{−t/τ}: rise 10→90 % = τ ln 9, no overshoot, 2 % settling = τ ln 50.
        let tau = 0.5;
        let s: Vec<(f64, f64)> = (0..=10_000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                (t, 1.0 - (-t / tau).exp())
            })
            .collect();
        let i = step_info(&s, 0.0, 1.0, 0.02, 1e-9).unwrap();
        assert!((i.rise_time_s.unwrap() - tau * 9f64.ln()).abs() < 2e-3);
        assert_eq!(i.overshoot_pct, 0.0);
        assert!((i.settling_time_s.unwrap() - tau * 50f64.ln()).abs() < 2e-3);
        assert!(i.steady_state_error.abs() < 1e-6);
    }

    #[test]
    fn underdamped_overshoot_matches_its_closed_form() {
        // ζ = 0.5, ωn = 4: overshoot = 100 exp(−ζπ/√(1−ζ²)) ≈ 16.3 %; a downward step.
        let (z, wn) = (0.5f64, 4.0f64);
        let wd = wn * (1.0 - z * z).sqrt();
        let s: Vec<(f64, f64)> = (0..=8000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let y = 1.0
                    - (-z * wn * t).exp()
                        * ((wd * t).cos() + z / (1.0 - z * z).sqrt() * (wd * t).sin());
                (t, 2.0 - 2.0 * y)
            })
            .collect();
        let i = step_info(&s, 2.0, 0.0, 0.02, 1e-9).unwrap();
        let expect = 100.0 * (-z * std::f64::consts::PI / (1.0 - z * z).sqrt()).exp();
        assert!(
            (i.overshoot_pct - expect).abs() < 0.05,
            "{}",
            i.overshoot_pct
        );
        assert!(step_info(&s, 1.0, 1.0, 0.02, 1e-3).is_none());
    }
}
