//! Bytes → the flight-log reader behind `tern report` (`tern_link::tlog::read`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = tern_link::tlog::read(data);
});
