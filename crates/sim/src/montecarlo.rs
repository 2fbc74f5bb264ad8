//! Many seeds of one scenario, in parallel, and their mean.

use crate::bound::{crlb_per_sample, Bound};
use crate::metrics::RunMetrics;
use crate::paper::{paper_row, PaperRow};
use crate::run::{ideal, run, RunRecord};
use crate::Scenario;
use rayon::prelude::*;
use tern_autopilot::EstimatorKind;
use tern_model::FieldError;

/// The result of flying a scenario over seeds `seed..seed + seeds`.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// First seed.
    pub seed: u64,
    /// Number of seeds.
    pub seeds: u32,
    /// Sensor rate, Hz.
    pub sensor_hz: u32,
    /// Sensor set.
    pub rates: tern_model::RateSensor,
    /// Observer used.
    pub estimator: EstimatorKind,
    /// Attitude law used.
    pub controller: tern_control::ControllerKind,
    /// Particle count (meaningful for the PF).
    pub particles: usize,
    /// Whether the controller flies on the torque-bias companion from the first sample
    /// (`[autopilot.torque_bias] leads`), not on the observer.
    pub companion_leads: bool,
    /// Mean of every metric over seeds.
    pub mean: RunMetrics,
    /// Metrics of each seed, in seed order.
    pub per_seed: Vec<RunMetrics>,
    /// The paper's numbers for this scenario, if it is one of the paper's.
    pub paper: Option<PaperRow>,
    /// The Cramér-Rao bound on the estimate's RMS error at this scenario's sensors and
    /// noise ([`crate::bound`]); `None` where it cannot be computed.
    pub bound: Option<Bound>,
}

impl Summary {
    /// The bound on the pooled RMS estimate error per axis, rad: over each flight's own
    /// scored samples where the runs carry it ([`RunMetrics::bound_mse_rad2`]; a flight
    /// whose observer started later is held to the bound from there on), else the
    /// scenario's from the first sample an observer can give ([`Bound::rms_rad`]).
    pub fn bound_rms_rad(&self) -> Option<[f64; 3]> {
        match self.mean.bound_mse_rad2 {
            Some(m) => Some(m.map(f64::sqrt)),
            None => self.bound.map(|b| b.rms_rad),
        }
    }

    /// The steady-state error's mean over seeds per axis ([`RunMetrics::steady_state_rad`],
    /// rad) with its 95 % interval: one flight's steady state varies with its estimate's
    /// error over the last seconds, so a mean over a few dozen seeds is known to a few
    /// tenths of a degree only.
    pub fn steady_state_interval(&self) -> [crate::compare::Interval; 3] {
        std::array::from_fn(|k| {
            let v: Vec<f64> = self
                .per_seed
                .iter()
                .map(|m| m.steady_state_rad[k])
                .collect();
            crate::compare::interval(&v)
        })
    }

    /// The pooled RMS estimate error over the bound, per axis (1 is as good as any
    /// observer can be): `sqrt(mean over flights of the mean square error / mean over
    /// flights of the bound's over the same samples)`.
    pub fn efficiency(&self) -> Option<[f64; 3]> {
        let b = self.bound_rms_rad()?;
        Some(std::array::from_fn(|k| {
            self.mean.estimate.rms_rad[k] / b[k]
        }))
    }
}

impl Summary {
    /// The summary of `per_seed` (metrics of seeds `seed..`, in order) for `scn`, with
    /// `scn`'s bound as [`crlb_per_sample`] gave it (computed once by the caller, who also
    /// holds each flight to it).
    pub fn from_runs(
        scn: &Scenario,
        seed: u64,
        per_seed: Vec<RunMetrics>,
        bound: Option<Bound>,
    ) -> Self {
        Summary {
            scenario: scn.name.clone(),
            seed,
            seeds: per_seed.len() as u32,
            sensor_hz: scn.sensor_hz,
            rates: scn.sensor.rates,
            estimator: scn.autopilot.estimator,
            controller: scn.autopilot.controller,
            particles: scn.autopilot.pf.particles,
            companion_leads: scn.autopilot.torque_bias.leads,
            mean: RunMetrics::mean(&per_seed),
            per_seed,
            paper: scn.paper_scenario.and_then(paper_row),
            bound,
        }
    }
}

/// Flies `scn` for seeds `seed..seed + seeds` (in parallel; results in seed order, so
/// the output is the same whatever the thread count) and averages. `tick` is called once
/// per finished seed (for a progress bar).
pub fn monte_carlo(
    scn: &Scenario,
    seed: u64,
    seeds: u32,
    tick: &(dyn Fn() + Sync),
) -> Result<Summary, FieldError> {
    let ideal_rec: RunRecord = run(&ideal(scn), seed, false)?;
    let (bound, each) = crlb_per_sample(scn).ok().unzip();
    let per_seed: Result<Vec<RunMetrics>, FieldError> = (0..seeds as u64)
        .into_par_iter()
        .map(|i| {
            let rec = run(scn, seed.wrapping_add(i), false)?;
            tick();
            Ok(RunMetrics::compute(&rec, &ideal_rec).with_flight_bound(&rec, each.as_ref()))
        })
        .collect();
    Ok(Summary::from_runs(scn, seed, per_seed?, bound))
}
