//! Datagram → plant: raw bytes, and CRC-valid HIL_ACTUATOR_CONTROLS frames with arbitrary
//! payloads (see `tern_link::fuzz::plant_input`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| tern_link::fuzz::plant_input(data));
