//! MAVLink 2 frames in and out of UDP datagrams.

use crate::signing::{SignReject, SigningState, RADIO_STATUS_ID};
use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion, Message};

/// Most frames decoded from one datagram (more are counted as excess and dropped), so
/// the work per datagram is bounded.
pub const MAX_FRAMES_PER_DATAGRAM: usize = 32;

/// What one frame of a datagram was.
// Frames live for one datagram; boxing the common variant would cost an allocation each.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Frame {
    /// A CRC-valid, decodable message.
    Message(MavHeader, MavMessage),
    /// A CRC-valid COMMAND_LONG or COMMAND_INT that does not decode: a command number the
    /// dialect does not know (for COMMAND_INT, or a frame value it does not).
    UnknownCommand {
        /// Sender.
        header: MavHeader,
        /// The MAV_CMD number.
        command: u16,
        /// Addressed system.
        target_system: u8,
        /// Addressed component.
        target_component: u8,
    },
}

/// A decoded datagram.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Decoded {
    /// Frames in order.
    pub frames: Vec<Frame>,
    /// CRC-valid frames that could not be decoded (unknown message, bad enum, ...).
    pub undecodable: u32,
    /// Frames beyond [`MAX_FRAMES_PER_DATAGRAM`].
    pub excess: u32,
    /// Frames refused by signing: unsigned, bad signature, replayed, stale new stream.
    pub sign_rejects: [u32; 4],
}

impl Decoded {
    /// The refusals of a datagram of `len` bytes that are not signing's: undecodable and
    /// excess frames, or the whole datagram when not one frame was found in its bytes.
    pub fn malformed(&self, len: usize) -> u32 {
        let found = !self.frames.is_empty()
            || self.undecodable > 0
            || self.excess > 0
            || self.sign_rejects.iter().any(|&n| n > 0);
        self.undecodable + self.excess + u32::from(!found && len > 0)
    }
}

/// Decodes every MAVLink (1 or 2) frame of a datagram; bytes that are no frame are
/// skipped. Never panics, whatever the bytes.
pub fn decode(datagram: &[u8]) -> Decoded {
    decode_with(datagram, None, 0)
}

/// [`decode`], with every frame checked by `signing` at `now` (signing units) first when a
/// key is set: only signed, fresh frames get through (and unsigned RADIO_STATUS).
pub fn decode_with(datagram: &[u8], mut signing: Option<&mut SigningState>, now: u64) -> Decoded {
    let mut out = Decoded::default();
    let mut reader = MavlinkReader::new(datagram);
    // Every iteration consumes at least one frame's bytes or ends the datagram.
    for _ in 0..(MAX_FRAMES_PER_DATAGRAM + 8) {
        match reader.read_any_raw_message::<MavMessage>() {
            Ok(raw) => {
                if out.frames.len() >= MAX_FRAMES_PER_DATAGRAM {
                    out.excess += 1;
                    continue;
                }
                let header = MavHeader {
                    system_id: raw.system_id(),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                };
                let version = match raw {
                    mavlink::MAVLinkMessageRaw::V1(_) => MavlinkVersion::V1,
                    mavlink::MAVLinkMessageRaw::V2(_) => MavlinkVersion::V2,
                };
                if let Some(st) = signing.as_deref_mut() {
                    let verdict = match &raw {
                        mavlink::MAVLinkMessageRaw::V2(r)
                            if r.incompatibility_flags() & mavlink::consts::v2::IFLAG_SIGNED
                                == 0
                                && r.message_id() == RADIO_STATUS_ID =>
                        {
                            Ok(())
                        }
                        mavlink::MAVLinkMessageRaw::V2(r) => st.verify(r, now),
                        mavlink::MAVLinkMessageRaw::V1(r)
                            if u32::from(r.message_id()) == RADIO_STATUS_ID =>
                        {
                            Ok(())
                        }
                        mavlink::MAVLinkMessageRaw::V1(_) => Err(SignReject::Unsigned),
                    };
                    if let Err(why) = verdict {
                        out.sign_rejects[why as usize] += 1;
                        continue;
                    }
                }
                match MavMessage::parse(version, raw.message_id(), raw.payload()) {
                    Ok(msg) => out.frames.push(Frame::Message(header, msg)),
                    Err(_) if raw.message_id() == 76 || raw.message_id() == 75 => {
                        // COMMAND_LONG: param1..7 (28 bytes), command u16, target sys/comp;
                        // COMMAND_INT alike: param1..4, x, y, z (28 bytes), then the same.
                        let mut p = [0u8; 33];
                        let n = raw.payload().len().min(33);
                        p[..n].copy_from_slice(&raw.payload()[..n]);
                        out.frames.push(Frame::UnknownCommand {
                            header,
                            command: u16::from_le_bytes([p[28], p[29]]),
                            target_system: p[30],
                            target_component: p[31],
                        });
                    }
                    Err(_) => out.undecodable += 1,
                }
            }
            Err(MessageReadError::Io(_)) => break,
            Err(_) => out.undecodable += 1,
        }
    }
    out
}

/// How many CRC-valid MAVLink frames `bytes` holds, if it is nothing but whole frames end to
/// end; else what is wrong (for the fuzz targets' and tests' checks of what a node sends).
pub fn whole_frames(bytes: &[u8]) -> Result<usize, NotWholeFrames> {
    let mut reader = mavlink::MavlinkReader::new(bytes);
    let (mut covered, mut frames) = (0, 0);
    loop {
        match reader.read_any_raw_message::<MavMessage>() {
            Ok(raw) => {
                frames += 1;
                covered += match &raw {
                    mavlink::MAVLinkMessageRaw::V1(r) => r.raw_bytes().len(),
                    mavlink::MAVLinkMessageRaw::V2(r) => r.raw_bytes().len(),
                }
            }
            Err(MessageReadError::Io(_)) => break,
            Err(e) => return Err(NotWholeFrames::Broken(e.to_string())),
        }
    }
    if covered == bytes.len() {
        Ok(frames)
    } else {
        Err(NotWholeFrames::Outside(bytes.len() - covered))
    }
}

/// What is wrong with a datagram that should be whole frames ([`whole_frames`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NotWholeFrames {
    /// A frame that does not parse.
    #[error("a broken frame: {0}")]
    Broken(String),
    /// Bytes that belong to no frame.
    #[error("{0} bytes outside any frame")]
    Outside(usize),
}

/// Encodes one MAVLink 2 frame, appending it to `buf`.
pub fn encode_into(buf: &mut Vec<u8>, sysid: u8, compid: u8, seq: u8, msg: &MavMessage) {
    let header = MavHeader {
        system_id: u32::from(sysid),
        component_id: compid,
        sequence: seq,
    };
    // Writing into a Vec cannot fail.
    let _ = mavlink::write_v2_msg(buf, header, msg);
}

/// Encodes one MAVLink 2 frame.
pub fn encode(sysid: u8, compid: u8, seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut v = Vec::with_capacity(64);
    encode_into(&mut v, sysid, compid, seq, msg);
    v
}

/// A COMMAND_ACK (UNSUPPORTED) owed for a command number the dialect does not know
/// ([`Frame::UnknownCommand`]; the GCS endpoint queues them, [`encode_unsupported_ack`]
/// frames them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnsupportedAck {
    /// The MAV_CMD number.
    pub command: u16,
    /// Whom to answer.
    pub target_system: u8,
    /// Whom to answer.
    pub target_component: u8,
}

/// A COMMAND_ACK with result UNSUPPORTED for a command number the dialect cannot name:
/// encoded with a known command, then the command field (payload bytes 0..2) patched and
/// the CRC recomputed.
pub fn encode_unsupported_ack(sysid: u8, compid: u8, seq: u8, ack: &UnsupportedAck) -> Vec<u8> {
    use mavlink::dialects::common::{MavCmd, MavResult, COMMAND_ACK_DATA};
    let msg = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        result: MavResult::MAV_RESULT_UNSUPPORTED,
        progress: 0,
        result_param2: 0,
        target_system: ack.target_system,
        target_component: ack.target_component,
    });
    let mut b = encode(sysid, compid, seq, &msg);
    let len = b[1] as usize;
    if b.len() >= 10 + len + 2 && len >= 2 {
        b[10..12].copy_from_slice(&ack.command.to_le_bytes());
        let crc = mavlink::calculate_crc(&b[1..10 + len], MavMessage::extra_crc(77));
        b[10 + len..10 + len + 2].copy_from_slice(&crc.to_le_bytes());
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;
    use proptest::prelude::*;

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    #[test]
    fn heartbeat_frame_is_byte_exact() {
        let b = encode(1, 1, 7, &heartbeat());
        // STX, len 9, incompat 0, compat 0, seq 7, sys 1, comp 1, msgid 0 (3 bytes)
        assert_eq!(&b[..10], &[0xFD, 9, 0, 0, 7, 1, 1, 0, 0, 0]);
        // payload: custom_mode u32 LE = 0x00060000, type 2, autopilot 0, base 1, status 3, ver 3
        assert_eq!(&b[10..19], &[0, 0, 6, 0, 2, 0, 1, 3, 3]);
        assert_eq!(b.len(), 10 + 9 + 2);
    }

    #[test]
    fn several_frames_and_garbage_in_one_datagram() {
        let mut d = vec![0x55, 0xFD, 0x01];
        d.extend(encode(1, 1, 0, &heartbeat()));
        d.extend([0xFE, 0x00, 0xFF]);
        d.extend(encode(2, 3, 1, &heartbeat()));
        let out = decode(&d);
        assert_eq!(out.frames.len(), 2);
        match &out.frames[1] {
            Frame::Message(h, MavMessage::HEARTBEAT(_)) => {
                assert_eq!((h.system_id, h.component_id, h.sequence), (2, 3, 1))
            }
            f => panic!("{f:?}"),
        }
        // A corrupted CRC is not a frame.
        let mut bad = encode(1, 1, 0, &heartbeat());
        let n = bad.len();
        bad[n - 1] ^= 0xFF;
        assert!(decode(&bad).frames.is_empty());
    }

    #[test]
    fn unknown_command_numbers_are_surfaced() {
        let long = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        let int = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        for (msg, id) in [(long, 76), (int, 75)] {
            let mut b = encode(255, 190, 0, &msg);
            // Patch the command field (payload offset 28 in both) to 31999, fix the CRC.
            b[10 + 28..10 + 30].copy_from_slice(&31999u16.to_le_bytes());
            let len = b[1] as usize;
            let crc = mavlink::calculate_crc(&b[1..10 + len], MavMessage::extra_crc(id));
            b[10 + len..10 + len + 2].copy_from_slice(&crc.to_le_bytes());
            let out = decode(&b);
            assert_eq!(
                out.frames,
                vec![Frame::UnknownCommand {
                    header: MavHeader {
                        system_id: 255,
                        component_id: 190,
                        sequence: 0
                    },
                    command: 31999,
                    target_system: 1,
                    target_component: 1
                }],
                "message {id}"
            );
        }
    }

    #[test]
    fn unsupported_ack_carries_the_raw_command_number() {
        let ack = UnsupportedAck {
            command: 31999,
            target_system: 255,
            target_component: 190,
        };
        let b = encode_unsupported_ack(1, 1, 0, &ack);
        let len = b[1] as usize;
        // COMMAND_ACK (id 77): command u16, result u8, progress u8, result_param2 i32,
        // target system, target component.
        assert_eq!(&b[7..10], &[77, 0, 0]);
        assert_eq!(u16::from_le_bytes([b[10], b[11]]), 31999);
        assert_eq!(b[12], 3, "MAV_RESULT_UNSUPPORTED");
        assert_eq!(&b[18..20], &[255, 190]);
        let crc = mavlink::calculate_crc(&b[1..10 + len], MavMessage::extra_crc(77));
        assert_eq!(u16::from_le_bytes([b[10 + len], b[11 + len]]), crc);
    }

    #[test]
    fn garbage_undecodable_and_excess_frames_are_malformed() {
        let hb = encode(255, 190, 0, &crate::convert::gcs_heartbeat());
        assert_eq!(decode(&hb).malformed(hb.len()), 0);
        let junk = [0x11u8; 40];
        assert_eq!(
            decode(&junk).malformed(junk.len()),
            1,
            "a datagram of no frame"
        );
        assert_eq!(decode(&[]).malformed(0), 0);
        let mut many = Vec::new();
        for _ in 0..MAX_FRAMES_PER_DATAGRAM + 3 {
            many.extend_from_slice(&hb);
        }
        let d = decode(&many);
        assert_eq!(
            (d.frames.len(), d.malformed(many.len())),
            (MAX_FRAMES_PER_DATAGRAM, 3)
        );
    }

    proptest! {
        #[test]
        fn any_bytes_decode_without_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let out = decode(&bytes);
            prop_assert!(out.frames.len() <= MAX_FRAMES_PER_DATAGRAM);
        }
    }
}
