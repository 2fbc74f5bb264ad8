//! A start that does not trust one sample blindly.
//!
//! An observer started from its first sample locks onto it, and with outliers nobody
//! announced that sample may be one (at 20 % outliers per angle, half of all flights start
//! with at least one wild angle). [`Start`] instead computes, per angle, the posterior of a
//! flat prior under the observer's own angle likelihood on a grid over the circle, from
//! every sample seen so far (the vehicle is held level at the hover split while it waits, so
//! the angles are taken as constant), and starts only once the posterior is *settled*: at
//! least [`SETTLED_MASS`] of it within [`WINDOW_SIGMA`] core standard deviations of its
//! mode. Under a Gaussian likelihood one sample settles it; under a robust one (a Gaussian
//! core with a floor for outliers, the PF's default, weighed by the observers here with a
//! floor of at least [`START_OUTLIER_SHARE`]) two agreeing samples do, and a wild sample is
//! outvoted by the next ones. After [`MAX_WAIT`] samples it starts regardless. The observer
//! then starts from the posterior near the mode (its mean and variance, or draws from it)
//! with every sample seen already in it; a particle filter also gives the share of the
//! posterior away from the mode particles of its own
//! ([`AnglePosterior::elsewhere_quantiles`]), so a start that had to guess between two modes
//! holds both.

use rand::Rng;
use tern_model::{wrap_pi, Measurement, NoiseSpec};

/// Share of the posterior that must lie near its mode for a start.
pub const SETTLED_MASS: f64 = 0.99;

/// Half width of the mode's neighbourhood, in core standard deviations of one sample.
pub const WINDOW_SIGMA: f64 = 4.0;

/// The longest wait, in samples.
pub const MAX_WAIT: usize = 8;

/// The fewest samples an observer with a robust likelihood starts on: its first estimate
/// comes with the second sample (or later, while the samples disagree).
pub const FIRST_ESTIMATE_SAMPLES: usize = 2;

/// The least share of outliers a start allows for under a robust likelihood (the filter's
/// own default share; a likelihood told of fewer outliers still starts as doubtfully). A
/// start that doubts more waits longer, with the vehicle held level, and the tracking error
/// counts that time. Measured over 40 seeds of paper-1 and paper-2 at 10 Hz, a 20 % share
/// against this one: tracking 14-20 % worse (under 20 % outliers nobody announced 47.5 and
/// 36.1 against 39.7 and 31.8 mrad; under Gaussian noise 31.7 and 24.8 against 27.7 and 23.2)
/// for an estimate error 8-9 % lower under outliers, over the fewer samples it is scored on
/// (`tern compare --scenario sitl/scenarios/paper-1.toml --scenario
/// sitl/scenarios/paper-2.toml --estimators pf --noise gaussian,outliers --seeds 40`).
pub const START_OUTLIER_SHARE: f64 = crate::particle::DEFAULT_OUTLIER_SHARE;

/// Grid cells over `[−π, π)`.
const CELLS: usize = 2048;

/// The posterior of one angle (near its mode).
#[derive(Debug, Clone, PartialEq)]
pub enum AnglePosterior {
    /// One sample under a Gaussian likelihood: that sample, that variance, exactly.
    Gaussian {
        /// The sample, rad.
        mean_rad: f64,
        /// The likelihood's variance, rad².
        variance_rad2: f64,
    },
    /// On the grid, near the mode.
    Grid {
        /// Cell centres, rad (unwrapped around the mode: contiguous).
        angles_rad: Vec<f64>,
        /// Their probabilities, summing to 1.
        probabilities: Vec<f64>,
        /// The rest of the posterior, away from the mode: cell centres (rad, in
        /// `[−π, π)`) and their shares of the *whole* posterior, summing to the share that
        /// lies away from the mode (at most `1 − SETTLED_MASS` once a start is settled).
        /// Another mode that the samples do not yet rule out sits here: two outliers that
        /// happen to agree outweigh one true sample, but not by much.
        elsewhere: Vec<(f64, f64)>,
    },
}

impl AnglePosterior {
    /// The posterior mean, rad.
    pub fn mean(&self) -> f64 {
        match self {
            AnglePosterior::Gaussian { mean_rad, .. } => *mean_rad,
            AnglePosterior::Grid {
                angles_rad,
                probabilities,
                ..
            } => angles_rad
                .iter()
                .zip(probabilities)
                .map(|(a, p)| a * p)
                .sum(),
        }
    }

    /// The posterior variance, rad².
    pub fn variance(&self) -> f64 {
        match self {
            AnglePosterior::Gaussian { variance_rad2, .. } => *variance_rad2,
            AnglePosterior::Grid {
                angles_rad,
                probabilities,
                ..
            } => {
                let m = self.mean();
                angles_rad
                    .iter()
                    .zip(probabilities)
                    .map(|(a, p)| (a - m).powi(2) * p)
                    .sum()
            }
        }
    }
}

impl AnglePosterior {
    /// The share of the posterior away from its mode (0 for a Gaussian one).
    pub fn elsewhere_share(&self) -> f64 {
        match self {
            AnglePosterior::Gaussian { .. } => 0.0,
            AnglePosterior::Grid { elsewhere, .. } => elsewhere.iter().map(|(_, p)| p).sum(),
        }
    }

    /// `round(n × share away from the mode)` angles (rad, in `[−π, π)`) that stand for that
    /// share among `n` draws: its quantiles at `(j + ½) / count`, so without randomness.
    /// A sampler that draws `n − count` of its values near the mode ([`Self::draw`]) and
    /// takes these for the rest holds the whole posterior, and, where less than half a
    /// draw's worth lies away from the mode, exactly the draws near the mode.
    pub fn elsewhere_quantiles(&self, n: usize) -> Vec<f64> {
        let AnglePosterior::Grid { elsewhere, .. } = self else {
            return Vec::new();
        };
        let share = self.elsewhere_share();
        let count = ((n as f64) * share).round() as usize;
        let count = count.min(n);
        let mut out = Vec::with_capacity(count);
        let mut cells = elsewhere.iter();
        let mut acc = 0.0;
        let mut cell = None;
        for j in 0..count {
            let target = (j as f64 + 0.5) / count as f64 * share;
            while acc <= target {
                match cells.next() {
                    Some(&(a, p)) => {
                        acc += p;
                        cell = Some(a);
                    }
                    None => break,
                }
            }
            if let Some(a) = cell {
                out.push(a);
            }
        }
        out
    }

    /// One draw: the Gaussian's, or a cell by its probability and then uniform within it.
    pub fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        match self {
            AnglePosterior::Gaussian {
                mean_rad,
                variance_rad2,
            } => mean_rad + NoiseSpec::gaussian(*variance_rad2).sample(rng),
            AnglePosterior::Grid {
                angles_rad,
                probabilities,
                ..
            } => {
                let u: f64 = rng.random();
                let mut acc = 0.0;
                let mut pick = angles_rad.len().saturating_sub(1);
                for (i, p) in probabilities.iter().enumerate() {
                    acc += p;
                    if u < acc {
                        pick = i;
                        break;
                    }
                }
                let v: f64 = rng.random();
                angles_rad[pick] + (v - 0.5) * std::f64::consts::TAU / CELLS as f64
            }
        }
    }
}

/// The samples seen while waiting to start.
#[derive(Debug, Clone, Default)]
pub struct Start {
    seen: Vec<[f64; 3]>,
    /// The measured body rates of the samples seen (those that carry them), rad/s, kept
    /// after a start until the next sample is offered ([`Self::doubtful_rates`]).
    rates: Vec<[f64; 3]>,
    /// Whether the last offer started the observer.
    started: bool,
}

impl Start {
    /// Forgets the samples seen.
    pub fn clear(&mut self) {
        self.seen.clear();
        self.rates.clear();
        self.started = false;
    }

    /// The gyro axes a start just made is not to take from its last sample: per axis
    /// (roll, pitch, yaw rate), `Some(median of the rates seen)` where the last sample's
    /// rate and the one before it differ by more than [`WINDOW_SIGMA`] standard deviations
    /// of a difference of two samples of a gyro of variance `variance_rad2_s2`, (rad/s)²;
    /// `None` where they agree or one sample is all there is. While the observer waits the
    /// vehicle is held level and its rates barely change, so two samples that disagree hold
    /// a spike of the gyro's, and which one it is only the next samples tell: the observer
    /// starts that rate wide, around the median, for them to settle. All `None` before a
    /// start.
    pub fn doubtful_rates(&self, variance_rad2_s2: f64) -> [Option<f64>; 3] {
        let n = self.rates.len();
        if !self.started || n < 2 {
            return [None; 3];
        }
        let limit = WINDOW_SIGMA * (2.0 * variance_rad2_s2).sqrt();
        std::array::from_fn(|k| {
            ((self.rates[n - 1][k] - self.rates[n - 2][k]).abs() > limit).then(|| {
                let mut v: Vec<f64> = self.rates.iter().map(|r| r[k]).collect();
                v.sort_by(f64::total_cmp);
                if n % 2 == 1 {
                    v[n / 2]
                } else {
                    0.5 * (v[n / 2 - 1] + v[n / 2])
                }
            })
        })
    }

    /// Offers the valid sample `m`, weighed by the angle likelihood `lik`. Returns each
    /// angle's posterior near its mode once every angle is settled (or the wait is over),
    /// with `m` in it; `None` while the observer must wait (`m` is kept).
    pub fn offer(&mut self, m: &Measurement, lik: &NoiseSpec) -> Option<[AnglePosterior; 3]> {
        if self.started {
            self.clear();
        }
        if let Some(r) = m.rates_rad_s {
            self.rates.push(r);
        }
        if let NoiseSpec::Gaussian { variance } = *lik {
            // One sample settles a Gaussian posterior, which is the sample itself.
            self.seen.clear();
            self.started = true;
            return Some(m.euler_rad.map(|a| AnglePosterior::Gaussian {
                mean_rad: a,
                variance_rad2: variance,
            }));
        }
        self.seen.push(m.euler_rad);
        let sigma = lik.variance().sqrt();
        let posteriors: [(AnglePosterior, f64); 3] = std::array::from_fn(|k| {
            let angle = self.seen.iter().map(|s| s[k]);
            posterior(angle, k != 1, lik, sigma, Elsewhere::Keep)
        });
        let settled = posteriors.iter().all(|(_, mass)| *mass >= SETTLED_MASS);
        if !(settled || self.seen.len() >= MAX_WAIT) {
            return None;
        }
        self.seen.clear();
        self.started = true;
        Some(posteriors.map(|(p, _)| p))
    }
}

/// The observer's angle likelihood `lik` as its start weighs it: an outlier mixture's share
/// raised to at least [`START_OUTLIER_SHARE`], other families as they are.
pub(crate) fn start_likelihood(lik: &NoiseSpec) -> NoiseSpec {
    match *lik {
        NoiseSpec::Outliers {
            variance,
            probability,
            half_width,
        } => NoiseSpec::Outliers {
            variance,
            probability: probability.max(START_OUTLIER_SHARE),
            half_width,
        },
        other => other,
    }
}

/// Width of a grid cell, rad.
const CELL_RAD: f64 = std::f64::consts::TAU / CELLS as f64;

/// Centre of grid cell `c`, rad.
fn cell_centre(c: usize) -> f64 {
    -std::f64::consts::PI + (c as f64 + 0.5) * CELL_RAD
}

/// The posterior of an angle on the grid given `samples` (flat prior, likelihood `lik`),
/// unnormalised with 1 at its mode, the mode cell and the total; `None` where every cell is
/// impossible.
fn grid(
    samples: impl Iterator<Item = f64> + Clone,
    circular: bool,
    lik: &NoiseSpec,
) -> Option<(Vec<f64>, usize, f64)> {
    let log_p: Vec<f64> = (0..CELLS)
        .map(|c| {
            let a = cell_centre(c);
            samples
                .clone()
                .map(|z| {
                    let d = if circular { wrap_pi(z - a) } else { z - a };
                    lik.observer_log_likelihood(d)
                })
                .sum()
        })
        .collect();
    let (mode, max) = log_p
        .iter()
        .enumerate()
        .fold((0, f64::NEG_INFINITY), |best, (i, &l)| {
            if l > best.1 {
                (i, l)
            } else {
                best
            }
        });
    if !max.is_finite() {
        return None;
    }
    let p: Vec<f64> = log_p.iter().map(|l| (l - max).exp()).collect();
    let total = p.iter().sum();
    Some((p, mode, total))
}

/// The posterior of a constant offset given `innovations` (flat prior, likelihood `lik`):
/// its mean near the mode, the share of it near the mode (as [`Start`] judges a start) and
/// the share within `limit_rad` of zero; `None` where no offset explains them.
pub(crate) fn offset_posterior(
    innovations: impl Iterator<Item = f64> + Clone,
    circular: bool,
    lik: &NoiseSpec,
    limit_rad: f64,
) -> Option<(f64, f64, f64)> {
    let (p, mode, total) = grid(innovations, circular, lik)?;
    let (near_mode, mass) = window(&p, mode, lik.variance().sqrt(), circular);
    let zero: f64 = p
        .iter()
        .enumerate()
        .filter(|(c, _)| cell_centre(*c).abs() <= limit_rad)
        .map(|(_, q)| q)
        .sum();
    Some((near_mode.mean(), mass / total, zero / total))
}

/// The posterior mean of a constant angle given `samples` (flat prior, likelihood `lik`),
/// where its posterior is settled as a start's must be; `None` where the samples do not
/// agree on one angle.
pub fn settled_mean(
    samples: impl Iterator<Item = f64> + Clone,
    circular: bool,
    lik: &NoiseSpec,
) -> Option<f64> {
    let sigma = lik.variance().sqrt();
    let (p, mass) = posterior(samples, circular, lik, sigma, Elsewhere::Drop);
    (mass >= SETTLED_MASS).then(|| p.mean())
}

/// Whether a posterior keeps its part away from the mode ([`AnglePosterior::elsewhere_quantiles`]):
/// a start draws particles from it, a settled mean has no use for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Elsewhere {
    Keep,
    Drop,
}

/// The posterior of an angle given `samples` (flat prior, likelihood `lik`) near its mode
/// (and, kept, the part away from it), and the share of it near the mode.
fn posterior(
    samples: impl Iterator<Item = f64> + Clone,
    circular: bool,
    lik: &NoiseSpec,
    sigma: f64,
    keep: Elsewhere,
) -> (AnglePosterior, f64) {
    let Some((p, mode, total)) = grid(samples.clone(), circular, lik) else {
        // Every cell impossible (samples far off the circle, where only a pitch can be): the
        // samples' medoid, never settled.
        let medoid = tern_model::angle_medoid(samples, circular);
        return (
            AnglePosterior::Gaussian {
                mean_rad: medoid,
                variance_rad2: sigma * sigma,
            },
            0.0,
        );
    };
    let (mut near_mode, near) = window(&p, mode, sigma, circular);
    if let (AnglePosterior::Grid { elsewhere: e, .. }, Elsewhere::Keep) = (&mut near_mode, keep) {
        *e = elsewhere(&p, total, mode, sigma, circular);
    }
    (near_mode, near / total)
}

/// The posterior `p` (unnormalised, on the grid) within [`WINDOW_SIGMA`] standard
/// deviations of cell `mode`, normalised, and its unnormalised mass there.
fn window(p: &[f64], mode: usize, sigma: f64, circular: bool) -> (AnglePosterior, f64) {
    let h = CELL_RAD;
    let half = window_half_cells(sigma);
    let mut angles = Vec::with_capacity(2 * half as usize + 1);
    let mut probs = Vec::with_capacity(2 * half as usize + 1);
    for j in -half..=half {
        let c = mode as i64 + j;
        let cell = if circular {
            c.rem_euclid(CELLS as i64) as usize
        } else if (0..CELLS as i64).contains(&c) {
            c as usize
        } else {
            continue;
        };
        angles.push(cell_centre(mode) + j as f64 * h);
        probs.push(p[cell]);
    }
    let near: f64 = probs.iter().sum();
    for q in &mut probs {
        *q /= near;
    }
    (
        AnglePosterior::Grid {
            angles_rad: angles,
            probabilities: probs,
            elsewhere: Vec::new(),
        },
        near,
    )
}

/// Half the width of the mode's neighbourhood, in cells, for core standard deviation
/// `sigma`.
fn window_half_cells(sigma: f64) -> i64 {
    ((WINDOW_SIGMA * sigma / CELL_RAD).ceil() as i64).min(CELLS as i64 / 2 - 1)
}

/// The cells of the posterior `p` (unnormalised, on the grid, `total` its sum) outside the
/// window around cell `mode` that [`window`] keeps, with their shares of the whole; cells
/// below [`ELSEWHERE_NEGLIGIBLE`] of the whole are left out.
fn elsewhere(p: &[f64], total: f64, mode: usize, sigma: f64, circular: bool) -> Vec<(f64, f64)> {
    let half = window_half_cells(sigma);
    (0..CELLS)
        .filter(|&c| {
            let j = c as i64 - mode as i64;
            let j = if circular {
                (j + CELLS as i64 / 2).rem_euclid(CELLS as i64) - CELLS as i64 / 2
            } else {
                j
            };
            j.abs() > half
        })
        .map(|c| (cell_centre(c), p[c] / total))
        .filter(|&(_, q)| q >= ELSEWHERE_NEGLIGIBLE)
        .collect()
}

/// A cell's share of the posterior below which it is left out of the part away from the
/// mode: a million particles would not draw it once.
const ELSEWHERE_NEGLIGIBLE: f64 = 1e-9;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn sample(a: [f64; 3]) -> Measurement {
        Measurement::angles_only(0, a)
    }

    fn gyro_sample(k: u64, rates: Option<[f64; 3]>) -> Measurement {
        Measurement {
            time_us: k * 100_000,
            euler_rad: [0.1, -0.2, 0.3],
            rates_rad_s: rates,
        }
    }

    /// Per gyro axis, two samples that disagree by more than WINDOW_SIGMA standard
    /// deviations of their difference are a doubt, answered with their median; agreeing
    /// ones, a lone one and a gyro-less start none; the next offer forgets them.
    #[test]
    fn a_start_doubts_a_rate_whose_last_two_samples_disagree() {
        let v: f64 = 1e-4;
        let limit = WINDOW_SIGMA * (2.0 * v).sqrt();
        let mut s = Start::default();
        assert_eq!(s.doubtful_rates(v), [None; 3], "before any start");
        assert!(s
            .offer(&gyro_sample(0, Some([0.0, 0.0, 0.0])), &robust())
            .is_none());
        let started = s.offer(
            &gyro_sample(1, Some([0.9 * limit, 1.1 * limit, -1.1 * limit])),
            &robust(),
        );
        assert!(started.is_some());
        let d = s.doubtful_rates(v);
        assert_eq!(d[0], None);
        assert!((d[1].unwrap() - 0.55 * limit).abs() < 1e-12, "{d:?}");
        assert!((d[2].unwrap() + 0.55 * limit).abs() < 1e-12, "{d:?}");
        // A Gaussian likelihood starts on one sample: nothing to doubt it by.
        assert!(s
            .offer(&gyro_sample(2, Some([1.0; 3])), &NoiseSpec::gaussian(0.03))
            .is_some());
        assert_eq!(s.doubtful_rates(v), [None; 3]);
        // Without a gyro there are no rates to doubt.
        let mut s = Start::default();
        s.offer(&gyro_sample(0, None), &robust());
        assert!(s.offer(&gyro_sample(1, None), &robust()).is_some());
        assert_eq!(s.doubtful_rates(v), [None; 3]);
    }

    /// The median of every rate seen, so that of three samples the odd one is outvoted.
    #[test]
    fn a_doubted_rate_is_the_median_of_the_samples_seen() {
        let mut s = Start::default();
        let lik = robust();
        // An angle far off in the second sample keeps the start waiting for a third.
        let mut m = gyro_sample(1, Some([0.0, 0.5, 0.0]));
        m.euler_rad[0] = 2.5;
        s.offer(&gyro_sample(0, Some([0.0, 0.0, 0.0])), &lik);
        assert!(s.offer(&m, &lik).is_none(), "waits");
        assert!(s
            .offer(&gyro_sample(2, Some([0.02, 0.0, 1.0])), &lik)
            .is_some());
        let d = s.doubtful_rates(1e-4);
        // Roll: 0.02 then 0.0 agree (the limit is 0.057 rad/s).
        assert_eq!(d[0], None, "{d:?}");
        // Pitch: 0.0, 0.5, 0.0; yaw: 0.0, 0.0, 1.0. The odd one out either way.
        assert_eq!(d[1], Some(0.0), "{d:?}");
        assert_eq!(d[2], Some(0.0), "{d:?}");
    }

    fn robust() -> NoiseSpec {
        NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.05,
            half_width: std::f64::consts::PI,
        }
    }

    #[test]
    fn a_gaussian_likelihood_starts_at_once_on_the_sample() {
        let mut s = Start::default();
        let p = s
            .offer(&sample([0.1, 0.2, 3.1]), &NoiseSpec::gaussian(0.03))
            .unwrap();
        for (k, want) in [0.1, 0.2, 3.1].into_iter().enumerate() {
            assert_eq!(p[k].mean(), want);
            assert_eq!(p[k].variance(), 0.03);
        }
    }

    #[test]
    fn the_grid_posterior_of_a_gaussian_core_is_that_gaussian() {
        // A robust likelihood whose floor is negligible, one sample, on the grid: mean
        // and variance of N(z, v) truncated at 4 σ.
        let lik = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 1e-12,
            half_width: std::f64::consts::PI,
        };
        let mut s = Start::default();
        let p = s.offer(&sample([0.4, -0.3, -3.1]), &lik).unwrap();
        for (k, want) in [0.4, -0.3, -3.1].into_iter().enumerate() {
            assert!(
                wrap_pi(p[k].mean() - want).abs() < 1e-3,
                "{k}: {}",
                p[k].mean()
            );
            assert!(
                (p[k].variance() / 0.03 - 1.0).abs() < 0.01,
                "{}",
                p[k].variance()
            );
        }
    }

    #[test]
    fn a_robust_likelihood_waits_for_two_agreeing_samples_and_averages_them() {
        let mut s = Start::default();
        assert!(s.offer(&sample([0.1, 0.2, 3.1]), &robust()).is_none());
        // Yaw agrees across ±π.
        let p = s.offer(&sample([0.3, 0.0, -3.1]), &robust()).unwrap();
        assert!((p[0].mean() - 0.2).abs() < 0.01, "{}", p[0].mean());
        assert!((p[1].mean() - 0.1).abs() < 0.01, "{}", p[1].mean());
        assert!(wrap_pi(p[2].mean() - std::f64::consts::PI).abs() < 0.01);
        // Two samples' worth: half the variance.
        assert!(
            (p[0].variance() / 0.015 - 1.0).abs() < 0.05,
            "{}",
            p[0].variance()
        );
    }

    #[test]
    fn a_wild_first_sample_is_outvoted() {
        let mut s = Start::default();
        assert!(s.offer(&sample([2.5, 0.0, 0.0]), &robust()).is_none());
        assert!(s.offer(&sample([0.05, 0.01, 0.02]), &robust()).is_none());
        let p = s.offer(&sample([-0.05, 0.0, 0.0]), &robust()).unwrap();
        assert!(p[0].mean().abs() < 0.02, "{}", p[0].mean());
    }

    #[test]
    fn a_start_on_an_agreeing_pair_keeps_the_lone_samples_mode_elsewhere() {
        // Two rolls that agree and one true one between them: under a 5 % floor the pair's
        // mode holds all but about 1 / 190 of the posterior (the pair's two core densities
        // against one; each side pays one floor), and what is left sits at the lone sample.
        let mut s = Start::default();
        assert!(s.offer(&sample([1.2, 0.0, 0.0]), &robust()).is_none());
        assert!(s.offer(&sample([0.0, 0.01, 0.02]), &robust()).is_none());
        let p = s.offer(&sample([1.25, 0.0, 0.0]), &robust()).unwrap();
        assert!((p[0].mean() - 1.225).abs() < 0.02, "{}", p[0].mean());
        let share = p[0].elsewhere_share();
        assert!((0.002..0.01).contains(&share), "{share}");
        let away = p[0].elsewhere_quantiles(1000);
        assert_eq!(away.len(), (1000.0 * share).round() as usize);
        assert!(away.iter().all(|a| a.abs() < 0.5), "{away:?}");
        // The quantiles are in order and spread over the lone mode, not piled on one cell.
        assert!(away.windows(2).all(|w| w[0] < w[1]), "{away:?}");
        // Pitch and yaw agreed throughout: nothing worth a particle away from their modes.
        for k in [1, 2] {
            assert!(p[k].elsewhere_quantiles(1000).is_empty());
        }
        // A Gaussian posterior has nothing elsewhere.
        let g = AnglePosterior::Gaussian {
            mean_rad: 0.0,
            variance_rad2: 0.03,
        };
        assert_eq!(g.elsewhere_share(), 0.0);
        assert!(g.elsewhere_quantiles(1000).is_empty());
    }

    #[test]
    fn it_never_waits_past_the_last_sample_it_keeps() {
        let mut s = Start::default();
        let lik = NoiseSpec::Outliers {
            variance: 1e-4,
            probability: 0.5,
            half_width: std::f64::consts::PI,
        };
        for i in 0..MAX_WAIT {
            // Every sample far from every other.
            let started = s.offer(&sample([i as f64 * 0.7 - 2.5, 0.0, 0.0]), &lik);
            assert_eq!(started.is_some(), i + 1 == MAX_WAIT, "sample {i}");
        }
    }

    #[test]
    fn samples_that_say_nothing_never_settle_it() {
        // A pitch far beyond any angle: under the robust floor every cell explains it
        // equally, so the pitch never settles, and the start after the wait is an angle.
        let mut s = Start::default();
        let far = sample([0.0, 1e300, 0.0]);
        for i in 0..MAX_WAIT {
            let p = s.offer(&far, &robust());
            assert_eq!(p.is_some(), i + 1 == MAX_WAIT, "sample {i}");
            if let Some(p) = p {
                assert!(p[1].mean().abs() <= std::f64::consts::PI, "{}", p[1].mean());
                assert!(p[0].mean().abs() < 0.01, "{}", p[0].mean());
            }
        }
    }

    #[test]
    fn without_a_floor_samples_no_cell_can_explain_start_on_their_medoid() {
        let lik = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.0,
            half_width: std::f64::consts::PI,
        };
        let mut s = Start::default();
        let far = sample([0.0, 1e300, 0.0]);
        for i in 0..MAX_WAIT {
            let p = s.offer(&far, &lik);
            assert_eq!(p.is_some(), i + 1 == MAX_WAIT, "sample {i}");
            if let Some(p) = p {
                assert_eq!(p[1].mean(), 1e300);
            }
        }
    }

    #[test]
    fn a_settled_mean_is_where_the_samples_agree_and_none_where_they_scatter() {
        let lik = robust();
        let m = settled_mean([0.5, 0.52, 2.9, 0.48].into_iter(), true, &lik).unwrap();
        assert!((m - 0.5).abs() < 0.02, "{m}");
        assert_eq!(
            settled_mean([2.9, -1.1, 2.9, -1.1].into_iter(), true, &lik),
            None
        );
    }

    #[test]
    fn draws_follow_the_posterior() {
        let p = AnglePosterior::Grid {
            angles_rad: vec![0.0, 1.0],
            probabilities: vec![0.25, 0.75],
            elsewhere: Vec::new(),
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = 20_000;
        let ones = (0..n).filter(|_| p.draw(&mut rng) > 0.5).count();
        assert!((ones as f64 / n as f64 - 0.75).abs() < 0.01, "{ones}");
        assert!((p.mean() - 0.75).abs() < 1e-12);
        let g = AnglePosterior::Gaussian {
            mean_rad: 1.0,
            variance_rad2: 0.04,
        };
        let m = (0..n).map(|_| g.draw(&mut rng)).sum::<f64>() / n as f64;
        assert!((m - 1.0).abs() < 0.01, "{m}");
    }
}
