//! The paper's LQR outer loop on the Brunovsky form.

use crate::riccati::{c2d_zoh, dlqr, lqr, RiccatiError};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use tern_model::{wrap_pi, FieldError};

/// Which Riccati equation designs the gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LqrDesign {
    /// Continuous-time design (MATLAB `lqr`), as in the paper: K = [100, 100.995] per axis.
    #[default]
    Continuous,
    /// Discrete design for the control period (ZOH, Q·dt and R·dt per step).
    Discrete,
}

/// Weights and design choice of the outer loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LqrConfig {
    /// Weight on each angle error (the paper's Q diagonal at φ, θ, ψ), 1/rad².
    pub q_angle: f64,
    /// Weight on each Euler-rate error (the paper's Q diagonal at φ̇, θ̇, ψ̇), s²/rad².
    pub q_rate: f64,
    /// Weight on each virtual input v (the paper's R diagonal), s⁴/rad².
    pub r: f64,
    /// Continuous (paper) or discrete design.
    pub design: LqrDesign,
}

impl Default for LqrConfig {
    fn default() -> Self {
        Self {
            q_angle: 100.0,
            q_rate: 100.0,
            r: 0.01,
            design: LqrDesign::Continuous,
        }
    }
}

impl LqrConfig {
    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (name, v, strict) in [
            ("q_angle", self.q_angle, true),
            ("q_rate", self.q_rate, false),
            ("r", self.r, true),
        ] {
            if !v.is_finite() || v < 0.0 || (strict && v == 0.0) {
                let bound = if strict { "> 0" } else { ">= 0" };
                return Err(FieldError::new(
                    name,
                    format!("must be finite and {bound} (got {v:?})"),
                ));
            }
        }
        Ok(())
    }
}

/// The LQR gain of `ẋ = A x + B u` with weights `Q`, `R`: continuous (CARE), or discrete
/// for a sampled loop of period `control_period_s` (ZOH, `Q·dt` and `R·dt` per step).
pub(crate) fn design_gain(
    design: LqrDesign,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: DMatrix<f64>,
    r: DMatrix<f64>,
    control_period_s: f64,
) -> Result<DMatrix<f64>, RiccatiError> {
    Ok(match design {
        LqrDesign::Continuous => lqr(a, b, &q, &r)?.0,
        LqrDesign::Discrete => {
            let dt = control_period_s;
            if !(dt.is_finite() && dt > 0.0) {
                return Err(RiccatiError::NotFinite);
            }
            let (ad, bd) = c2d_zoh(a, b, dt);
            dlqr(&ad, &bd, &(q * dt), &(r * dt))?.0
        }
    })
}

/// The outer loop `v = −K (z − z_ref)` on `z = [φ, φ̇, θ, θ̇, ψ, ψ̇]` (eq. 8.55).
#[derive(Debug, Clone, PartialEq)]
pub struct BrunovskyLqr {
    gain: [[f64; 6]; 3],
    config: LqrConfig,
}

impl BrunovskyLqr {
    /// Solves the Riccati equation for the three decoupled double integrators of eq. 8.54;
    /// `control_period_s` is used by the discrete design only.
    pub fn design(cfg: &LqrConfig, control_period_s: f64) -> Result<Self, RiccatiError> {
        let mut a = DMatrix::zeros(6, 6);
        let mut b = DMatrix::zeros(6, 3);
        for axis in 0..3 {
            a[(2 * axis, 2 * axis + 1)] = 1.0;
            b[(2 * axis + 1, axis)] = 1.0;
        }
        let q = DMatrix::from_diagonal(&nalgebra::DVector::from_fn(6, |i, _| {
            if i % 2 == 0 {
                cfg.q_angle
            } else {
                cfg.q_rate
            }
        }));
        let r = DMatrix::identity(3, 3) * cfg.r;
        let k = design_gain(cfg.design, &a, &b, q, r, control_period_s)?;
        let gain = std::array::from_fn(|i| std::array::from_fn(|j| k[(i, j)]));
        Ok(Self { gain, config: *cfg })
    }

    /// The full 3×6 gain.
    pub fn gain(&self) -> &[[f64; 6]; 3] {
        &self.gain
    }

    /// The `[angle, rate]` gain of one axis (0 roll, 1 pitch, 2 yaw).
    pub fn axis_gain(&self, axis: usize) -> [f64; 2] {
        [self.gain[axis][2 * axis], self.gain[axis][2 * axis + 1]]
    }

    /// The configuration it was designed from.
    pub fn config(&self) -> &LqrConfig {
        &self.config
    }

    /// `v = −K (z − z_ref)` with `z_ref = [φ_r, 0, θ_r, 0, ψ_r, 0]`; angle errors are
    /// wrapped to (−π, π] so that a yaw step never goes the long way round.
    pub fn virtual_input(&self, z: &[f64; 6], reference_rad: &[f64; 3]) -> [f64; 3] {
        self.tracking_input(z, reference_rad, &[0.0; 3])
    }

    /// The same law tracking a moving reference: `z_ref = [φ_r, φ̇_r, θ_r, θ̇_r, ψ_r, ψ̇_r]`,
    /// with the Euler-angle rates `reference_rate_rad_s` of a rate setpoint (the angles
    /// being its integral).
    pub fn tracking_input(
        &self,
        z: &[f64; 6],
        reference_rad: &[f64; 3],
        reference_rate_rad_s: &[f64; 3],
    ) -> [f64; 3] {
        let e = [
            wrap_pi(z[0] - reference_rad[0]),
            z[1] - reference_rate_rad_s[0],
            wrap_pi(z[2] - reference_rad[1]),
            z[3] - reference_rate_rad_s[1],
            wrap_pi(z[4] - reference_rad[2]),
            z[5] - reference_rate_rad_s[2],
        ];
        std::array::from_fn(|i| -(0..6).map(|j| self.gain[i][j] * e[j]).sum::<f64>())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_gain_is_the_closed_form_per_axis_and_decoupled() {
        let l = BrunovskyLqr::design(&LqrConfig::default(), 0.004).unwrap();
        for axis in 0..3 {
            let k = l.axis_gain(axis);
            assert!((k[0] - 100.0).abs() < 1e-8);
            assert!((k[1] - 100.995049).abs() < 1e-6);
            for j in 0..6 {
                if j / 2 != axis {
                    assert!(l.gain()[axis][j].abs() < 1e-8);
                }
            }
        }
    }

    #[test]
    fn discrete_design_at_4_ms() {
        let cfg = LqrConfig {
            design: LqrDesign::Discrete,
            ..Default::default()
        };
        let k = BrunovskyLqr::design(&cfg, 0.004).unwrap().axis_gain(1);
        assert!(
            (k[0] - 81.8174).abs() < 1e-3 && (k[1] - 82.8114).abs() < 1e-3,
            "{k:?}"
        );
    }

    #[test]
    fn yaw_error_is_wrapped() {
        let l = BrunovskyLqr::design(&LqrConfig::default(), 0.004).unwrap();
        // At ψ = 3.1 with reference −3.1 the error is wrap(6.2) = 6.2 − 2π ≈ −0.083 rad,
        // so v_ψ = −K e is small and positive (the short way), not −620 rad/s².
        let v = l.virtual_input(&[0.0, 0.0, 0.0, 0.0, 3.1, 0.0], &[0.0, 0.0, -3.1]);
        assert!(v[2] > 0.0 && v[2] < 100.0 * 0.1);
    }
}
