//! What a sensor sample carries.

use crate::State;
use serde::{Deserialize, Serialize};

/// One attitude measurement as the autopilot receives it: noisy Euler angles and noisy
/// body rates, stamped with the (simulation) time the sample was taken.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// Time the sample was taken, µs since boot (simulation time in SITL).
    pub time_us: u64,
    /// Measured `[φ, θ, ψ]`, rad (ZYX Euler angles, FRD relative to NED).
    pub euler_rad: [f64; 3],
    /// Measured `[P, Q, R]` body rates, rad/s.
    pub rates_rad_s: [f64; 3],
}

impl Measurement {
    /// True when every value is finite.
    pub fn is_finite(&self) -> bool {
        self.euler_rad
            .iter()
            .chain(&self.rates_rad_s)
            .all(|v| v.is_finite())
    }

    /// The measurement read as a state (what a filter-less autopilot would use).
    pub fn as_state(&self) -> State {
        State::new(self.euler_rad, self.rates_rad_s)
    }
}
