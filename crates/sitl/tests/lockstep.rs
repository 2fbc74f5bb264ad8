//! Lockstep SITL over UDP reproduces the in-process flight exactly: the contract that
//! makes SITL results trustworthy. Same scenario, same seed: the same truth, the same
//! measurements, the same estimates, bit for bit.

use std::path::PathBuf;
use tern_sitl::args::ScenarioArgs;
use tern_sitl::orchestrate::{fly, Daemons};

fn daemons() -> Daemons {
    Daemons {
        plant: PathBuf::from(env!("CARGO_BIN_EXE_tern-plant")),
        autopilot: PathBuf::from(env!("CARGO_BIN_EXE_tern-autopilot")),
    }
}

fn args(name: &str, particles: usize, sensor_hz: u32) -> ScenarioArgs {
    ScenarioArgs {
        scenario: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../sitl/scenarios")
            .join(format!("{name}.toml")),
        seed: None,
        sensor_hz: Some(sensor_hz),
        estimator: None,
        particles: Some(particles),
    }
}

fn check(name: &str, particles: usize, sensor_hz: u32, seed: u64) {
    let a = args(name, particles, sensor_hz);
    let scn = a.load().unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let flight = rt.block_on(fly(&daemons(), &a, &scn, seed)).unwrap();
    let local = tern_sim::run(&scn, seed, false).unwrap();
    assert_eq!(flight.record.samples.len(), local.samples.len());
    for (k, (s, l)) in flight.record.samples.iter().zip(&local.samples).enumerate() {
        assert_eq!(s, l, "{name}: sample {k} differs");
    }
    // And the metrics, therefore, too.
    let ideal = tern_sim::run(&tern_sim::ideal(&scn), seed, false).unwrap();
    assert_eq!(
        tern_sim::RunMetrics::compute(&flight.record, &ideal),
        tern_sim::RunMetrics::compute(&local, &ideal)
    );
}

#[test]
fn lockstep_sitl_equals_in_process_paper_1() {
    check("paper-1", 300, 10, 7);
}

#[test]
fn lockstep_sitl_equals_in_process_paper_2_at_50_hz() {
    check("paper-2", 200, 50, 3);
}
