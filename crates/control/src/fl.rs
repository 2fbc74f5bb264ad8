//! The feedback-linearizing law (eq. 8.49-8.53).

use tern_model::{State, VehicleParams};

/// Feedback linearization of the attitude dynamics.
///
/// With `W(η)` the kinematic matrix of `η̇ = W ω`, `J` the inertia and
/// `c(ω) = [(Iy − Iz) Q R − k_r P, (Iz − Ix) R P − k_r Q, (Ix − Iy) P Q − k_r R]`, the law
///
/// ```text
/// u = J W⁻¹ (v − Ẇ ω) − c(ω)
/// ```
///
/// makes `η̈ = v` exactly. `W` is singular at cos θ = 0; the law evaluates `W`, `W⁻¹` and
/// `Ẇ` at a pitch clamped to `±max_pitch_rad` (default 85°), so its output stays finite,
/// and any torque that would still be non-finite (for absurd rates) is replaced by 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackLinearization {
    inertia: [f64; 3],
    /// `Iy − Iz, Iz − Ix, Ix − Iy`, kg·m² (times the inertia share where one is given).
    coupling: [f64; 3],
    kr: f64,
    max_pitch_rad: f64,
}

/// Default guard: the law uses |θ| ≤ 85° in its kinematic matrices.
pub const DEFAULT_MAX_PITCH_RAD: f64 = 85.0 * std::f64::consts::PI / 180.0;

impl FeedbackLinearization {
    /// The law for the model `p` with the default pitch guard.
    pub fn new(p: &VehicleParams) -> Self {
        let [ix, iy, iz] = p.inertia_kg_m2;
        Self {
            inertia: p.inertia_kg_m2,
            coupling: [iy - iz, iz - ix, ix - iy],
            kr: p.rot_drag_nm_s,
            max_pitch_rad: DEFAULT_MAX_PITCH_RAD,
        }
    }

    /// The law for a vehicle whose inertia is the model's times `share`, axis by axis, as
    /// the torques on it feel it, the gyroscopic coupling keeping the model's ratios: the
    /// exact inverse of `tern_model::Dynamics::with_inertia_share`, the dynamics the
    /// observers propagate on such a share.
    pub fn with_inertia_share(mut self, share: [f64; 3]) -> Self {
        for k in 0..3 {
            self.inertia[k] *= share[k];
            self.coupling[k] *= share[k];
        }
        self
    }

    /// The same law with another pitch guard (clamped to (0, 89.9°]).
    pub fn with_max_pitch_rad(mut self, max_pitch_rad: f64) -> Self {
        let hi = 89.9_f64.to_radians();
        self.max_pitch_rad = if max_pitch_rad.is_finite() && max_pitch_rad > 0.0 {
            max_pitch_rad.min(hi)
        } else {
            DEFAULT_MAX_PITCH_RAD
        };
        self
    }

    /// The pitch guard in use, rad.
    pub fn max_pitch_rad(&self) -> f64 {
        self.max_pitch_rad
    }

    /// The Brunovsky state `z = [φ, φ̇, θ, θ̇, ψ, ψ̇]` of eq. 8.48, with `η̇ = W ω`
    /// evaluated at the guarded pitch.
    pub fn brunovsky_state(&self, x: &State) -> [f64; 6] {
        let [phi, theta_raw, psi] = x.euler_rad;
        let theta = theta_raw.clamp(-self.max_pitch_rad, self.max_pitch_rad);
        let theta = if theta.is_nan() { 0.0 } else { theta };
        let [_, q, r] = x.rates_rad_s;
        let (sp, cp) = phi.sin_cos();
        let (st, ct) = theta.sin_cos();
        let qs_rc = q * sp + r * cp;
        [
            phi,
            x.rates_rad_s[0] + qs_rc * st / ct,
            theta_raw,
            q * cp - r * sp,
            psi,
            qs_rc / ct,
        ]
    }

    /// Body torques `u` (N·m) that give `η̈ = v` (v in rad/s²) at state `x`.
    pub fn torque(&self, x: &State, v_rad_s2: [f64; 3]) -> [f64; 3] {
        let [phi, theta_raw, _] = x.euler_rad;
        let theta = theta_raw.clamp(-self.max_pitch_rad, self.max_pitch_rad);
        let theta = if theta.is_nan() { 0.0 } else { theta };
        let [p, q, r] = x.rates_rad_s;
        let [ix, iy, iz] = self.inertia;
        let [cx, cy, cz] = self.coupling;
        let (sp, cp) = phi.sin_cos();
        let (st, ct) = theta.sin_cos();
        let tt = st / ct;
        // η̇ = W ω (only φ̇ and θ̇ enter Ẇ).
        let phi_dot = p + (q * sp + r * cp) * tt;
        let theta_dot = q * cp - r * sp;
        // Ẇ ω = (∂W/∂φ φ̇ + ∂W/∂θ θ̇) ω; the first column of W is constant.
        let c2 = ct * ct;
        let wdot_omega = [
            phi_dot * (q * cp * tt - r * sp * tt) + theta_dot * (q * sp + r * cp) / c2,
            phi_dot * (-q * sp - r * cp),
            phi_dot * (q * cp - r * sp) / ct + theta_dot * (q * sp + r * cp) * st / c2,
        ];
        let a = [
            v_rad_s2[0] - wdot_omega[0],
            v_rad_s2[1] - wdot_omega[1],
            v_rad_s2[2] - wdot_omega[2],
        ];
        // W⁻¹ = L (eq. 8.9).
        let l_a = [
            a[0] - st * a[2],
            cp * a[1] + sp * ct * a[2],
            -sp * a[1] + cp * ct * a[2],
        ];
        let c = [
            cx * q * r - self.kr * p,
            cy * r * p - self.kr * q,
            cz * p * q - self.kr * r,
        ];
        let u = [ix * l_a[0] - c[0], iy * l_a[1] - c[1], iz * l_a[2] - c[2]];
        u.map(|t| if t.is_finite() { t } else { 0.0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tern_model::Dynamics;

    #[test]
    fn eta_ddot_equals_v_to_1e_9_by_exact_chain_rule() {
        let p = VehicleParams::default();
        assert_inverts(&FeedbackLinearization::new(&p), &Dynamics::new(&p));
    }

    /// On the dynamics of an inertia share (the observers' model of a learnt inertia) the
    /// law of that share still makes `η̈ = v`, whether the share is the same on every axis
    /// or not.
    #[test]
    fn the_law_of_an_inertia_share_inverts_the_dynamics_of_that_share() {
        let p = VehicleParams::default();
        for share in [[1.25; 3], [0.8, 1.0, 1.5]] {
            assert_inverts(
                &FeedbackLinearization::new(&p).with_inertia_share(share),
                &Dynamics::new(&p).with_inertia_share(share),
            );
        }
    }

    /// η̈ = Ẇ ω + W ω̇ with ω̇ from `d` (eq. 8.20-8.22) and W, ∂W/∂φ, ∂W/∂θ written out
    /// from the spec's matrices, independently of the law's factorisation, is `v` to 1e-9
    /// under `fl`'s torque, over random states and inputs.
    fn assert_inverts(fl: &FeedbackLinearization, d: &Dynamics) {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..1000 {
            let eta = [
                rng.random_range(-3.1..3.1),
                rng.random_range(-1.3..1.3),
                rng.random_range(-3.1..3.1),
            ];
            let w = [
                rng.random_range(-5.0..5.0),
                rng.random_range(-5.0..5.0),
                rng.random_range(-5.0..5.0),
            ];
            let x = State::new(eta, w);
            let v = [
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
            ];
            let u = fl.torque(&x, v);
            let xd = d.derivative(&x.to_array(), &u);
            let wd = [xd[3], xd[4], xd[5]];
            let (s, c) = eta[0].sin_cos();
            let (st, ct) = eta[1].sin_cos();
            let t = st / ct;
            let wm = [[1.0, s * t, c * t], [0.0, c, -s], [0.0, s / ct, c / ct]];
            let dphi = [[0.0, c * t, -s * t], [0.0, -s, -c], [0.0, c / ct, -s / ct]];
            let c2 = ct * ct;
            let dth = [
                [0.0, s / c2, c / c2],
                [0.0, 0.0, 0.0],
                [0.0, s * st / c2, c * st / c2],
            ];
            let mv = |m: &[[f64; 3]; 3], x: &[f64; 3]| -> [f64; 3] {
                std::array::from_fn(|i| (0..3).map(|j| m[i][j] * x[j]).sum())
            };
            let eta_dot = mv(&wm, &w);
            let a = mv(&dphi, &w);
            let b = mv(&dth, &w);
            let wd_term = mv(&wm, &wd);
            for i in 0..3 {
                let edd = a[i] * eta_dot[0] + b[i] * eta_dot[1] + wd_term[i];
                assert!((edd - v[i]).abs() < 1e-9, "axis {i}: {edd} vs {}", v[i]);
            }
        }
    }

    proptest! {
        #[test]
        fn torque_is_finite_for_any_finite_state(
            phi in -1e6f64..1e6, theta in -1e6f64..1e6, psi in -1e6f64..1e6,
            p in -1e6f64..1e6, q in -1e6f64..1e6, r in -1e6f64..1e6,
            v0 in -1e6f64..1e6, v1 in -1e6f64..1e6, v2 in -1e6f64..1e6,
        ) {
            let fl = FeedbackLinearization::new(&VehicleParams::default());
            let u = fl.torque(&State::new([phi, theta, psi], [p, q, r]), [v0, v1, v2]);
            prop_assert!(u.iter().all(|t| t.is_finite()));
        }

        #[test]
        fn torque_is_finite_at_and_near_gimbal_lock(
            eps in -1e-12f64..1e-12, p in -10f64..10.0, q in -10f64..10.0,
        ) {
            let fl = FeedbackLinearization::new(&VehicleParams::default());
            let half_pi = std::f64::consts::FRAC_PI_2;
            for theta in [half_pi + eps, -half_pi + eps] {
                let u = fl.torque(&State::new([0.3, theta, 0.0], [p, q, 1.0]), [1.0, 2.0, 3.0]);
                prop_assert!(u.iter().all(|t| t.is_finite()));
            }
        }
    }
}
