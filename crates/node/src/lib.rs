//! Tern's sans-IO nodes: everything the two daemons do with a datagram, a timer and a
//! clock reading, with no socket, no timer and no clock of their own.
//!
//! - [`autopilot::AutopilotNode`]: the vehicle and its two links (the plant link's
//!   samples and ticks, ground stations' commands, parameters, signing, telemetry).
//! - [`plant::PlantNode`]: the simulated vehicle's side of the plant link (when a step is
//!   due, what it sends, which commands it takes, lockstep re-sends, gated pauses).
//! - [`truth`]: the scorer's channel (truth rows, horizons, estimates), never on the
//!   autopilot's input path.
//!
//! Time comes in as µs of the caller's clock and randomness through the seeded cores, so
//! the same inputs give the same bytes: `tern-autopilot` and `tern-plant` (crate
//! `tern-sitl`) pump these nodes over UDP, `tern sim` (crate `tern-sim`) flies the same
//! nodes with the datagrams passed in memory, and the fuzz targets and property tests
//! drive them directly ([`autopilot::fuzz_input`], [`plant::fuzz_input`]). MAVLink itself
//! (frames, sequence numbers, signing) is `tern-link`'s.

pub mod autopilot;
pub mod plant;
pub mod truth;

/// How a daemon's time advances (both nodes, both daemons and the harness agree on it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The simulator owns time: each step waits for the actuator answer to its tick.
    Lockstep,
    /// Paced by the wall clock; the latest command received is used.
    Realtime,
}
