//! The attitude state, eq. 8.20-8.25 and the RK4 integrator.

use crate::VehicleParams;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Attitude state `x = [φ, θ, ψ, P, Q, R]` (eq. 8.42).
///
/// `euler_rad` are the ZYX (yaw-pitch-roll) Euler angles of the FRD body frame relative to
/// NED, rad; `rates_rad_s` are the body angular rates about the FRD axes, rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct State {
    /// `[φ, θ, ψ]` roll, pitch, yaw, rad.
    pub euler_rad: [f64; 3],
    /// `[P, Q, R]` body rates, rad/s.
    pub rates_rad_s: [f64; 3],
}

impl State {
    /// Builds a state from angles (rad) and body rates (rad/s).
    pub fn new(euler_rad: [f64; 3], rates_rad_s: [f64; 3]) -> Self {
        Self {
            euler_rad,
            rates_rad_s,
        }
    }

    /// The state as a flat array `[φ, θ, ψ, P, Q, R]`.
    pub fn to_array(&self) -> [f64; 6] {
        let [a, b, c] = self.euler_rad;
        let [p, q, r] = self.rates_rad_s;
        [a, b, c, p, q, r]
    }

    /// The state from a flat array `[φ, θ, ψ, P, Q, R]`.
    pub fn from_array(x: [f64; 6]) -> Self {
        Self::new([x[0], x[1], x[2]], [x[3], x[4], x[5]])
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    if a > -PI && a <= PI {
        return a;
    }
    let w = a.rem_euclid(2.0 * PI);
    if w > PI {
        w - 2.0 * PI
    } else {
        w
    }
}

/// The medoid of a few angles: the sample with the smallest sum of distances to the
/// others (distances on the circle when `circular`), a median that needs no ordering and
/// ignores a minority of outliers. 0 for no samples.
pub fn angle_medoid(samples: impl Iterator<Item = f64> + Clone, circular: bool) -> f64 {
    let dist = |a: f64, b: f64| {
        if circular {
            wrap_pi(a - b).abs()
        } else {
            (a - b).abs()
        }
    };
    let mut best = (f64::INFINITY, 0.0);
    for a in samples.clone() {
        let cost: f64 = samples.clone().map(|b| dist(a, b)).sum();
        if cost < best.0 {
            best = (cost, a);
        }
    }
    best.1
}

/// Roll, pitch and yaw torques (N·m) from the four motor forces (N), eq. 8.12-8.14.
pub fn torques_from_forces(p: &VehicleParams, forces_n: [f64; 4]) -> [f64; 3] {
    let [f1, f2, f3, f4] = forces_n;
    [
        p.arm_length_m * (f4 - f2),
        p.arm_length_m * (f3 - f1),
        p.drag_thrust_ratio_m * (f1 - f2 + f3 - f4),
    ]
}

/// Rotational kinetic energy `½ ωᵀ J ω`, J.
pub fn kinetic_energy_j(p: &VehicleParams, rates_rad_s: [f64; 3]) -> f64 {
    let j = p.inertia_kg_m2;
    0.5 * (0..3).map(|i| j[i] * rates_rad_s[i].powi(2)).sum::<f64>()
}

/// The attitude dynamics of eq. 8.20-8.25 with precomputed coefficients.
///
/// The kinematics `η̇ = W(η) ω` are singular at cos θ = 0 (gimbal lock); the plant integrates
/// them as written, so a trajectory that reaches ±90° pitch leaves the model's domain. The
/// controller guards that region (see `tern-control`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// `1/Ix, 1/Iy, 1/Iz`, 1/(kg·m²).
    inv_inertia: [f64; 3],
    /// `Iy − Iz, Iz − Ix, Ix − Iy`, kg·m².
    gyro_coeff: [f64; 3],
    /// k_r, N·m·s.
    kr: f64,
}

impl Dynamics {
    /// Precomputes the coefficients of eq. 8.20-8.22 from `p`.
    pub fn new(p: &VehicleParams) -> Self {
        let [ix, iy, iz] = p.inertia_kg_m2;
        Self {
            inv_inertia: [1.0 / ix, 1.0 / iy, 1.0 / iz],
            gyro_coeff: [iy - iz, iz - ix, ix - iy],
            kr: p.rot_drag_nm_s,
        }
    }

    /// `ẋ = f(x, u)`: the time derivative of the state for body torques `torque_nm`.
    #[inline]
    pub fn derivative(&self, x: &[f64; 6], torque_nm: &[f64; 3]) -> [f64; 6] {
        let [phi, theta, _psi, p, q, r] = *x;
        let (sphi, cphi) = phi.sin_cos();
        let (stheta, ctheta) = theta.sin_cos();
        let inv_c = 1.0 / ctheta;
        let tan_t = stheta * inv_c;
        let qs_rc = q * sphi + r * cphi;
        [
            p + qs_rc * tan_t,
            q * cphi - r * sphi,
            qs_rc * inv_c,
            (self.gyro_coeff[0] * q * r + torque_nm[0] - self.kr * p) * self.inv_inertia[0],
            (self.gyro_coeff[1] * r * p + torque_nm[1] - self.kr * q) * self.inv_inertia[1],
            (self.gyro_coeff[2] * p * q + torque_nm[2] - self.kr * r) * self.inv_inertia[2],
        ]
    }

    /// One classical fourth-order Runge-Kutta step of length `dt_s` with the torque held
    /// constant over the step.
    pub fn rk4_step(&self, x: &State, torque_nm: [f64; 3], dt_s: f64) -> State {
        State::from_array(self.rk4_step_array(&x.to_array(), &torque_nm, dt_s))
    }

    /// [`Dynamics::rk4_step`] on the flat state array.
    #[inline]
    pub fn rk4_step_array(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [f64; 6] {
        let axpy = |a: &[f64; 6], k: &[f64; 6], h: f64| -> [f64; 6] {
            std::array::from_fn(|i| a[i] + h * k[i])
        };
        let k1 = self.derivative(x, torque_nm);
        let k2 = self.derivative(&axpy(x, &k1, 0.5 * dt_s), torque_nm);
        let k3 = self.derivative(&axpy(x, &k2, 0.5 * dt_s), torque_nm);
        let k4 = self.derivative(&axpy(x, &k3, dt_s), torque_nm);
        std::array::from_fn(|i| x[i] + dt_s / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn the_medoid_ignores_a_minority_of_outliers_and_wraps_on_the_circle() {
        let v = [0.1, 0.12, 3.0, 0.09, -2.5, 0.11, 0.1];
        assert_eq!(angle_medoid(v.iter().copied(), false), 0.1);
        // Around ±π: 3.1 and −3.1 are 0.08 rad apart, 0.0 is the outlier.
        let w = [3.1, -3.1, 3.12, 0.0, -3.13];
        let m = angle_medoid(w.iter().copied(), true);
        assert!(m.abs() > 3.0, "{m}");
        assert_eq!(angle_medoid(std::iter::empty(), true), 0.0);
    }

    #[test]
    fn torque_free_rk4_without_drag_keeps_kinetic_energy() {
        // With k_r = 0 and no torque, Euler's equations conserve ½ωᵀJω exactly; RK4 at
        // 1 kHz must hold it to 1e-6 (relative) over 10 s even for a tumbling body.
        let p = VehicleParams {
            rot_drag_nm_s: 0.0,
            ..Default::default()
        };
        let d = Dynamics::new(&p);
        let mut x = State::new([0.1, 0.2, 0.3], [2.0, -1.5, 3.0]);
        let e0 = kinetic_energy_j(&p, x.rates_rad_s);
        for _ in 0..10_000 {
            x = d.rk4_step(&x, [0.0; 3], 1e-3);
        }
        let e1 = kinetic_energy_j(&p, x.rates_rad_s);
        assert!(((e1 - e0) / e0).abs() < 1e-6, "energy drift {e0} -> {e1}");
        // The motion was not trivial: the rates changed direction.
        assert!((x.rates_rad_s[0] - 2.0).abs() > 1e-3);
    }

    #[test]
    fn rate_drag_decays_exponentially_in_closed_form() {
        // A pure yaw rate with no torque obeys Ṙ = −k_r R / Iz (gyroscopic terms vanish).
        let p = VehicleParams::default();
        let d = Dynamics::new(&p);
        let mut x = State::new([0.0; 3], [0.0, 0.0, 1.0]);
        for _ in 0..1000 {
            x = d.rk4_step(&x, [0.0; 3], 1e-3);
        }
        let expect = (-p.rot_drag_nm_s / p.inertia_kg_m2[2] * 1.0).exp();
        assert!((x.rates_rad_s[2] - expect).abs() < 1e-9);
        // and ψ = ∫R = Iz/k_r (1 − e^{−k_r t/Iz}).
        let psi = p.inertia_kg_m2[2] / p.rot_drag_nm_s * (1.0 - expect);
        assert!((x.euler_rad[2] - psi).abs() < 1e-9);
    }

    #[test]
    fn torque_map_matches_eq_8_12_to_8_14() {
        let p = VehicleParams::default();
        let u = torques_from_forces(&p, [1.0, 2.0, 3.0, 4.0]);
        assert!((u[0] - 0.255 * 2.0).abs() < 1e-15);
        assert!((u[1] - 0.255 * 2.0).abs() < 1e-15);
        assert!((u[2] - 2.4e-3 * (-2.0)).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn wrap_pi_lands_in_range_and_keeps_the_angle(a in -1e4f64..1e4) {
            let w = wrap_pi(a);
            prop_assert!(w > -PI - 1e-12 && w <= PI + 1e-12);
            prop_assert!(((a - w) / (2.0 * PI)).fract().abs() < 1e-9
                || (1.0 - ((a - w) / (2.0 * PI)).fract().abs()) < 1e-9);
        }
    }
}
