//! Bytes → a scenario file, parsed and flown as `tern sim` does
//! (`tern_sim::fuzz::scenario_input`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| tern_sim::fuzz::scenario_input(data));
