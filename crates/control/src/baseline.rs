//! The baseline controllers the chapter's FL+LQR is compared with: an LQR designed on the
//! model linearized at hover, and a PX4-style cascaded PID.

use crate::lqr::{design_gain, LqrConfig};
use crate::riccati::RiccatiError;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use tern_model::{euler_to_quat, require_non_negative, wrap_pi, FieldError, State, VehicleParams};

/// Which attitude law turns the estimate and the reference into torques.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// Feedback linearization with the LQR outer loop (the chapter's method).
    #[default]
    FlLqr,
    /// LQR on the model linearized at hover (η = 0, ω = 0), same weights.
    LqrHover,
    /// Cascaded PID: quaternion attitude error → body-rate setpoint → rate PID.
    Pid,
}

impl ControllerKind {
    /// Short name, as on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            ControllerKind::FlLqr => "fl_lqr",
            ControllerKind::LqrHover => "lqr_hover",
            ControllerKind::Pid => "pid",
        }
    }

    /// Every kind, in a fixed order.
    pub const ALL: [ControllerKind; 3] = [
        ControllerKind::FlLqr,
        ControllerKind::LqrHover,
        ControllerKind::Pid,
    ];
}

impl std::str::FromStr for ControllerKind {
    type Err = tern_model::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "fl_lqr" | "fl-lqr" => Ok(Self::FlLqr),
            "lqr_hover" | "lqr-hover" => Ok(Self::LqrHover),
            "pid" => Ok(Self::Pid),
            _ => Err(tern_model::UnknownName::new(
                "controller",
                s,
                "fl_lqr, lqr_hover, pid",
            )),
        }
    }
}

/// An LQR on the attitude dynamics linearized at hover: per axis `η̇ = ω`,
/// `J ω̇ = τ − k_r ω` (the gyroscopic terms and `W(η)` vanish to first order there), with
/// the input taken as the angular acceleration `τ / J` so that the weights mean what they
/// mean in the FL design. The law `τ = −J K [η − η_r, ω]` uses the body rates as if they
/// were Euler rates and cancels no coupling: exact at hover, increasingly wrong away from
/// it, which is what the comparison is about.
#[derive(Debug, Clone, PartialEq)]
pub struct HoverLqr {
    /// `[angle, rate]` gain per axis.
    gain: [[f64; 2]; 3],
    inertia: [f64; 3],
}

impl HoverLqr {
    /// Designs the three axis gains (continuous, or discrete at `control_period_s`).
    pub fn design(
        cfg: &LqrConfig,
        p: &VehicleParams,
        control_period_s: f64,
    ) -> Result<Self, RiccatiError> {
        let mut gain = [[0.0; 2]; 3];
        for (axis, g) in gain.iter_mut().enumerate() {
            let a = DMatrix::from_row_slice(
                2,
                2,
                &[0.0, 1.0, 0.0, -p.rot_drag_nm_s / p.inertia_kg_m2[axis]],
            );
            let b = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
            let q = DMatrix::from_diagonal(&nalgebra::DVector::from_row_slice(&[
                cfg.q_angle,
                cfg.q_rate,
            ]));
            let r = DMatrix::from_element(1, 1, cfg.r);
            let k = design_gain(cfg.design, &a, &b, q, r, control_period_s)?;
            *g = [k[(0, 0)], k[(0, 1)]];
        }
        Ok(Self {
            gain,
            inertia: p.inertia_kg_m2,
        })
    }

    /// The `[angle, rate]` gain of one axis.
    pub fn axis_gain(&self, axis: usize) -> [f64; 2] {
        self.gain[axis]
    }

    /// Torques, N·m, for the estimate `x` and the reference `[φ, θ, ψ]` (rad).
    pub fn torque(&self, x: &State, reference_rad: &[f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| {
            let e = wrap_pi(x.euler_rad[i] - reference_rad[i]);
            let [ka, kr] = self.gain[i];
            -self.inertia[i] * (ka * e + kr * x.rates_rad_s[i])
        })
    }
}

/// Gains of the cascaded PID, per axis `[roll, pitch, yaw]`, in PX4's structure: the
/// attitude loop is proportional on the quaternion error and gives a body-rate setpoint;
/// the rate loop is a PID on the rate error whose output is an angular acceleration
/// (multiplied by the inertia to give a torque), with a clamped integrator and the
/// derivative on the measured rate (no kick on setpoint changes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidConfig {
    /// Attitude P gain, 1/s (PX4 `MC_ROLL_P` 6.5, `MC_PITCH_P` 6.5, `MC_YAW_P` 2.8).
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub angle_p: [f64; 3],
    /// Largest body-rate setpoint, rad/s (PX4 220 °/s roll and pitch, 200 °/s yaw).
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub rate_max_rad_s: [f64; 3],
    /// Rate P gain, 1/s.
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub rate_p: [f64; 3],
    /// Rate I gain, 1/s².
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub rate_i: [f64; 3],
    /// Rate D gain (on the measured rate), dimensionless.
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub rate_d: [f64; 3],
    /// Integrator limit, rad/s² of angular acceleration.
    #[serde(deserialize_with = "tern_model::exact_array")]
    pub integrator_limit_rad_s2: [f64; 3],
}

impl Default for PidConfig {
    fn default() -> Self {
        // Tuned on Table 8.1's vehicle the way one tunes PX4: rate loop first (P for
        // a ~25 rad/s crossover, I at a fifth of it, a little D), then the angle P.
        Self {
            angle_p: [6.5, 6.5, 2.8],
            rate_max_rad_s: [
                220f64.to_radians(),
                220f64.to_radians(),
                200f64.to_radians(),
            ],
            rate_p: [25.0, 25.0, 15.0],
            rate_i: [25.0, 25.0, 10.0],
            rate_d: [0.02, 0.02, 0.0],
            integrator_limit_rad_s2: [10.0, 10.0, 5.0],
        }
    }
}

impl PidConfig {
    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (name, v) in [
            ("angle_p", self.angle_p),
            ("rate_max_rad_s", self.rate_max_rad_s),
            ("rate_p", self.rate_p),
            ("rate_i", self.rate_i),
            ("rate_d", self.rate_d),
            ("integrator_limit_rad_s2", self.integrator_limit_rad_s2),
        ] {
            for x in v {
                require_non_negative(name, x)?;
            }
        }
        Ok(())
    }
}

/// The cascaded PID (stateful: integrator and last rate).
#[derive(Debug, Clone, PartialEq)]
pub struct Pid {
    cfg: PidConfig,
    inertia: [f64; 3],
    integral: [f64; 3],
    last_rate: Option<[f64; 3]>,
}

impl Pid {
    /// A PID for the vehicle `p`, integrator empty.
    pub fn new(cfg: PidConfig, p: &VehicleParams) -> Self {
        Self {
            cfg,
            inertia: p.inertia_kg_m2,
            integral: [0.0; 3],
            last_rate: None,
        }
    }

    /// Empties the integrator (on arming, or when the estimate restarts).
    pub fn reset(&mut self) {
        self.integral = [0.0; 3];
        self.last_rate = None;
    }

    /// The body-rate setpoint, rad/s, of the attitude loop: `2 P sign(q_w) q_xyz` of the
    /// error quaternion `q_e = q⁻¹ ⊗ q_ref`, clamped per axis.
    pub fn rate_setpoint(&self, x: &State, reference_rad: &[f64; 3]) -> [f64; 3] {
        let q = euler_to_quat(x.euler_rad);
        let r = euler_to_quat(*reference_rad);
        // q⁻¹ ⊗ r for unit quaternions (w, x, y, z).
        let (w1, x1, y1, z1) = (q[0], -q[1], -q[2], -q[3]);
        let (w2, x2, y2, z2) = (r[0], r[1], r[2], r[3]);
        let e = [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ];
        let sign = if e[0] < 0.0 { -1.0 } else { 1.0 };
        std::array::from_fn(|i| {
            let m = self.cfg.rate_max_rad_s[i];
            (2.0 * sign * self.cfg.angle_p[i] * e[i + 1]).clamp(-m, m)
        })
    }

    /// Torques, N·m, one step of `dt_s` seconds.
    pub fn torque(&mut self, x: &State, reference_rad: &[f64; 3], dt_s: f64) -> [f64; 3] {
        let sp = self.rate_setpoint(x, reference_rad);
        let w = x.rates_rad_s;
        let dt = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        let mut out = [0.0; 3];
        for i in 0..3 {
            let e = sp[i] - w[i];
            let lim = self.cfg.integrator_limit_rad_s2[i];
            let next = (self.integral[i] + self.cfg.rate_i[i] * e * dt).clamp(-lim, lim);
            if next.is_finite() {
                self.integral[i] = next;
            }
            let d = match self.last_rate {
                Some(l) if dt > 0.0 => -(w[i] - l[i]) / dt,
                _ => 0.0,
            };
            let acc = self.cfg.rate_p[i] * e + self.integral[i] + self.cfg.rate_d[i] * d;
            out[i] = self.inertia[i] * acc;
        }
        self.last_rate = Some(w);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tern_model::Dynamics;

    #[test]
    fn without_drag_the_hover_gain_is_the_double_integrator_closed_form() {
        // k_r = 0: A is a double integrator, and the CARE gain is
        // [√(q_a/r), √(q_r/r + 2 √(q_a/r))], the same as the Brunovsky design's.
        let p = VehicleParams {
            rot_drag_nm_s: 0.0,
            ..Default::default()
        };
        let h = HoverLqr::design(&LqrConfig::default(), &p, 0.004).unwrap();
        for axis in 0..3 {
            let k = h.axis_gain(axis);
            assert!((k[0] - 100.0).abs() < 1e-6, "{k:?}");
            assert!((k[1] - 10200f64.sqrt()).abs() < 1e-6, "{k:?}");
        }
    }

    #[test]
    fn hover_lqr_torque_is_inertia_times_the_linear_law() {
        let p = VehicleParams::default();
        let h = HoverLqr::design(&LqrConfig::default(), &p, 0.004).unwrap();
        let x = State::new([0.1, -0.2, 0.3], [0.5, 0.0, -0.5]);
        let t = h.torque(&x, &[0.0; 3]);
        for i in 0..3 {
            let [ka, kr] = h.axis_gain(i);
            let expect = -p.inertia_kg_m2[i] * (ka * x.euler_rad[i] + kr * x.rates_rad_s[i]);
            assert!((t[i] - expect).abs() < 1e-12);
        }
    }

    #[test]
    fn the_pid_attitude_loop_takes_the_short_way_and_q_sign_does_not_matter() {
        let pid = Pid::new(PidConfig::default(), &VehicleParams::default());
        // A small roll error gives ≈ P × error, about the roll axis only.
        let sp = pid.rate_setpoint(&State::default(), &[0.1, 0.0, 0.0]);
        assert!(
            (sp[0] - 6.5 * 0.1).abs() < 0.01 && sp[1].abs() < 1e-12,
            "{sp:?}"
        );
        // Yaw from 3.1 to −3.1 rad: the short way is positive, through ±π.
        let x = State::new([0.0, 0.0, 3.1], [0.0; 3]);
        let sp = pid.rate_setpoint(&x, &[0.0, 0.0, -3.1]);
        assert!(sp[2] > 0.0 && sp[2] < 2.8 * 0.2, "{sp:?}");
    }

    #[test]
    fn the_pid_flies_the_model_to_a_step_and_holds_it_without_error() {
        // Closed loop on the exact model, torques applied directly: 20° roll, 10° pitch,
        // 30° yaw, within 0.5° after 5 s, and closer still after 10 s (the integrator
        // takes out what the rotational drag would leave).
        let p = VehicleParams::default();
        let d = Dynamics::new(&p);
        let mut pid = Pid::new(PidConfig::default(), &p);
        let r = [20f64.to_radians(), 10f64.to_radians(), 30f64.to_radians()];
        let mut x = State::default();
        let dt = 0.004;
        let mut fly = |seconds: f64, x: &mut State| {
            for _ in 0..(seconds / dt) as usize {
                let t = pid.torque(x, &r, dt);
                *x = d.rk4_step(x, t, dt);
            }
        };
        fly(5.0, &mut x);
        for i in 0..3 {
            assert!((x.euler_rad[i] - r[i]).abs() < 0.5f64.to_radians(), "{x:?}");
        }
        fly(5.0, &mut x);
        for i in 0..3 {
            assert!((x.euler_rad[i] - r[i]).abs() < 1e-3, "{x:?}");
        }
    }
}
