//! # tern-link: Tern's one crate that speaks MAVLink
//!
//! Everything MAVLink lives here, and nothing else does: the core crates never see a
//! MAVLink struct. This crate is sans-IO too: it turns datagrams into core types and core
//! types into datagrams, and the daemons (`tern-sitl`) move those bytes over sockets.
//!
//! - [`codec`]: MAVLink 2 frames in and out of datagrams (common dialect), with every
//!   undecodable byte counted; a COMMAND_LONG with a command number the dialect does not
//!   know is still surfaced, so it can be answered with UNSUPPORTED.
//! - [`convert`]: ATTITUDE ↔ [`tern_model::Measurement`], HIL_ACTUATOR_CONTROLS ↔
//!   normalised motor controls (`controls[i]` is motor i+1, 0..1 of its maximum force),
//!   SET_ATTITUDE_TARGET → a validated attitude reference, and the lockstep tick
//!   (SYSTEM_TIME carrying simulation time).
//! - [`peers`]: the bounded, expiring table of ground stations that sent valid MAVLink.
//! - [`plantlink`]: the plant link's one peer, its clock and its restarts: samples from
//!   anyone else refused while the peer talks.
//! - [`addr`]: `udpin:HOST:PORT` / `udpout:HOST:PORT` endpoint strings.
//! - [`gcs`]: the vehicle as a ground station sees it ([`gcs::GcsEndpoint`]): HEARTBEAT,
//!   SYS_STATUS, AUTOPILOT_VERSION, the parameter protocol, COMMAND_LONG with a
//!   COMMAND_ACK for every command, REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL, TIMESYNC,
//!   STATUSTEXT, and the telemetry streams, driven by the [`tern_autopilot::Vehicle`].
//! - [`modes`]: the flight modes by PX4's numbers and by name (AVAILABLE_MODES,
//!   CURRENT_MODE), so every ground station shows them by name.
//! - [`services`]: file transfer, missions and home position, which an attitude-only
//!   vehicle does not offer, answered so that a station moves on at once.
//! - [`outbox`]: every frame a sender sends, its ids, sequence and signature
//!   ([`outbox::Outbox`]); nothing outside this crate builds a header.
//! - [`tlog`]: MAVLink telemetry logs (`.tlog`: an 8-byte big-endian µs stamp before each
//!   raw frame), written and read.

pub mod addr;
pub mod codec;
pub mod convert;
pub mod fuzz;
pub mod gcs;
pub mod modes;
pub mod outbox;
pub mod peers;
pub mod plantlink;
pub mod services;
pub mod signing;
pub mod tlog;

/// The common dialect's messages and enums, for code that builds telemetry logs and tests
/// (through this crate: no other crate depends on `mavlink`).
pub use mavlink::dialects::common as dialect;
pub use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavMessage, MavResult, COMMAND_LONG_DATA,
};
pub use mavlink::types::CharArray;
pub use mavlink::MavHeader;
pub use mavlink::Message;

/// Our MAVLink system id (the vehicle).
pub const VEHICLE_SYSID: u8 = 1;
/// The autopilot's component id (MAV_COMP_ID_AUTOPILOT1).
pub const AUTOPILOT_COMPID: u8 = 1;
/// The plant's system id on the plant link (a simulator, not a vehicle).
pub const PLANT_SYSID: u8 = 250;
/// The plant's component id on the plant link.
pub const PLANT_COMPID: u8 = 1;
/// MAV_CMD_COMPONENT_ARM_DISARM's param2 that forces arming past the pre-arm checks (the
/// magic number PX4 and ArduPilot take).
pub const FORCE_ARM_MAGIC: f32 = 21196.0;
/// The fastest message interval SET_MESSAGE_INTERVAL takes, µs (1 kHz).
pub const MIN_MESSAGE_INTERVAL_US: f32 = 1000.0;
/// The system id Tern's own ground stations send as (`tern sitl`, `tern step`, the health
/// check, `tern sim`'s in-memory one): 255, as QGroundControl and MAVProxy.
pub const GCS_SYSID: u8 = 255;
/// Their component id (MAV_COMP_ID_MISSIONPLANNER).
pub const GCS_COMPID: u8 = 190;
