//! Vehicle parameters (Table 8.1) and their validation.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A name that is none of the ones a setting knows (an estimator, a controller, a noise
/// family), with the ones it knows.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} {given:?} ({known})")]
pub struct UnknownName {
    /// What was being named ("estimator").
    pub kind: &'static str,
    /// The name given.
    pub given: String,
    /// The names known, as a user types them.
    pub known: &'static str,
}

impl UnknownName {
    /// `given` is not a `kind`; the known names are `known`.
    pub fn new(kind: &'static str, given: &str, known: &'static str) -> Self {
        Self {
            kind,
            given: given.to_string(),
            known,
        }
    }
}

/// A configuration value that failed validation: which field, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// Dotted path of the offending field, e.g. `plant.inertia_kg_m2[2]`.
    pub field: String,
    /// What is wrong with it, in words.
    pub message: String,
}

impl FieldError {
    /// Builds an error for `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }

    /// Prefixes the field path with `parent.` (used when a struct is nested).
    pub fn within(mut self, parent: &str) -> Self {
        if !parent.is_empty() {
            self.field = format!("{parent}.{}", self.field);
        }
        self
    }
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}`: {}", self.field, self.message)
    }
}

impl std::error::Error for FieldError {}

/// Checks that `value` is finite and strictly positive; the error names `field`.
pub fn require_positive(field: &str, value: f64) -> Result<(), FieldError> {
    if !value.is_finite() {
        return Err(FieldError::new(
            field,
            format!("must be finite (got {value:?})"),
        ));
    }
    if value <= 0.0 {
        return Err(FieldError::new(
            field,
            format!("must be > 0 (got {value:?})"),
        ));
    }
    Ok(())
}

/// Checks that `value` is finite and non-negative; the error names `field`.
pub fn require_non_negative(field: &str, value: f64) -> Result<(), FieldError> {
    if !value.is_finite() {
        return Err(FieldError::new(
            field,
            format!("must be finite (got {value:?})"),
        ));
    }
    if value < 0.0 {
        return Err(FieldError::new(
            field,
            format!("must be >= 0 (got {value:?})"),
        ));
    }
    Ok(())
}

/// Deserializes a fixed-size array that must have exactly `N` elements (serde's own
/// arrays ignore extra ones: `euler_rad = [0, 0, 0, 99]` would fly). For
/// `#[serde(deserialize_with = "tern_model::exact_array")]`.
pub fn exact_array<'de, D, T, const N: usize>(d: D) -> Result<[T; N], D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    let v: Vec<T> = Vec::deserialize(d)?;
    let len = v.len();
    v.try_into().map_err(|_| {
        serde::de::Error::invalid_length(len, &format!("an array of length {N}").as_str())
    })
}

/// Checks that `value` is finite and within `[min, max]`; the error names `field`. For
/// fields whose extremes the code cannot compute with (a step of 1e-12 s, a variance of
/// 1e308), not just the ones that are meaningless.
pub fn require_in(field: &str, value: f64, min: f64, max: f64) -> Result<(), FieldError> {
    if !(value.is_finite() && value >= min && value <= max) {
        return Err(FieldError::new(
            field,
            format!(
                "must be in [{}, {}] (got {value:?})",
                bound_text(min),
                bound_text(max)
            ),
        ));
    }
    Ok(())
}

/// A range's end as a person writes it: `0`, `1`, `0.5`, `300`; `1e-5` and `1e308` where
/// the decimal would run long.
fn bound_text(v: f64) -> String {
    if v == 0.0 || (1e-3..1e6).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// The shortest integration step any observer or model may be configured with, s (a
/// control period of 4 ms is then at most 400 steps).
pub const MIN_STEP_S: f64 = 1e-5;

/// The longest, s.
pub const MAX_STEP_S: f64 = 1.0;

/// Checks an integration step against [`MIN_STEP_S`] and [`MAX_STEP_S`].
pub fn require_step(field: &str, value: f64) -> Result<(), FieldError> {
    require_in(field, value, MIN_STEP_S, MAX_STEP_S)
}

/// Motor limits (section 8.3.2 and the flowchart of Fig. 8.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotorParams {
    /// Largest force one motor can produce, N (the paper: 5 N). The lower bound is 0 N.
    pub max_force_n: f64,
    /// Largest rate of change of one motor's force, N/s (the paper: ±50 N/s).
    pub rate_limit_n_s: f64,
}

impl Default for MotorParams {
    fn default() -> Self {
        Self {
            max_force_n: 5.0,
            rate_limit_n_s: 50.0,
        }
    }
}

impl MotorParams {
    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        require_positive("max_force_n", self.max_force_n)?;
        require_positive("rate_limit_n_s", self.rate_limit_n_s)
    }
}

/// Rigid-body and actuator parameters of the quadrotor, Table 8.1 by default.
///
/// Motor layout ("+" configuration, FRD body frame), as eq. 8.12-8.14 imply with thrust along
/// −z: motor 1 aft (−x), motor 2 right (+y), motor 3 front (+x), motor 4 left (−y). Roll
/// torque `l (F4 − F2)`, pitch torque `l (F3 − F1)`, yaw torque `d (F1 − F2 + F3 − F4)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// Mass m, kg.
    pub mass_kg: f64,
    /// Gravity g, m/s².
    pub gravity_m_s2: f64,
    /// Principal moments of inertia `[Ix, Iy, Iz]`, kg·m².
    #[serde(deserialize_with = "exact_array")]
    pub inertia_kg_m2: [f64; 3],
    /// Distance l from the centre of gravity to each rotor, m.
    pub arm_length_m: f64,
    /// Drag-to-thrust ratio d of the propellers, m (yaw torque per newton of thrust).
    pub drag_thrust_ratio_m: f64,
    /// Rotational drag coefficient k_r, N·m·s.
    pub rot_drag_nm_s: f64,
    /// Translational drag coefficient k_t, kg/s (unused by the attitude model; kept for
    /// completeness of Table 8.1).
    pub trans_drag_kg_s: f64,
    /// Motor limits.
    pub motor: MotorParams,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            mass_kg: 0.5,
            gravity_m_s2: 9.81,
            inertia_kg_m2: [5.90e-3, 5.90e-3, 1.16e-3],
            arm_length_m: 0.255,
            drag_thrust_ratio_m: 2.40e-3,
            rot_drag_nm_s: 1.0e-2,
            trans_drag_kg_s: 1.0e-2,
            motor: MotorParams::default(),
        }
    }
}

impl VehicleParams {
    /// The same vehicle with its inertia times `share`, axis by axis (what an estimate of
    /// the inertia as a share of a model's gives).
    pub fn with_inertia_share(&self, share: [f64; 3]) -> Self {
        Self {
            inertia_kg_m2: std::array::from_fn(|k| self.inertia_kg_m2[k] * share[k]),
            ..*self
        }
    }

    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        require_positive("mass_kg", self.mass_kg)?;
        require_positive("gravity_m_s2", self.gravity_m_s2)?;
        for (i, v) in self.inertia_kg_m2.iter().enumerate() {
            require_positive(&format!("inertia_kg_m2[{i}]"), *v)?;
        }
        require_positive("arm_length_m", self.arm_length_m)?;
        require_positive("drag_thrust_ratio_m", self.drag_thrust_ratio_m)?;
        require_non_negative("rot_drag_nm_s", self.rot_drag_nm_s)?;
        require_non_negative("trans_drag_kg_s", self.trans_drag_kg_s)?;
        self.motor.validate().map_err(|e| e.within("motor"))?;
        let hover_per_motor = self.hover_thrust_n() / 4.0;
        if hover_per_motor >= self.motor.max_force_n {
            return Err(FieldError::new(
                "motor.max_force_n",
                format!(
                    "must exceed the hover force per motor m·g/4 = {hover_per_motor:.3} N (got {:?})",
                    self.motor.max_force_n
                ),
            ));
        }
        Ok(())
    }

    /// Collective thrust that holds the vehicle's weight, `m g`, N.
    pub fn hover_thrust_n(&self) -> f64 {
        self.mass_kg * self.gravity_m_s2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A refused value's range reads as a person writes it, in decimal where that is short.
    #[test]
    fn a_range_refused_is_written_as_a_person_writes_it() {
        let msg = |min, max| require_in("f", -1.0, min, max).unwrap_err().message;
        assert_eq!(msg(0.0, 1.0), "must be in [0, 1] (got -1.0)");
        assert_eq!(msg(-0.5, 300.0), "must be in [-0.5, 300] (got -1.0)");
        assert_eq!(msg(1e-5, 1e308), "must be in [1e-5, 1e308] (got -1.0)");
        assert!(require_in("f", 0.5, 0.0, 1.0).is_ok());
    }

    #[test]
    fn defaults_are_table_8_1_and_valid() {
        let p = VehicleParams::default();
        assert_eq!(p.inertia_kg_m2, [5.9e-3, 5.9e-3, 1.16e-3]);
        assert!(p.validate().is_ok());
    }

    #[test]
    fn negative_inertia_names_the_field() {
        let p = VehicleParams {
            inertia_kg_m2: [5.9e-3, -1.0, 1.16e-3],
            ..Default::default()
        };
        let e = p.validate().unwrap_err();
        assert_eq!(e.field, "inertia_kg_m2[1]");
    }

    #[test]
    fn nan_is_rejected_and_nested_fields_are_named() {
        let mut p = VehicleParams::default();
        p.motor.rate_limit_n_s = f64::NAN;
        let e = p.validate().unwrap_err();
        assert_eq!(e.field, "motor.rate_limit_n_s");
        assert!(e.message.contains("finite"));
    }

    #[test]
    fn motors_too_weak_to_hover_are_rejected() {
        let mut p = VehicleParams::default();
        p.motor.max_force_n = 1.0;
        assert_eq!(p.validate().unwrap_err().field, "motor.max_force_n");
    }
}
