//! The parameter table a ground station reads and writes.
//!
//! Every parameter is a single-precision float (MAVLink's PARAM_FLOAT encoding) with a
//! name of at most 16 characters, a range and a default; the table maps them onto
//! [`AutopilotConfig`] and the vehicle settings. Order is fixed, so indices are stable.

use crate::{AutopilotConfig, EstimatorKind};
use tern_control::ControllerKind;
use tern_control::LqrDesign;

/// Vehicle-level settings that are not part of the control pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSettings {
    /// Setpoint stream timeout, s (0 disables): the vehicle levels at its yaw after it.
    pub setpoint_timeout_s: f64,
    /// Sensor (plant) timeout, s: the vehicle reports sensor loss after it.
    pub sensor_timeout_s: f64,
    /// Ground-station heartbeat timeout, s (0 disables, the default): when armed and no
    /// GCS heartbeat came for this long, the vehicle switches to stabilized (level).
    pub gcs_timeout_s: f64,
    /// Telemetry rates, Hz, by stream (0 stops a stream).
    pub stream_hz: StreamRates,
    /// Flying by hand (MANUAL_CONTROL in Stabilized).
    pub manual: ManualSettings,
    /// The MAVLink system id the daemon takes at its next start (unless told another).
    pub system_id: u8,
}

/// How sticks (MANUAL_CONTROL) fly the vehicle in Stabilized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ManualSettings {
    /// Roll and pitch angle at full stick, deg.
    pub max_tilt_deg: f64,
    /// Yaw rate at full yaw stick, deg/s.
    pub max_yaw_rate_deg_s: f64,
    /// Stick travel around centre that counts as centred, fraction of full travel.
    pub deadband: f64,
    /// Sticks silent this long, s: the vehicle levels and holds its yaw.
    pub timeout_s: f64,
}

/// Telemetry stream rates, Hz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamRates {
    /// ATTITUDE (the estimate).
    pub attitude: f64,
    /// ATTITUDE_QUATERNION (the estimate).
    pub attitude_quaternion: f64,
    /// ATTITUDE_TARGET (the active reference).
    pub attitude_target: f64,
    /// SERVO_OUTPUT_RAW (motor outputs).
    pub servo_output: f64,
    /// NAMED_VALUE_FLOAT observer health (ESS, innovation).
    pub observer: f64,
    /// SYS_STATUS.
    pub sys_status: f64,
}

impl Default for VehicleSettings {
    fn default() -> Self {
        Self {
            setpoint_timeout_s: 1.0,
            sensor_timeout_s: 0.3,
            gcs_timeout_s: 0.0,
            stream_hz: StreamRates {
                attitude: 50.0,
                attitude_quaternion: 10.0,
                attitude_target: 10.0,
                servo_output: 10.0,
                observer: 5.0,
                sys_status: 1.0,
            },
            manual: ManualSettings {
                max_tilt_deg: 30.0,
                max_yaw_rate_deg_s: 90.0,
                deadband: 0.05,
                timeout_s: 0.5,
            },
            system_id: 1,
        }
    }
}

/// Why a parameter write was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamError {
    /// No parameter of that name.
    Unknown(String),
    /// NaN, infinite, or outside `[min, max]`.
    OutOfRange {
        /// The parameter.
        name: &'static str,
        /// Lowest accepted value.
        min: f32,
        /// Highest accepted value.
        max: f32,
    },
    /// The value is in range but the configuration it makes is refused (e.g. no LQR gain).
    Rejected(String),
}

impl std::fmt::Display for ParamError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamError::Unknown(n) => write!(f, "unknown parameter {n}"),
            ParamError::OutOfRange { name, min, max } => {
                write!(f, "{name} must be in [{min}, {max}]")
            }
            ParamError::Rejected(why) => write!(f, "{why}"),
        }
    }
}

/// One parameter's description.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    /// Name, at most 16 characters.
    pub name: &'static str,
    /// Lowest accepted value.
    pub min: f32,
    /// Highest accepted value.
    pub max: f32,
    /// Whether it is an integer (or a 0/1 switch).
    pub integer: bool,
    /// What it means, with its unit.
    pub doc: &'static str,
}

macro_rules! specs {
    ($($name:literal, $min:expr, $max:expr, $int:expr, $doc:literal;)*) => {
        /// Every parameter, in index order.
        pub const PARAMS: &[ParamSpec] = &[
            $(ParamSpec { name: $name, min: $min, max: $max, integer: $int, doc: $doc },)*
        ];
    };
}

specs! {
    "LQR_Q_ANG", 1e-3, 1e6, false, "LQR weight on angle errors, 1/rad²";
    "LQR_Q_RATE", 0.0, 1e6, false, "LQR weight on Euler-rate errors, s²/rad²";
    "LQR_R", 1e-6, 1e3, false, "LQR weight on the virtual input";
    "LQR_DISCRETE", 0.0, 1.0, true, "0 continuous design (paper), 1 discrete at the control period";
    "EST_TYPE", 0.0, 3.0, true, "observer: 0 particle filter, 1 raw measurement, 2 EKF, 3 gated EKF";
    "PF_PARTICLES", 1.0, 100000.0, true, "particle count";
    "PF_ANG_VAR", 1e-6, 10.0, false, "PF angle likelihood variance, rad²";
    "PF_RATE_VAR", 1e-8, 10.0, false, "PF gyro likelihood variance, (rad/s)²";
    "PF_PROC_ANG", 0.0, 1.0, false, "PF angle process noise, rad²/s";
    "PF_PROC_RATE", 0.0, 10.0, false, "PF rate process noise, (rad/s)²/s";
    "PF_RESAMPLE", 0.01, 1.0, false, "resample when ESS < this fraction of N";
    "PF_SHRINK", 0.01, 1.0, false, "Liu-West shrinkage (1 disables the kernel move)";
    "MOT_FMAX_N", 0.1, 100.0, false, "motor maximum force in the autopilot's model, N";
    "MOT_RATE_N_S", 0.1, 10000.0, false, "motor force rate limit in the autopilot's model, N/s";
    "ATT_MAX_PITCH", 1.0, 89.0, false, "gimbal guard on pitch, deg";
    "SP_TIMEOUT_S", 0.0, 60.0, false, "setpoint stream timeout, s (0 disables)";
    "SENS_TIMEOUT_S", 0.01, 60.0, false, "sensor (plant) timeout, s";
    "GCS_TIMEOUT_S", 0.0, 600.0, false, "GCS heartbeat timeout, s (0 disables)";
    "PF_GATE_SIG", 0.0, 100.0, false, "PF divergence gate, standard deviations (0 disables)";
    "PF_GATE_N", 1.0, 100.0, true, "PF consecutive gated updates before re-initialising";
    "SR_ATT_HZ", 0.0, 500.0, false, "ATTITUDE stream rate, Hz";
    "SR_ATTQ_HZ", 0.0, 500.0, false, "ATTITUDE_QUATERNION stream rate, Hz";
    "SR_ATTTGT_HZ", 0.0, 500.0, false, "ATTITUDE_TARGET stream rate, Hz";
    "SR_SERVO_HZ", 0.0, 500.0, false, "SERVO_OUTPUT_RAW stream rate, Hz";
    "SR_OBS_HZ", 0.0, 100.0, false, "observer health (NAMED_VALUE_FLOAT) rate, Hz";
    "SR_SYS_HZ", 0.0, 50.0, false, "SYS_STATUS stream rate, Hz";
    // Appended, not inserted, so that the older parameters keep their indices.
    "CTRL_TYPE", 0.0, 2.0, true, "attitude law: 0 FL+LQR (paper), 1 LQR linearized at hover, 2 cascaded PID";
    "EKF_GATE", 0.0, 100.0, false, "gated EKF chi-square gate per component (1 dof)";
    "MAN_TILT_DEG", 1.0, 60.0, false, "roll and pitch at full stick (MANUAL_CONTROL in Stabilized), deg";
    "MAN_YAW_DPS", 0.0, 360.0, false, "yaw rate at full yaw stick, deg/s";
    "MAN_DEADBAND", 0.0, 0.5, false, "stick travel around centre read as centred, fraction of full";
    "MAN_TIMEOUT_S", 0.05, 10.0, false, "sticks silent this long: level, hold yaw, s";
    "MAV_SYS_ID", 1.0, 249.0, true, "MAVLink system id, taken at the next start (--sysid and --instance override)";
}

/// Index of a parameter by name.
pub fn param_index(name: &str) -> Option<usize> {
    PARAMS.iter().position(|p| p.name == name)
}

/// Reads parameter `index` from the configuration and settings.
pub fn get(cfg: &AutopilotConfig, s: &VehicleSettings, index: usize) -> Option<f32> {
    let v = match PARAMS.get(index)?.name {
        "LQR_Q_ANG" => cfg.lqr.q_angle,
        "LQR_Q_RATE" => cfg.lqr.q_rate,
        "LQR_R" => cfg.lqr.r,
        "LQR_DISCRETE" => f64::from(u8::from(cfg.lqr.design == LqrDesign::Discrete)),
        "EST_TYPE" => EstimatorKind::ALL
            .iter()
            .position(|k| *k == cfg.estimator)
            .unwrap_or(0) as f64,
        "CTRL_TYPE" => ControllerKind::ALL
            .iter()
            .position(|k| *k == cfg.controller)
            .unwrap_or(0) as f64,
        "EKF_GATE" => cfg.ekf.gate_chi2,
        "PF_PARTICLES" => cfg.pf.particles as f64,
        "PF_ANG_VAR" => cfg.pf.angle_likelihood.variance(),
        "PF_RATE_VAR" => cfg.pf.rate_variance_rad2_s2,
        "PF_PROC_ANG" => cfg.pf.process_angle_rad2_s,
        "PF_PROC_RATE" => cfg.pf.process_rate_rad2_s3,
        "PF_RESAMPLE" => cfg.pf.resample_threshold,
        "PF_SHRINK" => cfg.pf.shrinkage,
        "MOT_FMAX_N" => cfg.model.motor.max_force_n,
        "MOT_RATE_N_S" => cfg.model.motor.rate_limit_n_s,
        "ATT_MAX_PITCH" => cfg.max_pitch_deg,
        "SP_TIMEOUT_S" => s.setpoint_timeout_s,
        "SENS_TIMEOUT_S" => s.sensor_timeout_s,
        "GCS_TIMEOUT_S" => s.gcs_timeout_s,
        "PF_GATE_SIG" => cfg.pf.gate_sigma,
        "PF_GATE_N" => f64::from(cfg.pf.gate_count),
        "SR_ATT_HZ" => s.stream_hz.attitude,
        "SR_ATTQ_HZ" => s.stream_hz.attitude_quaternion,
        "SR_ATTTGT_HZ" => s.stream_hz.attitude_target,
        "SR_SERVO_HZ" => s.stream_hz.servo_output,
        "SR_OBS_HZ" => s.stream_hz.observer,
        "SR_SYS_HZ" => s.stream_hz.sys_status,
        "MAN_TILT_DEG" => s.manual.max_tilt_deg,
        "MAN_YAW_DPS" => s.manual.max_yaw_rate_deg_s,
        "MAN_DEADBAND" => s.manual.deadband,
        "MAN_TIMEOUT_S" => s.manual.timeout_s,
        "MAV_SYS_ID" => f64::from(s.system_id),
        _ => return None,
    };
    Some(v as f32)
}

/// Writes parameter `index` into copies of the configuration and settings; the caller
/// validates and applies them. The value is range-checked (and rounded for integers).
pub fn set(
    cfg: &mut AutopilotConfig,
    s: &mut VehicleSettings,
    index: usize,
    value: f32,
) -> Result<f32, ParamError> {
    let spec = PARAMS
        .get(index)
        .ok_or_else(|| ParamError::Unknown(format!("#{index}")))?;
    if !value.is_finite() || value < spec.min || value > spec.max {
        return Err(ParamError::OutOfRange {
            name: spec.name,
            min: spec.min,
            max: spec.max,
        });
    }
    let value = if spec.integer { value.round() } else { value };
    let v = f64::from(value);
    match spec.name {
        "LQR_Q_ANG" => cfg.lqr.q_angle = v,
        "LQR_Q_RATE" => cfg.lqr.q_rate = v,
        "LQR_R" => cfg.lqr.r = v,
        "LQR_DISCRETE" => {
            cfg.lqr.design = if value >= 0.5 {
                LqrDesign::Discrete
            } else {
                LqrDesign::Continuous
            }
        }
        "EST_TYPE" => cfg.estimator = EstimatorKind::ALL[(value as usize).min(3)],
        "CTRL_TYPE" => cfg.controller = ControllerKind::ALL[(value as usize).min(2)],
        "EKF_GATE" => cfg.ekf.gate_chi2 = v,
        "PF_PARTICLES" => cfg.pf.particles = value as usize,
        "PF_ANG_VAR" => cfg.pf.angle_likelihood = cfg.pf.angle_likelihood.with_variance(v),
        "PF_RATE_VAR" => cfg.pf.rate_variance_rad2_s2 = v,
        "PF_PROC_ANG" => cfg.pf.process_angle_rad2_s = v,
        "PF_PROC_RATE" => cfg.pf.process_rate_rad2_s3 = v,
        "PF_RESAMPLE" => cfg.pf.resample_threshold = v,
        "PF_SHRINK" => cfg.pf.shrinkage = v,
        "MOT_FMAX_N" => cfg.model.motor.max_force_n = v,
        "MOT_RATE_N_S" => cfg.model.motor.rate_limit_n_s = v,
        "ATT_MAX_PITCH" => cfg.max_pitch_deg = v,
        "SP_TIMEOUT_S" => s.setpoint_timeout_s = v,
        "SENS_TIMEOUT_S" => s.sensor_timeout_s = v,
        "GCS_TIMEOUT_S" => s.gcs_timeout_s = v,
        "PF_GATE_SIG" => cfg.pf.gate_sigma = v,
        "PF_GATE_N" => cfg.pf.gate_count = value as u32,
        "SR_ATT_HZ" => s.stream_hz.attitude = v,
        "SR_ATTQ_HZ" => s.stream_hz.attitude_quaternion = v,
        "SR_ATTTGT_HZ" => s.stream_hz.attitude_target = v,
        "SR_SERVO_HZ" => s.stream_hz.servo_output = v,
        "SR_OBS_HZ" => s.stream_hz.observer = v,
        "SR_SYS_HZ" => s.stream_hz.sys_status = v,
        "MAN_TILT_DEG" => s.manual.max_tilt_deg = v,
        "MAN_YAW_DPS" => s.manual.max_yaw_rate_deg_s = v,
        "MAN_DEADBAND" => s.manual.deadband = v,
        "MAN_TIMEOUT_S" => s.manual.timeout_s = v,
        "MAV_SYS_ID" => s.system_id = value as u8,
        other => return Err(ParamError::Unknown(other.to_string())),
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_fit_mavlink_and_every_default_is_in_range_and_round_trips() {
        let cfg = AutopilotConfig::default();
        let s = VehicleSettings::default();
        for (i, p) in PARAMS.iter().enumerate() {
            assert!(p.name.len() <= 16 && p.name.is_ascii(), "{}", p.name);
            assert_eq!(param_index(p.name), Some(i));
            let v = get(&cfg, &s, i).unwrap();
            assert!(v >= p.min && v <= p.max, "{} = {v}", p.name);
            let (mut c2, mut s2) = (cfg, s);
            assert_eq!(set(&mut c2, &mut s2, i, v).unwrap(), v);
            assert_eq!(get(&c2, &s2, i), Some(v));
        }
    }

    #[test]
    fn out_of_range_and_nan_are_refused() {
        let (mut c, mut s) = (AutopilotConfig::default(), VehicleSettings::default());
        let i = param_index("LQR_R").unwrap();
        assert!(matches!(
            set(&mut c, &mut s, i, -1.0),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(
            set(&mut c, &mut s, i, f32::NAN),
            Err(ParamError::OutOfRange { .. })
        ));
        assert_eq!(c.lqr.r, 0.01);
    }
}
