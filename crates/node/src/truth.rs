//! The truth channel: JSON datagrams between the plant (or the autopilot's record
//! stream) and whoever scores the flight. Never on the autopilot's input path.
//!
//! Plant → scorer: one [`TruthMsg::Row`] per control step (in real time; in lockstep
//! [`TruthMsg::Rows`], several steps a datagram, so the scorer wakes less often),
//! [`TruthMsg::Paused`] when a gated plant reaches its horizon, [`TruthMsg::Done`] at the
//! end. Scorer → plant: [`TruthMsg::RunUntil`]. Autopilot → scorer: [`TruthMsg::Estimate`]
//! after each measurement update (in lockstep [`TruthMsg::Estimates`], in batches). f64
//! values survive JSON exactly (shortest round-trip form).

use serde::{Deserialize, Serialize};

/// One message of the truth channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TruthMsg {
    /// The state at one control step, before the step's command is applied.
    Row(Row),
    /// Several rows in order (lockstep sends them in batches of [`ROWS_PER_BATCH`]).
    Rows {
        /// The rows.
        rows: Vec<Row>,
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
    /// Autopilot → scorer: several estimates in order (lockstep batches them, and sends
    /// what it has whenever the plant link goes quiet).
    Estimates {
        /// `(t_us, [φ, θ, ψ, P, Q, R])` per measurement.
        estimates: Vec<(u64, [f64; 6])>,
    },
}

/// Rows per [`TruthMsg::Rows`] datagram (about 7 kB of JSON).
pub const ROWS_PER_BATCH: usize = 16;

/// Largest truth datagram, bytes.
pub const MAX_DATAGRAM: usize = 65_507;

/// The truth of one control step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Simulation time, µs.
    pub t_us: u64,
    /// True `[φ, θ, ψ, P, Q, R]`.
    pub truth: [f64; 6],
    /// The measurement sent at this step, if one was due: `[φ, θ, ψ, P, Q, R]`, the rates
    /// NaN (JSON `null`) where the sensor set measures none.
    #[serde(with = "nan_as_null")]
    pub meas: Option<[f64; 6]>,
    /// Motor forces produced at this step, N.
    pub applied_n: [f64; 4],
    /// The controls the autopilot answered with for this step.
    pub controls: [f32; 4],
}

/// `Option<[f64; 6]>` with NaN written as JSON `null` (JSON has no NaN) and read back.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<[f64; 6]>, s: S) -> Result<S::Ok, S::Error> {
        v.map(|a| a.map(|x| (!x.is_nan()).then_some(x)))
            .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f64; 6]>, D::Error> {
        let v = Option::<[Option<f64>; 6]>::deserialize(d)?;
        Ok(v.map(|a| a.map(|x| x.unwrap_or(f64::NAN))))
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t_us: u64) -> Row {
        Row {
            t_us,
            truth: [0.1, -0.2, 0.3, 1e-17, 2.5, -3.0],
            meas: t_us.is_multiple_of(2).then_some([0.1; 6]),
            applied_n: [1.0, 2.0, 3.0, 4.0],
            controls: [0.25, 0.5, 0.75, 1.0],
        }
    }

    #[test]
    fn a_row_is_flat_json_and_batches_round_trip_exactly() {
        let one = TruthMsg::Row(row(4000));
        let v: serde_json::Value = serde_json::from_slice(&one.to_bytes()).unwrap();
        // What scripts read: the kind and the fields side by side.
        assert_eq!(v["kind"], "row");
        assert_eq!(v["t_us"], 4000);
        assert_eq!(v["truth"][3], 1e-17);
        assert_eq!(TruthMsg::from_bytes(&one.to_bytes()), Some(one));
        let batch = TruthMsg::Rows {
            rows: (0..ROWS_PER_BATCH as u64).map(|k| row(k * 4000)).collect(),
        };
        let bytes = batch.to_bytes();
        assert!(bytes.len() < MAX_DATAGRAM / 4, "{} bytes", bytes.len());
        assert_eq!(TruthMsg::from_bytes(&bytes), Some(batch));
        let est = TruthMsg::Estimates {
            estimates: vec![
                (20_000, [0.1, 0.2, 0.3, 0.4, 0.5, 1e-300]),
                (40_000, [0.0; 6]),
            ],
        };
        assert_eq!(TruthMsg::from_bytes(&est.to_bytes()), Some(est));
        assert_eq!(TruthMsg::from_bytes(b"{\"kind\":\"rows\"}"), None);
    }

    #[test]
    fn unmeasured_rates_travel_as_null_and_come_back_nan() {
        let mut r = row(8000);
        r.meas = Some([0.1, 0.2, 0.3, f64::NAN, f64::NAN, f64::NAN]);
        let bytes = TruthMsg::Row(r.clone()).to_bytes();
        let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(v["meas"][3], serde_json::Value::Null);
        assert_eq!(v["meas"][0], 0.1);
        let Some(TruthMsg::Row(back)) = TruthMsg::from_bytes(&bytes) else {
            panic!("row did not round-trip");
        };
        let m = back.meas.unwrap();
        assert_eq!(m[..3], [0.1, 0.2, 0.3]);
        assert!(m[3..].iter().all(|x| x.is_nan()));
    }
}
