//! # tern: the command line for people
//!
//! `tern sim` flies a scenario in one process (plant core + autopilot core in lockstep)
//! and prints Tables 8.2-8.4 of the chapter with the paper's numbers beside Tern's.
//! Exit codes: 0 success, 1 runtime failure (e.g. a CSV file that cannot be written),
//! 2 bad input (command line or scenario file; nothing is printed on stdout then).

use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use tern_autopilot::EstimatorKind;
use tern_sim::{monte_carlo, report, run, Scenario, ScenarioError};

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
}

#[derive(Clone, Copy, ValueEnum)]
enum Estimator {
    /// Particle filter (the chapter's observer).
    Pf,
    /// Raw measurement, predicted between samples (no filter).
    Raw,
}

#[derive(clap::Args)]
struct SimArgs {
    /// Scenario file (TOML), e.g. sitl/scenarios/paper-1.toml.
    #[arg(long)]
    scenario: PathBuf,
    /// First seed (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Number of seeds: runs seed..seed+N-1 and reports the mean.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    seeds: u32,
    /// Sensor rate, Hz (overrides the scenario's).
    #[arg(long)]
    sensor_hz: Option<u32>,
    /// Observer (overrides the scenario's).
    #[arg(long, value_enum)]
    estimator: Option<Estimator>,
    /// Particle count (overrides the scenario's).
    #[arg(long)]
    particles: Option<usize>,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
    /// Write the first seed's time series (every control step) to this CSV file.
    #[arg(long)]
    csv: Option<PathBuf>,
}

fn load(args: &SimArgs) -> Result<Scenario, ScenarioError> {
    let mut scn = Scenario::load(&args.scenario)?;
    if let Some(hz) = args.sensor_hz {
        scn.sensor_hz = hz;
    }
    if let Some(e) = args.estimator {
        scn.autopilot.estimator = match e {
            Estimator::Pf => EstimatorKind::Pf,
            Estimator::Raw => EstimatorKind::Raw,
        };
    }
    if let Some(n) = args.particles {
        scn.autopilot.pf.particles = n;
    }
    scn.validate().map_err(|e| ScenarioError {
        file: args.scenario.display().to_string(),
        field: Some(e.field),
        message: format!("{} (after command-line overrides)", e.message),
    })?;
    Ok(scn)
}

fn sim(args: SimArgs) -> ExitCode {
    let scn = match load(&args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let seed = args.seed.unwrap_or(scn.seed);
    let bar = (args.seeds > 1 && std::io::stderr().is_terminal()).then(|| {
        let b = ProgressBar::new(args.seeds as u64);
        b.set_style(
            ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} seeds, eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.set_message(scn.name.clone());
        b
    });
    let tick = || {
        if let Some(b) = &bar {
            b.inc(1);
        }
    };
    let summary = match monte_carlo(&scn, seed, args.seeds, &tick) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {}: {e}", args.scenario.display());
            return ExitCode::from(2);
        }
    };
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if let Some(path) = &args.csv {
        let written = run(&scn, seed, true)
            .map_err(|e| e.to_string())
            .and_then(|rec| {
                let mut f = std::io::BufWriter::new(
                    std::fs::File::create(path).map_err(|e| e.to_string())?,
                );
                report::write_csv(&rec, &mut f)
                    .and_then(|_| f.flush())
                    .map_err(|e| e.to_string())
            });
        if let Err(e) = written {
            eprintln!("error: cannot write {}: {e}", path.display());
            return ExitCode::from(1);
        }
    }
    let text = if args.json {
        report::summary_json(&summary).to_string() + "\n"
    } else {
        report::tables(&summary)
    };
    let mut out = std::io::stdout().lock();
    if out
        .write_all(text.as_bytes())
        .and_then(|_| out.flush())
        .is_err()
    {
        return ExitCode::from(1);
    }
    ExitCode::SUCCESS
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    match Cli::parse().command {
        Command::Sim(args) => sim(args),
    }
}
