//! Leaving a wrong mode: an observer moved onto the angle its recent samples agree on.
//!
//! A robust start ([`crate::start`]) takes two agreeing samples for the truth. With
//! outliers nobody announced, the first two samples are sometimes outliers that happen to
//! agree (rarely: both wild, and within about 2 σ of each other); the observer then tracks
//! the vehicle's motion, through its model, from the wrong angle, and its robust likelihood
//! discounts every true sample as an outlier. Its innovations (sample − estimate before
//! the update) then agree on that angle's error: [`Innovations`] remembers the last few
//! per axis (the start's own samples among them, the vehicle having been held still while
//! it waited) and, when a sample lands far from the estimate in the first
//! [`LOOK_SAMPLES`] after a start, asks whether the posterior of a constant offset has
//! settled away from zero ([`relock_offset`]). The observer then moves that angle by the
//! offset, keeping everything else it knows.

use crate::start::{offset_posterior, SETTLED_MASS};
use tern_model::NoiseSpec;

/// Innovations remembered per axis.
pub const REMEMBERED: usize = 9;

/// An innovation beyond this many standard deviations of the angle likelihood makes the
/// observer look whether its recent samples agree on another angle.
pub const LOOK_SIGMA: f64 = 3.0;

/// The fewest innovations a move is decided on.
pub const MIN_SAMPLES: usize = 3;

/// Samples after a start during which a move is looked for. A wrong start is left within a
/// few samples of the truth's (its pair outvoted); later, nine samples decide against
/// everything the observer has learnt since, and a run of outliers that happen to agree
/// (rare, but one in a few hundred flights at 50 Hz and 20 %) would move a right one. A
/// vehicle that jumps later is the six-miss restart's.
pub const LOOK_SAMPLES: usize = 3 * REMEMBERED;

/// A move needs less than `1 − SETTLED_MASS` of the offset's posterior within this many
/// core standard deviations of zero, and the offset itself beyond them.
pub const ZERO_SIGMA: f64 = 2.0;

/// The offset by which an observer's angle must move to sit on the mode its recent
/// `innovations` (rad) agree on: the posterior of a constant offset (flat prior, likelihood
/// `lik`) is settled near a mode as a start must be, less than `1 − SETTLED_MASS` of it lies
/// within `ZERO_SIGMA` (2) standard deviations of zero, and the offset is beyond them. `None`
/// while the innovations leave the observer where it is.
pub fn relock_offset(
    innovations: impl Iterator<Item = f64> + Clone,
    circular: bool,
    lik: &NoiseSpec,
) -> Option<f64> {
    let limit = ZERO_SIGMA * lik.variance().sqrt();
    let (offset, settled, near_zero) = offset_posterior(innovations, circular, lik, limit)?;
    (settled >= SETTLED_MASS && near_zero < 1.0 - SETTLED_MASS && offset.abs() > limit)
        .then_some(offset)
}

/// The last [`REMEMBERED`] innovations of each angle, and the samples a start waited on.
#[derive(Debug, Clone, Default)]
pub struct Innovations {
    ring: [[f64; REMEMBERED]; 3],
    len: [usize; 3],
    at: usize,
    /// Samples remembered while the observer waited to start.
    waited: usize,
    /// Samples since the start.
    since_start: usize,
}

impl Innovations {
    /// Forgets everything (a reset).
    pub fn clear(&mut self) {
        self.len = [0; 3];
        self.waited = 0;
    }

    /// Forgets axis `k` (the observer restarted it: nothing remembered is about its new
    /// angle).
    pub fn forget(&mut self, k: usize) {
        self.len[k] = 0;
    }

    /// Remembers a sample's angles while the observer waits to start.
    pub fn wait(&mut self, angles_rad: [f64; 3]) {
        self.push(angles_rad);
        self.waited += 1;
    }

    /// The observer started at `angles_rad`: the samples it waited on (the vehicle held
    /// still) become their offsets from there.
    pub fn started(&mut self, angles_rad: [f64; 3]) {
        let n = std::mem::take(&mut self.waited).min(REMEMBERED);
        self.since_start = 0;
        for (k, a) in angles_rad.into_iter().enumerate() {
            self.len[k] = n;
            self.take_off(k, a);
        }
    }

    /// Remembers the innovations `e_rad` of a sample (pitch on the line, as the
    /// likelihoods weigh it) and returns, per axis, the offset the observer must move by
    /// ([`relock_offset`], looked for where the sample is beyond [`LOOK_SIGMA`]); a returned
    /// offset is already taken off the innovations remembered.
    pub fn push_and_look(&mut self, e_rad: [f64; 3], lik: &NoiseSpec) -> [Option<f64>; 3] {
        self.push(e_rad);
        self.since_start = self.since_start.saturating_add(1);
        let sigma = lik.variance().sqrt();
        std::array::from_fn(|k| {
            if e_rad[k].abs() <= LOOK_SIGMA * sigma
                || self.len[k] < MIN_SAMPLES
                || self.since_start > LOOK_SAMPLES
            {
                return None;
            }
            let d = relock_offset(self.newest(k), k != 1, lik)?;
            self.take_off(k, d);
            Some(d)
        })
    }

    /// Takes `d` off every value remembered for axis `k`.
    fn take_off(&mut self, k: usize, d: f64) {
        for j in 0..self.len[k] {
            let e = &mut self.ring[k][(self.at + REMEMBERED - j) % REMEMBERED];
            *e = crate::wrap_axis(k, *e - d);
        }
    }

    fn push(&mut self, v: [f64; 3]) {
        self.at = (self.at + 1) % REMEMBERED;
        for (k, x) in v.into_iter().enumerate() {
            self.ring[k][self.at] = x;
            self.len[k] = (self.len[k] + 1).min(REMEMBERED);
        }
    }

    /// The remembered values of axis `k`, newest first.
    fn newest(&self, k: usize) -> impl Iterator<Item = f64> + Clone + '_ {
        (0..self.len[k]).map(move |j| self.ring[k][(self.at + REMEMBERED - j) % REMEMBERED])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tern_model::wrap_pi;

    /// The PF's default angle likelihood (the paper's variance with a 5 % floor).
    fn robust() -> NoiseSpec {
        crate::PfConfig::default().angle_likelihood
    }

    #[test]
    fn a_move_needs_the_innovations_to_agree_away_from_zero_and_outvote_the_rest() {
        let lik = robust();
        // Five agree on +1.2 against four at zero: move by about +1.2.
        let mixed = [0.0, 0.05, -0.05, 0.02, 1.2, 1.25, 1.15, 1.22, 1.18];
        let d = relock_offset(mixed.into_iter(), true, &lik).unwrap();
        assert!((d - 1.2).abs() < 0.05, "{d}");
        // Four against five: stay.
        let fewer = [0.0, 0.05, -0.05, 0.02, 0.01, 1.2, 1.25, 1.15, 1.22];
        assert_eq!(relock_offset(fewer.into_iter(), true, &lik), None);
        // Agreeing near zero, or scattered: stay.
        assert_eq!(
            relock_offset([0.1, -0.1, 0.05].into_iter(), true, &lik),
            None
        );
        assert_eq!(
            relock_offset([2.9, -1.1, 1.6, -2.5].into_iter(), true, &lik),
            None
        );
        // Across ±π on the circle, and on the line for pitch.
        let d = relock_offset([3.1, -3.1, 3.12].into_iter(), true, &lik).unwrap();
        assert!(wrap_pi(d - std::f64::consts::PI).abs() < 0.05, "{d}");
        let d = relock_offset([-1.0, -1.05, -0.95].into_iter(), false, &lik).unwrap();
        assert!((d + 1.0).abs() < 0.05, "{d}");
    }

    #[test]
    fn the_samples_a_start_waited_on_count_as_its_innovations() {
        let lik = robust();
        let mut r = Innovations::default();
        // Two agreeing outliers and the truth between them: started on the pair.
        r.wait([1.2, 0.0, 0.0]);
        r.wait([0.0, 0.0, 0.0]);
        r.wait([1.25, 0.0, 0.0]);
        r.started([1.22, 0.0, 0.0]);
        // One more true sample: two against two, stay.
        assert_eq!(r.push_and_look([-1.22, 0.0, 0.0], &lik), [None; 3]);
        // The next outvotes the pair: move by about −1.22, and remember the move.
        let [d, p, y] = r.push_and_look([-1.2, 0.0, 0.0], &lik);
        assert!((d.unwrap() + 1.21).abs() < 0.05, "{d:?}");
        assert_eq!((p, y), (None, None));
        assert!(r.newest(0).take(2).all(|e| e.abs() < 0.05));
        // Without the start's samples, two agreeing outliers among three do not move it.
        let mut fresh = Innovations::default();
        fresh.push_and_look([0.0; 3], &lik);
        fresh.push_and_look([0.02, 0.0, 0.0], &lik);
        fresh.push_and_look([1.2, 0.0, 0.0], &lik);
        assert_eq!(fresh.push_and_look([1.22, 0.0, 0.0], &lik), [None; 3]);
        // Past the first LOOK_SAMPLES after a start, nine agreeing samples move nothing.
        let mut late = Innovations::default();
        late.wait([0.0; 3]);
        late.wait([0.0; 3]);
        late.started([0.0; 3]);
        for _ in 0..LOOK_SAMPLES {
            late.push_and_look([0.01, 0.0, 0.0], &lik);
        }
        for _ in 0..REMEMBERED {
            assert_eq!(late.push_and_look([2.0, 0.0, 0.0], &lik), [None; 3]);
        }
        // A forgotten axis needs MIN_SAMPLES again.
        fresh.forget(0);
        fresh.push_and_look([1.2, 0.0, 0.0], &lik);
        assert_eq!(fresh.push_and_look([1.2, 0.0, 0.0], &lik), [None; 3]);
    }
}
