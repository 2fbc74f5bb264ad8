//! # tern: the command line for people
//!
//! - `tern sim` flies a scenario in one process (plant core + autopilot core in lockstep)
//!   and prints Tables 8.2-8.4 of the chapter with the paper's numbers beside Tern's;
//! - `tern sitl` flies it through the `tern-plant` and `tern-autopilot` daemons over
//!   MAVLink in lockstep, as a ground station would, and prints the same tables (with the
//!   same seed, the same numbers);
//! - `tern step` scripts attitude steps against any MAVLink vehicle.
//!
//! Exit codes: 0 success, 1 runtime failure (e.g. a CSV file that cannot be written, a
//! daemon that does not answer), 2 bad input (command line or scenario file; nothing is
//! printed on stdout then).

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{IsTerminal, Write};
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
    Step(tern_sitl::step::StepArgs),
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
}

fn progress(seeds: u32, name: &str) -> Option<ProgressBar> {
    (seeds > 1 && std::io::stderr().is_terminal()).then(|| {
        let b = ProgressBar::new(seeds as u64);
        b.set_style(
            ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} seeds, eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.set_message(name.to_string());
        b
    })
}

fn write_csv(path: &PathBuf, rec: &RunRecord) -> Result<(), String> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).map_err(|e| format!("cannot write {}: {e}", path.display()))?,
    );
    report::write_csv(rec, &mut f)
        .and_then(|_| f.flush())
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

fn print_summary(summary: &Summary, json: bool) -> ExitCode {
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
        return ExitCode::from(1);
    }
    ExitCode::SUCCESS
}

/// The scenario with its overrides, or exit code 2 (bad input) after printing why.
fn load(args: &ScenarioArgs) -> Result<tern_sim::Scenario, ExitCode> {
    args.load().map_err(|e| {
        eprintln!("error: {e}");
        ExitCode::from(2)
    })
}

fn sim(args: SimArgs) -> ExitCode {
    let scn = match load(&args.scenario) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let seed = args.scenario.seed_or(&scn);
    let bar = progress(args.seeds, &scn.name);
    let tick = || {
        if let Some(b) = &bar {
            b.inc(1);
        }
    };
    let summary = match monte_carlo(&scn, seed, args.seeds, &tick) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {}: {e}", args.scenario.scenario.display());
            return ExitCode::from(2);
        }
    };
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if let Some(path) = &args.csv {
        let written = run(&scn, seed, true)
            .map_err(|e| e.to_string())
            .and_then(|rec| write_csv(path, &rec));
        if let Err(e) = written {
            eprintln!("error: {e}");
            return ExitCode::from(1);
        }
    }
    print_summary(&summary, args.json)
}

fn sitl(args: SimArgs) -> ExitCode {
    let scn = match load(&args.scenario) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let seed = args.scenario.seed_or(&scn);
    let rt = match tern_sitl::runtime() {
        Ok(rt) => rt,
        Err(code) => return code,
    };
    let daemons = tern_sitl::orchestrate::Daemons::beside_current_exe();
    let bar = progress(args.seeds, &scn.name);
    let result: Result<Summary, String> = rt.block_on(async {
        let ideal = run(&tern_sim::ideal(&scn), seed, false).map_err(|e| e.to_string())?;
        let mut per_seed = Vec::new();
        for i in 0..args.seeds as u64 {
            // Ctrl-C drops the flight, and with it the daemons (killed on drop).
            let flight = tokio::select! {
                f = tern_sitl::orchestrate::fly(&daemons, &args.scenario, &scn, seed + i) => f?,
                _ = tern_sitl::autopilot::shutdown_signal() => return Err("interrupted".to_string()),
            };
            tracing::info!(wall_s = flight.wall_s, retries = flight.retries, "SITL flight done");
            if i == 0 {
                if let Some(path) = &args.csv {
                    write_csv(path, &flight.record)?;
                }
            }
            per_seed.push(RunMetrics::compute(&flight.record, &ideal));
            if let Some(b) = &bar {
                b.inc(1);
            }
        }
        Ok(Summary::from_runs(&scn, seed, per_seed))
    });
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    match result {
        Ok(s) => print_summary(&s, args.json),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn main() -> ExitCode {
    tern_sitl::init_logging();
    match Cli::parse().command {
        Command::Sim(args) => sim(args),
        Command::Sitl(args) => sitl(args),
        Command::Step(args) => tern_sitl::step::main(args),
    }
}
