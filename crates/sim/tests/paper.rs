//! The paper's scenarios, end to end in one process: the acceptance figures of Tern's
//! first issue, checked against the spec's bounds (not against recorded outputs).

use std::path::PathBuf;
use tern_sim::{monte_carlo, run, RunMetrics, Scenario, Summary};

fn scenario(name: &str) -> Scenario {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../sitl/scenarios")
        .join(format!("{name}.toml"));
    Scenario::load(&p).unwrap()
}

fn twenty_seeds(name: &str, sensor_hz: u32) -> Summary {
    let mut s = scenario(name);
    s.sensor_hz = sensor_hz;
    s.validate().unwrap();
    monte_carlo(&s, 0, 20, &|| {}).unwrap()
}

/// Mean over 20 seeds, PF with 1000 particles: estimate std ≤ 0.030 rad and tracking std
/// ≤ 0.025 rad on every axis at 10 Hz; at 50 Hz every axis better than at 10 Hz.
#[test]
fn pf_beats_the_papers_bounds_at_10_hz_and_improves_at_50_hz() {
    for name in ["paper-1", "paper-2"] {
        let slow = twenty_seeds(name, 10);
        let fast = twenty_seeds(name, 50);
        for axis in 0..3 {
            let (e10, t10) = (
                slow.mean.estimate.std_rad[axis],
                slow.mean.tracking.std_rad[axis],
            );
            let (e50, t50) = (
                fast.mean.estimate.std_rad[axis],
                fast.mean.tracking.std_rad[axis],
            );
            assert!(e10 <= 0.030, "{name} axis {axis}: estimate std {e10}");
            assert!(t10 <= 0.025, "{name} axis {axis}: tracking std {t10}");
            assert!(
                e50 < e10,
                "{name} axis {axis}: 50 Hz estimate {e50} vs 10 Hz {e10}"
            );
            assert!(
                t50 < t10,
                "{name} axis {axis}: 50 Hz tracking {t50} vs 10 Hz {t10}"
            );
            // The filter must also beat the noise it was given by a wide margin.
            assert!(e10 < slow.mean.noise.std_rad[axis] / 5.0);
        }
    }
}

/// The noise column reproduces the paper's: std 0.16-0.19 rad (√0.03 ≈ 0.173) and, for
/// scenario 1, the SNR within 1.5 dB of Table 8.3.
#[test]
fn noise_column_matches_the_paper() {
    for name in ["paper-1", "paper-2"] {
        let s = twenty_seeds(name, 10);
        let paper = s.paper.expect("paper scenario");
        for axis in 0..3 {
            let std = s.mean.noise.std_rad[axis];
            assert!(
                (0.16..=0.19).contains(&std),
                "{name} axis {axis}: noise std {std}"
            );
            if name == "paper-1" {
                let d = s.mean.noise.snr_db[axis] - paper.noise.snr_db[axis];
                assert!(d.abs() <= 1.5, "axis {axis}: SNR off by {d} dB");
            }
        }
    }
}

/// Same seed, same record, bit for bit; another seed, another record.
#[test]
fn same_seed_same_run() {
    let s = scenario("paper-2");
    let a = run(&s, 11, true).unwrap();
    let b = run(&s, 11, true).unwrap();
    assert_eq!(a, b);
    let c = run(&s, 12, true).unwrap();
    assert_ne!(a.samples, c.samples);
}

/// The closed loop reaches the reference: without noise the ideal flight of scenario 1
/// ends within 0.01 rad of [π/6, π/4, π/3], and never produces a non-finite state.
#[test]
fn ideal_flight_reaches_the_reference() {
    let s = scenario("paper-1");
    let rec = run(&tern_sim::ideal(&s), 0, true).unwrap();
    let last = rec.rows.last().unwrap();
    for axis in 0..3 {
        let want = s.reference[0].euler_rad[axis];
        assert!(
            (last.truth.euler_rad[axis] - want).abs() < 0.01,
            "{:?}",
            last.truth
        );
    }
    assert!(rec.rows.iter().all(|r| r.truth.is_finite()));
    // And its tracking error against itself is exactly zero.
    let m = RunMetrics::compute(&rec, &rec);
    assert_eq!(m.tracking.max_abs_rad, [0.0; 3]);
}
