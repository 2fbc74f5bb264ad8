//! Whether the observer has lost the vehicle: per axis, the sum over the last [`SAMPLES`]
//! samples of the torque-bias companion's log predictive likelihood minus the observer's,
//! each prediction taken before the sample was, under the observer's robust angle likelihood
//! (a share of outliers expected).
//!
//! A torque the observer's model does not have makes it fall behind the vehicle sample after
//! sample, and the companion, whose model has a torque, predicts those samples better. An
//! outlier costs both predictions about the same under a likelihood with a floor, so
//! outliers nobody announced do not make the evidence; nor does Gaussian noise, where the
//! two predict alike.

/// Samples the evidence is summed over (3 s at the paper's 10 Hz): long enough that a
/// wrong companion's earlier misses still count against it when a few outliers happen to
/// land where it predicted.
pub const SAMPLES: usize = 30;

/// Summed log likelihood ratio beyond which the companion's model is taken to explain an
/// axis's recent samples better than the observer's: more than two samples' worth at the
/// most ([`MAX_SAMPLE_LOG_RATIO`]). Chosen by measurement at 10 Hz: at 5, two outliers that
/// landed where a wrong companion predicted made it in a few of 200 outlier flights; at 12
/// the PF's figures over 100 seeds of paper-1 and paper-2 (Gaussian, Student-t, uniform,
/// 20 % outliers) are unchanged, and the torque scenario is tracked within 13 % of an
/// always-on companion.
pub const LOST_LOG_RATIO: f64 = 12.0;

/// The most one sample's log likelihood ratio counts for, either way: about the default
/// robust likelihood's peak over its floor (ln 275). A sample beyond the floor's reach (a
/// pitch error beyond π, which the floor does not cover) otherwise counts as hundreds of
/// samples.
pub const MAX_SAMPLE_LOG_RATIO: f64 = 5.6;

/// The recent log likelihood ratios per axis (companion minus observer), a ring of
/// [`SAMPLES`].
#[derive(Debug, Clone, Default)]
pub struct Evidence {
    ratios: [[f64; SAMPLES]; 3],
    next: usize,
    len: usize,
}

impl Evidence {
    /// Takes one sample's log likelihood ratio per axis, within ±[`MAX_SAMPLE_LOG_RATIO`]
    /// (a non-finite one counts as 0).
    pub fn push(&mut self, log_ratio: [f64; 3]) {
        for (k, r) in log_ratio.iter().enumerate() {
            self.ratios[k][self.next] = if r.is_finite() {
                r.clamp(-MAX_SAMPLE_LOG_RATIO, MAX_SAMPLE_LOG_RATIO)
            } else {
                0.0
            };
        }
        self.next = (self.next + 1) % SAMPLES;
        self.len = (self.len + 1).min(SAMPLES);
    }

    /// The summed log likelihood ratio of axis `k` over the samples held.
    pub fn log_ratio(&self, k: usize) -> f64 {
        self.ratios[k][..self.len].iter().sum()
    }

    /// Whether the companion's model has predicted some axis's recent samples decisively
    /// better than the observer's ([`LOST_LOG_RATIO`]).
    pub fn observer_lost(&self) -> bool {
        (0..3).any(|k| self.log_ratio(k) > LOST_LOG_RATIO)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_only_the_last_samples() {
        let mut e = Evidence::default();
        assert!(!e.observer_lost());
        for _ in 0..SAMPLES {
            e.push([1.0, -1.0, f64::NAN]);
        }
        assert_eq!(e.log_ratio(0), SAMPLES as f64);
        assert_eq!(e.log_ratio(1), -(SAMPLES as f64));
        assert_eq!(e.log_ratio(2), 0.0);
        assert!(e.observer_lost());
        // Older samples drop out: after SAMPLES zeros nothing is left.
        for _ in 0..SAMPLES {
            e.push([0.0; 3]);
        }
        assert_eq!(e.log_ratio(0), 0.0);
        assert!(!e.observer_lost());
    }

    #[test]
    fn two_samples_are_not_enough() {
        let mut e = Evidence::default();
        e.push([1e6, -1e6, 0.0]);
        assert_eq!(e.log_ratio(0), MAX_SAMPLE_LOG_RATIO);
        assert_eq!(e.log_ratio(1), -MAX_SAMPLE_LOG_RATIO);
        e.push([1e6, 0.0, 0.0]);
        assert!(!e.observer_lost());
        e.push([1e6, 0.0, 0.0]);
        assert!(e.observer_lost());
    }
}
