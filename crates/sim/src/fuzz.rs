//! The entry point of the scenario fuzz target (`fuzz/fuzz_targets/scenario.rs`), shared
//! with the corpus replay in `cargo test`: bytes are parsed as a scenario file exactly as
//! `tern sim` parses one, and what parses is flown (shortened, so the fuzzer keeps its
//! pace) through the same Monte Carlo path, designed response and bound included.

use crate::{monte_carlo, Scenario};

/// The longest flight a fuzz input is given, s.
pub const FUZZ_FLIGHT_S: f64 = 0.2;

/// The most particles a fuzz input is given.
pub const FUZZ_PARTICLES: usize = 64;

/// Parses `data` as a scenario and flies it; panics only where Tern would.
pub fn scenario_input(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(mut scn) = Scenario::parse(text, "<fuzz>") else {
        return;
    };
    scn.duration_s = scn.duration_s.min(FUZZ_FLIGHT_S);
    scn.autopilot.pf.particles = scn.autopilot.pf.particles.min(FUZZ_PARTICLES);
    let _ = monte_carlo(&scn, 0, 1, &|| {});
}
