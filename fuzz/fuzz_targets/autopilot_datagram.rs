//! Datagram → autopilot core: the GCS link and the plant link, from raw bytes and from
//! CRC-valid frames with arbitrary payloads (see `tern_link::fuzz::autopilot_input`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| tern_link::fuzz::autopilot_input(data));
