//! What a sensor sample carries, and which sensors there are.

use crate::State;
use serde::{Deserialize, Serialize};

/// Which body-rate sensor a vehicle has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RateSensor {
    /// A gyro measures `[P, Q, R]` with every sample.
    #[default]
    Gyro,
    /// The three angles only, the chapter's sensor set: the rates are unmeasured states.
    None,
}

impl RateSensor {
    /// Its name, as scenario files and the command line spell it.
    pub fn as_str(&self) -> &'static str {
        match self {
            RateSensor::Gyro => "gyro",
            RateSensor::None => "none",
        }
    }
}

/// One attitude measurement as the autopilot receives it: noisy Euler angles and, where the
/// vehicle has a gyro, noisy body rates, stamped with the (simulation) time the sample was
/// taken.
///
/// On the wire unmeasured rates are NaN, as MAVLink writes an unknown float field
/// (ATTITUDE's `rollspeed`, `pitchspeed`, `yawspeed`); here they are `None`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// Time the sample was taken, µs since boot (simulation time in SITL).
    pub time_us: u64,
    /// Measured `[φ, θ, ψ]`, rad (ZYX Euler angles, FRD relative to NED).
    pub euler_rad: [f64; 3],
    /// Measured `[P, Q, R]` body rates, rad/s; `None` where no gyro measures them.
    pub rates_rad_s: Option<[f64; 3]>,
}

impl Measurement {
    /// A sample of the angles alone (rates not measured).
    pub fn angles_only(time_us: u64, euler_rad: [f64; 3]) -> Self {
        Self {
            time_us,
            euler_rad,
            rates_rad_s: None,
        }
    }

    /// The sample a wire message carries: rates that are all NaN are unmeasured (`None`);
    /// any other rates are taken as they are (and a NaN among finite ones makes the sample
    /// invalid, [`Measurement::is_valid`]).
    pub fn from_wire(time_us: u64, euler_rad: [f64; 3], rates_rad_s: [f64; 3]) -> Self {
        Self {
            time_us,
            euler_rad,
            rates_rad_s: (!rates_rad_s.iter().all(|v| v.is_nan())).then_some(rates_rad_s),
        }
    }

    /// The rates as the wire carries them: NaN where not measured.
    pub fn wire_rates(&self) -> [f64; 3] {
        self.rates_rad_s.unwrap_or([f64::NAN; 3])
    }

    /// True when every value it carries is finite.
    pub fn is_valid(&self) -> bool {
        self.euler_rad
            .iter()
            .chain(self.rates_rad_s.iter().flatten())
            .all(|v| v.is_finite())
    }

    /// The measurement read as a state (what a filter-less autopilot would use), with
    /// `unmeasured_rates_rad_s` where the sample has no rates.
    pub fn as_state_or(&self, unmeasured_rates_rad_s: [f64; 3]) -> State {
        State::new(
            self.euler_rad,
            self.rates_rad_s.unwrap_or(unmeasured_rates_rad_s),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unmeasured_rates_are_all_nan_on_the_wire_and_none_here() {
        let m = Measurement::from_wire(0, [0.1, 0.2, 0.3], [0.0, 1.0, -1.0]);
        assert!(m.is_valid() && m.rates_rad_s.is_some());
        let a = Measurement::from_wire(0, m.euler_rad, [f64::NAN; 3]);
        assert_eq!(a, Measurement::angles_only(0, m.euler_rad));
        assert!(a.is_valid());
        assert!(a.wire_rates().iter().all(|v| v.is_nan()));
        assert_eq!(a.as_state_or([4.0; 3]).rates_rad_s, [4.0; 3]);
        // A partial rate sample, an infinite rate or angle: malformed.
        assert!(!Measurement::from_wire(0, m.euler_rad, [0.0, f64::NAN, 0.0]).is_valid());
        assert!(!Measurement::from_wire(0, m.euler_rad, [0.0, f64::INFINITY, 0.0]).is_valid());
        assert!(!Measurement::from_wire(0, [f64::NAN, 0.0, 0.0], [0.0; 3]).is_valid());
    }
}
