//! Off the paper's ideal, at seed counts a test can afford: the observer against the
//! Cramér-Rao bound, outliers nobody announced, a torque the model does not know. The
//! published figures (100 seeds and more) come from `tern compare` (README); these check
//! the same claims with margins for the fewer seeds.

use std::path::PathBuf;
use tern_autopilot::{Autopilot, EstimatorKind};
use tern_control::ControllerKind;
use tern_model::NoiseFamily;
use tern_sim::compare::{run_shard, summarize, CellSummary, Matrix};
use tern_sim::{monte_carlo, plant_for, Scenario, AUTOPILOT_STREAM};

/// The repository's `sitl/scenarios`.
fn scenarios_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../sitl/scenarios")
}

fn scenario(name: &str) -> Scenario {
    Scenario::load(&scenarios_dir().join(format!("{name}.toml"))).unwrap()
}

/// Every scenario file under `sitl/scenarios/DIR`, sorted.
fn scenario_files(dir: &str) -> Vec<PathBuf> {
    let dir = scenarios_dir().join(dir);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
}

/// Scenario `name` with a gyro beside the angles.
fn with_gyro(name: &str) -> Scenario {
    let mut s = scenario(name);
    s.sensor.rates = tern_model::RateSensor::Gyro;
    s
}

/// Holds `flown`'s mean tracking std within `factor` times `baseline`'s (the nominal
/// flight's, or another configuration's) on every axis and, where `steady_deg` is given,
/// its mean steady-state error within that many degrees.
fn assert_tracks_within(
    name: &str,
    flown: &tern_sim::Summary,
    baseline: &tern_sim::Summary,
    factor: f64,
    steady_deg: Option<f64>,
) {
    for axis in 0..3 {
        let (f, b) = (
            flown.mean.tracking.std_rad[axis],
            baseline.mean.tracking.std_rad[axis],
        );
        assert!(
            f < factor * b,
            "{name} axis {axis}: {f} against the baseline's {b}"
        );
        if let Some(deg) = steady_deg {
            let ss = flown.mean.steady_state_rad;
            assert!(
                ss[axis].abs() < deg.to_radians(),
                "{name} axis {axis}: {ss:?}"
            );
        }
    }
}

fn sweep(scn: Scenario, noise: &[NoiseFamily], seeds: u32) -> Vec<CellSummary> {
    let m = Matrix {
        scenarios: vec![scn.name.clone()],
        noise: noise.to_vec(),
        estimators: vec![EstimatorKind::Pf, EstimatorKind::EkfGated],
        controllers: vec![ControllerKind::FlLqr],
        seed: 0,
        seeds,
        matched: false,
    };
    let shard = run_shard(&m, &[scn], [0, 1], &|| {}).unwrap();
    summarize(&m, &shard.units, &shard.bounds, &shard.steps)
}

fn cell(rows: &[CellSummary], noise: NoiseFamily, e: EstimatorKind) -> &CellSummary {
    rows.iter()
        .find(|r| r.cell.noise == noise && r.cell.estimator == e)
        .unwrap()
}

/// Flies each of `names` over `seeds` seeds and holds the default PF's pooled RMS over the
/// bound within `range` on every axis.
fn near_the_bound(names: [&str; 2], seeds: u32, range: std::ops::RangeInclusive<f64>) {
    for name in names {
        let s = monte_carlo(&scenario(name), 0, seeds, &|| {}).unwrap();
        let eff = s.efficiency().unwrap();
        for (axis, e) in eff.iter().enumerate() {
            assert!(
                range.contains(e),
                "{name} axis {axis}: pooled RMS / bound = {e} ({:?} vs {:?})",
                s.mean.estimate.rms_rad,
                s.bound_rms_rad().unwrap()
            );
        }
    }
}

/// Under the paper's Gaussian noise the default PF is within 10 % of the bound on every
/// axis (the aim; 16 seeds put the pooled RMS within a few per cent of its 100-seed value,
/// so the margin here is 15 %), and not below it by more than that sampling allows.
#[test]
fn the_default_pf_is_near_the_bound_on_the_paper_s_sensors() {
    near_the_bound(["paper-1", "paper-2"], 16, 0.85..=1.15);
}

/// With a gyro the default PF is within 10 % of the bound on every axis too (the aim; over
/// 100 seeds 0.97-1.02). Its per-axis ratio scatters more over few seeds than without one
/// (seeds 0..15 give 1.15 on roll, where 100 give 1.01), so this flies 48 seeds, whose
/// ratio is within 5 % of the 100-seed one, with the margin at 15 %.
#[test]
fn the_default_pf_is_near_the_bound_with_a_gyro() {
    near_the_bound(["paper-1-gyro", "paper-2-gyro"], 48, 0.9..=1.15);
}

/// With 20 % outliers nobody announced (the observers not told), the default PF's error
/// stays within 1.5x of its Gaussian figure at these few seeds (1.30-1.31x over 100) and
/// within the seeds' spread of the gated EKF's (over 100 seeds 6-11 % below it, where a few
/// flights that started on agreeing outliers weigh much); under Student-t and uniform noise
/// it is no worse than the gated EKF (within the seeds' spread).
#[test]
fn outliers_nobody_announced_cost_the_default_pf_little() {
    let seeds = 16;
    let rows = sweep(
        scenario("paper-1"),
        &[
            NoiseFamily::Gaussian,
            NoiseFamily::Outliers,
            NoiseFamily::StudentT,
            NoiseFamily::Uniform,
        ],
        seeds,
    );
    let pf = |n| cell(&rows, n, EstimatorKind::Pf).estimate_rms_rad.mean;
    let ekf = |n| {
        cell(&rows, n, EstimatorKind::EkfGated)
            .estimate_rms_rad
            .mean
    };
    let gaussian = pf(NoiseFamily::Gaussian);
    let outliers = pf(NoiseFamily::Outliers);
    assert!(
        outliers < 1.5 * gaussian,
        "outliers {outliers} vs gaussian {gaussian}"
    );
    assert!(
        outliers < 1.2 * ekf(NoiseFamily::Outliers),
        "pf {outliers} gated ekf {}",
        ekf(NoiseFamily::Outliers)
    );
    for n in [
        NoiseFamily::Gaussian,
        NoiseFamily::StudentT,
        NoiseFamily::Uniform,
    ] {
        assert!(pf(n) < 1.05 * ekf(n), "{n:?}: pf {} ekf {}", pf(n), ekf(n));
    }
}

/// A constant torque the model does not know is found by the torque-bias companion (opt-in),
/// and cancelled: the estimate comes within 30 % of the true torque on both loaded axes, the
/// unloaded yaw stays near zero, and the flight tracks far better than with the
/// companion off.
#[test]
fn a_torque_the_model_does_not_know_is_estimated_and_cancelled() {
    let mut scn = scenario("robust/torque");
    scn.autopilot.torque_bias.enabled = true;
    let d = scn.disturbance.torque_nm;
    let b = flown_autopilot(&scn, 3, [0.2, 0.1, 0.0]).torque_bias_nm();
    for axis in 0..2 {
        assert!(
            (b[axis] - d[axis]).abs() < 0.3 * d[axis].abs(),
            "axis {axis}: {b:?} vs {d:?}"
        );
    }
    assert!(b[2].abs() < 0.005, "{b:?}");

    let mut off = scn.clone();
    off.autopilot.torque_bias = tern_autopilot::TorqueBiasConfig::off();
    let with = monte_carlo(&scn, 0, 8, &|| {}).unwrap();
    let without = monte_carlo(&off, 0, 8, &|| {}).unwrap();
    for axis in 0..2 {
        assert!(
            with.mean.tracking.std_rad[axis] < 0.5 * without.mean.tracking.std_rad[axis],
            "axis {axis}: with {:?} without {:?}",
            with.mean.tracking.std_rad,
            without.mean.tracking.std_rad
        );
    }
}

/// `scn` flown over `seeds` seeds as it is and with the torque-bias companion off.
fn with_and_without_companion(
    scn: &Scenario,
    seeds: u32,
) -> (tern_sim::Summary, tern_sim::Summary) {
    let mut off = scn.clone();
    off.autopilot.torque_bias = tern_autopilot::TorqueBiasConfig::off();
    (
        monte_carlo(scn, 0, seeds, &|| {}).unwrap(),
        monte_carlo(&off, 0, seeds, &|| {}).unwrap(),
    )
}

/// The mean tracking std summed over the three axes, rad.
fn summed_tracking_rad(s: &tern_sim::Summary) -> f64 {
    s.mean.tracking.std_rad.iter().sum()
}

/// From the angles alone the default autopilot acts on a torque once its observer has lost
/// the vehicle (the companion predicted the samples decisively better, or the observer
/// restarted from them): a 0.02 N·m torque on roll and pitch, which runs the companion-less
/// autopilot away (a radian and more), is tracked within a few tenths of a radian and held
/// within two degrees at the end.
#[test]
fn from_the_angles_alone_the_default_autopilot_recovers_from_a_torque() {
    let torque = scenario("robust/torque");
    assert_eq!(torque.sensor.rates, tern_model::RateSensor::None);
    let (with, without) = with_and_without_companion(&torque, 8);
    for axis in 0..3 {
        let (w, o) = (
            with.mean.tracking.std_rad[axis],
            without.mean.tracking.std_rad[axis],
        );
        assert!(w < 0.4 && w < 0.5 * o, "axis {axis}: with {w} off {o}");
        assert!(
            with.mean.steady_state_rad[axis].abs() < 2f64.to_radians(),
            "axis {axis}: {:?}",
            with.mean.steady_state_rad
        );
    }
}

/// From the angles alone a torque that begins in flight, once the companion has pinned its
/// torque down (0.02 N·m on roll and pitch from 10 s, the step settled), is found by the
/// shape of the innovations it leaves (`tern_estimate`'s onset): the companion takes it,
/// predicts the samples better than the observer, and the autopilot flies on it. Without
/// the onset the observers took every sample after it for an outlier and the vehicle spun
/// away (radians off for good, as without a companion); with it the swing is a few tenths of
/// a radian and the vehicle comes back near its reference.
#[test]
fn from_the_angles_alone_a_torque_that_begins_in_flight_is_found() {
    let late = scenario("robust/torque-late");
    assert_eq!(late.sensor.rates, tern_model::RateSensor::None);
    let (with, without) = with_and_without_companion(&late, 8);
    for axis in 0..3 {
        let (w, o) = (
            with.mean.tracking.std_rad[axis],
            without.mean.tracking.std_rad[axis],
        );
        assert!(w < 0.5 && w < 0.4 * o, "axis {axis}: with {w} off {o}");
    }
    // The steady state over the last 5 s, mean over seeds: within 4° (without it tens of
    // degrees).
    for axis in 0..3 {
        let ss = with.mean.steady_state_rad[axis];
        assert!(ss.abs() < 4f64.to_radians(), "axis {axis}: {ss}");
    }
}

/// The class, not the one example: every torque that begins in flight under
/// `sitl/scenarios/robust/late/` (on yaw, against the step, while the step settles, on every
/// axis), flown from the angles alone, is held far better than without a companion (which
/// leaves the vehicle tens of degrees off), and ends within 10° of its reference on the mean
/// over seeds.
#[test]
fn from_the_angles_alone_every_torque_that_begins_in_flight_is_held() {
    let files = scenario_files("robust/late");
    assert!(files.len() >= 4, "{files:?}");
    for f in &files {
        let scn = Scenario::load(f).unwrap();
        assert_eq!(scn.sensor.rates, tern_model::RateSensor::None, "{f:?}");
        assert!(scn.disturbance.from_s > 0.0, "{f:?}");
        let (with, without) = with_and_without_companion(&scn, 8);
        assert!(
            summed_tracking_rad(&with) < 0.5 * summed_tracking_rad(&without),
            "{f:?}: tracking with {:?} without {:?}",
            with.mean.tracking.std_rad,
            without.mean.tracking.std_rad
        );
        for axis in 0..3 {
            let ss = with.mean.steady_state_rad[axis];
            assert!(ss.abs() < 10f64.to_radians(), "{f:?}, axis {axis}: {ss}");
        }
    }
}

/// Outliers nobody announced do not hide a torque that begins in flight: with 20 % of the
/// angle samples anywhere on the circle, the default autopilot still tracks torque-late far
/// better than without a companion.
#[test]
fn under_outliers_a_torque_that_begins_in_flight_is_still_held() {
    let late = scenario("robust/torque-late").with_noise_family(NoiseFamily::Outliers);
    let (with, without) = with_and_without_companion(&late, 8);
    assert!(
        summed_tracking_rad(&with) < 0.5 * summed_tracking_rad(&without),
        "with {:?} without {:?}",
        with.mean.tracking.std_rad,
        without.mean.tracking.std_rad
    );
}

/// A companion that leads from the first sample (`leads`, a disturbance-observer autopilot)
/// tracks a torque from the angles alone better than the default, which must first see its
/// observer lose the vehicle, and pays for it in a flight without a torque: its torque
/// states are never known to be zero.
#[test]
fn a_leading_companion_tracks_a_torque_better_and_a_torque_free_flight_worse() {
    let lead = |mut scn: Scenario| {
        scn.autopilot.torque_bias.leads = true;
        scn
    };
    let fly = |scn: &Scenario| monte_carlo(scn, 0, 8, &|| {}).unwrap().mean;
    let (torque, nominal) = (scenario("robust/torque"), scenario("paper-1"));
    let (default_torque, lead_torque) = (fly(&torque), fly(&lead(torque.clone())));
    let (default_nominal, lead_nominal) = (fly(&nominal), fly(&lead(nominal.clone())));
    for axis in 0..3 {
        let (d, l) = (
            default_torque.tracking.std_rad[axis],
            lead_torque.tracking.std_rad[axis],
        );
        assert!(l < d, "torque, axis {axis}: leading {l} default {d}");
        let (d, l) = (
            default_nominal.estimate.rms_rad[axis],
            lead_nominal.estimate.rms_rad[axis],
        );
        assert!(
            l > 1.2 * d,
            "no torque, axis {axis}: leading {l} default {d}"
        );
    }
}

/// From the angles alone a torque the autopilot is not told of raises the bound (the torque
/// is three more unknowns, with the companion's prior), and a companion that leads from the
/// first sample estimates within 30 % of that bound on every axis (1.06-1.14 over 20
/// seeds): its tracking, several times nominal, is what an estimate at the information
/// limit gives this controller.
#[test]
fn a_leading_companion_estimates_near_the_bound_that_does_not_know_the_torque() {
    let mut scn = scenario("robust/torque");
    scn.autopilot.torque_bias.leads = true;
    let s = monte_carlo(&scn, 0, 8, &|| {}).unwrap();
    let nominal = tern_sim::bound::crlb(&scenario("paper-1")).unwrap().rms_rad;
    let (b, e) = (s.bound_rms_rad().unwrap(), s.efficiency().unwrap());
    for axis in 0..3 {
        assert!(
            b[axis] > 1.3 * nominal[axis],
            "axis {axis}: bound {b:?}, nominal {nominal:?}"
        );
        assert!(
            (0.8..=1.3).contains(&e[axis]),
            "axis {axis}: pooled RMS / bound {e:?}"
        );
    }
}

/// From the angles alone the default companion waits for the observer to lose the vehicle,
/// which neither Gaussian noise nor 20 % outliers nobody announced make it do: those flights
/// are the same bit for bit with the companion off (where, always on, outliers fool it in
/// some flights).
#[test]
fn from_the_angles_alone_the_default_companion_leaves_torque_free_flights_alone() {
    assert_the_companion_leaves_alone("paper-1", 6);
}

/// Asserts that the default companion leaves `name`'s flights under Gaussian noise and
/// under 20 % outliers the same bit for bit as with it off, over `seeds` seeds.
fn assert_the_companion_leaves_alone(name: &str, seeds: u64) {
    assert_the_companion_leaves_scenario_alone(&scenario(name), seeds);
}

/// [`assert_the_companion_leaves_alone`] for a scenario as given.
fn assert_the_companion_leaves_scenario_alone(scn: &Scenario, seeds: u64) {
    let name = &scn.name;
    for family in [NoiseFamily::Gaussian, NoiseFamily::Outliers] {
        let scn = scn.clone().with_noise_family(family);
        let mut off = scn.clone();
        off.autopilot.torque_bias = tern_autopilot::TorqueBiasConfig::off();
        for seed in 0..seeds {
            let a = tern_sim::run(&scn, seed, false).unwrap();
            let b = tern_sim::run(&off, seed, false).unwrap();
            assert_eq!(a.samples, b.samples, "{name} {family:?} seed {seed}");
        }
    }
}

/// The companion never acts on a nominal flight: the paper's tables are the same with it
/// on and off (no axis's bias estimate becomes significant).
#[test]
fn the_torque_bias_companion_leaves_a_nominal_flight_alone() {
    let mut scn = scenario("paper-1");
    scn.autopilot.torque_bias.enabled = true;
    let mut off = scn.clone();
    off.autopilot.torque_bias = tern_autopilot::TorqueBiasConfig::off();
    for seed in 0..4 {
        let a = tern_sim::run(&scn, seed, false).unwrap();
        let b = tern_sim::run(&off, seed, false).unwrap();
        assert_eq!(a.samples, b.samples, "seed {seed}");
    }
}

/// With a gyro (Tern's other sensor set), the default autopilot finds a 0.02 N·m torque on
/// roll and pitch it was not told of and cancels it, whether the torque pushes the way the
/// reference step goes or against it: tracking (against the nominal flight) within 1.6
/// times the nominal scenario's on every axis at these few seeds (over 40 seeds 0.80-0.94
/// with the step, 1.05-1.35 against it) and a steady state within a degree (over 8 seeds
/// the nominal flight's own is about half a degree), where with the companion off it
/// tracks several times worse.
#[test]
fn with_a_gyro_the_default_autopilot_cancels_a_torque_it_was_not_told_of() {
    let seeds = 8;
    let nominal = monte_carlo(&with_gyro("paper-1"), 0, seeds, &|| {}).unwrap();
    for name in ["robust/torque", "robust/torque-against"] {
        let (with, without) = with_and_without_companion(&with_gyro(name), seeds);
        assert_tracks_within(name, &with, &nominal, 1.6, Some(1.0));
        for axis in 0..2 {
            assert!(
                without.mean.tracking.std_rad[axis] > 4.0 * with.mean.tracking.std_rad[axis],
                "{name} axis {axis}: off {:?} on {:?}",
                without.mean.tracking.std_rad,
                with.mean.tracking.std_rad
            );
        }
    }
}

/// A torque that begins 10 s into the flight, once the companion has pinned the torque
/// down to a small spread around zero, is found from the gyro all the same: the companion's
/// gate refuses the gyro's first readings of the turn it starts, and two of them the same
/// way restart that axis's rate from the gyro and its torque from its initial spread
/// (`tern_estimate::GYRO_RUN`), and once the torque is significant the observer takes every
/// axis from the companion (the turn moved yaw too, through the kinematics). Without that
/// restart the companion refuses the gyro until the vehicle has turned over (tens of times
/// the nominal tracking error); without the other axes, yaw ends about 2° off.
#[test]
fn with_a_gyro_the_default_autopilot_finds_a_torque_that_begins_in_flight() {
    let seeds = 8;
    let nominal = monte_carlo(&with_gyro("paper-1"), 0, seeds, &|| {}).unwrap();
    let late = monte_carlo(&with_gyro("robust/torque-late"), 0, seeds, &|| {}).unwrap();
    assert_tracks_within("torque-late", &late, &nominal, 3.5, Some(2.0));
}

/// Where a gyro is, the companion is on by default and its torque does not act on these
/// flights without a torque, outliers included: without its inertia states they are the
/// same bit for bit with it off. (In a few of 100 outlier flights the observer loses the
/// vehicle to the outliers, and the controller then flies on the companion:
/// `docs/science.md`, *Off the ideal*.) Its inertia share, which acts with a gyro wherever the
/// flight tells it from a torque, keeps them within a few per cent of the companion-less flights (over 100
/// seeds within 1 % on every axis), its estimate within a few per cent of one.
#[test]
fn with_a_gyro_the_default_companion_leaves_torque_free_flights_alone() {
    let mut no_inertia = scenario("paper-1-gyro");
    no_inertia.autopilot.torque_bias.inertia_std = 0.0;
    assert_the_companion_leaves_scenario_alone(&no_inertia, 4);
    let seeds = 8;
    let (with, without) = with_and_without_companion(&scenario("paper-1-gyro"), seeds);
    for axis in 0..3 {
        let (w, o) = (
            with.mean.tracking.std_rad[axis],
            without.mean.tracking.std_rad[axis],
        );
        assert!((w / o - 1.0).abs() < 0.05, "axis {axis}: {w} against {o}");
    }
    let scn = scenario("paper-1-gyro");
    let ap = flown_autopilot(&scn, 0, scn.reference[0].euler_rad);
    for (axis, s) in ap.inertia_share().iter().enumerate() {
        assert!((s - 1.0).abs() < 0.05, "axis {axis}: share {s}");
    }
}

/// Flies `scn` with `seed` towards `reference_rad` on an autopilot and a plant of its own
/// (armed at the start, a sample every sensor period) and hands the autopilot back.
fn flown_autopilot(scn: &Scenario, seed: u64, reference_rad: [f64; 3]) -> Autopilot {
    let mut plant = plant_for(scn, seed).unwrap();
    let mut ap = Autopilot::new(
        scn.autopilot_config(),
        tern_sim::derive_seed(seed, AUTOPILOT_STREAM),
    )
    .unwrap();
    ap.arm();
    ap.set_reference(reference_rad).unwrap();
    let dt_us = scn.control_period_us();
    for k in 0..scn.control_steps() {
        let m = (k % scn.steps_per_sample() == 0).then(|| plant.sample());
        let out = ap.step(k * dt_us, m.as_ref());
        plant.set_controls(out.controls);
        plant.advance(dt_us);
    }
    ap
}

/// The companion's torque walks by the sensor set: where the samples carry rates by
/// `gyro_process_nm2_s`, from the angles alone by `process_nm2_s`. Changing the gyro's walk
/// changes a torque flight with a gyro and leaves one from the angles alone the same bit for
/// bit, and the other way round.
#[test]
fn the_companion_s_torque_walks_by_the_sensor_set() {
    let flown = |scn: &Scenario| tern_sim::run(scn, 1, false).unwrap().samples;
    for rates in [tern_model::RateSensor::None, tern_model::RateSensor::Gyro] {
        let mut scn = scenario("robust/torque");
        scn.sensor.rates = rates;
        let gyro_walk = {
            let mut s = scn.clone();
            s.autopilot.torque_bias.gyro_process_nm2_s *= 100.0;
            s
        };
        let angles_walk = {
            let mut s = scn.clone();
            s.autopilot.torque_bias.process_nm2_s *= 100.0;
            s
        };
        let base = flown(&scn);
        let with_gyro = rates == tern_model::RateSensor::Gyro;
        assert_eq!(
            flown(&gyro_walk) == base,
            !with_gyro,
            "{rates:?}: gyro walk"
        );
        assert_eq!(
            flown(&angles_walk) == base,
            with_gyro,
            "{rates:?}: angles walk"
        );
    }
}

/// A gyro whose zero is 0.1 rad/s off costs the default autopilot little: its PF's gyro
/// likelihood is wide and the companion's torque does not act (without its inertia states
/// the flight is the companion-less one). At 0.2 rad/s the companion needs its
/// gyro-bias states (`gyro_bias_std_rad_s`) to tell the bias from a torque; with them the
/// flight ends within a degree of its reference, as with the companion off (over 40 seeds,
/// without them, 23-35° off: `docs/science.md`).
#[test]
fn a_gyro_whose_zero_is_off_is_not_taken_for_a_torque() {
    let seeds = 4;
    let nominal = monte_carlo(&scenario("paper-1-gyro"), 0, seeds, &|| {}).unwrap();
    let biased = scenario("robust/gyro-bias");
    assert_eq!(biased.noise.gyro_bias_rad_s, [0.1, -0.1, 0.1]);
    let default = monte_carlo(&biased, 0, seeds, &|| {}).unwrap();
    let mut no_inertia = biased.clone();
    no_inertia.autopilot.torque_bias.inertia_std = 0.0;
    let (no_inertia, off) = with_and_without_companion(&no_inertia, seeds);
    let mut far = biased.clone();
    far.noise.gyro_bias_rad_s = [0.2, -0.2, 0.2];
    far.autopilot.torque_bias.gyro_bias_std_rad_s = 0.01;
    let told = monte_carlo(&far, 0, seeds, &|| {}).unwrap();
    for axis in 0..3 {
        let n = nominal.mean.tracking.std_rad[axis];
        let d = default.mean.tracking.std_rad[axis];
        assert!(d < 1.3 * n, "axis {axis}: {d} vs nominal {n}");
        assert_eq!(
            no_inertia.mean.tracking.std_rad[axis], off.mean.tracking.std_rad[axis],
            "the companion's torque acted"
        );
        let t = told.mean.tracking.std_rad[axis];
        // 1.3-1.6 times nominal over 40 seeds; without the states 9-15 times.
        assert!(t < 3.0 * n, "axis {axis}: {t} vs nominal {n}");
        let ss = told.mean.steady_state_rad[axis];
        assert!(ss.abs() < 1f64.to_radians(), "axis {axis}: {ss}");
    }
}

/// A gyro that spikes (5 % of its samples anywhere within ±1 rad/s, nobody told) costs the
/// default autopilot little: its companion starts no rate on a sample that disagrees with
/// the one before, the two samples after a restart from a run of spikes the same way take
/// the companion and the PF back to the state before it, and the PF takes two spikes the
/// opposite ways for no run. Over 40 seeds 1.02 / 1.15 / 0.97 times the nominal tracking;
/// each rule off alone costs up to 1.38 / 1.43 / 1.21 (`docs/science.md`).
#[test]
fn a_gyro_that_spikes_costs_the_default_autopilot_little() {
    let seeds = 8;
    let nominal = monte_carlo(&scenario("paper-1-gyro"), 0, seeds, &|| {}).unwrap();
    let spiky = scenario("robust/gyro-spikes");
    assert!(matches!(
        spiky.noise.gyro,
        tern_model::NoiseSpec::Outliers { probability, .. } if probability == 0.05
    ));
    let flown = monte_carlo(&spiky, 0, seeds, &|| {}).unwrap();
    assert_tracks_within("gyro-spikes", &flown, &nominal, 1.2, None);
}

/// At 50 Hz a gyro that spikes holds runs of two and three spikes the same way, which
/// restart the companion's and the PF's rates; the samples after them undo the restarts, so
/// the default autopilot tracks as with its torque-bias companion off (over 40 seeds 1.05 /
/// 1.06 / 1.11 times nominal against 1.04 / 1.05 / 1.09; these eight seeds within 1.05).
/// With one sample to judge a restart by, seed 5's run of three was taken for a torque, and
/// these eight seeds tracked 1.46 / 1.54 / 1.39 times the companion-off flights.
#[test]
fn at_50_hz_a_gyro_that_spikes_costs_the_companion_nothing() {
    let seeds = 8;
    let mut spiky = scenario("robust/gyro-spikes");
    spiky.sensor_hz = 50;
    let mut off = spiky.clone();
    off.autopilot.torque_bias.with_gyro = false;
    let flown = monte_carlo(&spiky, 0, seeds, &|| {}).unwrap();
    let companion_off = monte_carlo(&off, 0, seeds, &|| {}).unwrap();
    assert_tracks_within("gyro-spikes at 50 Hz", &flown, &companion_off, 1.15, None);
}

/// With a gyro the companion learns an inertia the model has wrong, and the default
/// autopilot flies on it: after the flight every axis's share is on the right side of one
/// (the vehicle's inertia is 1.25 times the model's in `inertia-0.8`, 0.83 times in
/// `inertia-1.2`; the prior spread of 0.1 keeps the estimates a share of the way there), a
/// flight with a torque and the right inertia keeps it within a few per cent of one, and
/// the inertia-0.8 flights track better than with the companion's inertia states off (over
/// 100 seeds 1.19 / 1.28 / 1.09 times nominal against 1.31 / 1.34 / 1.15).
#[test]
fn with_a_gyro_the_default_autopilot_learns_an_inertia_the_model_has_wrong() {
    for (name, heavier) in [("robust/inertia-0.8", true), ("robust/inertia-1.2", false)] {
        let scn = with_gyro(name);
        for seed in 0..3 {
            let share = flown_autopilot(&scn, seed, scn.reference[0].euler_rad).inertia_share();
            for (axis, s) in share.iter().enumerate() {
                assert_eq!(
                    *s > 1.0,
                    heavier,
                    "{name} seed {seed} axis {axis}: {share:?}"
                );
                assert!((s - 1.0).abs() < 0.3, "{name} seed {seed}: {share:?}");
            }
        }
    }
    let scn = with_gyro("robust/torque-against");
    let share = flown_autopilot(&scn, 0, scn.reference[0].euler_rad).inertia_share();
    assert!(share.iter().all(|s| (s - 1.0).abs() < 0.03), "{share:?}");

    let seeds = 12;
    let scn = with_gyro("robust/inertia-0.8");
    let mut states_off = scn.clone();
    states_off.autopilot.torque_bias.inertia_std = 0.0;
    let with = monte_carlo(&scn, 0, seeds, &|| {}).unwrap();
    let without = monte_carlo(&states_off, 0, seeds, &|| {}).unwrap();
    for axis in 0..3 {
        let (w, o) = (
            with.mean.tracking.std_rad[axis],
            without.mean.tracking.std_rad[axis],
        );
        assert!(
            w < o,
            "axis {axis}: {w} with the inertia states, {o} without"
        );
    }
}

/// The class beyond the inertia and the arm: every parameter a little wrong under
/// `sitl/scenarios/robust/params/` (the rotational drag, the propellers' yaw moment, the
/// motors' force and slew, the mass). The controller is not what a wrong parameter costs:
/// flown noise-free on a perfect estimate (the ideal flight's pass-through of angles and
/// rates) with the file's model, each stays within 10 mrad of the designed response on
/// every axis. With the paper's noise the default autopilot tracks each within 2.5 times
/// the nominal flight (a guard on `docs/science.md`'s table, where the drag errors are the
/// worst at 1.6-1.95 times over 40 seeds: the observer's model, not the law, is off).
#[test]
fn every_parameter_a_little_wrong_is_flown_and_costs_the_observer_not_the_law() {
    let files = scenario_files("robust/params");
    assert!(files.len() >= 7, "{files:?}");
    let nominal = monte_carlo(&scenario("paper-1"), 0, 8, &|| {}).unwrap();
    for f in &files {
        let scn = Scenario::load(f).unwrap();
        let model = scn
            .autopilot
            .model
            .expect("a model that differs from the plant");
        assert_ne!(model, scn.plant, "{f:?}");
        assert_eq!(scn.disturbance, Default::default(), "{f:?}");
        let mut perfect = tern_sim::ideal(&scn);
        perfect.autopilot.model = Some(model);
        let flown = monte_carlo(&perfect, 0, 1, &|| {}).unwrap();
        for axis in 0..3 {
            let e = flown.mean.tracking.rms_rad[axis];
            assert!(
                e < 0.010,
                "{f:?}, axis {axis}: {e} rad on a perfect estimate"
            );
        }
        let noisy = monte_carlo(&scn, 0, 8, &|| {}).unwrap();
        assert_tracks_within(&format!("{f:?}"), &noisy, &nominal, 2.5, None);
    }
}

/// With a gyro, an observer that follows it (`[autopilot.pf] gyro_follow = 1.0`) is not
/// carried off by its model: every parameter a little wrong under
/// `sitl/scenarios/robust/params/` flies within 1.35 times the default's nominal flight on
/// every axis and within 1° at the end (the mean of 8 flights, each about 0.8° apart),
/// where the default PF, its rates left to its weights, flies the drag 20 % low at more
/// than 1.5 times on yaw.
#[test]
fn with_a_gyro_followed_every_parameter_a_little_wrong_tracks_near_nominal() {
    let files = scenario_files("robust/params");
    assert!(files.len() >= 7, "{files:?}");
    let nominal = monte_carlo(&with_gyro("paper-1"), 0, 8, &|| {}).unwrap();
    let default = monte_carlo(&with_gyro("robust/params/drag-0.8"), 0, 8, &|| {}).unwrap();
    let (d, n) = (
        default.mean.tracking.std_rad[2],
        nominal.mean.tracking.std_rad[2],
    );
    assert!(d > 1.5 * n, "the default on yaw: {d} against {n}");
    for f in &files {
        let mut scn = Scenario::load(f).unwrap();
        scn.sensor.rates = tern_model::RateSensor::Gyro;
        scn.autopilot.pf.gyro_follow = 1.0;
        let followed = monte_carlo(&scn, 0, 8, &|| {}).unwrap();
        assert_tracks_within(&format!("{f:?}"), &followed, &nominal, 1.35, Some(1.0));
    }
}
