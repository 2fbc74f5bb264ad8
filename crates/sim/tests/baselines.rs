//! The comparison's claims, asserted on the comparison machinery itself: paper
//! scenario 1 at 50 Hz, observers matched to the noise. Deterministic: fixed seeds.

use std::path::PathBuf;
use tern_autopilot::EstimatorKind;
use tern_control::ControllerKind;
use tern_model::NoiseFamily;
use tern_sim::compare::{run_shard, summarize, CellSummary, Matrix};
use tern_sim::Scenario;

fn paper_1_at_50_hz() -> Scenario {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../sitl/scenarios/paper-1.toml");
    let mut s = Scenario::load(&p).unwrap();
    s.sensor_hz = 50;
    s
}

fn sweep(
    noise: NoiseFamily,
    estimators: &[EstimatorKind],
    controllers: &[ControllerKind],
    seeds: u32,
) -> Vec<CellSummary> {
    let scn = paper_1_at_50_hz();
    let m = Matrix {
        scenarios: vec![scn.name.clone()],
        noise: vec![noise],
        estimators: estimators.to_vec(),
        controllers: controllers.to_vec(),
        seed: 0,
        seeds,
        matched: true,
    };
    let shard = run_shard(&m, &[scn], [0, 1], &|| {}).unwrap();
    summarize(&m, &shard.units, &shard.bounds, &shard.steps)
}

fn est(rows: &[CellSummary], e: EstimatorKind) -> f64 {
    rows.iter()
        .find(|r| r.cell.estimator == e)
        .unwrap()
        .estimate_rms_rad
        .mean
}

#[test]
fn under_gaussian_noise_the_pf_is_within_5_percent_of_the_ekf() {
    let rows = sweep(
        NoiseFamily::Gaussian,
        &[EstimatorKind::Pf, EstimatorKind::Ekf],
        &[ControllerKind::FlLqr],
        20,
    );
    let (pf, ekf) = (
        est(&rows, EstimatorKind::Pf),
        est(&rows, EstimatorKind::Ekf),
    );
    assert!(pf <= 1.05 * ekf, "pf {pf} vs ekf {ekf}");
}

#[test]
fn with_20_percent_outliers_the_pf_beats_the_gated_ekf_by_10_percent_and_the_ekf_by_far() {
    let rows = sweep(
        NoiseFamily::Outliers,
        &[
            EstimatorKind::Pf,
            EstimatorKind::EkfGated,
            EstimatorKind::Ekf,
        ],
        &[ControllerKind::FlLqr],
        10,
    );
    let pf = est(&rows, EstimatorKind::Pf);
    let gated = est(&rows, EstimatorKind::EkfGated);
    let plain = est(&rows, EstimatorKind::Ekf);
    assert!(pf <= 0.9 * gated, "pf {pf} vs gated ekf {gated}");
    assert!(pf <= 0.6 * plain, "pf {pf} vs ekf {plain}");
}

#[test]
fn at_large_angles_fl_lqr_tracks_better_than_the_lqr_designed_at_hover() {
    let rows = sweep(
        NoiseFamily::Gaussian,
        &[EstimatorKind::Pf],
        &[ControllerKind::FlLqr, ControllerKind::LqrHover],
        10,
    );
    let trk = |c: ControllerKind| {
        rows.iter()
            .find(|r| r.cell.controller == c)
            .unwrap()
            .tracking_rms_rad
    };
    let (fl, hover) = (trk(ControllerKind::FlLqr), trk(ControllerKind::LqrHover));
    // Not just better on average: the intervals do not overlap.
    assert!(
        fl.mean + fl.half_width < hover.mean - hover.half_width,
        "fl {fl:?} vs hover {hover:?}"
    );
}
