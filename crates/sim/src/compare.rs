//! The comparison matrix behind `tern compare`: estimators × controllers × noise families
//! × scenarios over N seeds, split into shards for batch engines and merged back.
//!
//! A *unit* is one flight: one cell of the matrix and one seed. Units are numbered in a
//! fixed order (scenario, noise, estimator, controller, seed), and shard `K/N` flies the
//! units whose number is `K mod N`, so any batch engine that hands out indices (a
//! Kubernetes Indexed Job's `JOB_COMPLETION_INDEX`, a Slurm array's task id) can split a
//! sweep without coordination; [`merge`] checks that every unit came back exactly once.

use crate::metrics::RunMetrics;
use crate::run::{ideal, run};
use crate::Scenario;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use tern_autopilot::EstimatorKind;
use tern_control::ControllerKind;
use tern_model::{FieldError, NoiseFamily, UnknownName};

/// Version of the shard file format.
pub const SHARD_VERSION: u32 = 1;

/// What to fly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Matrix {
    /// Scenario names (as in their files), in order.
    pub scenarios: Vec<String>,
    /// External sensor-noise families (same variance as the scenario's).
    pub noise: Vec<NoiseFamily>,
    /// Observers.
    pub estimators: Vec<EstimatorKind>,
    /// Attitude laws.
    pub controllers: Vec<ControllerKind>,
    /// First seed.
    pub seed: u64,
    /// Seeds per cell.
    pub seeds: u32,
    /// Whether the observers' noise models are matched to each cell's noise.
    pub matched: bool,
}

/// One cell of the matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Scenario name.
    pub scenario: String,
    /// Noise family.
    pub noise: NoiseFamily,
    /// Observer.
    pub estimator: EstimatorKind,
    /// Attitude law.
    pub controller: ControllerKind,
}

/// One flight's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnitResult {
    /// Its number in the matrix's order.
    pub index: u64,
    /// Its cell.
    pub cell: Cell,
    /// Its seed.
    pub seed: u64,
    /// What it measured.
    pub metrics: RunMetrics,
    /// RMS of `x − x_own` per axis, `x_own` the same controller's noise-free flight
    /// ([`crate::noise_free`]): the controller's sensitivity to the noise, rad.
    #[serde(default)]
    pub own_rms_rad: [f64; 3],
    /// RMS of `x − x_ref` per axis over the flight, rad.
    #[serde(default)]
    pub reference_rms_rad: [f64; 3],
    /// Whether the controller flew on the torque-bias companion from the first sample
    /// (`[autopilot.torque_bias] leads` in its scenario), not on the cell's observer.
    #[serde(default)]
    pub companion_leads: bool,
}

/// A controller's noise-free response to a scenario's first reference step, per axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepFigures {
    /// Largest excursion past the target, % of the step.
    pub overshoot_pct: [f64; 3],
    /// Time to stay within 2 % of the step (at least 0.5°) of the target, s (`None`: not
    /// within the run, or no step on that axis).
    pub settling_time_s: [Option<f64>; 3],
}

/// What a shard writes and [`merge`] reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardFile {
    /// [`SHARD_VERSION`].
    pub version: u32,
    /// The whole sweep this shard belongs to.
    pub matrix: Matrix,
    /// `[K, N]`: this is shard K of N (K from 0).
    pub shard: [u32; 2],
    /// Its flights.
    pub units: Vec<UnitResult>,
    /// The Cramér-Rao bound on the RMS estimate error per axis of each cell, in the
    /// matrix's order (`None` where it cannot be computed); the same in every shard.
    #[serde(default)]
    pub bounds: Vec<Option<[f64; 3]>>,
    /// Each cell's controller's noise-free step figures, in the matrix's order.
    #[serde(default)]
    pub steps: Vec<Option<StepFigures>>,
}

/// A mean over seeds with its 95 % confidence interval (Student t).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Mean.
    pub mean: f64,
    /// Half width of the 95 % interval (0 for one seed).
    pub half_width: f64,
}

/// One cell's summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellSummary {
    /// The cell.
    pub cell: Cell,
    /// Whether its flights flew on the torque-bias companion from the first sample, not on
    /// the cell's observer ([`UnitResult::companion_leads`]).
    pub companion_leads: bool,
    /// Seeds flown.
    pub seeds: u32,
    /// RMS estimate error over the three axes, rad.
    pub estimate_rms_rad: Interval,
    /// RMS tracking error (against the designed, noise-free FL+LQR response) over the
    /// three axes, rad.
    pub tracking_rms_rad: Interval,
    /// Mean RMS estimate error per axis (roll, pitch, yaw), rad.
    pub estimate_rms_axes_rad: [f64; 3],
    /// Mean RMS tracking error per axis, rad.
    pub tracking_rms_axes_rad: [f64; 3],
    /// The Cramér-Rao bound on the RMS estimate error over the three axes, rad: pooled over
    /// the cell's flights, each over its own scored samples (a flight whose observer
    /// started later is held to the bound from there), where every flight carries it.
    pub bound_rms_rad: Option<f64>,
    /// The RMS estimate error over the three axes pooled over seeds (square root of the
    /// mean square), over the bound: 1 is as good as any observer can be.
    pub efficiency: Option<f64>,
    /// RMS over the three axes of `x − x_own` (the controller's own noise-free flight),
    /// rad: its sensitivity to the noise.
    pub own_rms_rad: Interval,
    /// RMS over the three axes of `x − x_ref`, rad.
    pub reference_rms_rad: Interval,
    /// The controller's noise-free step figures.
    pub step: Option<StepFigures>,
}

impl Matrix {
    /// Every cell, in the matrix's order.
    pub fn cells(&self) -> Vec<Cell> {
        let mut out = Vec::new();
        for s in &self.scenarios {
            for &noise in &self.noise {
                for &estimator in &self.estimators {
                    for &controller in &self.controllers {
                        out.push(Cell {
                            scenario: s.clone(),
                            noise,
                            estimator,
                            controller,
                        });
                    }
                }
            }
        }
        out
    }

    /// Number of flights in the whole sweep.
    pub fn unit_count(&self) -> u64 {
        self.cells().len() as u64 * u64::from(self.seeds)
    }
}

/// A `--shard K/N` refused: what was given, and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("shard {given:?}: {why}")]
pub struct BadShard {
    /// As given.
    pub given: String,
    /// What is wrong.
    pub why: &'static str,
}

/// Parses `K/N` (K from 0, K < N).
pub fn parse_shard(s: &str) -> Result<[u32; 2], BadShard> {
    let bad = |why| BadShard {
        given: s.to_string(),
        why,
    };
    let (k, n) = s
        .split_once('/')
        .ok_or_else(|| bad("expected K/N, e.g. 0/4"))?;
    let k: u32 = k.trim().parse().map_err(|_| bad("K is not a number"))?;
    let n: u32 = n.trim().parse().map_err(|_| bad("N is not a number"))?;
    if n == 0 || k >= n {
        return Err(bad("need 0 <= K < N"));
    }
    Ok([k, n])
}

/// The scenario of one cell: the noise family swapped in, the observer and the law set,
/// and the observers matched to the noise if the matrix says so.
pub fn cell_scenario(base: &Scenario, cell: &Cell, matched: bool) -> Scenario {
    let mut s = base.with_noise_family(cell.noise);
    s.autopilot.estimator = cell.estimator;
    s.autopilot.controller = cell.controller;
    if matched {
        s.match_observers_to_noise();
    }
    s
}

/// Flies shard `shard` of `matrix` (`scenarios[i]` is the loaded scenario named
/// `matrix.scenarios[i]`), in parallel on all cores; `tick` is called once per flight.
pub fn run_shard(
    matrix: &Matrix,
    scenarios: &[Scenario],
    shard: [u32; 2],
    tick: &(dyn Fn() + Sync),
) -> Result<ShardFile, FieldError> {
    let cells = matrix.cells();
    let [k, n] = shard;
    let mut todo = Vec::new();
    for (ci, cell) in cells.iter().enumerate() {
        for j in 0..u64::from(matrix.seeds) {
            let index = ci as u64 * u64::from(matrix.seeds) + j;
            if index % u64::from(n) == u64::from(k) {
                todo.push((index, cell, matrix.seed + j));
            }
        }
    }
    let base = |name: &str| {
        scenarios
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| FieldError::new("scenarios", format!("no scenario named {name}")))
    };
    // The ideal response depends on the scenario only (noise-free, FL+LQR, no filter).
    let ideals = scenarios
        .iter()
        .map(|s| run(&ideal(s), matrix.seed, false).map(|r| (s.name.clone(), r)))
        .collect::<Result<Vec<_>, _>>()?;
    let per_cell_bounds = cells
        .iter()
        .map(|cell| {
            let scn = cell_scenario(base(&cell.scenario)?, cell, matrix.matched);
            Ok(crate::bound::crlb_per_sample(&scn).ok())
        })
        .collect::<Result<Vec<_>, FieldError>>()?;
    let bounds: Vec<Option<[f64; 3]>> = per_cell_bounds
        .iter()
        .map(|b| b.as_ref().map(|(b, _)| b.rms_rad))
        .collect();
    // Each cell's controller's own noise-free flight (its noise sensitivity's reference).
    let own = cells
        .iter()
        .map(|cell| {
            let scn = cell_scenario(base(&cell.scenario)?, cell, matrix.matched);
            let rec = run(&crate::run::noise_free(&scn), matrix.seed, false)?;
            Ok((step_figures(&scn, &rec), rec))
        })
        .collect::<Result<Vec<_>, FieldError>>()?;
    let seeds = u64::from(matrix.seeds.max(1));
    let units = todo
        .par_iter()
        .map(|(index, cell, seed)| {
            let scn = cell_scenario(base(&cell.scenario)?, cell, matrix.matched);
            let rec = run(&scn, *seed, false)?;
            let ideal = &ideals
                .iter()
                .find(|(name, _)| *name == cell.scenario)
                .ok_or_else(|| FieldError::new("scenarios", "no ideal run"))?
                .1;
            let own_rec = &own[(*index / seeds) as usize].1;
            let each = per_cell_bounds[(*index / seeds) as usize]
                .as_ref()
                .map(|(_, e)| e);
            tick();
            Ok(UnitResult {
                index: *index,
                cell: (*cell).clone(),
                seed: *seed,
                metrics: RunMetrics::compute(&rec, ideal).with_flight_bound(&rec, each),
                own_rms_rad: RunMetrics::compute(&rec, own_rec).tracking.rms_rad,
                reference_rms_rad: reference_rms(&rec),
                companion_leads: scn.autopilot.torque_bias.leads,
            })
        })
        .collect::<Result<Vec<_>, FieldError>>()?;
    let steps = own.into_iter().map(|(s, _)| s).collect();
    Ok(ShardFile {
        version: SHARD_VERSION,
        matrix: matrix.clone(),
        shard,
        units,
        bounds,
        steps,
    })
}

/// RMS of `x − x_ref` per axis over a run's samples, rad.
fn reference_rms(rec: &crate::RunRecord) -> [f64; 3] {
    let n = rec.samples.len().max(1) as f64;
    std::array::from_fn(|k| {
        let ss: f64 = rec
            .samples
            .iter()
            .map(|s| tern_model::wrap_pi(s.truth.euler_rad[k] - s.reference_rad[k]).powi(2))
            .sum();
        (ss / n).sqrt()
    })
}

/// Overshoot and 2 % settling time of a noise-free flight's response to the scenario's
/// first reference step, per axis (the response from the step's time to the next step or
/// the end).
fn step_figures(scn: &Scenario, rec: &crate::RunRecord) -> Option<StepFigures> {
    let first = scn.reference.first()?;
    let until = scn.reference.get(1).map_or(f64::INFINITY, |r| r.t_s);
    let mut overshoot_pct = [0.0; 3];
    let mut settling_time_s = [None; 3];
    for k in 0..3 {
        let y0 = if first.t_s <= 0.0 {
            scn.initial.euler_rad[k]
        } else {
            0.0
        };
        let samples: Vec<(f64, f64)> = rec
            .samples
            .iter()
            .filter(|s| s.t_s >= first.t_s && s.t_s < until)
            .map(|s| (s.t_s - first.t_s, s.truth.euler_rad[k]))
            .collect();
        if let Some(info) =
            crate::stepinfo::step_info(&samples, y0, first.euler_rad[k], 0.02, 0.5f64.to_radians())
        {
            overshoot_pct[k] = info.overshoot_pct;
            settling_time_s[k] = info.settling_time_s;
        }
    }
    Some(StepFigures {
        overshoot_pct,
        settling_time_s,
    })
}

/// Why shards do not make one sweep ([`merge`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MergeError {
    /// Nothing to merge.
    #[error("no shard files")]
    NoShards,
    /// A shard written by another version of the format.
    #[error("shard {}/{}: format version {version} (this tern reads {SHARD_VERSION})", shard[0], shard[1])]
    Version {
        /// Its `K/N`.
        shard: [u32; 2],
        /// Its format version.
        version: u32,
    },
    /// A shard of another sweep.
    #[error("shard {}/{} belongs to another sweep (its matrix differs)", shard[0], shard[1])]
    OtherSweep {
        /// Its `K/N`.
        shard: [u32; 2],
    },
    /// A unit index beyond the sweep.
    #[error("unit {unit} is outside the sweep")]
    Outside {
        /// The unit's index.
        unit: u64,
    },
    /// A unit given twice.
    #[error("unit {unit} appears twice (a shard given twice?)")]
    Twice {
        /// The unit's index.
        unit: u64,
    },
    /// Flights of the sweep that no shard holds.
    #[error("{}", missing_text(*total, absent, shards))]
    Missing {
        /// Flights in the sweep.
        total: u64,
        /// The flights missing, by index.
        absent: Vec<usize>,
        /// The shards (`K/N`) that sent nothing.
        shards: Vec<String>,
    },
}

/// What [`MergeError::Missing`] says: how many, the first few, and which shards to fly.
fn missing_text(total: u64, absent: &[usize], shards: &[String]) -> String {
    let first_few: Vec<String> = absent.iter().take(5).map(|i| i.to_string()).collect();
    format!(
        "{} of {total} flights missing (flights {}{}): shard{} {} absent; fly {} and merge again",
        absent.len(),
        first_few.join(", "),
        if absent.len() > 5 { ", ..." } else { "" },
        if shards.len() == 1 { "" } else { "s" },
        if shards.is_empty() {
            "none".to_string()
        } else {
            shards.join(", ")
        },
        if shards.len() == 1 { "it" } else { "them" },
    )
}

/// Joins shards of one sweep: they must share the matrix, and together hold every unit
/// exactly once.
pub fn merge(shards: &[ShardFile]) -> Result<Merged, MergeError> {
    let first = shards.first().ok_or(MergeError::NoShards)?;
    for s in shards {
        if s.version != SHARD_VERSION {
            return Err(MergeError::Version {
                shard: s.shard,
                version: s.version,
            });
        }
        if s.matrix != first.matrix {
            return Err(MergeError::OtherSweep { shard: s.shard });
        }
    }
    let total = first.matrix.unit_count();
    let mut seen = vec![false; total as usize];
    let mut units = Vec::with_capacity(total as usize);
    for s in shards {
        for u in &s.units {
            let slot = seen
                .get_mut(u.index as usize)
                .ok_or(MergeError::Outside { unit: u.index })?;
            if *slot {
                return Err(MergeError::Twice { unit: u.index });
            }
            *slot = true;
            units.push(u.clone());
        }
    }
    let absent: Vec<usize> = (0..seen.len()).filter(|&i| !seen[i]).collect();
    if !absent.is_empty() {
        // Which shards of the sweep sent nothing (each flight belongs to shard index mod N).
        let n = first.shard[1].max(1);
        let missing: Vec<String> = (0..n)
            .filter(|k| !shards.iter().any(|s| s.shard == [*k, n]))
            .map(|k| format!("{k}/{n}"))
            .collect();
        return Err(MergeError::Missing {
            total,
            absent,
            shards: missing,
        });
    }
    units.sort_by_key(|u| u.index);
    Ok(Merged {
        matrix: first.matrix.clone(),
        units,
        bounds: first.bounds.clone(),
        steps: first.steps.clone(),
    })
}

/// A whole sweep, joined from its shards.
#[derive(Debug, Clone, PartialEq)]
pub struct Merged {
    /// The matrix.
    pub matrix: Matrix,
    /// Every flight, in the matrix's order.
    pub units: Vec<UnitResult>,
    /// Each cell's bound ([`ShardFile::bounds`]).
    pub bounds: Vec<Option<[f64; 3]>>,
    /// Each cell's step figures ([`ShardFile::steps`]).
    pub steps: Vec<Option<StepFigures>>,
}

/// The 97.5 % point of Student's t with `dof` degrees of freedom.
pub fn t975(dof: u32) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match dof {
        0 => f64::INFINITY,
        1..=30 => T[dof as usize - 1],
        // Cornish-Fisher to second order: within 1e-3 beyond 30.
        d => {
            let z = 1.959964;
            let d = f64::from(d);
            z + (z * z * z + z) / (4.0 * d)
                + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * d * d)
        }
    }
}

/// Mean and 95 % half width of `v`.
pub fn interval(v: &[f64]) -> Interval {
    let n = v.len();
    if n == 0 {
        return Interval {
            mean: f64::NAN,
            half_width: f64::NAN,
        };
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return Interval {
            mean,
            half_width: 0.0,
        };
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    Interval {
        mean,
        half_width: t975(n as u32 - 1) * (var / n as f64).sqrt(),
    }
}

fn pooled(rms: [f64; 3]) -> f64 {
    (rms.iter().map(|r| r * r).sum::<f64>() / 3.0).sqrt()
}

/// One summary per cell, in the matrix's order; `bounds` and `steps` per cell as in
/// [`ShardFile::bounds`] and [`ShardFile::steps`] (missing ones give none).
pub fn summarize(
    matrix: &Matrix,
    units: &[UnitResult],
    bounds: &[Option<[f64; 3]>],
    steps: &[Option<StepFigures>],
) -> Vec<CellSummary> {
    // A unit's number says its cell (`cell × seeds + seed offset`): one pass, not one
    // scan per cell; units whose recorded cell disagrees with their number are left out.
    let cells = matrix.cells();
    let seeds = u64::from(matrix.seeds.max(1));
    let mut by_cell: Vec<Vec<&UnitResult>> = vec![Vec::new(); cells.len()];
    for u in units {
        let k = (u.index / seeds) as usize;
        if cells.get(k) == Some(&u.cell) {
            by_cell[k].push(u);
        }
    }
    cells
        .into_iter()
        .zip(by_cell)
        .enumerate()
        .map(|(ci, (cell, mine))| {
            let est: Vec<f64> = mine
                .iter()
                .map(|u| pooled(u.metrics.estimate.rms_rad))
                .collect();
            let trk: Vec<f64> = mine
                .iter()
                .map(|u| pooled(u.metrics.tracking.rms_rad))
                .collect();
            let axes = |f: fn(&RunMetrics) -> [f64; 3]| -> [f64; 3] {
                let n = mine.len().max(1) as f64;
                std::array::from_fn(|i| mine.iter().map(|u| f(&u.metrics)[i]).sum::<f64>() / n)
            };
            // Each flight against the bound over its own scored samples, where every
            // flight carries it; else the scenario's.
            let flight_bounds: Option<Vec<[f64; 3]>> =
                mine.iter().map(|u| u.metrics.bound_mse_rad2).collect();
            let bound_rms_rad = match flight_bounds.filter(|b| !b.is_empty()) {
                Some(b) => Some(
                    (b.iter().map(|m| m.iter().sum::<f64>() / 3.0).sum::<f64>() / b.len() as f64)
                        .sqrt(),
                ),
                None => bounds.get(ci).copied().flatten().map(pooled),
            };
            let mse: Vec<f64> = est.iter().map(|r| r * r).collect();
            let efficiency = bound_rms_rad
                .filter(|b| *b > 0.0 && !mse.is_empty())
                .map(|b| (mse.iter().sum::<f64>() / mse.len() as f64).sqrt() / b);
            let own: Vec<f64> = mine.iter().map(|u| pooled(u.own_rms_rad)).collect();
            let reference: Vec<f64> = mine.iter().map(|u| pooled(u.reference_rms_rad)).collect();
            CellSummary {
                companion_leads: mine.iter().any(|u| u.companion_leads),
                seeds: mine.len() as u32,
                bound_rms_rad,
                efficiency,
                own_rms_rad: interval(&own),
                reference_rms_rad: interval(&reference),
                step: steps.get(ci).copied().flatten(),
                estimate_rms_rad: interval(&est),
                tracking_rms_rad: interval(&trk),
                estimate_rms_axes_rad: axes(|m| m.estimate.rms_rad),
                tracking_rms_axes_rad: axes(|m| m.tracking.rms_rad),
                cell,
            }
        })
        .collect()
}

fn family_name(f: NoiseFamily) -> &'static str {
    match f {
        NoiseFamily::Gaussian => "gaussian",
        NoiseFamily::StudentT => "student_t",
        NoiseFamily::Uniform => "uniform",
        NoiseFamily::Outliers => "outliers",
    }
}

/// Parses a noise-family name as the scenario files spell it.
pub fn parse_family(s: &str) -> Result<NoiseFamily, UnknownName> {
    match s {
        "gaussian" => Ok(NoiseFamily::Gaussian),
        "student_t" | "student-t" => Ok(NoiseFamily::StudentT),
        "uniform" => Ok(NoiseFamily::Uniform),
        "outliers" => Ok(NoiseFamily::Outliers),
        _ => Err(UnknownName::new(
            "noise family",
            s,
            "gaussian, student_t, uniform, outliers",
        )),
    }
}

/// An interval in rad as Markdown shows it: mean ± 95 % half width, mrad.
fn mrad(i: &Interval) -> String {
    format!("{:.2} ± {:.2}", i.mean * 1e3, i.half_width * 1e3)
}

/// The comparison as a Markdown table (mean ± 95 % half width, mrad).
pub fn markdown(matrix: &Matrix, rows: &[CellSummary]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "RMS error over roll, pitch and yaw, mrad: mean ± 95 % interval over {} seeds ({}..{}){}.\n",
        matrix.seeds,
        matrix.seed,
        matrix.seed + u64::from(matrix.seeds) - 1,
        if matrix.matched {
            "; observers matched to the noise"
        } else {
            ""
        }
    );
    let _ = writeln!(
        out,
        "| scenario | noise | estimator | controller | estimate error | bound | estimate / bound | tracking error |"
    );
    let _ = writeln!(out, "| --- | --- | --- | --- | ---: | ---: | ---: | ---: |");
    for r in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            r.cell.scenario,
            family_name(r.cell.noise),
            estimator_label(r),
            r.cell.controller.as_str(),
            mrad(&r.estimate_rms_rad),
            r.bound_rms_rad
                .map_or("-".into(), |b| format!("{:.2}", b * 1e3)),
            r.efficiency.map_or("-".into(), |e| format!("{e:.2}")),
            mrad(&r.tracking_rms_rad)
        );
    }
    out
}

/// The controllers' own figures as a Markdown table (mrad, %, s): each controller's noise
/// sensitivity against its own noise-free flight, its error against the reference, and its
/// noise-free step response.
pub fn controller_markdown(rows: &[CellSummary]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| scenario | noise | estimator | controller | noise sensitivity `x − x_own` | error `x − x_ref` | overshoot % (φ/θ/ψ) | 2 % settling s (φ/θ/ψ) |"
    );
    let _ = writeln!(out, "| --- | --- | --- | --- | ---: | ---: | ---: | ---: |");
    let settle = |v: Option<f64>| v.map_or("-".to_string(), |t| format!("{t:.2}"));
    for r in rows {
        let (os, st) = match r.step {
            Some(s) => (
                s.overshoot_pct.map(|v| format!("{v:.1}")).join(" / "),
                s.settling_time_s.map(settle).join(" / "),
            ),
            None => ("-".into(), "-".into()),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {os} | {st} |",
            r.cell.scenario,
            family_name(r.cell.noise),
            estimator_label(r),
            r.cell.controller.as_str(),
            mrad(&r.own_rms_rad),
            mrad(&r.reference_rms_rad),
        );
    }
    out
}

/// A cell's observer as the tables name it: where the controller flew on the torque-bias
/// companion from the first sample, that is said.
pub fn estimator_label(r: &CellSummary) -> String {
    if r.companion_leads {
        format!("{} (companion leads)", r.cell.estimator.as_str())
    } else {
        r.cell.estimator.as_str().to_string()
    }
}

/// The comparison as CSV (rad), one row per cell.
pub fn csv(rows: &[CellSummary]) -> String {
    let mut out = String::from(
        "scenario,noise,estimator,controller,seeds,estimate_rms_rad,estimate_ci95_rad,tracking_rms_rad,tracking_ci95_rad,estimate_rms_roll_rad,estimate_rms_pitch_rad,estimate_rms_yaw_rad,tracking_rms_roll_rad,tracking_rms_pitch_rad,tracking_rms_yaw_rad,bound_rms_rad,efficiency,companion_leads\n",
    );
    for r in rows {
        let e = r.estimate_rms_axes_rad;
        let t = r.tracking_rms_axes_rad;
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.cell.scenario,
            family_name(r.cell.noise),
            r.cell.estimator.as_str(),
            r.cell.controller.as_str(),
            r.seeds,
            r.estimate_rms_rad.mean,
            r.estimate_rms_rad.half_width,
            r.tracking_rms_rad.mean,
            r.tracking_rms_rad.half_width,
            e[0],
            e[1],
            e[2],
            t[0],
            t[1],
            t[2],
            r.bound_rms_rad.map_or(String::new(), |b| b.to_string()),
            r.efficiency.map_or(String::new(), |e| e.to_string()),
            r.companion_leads
        );
    }
    out
}

/// The comparison as one JSON document.
pub fn json(matrix: &Matrix, rows: &[CellSummary]) -> serde_json::Value {
    serde_json::json!({ "matrix": matrix, "cells": rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix() -> Matrix {
        Matrix {
            scenarios: vec!["a".into(), "b".into()],
            noise: vec![NoiseFamily::Gaussian, NoiseFamily::Outliers],
            estimators: vec![EstimatorKind::Pf, EstimatorKind::Ekf],
            controllers: vec![ControllerKind::FlLqr],
            seed: 3,
            seeds: 5,
            matched: false,
        }
    }

    fn fake_shard(m: &Matrix, k: u32, n: u32) -> ShardFile {
        let mut units = Vec::new();
        for (ci, cell) in m.cells().iter().enumerate() {
            for j in 0..u64::from(m.seeds) {
                let index = ci as u64 * u64::from(m.seeds) + j;
                if index % u64::from(n) == u64::from(k) {
                    units.push(UnitResult {
                        index,
                        cell: cell.clone(),
                        seed: m.seed + j,
                        metrics: RunMetrics::default(),
                        own_rms_rad: [0.0; 3],
                        reference_rms_rad: [0.0; 3],
                        companion_leads: false,
                    });
                }
            }
        }
        ShardFile {
            version: SHARD_VERSION,
            matrix: m.clone(),
            shard: [k, n],
            units,
            bounds: vec![None; m.cells().len()],
            steps: vec![None; m.cells().len()],
        }
    }

    #[test]
    fn shards_partition_the_sweep_and_merge_checks_it() {
        let m = matrix();
        assert_eq!(m.unit_count(), 2 * 2 * 2 * 5);
        let shards: Vec<ShardFile> = (0..3).map(|k| fake_shard(&m, k, 3)).collect();
        let merged = merge(&shards).unwrap();
        assert_eq!(merged.matrix, m);
        let units = merged.units;
        assert_eq!(units.len() as u64, m.unit_count());
        assert!(units.windows(2).all(|w| w[0].index + 1 == w[1].index));
        // A missing shard, a duplicated one, another sweep's: refused, with the reason.
        // 40 flights over 3 shards: shard 2/3 holds flights 2, 5, 8, ... (13 of them).
        let e = merge(&shards[..2]).unwrap_err();
        assert!(
            matches!(&e, MergeError::Missing { total: 40, absent, shards }
                if absent.len() == 13 && absent[..3] == [2, 5, 8] && shards == &["2/3"]),
            "{e:?}"
        );
        let e = e.to_string();
        assert!(e.contains("13 of 40 flights missing"), "{e}");
        assert!(e.contains("flights 2, 5, 8, 11, 14, ..."), "{e}");
        assert!(e.contains("shard 2/3 absent; fly it"), "{e}");
        let e = merge(&shards[..1]).unwrap_err().to_string();
        assert!(e.contains("shards 1/3, 2/3 absent; fly them"), "{e}");
        let mut dup = shards.clone();
        dup.push(shards[1].clone());
        assert!(matches!(merge(&dup), Err(MergeError::Twice { .. })));
        let mut other = shards.clone();
        other[2].matrix.seeds = 6;
        assert_eq!(
            merge(&other).unwrap_err(),
            MergeError::OtherSweep { shard: [2, 3] }
        );
        assert_eq!(merge(&[]).unwrap_err(), MergeError::NoShards);
    }

    #[test]
    fn each_cell_is_summarised_from_its_own_flights() {
        let m = matrix();
        let mut shard = fake_shard(&m, 0, 1);
        for u in &mut shard.units {
            // Cell c, seed j: an estimate error of c + j/10 on every axis.
            let (c, j) = (u.index / 5, u.index % 5);
            u.metrics.estimate.rms_rad = [c as f64 + j as f64 / 10.0; 3];
        }
        // In any order.
        shard.units.reverse();
        // A bound of 0.5 rad on every axis of the first cell, none for the others.
        let mut bounds = vec![None; m.cells().len()];
        bounds[0] = Some([0.5; 3]);
        let rows = summarize(&m, &shard.units, &bounds, &shard.steps);
        assert_eq!(rows.len(), m.cells().len());
        for (c, r) in rows.iter().enumerate() {
            assert_eq!(r.cell, m.cells()[c]);
            assert_eq!(r.seeds, 5);
            assert!(
                (r.estimate_rms_rad.mean - (c as f64 + 0.2)).abs() < 1e-12,
                "{r:?}"
            );
            assert_eq!(r.efficiency.is_some(), c == 0);
        }
        // Pooled over seeds: sqrt(mean of 0, 0.01, 0.04, 0.09, 0.16) / 0.5.
        let want = (0.3f64 / 5.0).sqrt() / 0.5;
        assert!((rows[0].efficiency.unwrap() - want).abs() < 1e-12);
    }

    /// Where every flight of a cell carries the bound over its own scored samples, the
    /// cell's bound is their pooled mean, not the scenario's.
    #[test]
    fn a_cell_s_bound_pools_each_flight_s_own() {
        let m = matrix();
        let mut shard = fake_shard(&m, 0, 1);
        for u in &mut shard.units {
            u.metrics.estimate.rms_rad = [0.3; 3];
            // Seed j's flight: a bound MSE of (j + 1)/100 on every axis.
            u.metrics.bound_mse_rad2 = Some([(u.index % 5 + 1) as f64 / 100.0; 3]);
        }
        let bounds = vec![Some([0.5; 3]); m.cells().len()];
        let rows = summarize(&m, &shard.units, &bounds, &shard.steps);
        // sqrt(mean of 0.01..0.05) = sqrt(0.03), whatever the scenario's 0.5.
        let b = 0.03f64.sqrt();
        for r in &rows {
            assert!((r.bound_rms_rad.unwrap() - b).abs() < 1e-12, "{r:?}");
            assert!((r.efficiency.unwrap() - 0.3 / b).abs() < 1e-12);
        }
    }

    /// A cell whose flights flew on the torque-bias companion says so wherever it is named.
    #[test]
    fn a_cell_flown_on_the_companion_is_labelled_so() {
        let m = matrix();
        let mut shard = fake_shard(&m, 0, 1);
        for u in shard.units.iter_mut().filter(|u| u.index < 5) {
            u.companion_leads = true;
        }
        let rows = summarize(&m, &shard.units, &shard.bounds, &shard.steps);
        assert!(rows[0].companion_leads && !rows[1].companion_leads);
        let name = rows[0].cell.estimator.as_str();
        assert_eq!(
            estimator_label(&rows[0]),
            format!("{name} (companion leads)")
        );
        assert_eq!(estimator_label(&rows[1]), rows[1].cell.estimator.as_str());
        assert!(markdown(&m, &rows).contains(&format!("| {name} (companion leads) |")));
        assert!(csv(&rows).lines().nth(1).unwrap().ends_with(",true"));
    }

    #[test]
    fn shard_syntax() {
        assert_eq!(parse_shard("2/8").unwrap(), [2, 8]);
        assert_eq!(parse_shard("8/8").unwrap_err().why, "need 0 <= K < N");
        assert_eq!(parse_shard("1/0").unwrap_err().why, "need 0 <= K < N");
        assert_eq!(parse_shard("x").unwrap_err().why, "expected K/N, e.g. 0/4");
        assert_eq!(
            parse_shard("a/4").unwrap_err().to_string(),
            "shard \"a/4\": K is not a number"
        );
    }

    #[test]
    fn the_interval_is_the_t_interval() {
        // n = 4, mean 2.5, s² = 5/3: half width t(3) × √(5/12) = 3.182 × 0.6455.
        let i = interval(&[1.0, 2.0, 3.0, 4.0]);
        assert!((i.mean - 2.5).abs() < 1e-12);
        assert!((i.half_width - 3.182 * (5.0f64 / 12.0).sqrt()).abs() < 1e-9);
        // Beyond the table the approximation meets the normal limit smoothly.
        assert!((t975(30) - 2.042).abs() < 1e-3 && (t975(31) - 2.040).abs() < 1e-3);
        assert!((t975(1000) - 1.962).abs() < 1e-3);
        assert_eq!(interval(&[1.0]).half_width, 0.0);
    }
}
