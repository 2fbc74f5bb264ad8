//! # tern-sitl: the daemons and the SITL harness
//!
//! The thin shells around the sans-IO nodes of `tern-node`. They move bytes and time, and
//! decide nothing:
//!
//! - [`plant`]: the `tern-plant` daemon, a pump of one socket (and the truth channel's)
//!   around [`tern_node::plant::PlantNode`], which owns simulation time in lockstep (a tick,
//!   and a measurement when one is due, then the wait for the actuator answer to that tick;
//!   a lost answer re-requested after a timeout) or paces itself by the wall clock in real
//!   time. Ground truth leaves on a separate JSON channel ([`tern_node::truth`]) for
//!   scoring, never towards the autopilot.
//! - [`autopilot`]: the `tern-autopilot` daemon, a pump of sockets and timers around
//!   [`tern_node::autopilot::AutopilotNode`]: the [`tern_autopilot::Vehicle`] between a
//!   plant link (ATTITUDE in, HIL_ACTUATOR_CONTROLS out) and a GCS link (a ground station's
//!   view, [`tern_link::gcs::GcsEndpoint`]).
//! - [`orchestrate`]: `tern sitl`, which starts both daemons as child processes, flies a
//!   scenario through them in lockstep as a ground station would, and scores it with the
//!   same metrics as `tern sim`; and [`orchestrate::GcsClient`], the small ground station
//!   that `tern sitl` and `tern step` speak through.
//! - [`persist`]: the autopilot's disk state (its parameter file, written off the control
//!   path; its signing state); [`timing`]: its clock, its particle budget and the handling
//!   times it reports; [`stats`]: the order statistics behind those.
//!
//! The SITL speed measurements behind `cargo bench` and `tern bench` drive these daemons
//! from the outside and live in their own crate, `tern-bench`.
//! - [`spin`]: a socket polled briefly before it sleeps, for lockstep's quick answers.
//! - [`flightlog`]: a flight as a `.tlog` (measurement, truth as SIM_STATE, estimate,
//!   reference) and back to samples for `tern report`; the daemon's own `--tlog` of both
//!   links.
//!
//! Shared by the daemons and the CLI: [`runtime`], [`init_logging`], [`shutdown_signal`] and
//! [`SitlError`] (which exit code an error is, [`exit`]).
//!
//! Both daemons print one line `tern-<name> ready KEY=ADDR ...` on stdout once their
//! sockets are bound (they bind port 0 when asked), which is how the harness and the tests
//! find them and know they are up: no sleeps.

pub mod args;
pub mod autopilot;
pub mod fleet;
pub mod flightlog;
pub mod orchestrate;
pub mod persist;
pub mod plant;
pub mod spin;
pub mod stats;
pub mod timing;

/// Why a daemon, a flight through the daemons or a fleet could not run: something the
/// user gave (exit code 2, as a bad scenario is), the machine (exit code 1: a port taken,
/// a socket error, a binary that does not start), or the flight itself (exit code 1: a
/// daemon that stopped answering).
#[derive(Debug, thiserror::Error)]
pub enum SitlError {
    /// A file or setting the user gave: a parameter file, a signing state, a model.
    #[error("{0}")]
    Input(String),
    /// The machine: `what` was being done when `source` happened.
    #[error("{what}: {source}")]
    Io {
        /// What was being done ("bind plant link 127.0.0.1:0").
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// The flight: a daemon that did not come up, stopped answering or refused the run.
    #[error("{0}")]
    Flight(String),
}

impl SitlError {
    /// The process exit code for this error.
    pub fn exit_code(&self) -> u8 {
        match self {
            SitlError::Input(_) => 2,
            SitlError::Io { .. } | SitlError::Flight(_) => 1,
        }
    }

    /// The mapping of an I/O error met while doing `what`.
    pub fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> SitlError {
        let what = what.into();
        move |source| SitlError::Io { what, source }
    }
}

/// A daemon's exit: success, or the error on stderr and its exit code. The one place
/// either daemon maps an error to its exit code.
pub fn exit(r: Result<(), SitlError>) -> std::process::ExitCode {
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(e.exit_code())
        }
    }
}

pub use tern_node::Mode;

/// The largest datagram the daemons read, bytes: above a typical MTU (1500) and the GCS
/// datagrams Tern sends (about 1200); a longer one is cut, and its cut frame counted as
/// malformed.
pub const DATAGRAM_BYTES: usize = 2048;

/// Now in MAVLink signing units, from the system clock.
pub fn signing_now() -> u64 {
    let unix_us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    tern_link::signing::timestamp_from_unix_us(unix_us)
}

/// Microseconds of a monotonic clock since `start`.
pub fn elapsed_us(start: std::time::Instant) -> u64 {
    start.elapsed().as_micros() as u64
}

/// A single-threaded tokio runtime for a command.
pub fn runtime() -> Result<tokio::runtime::Runtime, SitlError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(SitlError::io("start the runtime"))
}

/// Installs the `tracing` subscriber for a daemon or the CLI (stderr, `RUST_LOG`, default
/// `warn`).
pub fn init_logging() {
    let _ = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .try_init();
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
