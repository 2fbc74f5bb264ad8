//! # tern-sim: scenarios, the in-process closed loop and the paper's tables
//!
//! This crate flies the daemons' own nodes (`tern-node`: the plant and the autopilot with
//! their protocol and timing state) together in one process, their MAVLink datagrams
//! passed in memory, exactly as the SITL daemons fly them over UDP:
//!
//! - [`Scenario`]: a TOML file (`sitl/scenarios/*.toml`) naming the initial state, the
//!   reference schedule, the rates (physics, control, sensor), the plant, the noise and the
//!   autopilot (with its own model copy). [`Scenario::load`] validates every field and
//!   reports the file and the field on error;
//! - [`run()`]: one closed-loop flight in lockstep (sample at t, autopilot step at t,
//!   command held over [t, t + dt)), with a ground station that force-arms at t = 0 and
//!   sends the reference at [`setpoint_times_us`]; [`ideal`] derives the noise-free
//!   reference flight;
//! - [`RunMetrics`] / [`ErrorStats`]: the metrics of Tables 8.2-8.4 (std, SNR dB, max abs)
//!   for the noise (`y − x`), the estimate (`x̂ − x`) and the tracking (`x − x_ideal`);
//! - [`monte_carlo`]: many seeds in parallel (rayon), averaged in seed order so the result
//!   does not depend on the thread count;
//! - [`compare`]: the matrix of estimators × controllers × noise families × scenarios over
//!   seeds behind `tern compare`, split into shards (`K/N`) for batch engines and merged
//!   back with a completeness check, summarised as means with 95 % intervals;
//! - [`bound`]: the posterior Cramér-Rao bound on the estimate error of a scenario, the
//!   accuracy no observer with the same sensors and knowledge can beat;
//! - [`stepinfo`]: rise time, overshoot, settling time and steady-state error of a step;
//! - [`report`]: the tables in the paper's layout beside the paper's numbers
//!   ([`paper::paper_row`]), the JSON summary and the CSV time series.
//!
//! - [`files`]: reading what a user names, bounded in size; [`mod@fuzz`]: the scenario fuzz
//!   target's entry point.
//!
//! Boundaries: no network, no clock; the only I/O is reading a scenario file (and, through
//! [`files`], the shells' other inputs) and writing to a caller-provided writer. Same scenario and seed, same bytes out.

pub mod bound;
pub mod compare;
pub mod files;
pub mod fuzz;
mod metrics;
mod montecarlo;
pub mod paper;
pub mod report;
mod run;
mod scenario;
pub mod stepinfo;

pub use metrics::{ErrorStats, RunMetrics, STEADY_STATE_S};
pub use montecarlo::{monte_carlo, Summary};
pub use run::{
    derive_seed, ideal, noise_free, plant_for, run, run_observed, setpoint_times_us, ControlRow,
    FlightObserver, RunRecord, Sample, AUTOPILOT_STREAM, PLANT_STREAM, SETPOINT_PERIOD_US,
};
pub use scenario::{
    AutopilotSection, Initial, Overrides, ReferenceStep, Scenario, ScenarioError, SensorSection,
};
