//! # tern: the command line for people
//!
//! - `tern sim` flies a scenario in one process (plant core + autopilot core in lockstep)
//!   and prints Tables 8.2-8.4 of the chapter with the paper's numbers beside Tern's;
//! - `tern sitl` flies it through the `tern-plant` and `tern-autopilot` daemons over
//!   MAVLink in lockstep, as a ground station would, and prints the same tables (with the
//!   same seed, the same numbers);
//! - `tern step` scripts attitude steps against any MAVLink vehicle;
//! - `tern compare` flies a matrix of estimators × controllers × noise families ×
//!   scenarios over many seeds on all cores (or one shard of it, for a batch engine), and
//!   `tern compare merge` joins the shards: Markdown, JSON, CSV and bar charts;
//! - `tern bound` prints the Cramér-Rao bound on the estimate error of a scenario;
//! - `tern report` recomputes the tables and figures from a `.tlog`; `tern bench` measures
//!   the speed figures (PF, `tern sim`, lockstep SITL, real-time latency, a NumPy peer);
//! - `--plot DIR` on `tern sim` draws the chapter's Figs. 8.5-8.8 for the first seed.
//!
//! Exit codes: 0 success, 1 runtime failure (e.g. a CSV file that cannot be written, a
//! daemon that does not answer), 2 bad input (command line or scenario file; nothing is
//! printed on stdout then).

mod bench;
mod compare;
mod failure;
mod plot;
mod progress;
mod step;

use clap::{Parser, Subcommand};
use failure::{Failure, Outcome};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use tern_sim::{monte_carlo, report, run, RunMetrics, RunRecord, Summary};
use tern_sitl::args::ScenarioArgs;

#[derive(Parser)]
#[command(
    name = "tern",
    version,
    about = "Tern: observer-based FL+LQR quadrotor attitude autopilot (SITL)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fly a scenario in-process and print the paper's tables (8.2-8.4).
    Sim(SimArgs),
    /// Fly a scenario through the two daemons over MAVLink (lockstep) and print the tables.
    Sitl(SimArgs),
    /// Script attitude steps against a MAVLink vehicle and report the step responses.
    Step(step::StepArgs),
    /// Compare estimators × controllers × noise families × scenarios over many seeds.
    Compare(Box<compare::CompareCmd>),
    /// Print the Cramér-Rao bound on the estimate error of a scenario (its sensors, rate
    /// and noise): the accuracy no observer that knows what Tern's know can beat.
    Bound(BoundArgs),
    /// Recompute the tables (and figures) from a flight log (.tlog).
    Report(ReportArgs),
    /// Measure the speed figures: PF updates/s (1 thread, all threads, NumPy peer), tern
    /// sim and lockstep SITL real-time factors, real-time latency.
    Bench(bench::BenchArgs),
    /// Start K vehicles in real time (an autopilot and a plant each), each its own system
    /// id and ports, all streaming to one ground station, until Ctrl-C.
    Fleet(FleetArgs),
}

#[derive(clap::Args)]
struct FleetArgs {
    /// Vehicles: system ids 1..=K, GCS links 18570 + K - 1, plant links 14560 + K - 1.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(1..=249))]
    count: u8,
    /// The scenario every vehicle flies.
    #[arg(long, default_value = "sitl/scenarios/paper-1.toml")]
    scenario: PathBuf,
    /// The first plant's seed (plant K flies seed + K).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where every autopilot streams (repeatable; default udpout:127.0.0.1:14550).
    #[arg(long = "gcs-peer")]
    gcs_peers: Vec<String>,
    /// Bind free ports rather than the instance ports (the ready lines say which).
    #[arg(long)]
    any_ports: bool,
    /// Simulated time runs F times the wall clock on every vehicle (each plant in lockstep
    /// with its autopilot, paced at F); without it, real time.
    #[arg(long, value_parser = tern_sitl::args::speed)]
    speed: Option<f64>,
}

#[derive(clap::Args)]
struct BoundArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Print one JSON object instead of the text.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct ReportArgs {
    /// The log: from `tern sitl --tlog`, `tern sim --tlog`, `tern-autopilot --tlog` or a
    /// ground station.
    file: PathBuf,
    /// The scenario flown: gives the ideal response (tracking error) and the paper's
    /// numbers. Without it only the noise and estimate errors are computed.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
    /// Draw the figures (Figs. 8.5-8.8) into this directory (needs --scenario).
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(clap::Args)]
struct SimArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Number of seeds: runs seed..seed+N-1 and reports the mean.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    seeds: u32,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
    /// Write the first seed's time series (every control step) to this CSV file.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Draw the first seed's figures (the chapter's Figs. 8.5-8.8: response and error
    /// per axis) as PNG and SVG into this directory.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write the first seed's flight as a MAVLink telemetry log (.tlog): per sample the
    /// plant's ATTITUDE and SIM_STATE (truth), the vehicle's ATTITUDE and ATTITUDE_TARGET.
    #[arg(long)]
    tlog: Option<PathBuf>,
    /// No progress on stderr (a bar on a terminal, else a line every 30 s).
    #[arg(long)]
    quiet: bool,
}

/// Writes `text` to `path` (`-` is stdout); exit code 1 with the reason on failure.
pub(crate) fn write_text(path: &std::path::Path, text: &str) -> Outcome {
    let result = if path.as_os_str() == "-" {
        let mut out = std::io::stdout().lock();
        out.write_all(text.as_bytes()).and_then(|_| out.flush())
    } else {
        std::fs::write(path, text)
    };
    match result {
        Ok(()) => Ok(()),
        Err(e) => Err(Failure::Run(format!(
            "cannot write {}: {e}",
            path.display()
        ))),
    }
}

fn write_csv(path: &PathBuf, rec: &RunRecord) -> Outcome {
    let cannot = |e: std::io::Error| Failure::Run(format!("cannot write {}: {e}", path.display()));
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(cannot)?);
    report::write_csv(rec, &mut f)
        .and_then(|_| f.flush())
        .map_err(cannot)
}

fn print_summary(summary: &Summary, json: bool) -> Outcome {
    let text = if json {
        report::summary_json(summary).to_string() + "\n"
    } else {
        report::tables(summary)
    };
    let mut out = std::io::stdout().lock();
    if out
        .write_all(text.as_bytes())
        .and_then(|_| out.flush())
        .is_err()
    {
        return Err(Failure::Quiet);
    }
    Ok(())
}

/// The scenario with its overrides (bad input: exit code 2).
fn load(args: &ScenarioArgs) -> Result<tern_sim::Scenario, Failure> {
    args.load().map_err(Failure::input)
}

fn sim(args: SimArgs) -> Outcome {
    let scn = load(&args.scenario)?;
    let seed = args.scenario.seed_or(&scn);
    let bar = progress::Progress::new(u64::from(args.seeds), &scn.name, "seeds", args.quiet);
    let tick = || bar.inc();
    let summary = match monte_carlo(&scn, seed, args.seeds, &tick) {
        Ok(s) => s,
        Err(e) => {
            return Err(Failure::Input(format!(
                "{}: {e}",
                args.scenario.scenario.display()
            )))
        }
    };
    bar.finish();
    if args.csv.is_some() || args.plot.is_some() || args.tlog.is_some() {
        // The scenario flew in the sweep above: a failure here is the run's.
        let rec =
            run(&scn, seed, args.csv.is_some() || args.tlog.is_some()).map_err(Failure::run)?;
        if let Some(path) = &args.csv {
            write_csv(path, &rec)?;
        }
        if let Some(dir) = &args.plot {
            let ideal = run(&tern_sim::ideal(&scn), seed, false).map_err(Failure::run)?;
            plot::run_figures(dir, &scn.name, &rec, &ideal).map_err(Failure::Run)?;
        }
        if let Some(path) = &args.tlog {
            tern_sitl::flightlog::write_tlog(
                path,
                &scn,
                seed,
                &rec,
                tern_sitl::flightlog::unix_now_us(),
            )?;
        }
    }
    print_summary(&summary, args.json)
}

fn fleet(a: FleetArgs) -> Outcome {
    // Validate the scenario here, with the field named, before any daemon starts.
    if let Err(e) = tern_sim::Scenario::load(&a.scenario) {
        return Err(Failure::input(e));
    }
    let rt = tern_sitl::runtime()?;
    let opts = tern_sitl::fleet::FleetOptions {
        count: a.count,
        scenario: a.scenario,
        seed: a.seed,
        gcs_peers: a.gcs_peers,
        any_ports: a.any_ports,
        speed: a.speed,
    };
    let daemons = tern_sitl::orchestrate::Daemons::beside_current_exe();
    rt.block_on(tern_sitl::fleet::run(&daemons, &opts))
        .map_err(Failure::run)
}

fn sitl(args: SimArgs) -> Outcome {
    let scn = load(&args.scenario)?;
    let seed = args.scenario.seed_or(&scn);
    let rt = tern_sitl::runtime()?;
    let daemons = tern_sitl::orchestrate::Daemons::beside_current_exe();
    let bar = progress::Progress::new(u64::from(args.seeds), &scn.name, "seeds", args.quiet);
    let result: Result<Summary, Failure> = rt.block_on(async {
        let ideal = run(&tern_sim::ideal(&scn), seed, false).map_err(Failure::run)?;
        let (bound, each) = tern_sim::bound::crlb_per_sample(&scn).ok().unzip();
        let mut per_seed = Vec::new();
        for i in 0..args.seeds as u64 {
            // Ctrl-C drops the flight, and with it the daemons (killed on drop).
            let flight = tokio::select! {
                f = tern_sitl::orchestrate::fly(&daemons, &args.scenario, &scn, seed + i) => f?,
                _ = tern_sitl::shutdown_signal() => return Err(Failure::Run("interrupted".into())),
            };
            tracing::info!(
                wall_s = flight.wall_s,
                retries = flight.retries,
                "SITL flight done"
            );
            if i == 0 {
                if let Some(path) = &args.csv {
                    write_csv(path, &flight.record)?;
                }
                if let Some(dir) = &args.plot {
                    plot::run_figures(dir, &scn.name, &flight.record, &ideal)
                        .map_err(Failure::Run)?;
                }
                if let Some(path) = &args.tlog {
                    tern_sitl::flightlog::write_tlog(
                        path,
                        &scn,
                        seed,
                        &flight.record,
                        tern_sitl::flightlog::unix_now_us(),
                    )?;
                }
            }
            per_seed.push(
                RunMetrics::compute(&flight.record, &ideal)
                    .with_flight_bound(&flight.record, each.as_ref()),
            );
            bar.inc();
        }
        Ok(Summary::from_runs(&scn, seed, per_seed, bound))
    });
    bar.finish();
    print_summary(&result?, args.json)
}

fn bound(args: BoundArgs) -> Outcome {
    let scn = load(&args.scenario)?;
    let b = match tern_sim::bound::crlb(&scn) {
        Ok(b) => b,
        Err(e) => {
            return Err(Failure::Input(format!(
                "{}: {e}",
                args.scenario.scenario.display()
            )))
        }
    };
    let first = tern_sim::bound::first_scored_sample(&scn);
    let rates = scn.sensor.rates.as_str();
    // A torque the autopilot is not told of, or one a leading companion allows for, is
    // three more unknowns (its prior the companion's), N·m of standard deviation per axis.
    let torque_prior_nm =
        tern_sim::bound::unknown_torque_prior(&scn).map(|p| p.map(|i| 1.0 / i.sqrt()));
    let text = if args.json {
        serde_json::json!({
            "scenario": scn.name,
            "sensor_hz": scn.sensor_hz,
            "rates": rates,
            "estimator": scn.autopilot.estimator.as_str(),
            "bound": { "rms_rad": b.rms_rad },
            "angle_information": b.angle_information,
            "rate_information": b.rate_information,
            "samples": b.samples,
            "first_sample": first,
            "unknown_torque_std_nm": torque_prior_nm,
        })
        .to_string()
            + "\n"
    } else {
        let [a0, a1, a2] = b.angle_information;
        format!(
            "Cramér-Rao bound, scenario {} (sensor {} Hz, rates measured: {rates}; as a {} starts)\n\
             \x20 Fisher information of one sample: angles {a0:.2} / {a1:.2} / {a2:.2} 1/rad², rates {} 1/(rad/s)²\n\
             \x20 bound on the RMS estimate error [rad], samples {first}..{}:\n\
             \x20 {:>10}{:>10}{:>10}\n\
             \x20 {:>10.4}{:>10.4}{:>10.4}\n",
            scn.name,
            scn.sensor_hz,
            scn.autopilot.estimator.as_str(),
            if b.rate_information > 0.0 {
                format!("{:.1}", b.rate_information)
            } else {
                "-".to_string()
            },
            first + b.samples - 1,
            "phi",
            "theta",
            "psi",
            b.rms_rad[0],
            b.rms_rad[1],
            b.rms_rad[2],
        ) + &torque_prior_nm.map_or(String::new(), |[t0, t1, t2]| {
            format!(
                "  a torque unknown to the observers (a disturbance, or a leading companion): \
                 three more states, constant, prior std {t0:.4} / {t1:.4} / {t2:.4} N·m\n"
            )
        })
    };
    write_text(std::path::Path::new("-"), &text)
}

fn report(args: ReportArgs) -> Outcome {
    let bytes = match tern_sim::files::read_capped(&args.file, tern_sim::files::MAX_LOG_BYTES) {
        Ok(b) => b,
        Err(e) => return Err(Failure::Input(format!("{}: {e}", args.file.display()))),
    };
    let entries = tern_link::tlog::read(&bytes);
    let log = tern_sitl::flightlog::record_from_tlog(&entries);
    if log.non_finite > 0 {
        eprintln!(
            "note: {}: {} messages with a non-finite angle left out",
            args.file.display(),
            log.non_finite
        );
    }
    if log.record.samples.is_empty() {
        // A ground station's recording: no plant samples, but the vehicle's estimate and
        // reference, which is what a GCS can judge.
        return match tern_sitl::flightlog::reference_tracking(&entries) {
            Some(t) => reference_report(&args, &t),
            None => Err(Failure::Input(format!(
                "{}: neither plant samples nor the vehicle's ATTITUDE and ATTITUDE_TARGET in {} messages",
                args.file.display(),
                log.counts.values().sum::<u64>()
            ))),
        };
    }
    match &log.flight {
        Some(f) => eprintln!(
            "flight: scenario {}, seed {}, sensors at {} Hz",
            f.scenario, f.seed, f.sensor_hz
        ),
        None => eprintln!(
            "flight: scenario, seed and sensor rate unknown ({} does not name its flight: a daemon's or a ground station's log)",
            args.file.display()
        ),
    }
    if !log.has_truth {
        eprintln!(
            "note: {} has no ground truth (SIM_STATE): the errors below are against the estimate",
            args.file.display()
        );
    }
    let scn = match &args.scenario {
        Some(p) => match tern_sim::Scenario::load(p) {
            Ok(s) => Some(s),
            Err(e) => return Err(Failure::input(e)),
        },
        None => None,
    };
    let Some(scn) = scn else {
        if args.plot.is_some() {
            return Err(Failure::Input(
                "--plot needs --scenario (the ideal response)".into(),
            ));
        }
        // No scenario: noise and estimate errors only.
        let m = RunMetrics::compute(&log.record, &log.record);
        let text = if args.json {
            serde_json::json!({
                "samples": log.record.samples.len(),
                "has_truth": log.has_truth,
                "noise": m.noise,
                "estimate": m.estimate,
            })
            .to_string()
                + "\n"
        } else {
            format!(
                "{} samples from {}\n  noise    std {:.4} {:.4} {:.4} rad\n  estimate std {:.4} {:.4} {:.4} rad\n",
                log.record.samples.len(),
                args.file.display(),
                m.noise.std_rad[0],
                m.noise.std_rad[1],
                m.noise.std_rad[2],
                m.estimate.std_rad[0],
                m.estimate.std_rad[1],
                m.estimate.std_rad[2]
            )
        };
        return write_text(std::path::Path::new("-"), &text);
    };
    // The log does not carry the reference; the scenario does.
    let mut log = log;
    for smp in &mut log.record.samples {
        smp.reference_rad = scn.reference_at(smp.t_s);
    }
    // The ideal response is noise-free, hence the same for any seed.
    let ideal = match run(&tern_sim::ideal(&scn), scn.seed, false) {
        Ok(r) => r,
        Err(e) => return Err(Failure::input(e)),
    };
    if let Some(dir) = &args.plot {
        if let Err(e) = plot::run_figures(dir, &scn.name, &log.record, &ideal) {
            return Err(Failure::run(e));
        }
    }
    if let Some(f) = &log.flight {
        if !f.is_of(&scn.name) {
            eprintln!(
                "warning: the log is a flight of {}, scored here against {}",
                f.scenario, scn.name
            );
        }
    }
    // The seed the log was flown with, where it says (the scenario's otherwise).
    let seed = log.flight.as_ref().map_or(scn.seed, |f| f.seed);
    let (bound, each) = tern_sim::bound::crlb_per_sample(&scn).ok().unzip();
    let metrics =
        RunMetrics::compute(&log.record, &ideal).with_flight_bound(&log.record, each.as_ref());
    let summary = Summary::from_runs(&scn, seed, vec![metrics], bound);
    print_summary(&summary, args.json)
}

fn reference_report(args: &ReportArgs, t: &tern_sitl::flightlog::ReferenceTracking) -> Outcome {
    eprintln!(
        "note: {} has no plant samples (a ground station's recording?): the estimate against the reference",
        args.file.display()
    );
    let text = if args.json {
        serde_json::json!({ "reference_tracking": t }).to_string() + "\n"
    } else {
        let mut out = format!(
            "{} vehicle ATTITUDE messages, {} reference steps\n  estimate - reference, RMS [rad]: {:.4} {:.4} {:.4}\n",
            t.attitudes, t.steps, t.rms_rad[0], t.rms_rad[1], t.rms_rad[2]
        );
        for (axis, s) in &t.first_step {
            out += &format!(
                "  first step, {}: rise {} s, overshoot {:.1} %, settling {} s, steady-state error {:.2} deg\n",
                ["roll", "pitch", "yaw"][*axis],
                s.rise_time_s.map_or("-".into(), |v| format!("{v:.2}")),
                s.overshoot_pct,
                s.settling_time_s.map_or("-".into(), |v| format!("{v:.2}")),
                s.steady_state_error
            );
        }
        out
    };
    write_text(std::path::Path::new("-"), &text)
}

fn main() -> ExitCode {
    tern_sitl::init_logging();
    failure::exit(match Cli::parse().command {
        Command::Sim(args) => sim(args),
        Command::Sitl(args) => sitl(args),
        Command::Step(args) => step::main(args),
        Command::Compare(cmd) => compare::main(*cmd),
        Command::Fleet(a) => fleet(a),
        Command::Bound(args) => bound(args),
        Command::Report(args) => report(args),
        Command::Bench(args) => bench::main(args),
    })
}
