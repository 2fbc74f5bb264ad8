//! The metrics of Tables 8.2-8.4.

use crate::run::RunRecord;
use serde::{Deserialize, Serialize};
use tern_model::wrap_pi;

/// Per-axis statistics of an error signal (roll, pitch, yaw).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorStats {
    /// Standard deviation of the error (n − 1 normalisation, as MATLAB's `std`), rad.
    pub std_rad: [f64; 3],
    /// `10 log10(Σ s² / Σ e²)`, s the signal that carries the error, dB.
    pub snr_db: [f64; 3],
    /// Largest |e| over the run, rad.
    pub max_abs_rad: [f64; 3],
    /// Root mean square of the error (its bias included, unlike `std_rad`), rad; over
    /// several runs ([`ErrorStats::mean`]) pooled: the square root of the mean over runs of
    /// each run's mean square error.
    #[serde(default)]
    pub rms_rad: [f64; 3],
}

impl ErrorStats {
    /// Statistics of `error` carried by `signal` (equal lengths).
    pub fn compute(signal: &[[f64; 3]], error: &[[f64; 3]]) -> Self {
        let n = error.len().min(signal.len());
        let mut out = ErrorStats::default();
        if n == 0 {
            return out;
        }
        for axis in 0..3 {
            let e = error[..n].iter().map(|v| v[axis]);
            let mean = e.clone().sum::<f64>() / n as f64;
            let ss = e.clone().map(|x| (x - mean).powi(2)).sum::<f64>();
            out.std_rad[axis] = (ss / (n.max(2) - 1) as f64).sqrt();
            let pe = e.clone().map(|x| x * x).sum::<f64>();
            let ps = signal[..n].iter().map(|v| v[axis] * v[axis]).sum::<f64>();
            out.snr_db[axis] = 10.0 * (ps / pe).log10();
            out.rms_rad[axis] = (pe / n as f64).sqrt();
            out.max_abs_rad[axis] = e.fold(0.0, |m, x| m.max(x.abs()));
        }
        out
    }

    /// Element-wise mean of several statistics, the RMS pooled (the square root of the
    /// mean of the squares: every run weighs by its mean square error, which a mean of
    /// RMS values would bias low).
    pub fn mean(all: &[ErrorStats]) -> Self {
        let n = all.len().max(1) as f64;
        let mut out = ErrorStats::default();
        for s in all {
            for i in 0..3 {
                out.std_rad[i] += s.std_rad[i] / n;
                out.snr_db[i] += s.snr_db[i] / n;
                out.max_abs_rad[i] += s.max_abs_rad[i] / n;
                out.rms_rad[i] += s.rms_rad[i] * s.rms_rad[i] / n;
            }
        }
        out.rms_rad = out.rms_rad.map(f64::sqrt);
        out
    }
}

/// The pairs of `run`'s and `ideal`'s samples taken at the same time (within 1 µs), in
/// time order; a sample either run lacks pairs with nothing.
fn same_time<'a>(
    run: &'a RunRecord,
    ideal: &'a RunRecord,
) -> impl Iterator<Item = (&'a crate::run::Sample, &'a crate::run::Sample)> {
    let mut j = 0;
    run.samples.iter().filter_map(move |a| {
        while ideal.samples.get(j).is_some_and(|b| b.t_s < a.t_s - 1e-6) {
            j += 1;
        }
        let b = ideal
            .samples
            .get(j)
            .filter(|b| (b.t_s - a.t_s).abs() <= 1e-6)?;
        Some((a, b))
    })
}

/// Time over which the steady-state error is averaged: the run's last 5 s.
pub const STEADY_STATE_S: f64 = 5.0;

/// The three tables' columns for one run (or their mean over seeds).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RunMetrics {
    /// Noise column: `e = y − x`, signal y.
    pub noise: ErrorStats,
    /// Method column: estimation error `e = x̂ − x`, signal x̂.
    pub estimate: ErrorStats,
    /// Tracking error `e = x − x_ideal`, signal x.
    pub tracking: ErrorStats,
    /// Steady-state error: the mean of `x − x_ref` over the samples of the run's last
    /// [`STEADY_STATE_S`], rad (NaN where the reference is unknown).
    #[serde(default)]
    pub steady_state_rad: [f64; 3],
    /// The Cramér-Rao bound's mean square error per axis over the samples this run's
    /// estimate is scored on, rad² ([`crate::bound::SampleBounds::flight_mse_rad2`]): a
    /// flight whose observer started later is compared with the bound from there on. For a
    /// mean over runs, the mean over them (the pooled bound's square); `None` where it was
    /// not computed.
    #[serde(default)]
    pub bound_mse_rad2: Option<[f64; 3]>,
}

impl RunMetrics {
    /// Metrics of `run` against the noise-free `ideal` run of the same scenario. The noise
    /// and tracking columns are over every sample of the run (the tracking error against
    /// the ideal run's sample of the same time, so that the time a start waits on samples
    /// counts); the estimate column over the samples the observer had started on.
    pub fn compute(run: &RunRecord, ideal: &RunRecord) -> Self {
        let all = |f: &dyn Fn(&crate::run::Sample) -> [f64; 3]| -> Vec<[f64; 3]> {
            run.samples.iter().map(f).collect()
        };
        let y = all(&|s| s.measurement.euler_rad);
        let noise_e = all(&|s| {
            std::array::from_fn(|i| wrap_pi(s.measurement.euler_rad[i] - s.truth.euler_rad[i]))
        });
        let started: Vec<([f64; 3], [f64; 3])> = run
            .samples
            .iter()
            .filter_map(|s| {
                let e = s.estimate?;
                Some((
                    e.euler_rad,
                    std::array::from_fn(|i| wrap_pi(e.euler_rad[i] - s.truth.euler_rad[i])),
                ))
            })
            .collect();
        let xhat: Vec<[f64; 3]> = started.iter().map(|p| p.0).collect();
        let est_e: Vec<[f64; 3]> = started.iter().map(|p| p.1).collect();
        let (x, track_e): (Vec<[f64; 3]>, Vec<[f64; 3]>) = same_time(run, ideal)
            .map(|(a, b)| {
                (
                    a.truth.euler_rad,
                    std::array::from_fn(|i| wrap_pi(a.truth.euler_rad[i] - b.truth.euler_rad[i])),
                )
            })
            .unzip();
        let end = run.samples.last().map_or(0.0, |s| s.t_s);
        let tail: Vec<&crate::run::Sample> = run
            .samples
            .iter()
            .filter(|s| s.t_s >= end - STEADY_STATE_S + 1e-9)
            .collect();
        let steady_state_rad = std::array::from_fn(|i| {
            let n = tail.len().max(1) as f64;
            tail.iter()
                .map(|s| wrap_pi(s.truth.euler_rad[i] - s.reference_rad[i]))
                .sum::<f64>()
                / n
        });
        RunMetrics {
            noise: ErrorStats::compute(&y, &noise_e),
            estimate: ErrorStats::compute(&xhat, &est_e),
            tracking: ErrorStats::compute(&x, &track_e),
            steady_state_rad,
            bound_mse_rad2: None,
        }
    }

    /// The same, with the bound `each` of `run`'s scenario over the samples `run`'s
    /// estimate is scored on.
    pub fn with_flight_bound(
        mut self,
        run: &RunRecord,
        each: Option<&crate::bound::SampleBounds>,
    ) -> Self {
        self.bound_mse_rad2 = each.and_then(|b| b.flight_mse_rad2(run));
        self
    }

    /// Element-wise mean over runs.
    pub fn mean(all: &[RunMetrics]) -> Self {
        let pick =
            |f: fn(&RunMetrics) -> ErrorStats| -> Vec<ErrorStats> { all.iter().map(f).collect() };
        let n = all.len().max(1) as f64;
        RunMetrics {
            noise: ErrorStats::mean(&pick(|m| m.noise)),
            estimate: ErrorStats::mean(&pick(|m| m.estimate)),
            tracking: ErrorStats::mean(&pick(|m| m.tracking)),
            steady_state_rad: std::array::from_fn(|i| {
                all.iter().map(|m| m.steady_state_rad[i]).sum::<f64>() / n
            }),
            bound_mse_rad2: all
                .iter()
                .map(|m| m.bound_mse_rad2)
                .collect::<Option<Vec<_>>>()
                .filter(|v| !v.is_empty())
                .map(|v| std::array::from_fn(|i| v.iter().map(|b| b[i]).sum::<f64>() / n)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_match_hand_computed_values() {
        let signal = [
            [1.0, 2.0, 0.0],
            [1.0, 2.0, 0.0],
            [1.0, 2.0, 0.0],
            [1.0, 2.0, 0.0],
        ];
        let error = [
            [0.1, -0.2, 0.0],
            [-0.1, 0.2, 0.0],
            [0.1, -0.2, 0.0],
            [-0.1, 0.2, 3.0],
        ];
        let s = ErrorStats::compute(&signal, &error);
        // std with n − 1: sqrt(4·0.01 / 3)
        assert!((s.std_rad[0] - (0.04f64 / 3.0).sqrt()).abs() < 1e-15);
        // SNR: 10 log10(4 / 0.04) = 20 dB; axis 1: 10 log10(16 / 0.16) = 20 dB
        assert!((s.snr_db[0] - 20.0).abs() < 1e-12 && (s.snr_db[1] - 20.0).abs() < 1e-12);
        assert_eq!(s.max_abs_rad, [0.1, 0.2, 3.0]);
        assert_eq!(s.snr_db[2], f64::NEG_INFINITY);
    }

    #[test]
    fn the_rms_over_runs_is_pooled() {
        let a = ErrorStats {
            rms_rad: [3.0, 0.0, 1.0],
            ..Default::default()
        };
        let b = ErrorStats {
            rms_rad: [4.0, 0.0, 1.0],
            ..Default::default()
        };
        let m = ErrorStats::mean(&[a, b]);
        // sqrt((9 + 16) / 2), not (3 + 4) / 2.
        assert!((m.rms_rad[0] - 12.5f64.sqrt()).abs() < 1e-15);
        assert_eq!(m.rms_rad[1..], [0.0, 1.0]);
    }

    /// A run whose observer waited on its first two samples, and whose vehicle therefore
    /// lags the ideal flight by one sample period: the tracking error is against the ideal
    /// at the same time, over every sample (the wait included), and the estimate column is
    /// over the samples with an estimate only.
    #[test]
    fn tracking_is_against_the_ideal_at_the_same_time_and_counts_a_start_s_wait() {
        use crate::run::Sample;
        use tern_model::{Measurement, State};
        let at = |k: u64, roll: f64, estimate: Option<f64>| Sample {
            t_s: k as f64 * 0.1,
            truth: State::new([roll, 0.0, 0.0], [0.0; 3]),
            measurement: Measurement::angles_only(k * 100_000, [roll + 0.01, 0.0, 0.0]),
            estimate: estimate.map(|r| State::new([r, 0.0, 0.0], [0.0; 3])),
            reference_rad: [0.5, 0.0, 0.0],
        };
        let ideal = RunRecord {
            samples: (0..6)
                .map(|k| at(k, 0.1 * k as f64, Some(0.1 * k as f64)))
                .collect(),
            rows: Vec::new(),
        };
        // Held level for a sample period, then the ideal's path one period late; the
        // estimate 0.02 rad high once it exists.
        let late = |k: u64| 0.1 * k.saturating_sub(1) as f64;
        let run = RunRecord {
            samples: (0..6)
                .map(|k| at(k, late(k), (k >= 2).then(|| late(k) + 0.02)))
                .collect(),
            rows: Vec::new(),
        };
        let m = RunMetrics::compute(&run, &ideal);
        // e = x − x_ideal = [0, −0.1, −0.1, −0.1, −0.1, −0.1]: RMS sqrt(5 · 0.01 / 6).
        assert!((m.tracking.rms_rad[0] - (0.05f64 / 6.0).sqrt()).abs() < 1e-12);
        assert!((m.tracking.max_abs_rad[0] - 0.1).abs() < 1e-12);
        // Four samples had an estimate, each 0.02 high.
        assert!((m.estimate.rms_rad[0] - 0.02).abs() < 1e-12);
        assert!(m.estimate.std_rad[0] < 1e-12);
        // Every sample's noise, 0.01.
        assert!((m.noise.rms_rad[0] - 0.01).abs() < 1e-12);
        // Against itself, no tracking error.
        assert_eq!(
            RunMetrics::compute(&ideal, &ideal).tracking.rms_rad,
            [0.0; 3]
        );
    }
}
