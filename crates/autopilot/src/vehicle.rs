//! The vehicle: the autopilot pipeline plus modes, arming, setpoints, failsafes and the
//! parameter table, as a ground station sees them. Still pure: time comes in as `now_us`.

use crate::params::{self, ParamError, VehicleSettings, PARAMS};
use crate::{Autopilot, AutopilotConfig, ReferenceOutcome, StepOutput};
use std::collections::VecDeque;
use tern_model::{FieldError, Measurement};

/// How serious an event is (maps onto MAVLink's MAV_SEVERITY).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    /// Normal operation.
    Info,
    /// Something the operator should know (a clamp, a timeout).
    Warning,
    /// A failsafe is active.
    Critical,
}

/// Something the operator should be told (a STATUSTEXT on the link).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Event {
    /// Severity.
    pub severity: Severity,
    /// Text, at most 50 characters.
    pub text: String,
}

/// The largest body rate a rate setpoint may ask for, rad/s (about 230 °/s).
pub const MAX_BODY_RATE_RAD_S: f64 = 4.0;

/// The vehicle's modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// Follows the SET_ATTITUDE_TARGET stream (PX4's OFFBOARD); levels at its yaw when the
    /// stream stops for longer than `SP_TIMEOUT_S`.
    Offboard,
    /// Holds level at the yaw it had when the mode was entered (PX4's STABILIZED with
    /// sticks centred); setpoints are ignored.
    Stabilized,
    /// What PX4's Hold means for a vehicle that flies attitude only: level at the yaw it
    /// had when the mode was entered, setpoints ignored (MAVSDK's `offboard.stop()` asks
    /// for it). Flies as [`FlightMode::Stabilized`]; reported as PX4's AUTO.LOITER.
    Hold,
}

impl FlightMode {
    /// Whether the mode holds level at the yaw it was entered with.
    pub fn holds_level(self) -> bool {
        matches!(self, FlightMode::Stabilized | FlightMode::Hold)
    }
}

/// What the vehicle reports as its state (MAVLink's MAV_STATE).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SystemState {
    /// Disarmed and healthy.
    Standby,
    /// Armed, flying.
    Active,
    /// A failsafe is active (sensor loss or setpoint timeout).
    Critical,
}

/// Why a setpoint was not applied.
#[derive(Debug, Clone, PartialEq)]
pub enum SetpointError {
    /// The vehicle is not in offboard mode.
    WrongMode,
    /// The values are invalid.
    Invalid(FieldError),
}

/// Failsafe and health flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Health {
    /// No measurement within `SENS_TIMEOUT_S`.
    pub sensor_lost: bool,
    /// The setpoint stream stopped (offboard only).
    pub setpoint_lost: bool,
    /// No ground-station heartbeat within `GCS_TIMEOUT_S` (when enabled).
    pub gcs_lost: bool,
}

const MAX_EVENTS: usize = 64;

/// The vehicle state machine.
pub struct Vehicle {
    ap: Autopilot,
    settings: VehicleSettings,
    mode: FlightMode,
    intended_mode: FlightMode,
    health: Health,
    last_setpoint_us: Option<u64>,
    /// The last sticks (after the deadband, −1..1: roll, pitch, yaw) and when they came.
    sticks: Option<([f64; 3], u64)>,
    /// Whether the sticks went silent (and the vehicle levelled) since they last spoke.
    sticks_lost: bool,
    last_measurement_us: Option<u64>,
    now_us: u64,
    events: VecDeque<Event>,
    param_generation: u64,
    last_gcs_heartbeat_us: Option<u64>,
    observer_reinits: u64,
    observer_relocks: u64,
    /// Per axis, whether a torque the model does not explain was being cancelled at the
    /// last step.
    torque_cancelled: [bool; 3],
    /// Whether the controller flies on the torque-bias companion because the observer lost
    /// the vehicle (announced once per start).
    on_companion: bool,
    max_particles: usize,
}

impl Vehicle {
    /// A disarmed vehicle in offboard mode.
    pub fn new(
        cfg: AutopilotConfig,
        settings: VehicleSettings,
        seed: u64,
    ) -> Result<Self, FieldError> {
        Ok(Self {
            ap: Autopilot::new(cfg, seed)?,
            settings,
            mode: FlightMode::Offboard,
            intended_mode: FlightMode::Offboard,
            health: Health::default(),
            last_setpoint_us: None,
            sticks: None,
            sticks_lost: false,
            last_measurement_us: None,
            now_us: 0,
            events: VecDeque::new(),
            param_generation: 0,
            last_gcs_heartbeat_us: None,
            observer_reinits: 0,
            observer_relocks: 0,
            torque_cancelled: [false; 3],
            on_companion: false,
            max_particles: tern_estimate::MAX_PARTICLES,
        })
    }

    /// The most particles a `PF_PARTICLES` write may ask for: what the control period
    /// allows on this machine, as the daemon measured it at start (the core reads no
    /// clock). Defaults to the filter's own bound.
    pub fn set_max_particles(&mut self, n: usize) {
        self.max_particles = n.clamp(1, tern_estimate::MAX_PARTICLES);
    }

    /// The bound set by [`Vehicle::set_max_particles`].
    pub fn max_particles(&self) -> usize {
        self.max_particles
    }

    /// Hands the observer the threads its work may also run on ([`Autopilot::set_threads`]).
    pub fn set_threads(&mut self, threads: &'static dyn tern_estimate::Threads) {
        self.ap.set_threads(threads);
    }

    /// The pipeline inside.
    pub fn autopilot(&self) -> &Autopilot {
        &self.ap
    }

    /// Settings (timeouts, stream rates).
    pub fn settings(&self) -> &VehicleSettings {
        &self.settings
    }

    /// The time of the last step, µs.
    pub fn now_us(&self) -> u64 {
        self.now_us
    }

    /// Current mode.
    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// Failsafe flags.
    pub fn health(&self) -> Health {
        self.health
    }

    /// What the vehicle reports as its state.
    pub fn system_state(&self) -> SystemState {
        if self.health.sensor_lost
            || (self.ap.armed() && (self.health.setpoint_lost || self.health.gcs_lost))
        {
            SystemState::Critical
        } else if self.ap.armed() {
            SystemState::Active
        } else {
            SystemState::Standby
        }
    }

    fn emit(&mut self, severity: Severity, text: impl Into<String>) {
        let mut text: String = text.into();
        text.truncate(50);
        if self.events.len() == MAX_EVENTS {
            self.events.pop_front();
        }
        self.events.push_back(Event { severity, text });
    }

    /// Events since the last call, oldest first (at most 64 are kept).
    pub fn drain_events(&mut self) -> Vec<Event> {
        self.events.drain(..).collect()
    }

    /// Level at the current yaw (estimate, else the active reference's yaw).
    fn level_here(&mut self) {
        let yaw = self
            .ap
            .estimate()
            .map(|e| e.euler_rad[2])
            .unwrap_or(self.ap.reference_rad()[2]);
        let _ = self.ap.set_reference([0.0, 0.0, yaw]);
    }

    /// Arms. Refused while the sensors are lost or before the first measurement, unless
    /// `force` (MAVLink's force-arm, param2 = 21196) skips these pre-arm checks; `tern
    /// sitl` force-arms before the first sample so that the flight starts at t = 0, as the
    /// in-process simulation does.
    pub fn arm(&mut self, force: bool) -> Result<(), &'static str> {
        if self.ap.armed() {
            return Ok(());
        }
        if !force && (self.health.sensor_lost || self.ap.estimate().is_none()) {
            self.emit(Severity::Warning, "Arming denied: no attitude estimate");
            return Err("no attitude estimate");
        }
        self.ap.arm();
        // A fresh arm starts the setpoint timeout from now.
        self.last_setpoint_us = Some(self.now_us);
        self.health.setpoint_lost = false;
        self.emit(Severity::Info, "Armed");
        Ok(())
    }

    /// Disarms (motors to 0 N).
    pub fn disarm(&mut self) {
        if self.ap.armed() {
            self.ap.disarm();
            self.emit(Severity::Info, "Disarmed");
        }
    }

    /// Whether the outputs are live.
    pub fn armed(&self) -> bool {
        self.ap.armed()
    }

    /// Changes mode, as a ground station asks; entering one that holds level (Stabilized,
    /// Hold) levels the vehicle at its yaw.
    pub fn set_mode(&mut self, mode: FlightMode) {
        self.intended_mode = mode;
        self.enter_mode(mode);
    }

    /// The mode last asked for by a ground station (a failsafe may fly another).
    pub fn intended_mode(&self) -> FlightMode {
        self.intended_mode
    }

    fn enter_mode(&mut self, mode: FlightMode) {
        if mode != self.mode {
            self.mode = mode;
            if mode.holds_level() {
                self.level_here();
            }
            self.last_setpoint_us = Some(self.now_us);
            self.emit(Severity::Info, format!("Mode {mode:?}"));
        }
    }

    /// A HEARTBEAT arrived from a ground station: call only for senders of type GCS with
    /// another system id than the vehicle's (a spoofed own id never counts).
    pub fn gcs_heartbeat(&mut self) {
        self.last_gcs_heartbeat_us = Some(self.now_us);
        if self.health.gcs_lost {
            self.health.gcs_lost = false;
            self.emit(Severity::Info, "GCS heartbeat regained");
        }
    }

    /// A body-rate setpoint `[p, q, r]` (rad/s, FRD: roll, pitch, yaw rates) from the
    /// ground station, as MAVSDK's `set_attitude_rate` sends it: the reference attitude
    /// turns at these rates from where it is, and the same FL+LQR law tracks it with the
    /// rates as feedforward on its rate states. Each rate must be finite and at most
    /// [`MAX_BODY_RATE_RAD_S`] in magnitude; the stream is watched by the same setpoint
    /// timeout as attitudes (on a timeout the vehicle levels and stops turning).
    pub fn set_rate_target(&mut self, body_rate_rad_s: [f64; 3]) -> Result<(), SetpointError> {
        if self.mode != FlightMode::Offboard {
            return Err(SetpointError::WrongMode);
        }
        if !body_rate_rad_s
            .iter()
            .all(|w| w.is_finite() && w.abs() <= MAX_BODY_RATE_RAD_S)
        {
            return Err(SetpointError::Invalid(FieldError::new(
                "body_rate",
                format!("each rate must be finite and within ±{MAX_BODY_RATE_RAD_S} rad/s"),
            )));
        }
        // Body rates to Euler-angle rates at the reference attitude (ZYX: φ̇ = p + (q sin φ
        // + r cos φ) tan θ, θ̇ = q cos φ − r sin φ, ψ̇ = (q sin φ + r cos φ) / cos θ); the
        // reference pitch stays inside the guard, so cos θ is far from zero.
        let [phi, theta, _] = self.ap.reference_rad();
        let [p, q, r] = body_rate_rad_s;
        let (sp, cp) = phi.sin_cos();
        let euler_rate = [
            p + (q * sp + r * cp) * theta.tan(),
            q * cp - r * sp,
            (q * sp + r * cp) / theta.cos(),
        ];
        self.ap
            .set_reference_rate(euler_rate)
            .map_err(SetpointError::Invalid)?;
        self.setpoint_arrived();
        Ok(())
    }

    /// Sticks from the ground station (MANUAL_CONTROL: QGroundControl's virtual joystick,
    /// a gamepad through MAVProxy), each normalised to −1..1: `pitch` forward positive
    /// (nose down), `roll` right positive, `yaw` clockwise positive. In Stabilized they fly
    /// the vehicle: roll and pitch angles up to `MAN_TILT_DEG` at full stick, a yaw rate up
    /// to `MAN_YAW_DPS`, with a deadband of `MAN_DEADBAND` around centre; when they go
    /// silent for `MAN_TIMEOUT_S` the vehicle levels and holds its yaw. Values beyond full
    /// travel or not finite are refused; in another mode sticks are not used.
    pub fn manual_control(&mut self, pitch: f64, roll: f64, yaw: f64) -> Result<(), SetpointError> {
        let axes = [roll, pitch, yaw];
        if !axes.iter().all(|a| a.is_finite() && a.abs() <= 1.0) {
            return Err(SetpointError::Invalid(FieldError::new(
                "sticks",
                "each axis must be finite and within [-1, 1]",
            )));
        }
        if self.mode != FlightMode::Stabilized {
            return Err(SetpointError::WrongMode);
        }
        let db = self.settings.manual.deadband;
        let shaped = axes.map(|a| {
            if a.abs() <= db {
                0.0
            } else {
                a.signum() * (a.abs() - db) / (1.0 - db)
            }
        });
        self.sticks = Some((shaped, self.now_us));
        if self.sticks_lost {
            self.sticks_lost = false;
            self.emit(Severity::Info, "Manual control regained");
        }
        Ok(())
    }

    /// In Stabilized, turns fresh sticks into the reference (angles, yaw rate); levels once
    /// when they go silent.
    fn fly_sticks(&mut self, now_us: u64) {
        let Some((s, at_us)) = self.sticks else {
            return;
        };
        if self.mode != FlightMode::Stabilized {
            return;
        }
        let m = self.settings.manual;
        let yaw = self.ap.reference_rad()[2];
        if now_us.saturating_sub(at_us) > (m.timeout_s * 1e6) as u64 {
            if !self.sticks_lost {
                self.sticks_lost = true;
                let _ = self.ap.set_reference([0.0, 0.0, yaw]);
                self.emit(Severity::Warning, "Manual control lost: levelling");
            }
            return;
        }
        let tilt = m.max_tilt_deg.to_radians();
        let _ = self.ap.set_reference([s[0] * tilt, -s[1] * tilt, yaw]);
        let _ = self
            .ap
            .set_reference_rate([0.0, 0.0, s[2] * m.max_yaw_rate_deg_s.to_radians()]);
    }

    /// A setpoint was applied: the stream is alive (again).
    fn setpoint_arrived(&mut self) {
        self.last_setpoint_us = Some(self.now_us);
        if self.health.setpoint_lost {
            self.health.setpoint_lost = false;
            self.emit(Severity::Info, "Setpoint stream resumed");
        }
    }

    /// A new attitude setpoint `[φ, θ, ψ]` (rad) from the ground station.
    pub fn set_attitude_target(
        &mut self,
        euler_rad: [f64; 3],
    ) -> Result<ReferenceOutcome, SetpointError> {
        if self.mode != FlightMode::Offboard {
            return Err(SetpointError::WrongMode);
        }
        let outcome = self
            .ap
            .set_reference(euler_rad)
            .map_err(SetpointError::Invalid)?;
        self.setpoint_arrived();
        if let ReferenceOutcome::PitchClamped(p) = outcome {
            self.emit(
                Severity::Warning,
                format!("Pitch setpoint clamped to {:.1} deg", p.to_degrees()),
            );
        }
        Ok(outcome)
    }

    /// One control step at `now_us` (see [`Autopilot::step`]), with the failsafes:
    /// - sensor loss (no measurement for `SENS_TIMEOUT_S`): reported (event, state
    ///   CRITICAL) and the motors go to the safe state, the level hover split `m g / 4` on
    ///   every motor (zero torque: the vehicle keeps its rates decaying by drag rather than
    ///   acting on a stale estimate); cleared by the next measurement;
    /// - setpoint loss in offboard (no setpoint for `SP_TIMEOUT_S`, 0 disables): the
    ///   reference becomes level at the current yaw; cleared by the next setpoint.
    pub fn step(&mut self, now_us: u64, measurement: Option<&Measurement>) -> StepOutput {
        self.now_us = now_us;
        if measurement.is_some_and(|m| m.is_valid()) {
            self.last_measurement_us = Some(now_us);
            if self.health.sensor_lost {
                self.health.sensor_lost = false;
                self.emit(Severity::Info, "Attitude sensor recovered");
            }
        }
        let sensor_timeout_us = (self.settings.sensor_timeout_s * 1e6) as u64;
        if let Some(t) = self.last_measurement_us {
            if !self.health.sensor_lost && now_us.saturating_sub(t) > sensor_timeout_us {
                self.health.sensor_lost = true;
                self.emit(Severity::Critical, "Attitude sensor lost: motors level");
            }
        }
        let sp_timeout_us = (self.settings.setpoint_timeout_s * 1e6) as u64;
        if self.mode == FlightMode::Offboard && self.ap.armed() && sp_timeout_us > 0 {
            if let Some(t) = self.last_setpoint_us {
                if !self.health.setpoint_lost && now_us.saturating_sub(t) > sp_timeout_us {
                    self.health.setpoint_lost = true;
                    self.level_here();
                    self.emit(Severity::Warning, "Setpoint timeout: levelling");
                }
            }
        }
        let gcs_timeout_us = (self.settings.gcs_timeout_s * 1e6) as u64;
        if gcs_timeout_us > 0 && self.ap.armed() && !self.health.gcs_lost {
            if let Some(t) = self.last_gcs_heartbeat_us {
                if now_us.saturating_sub(t) > gcs_timeout_us {
                    self.health.gcs_lost = true;
                    // Hold level; the ground station picks OFFBOARD again when it is
                    // back, so the mode never flaps with a flaky link.
                    self.enter_mode(FlightMode::Stabilized);
                    self.emit(Severity::Critical, "GCS heartbeat lost: holding level");
                }
            }
        }
        self.fly_sticks(now_us);
        let mut out = self.ap.step(now_us, measurement);
        if out.health.reinits > self.observer_reinits {
            self.observer_reinits = out.health.reinits;
            self.emit(Severity::Warning, "Observer diverged: re-initialised");
        }
        if out.health.relocks > self.observer_relocks {
            self.observer_relocks = out.health.relocks;
            self.emit(
                Severity::Warning,
                "Observer moved an angle to where its samples agree",
            );
        }
        let bias_nm = self.ap.torque_bias_nm();
        for (k, axis) in ["roll", "pitch", "yaw"].into_iter().enumerate() {
            let on = bias_nm[k] != 0.0;
            if on && !self.torque_cancelled[k] {
                self.emit(
                    Severity::Warning,
                    format!("Cancelling a {axis} torque of {:.3} Nm", bias_nm[k]),
                );
            }
            self.torque_cancelled[k] = on;
        }
        let on_companion = self.ap.flies_on_companion() && self.ap.observer_lost();
        if on_companion && !self.on_companion {
            self.emit(
                Severity::Warning,
                "Observer lost: flying on the torque-bias EKF",
            );
        }
        self.on_companion = on_companion;
        if self.health.sensor_lost && out.armed {
            let hover = self.ap.config().model.hover_thrust_n() / 4.0;
            out.motor_cmd_n = [hover; 4];
            let c = (hover / self.ap.config().model.motor.max_force_n) as f32;
            out.controls = [c; 4];
            self.ap.override_last_command(out.motor_cmd_n);
        }
        out
    }

    /// Number of parameters.
    pub fn param_count(&self) -> usize {
        PARAMS.len()
    }

    /// Parameter `index`: its name and value.
    pub fn param(&self, index: usize) -> Option<(&'static str, f32)> {
        let v = params::get(self.ap.config(), &self.settings, index)?;
        Some((PARAMS[index].name, v))
    }

    /// Sets parameter `name`; returns its index and the value now in force. Range-checked
    /// and validated as a whole configuration; on error nothing changes. Writing the value
    /// in force changes nothing (no reconfiguration, no new generation to persist). What
    /// would restart the observer (its kind, its settings, the model it propagates) is
    /// refused while armed: a filter rebuilt in flight loses the attitude for a few
    /// samples. `PF_PARTICLES` is bounded by [`Vehicle::max_particles`].
    pub fn set_param(&mut self, name: &str, value: f32) -> Result<(usize, f32), ParamError> {
        let index = params::param_index(name).ok_or_else(|| ParamError::Unknown(name.into()))?;
        let mut cfg = *self.ap.config();
        let mut settings = self.settings;
        let v = params::set(&mut cfg, &mut settings, index, value)?;
        if self.param(index).is_some_and(|(_, now)| now == v) {
            return Ok((index, v));
        }
        if cfg.pf.particles > self.max_particles {
            return Err(ParamError::Rejected(format!(
                "PF_PARTICLES: at most {} particles fit the control period on this machine",
                self.max_particles
            )));
        }
        let old = self.ap.config();
        let restarts_observer = cfg.estimator != old.estimator
            || cfg.pf != old.pf
            || cfg.ekf != old.ekf
            || cfg.model != old.model;
        if restarts_observer && self.ap.armed() {
            return Err(ParamError::Rejected(format!(
                "{name}: changes the observer; only while disarmed"
            )));
        }
        self.ap
            .reconfigure(cfg)
            .map_err(|e| ParamError::Rejected(e.to_string()))?;
        self.settings = settings;
        self.param_generation += 1;
        Ok((index, v))
    }

    /// Counts successful parameter writes (a daemon persists the table when it changes).
    pub fn param_generation(&self) -> u64 {
        self.param_generation
    }

    /// Every parameter as `(name, value)`, in index order.
    pub fn params(&self) -> Vec<(&'static str, f32)> {
        (0..self.param_count())
            .filter_map(|i| self.param(i))
            .collect()
    }

    /// The sensor (plant) started again, its clock back at zero and the vehicle in another
    /// state: forget its clock and the estimate ([`crate::Autopilot::sensor_restarted`]),
    /// and say so.
    pub fn sensor_restarted(&mut self) {
        self.ap.sensor_restarted();
        self.emit(Severity::Warning, "Attitude sensor restarted");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{EstimatorKind, TorqueBiasConfig};

    fn meas(t: u64) -> Measurement {
        Measurement {
            time_us: t,
            euler_rad: [0.0, 0.0, 0.4],
            rates_rad_s: Some([0.0; 3]),
        }
    }

    fn flying() -> Vehicle {
        let cfg = AutopilotConfig {
            estimator: EstimatorKind::Raw,
            ..Default::default()
        };
        let mut v = Vehicle::new(cfg, VehicleSettings::default(), 1).unwrap();
        assert!(v.arm(false).is_err(), "no estimate yet");
        v.step(0, Some(&meas(0)));
        v.arm(false).unwrap();
        v
    }

    /// Sticks in Stabilized: full right roll is `MAN_TILT_DEG` of roll, forward pitch is
    /// nose down, the deadband shapes travel linearly from its edge, full yaw stick turns
    /// the heading at `MAN_YAW_DPS`; silent sticks level the vehicle at the yaw reached;
    /// out-of-range axes are refused, and in Offboard sticks are not used.
    #[test]
    fn sticks_fly_angles_and_a_yaw_rate_and_silence_levels() {
        let mut v = flying();
        assert_eq!(
            v.manual_control(0.0, 1.0, 0.0),
            Err(SetpointError::WrongMode)
        );
        v.set_mode(FlightMode::Stabilized);
        let deg = |r: f64| r.to_degrees();
        let mut t = 4000;
        let mut step = |v: &mut Vehicle, n: u64| {
            for _ in 0..n {
                v.step(t, Some(&meas(t)));
                t += 4000;
            }
        };
        v.manual_control(0.5, 1.0, 0.0).unwrap();
        step(&mut v, 1);
        let r = v.autopilot().reference_rad();
        assert!((deg(r[0]) - 30.0).abs() < 1e-9, "{r:?}");
        assert!(
            (deg(r[1]) + 30.0 * 0.45 / 0.95).abs() < 1e-9,
            "forward is nose down: {r:?}"
        );
        v.manual_control(0.04, -0.04, 0.0).unwrap();
        step(&mut v, 1);
        assert_eq!(
            v.autopilot().reference_rad()[..2],
            [0.0, 0.0],
            "inside the deadband"
        );
        // Full yaw stick for 1 s (re-sent every 0.1 s): 90° of heading.
        let yaw0 = deg(v.autopilot().reference_rad()[2]);
        for _ in 0..10 {
            v.manual_control(0.0, 0.0, 1.0).unwrap();
            step(&mut v, 25);
        }
        let yaw = deg(v.autopilot().reference_rad()[2]) - yaw0;
        assert!((yaw - 90.0).abs() < 1.0, "turned {yaw}");
        // Silent: the last sticks (sent 0.1 s ago) hold until MAN_TIMEOUT_S (0.5 s) after
        // they came, another 36° of turn; then the vehicle levels and keeps that heading.
        step(&mut v, 150);
        let r = v.autopilot().reference_rad();
        assert_eq!(r[..2], [0.0, 0.0]);
        assert!((deg(r[2]) - yaw0 - 126.0).abs() < 1.0, "{r:?}");
        assert_eq!(v.autopilot().reference_rate_rad_s(), [0.0; 3]);
        let texts: Vec<String> = v.drain_events().into_iter().map(|e| e.text).collect();
        assert!(
            texts.iter().any(|t| t.contains("Manual control lost")),
            "{texts:?}"
        );
        for bad in [[1.01, 0.0, 0.0], [0.0, f64::NAN, 0.0], [0.0, 0.0, -1.5]] {
            assert!(matches!(
                v.manual_control(bad[0], bad[1], bad[2]),
                Err(SetpointError::Invalid(_))
            ));
        }
    }

    /// A body-rate setpoint turns the reference at the Euler rates the kinematics give
    /// (closed forms: level, a yaw rate is the heading rate; rolled by φ, a body pitch
    /// rate q splits into θ̇ = q cos φ and ψ̇ = q sin φ / cos θ), the rates feed forward, an
    /// attitude setpoint ends it, and out-of-range or non-finite rates are refused.
    #[test]
    fn body_rate_setpoints_turn_the_reference_by_the_kinematics() {
        let mut v = flying();
        v.set_rate_target([0.0, 0.0, 0.5]).unwrap();
        for k in 1..=250u64 {
            v.step(k * 4000, Some(&meas(k * 4000)));
        }
        let r = v.autopilot().reference_rad();
        assert!((r[2] - 0.5).abs() < 1e-9, "{r:?}");
        assert_eq!(v.autopilot().reference_rate_rad_s(), [0.0, 0.0, 0.5]);
        let phi = 0.5f64;
        v.set_attitude_target([phi, 0.0, 0.0]).unwrap();
        assert_eq!(v.autopilot().reference_rate_rad_s(), [0.0; 3], "ended");
        v.set_rate_target([0.0, 0.2, 0.0]).unwrap();
        let w = v.autopilot().reference_rate_rad_s();
        assert!((w[1] - 0.2 * phi.cos()).abs() < 1e-12 && (w[2] - 0.2 * phi.sin()).abs() < 1e-12);
        for bad in [
            [f64::NAN, 0.0, 0.0],
            [0.0, MAX_BODY_RATE_RAD_S * 1.01, 0.0],
            [0.0, 0.0, f64::INFINITY],
        ] {
            assert!(
                matches!(v.set_rate_target(bad), Err(SetpointError::Invalid(_))),
                "{bad:?}"
            );
        }
        v.set_mode(FlightMode::Stabilized);
        assert_eq!(
            v.autopilot().reference_rate_rad_s(),
            [0.0; 3],
            "levelling ends it"
        );
        assert_eq!(
            v.set_rate_target([0.0, 0.0, 0.1]),
            Err(SetpointError::WrongMode)
        );
    }

    #[test]
    fn setpoint_timeout_levels_at_current_yaw_and_recovers() {
        let mut v = flying();
        v.set_attitude_target([0.3, 0.1, 0.0]).unwrap();
        for k in 1..=250u64 {
            v.step(k * 4000, Some(&meas(k * 4000)));
        }
        assert_eq!(v.autopilot().reference_rad(), [0.3, 0.1, 0.0]);
        for k in 251..=300u64 {
            v.step(k * 4000, Some(&meas(k * 4000)));
        }
        // 1.2 s after the setpoint: levelled at the estimated yaw (0.4 rad).
        assert!(v.health().setpoint_lost);
        assert_eq!(v.system_state(), SystemState::Critical);
        let r = v.autopilot().reference_rad();
        assert_eq!((r[0], r[1]), (0.0, 0.0));
        assert!((r[2] - 0.4).abs() < 1e-3);
        assert!(v
            .drain_events()
            .iter()
            .any(|e| e.text.contains("Setpoint timeout")));
        v.set_attitude_target([0.1, 0.0, 0.0]).unwrap();
        assert!(!v.health().setpoint_lost);
        assert_eq!(v.system_state(), SystemState::Active);
    }

    #[test]
    fn sensor_loss_goes_to_the_safe_state_and_recovers() {
        let mut v = flying();
        v.set_attitude_target([0.3, 0.0, 0.0]).unwrap();
        let out = v.step(4000, Some(&meas(4000)));
        assert!(out.motor_cmd_n[3] > out.motor_cmd_n[1]);
        let out = v.step(600_000, None);
        assert!(v.health().sensor_lost);
        let hover = tern_model::VehicleParams::default().hover_thrust_n() / 4.0;
        assert_eq!(out.motor_cmd_n, [hover; 4]);
        let out = v.step(604_000, Some(&meas(604_000)));
        assert!(!v.health().sensor_lost);
        assert_ne!(out.motor_cmd_n, [hover; 4]);
    }

    /// An observer that started on two wild rolls that agreed moves onto the truth once it
    /// outvotes them, and says so. The gated EKF: it holds one mode, so it must move (the
    /// PF keeps particles away from its start's mode and, here, moves its weight instead).
    #[test]
    fn an_observer_leaving_a_start_on_outliers_says_so() {
        let cfg = AutopilotConfig {
            estimator: EstimatorKind::EkfGated,
            ..Default::default()
        };
        let mut v = Vehicle::new(cfg, VehicleSettings::default(), 3).unwrap();
        // The first two rolls are wild and agree: the start takes them; the truth's samples
        // then agree on another angle, and the observer moves there.
        for (i, roll) in [1.2, 1.22, 0.0, 0.02, -0.01, 0.01, 0.0]
            .into_iter()
            .enumerate()
        {
            let t = i as u64 * 100_000;
            v.step(t, Some(&Measurement::angles_only(t, [roll, 0.0, 0.0])));
            for j in 1..25 {
                v.step(t + j * 4000, None);
            }
        }
        let texts: Vec<String> = v.drain_events().into_iter().map(|e| e.text).collect();
        assert_eq!(
            texts
                .iter()
                .filter(|t| t.contains("Observer moved an angle"))
                .count(),
            1,
            "{texts:?}"
        );
        let roll = v.autopilot().estimate().unwrap().euler_rad[0];
        assert!(roll.abs() < 0.1, "{roll}");
    }

    /// Where the companion leads, the controller flies on it from the first estimate, and
    /// nothing says that the observer was lost while it was not.
    #[test]
    fn a_leading_companion_is_flown_from_the_start_without_a_lost_alarm() {
        let cfg = AutopilotConfig {
            torque_bias: TorqueBiasConfig {
                leads: true,
                ..TorqueBiasConfig::default()
            },
            ..AutopilotConfig::default()
        };
        let mut v = Vehicle::new(cfg, VehicleSettings::default(), 3).unwrap();
        for i in 0..10u64 {
            let t = i * 100_000;
            v.step(t, Some(&Measurement::angles_only(t, [0.1, 0.0, 0.0])));
            for j in 1..25 {
                v.step(t + j * 4000, None);
            }
        }
        assert!(v.autopilot().flies_on_companion());
        assert!(!v.autopilot().observer_lost());
        let texts: Vec<String> = v.drain_events().into_iter().map(|e| e.text).collect();
        assert!(
            !texts.iter().any(|t| t.contains("Observer lost")),
            "{texts:?}"
        );
        let roll = v.autopilot().estimate().unwrap().euler_rad[0];
        assert!((roll - 0.1).abs() < 0.02, "{roll}");
    }

    /// From the angles alone, a vehicle whose samples run away from its model (a torque it
    /// was not told of) says that it cancels one, once, on the loaded axis only.
    #[test]
    fn a_torque_the_model_does_not_explain_is_announced_when_cancelled() {
        // Roll accelerates at 3 rad/s² (0.018 N·m on Table 8.1's vehicle) from t = 0.5 s,
        // sampled at 10 Hz without noise, until it is 2.9 rad off.
        let truth_rad = |t_us: u64| 1.5 * (t_us as f64 * 1e-6 - 0.5).max(0.0).powi(2);
        let fly = |torque_bias: TorqueBiasConfig| {
            let cfg = AutopilotConfig {
                torque_bias,
                ..AutopilotConfig::default()
            };
            let mut v = Vehicle::new(cfg, VehicleSettings::default(), 3).unwrap();
            for i in 0..20u64 {
                let t = i * 100_000;
                v.step(
                    t,
                    Some(&Measurement::angles_only(t, [truth_rad(t), 0.0, 0.0])),
                );
                for j in 1..25 {
                    v.step(t + j * 4000, None);
                }
            }
            v
        };
        let mut v = fly(TorqueBiasConfig::default());
        let texts: Vec<String> = v.drain_events().into_iter().map(|e| e.text).collect();
        let cancelling: Vec<&String> = texts
            .iter()
            .filter(|t| t.starts_with("Cancelling"))
            .collect();
        assert_eq!(cancelling.len(), 1, "{texts:?}");
        assert!(cancelling[0].contains("roll"), "{texts:?}");
        assert!(
            v.autopilot().torque_bias_nm()[0] > 0.005,
            "{:?}",
            v.autopilot().torque_bias_nm()
        );
        // The observer, whose model had no torque, lost the vehicle: the controller flies
        // on the companion, announced once, which follows the vehicle better than the
        // observer alone does.
        assert!(v.autopilot().flies_on_companion());
        let lost = texts.iter().filter(|t| t.contains("Observer lost")).count();
        assert_eq!(lost, 1, "{texts:?}");
        let last_us = 19 * 100_000 + 24 * 4000;
        let error = |v: &Vehicle| {
            let roll = v.autopilot().estimate().unwrap().euler_rad[0];
            tern_model::wrap_pi(roll - truth_rad(last_us)).abs()
        };
        let alone = fly(TorqueBiasConfig::off());
        assert!(!alone.autopilot().flies_on_companion());
        assert!(
            error(&v) < 0.5 * error(&alone),
            "{} against {}",
            error(&v),
            error(&alone)
        );
    }

    #[test]
    fn gcs_heartbeat_loss_holds_level_and_does_not_flap_back() {
        let mut v = flying();
        v.set_param("GCS_TIMEOUT_S", 1.0).unwrap();
        v.step(4000, Some(&meas(4000)));
        // Disabled until a GCS heartbeat was seen at all.
        v.step(2_000_000, Some(&meas(2_000_000)));
        assert!(!v.health().gcs_lost);
        v.gcs_heartbeat();
        v.set_attitude_target([0.3, 0.0, 0.0]).unwrap();
        v.step(2_500_000, Some(&meas(2_500_000)));
        assert_eq!(v.mode(), FlightMode::Offboard);
        v.step(3_100_000, Some(&meas(3_100_000)));
        assert!(v.health().gcs_lost);
        assert_eq!(v.mode(), FlightMode::Stabilized);
        assert_eq!(v.system_state(), SystemState::Critical);
        let r = v.autopilot().reference_rad();
        assert_eq!((r[0], r[1]), (0.0, 0.0));
        v.gcs_heartbeat();
        assert!(!v.health().gcs_lost);
        assert_eq!(
            v.mode(),
            FlightMode::Stabilized,
            "no flapping back to offboard"
        );
        let texts: Vec<String> = v.drain_events().into_iter().map(|e| e.text).collect();
        assert!(texts.iter().any(|t| t.contains("GCS heartbeat lost")));
        assert!(texts.iter().any(|t| t.contains("regained")));
    }

    #[test]
    fn observer_params_wait_for_disarm_and_unchanged_values_change_nothing() {
        let mut v = flying();
        let g = v.param_generation();
        // The value in force: nothing to reconfigure, nothing new to persist.
        let (_, q) = v.param(params::param_index("LQR_Q_ANG").unwrap()).unwrap();
        v.set_param("LQR_Q_ANG", q).unwrap();
        assert_eq!(v.param_generation(), g);
        // A controller weight applies in flight; the observer's settings do not.
        v.set_param("LQR_Q_ANG", q * 2.0).unwrap();
        assert_eq!(v.param_generation(), g + 1);
        for (name, value) in [
            ("EST_TYPE", 0.0),
            ("PF_PARTICLES", 500.0),
            ("PF_ANG_VAR", 0.05),
            ("MOT_FMAX_N", 6.0),
        ] {
            let e = v.set_param(name, value).unwrap_err();
            assert!(
                matches!(e, ParamError::Rejected(ref w) if w.contains("disarmed")),
                "{name}: {e}"
            );
        }
        assert_eq!(v.param_generation(), g + 1, "refusals change nothing");
        v.disarm();
        v.set_param("PF_ANG_VAR", 0.05).unwrap();
        // The particle bound the daemon measured.
        v.set_max_particles(2000);
        assert!(v.set_param("PF_PARTICLES", 2000.0).is_ok());
        let e = v.set_param("PF_PARTICLES", 2001.0).unwrap_err();
        assert!(e.to_string().contains("at most 2000"), "{e}");
    }

    #[test]
    fn params_validate_as_a_whole_and_stabilized_ignores_setpoints() {
        let mut v = flying();
        assert!(matches!(
            v.set_param("NOPE", 1.0),
            Err(ParamError::Unknown(_))
        ));
        // A motor maximum too weak to hover is in range but refused as a configuration.
        assert!(matches!(
            v.set_param("MOT_FMAX_N", 1.0),
            Err(ParamError::Rejected(_))
        ));
        let (i, val) = v.set_param("LQR_Q_ANG", 42.0).unwrap();
        assert_eq!(v.param(i), Some(("LQR_Q_ANG", val)));
        v.set_mode(FlightMode::Stabilized);
        assert_eq!(
            v.set_attitude_target([0.2, 0.0, 0.0]),
            Err(SetpointError::WrongMode)
        );
    }
}
