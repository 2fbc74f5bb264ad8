//! Every frame one sender sends: its system and component id, its sequence number and, on
//! a signed link, the signature. The daemons and the harness hold one per link and never
//! build a header themselves.

use crate::signing::SigningState;
use crate::MavMessage;
use mavlink::MavHeader;

/// One sender's frames ([`Outbox::encode_into`]).
#[derive(Debug, Clone)]
pub struct Outbox {
    system_id: u8,
    component_id: u8,
    sequence: u8,
}

impl Outbox {
    /// A sender with these ids, its sequence from 0.
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self {
            system_id,
            component_id,
            sequence: 0,
        }
    }

    /// The system id frames go out with.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    /// The component id frames go out with.
    pub fn component_id(&self) -> u8 {
        self.component_id
    }

    /// Appends `msg` as one MAVLink 2 frame to `buf` with the next sequence number, signed
    /// with `signing` at `sign_now` (MAVLink signing units) where given.
    pub fn encode_into(
        &mut self,
        buf: &mut Vec<u8>,
        msg: &MavMessage,
        signing: Option<(&mut SigningState, u64)>,
    ) {
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        match signing {
            Some((st, now)) => st.sign_into(buf, header, msg, now),
            None => crate::codec::encode_into(
                buf,
                self.system_id,
                self.component_id,
                self.sequence,
                msg,
            ),
        }
        self.sequence = self.sequence.wrapping_add(1);
    }

    /// A COMMAND_ACK UNSUPPORTED for a command number the dialect cannot name
    /// ([`crate::codec::encode_unsupported_ack`]), as one unsigned frame.
    pub fn encode_unsupported_ack(&mut self, ack: &crate::codec::UnsupportedAck) -> Vec<u8> {
        let d = crate::codec::encode_unsupported_ack(
            self.system_id,
            self.component_id,
            self.sequence,
            ack,
        );
        self.sequence = self.sequence.wrapping_add(1);
        d
    }

    /// `msg` as one unsigned frame.
    pub fn encode(&mut self, msg: &MavMessage) -> Vec<u8> {
        let mut v = Vec::with_capacity(64);
        self.encode_into(&mut v, msg, None);
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{decode, decode_with, Frame};
    use crate::signing::SigningKey;

    #[test]
    fn frames_carry_the_ids_and_a_sequence_that_wraps_and_signed_ones_verify() {
        let mut out = Outbox::new(7, 42);
        let msg = crate::convert::tick(1234);
        let mut seen = Vec::new();
        for _ in 0..300 {
            for f in decode(&out.encode(&msg)).frames {
                let Frame::Message(h, _) = f else { panic!() };
                assert_eq!((h.system_id, h.component_id), (7, 42));
                seen.push(h.sequence);
            }
        }
        assert_eq!(seen.len(), 300);
        assert!(
            seen.windows(2).all(|w| w[1] == w[0].wrapping_add(1)),
            "{seen:?}"
        );
        let key = SigningKey::from_passphrase("outbox");
        let mut tx = SigningState::new(key.clone(), 3);
        let mut d = Vec::new();
        out.encode_into(&mut d, &msg, Some((&mut tx, 1_000)));
        let mut rx = SigningState::new(key, 0);
        let got = decode_with(&d, Some(&mut rx), 1_000);
        assert_eq!(got.frames.len(), 1, "{got:?}");
        let mut wrong = SigningState::new(SigningKey::from_passphrase("other"), 0);
        assert!(decode_with(&d, Some(&mut wrong), 1_000).frames.is_empty());
    }
}
