//! Zero-mean noise families, each parameterised by a variance.

use crate::params::{require_in, FieldError};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal, StudentT};
use serde::{Deserialize, Serialize};

/// The shape of a noise distribution (without its scale).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseFamily {
    /// Normal distribution.
    Gaussian,
    /// Student-t, heavy tailed.
    StudentT,
    /// Uniform on a symmetric interval.
    Uniform,
    /// Gaussian core with a fraction of uniform outliers.
    Outliers,
}

/// The largest variance a noise source may have (in its signal's squared unit).
pub const MAX_NOISE_VARIANCE: f64 = 1e4;

/// The largest half width of the outliers' uniform distribution.
pub const MAX_HALF_WIDTH: f64 = 1e4;

/// The largest Student-t degrees of freedom (beyond it, a Gaussian).
pub const MAX_DOF: f64 = 1e6;

/// A zero-mean noise source.
///
/// `variance` is in the squared unit of the signal it corrupts (rad² for angles, (rad/s)²
/// for rates). In TOML:
///
/// ```toml
/// family = "student_t"   # gaussian | student_t | uniform | outliers
/// variance = 0.02
/// dof = 4.0              # student_t only, > 2
/// ```
///
/// For `outliers`, `variance` is that of the Gaussian core; with probability `probability`
/// a sample is instead uniform on `[−half_width, half_width)` (default ±π).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "family", rename_all = "snake_case", deny_unknown_fields)]
pub enum NoiseSpec {
    /// Normal with the given variance.
    Gaussian {
        /// Variance.
        variance: f64,
    },
    /// Student-t with `dof` degrees of freedom, scaled to the given variance.
    StudentT {
        /// Variance (the t's scale is `sqrt(variance (dof − 2) / dof)`).
        variance: f64,
        /// Degrees of freedom, > 2 so that the variance exists.
        #[serde(default = "default_dof")]
        dof: f64,
    },
    /// Uniform on `[−a, a)` with `a = sqrt(3 variance)`.
    Uniform {
        /// Variance.
        variance: f64,
    },
    /// Gaussian with probability `1 − probability`, else uniform on `±half_width`.
    Outliers {
        /// Variance of the Gaussian core.
        variance: f64,
        /// Probability of an outlier, in [0, 1].
        probability: f64,
        /// Half width of the outliers' uniform distribution.
        #[serde(default = "default_half_width")]
        half_width: f64,
    },
}

fn default_dof() -> f64 {
    4.0
}

fn default_half_width() -> f64 {
    std::f64::consts::PI
}

impl Default for NoiseSpec {
    fn default() -> Self {
        NoiseSpec::Gaussian { variance: 0.0 }
    }
}

impl NoiseSpec {
    /// Gaussian noise of the given variance.
    pub fn gaussian(variance: f64) -> Self {
        NoiseSpec::Gaussian { variance }
    }

    /// The family of this spec.
    pub fn family(&self) -> NoiseFamily {
        match self {
            NoiseSpec::Gaussian { .. } => NoiseFamily::Gaussian,
            NoiseSpec::StudentT { .. } => NoiseFamily::StudentT,
            NoiseSpec::Uniform { .. } => NoiseFamily::Uniform,
            NoiseSpec::Outliers { .. } => NoiseFamily::Outliers,
        }
    }

    /// The variance parameter (of the core, for `outliers`).
    pub fn variance(&self) -> f64 {
        match *self {
            NoiseSpec::Gaussian { variance }
            | NoiseSpec::StudentT { variance, .. }
            | NoiseSpec::Uniform { variance }
            | NoiseSpec::Outliers { variance, .. } => variance,
        }
    }

    /// The same family with another variance parameter.
    pub fn with_variance(mut self, v: f64) -> Self {
        match &mut self {
            NoiseSpec::Gaussian { variance }
            | NoiseSpec::StudentT { variance, .. }
            | NoiseSpec::Uniform { variance }
            | NoiseSpec::Outliers { variance, .. } => *variance = v,
        }
        self
    }

    /// Validates every field; the error names the field. Variances and widths are bounded
    /// by [`MAX_NOISE_VARIANCE`] and [`MAX_HALF_WIDTH`], degrees of freedom by
    /// [`MAX_DOF`]: anything larger is not a sensor, and its square roots and products
    /// would overflow.
    pub fn validate(&self) -> Result<(), FieldError> {
        require_in("variance", self.variance(), 0.0, MAX_NOISE_VARIANCE)?;
        match *self {
            NoiseSpec::StudentT { dof, .. } => {
                if !(dof > 2.0 && dof <= MAX_DOF) {
                    return Err(FieldError::new(
                        "dof",
                        format!("must be in (2, {MAX_DOF:e}] (got {dof:?})"),
                    ));
                }
            }
            NoiseSpec::Outliers {
                probability,
                half_width,
                ..
            } => {
                require_in("probability", probability, 0.0, 1.0)?;
                if !(half_width > 0.0 && half_width <= MAX_HALF_WIDTH) {
                    return Err(FieldError::new(
                        "half_width",
                        format!("must be in (0, {MAX_HALF_WIDTH:e}] (got {half_width:?})"),
                    ));
                }
            }
            NoiseSpec::Gaussian { .. } | NoiseSpec::Uniform { .. } => {}
        }
        Ok(())
    }

    /// Draws one sample. A zero variance gives exactly 0 (except outliers, which still
    /// occur with their probability).
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        match *self {
            NoiseSpec::Gaussian { variance } => {
                let z: f64 = StandardNormal.sample(rng);
                variance.sqrt() * z
            }
            NoiseSpec::StudentT { variance, dof } => {
                if variance == 0.0 {
                    return 0.0;
                }
                let t = StudentT::new(dof).map(|d| d.sample(rng)).unwrap_or(0.0);
                (variance * (dof - 2.0) / dof).sqrt() * t
            }
            NoiseSpec::Uniform { variance } => {
                let a = (3.0 * variance).sqrt();
                if a > 0.0 && a.is_finite() {
                    rng.random_range(-a..a)
                } else {
                    0.0
                }
            }
            NoiseSpec::Outliers {
                variance,
                probability,
                half_width,
            } => {
                if rng.random::<f64>() < probability && half_width.is_finite() && half_width > 0.0 {
                    rng.random_range(-half_width..half_width)
                } else {
                    let z: f64 = StandardNormal.sample(rng);
                    variance.sqrt() * z
                }
            }
        }
    }

    /// The log density of an error `e` under this family, up to an additive constant that
    /// does not depend on `e` (what a likelihood needs). Never NaN for a finite `e` (−∞
    /// where an error is impossible, or so far out that its square overflows); requires a
    /// positive variance.
    pub fn log_likelihood(&self, e: f64) -> f64 {
        match *self {
            NoiseSpec::Gaussian { variance } => -0.5 * e * e / variance,
            NoiseSpec::StudentT { variance, dof } => {
                let s2 = variance * (dof - 2.0) / dof;
                -0.5 * (dof + 1.0) * (e * e / (dof * s2)).ln_1p()
            }
            NoiseSpec::Uniform { variance } => {
                // A flat top with steep Gaussian shoulders keeps every particle's weight
                // finite, so a filter matched to uniform noise cannot lose all particles.
                let a = (3.0 * variance).sqrt();
                let out = (e.abs() - a).max(0.0) / (0.05 * a);
                -0.5 * out * out
            }
            NoiseSpec::Outliers {
                variance,
                probability,
                half_width,
            } => outlier_log_density(variance, probability, half_width, e, false),
        }
    }

    /// The log-likelihood an observer weighs an error `e` by: [`Self::log_likelihood`],
    /// except that an outlier mixture's floor (where its probability is positive) reaches
    /// every error, not only those within `half_width`. Under the exact density a pitch
    /// sample beyond the edge (a pitch is measured on the line, so an outlier near ±π plus
    /// the angle itself can land there) would be explained by the core alone, and one such
    /// sample would pull a whole cloud to the edge; an observer that does not know where
    /// outliers come from learns nothing from a sample however far off.
    pub fn observer_log_likelihood(&self, e: f64) -> f64 {
        match *self {
            NoiseSpec::Outliers {
                variance,
                probability,
                half_width,
            } if probability > 0.0 => {
                outlier_log_density(variance, probability, half_width, e, true)
            }
            _ => self.log_likelihood(e),
        }
    }
}

/// `ln((1 − p) N(e; 0, v) + p / (2 w))`, the floor only within `±w` unless
/// `floor_everywhere`.
fn outlier_log_density(
    variance: f64,
    probability: f64,
    half_width: f64,
    e: f64,
    floor_everywhere: bool,
) -> f64 {
    let log_core = (1.0 - probability).max(1e-300).ln()
        - 0.5 * (2.0 * std::f64::consts::PI * variance).ln()
        - 0.5 * e * e / variance;
    let log_out = if floor_everywhere || e.abs() <= half_width {
        (probability / (2.0 * half_width)).max(1e-300).ln()
    } else {
        f64::NEG_INFINITY
    };
    let m = log_core.max(log_out);
    if m == f64::NEG_INFINITY {
        // Beyond the floor and so far out that the core's square overflows.
        return m;
    }
    m + ((log_core - m).exp() + (log_out - m).exp()).ln()
}

/// The Fisher information, 1/unit², that one sample of `signal + Σ parts` carries about the
/// signal (a location parameter): `∫ p′(e)² / p(e) de`, `p` the density of the sum of the
/// independent noise `parts`, computed numerically (the densities on a fine grid, convolved,
/// then differentiated). `on_circle` folds the sum onto `[−π, π)` first, as a wrapped angle
/// is measured (so outliers uniform on ±π have no edges). Infinite where the sum has a
/// point mass or no spread (every part of zero variance).
///
/// Closed forms it meets (tested): Gaussians add their variances, `1/Σσ²`; a Student-t of
/// `ν` degrees of freedom and scale `s` alone, `(ν + 1) / ((ν + 3) s²)`.
pub fn location_fisher_information(parts: &[NoiseSpec], on_circle: bool) -> f64 {
    use std::f64::consts::{PI, TAU};
    // The grid step: fine against the narrowest spread, 2π a whole number of steps.
    let spread = |n: &NoiseSpec| -> Option<f64> {
        match *n {
            NoiseSpec::Outliers {
                variance,
                probability,
                ..
            } if variance == 0.0 && probability < 1.0 => Some(0.0),
            NoiseSpec::Outliers {
                variance,
                half_width,
                ..
            } => Some(if variance > 0.0 {
                variance.sqrt()
            } else {
                half_width
            }),
            n if n.variance() == 0.0 => None,
            n => Some(n.variance().sqrt()),
        }
    };
    let spreads: Vec<f64> = parts.iter().filter_map(spread).collect();
    let narrowest = spreads.iter().copied().fold(f64::INFINITY, f64::min);
    if spreads.is_empty() || narrowest == 0.0 || !narrowest.is_finite() {
        return f64::INFINITY;
    }
    // The sum is at least as smooth as its widest smooth part: no finer grid than that
    // part's spread needs (a hair-thin outlier core beside a Gaussian would otherwise ask
    // for a grid whose convolutions take minutes).
    let smoothest = parts
        .iter()
        .filter(|n| matches!(n, NoiseSpec::Gaussian { .. } | NoiseSpec::StudentT { .. }))
        .map(|n| n.variance().sqrt())
        .fold(0.0, f64::max);
    let resolution = narrowest.max(smoothest / 10.0);
    let reach_of = |part: &NoiseSpec| -> f64 {
        match *part {
            NoiseSpec::Gaussian { variance } => 12.0 * variance.sqrt(),
            NoiseSpec::StudentT { variance, .. } => 60.0 * variance.sqrt(),
            NoiseSpec::Uniform { variance } => (3.0 * variance).sqrt(),
            NoiseSpec::Outliers {
                variance,
                half_width,
                ..
            } => half_width.max(12.0 * variance.sqrt()),
        }
        .min(4.0 * PI)
    };
    let mut steps_per_turn = ((TAU / (resolution / 40.0)).ceil() as usize).clamp(2_000, 200_000);
    // Bounded work whatever the parts: coarser until the convolutions cost at most
    // CONVOLUTION_BUDGET multiply-adds.
    const CONVOLUTION_BUDGET: f64 = 4e8;
    loop {
        let h = TAU / steps_per_turn as f64;
        let (mut len, mut cost) = (1.0, 0.0);
        for part in parts.iter().filter(|n| spread(n).is_some()) {
            let k = 2.0 * (reach_of(part) / h).ceil() + 1.0;
            cost += len * k;
            len += k - 1.0;
        }
        if cost <= CONVOLUTION_BUDGET || steps_per_turn <= 2_000 {
            break;
        }
        steps_per_turn = (steps_per_turn / 2).max(2_000);
    }
    let h = TAU / steps_per_turn as f64;
    let mut density: Vec<f64> = vec![1.0];
    for part in parts.iter().filter(|n| spread(n).is_some()) {
        let reach = reach_of(part);
        let half = (reach / h).ceil() as i64;
        let kernel: Vec<f64> = (-half..=half)
            .map(|j| {
                let e = j as f64 * h;
                match *part {
                    NoiseSpec::Uniform { variance } => {
                        f64::from(u8::from(e.abs() <= (3.0 * variance).sqrt()))
                    }
                    n => n.log_likelihood(e).exp(),
                }
            })
            .collect();
        let total: f64 = kernel.iter().sum();
        let mut out = vec![0.0; density.len() + kernel.len() - 1];
        for (i, a) in density.iter().enumerate() {
            if *a == 0.0 {
                continue;
            }
            for (j, b) in kernel.iter().enumerate() {
                out[i + j] += a * b / total;
            }
        }
        density = out;
    }
    if on_circle {
        let centre = (density.len() / 2) as i64;
        let mut folded = vec![0.0; steps_per_turn];
        for (i, v) in density.iter().enumerate() {
            let j = (i as i64 - centre).rem_euclid(steps_per_turn as i64) as usize;
            folded[j] += v;
        }
        density = folded;
    }
    let n = density.len();
    let at = |i: i64| -> f64 {
        if on_circle {
            density[i.rem_euclid(n as i64) as usize]
        } else if (0..n as i64).contains(&i) {
            density[i as usize]
        } else {
            0.0
        }
    };
    // Σ p h = 1 by construction; p′ by central differences.
    let mut info = 0.0;
    for i in 0..n as i64 {
        let p = at(i) / h;
        if p > 1e-300 {
            let dp = (at(i + 1) - at(i - 1)) / (2.0 * h * h);
            info += dp * dp / p * h;
        }
    }
    info
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn moments(spec: NoiseSpec, n: usize) -> (f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let xs: Vec<f64> = (0..n).map(|_| spec.sample(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        (mean, var)
    }

    #[test]
    fn every_family_has_the_variance_it_is_given() {
        for spec in [
            NoiseSpec::Gaussian { variance: 0.02 },
            NoiseSpec::StudentT {
                variance: 0.02,
                dof: 6.0,
            },
            NoiseSpec::Uniform { variance: 0.02 },
        ] {
            let (mean, var) = moments(spec, 400_000);
            assert!(mean.abs() < 2e-3, "{spec:?} mean {mean}");
            assert!((var / 0.02 - 1.0).abs() < 0.03, "{spec:?} var {var}");
        }
    }

    #[test]
    fn an_observers_outlier_floor_reaches_every_error() {
        let lik = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.05,
            half_width: std::f64::consts::PI,
        };
        let floor = (0.05 / std::f64::consts::TAU).ln();
        // Within the half width: the density itself, bit for bit.
        for e in [0.0, 0.3, -1.0, 3.0] {
            assert_eq!(lik.observer_log_likelihood(e), lik.log_likelihood(e));
        }
        // Beyond it: the floor (the core is long gone), where the density has the core only.
        for e in [3.2, -4.0, 10.0, 1e300] {
            let l = lik.observer_log_likelihood(e);
            assert!((l - floor).abs() < 1e-9, "{e}: {l} vs {floor}");
            assert!(lik.log_likelihood(e) < floor - 100.0, "{e}");
        }
        // Without outliers, no floor: the density's.
        let none = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.0,
            half_width: std::f64::consts::PI,
        };
        assert_eq!(none.observer_log_likelihood(4.0), none.log_likelihood(4.0));
        let g = NoiseSpec::gaussian(0.03);
        assert_eq!(g.observer_log_likelihood(4.0), g.log_likelihood(4.0));
    }

    #[test]
    fn outlier_mixture_has_the_mixture_variance() {
        // Var = (1 − p) σ² + p w²/3.
        let spec = NoiseSpec::Outliers {
            variance: 0.01,
            probability: 0.2,
            half_width: 3.0,
        };
        let (_, var) = moments(spec, 400_000);
        let expect = 0.8 * 0.01 + 0.2 * 9.0 / 3.0;
        assert!((var / expect - 1.0).abs() < 0.02, "{var} vs {expect}");
    }

    #[test]
    fn log_likelihoods_peak_at_zero_and_stay_finite() {
        for spec in [
            NoiseSpec::gaussian(0.03),
            NoiseSpec::StudentT {
                variance: 0.03,
                dof: 4.0,
            },
            NoiseSpec::Uniform { variance: 0.03 },
            NoiseSpec::Outliers {
                variance: 0.03,
                probability: 0.2,
                half_width: 3.0,
            },
        ] {
            let l0 = spec.log_likelihood(0.0);
            for e in [0.1, 0.5, 2.0, 10.0, 1e6] {
                let l = spec.log_likelihood(e);
                assert!(l.is_finite() || e > 3.0, "{spec:?} at {e}");
                assert!(l <= l0, "{spec:?} at {e}");
                assert_eq!(l, spec.log_likelihood(-e));
            }
        }
    }

    #[test]
    fn fisher_information_meets_its_closed_forms() {
        // Gaussians add their variances.
        let g = location_fisher_information(
            &[NoiseSpec::gaussian(0.01), NoiseSpec::gaussian(0.02)],
            false,
        );
        assert!((g * 0.03 - 1.0).abs() < 1e-4, "{g}");
        // On the circle a narrow Gaussian is the same.
        let c = location_fisher_information(&[NoiseSpec::gaussian(0.03)], true);
        assert!((c * 0.03 - 1.0).abs() < 1e-4, "{c}");
        // Student-t alone: (ν + 1) / ((ν + 3) s²).
        let (v, dof) = (0.02, 5.0);
        let t = location_fisher_information(&[NoiseSpec::StudentT { variance: v, dof }], false);
        let s2 = v * (dof - 2.0) / dof;
        let want = (dof + 1.0) / ((dof + 3.0) * s2);
        assert!((t / want - 1.0).abs() < 2e-3, "{t} vs {want}");
        // Outliers uniform on the whole circle only scale the core's information down.
        let mix = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.2,
            half_width: std::f64::consts::PI,
        };
        let m = location_fisher_information(&[mix], true);
        assert!(m < 1.0 / 0.03 && m > 0.5 / 0.03, "{m}");
        // A point mass carries everything.
        assert_eq!(
            location_fisher_information(&[NoiseSpec::gaussian(0.0)], false),
            f64::INFINITY
        );
    }

    #[test]
    fn invalid_specs_name_their_field() {
        let e = NoiseSpec::StudentT {
            variance: 0.1,
            dof: 2.0,
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "dof");
        let e = NoiseSpec::gaussian(f64::NAN).validate().unwrap_err();
        assert_eq!(e.field, "variance");
    }
}
