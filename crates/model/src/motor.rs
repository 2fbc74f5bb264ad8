//! The motor model: saturation and rate limit (section 8.3.2).

use crate::MotorParams;

/// Four motors, each saturated to `[0, max_force_n]` and rate-limited to `±rate_limit_n_s`.
///
/// [`Motors::step`] moves the applied forces toward the commanded ones over one time step.
/// A non-finite command is treated as 0 N (motor off), so the model never propagates NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motors {
    limits: MotorParams,
    applied_n: [f64; 4],
}

impl Motors {
    /// Motors at rest (0 N) with the given limits.
    pub fn new(limits: MotorParams) -> Self {
        Self {
            limits,
            applied_n: [0.0; 4],
        }
    }

    /// Motors already producing `forces_n` (clamped to the limits), e.g. hover at t = 0.
    pub fn with_forces(limits: MotorParams, forces_n: [f64; 4]) -> Self {
        let mut m = Self::new(limits);
        m.applied_n = forces_n.map(|f| m.saturate(f));
        m
    }

    /// The forces the motors produce now, N.
    pub fn applied_n(&self) -> [f64; 4] {
        self.applied_n
    }

    /// The saturated value of one command, N.
    pub fn saturate(&self, cmd_n: f64) -> f64 {
        if cmd_n.is_finite() {
            cmd_n.clamp(0.0, self.limits.max_force_n)
        } else {
            0.0
        }
    }

    /// Advances the motors by `dt_s` toward `cmd_n`, returning the new applied forces.
    pub fn step(&mut self, cmd_n: [f64; 4], dt_s: f64) -> [f64; 4] {
        let max_delta = self.limits.rate_limit_n_s * dt_s.max(0.0);
        for (applied, cmd) in self.applied_n.iter_mut().zip(cmd_n) {
            let target = if cmd.is_finite() {
                cmd.clamp(0.0, self.limits.max_force_n)
            } else {
                0.0
            };
            *applied += (target - *applied).clamp(-max_delta, max_delta);
        }
        self.applied_n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saturation_and_rate_limit_hold() {
        let mut m = Motors::new(MotorParams::default());
        // A 10 N command saturates at 5 N, reached at 50 N/s after exactly 0.1 s.
        for k in 1..=200 {
            let f = m.step([10.0, -3.0, f64::NAN, 2.0], 1e-3);
            let t = k as f64 * 1e-3;
            assert!((f[0] - (50.0 * t).min(5.0)).abs() < 1e-9, "t={t} f={f:?}");
            assert_eq!(f[1], 0.0);
            assert_eq!(f[2], 0.0);
            assert!((f[3] - (50.0 * t).min(2.0)).abs() < 1e-9);
        }
    }

    #[test]
    fn never_leaves_its_range_for_any_command() {
        let mut m = Motors::with_forces(MotorParams::default(), [1.0; 4]);
        let cmds = [1e300, -1e300, f64::INFINITY, f64::NEG_INFINITY, 4.9, 0.1];
        let mut prev = m.applied_n();
        for (k, c) in cmds.iter().cycle().take(600).enumerate() {
            let f = m.step([*c, cmds[k % 5], 2.5, *c], 4e-3);
            for i in 0..4 {
                assert!((0.0..=5.0).contains(&f[i]));
                assert!((f[i] - prev[i]).abs() <= 50.0 * 4e-3 + 1e-12);
            }
            prev = f;
        }
    }
}
