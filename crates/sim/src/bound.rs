//! The posterior Cramér-Rao bound (PCRB) on the attitude estimate error of a scenario.
//!
//! No unbiased observer that knows what Tern's observers know (the plant's model, the
//! commanded motor forces, the sensor's noise distribution, and that the vehicle starts near
//! rest when no gyro measures the rates) can have a smaller mean square error than the
//! inverse of the Fisher information `J` on the state. Here `J` is carried along the
//! scenario's noise-free closed-loop trajectory:
//!
//! - between samples, through the Jacobian `F` of the plant's exact discrete step (RK4 at the
//!   physics rate, under the torques the motors really produce): `J ← F⁻ᵀ J F⁻¹`. Tern's plant
//!   has no process noise (the chapter's internal disturbance enters the *measured* angles),
//!   so the propagation is exact in this form;
//! - at each sample, `J ← J + Hᵀ R⁻¹ H` with the measurement's own Fisher information per
//!   component: `1/σ²` for Gaussian noise, and for the other families (and the sum of the
//!   internal and external noise) that of their density, computed numerically
//!   ([`tern_model::location_fisher_information`]; roll and yaw on the circle, pitch on the
//!   line, as they are measured);
//! - no prior on the angles (the observers start from the first measurement); without a gyro,
//!   the rates' prior the observers are told (`initial_rate_std_rad_s`, around rest).
//!
//! The bound on a run's RMS error per axis is `sqrt(mean over samples of (J⁻¹)ᵢᵢ)`, the
//! samples being those the metrics score (the estimate right after each update) from the
//! first an observer can give: the [`FIRST_ESTIMATE_SAMPLES`]-th for an observer with a
//! robust start (the PF by default, the gated EKF: they wait for two samples that agree),
//! the first for one that trusts a Gaussian (the plain EKF, a PF told the noise is
//! Gaussian, the raw measurement) ([`first_scored_sample`]). Compare it
//! with the *pooled* RMS over seeds (the square root of the mean of each flight's mean square
//! error). Along the noise-free trajectory is an approximation for a closed loop whose path
//! depends on the noise; with errors of a few hundredths of a radian the path moves little.

use crate::{run_observed, FlightObserver, Scenario};
use nalgebra::{Matrix6, Vector6};
use serde::{Deserialize, Serialize};
use tern_autopilot::EstimatorKind;
use tern_estimate::FIRST_ESTIMATE_SAMPLES;
use tern_model::{
    location_fisher_information, Dynamics, FieldError, NoiseFamily, RateSensor, State,
};

/// The bound for one scenario (at its sensor rate and noise).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bound {
    /// Lower bound on the RMS estimate error per axis (roll, pitch, yaw), rad.
    pub rms_rad: [f64; 3],
    /// Fisher information of one sample of each angle, 1/rad².
    pub angle_information: [f64; 3],
    /// Fisher information of one sample of each body rate, 1/(rad/s)² (0 without a gyro).
    pub rate_information: f64,
    /// Samples the bound is averaged over.
    pub samples: usize,
}

/// Fisher information on the six-state `[φ, θ, ψ, P, Q, R]`, propagated and updated.
#[derive(Debug, Clone, PartialEq)]
pub struct Information {
    j: Matrix6<f64>,
}

impl Information {
    /// Information `prior` on each state component (0: nothing known).
    pub fn new(prior: [f64; 6]) -> Self {
        Self {
            j: Matrix6::from_diagonal(&Vector6::from(prior)),
        }
    }

    /// Carries the information through a step `x' = f(x)` with Jacobian `f` (rows: x',
    /// columns: x): `J ← F⁻ᵀ J F⁻¹`. A singular step (never for a finite RK4 step of this
    /// model away from gimbal lock) leaves it unchanged and returns false.
    pub fn propagate(&mut self, f: &Matrix6<f64>) -> bool {
        match f.try_inverse() {
            Some(inv) => {
                let j = inv.transpose() * self.j * inv;
                self.j = 0.5 * (j + j.transpose());
                true
            }
            None => false,
        }
    }

    /// Adds a sample's information, per component (a diagonal `Hᵀ R⁻¹ H`).
    pub fn add(&mut self, per_component: [f64; 6]) {
        for (k, v) in per_component.iter().enumerate() {
            self.j[(k, k)] += v;
        }
    }

    /// `diag(J⁻¹)`: the bound on each component's variance, once `J` is invertible.
    pub fn variances(&self) -> Option<[f64; 6]> {
        let inv = self.j.try_inverse()?;
        let d: [f64; 6] = std::array::from_fn(|k| inv[(k, k)]);
        d.iter().all(|v| v.is_finite() && *v >= 0.0).then_some(d)
    }
}

/// The flight watched from outside: F over each control period, J at each sample.
struct Tracker {
    dynamics: Dynamics,
    info: Information,
    f: Matrix6<f64>,
    per_sample: [f64; 6],
    sums: [f64; 3],
    /// Samples taken so far.
    taken: usize,
    /// The first sample averaged (1-based).
    first_scored: usize,
    /// Samples averaged.
    samples: usize,
    singular: bool,
}

impl Tracker {
    /// Applies the steps gathered since the last sample.
    fn flush(&mut self) {
        if self.f != Matrix6::identity() {
            self.singular |= !self.info.propagate(&self.f);
            self.f = Matrix6::identity();
        }
    }
}

impl FlightObserver for Tracker {
    fn sample_taken(&mut self, _k: u64) {
        self.flush();
        self.info.add(self.per_sample);
        self.taken += 1;
        if self.taken < self.first_scored {
            return;
        }
        match self.info.variances() {
            Some(v) => {
                for k in 0..3 {
                    self.sums[k] += v[k];
                }
                self.samples += 1;
            }
            None => self.singular = true,
        }
    }

    fn physics_step(&mut self, state: &State, torque_nm: [f64; 3], dt_s: f64) {
        let step = self
            .dynamics
            .rk4_jacobian(&state.to_array(), &torque_nm, dt_s);
        self.f = Matrix6::from_fn(|i, j| step[i][j]) * self.f;
    }
}

/// The Fisher information of one sample of each angle and (with a gyro) each rate for the
/// scenario's noise.
pub fn sample_information(scn: &Scenario) -> ([f64; 3], f64) {
    let n = &scn.noise;
    let angle = |circle: bool| location_fisher_information(&[n.internal, n.external], circle);
    let (wrapped, line) = (angle(true), angle(false));
    let rate = match scn.sensor.rates {
        RateSensor::Gyro => location_fisher_information(&[n.gyro], false),
        RateSensor::None => 0.0,
    };
    ([wrapped, line, wrapped], rate)
}

/// The posterior Cramér-Rao bound of `scn` as flown (its sensor rate, sensor set, noise,
/// controller, plant and disturbance), along its noise-free closed-loop trajectory.
pub fn crlb(scn: &Scenario) -> Result<Bound, FieldError> {
    let (angle, rate) = sample_information(scn);
    let rate_prior = match scn.sensor.rates {
        RateSensor::Gyro => 0.0,
        RateSensor::None => {
            let s = match scn.autopilot.estimator {
                EstimatorKind::Ekf | EstimatorKind::EkfGated => {
                    scn.autopilot.ekf.initial_rate_std_rad_s
                }
                _ => scn.autopilot.pf.initial_rate_std_rad_s,
            };
            1.0 / (s * s)
        }
    };
    // The trajectory: no noise, the state known to the controller exactly (a noise-free
    // full-state sensor), everything else as the scenario flies.
    let mut path = scn.clone();
    path.noise = crate::run::silent(scn.noise);
    path.sensor.rates = RateSensor::Gyro;
    path.autopilot.estimator = EstimatorKind::Raw;
    path.autopilot.torque_bias = tern_autopilot::TorqueBiasConfig::off();
    let mut t = Tracker {
        dynamics: Dynamics::new(&scn.plant),
        info: Information::new([0.0, 0.0, 0.0, rate_prior, rate_prior, rate_prior]),
        f: Matrix6::identity(),
        per_sample: [angle[0], angle[1], angle[2], rate, rate, rate],
        sums: [0.0; 3],
        taken: 0,
        first_scored: first_scored_sample(scn),
        samples: 0,
        singular: false,
    };
    run_observed(&path, scn.seed, false, &mut t)?;
    if t.samples == 0 || t.singular {
        return Err(FieldError::new(
            "bound",
            "the Fisher information is singular along this trajectory",
        ));
    }
    let n = t.samples as f64;
    Ok(Bound {
        rms_rad: t.sums.map(|s| (s / n).sqrt()),
        angle_information: angle,
        rate_information: rate,
        samples: t.samples,
    })
}

/// The first sample (1-based) an observer of `scn` can give an estimate with: its start
/// waits for a settled posterior of the angles, which one sample gives under a Gaussian
/// likelihood and two agreeing samples under a robust one.
pub fn first_scored_sample(scn: &Scenario) -> usize {
    let robust = match scn.autopilot.estimator {
        EstimatorKind::Raw | EstimatorKind::Ekf => false,
        EstimatorKind::EkfGated => true,
        EstimatorKind::Pf => scn.autopilot.pf.angle_likelihood.family() != NoiseFamily::Gaussian,
    };
    if robust {
        FIRST_ESTIMATE_SAMPLES
    } else {
        1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_observed_in_white_noise_has_variance_sigma2_over_k() {
        // F = I: the information of k samples adds up to k/σ².
        let s2 = 0.03;
        let mut info = Information::new([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        for k in 1..=50 {
            info.propagate(&Matrix6::identity());
            info.add([1.0 / s2, 1.0 / s2, 1.0 / s2, 0.0, 0.0, 0.0]);
            let v = info.variances().unwrap();
            assert!(
                (v[0] * k as f64 / s2 - 1.0).abs() < 1e-12,
                "k {k}: {}",
                v[0]
            );
        }
    }

    #[test]
    fn a_double_integrator_seen_through_its_position_meets_the_regression_closed_form() {
        // x' = x + T v, v' = v; position samples of variance σ², nothing known before: after
        // k samples the variance of the newest position is that of the end point of a
        // straight-line fit, σ² · 2(2k − 1) / (k (k + 1)), and of the velocity
        // σ² · 12 / (T² k (k² − 1)).
        let (s2, t) = (0.03, 0.1);
        let mut f = Matrix6::identity();
        for a in 0..3 {
            f[(a, 3 + a)] = t;
        }
        let mut info = Information::new([0.0; 6]);
        info.add([1.0 / s2, 1.0 / s2, 1.0 / s2, 0.0, 0.0, 0.0]);
        for k in 2..=40u32 {
            assert!(info.propagate(&f));
            info.add([1.0 / s2, 1.0 / s2, 1.0 / s2, 0.0, 0.0, 0.0]);
            let v = info.variances().unwrap();
            let k = f64::from(k);
            let pos = s2 * 2.0 * (2.0 * k - 1.0) / (k * (k + 1.0));
            let vel = s2 * 12.0 / (t * t * k * (k * k - 1.0));
            assert!((v[0] / pos - 1.0).abs() < 1e-9, "k {k}: {} vs {pos}", v[0]);
            assert!((v[4] / vel - 1.0).abs() < 1e-9, "k {k}: {} vs {vel}", v[4]);
        }
    }

    fn scenario(extra: &str) -> Scenario {
        Scenario::parse(
            &format!(
                "name = \"b\"\nduration_s = 2.0\n[initial]\neuler_rad = [0.0, 0.0, 0.0]\n\
                 [[reference]]\nt_s = 0.0\neuler_rad = [0.2, 0.1, 0.3]\n{extra}"
            ),
            "b.toml",
        )
        .unwrap()
    }

    #[test]
    fn with_a_gyro_at_rest_the_bound_is_the_constants() {
        // Held level (reference 0) with a gyro the rates are measured: the angles are
        // constants seen k times; the bound is σ² · mean(1/k) per axis, to the (tiny)
        // coupling the drag and the rates bring.
        let mut level = scenario("");
        level.reference[0].euler_rad = [0.0; 3];
        let b = crlb(&level).unwrap();
        let k = b.samples as f64;
        let skip = first_scored_sample(&level) - 1;
        let mean_inv_k: f64 = (1 + skip..=b.samples + skip)
            .map(|i| 1.0 / i as f64)
            .sum::<f64>()
            / k;
        for a in 0..3 {
            let want = (mean_inv_k / b.angle_information[a]).sqrt();
            assert!(
                (b.rms_rad[a] / want - 1.0).abs() < 0.02,
                "{a}: {b:?} vs {want}"
            );
        }
        assert!((b.angle_information[1] * 0.03 - 1.0).abs() < 1e-3);
        assert!((b.rate_information * 1e-4 - 1.0).abs() < 1e-3);
    }

    #[test]
    fn fewer_sensors_or_fewer_samples_never_lower_the_bound() {
        let gyro = crlb(&scenario("")).unwrap();
        let angles = crlb(&scenario("[sensor]\nrates = \"none\"\n")).unwrap();
        let mut fast = scenario("");
        fast.sensor_hz = 50;
        let fast = crlb(&fast).unwrap();
        let skip = first_scored_sample(&scenario("")) - 1;
        assert_eq!(fast.samples + skip, 5 * (gyro.samples + skip));
        for a in 0..3 {
            assert!(
                angles.rms_rad[a] >= gyro.rms_rad[a],
                "{angles:?} vs {gyro:?}"
            );
            assert!(fast.rms_rad[a] < gyro.rms_rad[a], "{fast:?} vs {gyro:?}");
        }
        assert_eq!(angles.rate_information, 0.0);
    }
}
