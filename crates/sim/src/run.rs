//! The in-process closed loop: the daemons' two nodes, stepped in lockstep, their
//! datagrams passed in memory.

use crate::Scenario;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use tern_autopilot::{EstimatorKind, Vehicle, VehicleSettings};
use tern_control::Saturation;
use tern_link::outbox::Outbox;
use tern_link::{
    convert, MavCmd, AUTOPILOT_COMPID, FORCE_ARM_MAGIC, GCS_COMPID, GCS_SYSID, VEHICLE_SYSID,
};
use tern_model::{FieldError, Measurement, NoiseSpec, RateSensor, State};
use tern_node::autopilot::{AutopilotNode, Link, NodeOptions};
use tern_node::plant::{PlantNode, PlantNodeOptions};
use tern_node::Mode;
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
    /// The estimate the controller used after this sample; `None` while the observer had
    /// not started (it waited on this sample): the estimate columns skip such samples, the
    /// noise and tracking columns do not.
    pub estimate: Option<State>,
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

/// The noise with every variance, outlier probability and bias zero (the families kept).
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
        gyro_bias_rad_s: [0.0; 3],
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

/// Simulation time between two setpoints of a flight's ground station, µs (`tern sim`'s
/// in-memory one and `tern sitl`'s, which grants the plant its horizons at the same times):
/// well inside the vehicle's setpoint timeout.
pub const SETPOINT_PERIOD_US: u64 = 500_000;

/// When a flight's ground station sends its setpoint, µs: every [`SETPOINT_PERIOD_US`] and
/// at each reference step, each at the first control step at or after it, in order, with
/// the flight's end last.
pub fn setpoint_times_us(scn: &Scenario) -> Vec<u64> {
    let dt_us = scn.control_period_us();
    let end_us = scn.control_steps() * dt_us;
    let mut times: Vec<u64> = (0..)
        .map(|k| (k * SETPOINT_PERIOD_US).div_ceil(dt_us) * dt_us)
        .take_while(|t| *t < end_us)
        .collect();
    for r in &scn.reference {
        // A reference step takes effect at the first control step at or after it.
        let t = ((r.t_s * 1e6 / dt_us as f64).ceil() as u64) * dt_us;
        if t < end_us {
            times.push(t);
        }
    }
    times.sort_unstable();
    times.dedup();
    times.push(end_us);
    times
}

/// The addresses of the in-memory flight's three parties (nothing is bound to them: they
/// only tell the nodes who sent what).
const PLANT_ADDR: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 1);
const AUTOPILOT_ADDR: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 2);
const GCS_ADDR: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 3);

/// [`run`], telling `watch` of every sample and every physics step.
///
/// The flight is the daemons' own: a [`PlantNode`] and an [`AutopilotNode`] in lockstep,
/// their MAVLink datagrams passed in memory, and a ground station that force-arms the
/// vehicle at t = 0 and sends the scenario's reference as SET_ATTITUDE_TARGET at
/// [`setpoint_times_us`], as `tern sitl` does over UDP (which is why the two print the
/// same numbers).
pub fn run_observed(
    scn: &Scenario,
    seed: u64,
    keep_rows: bool,
    watch: &mut dyn FlightObserver,
) -> Result<RunRecord, FieldError> {
    fly(scn, seed, keep_rows, watch, &mut |_| 1)
}

/// Which way a datagram of the in-memory flight goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Hop {
    /// Plant to autopilot: a step's sample and tick.
    ToAutopilot,
    /// Autopilot to plant: the answer.
    ToPlant,
}

/// Lockstep re-sends of one tick before an in-memory flight gives up.
const MEMORY_RETRIES: u32 = 50;

/// [`run_observed`] with `copies(hop)` saying how many times each datagram arrives now (0:
/// lost, 2: duplicated; [`run_observed`] delivers each once), and for an answer above 2,
/// once now and once more during the next step (a late duplicate). A tick left unanswered
/// is re-sent by the plant as over UDP, on a clock that moves only when the flight is stuck.
fn fly(
    scn: &Scenario,
    seed: u64,
    keep_rows: bool,
    watch: &mut dyn FlightObserver,
    copies: &mut dyn FnMut(Hop) -> u8,
) -> Result<RunRecord, FieldError> {
    let dt_us = scn.control_period_us();
    let steps = scn.control_steps();
    let mut plant = PlantNode::new(
        plant_for(scn, seed)?,
        PlantNodeOptions {
            mode: Mode::Lockstep,
            autopilot: AUTOPILOT_ADDR,
            autopilot_sysid: VEHICLE_SYSID,
            control_period_us: dt_us,
            steps_per_sample: scn.steps_per_sample(),
            steps,
            speed: None,
            initial_controls: [0.0; 4],
            gated: false,
            truth: None,
            answer_timeout_us: 1,
            max_retries: MEMORY_RETRIES,
            forever: false,
        },
    );
    let mut vehicle = Vehicle::new(
        scn.autopilot_config(),
        VehicleSettings::default(),
        derive_seed(seed, AUTOPILOT_STREAM),
    )?;
    vehicle.set_threads(&tern_crew::CREW);
    let mut ap = AutopilotNode::new(
        vehicle,
        NodeOptions {
            mode: Mode::Lockstep,
            gcs_peers: Vec::new(),
            plant_peer: None,
            generic: false,
            system_id: VEHICLE_SYSID,
            arm_on_start: false,
            record: false,
            signing: None,
            persist_signing: false,
            control_period_us: dt_us,
            telemetry_period_us: 10_000,
            catch_up: false,
        },
    );
    let mut gcs = Outbox::new(GCS_SYSID, GCS_COMPID);
    // Force-arm: the flight starts at t = 0, before the first sample.
    let arm = convert::command_long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE_ARM_MAGIC);
    ap.handle_gcs(&gcs.encode(&arm), GCS_ADDR, 0, 0);
    let setpoints = setpoint_times_us(scn);
    let mut next_setpoint = 0;
    // The plant's clock: only its re-sends move it.
    let mut now_us = 0u64;
    // Answers that arrive once more, late, during the next step.
    let mut late: Vec<Vec<u8>> = Vec::new();
    let mut rec = RunRecord {
        samples: Vec::with_capacity((steps / scn.steps_per_sample() + 1) as usize),
        rows: Vec::with_capacity(if keep_rows { steps as usize } else { 0 }),
    };
    for k in 0..steps {
        let t_us = k * dt_us;
        let t_s = t_us as f64 * 1e-6;
        let r = scn.reference_at(t_s);
        if setpoints.get(next_setpoint) == Some(&t_us) {
            let sp = convert::set_attitude_target(
                (t_us / 1000) as u32,
                r,
                VEHICLE_SYSID,
                AUTOPILOT_COMPID,
            );
            ap.handle_gcs(&gcs.encode(&sp), GCS_ADDR, t_us, 0);
            next_setpoint += 1;
        }
        plant.handle_timeout(now_us);
        let Some((truth, measurement)) = plant.waiting_step().map(|(t, m)| (*t, m.copied())) else {
            return Err(FieldError::new(
                "flight",
                "the plant did not start its step",
            ));
        };
        if measurement.is_some() {
            watch.sample_taken(k);
        }
        for d in late.drain(..) {
            plant.handle_autopilot_observed(&d, AUTOPILOT_ADDR, &mut |x, tq, dt| {
                watch.physics_step(x, tq, dt)
            });
        }
        while plant.steps_done() == k {
            while let Some(d) = plant.poll_transmit() {
                for _ in 0..copies(Hop::ToAutopilot) {
                    ap.handle_plant(d.bytes, PLANT_ADDR, t_us);
                }
            }
            while let Some(d) = ap.poll_transmit() {
                if d.link != Link::Plant {
                    continue;
                }
                let n = copies(Hop::ToPlant);
                for _ in 0..n.min(2) {
                    plant.handle_autopilot_observed(&d.bytes, AUTOPILOT_ADDR, &mut |x, tq, dt| {
                        watch.physics_step(x, tq, dt)
                    });
                }
                if n > 2 {
                    late.push(d.bytes);
                }
            }
            while ap.poll_event().is_some() {}
            if plant.steps_done() == k {
                // Lost on the way: the plant's answer timeout, then its re-send.
                match plant.poll_timeout() {
                    Some(due) if plant.finished().is_none() => {
                        now_us = now_us.max(due);
                        plant.handle_timeout(now_us);
                    }
                    _ => {
                        return Err(FieldError::new(
                            "flight",
                            "the autopilot did not answer a tick",
                        ))
                    }
                }
            }
        }
        // The tick's answer: the autopilot stepped on it once, however often it came.
        let Some(out) = ap.last_output().copied() else {
            return Err(FieldError::new("flight", "the autopilot did not step"));
        };
        if let Some(m) = measurement {
            rec.samples.push(Sample {
                t_s,
                truth: truth.state,
                measurement: m,
                estimate: out.estimate,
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
    }
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(extra: &str) -> Scenario {
        let text = format!(
            "name = \"t\"\nduration_s = 1.3\ncontrol_hz = 125\nsensor_hz = 5\n[initial]\neuler_rad = [0.0, 0.0, 0.0]\n\
             [[reference]]\nt_s = 0.0\neuler_rad = [0.1, 0.0, 0.0]\n{extra}"
        );
        Scenario::parse(&text, "t.toml").unwrap()
    }

    #[test]
    fn setpoints_every_half_second_and_at_each_step_on_the_control_grid() {
        // 125 Hz: a period of 8 ms, so 0.5 s and 0.7 s fall between two steps.
        let s = scenario("[[reference]]\nt_s = 0.7\neuler_rad = [0.2, 0.0, 0.0]\n");
        let dt = s.control_period_us();
        assert_eq!(dt, 8_000);
        let on_grid = |t_us: u64| t_us.div_ceil(dt) * dt;
        let end = s.control_steps() * dt;
        assert_eq!(
            setpoint_times_us(&s),
            vec![
                0,
                on_grid(500_000),
                on_grid(700_000),
                on_grid(1_000_000),
                end
            ]
        );
        // The reference step takes effect where its setpoint is sent.
        let at = on_grid(700_000);
        assert_eq!(s.reference_at(at as f64 * 1e-6), [0.2, 0.0, 0.0]);
        assert_eq!(s.reference_at((at - dt) as f64 * 1e-6), [0.1, 0.0, 0.0]);
    }

    /// A flight whose datagrams are lost (a fifth each way), duplicated (a tenth) and, for
    /// answers, delivered again late, during the next step (a tenth) is the flight without
    /// loss, bit for bit: each lost tick is re-sent as it was, the vehicle answers a
    /// repeated tick again without a second step, a stale repeated sample is refused, and
    /// the plant takes only the answer to the tick it waits for.
    #[test]
    fn lost_and_duplicated_datagrams_change_nothing_in_lockstep() {
        for extra in ["", "[sensor]\nrates = \"gyro\"\n"] {
            let s = scenario(extra);
            let clean = run(&s, 5, true).unwrap();
            let mut state = 0x9E37_79B9_7F4A_7C15u64;
            let (mut lost, mut doubled, mut late_answers) = ([0u32; 2], [0u32; 2], 0u32);
            let mut copies = |hop: Hop| {
                // xorshift64*: a fixed, seeded sequence of fates.
                state ^= state >> 12;
                state ^= state << 25;
                state ^= state >> 27;
                let u =
                    (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
                let i = usize::from(hop == Hop::ToPlant);
                if u < 0.2 {
                    lost[i] += 1;
                    0
                } else if u < 0.3 {
                    doubled[i] += 1;
                    2
                } else if u < 0.4 && hop == Hop::ToPlant {
                    late_answers += 1;
                    3
                } else {
                    1
                }
            };
            let lossy = fly(&s, 5, true, &mut NoObserver, &mut copies).unwrap();
            assert!(lost.iter().all(|n| *n > 10) && doubled.iter().all(|n| *n > 5));
            assert!(late_answers > 5);
            assert_eq!(lossy, clean, "{extra}: lost {lost:?}, doubled {doubled:?}");
        }
    }

    #[test]
    fn a_vehicle_that_never_answers_ends_the_flight_with_an_error() {
        let s = scenario("");
        let mut copies = |hop: Hop| u8::from(hop == Hop::ToAutopilot);
        let e = fly(&s, 5, false, &mut NoObserver, &mut copies).unwrap_err();
        assert_eq!(e.field, "flight");
    }

    /// Counts what a watcher is told.
    #[derive(Default)]
    struct Count {
        samples: Vec<u64>,
        physics: u64,
    }

    impl FlightObserver for Count {
        fn sample_taken(&mut self, k: u64) {
            self.samples.push(k);
        }
        fn physics_step(&mut self, _: &State, _: [f64; 3], dt_s: f64) {
            assert!(dt_s > 0.0);
            self.physics += 1;
        }
    }

    #[test]
    fn an_in_memory_flight_is_every_step_every_sample_and_every_physics_step() {
        let s = scenario("");
        let mut watch = Count::default();
        let rec = run_observed(&s, 3, true, &mut watch).unwrap();
        let steps = s.control_steps();
        assert_eq!(rec.rows.len() as u64, steps);
        let sampled: Vec<u64> = (0..steps)
            .filter(|k| k.is_multiple_of(s.steps_per_sample()))
            .collect();
        assert_eq!(watch.samples, sampled);
        assert_eq!(
            watch.physics,
            steps * (s.control_period_us() / s.physics_period_us())
        );
        // Armed from the first step: the motors are commanded, within their limits.
        let fmax = s.plant.motor.max_force_n;
        assert!(rec
            .rows
            .iter()
            .all(|r| r.motor_cmd_n.iter().all(|f| (0.0..=fmax).contains(f))));
        assert!(rec.rows[0].motor_cmd_n.iter().any(|f| *f > 0.0));
        // Every sample is kept, and every one after the observer's start has its
        // estimate; the run repeats.
        assert_eq!(rec.samples.len(), sampled.len());
        let first = rec
            .samples
            .iter()
            .position(|s| s.estimate.is_some())
            .unwrap();
        assert!(first <= 2 && rec.samples[first..].iter().all(|s| s.estimate.is_some()));
        assert_eq!(run(&s, 3, true).unwrap(), rec);
    }
}
