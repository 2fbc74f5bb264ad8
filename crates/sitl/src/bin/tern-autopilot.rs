//! `tern-autopilot`: the autopilot daemon (see `tern_sitl::autopilot`).

use clap::Parser;
use std::process::ExitCode;
use std::time::Duration;
use tern_autopilot::{AutopilotConfig, VehicleSettings};
use tern_link::addr::Endpoint;
use tern_sitl::args::{endpoint, ModeArg};
use tern_sitl::args::{instance_addr, GCS_LINK_PORT, PLANT_LINK_PORT};
use tern_sitl::autopilot::{run, AutopilotOptions};
use tern_sitl::SitlError;

/// The Tern autopilot: particle filter, FL+LQR and mixer, a MAVLink vehicle to ground
/// stations.
#[derive(Parser)]
#[command(name = "tern-autopilot", version)]
struct Args {
    /// Scenario file whose `[autopilot]` section (and rates) configure us; without one,
    /// Table 8.1 and the paper's settings at 250 Hz.
    #[arg(long)]
    scenario: Option<std::path::PathBuf>,
    /// Run seed (the observer's stream is derived from it as in `tern sim`).
    #[arg(long)]
    seed: Option<u64>,
    /// Observer: pf, raw, ekf, ekf_gated (overrides the scenario's).
    #[arg(long)]
    estimator: Option<tern_autopilot::EstimatorKind>,
    /// Attitude law: fl_lqr, lqr_hover, pid (overrides the scenario's).
    #[arg(long)]
    controller: Option<tern_control::ControllerKind>,
    /// Match the observers' noise models to the scenario's sensor noise.
    #[arg(long)]
    matched: bool,
    /// Particle count (overrides the scenario's).
    #[arg(long)]
    particles: Option<usize>,
    /// One vehicle of a fleet on one machine, as PX4's `-i N`: system id N + 1, the GCS
    /// link on 18570 + N and the plant link on 14560 + N (explicit addresses and --sysid
    /// still override).
    #[arg(long, value_parser = clap::value_parser!(u8).range(0..=248))]
    instance: Option<u8>,
    /// MAVLink system id (default: the instance + 1, else the MAV_SYS_ID parameter, 1).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=249))]
    sysid: Option<u8>,
    /// Plant link: where the plant reaches us (loopback by default, udpin:127.0.0.1:14560 +
    /// instance: a plant on another host needs `udpin:0.0.0.0:PORT`).
    #[arg(long, value_parser = endpoint)]
    plant: Option<Endpoint>,
    /// Plant link: take samples only from this address (default: from the first plant
    /// that sends, and from another only after that one has been silent for 0.5 s).
    #[arg(long, value_parser = endpoint)]
    plant_peer: Option<Endpoint>,
    /// GCS link: where ground stations reach us (default udpin:0.0.0.0:18570 + instance).
    #[arg(long, value_parser = endpoint)]
    gcs: Option<Endpoint>,
    /// Ground stations to stream to before they speak (repeatable).
    #[arg(long = "gcs-peer", value_parser = endpoint, default_value = "udpout:127.0.0.1:14550")]
    gcs_peers: Vec<Endpoint>,
    /// Lockstep (step on the plant's ticks) or real time (step on our own clock).
    #[arg(long, value_enum, default_value = "lockstep")]
    mode: ModeArg,
    /// Simulated time runs F times the wall clock (timeouts, stream rates and MAVLink
    /// stamps in simulated time); give the plant the same. In lockstep the plant paces the
    /// run at F and the ground-station link follows its ticks; without --speed lockstep
    /// runs as fast as the plant can, and real time at 1.
    #[arg(long, value_parser = tern_sitl::args::speed)]
    speed: Option<f64>,
    /// Where to send the estimate after each measurement (JSON, for scoring).
    #[arg(long, value_parser = endpoint)]
    record: Option<Endpoint>,
    /// Announce MAV_AUTOPILOT_GENERIC instead of PX4 in the heartbeat. The modes use PX4's
    /// numbers, which MAVProxy, QGroundControl and MAVSDK name only for a PX4 vehicle;
    /// AVAILABLE_MODES names them either way.
    #[arg(long)]
    generic: bool,
    /// Accepted for old scripts: announcing PX4 is the default.
    #[arg(long, hide = true)]
    px4_compat: bool,
    /// Arm as soon as the first measurement arrives.
    #[arg(long)]
    arm_on_start: bool,
    /// Parameter file (TOML `NAME = value`): loaded at start, rewritten atomically after
    /// every change, so parameters survive a restart (put it on a volume in a container).
    #[arg(long)]
    params: Option<std::path::PathBuf>,
    /// MAVLink 2 signing on the GCS link with the key in this file (32 raw bytes or 64
    /// hex digits): unsigned and badly signed frames are dropped, outgoing ones signed.
    #[arg(long, conflicts_with = "signing_passphrase")]
    signing_key: Option<std::path::PathBuf>,
    /// Signing with the key SHA-256(PASSPHRASE), as MAVProxy's `signing setup` derives it.
    /// An empty passphrase means no signing (so a compose file can pass an unset variable).
    #[arg(long)]
    signing_passphrase: Option<String>,
    /// Where the signing timestamps persist across restarts (JSON, rewritten each second).
    #[arg(long)]
    signing_state: Option<std::path::PathBuf>,
    /// Our link id in outgoing signatures.
    #[arg(long, default_value_t = 1)]
    signing_link_id: u8,
    /// Telemetry log (.tlog): every frame sent or received on both links, stamped with
    /// the wall clock, readable by pymavlink, mavlogdump.py, MAVExplorer and `tern report`.
    #[arg(long)]
    tlog: Option<std::path::PathBuf>,
    /// Health check instead of running: exit 0 if a vehicle at this GCS address answers
    /// with a HEARTBEAT within 2 s, else 1 (for container health checks and scripts).
    #[arg(long, value_parser = endpoint)]
    health: Option<Endpoint>,
    /// Lockstep: poll the plant and GCS links this many µs before sleeping (0: never poll;
    /// saves CPU where many runs share a machine, at some speed).
    #[arg(long, default_value_t = tern_sitl::spin::DEFAULT_SPIN.as_micros() as u64)]
    spin_us: u64,
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    tern_sitl::init_logging();
    let a = Args::parse();
    if let Some(target) = a.health {
        let key = match signing_key(&a) {
            Ok(k) => k,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        };
        return health(target.addr(), key).await;
    }
    let (config, control_hz, seed) = match &a.scenario {
        Some(path) => {
            let sa = tern_sitl::args::ScenarioArgs {
                scenario: path.clone(),
                seed: a.seed,
                sensor_hz: None,
                estimator: a.estimator,
                controller: a.controller,
                particles: a.particles,
                matched: a.matched,
                rates: None,
            };
            match sa.load() {
                Ok(s) => (s.autopilot_config(), s.control_hz, sa.seed_or(&s)),
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            }
        }
        None => {
            let mut c = AutopilotConfig::default();
            if let Some(e) = a.estimator {
                c.estimator = e;
            }
            if let Some(k) = a.controller {
                c.controller = k;
            }
            if let Some(n) = a.particles {
                c.pf.particles = n;
            }
            if let Err(e) = c.validate() {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
            (c, 250, a.seed.unwrap_or(0))
        }
    };
    let opts = AutopilotOptions {
        config,
        settings: VehicleSettings::default(),
        seed: tern_sim::derive_seed(seed, tern_sim::AUTOPILOT_STREAM),
        plant_bind: a.plant.map(|e| e.addr()).unwrap_or_else(|| {
            instance_addr([127, 0, 0, 1], PLANT_LINK_PORT, a.instance.unwrap_or(0))
        }),
        plant_peer: a.plant_peer.map(|e| e.addr()),
        gcs_bind: a
            .gcs
            .map(|e| e.addr())
            .unwrap_or_else(|| instance_addr([0, 0, 0, 0], GCS_LINK_PORT, a.instance.unwrap_or(0))),
        system_id: a.sysid.or(a.instance.map(|n| n + 1)),
        gcs_peers: a.gcs_peers.iter().map(|e| e.addr()).collect(),
        mode: a.mode.into(),
        control_period: Duration::from_micros(1_000_000 / u64::from(control_hz.max(1))),
        speed: a.speed,
        record: a.record.map(|e| e.addr()),
        generic: a.generic,
        arm_on_start: a.arm_on_start,
        params_file: a.params.clone(),
        tlog: a.tlog.clone(),
        spin: Duration::from_micros(a.spin_us),
        signing: match signing_key(&a) {
            Ok(k) => k.map(|key| tern_sitl::persist::SigningOptions {
                key,
                link_id: a.signing_link_id,
                state_file: a.signing_state.clone(),
            }),
            Err(e) => return tern_sitl::exit(Err(e)),
        },
    };
    tern_sitl::exit(run(opts).await)
}

async fn health(
    target: std::net::SocketAddr,
    key: Option<tern_link::signing::SigningKey>,
) -> ExitCode {
    let bind = if target.ip().is_loopback() {
        "127.0.0.1:0"
    } else {
        "0.0.0.0:0"
    };
    let Ok(sock) = tokio::net::UdpSocket::bind(bind).await else {
        return ExitCode::from(1);
    };
    let mut gcs = tern_sitl::orchestrate::GcsClient::new(sock, target).await;
    if let Some(k) = key {
        gcs = gcs.with_signing(k, 250);
    }
    match gcs.wait_heartbeat(Duration::from_secs(2)).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("unhealthy: {e}");
            ExitCode::from(1)
        }
    }
}

fn signing_key(a: &Args) -> Result<Option<tern_link::signing::SigningKey>, SitlError> {
    use tern_link::signing::SigningKey;
    if let Some(p) = a.signing_passphrase.as_deref().filter(|p| !p.is_empty()) {
        return Ok(Some(SigningKey::from_passphrase(p)));
    }
    match &a.signing_key {
        Some(path) => {
            let b = tern_sim::files::read_capped(path, tern_sim::files::MAX_INPUT_BYTES)
                .map_err(|e| SitlError::Input(format!("{}: {e}", path.display())))?;
            SigningKey::from_file_contents(&b)
                .map(Some)
                .map_err(|e| SitlError::Input(format!("{}: {e}", path.display())))
        }
        None => Ok(None),
    }
}
