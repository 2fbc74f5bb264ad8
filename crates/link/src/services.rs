//! The MAVLink services a ground station tries on connect that an attitude-only vehicle
//! does not offer, answered as each protocol asks so the station moves on at once instead
//! of waiting out its timeouts:
//!
//! - **File transfer** (FILE_TRANSFER_PROTOCOL): nothing is served. Every request gets a
//!   NAK (`FileNotFound` for what names a file, `UnknownCommand` for the rest), sessions
//!   close with an ACK. MAVProxy tries `@PARAM/param.pck` first and falls back to
//!   PARAM_REQUEST_LIST on the NAK.
//! - **Missions, fences, rally points**: every list is empty (MISSION_COUNT 0 for the
//!   type asked), an upload is refused with MISSION_ACK `MAV_MISSION_UNSUPPORTED`, clearing
//!   is accepted (there is nothing to clear), a request for an item of an empty list is an
//!   invalid sequence.
//! - **Home position**: the vehicle flies attitude only and does not move, so home is the
//!   local origin; there is no global position (latitude, longitude and altitude 0) and no
//!   surface orientation (q NaN, as the message defines for "unknown").

// Older stations still speak the deprecated MISSION_ITEM and MISSION_REQUEST; a vehicle
// must still answer them.
#![allow(deprecated)]

use mavlink::dialects::common::*;
use mavlink::MavHeader;

/// FTP opcodes (the header's `opcode` byte) this module tells apart.
mod op {
    pub const TERMINATE_SESSION: u8 = 1;
    pub const RESET_SESSIONS: u8 = 2;
    pub const LIST_DIRECTORY: u8 = 3;
    pub const OPEN_FILE_RO: u8 = 4;
    pub const READ_FILE: u8 = 5;
    pub const REMOVE_FILE: u8 = 8;
    pub const OPEN_FILE_WO: u8 = 11;
    pub const CALC_FILE_CRC32: u8 = 14;
    pub const BURST_READ_FILE: u8 = 15;
    pub const ACK: u8 = 128;
    pub const NAK: u8 = 129;
}

/// FTP error codes (the first data byte of a NAK).
mod err {
    pub const INVALID_SESSION: u8 = 4;
    pub const UNKNOWN_COMMAND: u8 = 7;
    pub const FILE_NOT_FOUND: u8 = 10;
}

/// Bytes of the FTP header inside the 251-byte payload.
const FTP_HEADER: usize = 12;

/// The answer to one FILE_TRANSFER_PROTOCOL request from `h`, or nothing for what is
/// itself an answer (an ACK or NAK some other node sent).
pub fn ftp_reply(h: &MavHeader, req: &FILE_TRANSFER_PROTOCOL_DATA) -> Option<MavMessage> {
    let p = &req.payload;
    let seq = u16::from_le_bytes([p[0], p[1]]);
    let session = p[2];
    let opcode = p[3];
    let (reply, error) = match opcode {
        op::ACK | op::NAK => return None,
        op::TERMINATE_SESSION | op::RESET_SESSIONS => (op::ACK, None),
        op::LIST_DIRECTORY
        | op::OPEN_FILE_RO
        | op::OPEN_FILE_WO
        | op::REMOVE_FILE
        | op::CALC_FILE_CRC32 => (op::NAK, Some(err::FILE_NOT_FOUND)),
        op::READ_FILE | op::BURST_READ_FILE => (op::NAK, Some(err::INVALID_SESSION)),
        _ => (op::NAK, Some(err::UNKNOWN_COMMAND)),
    };
    let mut payload = [0u8; 251];
    payload[..2].copy_from_slice(&seq.wrapping_add(1).to_le_bytes());
    payload[2] = session;
    payload[3] = reply;
    payload[4] = u8::from(error.is_some()); // data size
    payload[5] = opcode; // the request this answers
    if let Some(e) = error {
        payload[FTP_HEADER] = e;
    }
    Some(MavMessage::FILE_TRANSFER_PROTOCOL(
        FILE_TRANSFER_PROTOCOL_DATA {
            target_network: 0,
            target_system: h.system_id as u8,
            target_component: h.component_id,
            payload,
        },
    ))
}

fn mission_ack(
    h: &MavHeader,
    mission_type: MavMissionType,
    result: MavMissionResult,
) -> MavMessage {
    MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: h.system_id as u8,
        target_component: h.component_id,
        mavtype: result,
        mission_type,
        opaque_id: 0,
    })
}

/// The answer to a mission-protocol message from `h` (already checked to be addressed to
/// the vehicle), if it is one; `None` for messages of other protocols.
pub fn mission_reply(h: &MavHeader, msg: &MavMessage) -> Option<MavMessage> {
    use MavMissionResult::*;
    Some(match msg {
        MavMessage::MISSION_REQUEST_LIST(r) => MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 0,
            target_system: h.system_id as u8,
            target_component: h.component_id,
            mission_type: r.mission_type,
            opaque_id: 0,
        }),
        MavMessage::MISSION_COUNT(c) => mission_ack(h, c.mission_type, MAV_MISSION_UNSUPPORTED),
        MavMessage::MISSION_ITEM_INT(i) => mission_ack(h, i.mission_type, MAV_MISSION_UNSUPPORTED),
        MavMessage::MISSION_ITEM(i) => mission_ack(h, i.mission_type, MAV_MISSION_UNSUPPORTED),
        MavMessage::MISSION_WRITE_PARTIAL_LIST(w) => {
            mission_ack(h, w.mission_type, MAV_MISSION_UNSUPPORTED)
        }
        MavMessage::MISSION_CLEAR_ALL(c) => mission_ack(h, c.mission_type, MAV_MISSION_ACCEPTED),
        MavMessage::MISSION_REQUEST_INT(r) => {
            mission_ack(h, r.mission_type, MAV_MISSION_INVALID_SEQUENCE)
        }
        MavMessage::MISSION_REQUEST(r) => {
            mission_ack(h, r.mission_type, MAV_MISSION_INVALID_SEQUENCE)
        }
        MavMessage::MISSION_REQUEST_PARTIAL_LIST(r) => {
            mission_ack(h, r.mission_type, MAV_MISSION_INVALID_SEQUENCE)
        }
        _ => return None,
    })
}

/// The target a mission-protocol message is addressed to, if it is one.
pub fn mission_target(msg: &MavMessage) -> Option<(u8, u8)> {
    Some(match msg {
        MavMessage::MISSION_REQUEST_LIST(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_COUNT(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_ITEM_INT(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_ITEM(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_WRITE_PARTIAL_LIST(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_CLEAR_ALL(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_REQUEST_INT(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_REQUEST(m) => (m.target_system, m.target_component),
        MavMessage::MISSION_REQUEST_PARTIAL_LIST(m) => (m.target_system, m.target_component),
        _ => return None,
    })
}

/// HOME_POSITION of a vehicle that flies attitude only: the local origin, no global
/// position, no surface orientation.
pub fn home_position(now_us: u64) -> MavMessage {
    MavMessage::HOME_POSITION(HOME_POSITION_DATA {
        latitude: 0,
        longitude: 0,
        altitude: 0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        q: [f32::NAN; 4],
        approach_x: 0.0,
        approach_y: 0.0,
        approach_z: 0.0,
        time_usec: now_us,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        }
    }

    fn ftp(seq: u16, session: u8, opcode: u8, data: &[u8]) -> FILE_TRANSFER_PROTOCOL_DATA {
        let mut payload = [0u8; 251];
        payload[..2].copy_from_slice(&seq.to_le_bytes());
        payload[2] = session;
        payload[3] = opcode;
        payload[4] = data.len() as u8;
        payload[FTP_HEADER..FTP_HEADER + data.len()].copy_from_slice(data);
        FILE_TRANSFER_PROTOCOL_DATA {
            target_network: 0,
            target_system: 1,
            target_component: 1,
            payload,
        }
    }

    fn parse(m: MavMessage) -> (u16, u8, u8, u8, u8, u8, u8, u8) {
        let MavMessage::FILE_TRANSFER_PROTOCOL(f) = m else {
            panic!("{m:?}")
        };
        assert_eq!((f.target_system, f.target_component), (255, 190));
        let p = f.payload;
        (
            u16::from_le_bytes([p[0], p[1]]),
            p[2],
            p[3],
            p[4],
            p[5],
            p[6],
            p[7],
            p[FTP_HEADER],
        )
    }

    /// The reply MAVProxy's parameter download waits for: its OpenFileRO of
    /// `@PARAM/param.pck` is refused at once, as the answer to that request (its sequence
    /// number plus one, its session, req_opcode = OpenFileRO).
    #[test]
    fn opening_any_file_is_a_nak_file_not_found() {
        let name = b"@PARAM/param.pck?withdefaults=1";
        let r = parse(ftp_reply(&header(), &ftp(41, 3, op::OPEN_FILE_RO, name)).unwrap());
        assert_eq!(
            r,
            (
                42,
                3,
                op::NAK,
                1,
                op::OPEN_FILE_RO,
                0,
                0,
                err::FILE_NOT_FOUND
            )
        );
    }

    #[test]
    fn sessions_close_with_an_ack_and_unknown_opcodes_are_unknown_commands() {
        let r = parse(ftp_reply(&header(), &ftp(u16::MAX, 0, op::TERMINATE_SESSION, &[])).unwrap());
        assert_eq!((r.0, r.2, r.3, r.4), (0, op::ACK, 0, op::TERMINATE_SESSION));
        let r = parse(ftp_reply(&header(), &ftp(5, 0, 200, &[])).unwrap());
        assert_eq!((r.2, r.4, r.7), (op::NAK, 200, err::UNKNOWN_COMMAND));
        let r = parse(ftp_reply(&header(), &ftp(5, 0, op::BURST_READ_FILE, &[])).unwrap());
        assert_eq!((r.2, r.7), (op::NAK, err::INVALID_SESSION));
        // Answers are never answered (two vehicles on one link would ping-pong).
        assert!(ftp_reply(&header(), &ftp(5, 0, op::NAK, &[])).is_none());
        assert!(ftp_reply(&header(), &ftp(5, 0, op::ACK, &[])).is_none());
    }

    #[test]
    fn every_list_is_empty_and_uploads_are_unsupported() {
        for t in [
            MavMissionType::MAV_MISSION_TYPE_MISSION,
            MavMissionType::MAV_MISSION_TYPE_FENCE,
            MavMissionType::MAV_MISSION_TYPE_RALLY,
        ] {
            let req = MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
                mission_type: t,
            });
            assert_eq!(mission_target(&req), Some((1, 1)));
            let MavMessage::MISSION_COUNT(c) = mission_reply(&header(), &req).unwrap() else {
                panic!()
            };
            assert_eq!((c.count, c.mission_type, c.target_system), (0, t, 255));
            let up = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                count: 3,
                target_system: 1,
                target_component: 1,
                mission_type: t,
                opaque_id: 0,
            });
            let MavMessage::MISSION_ACK(a) = mission_reply(&header(), &up).unwrap() else {
                panic!()
            };
            assert_eq!(a.mavtype, MavMissionResult::MAV_MISSION_UNSUPPORTED);
            assert_eq!(a.mission_type, t);
        }
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        assert!(mission_reply(&header(), &hb).is_none());
        assert!(mission_target(&hb).is_none());
    }
}
