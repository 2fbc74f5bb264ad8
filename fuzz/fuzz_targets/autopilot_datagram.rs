//! Datagram → autopilot core: the GCS link and the plant link, from raw bytes and from
//! CRC-valid frames with arbitrary payloads (the first two bytes pick the message id and
//! whether the vehicle is armed).
#![no_main]

use libfuzzer_sys::fuzz_target;
use tern_link::fuzz;

fuzz_target!(|data: &[u8]| {
    let (mut v, mut g) = fuzz::vehicle();
    fuzz::gcs_datagram(&mut v, &mut g, data, 1000);
    fuzz::autopilot_plant_datagram(&mut v, data, 2000);
    if data.len() >= 2 {
        if data[1] & 1 == 1 {
            let _ = v.arm(true);
        }
        let id = fuzz::INTERESTING_IDS[data[0] as usize % fuzz::INTERESTING_IDS.len()];
        let f = fuzz::frame(id, data[1], &data[2..]);
        fuzz::gcs_datagram(&mut v, &mut g, &f, 5000);
        fuzz::autopilot_plant_datagram(&mut v, &fuzz::frame(30, data[1], &data[2..]), 9000);
    }
});
