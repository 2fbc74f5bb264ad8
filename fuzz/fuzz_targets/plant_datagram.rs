//! Datagram -> plant, through the plant daemon's own per-datagram code: raw bytes, and
//! CRC-valid HIL_ACTUATOR_CONTROLS frames with arbitrary payloads, from the autopilot and
//! from a stranger, in both loops (see `tern_node::plant::fuzz_input`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| tern_node::plant::fuzz_input(data));
