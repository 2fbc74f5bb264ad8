//! Scenario files: what to fly, on which vehicle, with which noise and autopilot.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;
use tern_autopilot::{AutopilotConfig, EstimatorKind, TorqueBiasConfig};
use tern_control::{ControllerKind, LqrConfig, PidConfig};
use tern_estimate::{EkfConfig, PfConfig};
use tern_model::{FieldError, NoiseFamily, NoiseSpec, RateSensor, State, VehicleParams};
use tern_plant::{Disturbance, SensorNoise};

/// A scenario that could not be loaded: the file, the field and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioError {
    /// The file (or `<inline>`).
    pub file: String,
    /// The dotted field path, when known.
    pub field: Option<String>,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.field {
            Some(field) => write!(f, "{}: field `{field}`: {}", self.file, self.message),
            None => write!(f, "{}: {}", self.file, self.message),
        }
    }
}

impl std::error::Error for ScenarioError {}

/// Command-line overrides of a scenario (the same flags on `tern sim`, `tern sitl` and the
/// daemons).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Overrides {
    /// Sensor rate, Hz.
    pub sensor_hz: Option<u32>,
    /// Observer.
    pub estimator: Option<EstimatorKind>,
    /// Attitude law.
    pub controller: Option<ControllerKind>,
    /// Particle count.
    pub particles: Option<usize>,
    /// Match the observers' noise models to the scenario's sensor noise
    /// ([`Scenario::match_observers_to_noise`]).
    pub matched: bool,
    /// Sensor set: whether a gyro measures the rates.
    pub rates: Option<RateSensor>,
}

/// The initial state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// `[φ, θ, ψ]`, rad.
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub euler_rad: [f64; 3],
    /// `[P, Q, R]`, rad/s (default: at rest).
    #[serde(default, deserialize_with = "tern_model::exact_array")]
    pub rates_rad_s: [f64; 3],
}

/// One step of the piecewise-constant reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceStep {
    /// When it takes effect, s from the start.
    pub t_s: f64,
    /// `[φ, θ, ψ]`, rad.
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub euler_rad: [f64; 3],
}

/// The sensor set: what each sample measures.
///
/// ```toml
/// [sensor]
/// rates = "none"   # gyro (default) | none: the chapter's three angles alone
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorSection {
    /// Whether a gyro measures the body rates with every sample.
    pub rates: RateSensor,
}

/// The autopilot section: the autopilot's own model copy and its settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotSection {
    /// Which observer.
    pub estimator: EstimatorKind,
    /// Which attitude law.
    pub controller: ControllerKind,
    /// The autopilot's model; absent means an exact copy of `[plant]`.
    pub model: Option<VehicleParams>,
    /// Outer-loop weights.
    pub lqr: LqrConfig,
    /// Particle filter settings.
    pub pf: PfConfig,
    /// EKF settings.
    pub ekf: EkfConfig,
    /// Cascaded PID gains.
    pub pid: PidConfig,
    /// Gimbal guard, deg.
    pub max_pitch_deg: f64,
    /// Estimating and cancelling the torque the model does not explain.
    pub torque_bias: TorqueBiasConfig,
}

impl Default for AutopilotSection {
    fn default() -> Self {
        let d = AutopilotConfig::default();
        Self {
            estimator: d.estimator,
            controller: d.controller,
            model: None,
            lqr: d.lqr,
            pf: d.pf,
            ekf: d.ekf,
            pid: d.pid,
            max_pitch_deg: d.max_pitch_deg,
            torque_bias: d.torque_bias,
        }
    }
}

/// A scenario, as in `sitl/scenarios/*.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Short name, e.g. `paper-1`.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Which of the paper's two scenarios this reproduces (1 or 2), for the comparison
    /// columns of the tables.
    #[serde(default)]
    pub paper_scenario: Option<u8>,
    /// Length of the run, s.
    pub duration_s: f64,
    /// Plant integration rate, Hz (must divide 1 000 000).
    #[serde(default = "default_physics_hz")]
    pub physics_hz: u32,
    /// Autopilot step rate, Hz (must divide `physics_hz`).
    #[serde(default = "default_control_hz")]
    pub control_hz: u32,
    /// Sensor rate, Hz (must divide `control_hz`); the paper samples at 10 Hz.
    #[serde(default = "default_sensor_hz")]
    pub sensor_hz: u32,
    /// Default seed.
    #[serde(default)]
    pub seed: u64,
    /// Initial state.
    pub initial: Initial,
    /// The reference schedule (before its first step the reference is level, 0 rad).
    pub reference: Vec<ReferenceStep>,
    /// The true vehicle (Table 8.1 by default).
    #[serde(default)]
    pub plant: VehicleParams,
    /// The sensor set (a gyro by default).
    #[serde(default)]
    pub sensor: SensorSection,
    /// Sensor noise.
    #[serde(default)]
    pub noise: SensorNoise,
    /// A torque on the plant the autopilot is not told of (none by default).
    #[serde(default)]
    pub disturbance: Disturbance,
    /// The autopilot.
    #[serde(default)]
    pub autopilot: AutopilotSection,
}

fn default_physics_hz() -> u32 {
    1000
}
fn default_control_hz() -> u32 {
    250
}
fn default_sensor_hz() -> u32 {
    10
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let file = path.display().to_string();
        let text = crate::files::read_text(path).map_err(|e| ScenarioError {
            file: file.clone(),
            field: None,
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, &file)
    }

    /// Reads a scenario, applies `overrides` and validates the result.
    pub fn load_with(path: &Path, overrides: &Overrides) -> Result<Self, ScenarioError> {
        let mut scn = Self::load(path)?;
        if overrides == &Overrides::default() {
            return Ok(scn);
        }
        if let Some(hz) = overrides.sensor_hz {
            scn.sensor_hz = hz;
        }
        if let Some(r) = overrides.rates {
            scn.sensor.rates = r;
        }
        if let Some(e) = overrides.estimator {
            scn.autopilot.estimator = e;
        }
        if let Some(c) = overrides.controller {
            scn.autopilot.controller = c;
        }
        if overrides.matched {
            scn.match_observers_to_noise();
        }
        if let Some(n) = overrides.particles {
            scn.autopilot.pf.particles = n;
        }
        scn.validate().map_err(|e| ScenarioError {
            file: path.display().to_string(),
            field: Some(e.field),
            message: format!("{} (after command-line overrides)", e.message),
        })?;
        Ok(scn)
    }

    /// Parses and validates scenario text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Self, ScenarioError> {
        let scn: Scenario = toml::from_str(text).map_err(|e| {
            let at = e.span().map(|s| s.start.min(text.len()));
            // A missing field is reported at its table: name the table and the field.
            let missing = e
                .message()
                .strip_prefix("missing field `")
                .and_then(|m| m.split('`').next())
                .map(str::to_string);
            let field = match (&missing, at) {
                (Some(f), Some(a)) => Some(match table_at(text, a) {
                    Some(t) => format!("{t}.{f}"),
                    None => f.clone(),
                }),
                (Some(f), None) => Some(f.clone()),
                (None, _) => at.and_then(|a| key_path_at(text, a)),
            };
            ScenarioError {
                file: file.to_string(),
                field,
                message: match at {
                    Some(a) => format!(
                        "{} (line {})",
                        e.message(),
                        text[..a].lines().count().max(1)
                    ),
                    None => e.message().to_string(),
                },
            }
        })?;
        scn.validate().map_err(|e| ScenarioError {
            file: file.to_string(),
            field: Some(e.field),
            message: e.message,
        })?;
        Ok(scn)
    }

    /// Checks every field and the relations between the rates.
    pub fn validate(&self) -> Result<(), FieldError> {
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 86_400.0) {
            return Err(FieldError::new(
                "duration_s",
                format!("must be in (0, 86400] (got {:?})", self.duration_s),
            ));
        }
        if self.physics_hz == 0 || 1_000_000 % self.physics_hz != 0 {
            return Err(FieldError::new(
                "physics_hz",
                format!(
                    "must divide 1000000 (a whole number of µs per step; got {})",
                    self.physics_hz
                ),
            ));
        }
        if self.control_hz == 0
            || self.control_hz > self.physics_hz
            || !self.physics_hz.is_multiple_of(self.control_hz)
        {
            return Err(FieldError::new(
                "control_hz",
                format!(
                    "must divide physics_hz = {} (got {})",
                    self.physics_hz, self.control_hz
                ),
            ));
        }
        if self.sensor_hz == 0 || self.sensor_hz > self.physics_hz {
            return Err(FieldError::new(
                "sensor_hz",
                format!(
                    "must be in 1..=physics_hz = {} (got {})",
                    self.physics_hz, self.sensor_hz
                ),
            ));
        }
        if self.sensor_hz > self.control_hz || !self.control_hz.is_multiple_of(self.sensor_hz) {
            return Err(FieldError::new(
                "sensor_hz",
                format!(
                    "must divide control_hz = {} (got {})",
                    self.control_hz, self.sensor_hz
                ),
            ));
        }
        if self.duration_s * f64::from(self.sensor_hz) < 2.0 {
            return Err(FieldError::new(
                "duration_s",
                format!(
                    "must hold at least two samples at sensor_hz = {} (got {:?} s)",
                    self.sensor_hz, self.duration_s
                ),
            ));
        }
        if let Some(p) = self.paper_scenario {
            if p != 1 && p != 2 {
                return Err(FieldError::new(
                    "paper_scenario",
                    format!("must be 1 or 2 (got {p})"),
                ));
            }
        }
        let init = State::new(self.initial.euler_rad, self.initial.rates_rad_s);
        if !init.is_finite() {
            return Err(FieldError::new(
                "initial",
                "angles and rates must be finite",
            ));
        }
        if self.initial.euler_rad[1].abs() >= std::f64::consts::FRAC_PI_2 {
            return Err(FieldError::new(
                "initial.euler_rad[1]",
                "pitch must be inside (−π/2, π/2)",
            ));
        }
        if self.reference.is_empty() {
            return Err(FieldError::new("reference", "needs at least one step"));
        }
        let mut last_t = f64::NEG_INFINITY;
        for (i, r) in self.reference.iter().enumerate() {
            if !(r.t_s.is_finite() && r.t_s >= 0.0 && r.t_s > last_t) {
                return Err(FieldError::new(
                    format!("reference[{i}].t_s"),
                    "must be finite, >= 0 and increasing",
                ));
            }
            if !r.euler_rad.iter().all(|v| v.is_finite()) {
                return Err(FieldError::new(
                    format!("reference[{i}].euler_rad"),
                    "must be finite",
                ));
            }
            last_t = r.t_s;
        }
        self.plant.validate().map_err(|e| e.within("plant"))?;
        self.noise.validate().map_err(|e| e.within("noise"))?;
        self.disturbance
            .validate()
            .map_err(|e| e.within("disturbance"))?;
        self.autopilot_config()
            .validate()
            .map_err(|e| e.within("autopilot"))?;
        Ok(())
    }

    /// The total variance of a measured angle: internal plus external (the core's, for
    /// outliers), rad².
    pub fn angle_noise_variance(&self) -> f64 {
        self.noise.internal.variance() + self.noise.external.variance()
    }

    /// Tells the observers the truth about the sensor: the PF's angle likelihood becomes
    /// the external noise's family with the total variance (for outliers: the same
    /// probability and width around a core of the total variance), the EKF's angle and
    /// rate variances the total variances, and both the gyro's; with outliers the PF's
    /// divergence test waits for six gated updates in a row instead of three. A designer
    /// who knows the sensor would do the same.
    pub fn match_observers_to_noise(&mut self) {
        let v = self.angle_noise_variance();
        self.autopilot.pf.angle_likelihood = self.noise.external.with_variance(v);
        self.autopilot.pf.rate_variance_rad2_s2 = self.noise.gyro.variance().max(1e-8);
        self.autopilot.ekf.angle_variance_rad2 = v.max(1e-8);
        self.autopilot.ekf.rate_variance_rad2_s2 = self.noise.gyro.variance().max(1e-8);
        if self.noise.external.family() == NoiseFamily::Outliers {
            // Runs of three outliers on one axis are common at 20 %: only a run of six
            // (one in ~20,000 updates) makes the filter think it, not the sensor, is off.
            self.autopilot.pf.gate_count = self.autopilot.pf.gate_count.max(6);
        }
    }

    /// The scenario with its external sensor noise of another family and the same
    /// variance (outliers: 20 % uniform on ±π around the same Gaussian core, as the
    /// comparison's outlier case).
    pub fn with_noise_family(&self, family: NoiseFamily) -> Scenario {
        let mut s = self.clone();
        let v = self.noise.external.variance();
        s.noise.external = match family {
            NoiseFamily::Gaussian => NoiseSpec::gaussian(v),
            NoiseFamily::StudentT => NoiseSpec::StudentT {
                variance: v,
                dof: 4.0,
            },
            NoiseFamily::Uniform => NoiseSpec::Uniform { variance: v },
            NoiseFamily::Outliers => NoiseSpec::Outliers {
                variance: v,
                probability: 0.2,
                half_width: std::f64::consts::PI,
            },
        };
        s
    }

    /// The autopilot's full configuration for this scenario.
    pub fn autopilot_config(&self) -> AutopilotConfig {
        let a = &self.autopilot;
        AutopilotConfig {
            model: a.model.unwrap_or(self.plant),
            lqr: a.lqr,
            estimator: a.estimator,
            pf: a.pf,
            ekf: a.ekf,
            controller: a.controller,
            pid: a.pid,
            max_pitch_deg: a.max_pitch_deg,
            control_period_s: 1.0 / self.control_hz as f64,
            motor_model_step_s: 1.0 / self.physics_hz as f64,
            torque_bias: a.torque_bias,
        }
    }

    /// Physics period, µs.
    pub fn physics_period_us(&self) -> u64 {
        1_000_000 / self.physics_hz as u64
    }

    /// Control period, µs.
    pub fn control_period_us(&self) -> u64 {
        1_000_000 / self.control_hz as u64
    }

    /// Control steps per sensor sample.
    pub fn steps_per_sample(&self) -> u64 {
        (self.control_hz / self.sensor_hz) as u64
    }

    /// Number of control steps in the run.
    pub fn control_steps(&self) -> u64 {
        (self.duration_s * self.control_hz as f64).round() as u64
    }

    /// The reference in force at `t_s` (level before the first step).
    pub fn reference_at(&self, t_s: f64) -> [f64; 3] {
        self.reference
            .iter()
            .rev()
            .find(|r| r.t_s <= t_s + 1e-12)
            .map(|r| r.euler_rad)
            .unwrap_or([0.0; 3])
    }
}

/// The dotted path of the key whose line starts at or contains byte `at`: the nearest
/// `[table]` header above it, then the key (best effort, for error messages).
/// The table whose header is at or before byte `at` (`noise.external` for
/// `[noise.external]`, `reference` for `[[reference]]`).
fn table_at(text: &str, at: usize) -> Option<String> {
    let line_end = text[at..].find('\n').map_or(text.len(), |i| at + i);
    text[..line_end]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string())
}

fn key_path_at(text: &str, at: usize) -> Option<String> {
    let line_start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next()?.trim();
    let key = line.split('=').next()?.trim();
    if key.is_empty() || key.starts_with('[') {
        return None;
    }
    let table = text[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    Some(match table {
        Some(t) => format!("{t}.{key}"),
        None => key.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = r#"
name = "t"
duration_s = 1.0
[initial]
euler_rad = [0.0, 0.0, 0.0]
[[reference]]
t_s = 0.0
euler_rad = [0.1, 0.0, 0.0]
"#;

    fn err(extra: &str) -> ScenarioError {
        Scenario::parse(&format!("{MIN}{extra}"), "x.toml").unwrap_err()
    }

    #[test]
    fn minimal_file_takes_defaults() {
        let s = Scenario::parse(MIN, "x.toml").unwrap();
        assert_eq!((s.physics_hz, s.control_hz, s.sensor_hz), (1000, 250, 10));
        assert_eq!(s.control_steps(), 250);
        assert_eq!(s.steps_per_sample(), 25);
        assert_eq!(s.autopilot_config().model, VehicleParams::default());
    }

    /// A scenario that sets one EKF key keeps the autopilot's other EKF settings: the gated
    /// EKF keeps its gate.
    #[test]
    fn one_ekf_key_keeps_the_gate() {
        let s = Scenario::parse(
            &format!("{MIN}[autopilot.ekf]\ninitial_gyro_bias_std_rad_s = 0.01\n"),
            "x.toml",
        )
        .unwrap();
        let want = EkfConfig {
            initial_gyro_bias_std_rad_s: 0.01,
            ..AutopilotConfig::default().ekf
        };
        assert_eq!(s.autopilot.ekf, want);
        assert!(s.autopilot.ekf.gate_chi2 > 0.0);
    }

    #[test]
    fn errors_name_the_file_and_the_field() {
        let e = err("[plant]\ninertia_kg_m2 = [5.9e-3, -1.0, 1.16e-3]\n");
        assert_eq!(e.field.as_deref(), Some("plant.inertia_kg_m2[1]"));
        assert!(e
            .to_string()
            .starts_with("x.toml: field `plant.inertia_kg_m2[1]`"));
        let e = err("[autopilot.pf]\nparticles = 0\n");
        assert_eq!(e.field.as_deref(), Some("autopilot.pf.particles"));
        let e = err("[noise.external]\nfamily = \"gaussian\"\nvariance = nan\n");
        assert_eq!(e.field.as_deref(), Some("noise.external.variance"));
        let e = Scenario::parse(
            &MIN.replace("duration_s = 1.0", "duration_s = 1.0\nsensor_hz = 2000"),
            "x.toml",
        )
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("sensor_hz"));
        let e = err("[autopilot]\nbogus = 1\n");
        assert!(e.message.contains("bogus"), "{e}");
        assert_eq!(e.field.as_deref(), Some("autopilot.bogus"));
        assert!(e.to_string().starts_with("x.toml: "));
    }

    #[test]
    fn reference_schedule_is_piecewise_constant() {
        let s = Scenario::parse(
            &format!("{MIN}[[reference]]\nt_s = 0.5\neuler_rad = [0.0, 0.2, 0.0]\n"),
            "x",
        )
        .unwrap();
        assert_eq!(s.reference_at(0.49), [0.1, 0.0, 0.0]);
        assert_eq!(s.reference_at(0.5), [0.0, 0.2, 0.0]);
    }
}
