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
//!   the rates' prior the observers are told (`initial_rate_std_rad_s`, around rest);
//! - where the scenario carries a torque the autopilot is not told of (`[disturbance]`), or
//!   the autopilot allows for one in every flight (its companion leads), three more states:
//!   that torque, constant (acting from `from_s`), with the prior the torque-bias companion
//!   starts from ([`unknown_torque_prior`]): the bound of an observer that knows of the
//!   torque only that prior (a Bayesian bound, on the error averaged over torques drawn from
//!   it; the robust scenarios' 0.02 N·m is one standard deviation). Otherwise the default
//!   observers' model (no torque) is the truth, and the six states are the bound.
//!
//! The bound on a run's RMS error per axis is `sqrt(mean over samples of (J⁻¹)ᵢᵢ)`, the
//! samples being those the metrics score (the estimate right after each update) from the
//! first an observer can give: the [`FIRST_ESTIMATE_SAMPLES`]-th for an observer with a
//! robust start (the PF by default, the gated EKF: they wait for two samples that agree),
//! the first for one that trusts a Gaussian (the plain EKF, a PF told the noise is
//! Gaussian, the raw measurement) ([`first_scored_sample`]). Compare it
//! with the *pooled* RMS over seeds (the square root of the mean of each flight's mean square
//! error); a flight whose observer started later than that sample is held to the bound
//! over its own scored samples ([`SampleBounds`]). Along the noise-free trajectory is an
//! approximation for a closed loop whose path depends on the noise; with errors of a few
//! hundredths of a radian the path moves little.

use crate::run::RunRecord;
use crate::{run_observed, FlightObserver, Scenario};
use nalgebra::{DMatrix, DVector, Matrix6};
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

/// The bound on each angle's error variance at every sample of a scenario's flight, from
/// the first: what a flight whose observer started on sample `k` is compared with over its
/// own scored samples ([`SampleBounds::flight_mse_rad2`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SampleBounds {
    /// Each sample's time, s.
    pub times_s: Vec<f64>,
    /// `(J⁻¹)ᵢᵢ` of roll, pitch and yaw at each sample, rad² (NaN where `J` was not yet
    /// invertible).
    pub variances_rad2: Vec<[f64; 3]>,
}

impl SampleBounds {
    /// The bound's mean square error per axis over the samples `run` scores its estimate
    /// on (those with an estimate), matched by time (within 1 µs): the bound that flight,
    /// with its own start, is compared with. `None` where no scored sample has a finite
    /// bound.
    pub fn flight_mse_rad2(&self, run: &RunRecord) -> Option<[f64; 3]> {
        let mut sums = [0.0; 3];
        let mut n = 0usize;
        let mut j = 0;
        for s in run.samples.iter().filter(|s| s.estimate.is_some()) {
            while self.times_s.get(j).is_some_and(|t| *t < s.t_s - 1e-6) {
                j += 1;
            }
            let Some(v) = self
                .times_s
                .get(j)
                .filter(|t| (**t - s.t_s).abs() <= 1e-6)
                .and(self.variances_rad2.get(j))
                .filter(|v| v.iter().all(|x| x.is_finite()))
            else {
                continue;
            };
            for k in 0..3 {
                sums[k] += v[k];
            }
            n += 1;
        }
        (n > 0).then(|| sums.map(|x| x / n as f64))
    }
}

/// Fisher information on the six-state `[φ, θ, ψ, P, Q, R]`, or on nine with a constant
/// torque the observers are not told (`[τ_φ, τ_θ, τ_ψ]`, N·m, after the six), propagated and
/// updated. Once it is invertible it is carried as its inverse, the covariance bound `P`
/// (`P ← F P Fᵀ`, and a sample's information by the Woodbury identity): a damped rate's
/// information grows without end along a deterministic flight, and its inverse, read from
/// `J`, would be lost to rounding.
#[derive(Debug, Clone, PartialEq)]
pub struct Information {
    /// `J`, until it is invertible.
    j: DMatrix<f64>,
    /// `J⁻¹`, from then on.
    p: Option<DMatrix<f64>>,
}

impl Information {
    /// Information `prior` on each state component (0: nothing known).
    pub fn new(prior: [f64; 6]) -> Self {
        Self::from_diagonal(prior.to_vec())
    }

    /// The same with three more states, a constant torque of information `torque_prior`
    /// per axis, 1/(N·m)² (its prior's inverse variance).
    pub fn with_unknown_torque(prior: [f64; 6], torque_prior: [f64; 3]) -> Self {
        let mut d = prior.to_vec();
        d.extend_from_slice(&torque_prior);
        Self::from_diagonal(d)
    }

    fn from_diagonal(d: Vec<f64>) -> Self {
        let mut info = Self {
            j: DMatrix::from_diagonal(&DVector::from_vec(d)),
            p: None,
        };
        info.take_inverse();
        info
    }

    /// Moves to the covariance form once `J` is invertible with a positive, finite bound on
    /// every component.
    fn take_inverse(&mut self) {
        if self.p.is_some() {
            return;
        }
        if let Some(inv) = self.j.clone().try_inverse() {
            if inv.diagonal().iter().all(|v| v.is_finite() && *v > 0.0) {
                self.p = Some(0.5 * (&inv + inv.transpose()));
            }
        }
    }

    /// States carried: 6, or 9 with an unknown torque.
    pub fn states(&self) -> usize {
        self.j.nrows()
    }

    /// Carries the information through a step `x' = f(x)` of the six states with Jacobian
    /// `f` (rows: x', columns: x), an unknown torque (if carried) unchanged and not acting.
    pub fn propagate(&mut self, f: &Matrix6<f64>) -> bool {
        let n = self.states();
        let mut full = DMatrix::identity(n, n);
        full.view_mut((0, 0), (6, 6)).copy_from(f);
        self.propagate_states(&full)
    }

    /// Carries the information through a step of every state carried, Jacobian `f`
    /// (`states() × states()`): `J ← F⁻ᵀ J F⁻¹`, or `P ← F P Fᵀ`. A step of another size,
    /// or a singular one while `J` is not yet invertible (never for a finite RK4 step of
    /// this model away from gimbal lock), leaves it unchanged and returns false.
    pub fn propagate_states(&mut self, f: &DMatrix<f64>) -> bool {
        if f.shape() != self.j.shape() {
            return false;
        }
        if let Some(p) = &self.p {
            let q = f * p * f.transpose();
            self.p = Some(0.5 * (&q + q.transpose()));
            return true;
        }
        match f.clone().try_inverse() {
            Some(inv) => {
                let j = inv.transpose() * &self.j * inv;
                self.j = 0.5 * (&j + j.transpose());
                true
            }
            None => false,
        }
    }

    /// Adds a sample's information, per component of the six (a diagonal `Hᵀ R⁻¹ H`).
    pub fn add(&mut self, per_component: [f64; 6]) {
        let Some(p) = &self.p else {
            for (k, v) in per_component.iter().enumerate() {
                self.j[(k, k)] += v;
            }
            self.take_inverse();
            return;
        };
        // (P⁻¹ + Hᵀ A H)⁻¹ = P − P Hᵀ (H P Hᵀ + A⁻¹)⁻¹ H P over the components measured.
        let measured: Vec<usize> = (0..6).filter(|k| per_component[*k] > 0.0).collect();
        if measured.is_empty() {
            return;
        }
        let m = measured.len();
        let s = DMatrix::from_fn(m, m, |a, b| {
            p[(measured[a], measured[b])]
                + if a == b {
                    1.0 / per_component[measured[a]]
                } else {
                    0.0
                }
        });
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        let ph = DMatrix::from_fn(p.nrows(), m, |i, b| p[(i, measured[b])]);
        let q = p - &ph * s_inv * ph.transpose();
        self.p = Some(0.5 * (&q + q.transpose()));
    }

    /// `diag(J⁻¹)` of the six: the bound on each component's variance, once `J` is
    /// invertible.
    pub fn variances(&self) -> Option<[f64; 6]> {
        let p = self.p.as_ref()?;
        let d: [f64; 6] = std::array::from_fn(|k| p[(k, k)]);
        d.iter().all(|v| v.is_finite() && *v >= 0.0).then_some(d)
    }
}

/// The flight watched from outside: F over each control period, J at each sample.
struct Tracker {
    dynamics: Dynamics,
    info: Information,
    /// The steps since the last sample, `states × states`.
    f: DMatrix<f64>,
    /// When the unknown torque starts acting, s (where one is carried).
    torque_from_s: f64,
    /// Time of the physics steps so far, s.
    t_s: f64,
    per_sample: [f64; 6],
    sums: [f64; 3],
    /// Samples taken so far.
    taken: usize,
    /// The first sample averaged (1-based).
    first_scored: usize,
    /// Samples averaged.
    samples: usize,
    singular: bool,
    /// Control period, s (a sample's time is its control step's).
    control_period_s: f64,
    /// Every sample's bound, from the first.
    each: SampleBounds,
}

impl Tracker {
    /// Applies the steps gathered since the last sample.
    fn flush(&mut self) {
        let n = self.info.states();
        if !self.f.is_identity(0.0) {
            self.singular |= !self.info.propagate_states(&self.f);
            self.f = DMatrix::identity(n, n);
        }
    }
}

impl FlightObserver for Tracker {
    fn sample_taken(&mut self, k: u64) {
        self.flush();
        self.info.add(self.per_sample);
        self.taken += 1;
        let variances = self.info.variances();
        self.each.times_s.push(k as f64 * self.control_period_s);
        self.each
            .variances_rad2
            .push(variances.map_or([f64::NAN; 3], |v| [v[0], v[1], v[2]]));
        if self.taken < self.first_scored {
            return;
        }
        match variances {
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
        let x = state.to_array();
        let step = self.dynamics.rk4_jacobian(&x, &torque_nm, dt_s);
        let n = self.info.states();
        let mut full = DMatrix::identity(n, n);
        for i in 0..6 {
            for j in 0..6 {
                full[(i, j)] = step[i][j];
            }
        }
        if n == 9 && self.t_s >= self.torque_from_s - 1e-9 {
            // ∂x'/∂τ, central differences (the step is nearly linear in the torque).
            const D_NM: f64 = 1e-4;
            for j in 0..3 {
                let mut plus = torque_nm;
                let mut minus = torque_nm;
                plus[j] += D_NM;
                minus[j] -= D_NM;
                let a = self.dynamics.rk4_step_array(&x, &plus, dt_s);
                let b = self.dynamics.rk4_step_array(&x, &minus, dt_s);
                for i in 0..6 {
                    full[(i, 6 + j)] = (a[i] - b[i]) / (2.0 * D_NM);
                }
            }
        }
        self.t_s += dt_s;
        self.f = full * &self.f;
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
    crlb_per_sample(scn).map(|(b, _)| b)
}

/// [`crlb`], and the bound at every sample of the flight ([`SampleBounds`]).
pub fn crlb_per_sample(scn: &Scenario) -> Result<(Bound, SampleBounds), FieldError> {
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
    let prior = [0.0, 0.0, 0.0, rate_prior, rate_prior, rate_prior];
    let info = match unknown_torque_prior(scn) {
        Some(torque_prior) => Information::with_unknown_torque(prior, torque_prior),
        None => Information::new(prior),
    };
    let n = info.states();
    let mut t = Tracker {
        dynamics: Dynamics::new(&scn.plant),
        info,
        f: DMatrix::identity(n, n),
        torque_from_s: scn.disturbance.from_s,
        t_s: 0.0,
        per_sample: [angle[0], angle[1], angle[2], rate, rate, rate],
        sums: [0.0; 3],
        taken: 0,
        first_scored: first_scored_sample(scn),
        samples: 0,
        singular: false,
        control_period_s: scn.control_period_us() as f64 * 1e-6,
        each: SampleBounds::default(),
    };
    run_observed(&path, scn.seed, false, &mut t)?;
    if t.samples == 0 || t.singular {
        return Err(FieldError::new(
            "bound",
            "the Fisher information is singular along this trajectory",
        ));
    }
    let n = t.samples as f64;
    Ok((
        Bound {
            rms_rad: t.sums.map(|s| (s / n).sqrt()),
            angle_information: angle,
            rate_information: rate,
            samples: t.samples,
        },
        t.each,
    ))
}

/// Where `scn` carries a torque its autopilot is not told of (`[disturbance]`), or its
/// controller flies on the torque-bias companion from the first sample (`[autopilot.
/// torque_bias] leads`, an autopilot that allows for a torque in every flight), the
/// information the observers have on the torque before any sample, 1/(N·m)² per axis: the
/// spread the companion starts from (`initial_std_nm` on roll, on pitch and yaw the same
/// angular acceleration, scaled by the autopilot model's inertia, as the companion does).
/// `None` otherwise: the observers' model (no torque) is then the truth.
pub fn unknown_torque_prior(scn: &Scenario) -> Option<[f64; 3]> {
    let pushed = scn.disturbance.torque_nm.iter().any(|t| *t != 0.0);
    if !pushed && !scn.autopilot.torque_bias.leads {
        return None;
    }
    let inertia = scn.autopilot.model.unwrap_or(scn.plant).inertia_kg_m2;
    let sd = scn.autopilot.torque_bias.initial_std_nm;
    Some(std::array::from_fn(|k| {
        let s = sd * inertia[k] / inertia[0];
        1.0 / (s * s)
    }))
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

    #[test]
    fn an_unknown_constant_acceleration_meets_the_quadratic_fit_s_closed_form() {
        // x' = x + T v + T²/2 a, v' = v + T a, a constant with prior information p: after k
        // position samples the newest position's variance is the batch regression's,
        // `hᵀ (Hᵀ H / σ² + diag(0, 0, p))⁻¹ h`, rows h = (1, t, t²/2) at the sample times.
        let (s2, t, p) = (0.03, 0.1, 4.0);
        let mut f = DMatrix::<f64>::identity(9, 9);
        for a in 0..3 {
            f[(a, 3 + a)] = t;
            f[(a, 6 + a)] = 0.5 * t * t;
            f[(3 + a, 6 + a)] = t;
        }
        let mut info = Information::with_unknown_torque([0.0; 6], [p; 3]);
        assert_eq!(info.states(), 9);
        let sample = [1.0 / s2, 1.0 / s2, 1.0 / s2, 0.0, 0.0, 0.0];
        info.add(sample);
        for k in 2..=40u32 {
            assert!(info.propagate_states(&f));
            info.add(sample);
            let h = |i: u32| {
                let ti = f64::from(i) * t;
                nalgebra::Vector3::new(1.0, ti, 0.5 * ti * ti)
            };
            let mut j0 = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(0.0, 0.0, p));
            for i in 0..k {
                j0 += h(i) * h(i).transpose() / s2;
            }
            let want = (h(k - 1).transpose() * j0.try_inverse().unwrap() * h(k - 1))[0];
            let v = info.variances().unwrap();
            for a in 0..3 {
                assert!(
                    (v[a] / want - 1.0).abs() < 1e-8,
                    "k {k}: {} vs {want}",
                    v[a]
                );
            }
        }
        // A step of the six alone leaves the torque where it is: the 9-state propagate of
        // a 6-state Jacobian embeds it.
        let mut six = Matrix6::identity();
        six[(0, 3)] = t;
        let before = info.clone();
        assert!(info.propagate(&six));
        assert_ne!(info, before);
        assert!(!info.propagate_states(&DMatrix::identity(6, 6)));
    }

    /// A torque the observers are not told of raises the bound: a flight with one is held
    /// to the bound with the torque unknown (its prior the companion's), above the flight
    /// without.
    #[test]
    fn an_unknown_torque_raises_the_bound_and_only_where_there_is_one() {
        let calm = scenario("[sensor]\nrates = \"none\"\n");
        assert_eq!(unknown_torque_prior(&calm), None);
        // An autopilot that allows for a torque in every flight is held to the same bound.
        let mut leading = calm.clone();
        leading.autopilot.torque_bias.leads = true;
        assert!(unknown_torque_prior(&leading).is_some());
        let pushed =
            scenario("[sensor]\nrates = \"none\"\n[disturbance]\ntorque_nm = [0.02, 0.0, 0.0]\n");
        let prior = unknown_torque_prior(&pushed).unwrap();
        let sd = tern_autopilot::TorqueBiasConfig::default().initial_std_nm;
        assert!((prior[0] - 1.0 / (sd * sd)).abs() < 1e-9);
        let (a, b) = (crlb(&calm).unwrap(), crlb(&pushed).unwrap());
        for k in 0..3 {
            assert!(b.rms_rad[k] > 1.05 * a.rms_rad[k], "{a:?} vs {b:?}");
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

    /// A flight is held to the bound over the samples its estimate is scored on: one whose
    /// observer started on the fourth sample, to the mean of the bound from there.
    #[test]
    fn a_flight_that_started_later_is_held_to_the_bound_from_its_first_estimate() {
        use crate::run::Sample;
        use tern_model::Measurement;
        let each = SampleBounds {
            times_s: (0..6).map(|k| k as f64 * 0.1).collect(),
            variances_rad2: (1..=6)
                .map(|k| [1.0 / k as f64, 2.0 / k as f64, 0.5])
                .collect(),
        };
        let flight = |first: u64| RunRecord {
            samples: (0..6)
                .map(|k| Sample {
                    t_s: k as f64 * 0.1,
                    truth: State::default(),
                    measurement: Measurement::angles_only(k * 100_000, [0.0; 3]),
                    estimate: (k >= first).then(State::default),
                    reference_rad: [0.0; 3],
                })
                .collect(),
            rows: Vec::new(),
        };
        // Samples 4, 5, 6 (1-based): (1/4 + 1/5 + 1/6) / 3.
        let want = (0.25 + 0.2 + 1.0 / 6.0) / 3.0;
        let got = each.flight_mse_rad2(&flight(3)).unwrap();
        assert!((got[0] - want).abs() < 1e-15 && (got[1] - 2.0 * want).abs() < 1e-15);
        assert_eq!(got[2], 0.5);
        // From the first sample: the mean of all six.
        let all = (1..=6).map(|k| 1.0 / k as f64).sum::<f64>() / 6.0;
        assert!((each.flight_mse_rad2(&flight(0)).unwrap()[0] - all).abs() < 1e-15);
        // No estimate, nothing to compare.
        assert_eq!(each.flight_mse_rad2(&flight(6)), None);
    }

    /// The bound at each sample is the one the run's figure averages: from the first
    /// scored sample, its mean is the square of [`Bound::rms_rad`].
    #[test]
    fn the_per_sample_bound_averages_to_the_run_s() {
        let scn = scenario("[sensor]\nrates = \"none\"\n");
        let (b, each) = crlb_per_sample(&scn).unwrap();
        let first = first_scored_sample(&scn);
        assert_eq!(each.times_s.len(), each.variances_rad2.len());
        assert_eq!(each.variances_rad2.len(), b.samples + first - 1);
        let scored = &each.variances_rad2[first - 1..];
        for k in 0..3 {
            let mean = scored.iter().map(|v| v[k]).sum::<f64>() / scored.len() as f64;
            assert!((mean.sqrt() / b.rms_rad[k] - 1.0).abs() < 1e-12);
            // On this short flight the bound only falls as samples come in.
            assert!(scored.windows(2).all(|w| w[1][k] <= w[0][k] * (1.0 + 1e-9)));
        }
    }
}
