//! SITL speed, measured (not asserted): `cargo bench -p tern-sitl --bench sitl`.
//!
//! 1. Lockstep: paper-1 (20 s, 250 Hz control, 10 Hz sensor) flown through the two real
//!    daemons over loopback UDP; simulated seconds per wall second, at N = 1000 and 100.
//! 2. Real time: ATTITUDE → HIL_ACTUATOR_CONTROLS round trip on loopback against the real
//!    `tern-autopilot` (PF, N = 1000), p50 and p99 over 800 samples after a warm-up, to the
//!    answer's arrival at the plant's socket and to the plant's thread. Outputs are stamped in the
//!    plant's clock, so the answer to a sample is the first one stamped at or after it.

use std::path::PathBuf;
use tern_bench::{lockstep, realtime_latency};
use tern_sitl::orchestrate::Daemons;

fn main() {
    // `cargo bench` passes --bench; `cargo test --benches` would too: run only under bench.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let daemons = Daemons {
        plant: PathBuf::from(env!("CARGO_BIN_EXE_tern-plant")),
        autopilot: PathBuf::from(env!("CARGO_BIN_EXE_tern-autopilot")),
    };
    let scenario =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../sitl/scenarios/paper-1.toml");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        for n in [1000usize, 100] {
            let f = lockstep(&daemons, &scenario, n, None, 3).await.unwrap();
            println!(
                "lockstep SITL paper-1, N = {n}: {:.1}x real time (best of 3: {:.3} s wall for {} s, {:.1} µs a step)",
                f.realtime_factor, f.wall_s, f.sim_s, f.step_us
            );
        }
        let l = realtime_latency(&daemons, 1000).await.unwrap();
        println!(
            "real-time ATTITUDE -> actuator on loopback (PF N = 1000, {} samples): to the plant's socket p50 {:.0} µs, p99 {:.0} µs; to its thread p50 {:.0} µs, p99 {:.0} µs",
            l.samples, l.arrival_p50_us, l.arrival_p99_us, l.p50_us, l.p99_us
        );
    });
}
