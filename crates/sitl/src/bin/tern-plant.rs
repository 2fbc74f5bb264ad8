//! `tern-plant`: the simulated vehicle as a daemon (see `tern_sitl::plant`).

use clap::Parser;
use std::process::ExitCode;
use std::time::Duration;
use tern_link::addr::Endpoint;
use tern_sitl::args::{endpoint, ModeArg, ScenarioArgs};
use tern_sitl::plant::{run, PlantOptions};
use tern_sitl::SitlError;

/// The Tern plant: attitude dynamics, motors and noisy sensors, over MAVLink.
#[derive(Parser)]
#[command(name = "tern-plant", version)]
struct Args {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// The plant of one vehicle of a fleet (`tern-autopilot --instance N`'s): its
    /// autopilot at udpout:127.0.0.1:14560 + N, commanding as system N + 1.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u8).range(0..=248))]
    instance: u8,
    /// The system id the autopilot commands us as (default: the instance + 1).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=249))]
    sysid: Option<u8>,
    /// The autopilot's plant link (udpout:HOST:PORT; default udpout:127.0.0.1:14560 +
    /// instance).
    #[arg(long, value_parser = endpoint)]
    autopilot: Option<Endpoint>,
    /// Our socket (udpin:HOST:PORT; port 0 picks one; loopback by default: an autopilot on
    /// another host needs udpin:0.0.0.0:0). Only the `--autopilot` address commands us.
    #[arg(long, value_parser = endpoint, default_value = "udpin:127.0.0.1:0")]
    bind: Endpoint,
    /// Where ground truth goes (JSON datagrams), e.g. udpout:127.0.0.1:9000.
    #[arg(long, value_parser = endpoint)]
    truth: Option<Endpoint>,
    /// Lockstep (the simulator owns time) or real time.
    #[arg(long, value_enum, default_value = "lockstep")]
    mode: ModeArg,
    /// Simulated time runs F times the wall clock (give the autopilot the same). Lockstep
    /// is then paced at F, each step waiting for its answer (without --speed it runs as
    /// fast as it can); real time runs at F (1 without). Where the machine cannot keep up,
    /// the achieved factor is reported.
    #[arg(long, value_parser = tern_sitl::args::speed)]
    speed: Option<f64>,
    /// Lockstep: advance only up to horizons received on the truth channel (from the
    /// `--truth` address only).
    #[arg(long)]
    gated: bool,
    /// Lockstep: re-send a tick after this many ms without its answer.
    #[arg(long, default_value_t = 200)]
    answer_timeout_ms: u64,
    /// Keep flying after the scenario's duration, until stopped (lockstep: and wait for an
    /// absent autopilot as long as it takes).
    #[arg(long)]
    forever: bool,
    /// Lockstep: poll for each answer this many µs before sleeping (0: never poll; saves
    /// CPU where many runs share a machine, at some speed).
    #[arg(long, default_value_t = tern_sitl::spin::DEFAULT_SPIN.as_micros() as u64)]
    spin_us: u64,
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    tern_sitl::init_logging();
    let a = Args::parse();
    let scn = match a.scenario.load() {
        Ok(s) => s,
        Err(e) => return tern_sitl::exit(Err(SitlError::Input(e.to_string()))),
    };
    let opts = PlantOptions {
        seed: a.scenario.seed_or(&scn),
        scenario: scn,
        autopilot: a.autopilot.map(|e| e.addr()).unwrap_or_else(|| {
            tern_sitl::args::instance_addr(
                [127, 0, 0, 1],
                tern_sitl::args::PLANT_LINK_PORT,
                a.instance,
            )
        }),
        autopilot_sysid: a.sysid.unwrap_or(a.instance + 1),
        bind: a.bind.addr(),
        truth: a.truth.map(|t| t.addr()),
        mode: a.mode.into(),
        gated: a.gated,
        answer_timeout: Duration::from_millis(a.answer_timeout_ms.max(1)),
        max_retries: 50,
        forever: a.forever,
        spin: Duration::from_micros(a.spin_us),
        speed: a.speed,
    };
    tern_sitl::exit(tokio::select! {
        r = run(opts) => r.map(|rep| {
            tracing::info!(steps = rep.steps, retries = rep.retries, "plant done");
        }),
        _ = tern_sitl::shutdown_signal() => Ok(()),
    })
}
