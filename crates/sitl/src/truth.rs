//! The truth channel: JSON datagrams between the plant (or the autopilot's record
//! stream) and whoever scores the flight. Never on the autopilot's input path.
//!
//! Plant → scorer: one [`TruthMsg::Row`] per control step, [`TruthMsg::Paused`] when a
//! gated plant reaches its horizon, [`TruthMsg::Done`] at the end. Scorer → plant:
//! [`TruthMsg::RunUntil`]. Autopilot → scorer: [`TruthMsg::Estimate`] after each
//! measurement update. f64 values survive JSON exactly (shortest round-trip form).

use serde::{Deserialize, Serialize};

/// One message of the truth channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TruthMsg {
    /// The state at one control step, before the step's command is applied.
    Row {
        /// Simulation time, µs.
        t_us: u64,
        /// True `[φ, θ, ψ, P, Q, R]`.
        truth: [f64; 6],
        /// The measurement sent at this step, if one was due.
        meas: Option<[f64; 6]>,
        /// Motor forces produced at this step, N.
        applied_n: [f64; 4],
        /// The controls the autopilot answered with for this step.
        controls: [f32; 4],
    },
    /// A gated plant stopped before the step at `t_us`.
    Paused {
        /// Simulation time of the next step, µs.
        t_us: u64,
    },
    /// The run ended after `steps` control steps; `retries` answers had to be re-requested.
    Done {
        /// Control steps flown.
        steps: u64,
        /// Ticks re-sent because no answer came in time.
        retries: u64,
    },
    /// Scorer → plant: run until the step at `t_us` (exclusive).
    RunUntil {
        /// Horizon, µs.
        t_us: u64,
    },
    /// Autopilot → scorer: the estimate used after the measurement at `t_us`.
    Estimate {
        /// Simulation time, µs.
        t_us: u64,
        /// `[φ, θ, ψ, P, Q, R]`.
        estimate: [f64; 6],
    },
}

impl TruthMsg {
    /// As bytes for a datagram.
    pub fn to_bytes(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// From a datagram; `None` for anything else (never panics).
    pub fn from_bytes(b: &[u8]) -> Option<Self> {
        serde_json::from_slice(b).ok()
    }
}
