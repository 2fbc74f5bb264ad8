//! A torque that begins in flight, found from the angles alone.
//!
//! A filter that has flown for a while has pinned its torque down: a torque that begins
//! then (a payload that shifts, an arm that bends) is, to it, far outside what it allows
//! for, and every sample after it lands further off its prediction. A robust filter takes
//! those samples for outliers, and the vehicle, whose controller flies on that filter, turns
//! away under the torque. With a gyro the rate's run beyond the gate tells it
//! ([`crate::GYRO_RUN`]); from the angles alone the innovations tell it by their shape: a
//! constant angular acceleration from an onset time `t₀` leaves the angle off its prediction
//! by `½ a (t − t₀)²`, growing sample after sample.
//!
//! [`Onset`] keeps each angle's recent innovations (sample − prediction, before the update)
//! and, when the newest is beyond [`LOOK_SIGMA`], fits that shape to them: for each onset
//! among the recent samples, the acceleration by least squares over the samples after it,
//! those beyond [`TRIM_SIGMA`] of the fit left out once (outliers nobody announced), and the
//! log likelihood ratio of the fit against no torque under the filter's robust angle
//! likelihood (so that an outlier counts for at most its floor). An onset is found where that
//! ratio, summed over the angles (one torque from one onset reaches each of them through the
//! kinematics), exceeds [`FOUND_LOG_RATIO`], each angle's fit borne out by at least
//! [`MIN_SUPPORT`] samples: the filter then takes the acceleration, the rate it built up and
//! the angle it moved, and forgets the innovations.

use tern_model::NoiseSpec;

/// Innovations remembered per axis (at sample rates above 24 Hz they, not [`WINDOW_S`],
/// bound how far back an onset is looked for).
pub const REMEMBERED: usize = 24;

/// The longest time an onset is looked for before the newest sample, s.
pub const WINDOW_S: f64 = 1.0;

/// An innovation beyond this many core standard deviations makes the filter look.
pub const LOOK_SIGMA: f64 = 2.0;

/// A sample beyond this many core standard deviations of the fit is left out of it.
pub const TRIM_SIGMA: f64 = 3.0;

/// The fewest samples after the onset, within [`TRIM_SIGMA`] of the fit, that bear it out.
pub const MIN_SUPPORT: usize = 4;

/// Log likelihood ratio (fit against no torque, summed over the angles) beyond which an
/// onset is found.
pub const FOUND_LOG_RATIO: f64 = 20.0;

/// An onset found: when it was, and what it did to each angle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Found {
    /// Time from the onset to the newest sample, s.
    pub since_s: f64,
    /// The angles' acceleration since the onset (roll, pitch, yaw), rad/s².
    pub accel_rad_s2: [f64; 3],
    /// Its variance per angle, (rad/s²)².
    pub accel_var: [f64; 3],
}

/// The recent innovations of each angle, with their times.
#[derive(Debug, Clone)]
pub struct Onset {
    t_s: [f64; REMEMBERED],
    y_rad: [[f64; REMEMBERED]; 3],
    len: usize,
    at: usize,
    /// The time of the last onset found, s: none is looked for within [`WINDOW_S`] of it
    /// (the filter is still taking that one in).
    found_s: Option<f64>,
}

impl Default for Onset {
    fn default() -> Self {
        Self {
            t_s: [0.0; REMEMBERED],
            y_rad: [[0.0; REMEMBERED]; 3],
            len: 0,
            at: 0,
            found_s: None,
        }
    }
}

impl Onset {
    /// Forgets every innovation.
    pub fn clear(&mut self) {
        self.len = 0;
        self.found_s = None;
    }

    /// Remembers the innovations `y_rad` (sample − prediction, roll and yaw wrapped to ±π,
    /// pitch on the line) of a sample at `t_s` and looks
    /// for an onset where one of them is beyond [`LOOK_SIGMA`] times `predicted_sd_rad`
    /// (the filter's own spread of that innovation): `Some` where one is found (the
    /// innovations are then forgotten). An onset needs an acceleration within
    /// `max_accel_rad_s2` on every angle: a fit beyond what a torque could do is outliers
    /// that happened to line up.
    pub fn push_and_look(
        &mut self,
        t_s: f64,
        y_rad: [f64; 3],
        predicted_sd_rad: [f64; 3],
        lik: &NoiseSpec,
        max_accel_rad_s2: f64,
    ) -> Option<Found> {
        if self.len > 0 && t_s <= self.t_s[self.at] {
            // Not newer than the last: a clock that went back; start over.
            self.clear();
        }
        self.at = (self.at + 1) % REMEMBERED;
        self.t_s[self.at] = t_s;
        for k in 0..3 {
            self.y_rad[k][self.at] = y_rad[k];
        }
        self.len = (self.len + 1).min(REMEMBERED);
        let sigma = lik.variance().sqrt();
        let far = (0..3).any(|k| y_rad[k].abs() > LOOK_SIGMA * predicted_sd_rad[k].max(sigma));
        let settled = self.found_s.is_none_or(|f| t_s - f > WINDOW_S);
        if !(sigma > 0.0 && far && settled) {
            return None;
        }
        let found = self
            .look(lik, sigma)
            .filter(|f| f.accel_rad_s2.iter().all(|a| a.abs() <= max_accel_rad_s2));
        if found.is_some() {
            self.len = 0;
            self.found_s = Some(t_s);
        }
        found
    }

    /// The `j`-th newest (0: the newest) time and innovations.
    fn get(&self, j: usize) -> (f64, [f64; 3]) {
        let i = (self.at + REMEMBERED - j) % REMEMBERED;
        (self.t_s[i], std::array::from_fn(|k| self.y_rad[k][i]))
    }

    fn look(&self, lik: &NoiseSpec, sigma: f64) -> Option<Found> {
        let now = self.t_s[self.at];
        // Newest first.
        let mut samples = [(0.0, [0.0; 3]); REMEMBERED];
        let mut n = 0;
        for j in 0..self.len {
            let s = self.get(j);
            if now - s.0 > WINDOW_S {
                break;
            }
            samples[n] = s;
            n += 1;
        }
        let samples = &samples[..n];
        // The best onset: its log ratio, time and each angle's fit. The onset is at an
        // older sample's time: that sample and those before it saw no torque.
        let mut best: Option<(f64, f64, [Option<Fit>; 3])> = None;
        for &(t0, _) in samples.iter().skip(MIN_SUPPORT) {
            let fits = std::array::from_fn(|k| fit(samples, t0, k, lik, sigma));
            // One torque from one onset: each angle's evidence adds (an angle that the fit
            // leaves worse off counts for nothing).
            let ratio: f64 = fits.iter().flatten().map(|(_, _, r)| r.max(0.0)).sum();
            if ratio > FOUND_LOG_RATIO && best.is_none_or(|(r, _, _)| ratio > r) {
                best = Some((ratio, t0, fits));
            }
        }
        let (_, t0, fits) = best?;
        // Every angle from the same onset, with the spread its fit leaves: the torque
        // reaches every angle through the kinematics, if less on some (an angle without a
        // fit of its own takes none).
        let fit_or_none = |k: usize| fits[k].map_or((0.0, 0.0), |(a, v, _)| (a, v));
        Some(Found {
            since_s: now - t0,
            accel_rad_s2: std::array::from_fn(|k| fit_or_none(k).0),
            accel_var: std::array::from_fn(|k| fit_or_none(k).1),
        })
    }
}

/// One angle's fit from an onset: its acceleration (rad/s²), that acceleration's variance
/// ((rad/s²)²), and the fit's log likelihood ratio against no torque.
type Fit = (f64, f64, f64);

/// The acceleration of angle `k` from an onset at `t0` that fits `samples` (newest first),
/// its variance, and the log likelihood ratio of the fit against no torque; `None` where
/// fewer than [`MIN_SUPPORT`] samples after the onset bear it out.
fn fit(samples: &[(f64, [f64; 3])], t0: f64, k: usize, lik: &NoiseSpec, sigma: f64) -> Option<Fit> {
    let after = samples.iter().filter(|(t, _)| *t > t0);
    let shape = |t: f64| 0.5 * (t - t0) * (t - t0);
    let lsq = |keep: &dyn Fn(f64, f64) -> bool| {
        let (mut gy, mut gg, mut n) = (0.0, 0.0, 0usize);
        for (t, y) in after.clone() {
            let g = shape(*t);
            if keep(g, y[k]) {
                gy += g * y[k];
                gg += g * g;
                n += 1;
            }
        }
        (gg > 0.0).then(|| (gy / gg, gg, n))
    };
    let (a0, _, _) = lsq(&|_, _| true)?;
    let (a, gg, n) = lsq(&|g, y| (y - a0 * g).abs() <= TRIM_SIGMA * sigma)?;
    if n < MIN_SUPPORT {
        return None;
    }
    let ratio: f64 = after
        .map(|(t, y)| {
            lik.observer_log_likelihood(y[k] - a * shape(*t)) - lik.observer_log_likelihood(y[k])
        })
        .sum();
    Some((a, sigma * sigma / gg, ratio))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn lik() -> NoiseSpec {
        NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.05,
            half_width: std::f64::consts::PI,
        }
    }

    /// Flies `samples` at 10 Hz of noise (σ of `lik`) plus, from `onset_s`, `½ a t²` on
    /// each angle (`a` rad/s² per angle); returns the first onset found and the sample it
    /// was found at.
    fn fly(a: [f64; 3], onset_s: f64, samples: usize, seed: u64) -> Option<(usize, Found)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = NoiseSpec::gaussian(0.03);
        let mut o = Onset::default();
        for i in 0..samples {
            let t = i as f64 * 0.1;
            let dt = (t - onset_s).max(0.0);
            let y = std::array::from_fn(|k| 0.5 * a[k] * dt * dt + noise.sample(&mut rng));
            if let Some(f) = o.push_and_look(t, y, [0.0; 3], &lik(), 15.0) {
                return Some((i, f));
            }
        }
        None
    }

    #[test]
    fn a_constant_acceleration_from_an_onset_is_found_within_about_a_second() {
        // 3 rad/s² from 5.05 s (0.02 N·m on the default vehicle's roll) on one angle alone:
        // found within eleven samples, the swing then a few tenths of a radian. At that point the onset and the
        // acceleration trade against each other in the fit: the acceleration is known to
        // within a factor of about two, the onset to within half a second.
        for seed in 0..20 {
            let (i, f) = fly([3.0, 0.0, 0.0], 5.05, 100, seed).expect("found");
            let found_at_s = i as f64 * 0.1;
            assert!(
                (5.05..6.15).contains(&found_at_s),
                "seed {seed}: {found_at_s}"
            );
            assert!(
                (1.2..6.0).contains(&f.accel_rad_s2[0]),
                "seed {seed}: {f:?}"
            );
            let onset_s = found_at_s - f.since_s;
            assert!((4.5..=5.6).contains(&onset_s), "seed {seed}: {f:?}");
        }
    }

    #[test]
    fn a_torque_that_reaches_two_angles_is_found_sooner_than_on_one() {
        // The same roll (same noise on it) with and without pitch turning the same way:
        // each angle's evidence adds, so the onset is found no later, and over 40 flights
        // sooner on average.
        let (mut one_s, mut two_s) = (0.0, 0.0);
        for seed in 0..40 {
            let one = fly([3.0, 0.0, 0.0], 5.05, 100, seed).expect("found").0;
            let two = fly([3.0, 3.0, 0.0], 5.05, 100, seed).expect("found").0;
            assert!(two <= one, "seed {seed}: {two} against {one}");
            one_s += one as f64 * 0.1;
            two_s += two as f64 * 0.1;
        }
        assert!(two_s < one_s - 2.0, "{two_s} against {one_s}");
    }

    #[test]
    fn noise_and_outliers_alone_are_not_taken_for_an_onset() {
        // 20 % outliers anywhere on the circle and Gaussian noise: 500 flights of 20 s at
        // 10 Hz, fewer than one onset per hundred flights.
        let noise = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.2,
            half_width: std::f64::consts::PI,
        };
        let mut found = 0;
        for seed in 0..500 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut o = Onset::default();
            for i in 0..200 {
                let y = std::array::from_fn(|_| noise.sample(&mut rng));
                let f = o.push_and_look(i as f64 * 0.1, y, [0.0; 3], &lik(), 15.0);
                found += usize::from(f.is_some());
            }
        }
        assert!(found < 5, "{found} onsets in 500 flights");
    }
}
