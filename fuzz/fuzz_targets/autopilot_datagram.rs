//! Datagram → the autopilot daemon's own per-datagram code on both links
//! (`tern_node::autopilot::fuzz_input`: real `AutopilotNode`s, lockstep and real time), from raw
//! bytes and from CRC-valid frames with arbitrary payloads.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| tern_node::autopilot::fuzz_input(data));
