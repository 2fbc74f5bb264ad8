//! Command-line pieces shared by `tern`, `tern-plant` and `tern-autopilot`.

use clap::ValueEnum;
use std::path::PathBuf;
use tern_autopilot::EstimatorKind;
use tern_control::ControllerKind;
use tern_model::RateSensor;
use tern_sim::{Overrides, Scenario, ScenarioError};

/// Time mode on the command line.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum ModeArg {
    /// The simulator owns time (default).
    Lockstep,
    /// Paced by the wall clock.
    Realtime,
}

impl From<ModeArg> for crate::Mode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Lockstep => crate::Mode::Lockstep,
            ModeArg::Realtime => crate::Mode::Realtime,
        }
    }
}

/// A scenario file and the overrides every command accepts.
#[derive(clap::Args, Debug, Clone)]
pub struct ScenarioArgs {
    /// Scenario file (TOML), e.g. sitl/scenarios/paper-1.toml.
    #[arg(long)]
    pub scenario: PathBuf,
    /// First seed (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Sensor rate, Hz (overrides the scenario's).
    #[arg(long)]
    pub sensor_hz: Option<u32>,
    /// Observer: pf, raw, ekf, ekf_gated (overrides the scenario's).
    #[arg(long)]
    pub estimator: Option<EstimatorKind>,
    /// Attitude law: fl_lqr, lqr_hover, pid (overrides the scenario's).
    #[arg(long)]
    pub controller: Option<ControllerKind>,
    /// Particle count (overrides the scenario's).
    #[arg(long)]
    pub particles: Option<usize>,
    /// Match the observers' noise models (PF likelihood family, EKF variances) to the
    /// scenario's sensor noise.
    #[arg(long)]
    pub matched: bool,
    /// Sensor set: gyro (angles and body rates) or none (the chapter's three angles);
    /// overrides the scenario's `[sensor] rates`.
    #[arg(long, value_parser = rate_sensor)]
    pub rates: Option<RateSensor>,
}

/// The fastest simulated time may run against the wall clock (`--speed`).
pub const MAX_SPEED: f64 = 100.0;

/// A speed factor refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BadSpeed {
    /// Not a number at all.
    #[error("not a number: {0:?}")]
    NotANumber(String),
    /// Outside (0, [`MAX_SPEED`]].
    #[error("must be in (0, {MAX_SPEED}] (got {0})")]
    OutOfRange(f64),
}

/// Parses a speed factor for clap: simulated time over wall time, in (0, [`MAX_SPEED`]].
pub fn speed(s: &str) -> Result<f64, BadSpeed> {
    let f: f64 = s.parse().map_err(|_| BadSpeed::NotANumber(s.to_string()))?;
    if f.is_finite() && f > 0.0 && f <= MAX_SPEED {
        Ok(f)
    } else {
        Err(BadSpeed::OutOfRange(f))
    }
}

/// Parses a sensor set for clap (`gyro` or `none`).
pub fn rate_sensor(s: &str) -> Result<RateSensor, tern_model::UnknownName> {
    match s {
        "gyro" => Ok(RateSensor::Gyro),
        "none" => Ok(RateSensor::None),
        _ => Err(tern_model::UnknownName::new("sensor set", s, "gyro, none")),
    }
}

impl ScenarioArgs {
    /// Loads the scenario with the overrides applied and validated.
    pub fn load(&self) -> Result<Scenario, ScenarioError> {
        Scenario::load_with(
            &self.scenario,
            &Overrides {
                sensor_hz: self.sensor_hz,
                estimator: self.estimator,
                controller: self.controller,
                particles: self.particles,
                matched: self.matched,
                rates: self.rates,
            },
        )
    }

    /// The seed to use.
    pub fn seed_or(&self, scn: &Scenario) -> u64 {
        self.seed.unwrap_or(scn.seed)
    }
}

/// The autopilot's plant link of fleet instance 0 (instance N: this + N), as PX4's SITL.
pub const PLANT_LINK_PORT: u16 = 14560;
/// The autopilot's GCS link of fleet instance 0 (instance N: this + N), as PX4's SITL.
pub const GCS_LINK_PORT: u16 = 18570;

/// The address of fleet instance `n`'s link on `ip`: `base + n`.
pub fn instance_addr(ip: [u8; 4], base: u16, n: u8) -> std::net::SocketAddr {
    std::net::SocketAddr::from((ip, base + u16::from(n)))
}

/// Parses an endpoint string for clap (`udpin:`, `udpout:`, or `HOST:PORT`).
pub fn endpoint(s: &str) -> Result<tern_link::addr::Endpoint, tern_link::addr::AddrError> {
    tern_link::addr::parse(s, true)
}
