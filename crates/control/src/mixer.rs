//! The mixer: torques and collective thrust to motor forces, with saturation handling.

use tern_model::VehicleParams;

/// Which demands the mixer could not meet in full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Saturation {
    /// The roll torque was reduced.
    pub roll: bool,
    /// The pitch torque was reduced.
    pub pitch: bool,
    /// The yaw torque was reduced.
    pub yaw: bool,
    /// An input was not finite and was replaced by 0.
    pub non_finite_input: bool,
}

impl Saturation {
    /// True when any demand was cut.
    pub fn any(&self) -> bool {
        self.roll || self.pitch || self.yaw || self.non_finite_input
    }
}

/// What the mixer produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MixOutput {
    /// Motor forces `[F1, F2, F3, F4]`, N, each in `[0, max_force_n]`.
    pub forces_n: [f64; 4],
    /// The torques those forces make (after any cut), N·m.
    pub achieved_torque_nm: [f64; 3],
    /// What was cut.
    pub saturation: Saturation,
}

/// Inverse of the torque map of eq. 8.12-8.14 at a collective thrust T:
///
/// ```text
/// F1 = T/4 − u_θ/(2l) + u_ψ/(4d)    F2 = T/4 − u_φ/(2l) − u_ψ/(4d)
/// F3 = T/4 + u_θ/(2l) + u_ψ/(4d)    F4 = T/4 + u_φ/(2l) − u_ψ/(4d)
/// ```
///
/// In the "+" layout roll uses motors 2 and 4 and pitch motors 1 and 3, so each is clipped
/// on its own to the differential the thrust leaves (`min(T/4, F_max − T/4)`); yaw, whose
/// authority is small (`|u_ψ| ≲ d T`), gets what headroom remains on all four motors. The
/// collective thrust is never changed: it holds the weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mixer {
    arm_length_m: f64,
    drag_thrust_ratio_m: f64,
    max_force_n: f64,
}

impl Mixer {
    /// A mixer for the vehicle `p`.
    pub fn new(p: &VehicleParams) -> Self {
        Self {
            arm_length_m: p.arm_length_m,
            drag_thrust_ratio_m: p.drag_thrust_ratio_m,
            max_force_n: p.motor.max_force_n,
        }
    }

    /// Mixes `torque_nm` at collective thrust `thrust_n` (clamped to `[0, 4 F_max]`).
    pub fn mix(&self, torque_nm: [f64; 3], thrust_n: f64) -> MixOutput {
        let mut sat = Saturation::default();
        let clean = |v: f64, sat: &mut Saturation| {
            if v.is_finite() {
                v
            } else {
                sat.non_finite_input = true;
                0.0
            }
        };
        let [u_phi, u_theta, u_psi] = torque_nm.map(|t| clean(t, &mut sat));
        let fmax = self.max_force_n;
        let base = clean(thrust_n, &mut sat).clamp(0.0, 4.0 * fmax) / 4.0;
        let diff_max = base.min(fmax - base);

        let clip = |want: f64, lim: f64, flag: &mut bool| {
            if want.abs() > lim {
                *flag = true;
                want.signum() * lim
            } else {
                want
            }
        };
        let roll = clip(u_phi / (2.0 * self.arm_length_m), diff_max, &mut sat.roll);
        let pitch = clip(
            u_theta / (2.0 * self.arm_length_m),
            diff_max,
            &mut sat.pitch,
        );

        // Yaw y adds to motors 1, 3 and subtracts from 2, 4; keep all in [0, F_max].
        let want_yaw = u_psi / (4.0 * self.drag_thrust_ratio_m);
        let lo = (-(base - pitch.abs())).max(-(fmax - base - roll.abs()));
        let hi = (fmax - base - pitch.abs()).min(base - roll.abs());
        let yaw = if want_yaw < lo {
            sat.yaw = true;
            lo
        } else if want_yaw > hi {
            sat.yaw = true;
            hi
        } else {
            want_yaw
        };
        let forces_n = [
            base - pitch + yaw,
            base - roll - yaw,
            base + pitch + yaw,
            base + roll - yaw,
        ]
        .map(|f| f.clamp(0.0, fmax));
        let [f1, f2, f3, f4] = forces_n;
        MixOutput {
            forces_n,
            achieved_torque_nm: [
                self.arm_length_m * (f4 - f2),
                self.arm_length_m * (f3 - f1),
                self.drag_thrust_ratio_m * (f1 - f2 + f3 - f4),
            ],
            saturation: sat,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use tern_model::torques_from_forces;

    #[test]
    fn round_trip_inside_the_envelope() {
        let p = VehicleParams::default();
        let m = Mixer::new(&p);
        let t = p.hover_thrust_n();
        for u in [[0.1, -0.2, 0.005], [0.0, 0.0, 0.0], [-0.3, 0.25, -0.004]] {
            let out = m.mix(u, t);
            assert!(!out.saturation.any(), "{u:?} {:?}", out.saturation);
            let back = torques_from_forces(&p, out.forces_n);
            for i in 0..3 {
                assert!((back[i] - u[i]).abs() < 1e-12);
            }
            assert!((out.forces_n.iter().sum::<f64>() - t).abs() < 1e-12);
        }
    }

    #[test]
    fn yaw_gives_way_to_roll_and_pitch() {
        let p = VehicleParams::default();
        let m = Mixer::new(&p);
        let t = p.hover_thrust_n();
        // A large yaw demand with a moderate roll demand: roll is met exactly.
        let out = m.mix([0.2, 0.0, 1.0], t);
        assert!(out.saturation.yaw && !out.saturation.roll);
        assert!((out.achieved_torque_nm[0] - 0.2).abs() < 1e-12);
        assert!(out.achieved_torque_nm[2] > 0.0 && out.achieved_torque_nm[2] < 1.0);
        // Max yaw at hover without roll/pitch: d·T (all four motors to 0 or T/2).
        let out = m.mix([0.0, 0.0, 1.0], t);
        assert!((out.achieved_torque_nm[2] - p.drag_thrust_ratio_m * t).abs() < 1e-12);
    }

    #[test]
    fn nan_input_is_reported_and_gives_level_output() {
        let p = VehicleParams::default();
        let out = Mixer::new(&p).mix([f64::NAN, 0.0, f64::INFINITY], p.hover_thrust_n());
        assert!(out.saturation.non_finite_input);
        assert!(out
            .forces_n
            .iter()
            .all(|f| (f - p.hover_thrust_n() / 4.0).abs() < 1e-12));
    }

    proptest! {
        #[test]
        fn outputs_are_in_range_and_achieved_torque_is_what_forces_make(
            a in -1e3f64..1e3, b in -1e3f64..1e3, c in -1e3f64..1e3, t in -10f64..30.0,
        ) {
            let p = VehicleParams::default();
            let out = Mixer::new(&p).mix([a, b, c], t);
            prop_assert!(out.forces_n.iter().all(|f| f.is_finite() && (0.0..=5.0).contains(f)));
            let back = torques_from_forces(&p, out.forces_n);
            for i in 0..3 {
                prop_assert!((back[i] - out.achieved_torque_nm[i]).abs() < 1e-12);
                // never the wrong sign
                prop_assert!(back[i] * [a, b, c][i] >= -1e-12);
            }
        }
    }
}
