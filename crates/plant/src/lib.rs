//! # tern-plant: the simulated vehicle
//!
//! The plant core is the "real world" of a Tern simulation: the true attitude state,
//! integrated with RK4 at the physics rate through the motor model, and the sensors that
//! corrupt it. It is stepped by its caller (the in-process loop of `tern-sim` today, the
//! `tern-plant` daemon later), which owns time:
//!
//! - [`Plant::set_controls`] latches the four normalised motor commands (0..1 of the
//!   maximum force, as HIL_ACTUATOR_CONTROLS carries them) from the autopilot;
//! - [`Plant::advance`] integrates whole physics steps;
//! - [`Plant::sample`] returns a [`Measurement`]: the true angles plus the internal
//!   disturbance `D_i` and the external sensor noise `D_e` (section 8.4.1: both enter the
//!   *measured* attitude, 0.01 + 0.02 rad² in the paper), and the true body rates plus gyro
//!   noise (default 1e-4 (rad/s)², i.e. 0.01 rad/s ≈ 0.57 °/s per sample, a consumer MEMS
//!   gyro's noise over a 10 Hz bandwidth with margin), rounded to single precision as a
//!   MAVLink ATTITUDE message carries them;
//! - [`Plant::truth`] is the ground truth, for scoring only: it never goes to the
//!   autopilot.
//!
//! Boundaries: no I/O, no clock; noise comes from a ChaCha8 generator seeded by the caller.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tern_model::{
    to_wire_f32, torques_from_forces, wrap_pi, Dynamics, FieldError, Measurement, Motors,
    NoiseSpec, RateSensor, State, VehicleParams,
};

/// The errors of the sensors: their noise, and the gyro's bias. In TOML (`[noise]` of a
/// scenario):
///
/// ```toml
/// [noise]
/// gyro_bias_rad_s = [0.01, 0.0, -0.01]   # a gyro not calibrated quite right
///
/// [noise.gyro]
/// family = "gaussian"
/// variance = 1e-4
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorNoise {
    /// Internal disturbance D_i on each measured angle (the paper: Gaussian, 0.01 rad²).
    pub internal: NoiseSpec,
    /// External sensor noise D_e on each measured angle (the paper: Gaussian, 0.02 rad²).
    pub external: NoiseSpec,
    /// Gyro noise on each measured body rate, (rad/s)² (default Gaussian 1e-4).
    pub gyro: NoiseSpec,
    /// A constant error of each measured body rate `[P, Q, R]`, rad/s (none by default): a
    /// gyro whose zero is off (a MEMS gyro's moves with temperature, and what a start-up
    /// calibration leaves of it remains). The autopilot is not told.
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub gyro_bias_rad_s: [f64; 3],
}

impl Default for SensorNoise {
    fn default() -> Self {
        Self {
            internal: NoiseSpec::gaussian(0.01),
            external: NoiseSpec::gaussian(0.02),
            gyro: NoiseSpec::gaussian(1e-4),
            gyro_bias_rad_s: [0.0; 3],
        }
    }
}

/// Largest gyro bias accepted on any axis, rad/s (about 57 °/s: far beyond any gyro that
/// flies, and far from what breaks the arithmetic).
pub const MAX_GYRO_BIAS_RAD_S: f64 = 1.0;

impl SensorNoise {
    /// No noise at all (the "ideal" run).
    pub fn none() -> Self {
        Self {
            internal: NoiseSpec::gaussian(0.0),
            external: NoiseSpec::gaussian(0.0),
            gyro: NoiseSpec::gaussian(0.0),
            gyro_bias_rad_s: [0.0; 3],
        }
    }

    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        self.internal.validate().map_err(|e| e.within("internal"))?;
        self.external.validate().map_err(|e| e.within("external"))?;
        self.gyro.validate().map_err(|e| e.within("gyro"))?;
        for (k, b) in self.gyro_bias_rad_s.iter().enumerate() {
            if !(b.is_finite() && b.abs() <= MAX_GYRO_BIAS_RAD_S) {
                return Err(FieldError::new(
                    format!("gyro_bias_rad_s[{k}]"),
                    format!("must be finite and within ±{MAX_GYRO_BIAS_RAD_S} rad/s (got {b:?})"),
                ));
            }
        }
        Ok(())
    }
}

/// A constant external torque on the vehicle (a centre of gravity off the axis, a bent
/// arm): body frame (FRD), N·m, acting from `from_s` on. The plant's alone: the autopilot
/// is not told. In TOML:
///
/// ```toml
/// [disturbance]
/// torque_nm = [0.02, 0.02, 0.0]
/// from_s = 0.0
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Disturbance {
    /// Roll, pitch and yaw torque, N·m (body frame).
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub torque_nm: [f64; 3],
    /// When it starts, s from the start of the run.
    pub from_s: f64,
}

/// Largest disturbance torque accepted on any axis, N·m: several times what the motors can
/// answer on roll and pitch (`l × max_force_n` = 1.3 N·m at Table 8.1), so any torque the
/// vehicle could ever meet, and far from what breaks the arithmetic.
pub const MAX_DISTURBANCE_NM: f64 = 10.0;

impl Disturbance {
    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (k, t) in self.torque_nm.iter().enumerate() {
            if !(t.is_finite() && t.abs() <= MAX_DISTURBANCE_NM) {
                return Err(FieldError::new(
                    format!("torque_nm[{k}]"),
                    format!("must be finite and within ±{MAX_DISTURBANCE_NM} N·m (got {t:?})"),
                ));
            }
        }
        if !(self.from_s.is_finite() && (0.0..=86_400.0).contains(&self.from_s)) {
            return Err(FieldError::new(
                "from_s",
                format!("must be in [0, 86400] (got {:?})", self.from_s),
            ));
        }
        Ok(())
    }

    /// The torque acting at `time_us`, N·m.
    pub fn torque_at(&self, time_us: u64) -> [f64; 3] {
        if time_us as f64 >= self.from_s * 1e6 {
            self.torque_nm
        } else {
            [0.0; 3]
        }
    }
}

/// Ground truth at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Simulation time, µs.
    pub time_us: u64,
    /// True state.
    pub state: State,
    /// Forces the motors actually produce, N.
    pub applied_forces_n: [f64; 4],
}

/// The simulated vehicle.
#[derive(Debug, Clone)]
pub struct Plant {
    params: VehicleParams,
    dynamics: Dynamics,
    motors: Motors,
    noise: SensorNoise,
    rate_sensor: RateSensor,
    disturbance: Disturbance,
    rng: ChaCha8Rng,
    state: State,
    command_n: [f64; 4],
    physics_period_us: u64,
    time_us: u64,
}

impl Plant {
    /// A plant at `initial` (t = 0), motors at hover force, integrating every
    /// `physics_period_us` µs, with noise drawn from a generator seeded by `seed`.
    pub fn new(
        params: VehicleParams,
        noise: SensorNoise,
        initial: State,
        physics_period_us: u64,
        seed: u64,
    ) -> Result<Self, FieldError> {
        params.validate()?;
        noise.validate().map_err(|e| e.within("noise"))?;
        if physics_period_us == 0 {
            return Err(FieldError::new("physics_period_us", "must be > 0"));
        }
        if !initial.is_finite() {
            return Err(FieldError::new("initial", "must be finite"));
        }
        let hover = [params.hover_thrust_n() / 4.0; 4];
        Ok(Self {
            params,
            dynamics: Dynamics::new(&params),
            motors: Motors::with_forces(params.motor, hover),
            noise,
            rate_sensor: RateSensor::Gyro,
            disturbance: Disturbance::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            state: initial,
            command_n: hover,
            physics_period_us,
            time_us: 0,
        })
    }

    /// The plant with another rate sensor: with [`RateSensor::None`] its samples carry the
    /// angles alone (rates NaN). The gyro's noise is drawn either way, so the angle noise of
    /// a seed is the same with and without a gyro.
    pub fn with_rate_sensor(mut self, rate_sensor: RateSensor) -> Self {
        self.rate_sensor = rate_sensor;
        self
    }

    /// The plant with an external torque acting on it ([`Disturbance`]); validated.
    pub fn with_disturbance(mut self, disturbance: Disturbance) -> Result<Self, FieldError> {
        disturbance
            .validate()
            .map_err(|e| e.within("disturbance"))?;
        self.disturbance = disturbance;
        Ok(self)
    }

    /// Latches the motor force commands, N. Non-finite or out-of-range values are
    /// handled by the motor model (saturated; NaN is 0 N).
    pub fn set_command(&mut self, forces_n: [f64; 4]) {
        self.command_n = forces_n;
    }

    /// Latches normalised actuator controls, as HIL_ACTUATOR_CONTROLS carries them:
    /// motor i gets `controls[i] × max_force_n` (0..1 of the plant's maximum force; values
    /// outside are saturated, NaN is 0 N). Both harnesses (in-process and SITL) drive the
    /// plant through this call, so they apply the very same forces.
    pub fn set_controls(&mut self, controls: [f32; 4]) {
        let fmax = self.params.motor.max_force_n;
        self.command_n = controls.map(|c| f64::from(c) * fmax);
    }

    /// Integrates `duration_us` (rounded down to whole physics steps).
    pub fn advance(&mut self, duration_us: u64) {
        self.advance_observed(duration_us, |_, _, _| {});
    }

    /// [`Plant::advance`], calling `each_step(state, torque_nm, dt_s)` before every physics
    /// step with the state it starts from and the total torque it integrates under (what a
    /// linearization of the exact discrete step along the flown trajectory needs).
    pub fn advance_observed(
        &mut self,
        duration_us: u64,
        mut each_step: impl FnMut(&State, [f64; 3], f64),
    ) {
        let dt_s = self.physics_period_us as f64 * 1e-6;
        for _ in 0..duration_us / self.physics_period_us {
            let applied = self.motors.step(self.command_n, dt_s);
            let mut torque = torques_from_forces(&self.params, applied);
            if self.disturbance.torque_nm != [0.0; 3] {
                let d = self.disturbance.torque_at(self.time_us);
                for k in 0..3 {
                    torque[k] += d[k];
                }
            }
            each_step(&self.state, torque, dt_s);
            self.state = self.dynamics.rk4_step(&self.state, torque, dt_s);
            self.time_us += self.physics_period_us;
        }
    }

    /// The plant's dynamics (its own model, not the autopilot's).
    pub fn dynamics(&self) -> &Dynamics {
        &self.dynamics
    }

    /// A sensor sample taken now.
    pub fn sample(&mut self) -> Measurement {
        let mut euler = self.state.euler_rad;
        let mut rates = self.state.rates_rad_s;
        for (k, a) in euler.iter_mut().enumerate() {
            let n = self.noise.internal.sample(&mut self.rng)
                + self.noise.external.sample(&mut self.rng);
            *a = if k == 1 { *a + n } else { wrap_pi(*a + n) };
        }
        for (r, bias) in rates.iter_mut().zip(self.noise.gyro_bias_rad_s) {
            *r += bias + self.noise.gyro.sample(&mut self.rng);
        }

        // Sensors report single precision, as MAVLink's ATTITUDE carries it.
        Measurement {
            time_us: self.time_us,
            euler_rad: euler.map(to_wire_f32),
            rates_rad_s: (self.rate_sensor == RateSensor::Gyro).then(|| rates.map(to_wire_f32)),
        }
    }

    /// Ground truth now (for scoring and logs only).
    pub fn truth(&self) -> Truth {
        Truth {
            time_us: self.time_us,
            state: self.state,
            applied_forces_n: self.motors.applied_n(),
        }
    }

    /// Simulation time, µs.
    pub fn time_us(&self) -> u64 {
        self.time_us
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A refused value is written as it was given, short: 1e300, not its 301 digits.
    #[test]
    fn a_refused_torque_is_named_and_written_short() {
        let e = Disturbance {
            torque_nm: [0.0, 1e300, 0.0],
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "torque_nm[1]");
        assert!(e.message.ends_with("(got 1e300)"), "{}", e.message);
    }

    #[test]
    fn hover_command_holds_attitude_and_time_advances_in_whole_steps() {
        let p = VehicleParams::default();
        let mut plant = Plant::new(
            p,
            SensorNoise::none(),
            State::new([0.1, 0.2, 0.3], [0.0; 3]),
            1000,
            1,
        )
        .unwrap();
        plant.set_command([p.hover_thrust_n() / 4.0; 4]);
        plant.advance(2_000_500);
        assert_eq!(plant.time_us(), 2_000_000);
        assert_eq!(plant.truth().state, State::new([0.1, 0.2, 0.3], [0.0; 3]));
        let m = plant.sample();
        // Noise-free, the sensor reports the truth in single precision.
        assert_eq!(m.euler_rad, [0.1, 0.2, 0.3].map(to_wire_f32));
    }

    #[test]
    fn a_constant_torque_spins_the_vehicle_up_against_its_drag() {
        // From rest at the hover split, a roll torque d from t0 on: P(t) = d/k_r (1 −
        // exp(−k_r (t − t0) / Ix)) (level, so no gyroscopic coupling), nothing before t0.
        let p = VehicleParams::default();
        let d = 0.02;
        let plant = Plant::new(p, SensorNoise::none(), State::default(), 1000, 1).unwrap();
        let mut plant = plant
            .with_disturbance(Disturbance {
                torque_nm: [d, 0.0, 0.0],
                from_s: 0.5,
            })
            .unwrap();
        plant.advance(500_000);
        assert_eq!(
            plant.truth().state,
            State::default(),
            "nothing before from_s"
        );
        plant.advance(200_000);
        let t = 0.2;
        let want = d / p.rot_drag_nm_s * (1.0 - (-p.rot_drag_nm_s * t / p.inertia_kg_m2[0]).exp());
        let got = plant.truth().state.rates_rad_s[0];
        assert!((got - want).abs() < 1e-6 * want, "{got} vs {want}");
        // Validated: finite and bounded.
        for bad in [f64::NAN, 1e3] {
            let e = Plant::new(p, SensorNoise::none(), State::default(), 1000, 1)
                .unwrap()
                .with_disturbance(Disturbance {
                    torque_nm: [0.0, bad, 0.0],
                    from_s: 0.0,
                })
                .unwrap_err();
            assert_eq!(e.field, "disturbance.torque_nm[1]");
        }
    }

    #[test]
    fn a_gyro_bias_offsets_every_measured_rate_and_nothing_else() {
        // At rest the measured rates average to the bias: over n samples of a 0.01 rad/s
        // gyro noise, within 4 · 0.01 / sqrt(n). The angles are the unbiased plant's, draw
        // for draw.
        let p = VehicleParams::default();
        let bias = [0.05, -0.2, 0.0];
        let mk = |b| {
            Plant::new(
                p,
                SensorNoise {
                    gyro_bias_rad_s: b,
                    ..SensorNoise::default()
                },
                State::default(),
                1000,
                3,
            )
            .unwrap()
        };
        let (mut biased, mut exact) = (mk(bias), mk([0.0; 3]));
        let n = 400;
        let mut sum = [0.0; 3];
        for _ in 0..n {
            let (a, b) = (biased.sample(), exact.sample());
            assert_eq!(a.euler_rad, b.euler_rad);
            let (ra, rb) = (a.rates_rad_s.unwrap(), b.rates_rad_s.unwrap());
            for k in 0..3 {
                assert!((ra[k] - rb[k] - bias[k]).abs() < 1e-6, "{ra:?} {rb:?}");
                sum[k] += ra[k];
            }
        }
        for k in 0..3 {
            let mean = sum[k] / f64::from(n);
            assert!(
                (mean - bias[k]).abs() < 4.0 * 0.01 / f64::from(n).sqrt(),
                "{mean}"
            );
        }
        // Validated: finite and bounded.
        for bad in [f64::NAN, 1.5] {
            let noise = SensorNoise {
                gyro_bias_rad_s: [0.0, bad, 0.0],
                ..SensorNoise::default()
            };
            assert_eq!(noise.validate().unwrap_err().field, "gyro_bias_rad_s[1]");
        }
    }

    #[test]
    fn without_a_gyro_samples_carry_the_angles_alone_and_the_same_noise() {
        let p = VehicleParams::default();
        let mk = |r| {
            Plant::new(p, SensorNoise::default(), State::default(), 1000, 5)
                .unwrap()
                .with_rate_sensor(r)
        };
        let (mut gyro, mut none) = (mk(RateSensor::Gyro), mk(RateSensor::None));
        for _ in 0..10 {
            let (a, b) = (gyro.sample(), none.sample());
            assert!(a.rates_rad_s.is_some() && b.rates_rad_s.is_none());
            assert_eq!(a.euler_rad, b.euler_rad);
        }
    }

    #[test]
    fn measured_angle_noise_has_the_sum_of_both_variances() {
        let p = VehicleParams::default();
        let mut plant = Plant::new(p, SensorNoise::default(), State::default(), 1000, 9).unwrap();
        let n = 60_000;
        let mut acc = [0.0; 2];
        for _ in 0..n {
            let m = plant.sample();
            acc[0] += m.euler_rad[1] * m.euler_rad[1];
            let r = m.rates_rad_s.unwrap();
            acc[1] += r[0] * r[0];
        }
        assert!((acc[0] / n as f64 / 0.03 - 1.0).abs() < 0.03);
        assert!((acc[1] / n as f64 / 1e-4 - 1.0).abs() < 0.03);
    }
}
