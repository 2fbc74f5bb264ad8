//! Datagram → plant: raw bytes, and CRC-valid HIL_ACTUATOR_CONTROLS frames with arbitrary
//! payloads.
#![no_main]

use libfuzzer_sys::fuzz_target;
use tern_link::fuzz;

fuzz_target!(|data: &[u8]| {
    fuzz::plant_datagram(data);
    fuzz::plant_datagram(&fuzz::frame(93, 1, data));
});
