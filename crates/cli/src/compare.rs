//! `tern compare`: the comparison matrix, on all cores or as one shard of a batch job.

use crate::failure::{Failure, Outcome};
use crate::progress::Progress;
use crate::write_text;
use std::path::PathBuf;
use tern_autopilot::EstimatorKind;
use tern_control::ControllerKind;
use tern_sim::compare::{self, Matrix, ShardFile};
use tern_sim::{Overrides, Scenario};

/// `tern compare` and `tern compare merge`.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct CompareCmd {
    #[command(subcommand)]
    action: Option<Action>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(clap::Subcommand)]
enum Action {
    /// Join shard files (from `--shard K/N --out FILE`) and report the whole sweep.
    Merge(MergeArgs),
}

/// Where the report goes (shared by a full run and a merge).
#[derive(clap::Args, Clone)]
struct Outputs {
    /// Write the comparison as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write it as CSV to this file.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Write the Markdown table to this file (it also goes to stdout).
    #[arg(long)]
    md: Option<PathBuf>,
    /// Draw bar charts of the comparison (PNG and SVG) into this directory.
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(clap::Args)]
struct RunArgs {
    /// Scenario files (repeatable), e.g. sitl/scenarios/paper-1.toml.
    #[arg(long = "scenario")]
    scenarios: Vec<PathBuf>,
    /// Observers, comma separated: pf, raw, ekf, ekf_gated.
    #[arg(long, value_delimiter = ',', default_value = "pf,ekf,ekf_gated")]
    estimators: Vec<EstimatorKind>,
    /// Attitude laws, comma separated: fl_lqr, lqr_hover, pid.
    #[arg(long, value_delimiter = ',', default_value = "fl_lqr")]
    controllers: Vec<ControllerKind>,
    /// External sensor-noise families, comma separated: gaussian, student_t, uniform,
    /// outliers (20 % uniform on ±π); each keeps the scenario's variance.
    #[arg(long, value_delimiter = ',', default_value = "gaussian", value_parser = compare::parse_family)]
    noise: Vec<tern_model::NoiseFamily>,
    /// Seeds per cell.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    seeds: u32,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Sensor rate, Hz (overrides the scenarios').
    #[arg(long)]
    sensor_hz: Option<u32>,
    /// Sensor set, gyro or none (overrides the scenarios').
    #[arg(long, value_parser = tern_sitl::args::rate_sensor)]
    rates: Option<tern_model::RateSensor>,
    /// Particle count (overrides the scenarios').
    #[arg(long)]
    particles: Option<usize>,
    /// Match the observers' noise models (PF likelihood family, EKF variances) to each
    /// cell's noise.
    #[arg(long)]
    matched: bool,
    /// Fly only shard K of N (K from 0): the flights whose number is K mod N. Writes the
    /// raw results for `tern compare merge` (to --out, else stdout) instead of a report.
    #[arg(long, value_parser = compare::parse_shard)]
    shard: Option<[u32; 2]>,
    /// Shard output file (with --shard).
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress on stderr (a bar on a terminal, else a line every 30 s).
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    outputs: Outputs,
}

#[derive(clap::Args)]
struct MergeArgs {
    /// Shard files, or folders whose `shard-*.json` files are the shards (for a container
    /// with no shell to expand a glob).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    #[command(flatten)]
    outputs: Outputs,
}

/// Runs the command.
pub fn main(cmd: CompareCmd) -> Outcome {
    match cmd.action {
        Some(Action::Merge(m)) => merge(m),
        None => run(cmd.run),
    }
}

fn run(a: RunArgs) -> Outcome {
    if a.scenarios.is_empty() {
        return Err(Failure::Input("give at least one --scenario".into()));
    }
    if a.out.is_some() && a.shard.is_none() {
        return Err(Failure::Input(
            "--out is for shard results; use --json/--csv/--md for a report".into(),
        ));
    }
    let overrides = Overrides {
        sensor_hz: a.sensor_hz,
        rates: a.rates,
        particles: a.particles,
        ..Default::default()
    };
    let mut scenarios: Vec<Scenario> = Vec::new();
    for path in &a.scenarios {
        match Scenario::load_with(path, &overrides) {
            Ok(s) if scenarios.iter().any(|o| o.name == s.name) => {
                return Err(Failure::Input(format!(
                    "{}: scenario name {:?} given twice",
                    path.display(),
                    s.name
                )));
            }
            Ok(s) => scenarios.push(s),
            Err(e) => return Err(Failure::input(e)),
        }
    }
    let matrix = Matrix {
        scenarios: scenarios.iter().map(|s| s.name.clone()).collect(),
        noise: dedup(a.noise),
        estimators: dedup(a.estimators),
        controllers: dedup(a.controllers),
        seed: a.seed,
        seeds: a.seeds,
        matched: a.matched,
    };
    // Every cell must be a valid configuration before anything flies.
    for base in &scenarios {
        for cell in matrix.cells().iter().filter(|c| c.scenario == base.name) {
            if let Err(e) = compare::cell_scenario(base, cell, matrix.matched).validate() {
                return Err(Failure::Input(format!("cell {cell:?}: {e}")));
            }
        }
    }
    let shard = a.shard.unwrap_or([0, 1]);
    let flights = matrix.unit_count().div_ceil(u64::from(shard[1]));
    let bar = Progress::new(flights, "compare", "flights", a.quiet);
    let tick = || bar.inc();
    let result = compare::run_shard(&matrix, &scenarios, shard, &tick);
    bar.finish();
    let file = match result {
        Ok(f) => f,
        Err(e) => return Err(Failure::run(e)),
    };
    if a.shard.is_some() {
        let text = match serde_json::to_string(&file) {
            Ok(t) => t + "\n",
            Err(e) => return Err(Failure::run(e)),
        };
        return match &a.out {
            Some(p) => write_text(p, &text),
            None => write_text(&PathBuf::from("-"), &text),
        };
    }
    report(
        &file.matrix,
        &file.units,
        &file.bounds,
        &file.steps,
        &a.outputs,
    )
}

fn dedup<T: PartialEq>(v: Vec<T>) -> Vec<T> {
    let mut out: Vec<T> = Vec::new();
    for x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// The shard files named: each file as given, each folder's `shard-*.json` in name order.
fn shard_files(given: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for p in given {
        if !p.is_dir() {
            out.push(p.clone());
            continue;
        }
        let entries = std::fs::read_dir(p).map_err(|e| format!("{}: {e}", p.display()))?;
        let mut found: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| {
                f.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("shard-") && n.ends_with(".json"))
            })
            .collect();
        if found.is_empty() {
            return Err(format!("{}: no shard-*.json files", p.display()));
        }
        found.sort();
        out.extend(found);
    }
    Ok(out)
}

fn merge(m: MergeArgs) -> Outcome {
    let files = match shard_files(&m.files) {
        Ok(f) => f,
        Err(e) => return Err(Failure::input(e)),
    };
    let mut shards: Vec<ShardFile> = Vec::new();
    for p in &files {
        let text = match tern_sim::files::read_text(p) {
            Ok(t) => t,
            Err(e) => return Err(Failure::Input(format!("{}: {e}", p.display()))),
        };
        match serde_json::from_str(&text) {
            Ok(s) => shards.push(s),
            Err(e) => {
                return Err(Failure::Input(format!(
                    "{}: not a shard file: {e}",
                    p.display()
                )))
            }
        }
    }
    match compare::merge(&shards) {
        Ok(all) => report(&all.matrix, &all.units, &all.bounds, &all.steps, &m.outputs),
        Err(e) => Err(Failure::input(e)),
    }
}

fn report(
    matrix: &Matrix,
    units: &[compare::UnitResult],
    bounds: &[Option<[f64; 3]>],
    steps: &[Option<compare::StepFigures>],
    out: &Outputs,
) -> Outcome {
    let rows = compare::summarize(matrix, units, bounds, steps);
    let mut md = compare::markdown(matrix, &rows);
    if matrix.controllers.len() > 1 {
        md += "\nEach controller against its own noise-free flight and against the reference:\n\n";
        md += &compare::controller_markdown(&rows);
    }
    let mut writes = vec![(PathBuf::from("-"), md.clone())];
    // `--md -` is the table already on stdout.
    if let Some(p) = out.md.as_ref().filter(|p| p.as_os_str() != "-") {
        writes.push((p.clone(), md));
    }
    if let Some(p) = &out.csv {
        writes.push((p.clone(), compare::csv(&rows)));
    }
    if let Some(p) = &out.json {
        writes.push((p.clone(), compare::json(matrix, &rows).to_string() + "\n"));
    }
    for (p, text) in writes {
        write_text(&p, &text)?;
    }
    if let Some(dir) = &out.plot {
        if let Err(e) = crate::plot::comparison(dir, matrix, &rows) {
            return Err(Failure::run(e));
        }
    }
    Ok(())
}
