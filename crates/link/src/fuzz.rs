//! Building blocks for fuzzing: structured frames ([`frame`], [`INTERESTING_IDS`]) and the
//! GCS endpoint's own datagram path ([`gcs_datagram`], property-tested here). The daemons'
//! per-datagram code is fuzzed through `tern_node::autopilot::fuzz_input` (the autopilot, both
//! links) and `tern_node::plant::fuzz_input` (the plant), which build their inputs with
//! these.
//!
//! Each entry panics if an invariant breaks: that is what a fuzzer reports.

use crate::codec;
use crate::gcs::GcsEndpoint;
use crate::MavMessage;
use tern_autopilot::{AutopilotConfig, EstimatorKind, Vehicle, VehicleSettings};

/// A CRC-valid MAVLink 2 frame of message `msgid` with `payload` (truncated to 255 bytes)
/// from system `sysid`: structure-aware input that reaches the message parsers.
pub fn frame(msgid: u32, sysid: u8, payload: &[u8]) -> Vec<u8> {
    let len = payload.len().min(255);
    let mut b = vec![
        0xFD,
        len as u8,
        0,
        0,
        0,
        sysid,
        190,
        (msgid & 0xFF) as u8,
        ((msgid >> 8) & 0xFF) as u8,
        ((msgid >> 16) & 0xFF) as u8,
    ];
    b.extend_from_slice(&payload[..len]);
    let extra = <MavMessage as mavlink::Message>::extra_crc(msgid);
    let crc = mavlink::calculate_crc(&b[1..], extra);
    b.extend_from_slice(&crc.to_le_bytes());
    b
}

/// Message ids the vehicle acts on, for structure-aware inputs: HEARTBEAT, SET_MODE, the
/// parameter protocol, ATTITUDE, REQUEST_DATA_STREAM, COMMAND_LONG, SET_ATTITUDE_TARGET,
/// HIL_ACTUATOR_CONTROLS, TIMESYNC, MANUAL_CONTROL, FILE_TRANSFER_PROTOCOL, the mission
/// protocol (request list, count, clear, item int, request int), COMMAND_INT, SETUP_SIGNING.
pub const INTERESTING_IDS: [u32; 21] = [
    0, 11, 20, 21, 23, 30, 66, 76, 82, 93, 111, 113, 69, 110, 43, 44, 45, 73, 51, 75, 256,
];

/// A small vehicle (raw observer, so each input is cheap) as the GCS path's target.
pub fn vehicle() -> (Vehicle, GcsEndpoint) {
    let cfg = AutopilotConfig {
        estimator: EstimatorKind::Raw,
        ..Default::default()
    };
    let v = Vehicle::new(cfg, VehicleSettings::default(), 0).expect("default config is valid");
    (v, GcsEndpoint::default())
}

/// The GCS datagram path: decode, handle every frame, poll telemetry, take a control step.
/// Invariants: no panic, motor outputs finite and within [0, 1], replies encodable.
pub fn gcs_datagram(v: &mut Vehicle, g: &mut GcsEndpoint, bytes: &[u8], now_us: u64) {
    let d = codec::decode(bytes);
    for f in &d.frames {
        for reply in g.handle(v, f, now_us) {
            let _ = codec::encode(1, 1, 0, &reply);
        }
    }
    for reply in g.poll(v, now_us) {
        let _ = codec::encode(1, 1, 0, &reply);
    }
    let m = tern_model::Measurement {
        time_us: now_us,
        euler_rad: [0.1, -0.1, 0.2],
        rates_rad_s: Some([0.0; 3]),
    };
    let out = v.step(now_us, Some(&m));
    assert!(
        out.controls
            .iter()
            .all(|c| c.is_finite() && (0.0..=1.0).contains(c)),
        "controls out of range: {:?}",
        out.controls
    );
    assert!(out.motor_cmd_n.iter().all(|f| f.is_finite()));
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(3000))]
        #[test]
        fn random_bytes_never_break_the_gcs_endpoint(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let (mut v, mut g) = vehicle();
            gcs_datagram(&mut v, &mut g, &bytes, 1000);
        }

        #[test]
        fn crc_valid_frames_with_arbitrary_payloads_never_break_the_gcs_endpoint(
            which in 0usize..INTERESTING_IDS.len(),
            sysid in any::<u8>(),
            payload in proptest::collection::vec(any::<u8>(), 0..260),
            arm_first in any::<bool>(),
        ) {
            let (mut v, mut g) = vehicle();
            gcs_datagram(&mut v, &mut g, &[], 0);
            if arm_first {
                let _ = v.arm(true);
            }
            let f = frame(INTERESTING_IDS[which], sysid, &payload);
            for k in 1..4u64 {
                gcs_datagram(&mut v, &mut g, &f, k * 4000);
            }
        }
    }

    #[test]
    fn structured_frames_decode() {
        // A frame built by `frame` is a real frame: a zero heartbeat decodes.
        let d = codec::decode(&frame(0, 255, &[0u8; 9]));
        assert_eq!(d.frames.len(), 1);
    }
}
