//! The in-process closed loop: plant core + autopilot core, stepped in lockstep.

use crate::Scenario;
use tern_autopilot::{Autopilot, EstimatorKind};
use tern_control::Saturation;
use tern_model::{
    euler_from_wire_quat, wire_quat_from_euler, FieldError, Measurement, NoiseSpec, RateSensor,
    State,
};
use tern_plant::{Disturbance, Plant, SensorNoise};

/// One sensor sample of a run: what the metrics are computed on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Sample time, s.
    pub t_s: f64,
    /// True state.
    pub truth: State,
    /// What the autopilot received.
    pub measurement: Measurement,
    /// The estimate the controller used after this sample.
    pub estimate: State,
    /// The reference in force, rad (NaN where unknown, as in a log without its scenario).
    pub reference_rad: [f64; 3],
}

/// One control step of a run (the time series `--csv` writes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlRow {
    /// Step time, s.
    pub t_s: f64,
    /// True state at the step.
    pub truth: State,
    /// Measurement received at this step, if one was due.
    pub measurement: Option<Measurement>,
    /// Estimate the controller used.
    pub estimate: Option<State>,
    /// Active reference, rad.
    pub reference_rad: [f64; 3],
    /// Motor commands, N.
    pub motor_cmd_n: [f64; 4],
    /// Forces the motors produced at the step, N.
    pub motor_applied_n: [f64; 4],
    /// What the mixer cut.
    pub saturation: Saturation,
}

/// Everything a run produced.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunRecord {
    /// One entry per sensor sample.
    pub samples: Vec<Sample>,
    /// One entry per control step (only when asked for).
    pub rows: Vec<ControlRow>,
}

/// Seeds of the plant's noise and the filter's randomness, derived from the run seed so
/// that the two streams are independent (SplitMix64 finaliser).
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stream id of the plant's noise.
pub const PLANT_STREAM: u64 = 1;
/// Stream id of the autopilot's filter.
pub const AUTOPILOT_STREAM: u64 = 2;

/// The scenario without noise, flown with the pass-through observer of a full-state sensor
/// (angles and rates), the chapter's FL+LQR law, an exact model and no disturbance: the
/// "ideal" (designed) response the tracking error is measured against, whatever sensor set,
/// controller, model mismatch or disturbance the scenario itself has (the designed closed
/// loop `η̈ = −K (z − z_ref)`, which a controller that does not cancel the dynamics only
/// approximates).
pub fn ideal(scn: &Scenario) -> Scenario {
    let mut s = scn.clone();
    s.noise = silent(s.noise);
    s.sensor.rates = RateSensor::Gyro;
    s.disturbance = Disturbance::default();
    s.autopilot.model = None;
    s.autopilot.torque_bias = tern_autopilot::TorqueBiasConfig::off();
    s.autopilot.estimator = EstimatorKind::Raw;
    s.autopilot.controller = tern_control::ControllerKind::FlLqr;
    s
}

/// The noise with every variance and outlier probability zero (the families kept).
pub(crate) fn silent(n: SensorNoise) -> SensorNoise {
    let quiet = |s: NoiseSpec| match s {
        NoiseSpec::Outliers { half_width, .. } => NoiseSpec::Outliers {
            variance: 0.0,
            probability: 0.0,
            half_width,
        },
        other => other.with_variance(0.0),
    };
    SensorNoise {
        internal: quiet(n.internal),
        external: quiet(n.external),
        gyro: quiet(n.gyro),
    }
}

/// The scenario without noise, flown with a noise-free full-state sensor and an exact
/// model but *its own* controller and disturbance: that controller's own noise-free flight,
/// against which its noise sensitivity is measured.
pub fn noise_free(scn: &Scenario) -> Scenario {
    let mut s = ideal(scn);
    s.autopilot.controller = scn.autopilot.controller;
    s
}

/// The scenario's plant, seeded with `seed`'s plant stream: its vehicle, noise, sensor set
/// and disturbance.
pub fn plant_for(scn: &Scenario, seed: u64) -> Result<Plant, FieldError> {
    Plant::new(
        scn.plant,
        scn.noise,
        State::new(scn.initial.euler_rad, scn.initial.rates_rad_s),
        scn.physics_period_us(),
        derive_seed(seed, PLANT_STREAM),
    )?
    .with_rate_sensor(scn.sensor.rates)
    .with_disturbance(scn.disturbance)
}

/// Flies `scn` once with `seed`. `keep_rows` records every control step.
pub fn run(scn: &Scenario, seed: u64, keep_rows: bool) -> Result<RunRecord, FieldError> {
    run_observed(scn, seed, keep_rows, &mut NoObserver)
}

/// What a caller watching a flight from outside is told ([`run_observed`]): the truth
/// only, never anything on the autopilot's input path.
pub trait FlightObserver {
    /// A sensor sample was taken at control step `k` (before the step's command).
    fn sample_taken(&mut self, k: u64);
    /// The plant integrates one physics step of `dt_s` from `state` under `torque_nm`.
    fn physics_step(&mut self, state: &State, torque_nm: [f64; 3], dt_s: f64);
}

/// Watches nothing.
struct NoObserver;

impl FlightObserver for NoObserver {
    fn sample_taken(&mut self, _: u64) {}
    fn physics_step(&mut self, _: &State, _: [f64; 3], _: f64) {}
}

/// [`run`], telling `watch` of every sample and every physics step.
pub fn run_observed(
    scn: &Scenario,
    seed: u64,
    keep_rows: bool,
    watch: &mut dyn FlightObserver,
) -> Result<RunRecord, FieldError> {
    let mut plant = plant_for(scn, seed)?;
    let mut ap = Autopilot::new(scn.autopilot_config(), derive_seed(seed, AUTOPILOT_STREAM))?;
    ap.set_threads(&tern_crew::CREW);
    ap.arm();
    let dt_us = scn.control_period_us();
    let per_sample = scn.steps_per_sample();
    let steps = scn.control_steps();
    let mut rec = RunRecord {
        samples: Vec::with_capacity((steps / per_sample + 1) as usize),
        rows: Vec::with_capacity(if keep_rows { steps as usize } else { 0 }),
    };
    let mut reference = None;
    for k in 0..steps {
        let t_us = k * dt_us;
        let t_s = t_us as f64 * 1e-6;
        let r = scn.reference_at(t_s);
        if reference != Some(r) {
            // Through the same single-precision quaternion a ground station sends, so that
            // SITL over MAVLink sees the same reference to the last bit.
            let wire = euler_from_wire_quat(wire_quat_from_euler(r)).unwrap_or(r);
            // Validated with the scenario; the clamp (if any) is the autopilot's business.
            let _ = ap.set_reference(wire);
            reference = Some(r);
        }
        let truth = plant.truth();
        let measurement = (k % per_sample == 0).then(|| plant.sample());
        if measurement.is_some() {
            watch.sample_taken(k);
        }
        let out = ap.step(t_us, measurement.as_ref());
        if let (Some(m), Some(e)) = (measurement, out.estimate) {
            rec.samples.push(Sample {
                t_s,
                truth: truth.state,
                measurement: m,
                estimate: e,
                reference_rad: r,
            });
        }
        if keep_rows {
            rec.rows.push(ControlRow {
                t_s,
                truth: truth.state,
                measurement,
                estimate: out.estimate,
                reference_rad: out.reference_rad,
                motor_cmd_n: out.motor_cmd_n,
                motor_applied_n: truth.applied_forces_n,
                saturation: out.saturation,
            });
        }
        plant.set_controls(out.controls);
        plant.advance_observed(dt_us, |x, tq, dt| watch.physics_step(x, tq, dt));
    }
    Ok(rec)
}
