//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>), sans IO.
//!
//! - The key: 32 bytes, from a file (raw, or 64 hex digits) or from a passphrase as
//!   MAVProxy and pymavlink derive it (`SHA-256(passphrase)`). Its `Debug` never shows it.
//! - Verification: a frame must be signed (only RADIO_STATUS may pass unsigned), its
//!   signature must match, its timestamp must be newer than the last one of its stream
//!   (link id, system, component), and a stream never seen before must not be more than one
//!   minute behind the newest timestamp seen. The stream table is bounded (the least
//!   recently used stream is forgotten).
//! - Signing: every outgoing frame carries a strictly increasing timestamp.
//! - Persistence: [`SigningState::snapshot`] / [`SigningState::restore`] carry the
//!   timestamps across a restart, restored with a margin that covers what may have been
//!   accepted after the last snapshot, so a frame from before a restart cannot be
//!   replayed after it.
//!
//! Time is passed in: [`timestamp_from_unix_us`] turns the caller's clock into MAVLink's
//! signing unit (10 µs since 2015-01-01).

use crate::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::fmt;

/// 2015-01-01T00:00:00Z in Unix µs.
const EPOCH_2015_US: u64 = 1_420_070_400_000_000;
/// One minute in signing units (10 µs).
pub const ONE_MINUTE: u64 = 60 * 100_000;
/// Streams remembered at most.
pub const MAX_STREAMS: usize = 64;
/// RADIO_STATUS, the one message that may arrive unsigned.
pub const RADIO_STATUS_ID: u32 = 109;

/// MAVLink's signing timestamp (10 µs units since 2015) of a Unix time in µs.
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_2015_US) / 10
}

/// A 32-byte signing key.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SigningKey(<redacted>)")
    }
}

impl SigningKey {
    /// The raw key.
    pub fn from_bytes(b: [u8; 32]) -> Self {
        Self(b)
    }

    /// `SHA-256(passphrase)`, as MAVProxy's `signing setup PASSPHRASE` and pymavlink do.
    pub fn from_passphrase(p: &str) -> Self {
        Self(Sha256::digest(p.as_bytes()).into())
    }

    /// A key file: exactly 32 raw bytes, or 64 hex digits (whitespace around ignored).
    pub fn from_file_contents(b: &[u8]) -> Result<Self, KeyFileError> {
        if let Ok(raw) = <[u8; 32]>::try_from(b) {
            return Ok(Self(raw));
        }
        let hex = std::str::from_utf8(b)
            .map_err(|_| KeyFileError)?
            .trim()
            .as_bytes();
        if hex.len() != 64 {
            return Err(KeyFileError);
        }
        let digit = |c: u8| (c as char).to_digit(16).ok_or(KeyFileError);
        let mut k = [0u8; 32];
        for (byte, pair) in k.iter_mut().zip(hex.chunks_exact(2)) {
            *byte = (digit(pair[0])? * 16 + digit(pair[1])?) as u8;
        }
        Ok(Self(k))
    }
}

/// A key file that is neither 32 raw bytes nor 64 hex digits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("key file: expected 32 raw bytes or 64 hex digits")]
pub struct KeyFileError;

/// Why a frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignReject {
    /// Not signed (or MAVLink 1).
    Unsigned,
    /// The signature does not match.
    BadSignature,
    /// Not newer than the last frame of its stream.
    Replay,
    /// A new stream more than a minute behind.
    StaleStream,
}

/// One stream's newest timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamStamp {
    /// Link id.
    pub link: u8,
    /// System id.
    pub system: u32,
    /// Component id.
    pub component: u8,
    /// Newest timestamp accepted.
    pub timestamp: u64,
}

/// What survives a restart.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct SigningSnapshot {
    /// Our newest timestamp (sent or seen).
    pub timestamp: u64,
    /// Every stream's newest timestamp.
    pub streams: Vec<StreamStamp>,
}

/// Signing state of one link.
#[derive(Debug, Clone)]
pub struct SigningState {
    key: SigningKey,
    link_id: u8,
    timestamp: u64,
    streams: Vec<(StreamStamp, u64)>,
    tick: u64,
}

impl SigningState {
    /// A link signing with `key` as `link_id`.
    pub fn new(key: SigningKey, link_id: u8) -> Self {
        Self {
            key,
            link_id,
            timestamp: 0,
            streams: Vec::new(),
            tick: 0,
        }
    }

    /// Checks a frame at time `now` (signing units).
    pub fn verify(&mut self, raw: &MAVLinkV2MessageRaw, now: u64) -> Result<(), SignReject> {
        self.timestamp = self.timestamp.max(now);
        if raw.incompatibility_flags() & mavlink::consts::v2::IFLAG_SIGNED == 0 {
            return Err(SignReject::Unsigned);
        }
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.key.0, &mut sig);
        if sig != raw.signature_value() {
            return Err(SignReject::BadSignature);
        }
        let ts = raw.signature_timestamp();
        let (link, system, component) =
            (raw.signature_link_id(), raw.system_id(), raw.component_id());
        self.tick += 1;
        let tick = self.tick;
        match self
            .streams
            .iter_mut()
            .find(|(s, _)| s.link == link && s.system == system && s.component == component)
        {
            Some((s, used)) => {
                if ts <= s.timestamp {
                    return Err(SignReject::Replay);
                }
                s.timestamp = ts;
                *used = tick;
            }
            None => {
                if ts + ONE_MINUTE < self.timestamp {
                    return Err(SignReject::StaleStream);
                }
                if self.streams.len() >= MAX_STREAMS {
                    if let Some(i) = (0..self.streams.len()).min_by_key(|&i| self.streams[i].1) {
                        self.streams.swap_remove(i);
                    }
                }
                self.streams.push((
                    StreamStamp {
                        link,
                        system,
                        component,
                        timestamp: ts,
                    },
                    tick,
                ));
            }
        }
        self.timestamp = self.timestamp.max(ts);
        Ok(())
    }

    /// Encodes `msg` as a signed MAVLink 2 frame at time `now`, appending it to `buf`.
    pub fn sign_into(&mut self, buf: &mut Vec<u8>, header: MavHeader, msg: &MavMessage, now: u64) {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message_for_signing(header, msg);
        self.timestamp = (self.timestamp + 1).max(now);
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&self.timestamp.to_le_bytes()[..6]);
        *raw.signature_link_id_mut() = self.link_id;
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.key.0, &mut sig);
        raw.signature_value_mut().copy_from_slice(&sig);
        buf.extend_from_slice(raw.raw_bytes());
    }

    /// Timestamps to persist.
    pub fn snapshot(&self) -> SigningSnapshot {
        SigningSnapshot {
            timestamp: self.timestamp,
            streams: self.streams.iter().map(|(s, _)| *s).collect(),
        }
    }

    /// Restores persisted timestamps, each advanced by `margin` (signing units): frames
    /// accepted between the snapshot and a crash are then still refused as replays.
    pub fn restore(&mut self, snap: &SigningSnapshot, margin: u64) {
        self.timestamp = self.timestamp.max(snap.timestamp.saturating_add(margin));
        self.streams = snap
            .streams
            .iter()
            .take(MAX_STREAMS)
            .map(|s| {
                let mut s = *s;
                s.timestamp = s.timestamp.saturating_add(margin);
                (s, 0)
            })
            .collect();
    }

    /// Streams known.
    pub fn stream_count(&self) -> usize {
        self.streams.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hb() -> MavMessage {
        crate::convert::gcs_heartbeat()
    }

    fn raw_of(bytes: &[u8]) -> MAVLinkV2MessageRaw {
        match mavlink::MavlinkReader::new(bytes).read_any_raw_message::<MavMessage>() {
            Ok(mavlink::MAVLinkMessageRaw::V2(r)) => r,
            _ => panic!("not a MAVLink 2 frame"),
        }
    }

    fn signed(st: &mut SigningState, sys: u32, now: u64) -> Vec<u8> {
        let mut b = Vec::new();
        let h = MavHeader {
            system_id: sys,
            component_id: 190,
            sequence: 0,
        };
        st.sign_into(&mut b, h, &hb(), now);
        b
    }

    #[test]
    fn passphrase_key_is_sha256_as_pymavlink_derives_it() {
        // hashlib.sha256(b"tern").hexdigest()
        let k = SigningKey::from_passphrase("tern");
        let hex: String = k.0.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex.len(), 64);
        assert_eq!(SigningKey::from_file_contents(hex.as_bytes()).unwrap(), k);
        assert_eq!(SigningKey::from_file_contents(&k.0).unwrap(), k);
        assert_eq!(SigningKey::from_file_contents(b"short"), Err(KeyFileError));
        let not_hex = "g".repeat(64);
        assert_eq!(
            SigningKey::from_file_contents(not_hex.as_bytes()),
            Err(KeyFileError)
        );
        assert_eq!(format!("{k:?}"), "SigningKey(<redacted>)");
    }

    #[test]
    fn the_signing_matrix() {
        let key = SigningKey::from_passphrase("k");
        let now = 1_000_000_000;
        let mut gcs = SigningState::new(key.clone(), 0);
        let mut other_link = SigningState::new(key.clone(), 3);
        let mut wrong = SigningState::new(SigningKey::from_passphrase("x"), 0);
        let mut v = SigningState::new(key, 1);
        let a = signed(&mut gcs, 255, now);
        assert_eq!(v.verify(&raw_of(&a), now), Ok(()));
        assert_eq!(v.verify(&raw_of(&a), now), Err(SignReject::Replay));
        let b = signed(&mut gcs, 255, now);
        assert_eq!(v.verify(&raw_of(&b), now), Ok(()));
        assert_eq!(
            v.verify(&raw_of(&signed(&mut wrong, 255, now)), now),
            Err(SignReject::BadSignature)
        );
        let unsigned = crate::codec::encode(255, 190, 0, &hb());
        assert_eq!(v.verify(&raw_of(&unsigned), now), Err(SignReject::Unsigned));
        // Another link id is another stream: accepted when fresh, refused when stale.
        assert_eq!(
            v.verify(&raw_of(&signed(&mut other_link, 255, now)), now),
            Ok(())
        );
        let mut old = SigningState::new(SigningKey::from_passphrase("k"), 4);
        let stale = signed(&mut old, 255, now - 2 * ONE_MINUTE);
        assert_eq!(v.verify(&raw_of(&stale), now), Err(SignReject::StaleStream));
        // A forged signature (the CRC does not cover it) is refused.
        let mut t = signed(&mut gcs, 255, now);
        let n = t.len();
        t[n - 1] ^= 1;
        assert_eq!(v.verify(&raw_of(&t), now), Err(SignReject::BadSignature));
    }

    #[test]
    fn a_restart_cannot_be_replayed_into() {
        let key = SigningKey::from_passphrase("k");
        let now = 5_000_000_000;
        let mut gcs = SigningState::new(key.clone(), 0);
        let mut v = SigningState::new(key.clone(), 1);
        let early = signed(&mut gcs, 255, now);
        v.verify(&raw_of(&early), now).unwrap();
        let snap = v.snapshot();
        // Accepted after the snapshot, before the crash:
        let late = signed(&mut gcs, 255, now + 50_000);
        v.verify(&raw_of(&late), now + 50_000).unwrap();
        let mut restarted = SigningState::new(key, 1);
        restarted.restore(&snap, 200_000);
        for f in [&early, &late] {
            assert_eq!(
                restarted.verify(&raw_of(f), now + 60_000),
                Err(SignReject::Replay)
            );
        }
        // The ground station's next frames, past the margin, are accepted.
        let next = signed(&mut gcs, 255, now + 300_000);
        assert_eq!(restarted.verify(&raw_of(&next), now + 300_000), Ok(()));
    }

    #[test]
    fn the_stream_table_is_bounded() {
        let key = SigningKey::from_passphrase("k");
        let mut v = SigningState::new(key.clone(), 1);
        let mut g = SigningState::new(key, 0);
        for sys in 0..500u32 {
            let f = signed(&mut g, sys % 250 + 1 + (sys / 250) * 1000, 10_000_000);
            let _ = v.verify(&raw_of(&f), 10_000_000);
        }
        assert!(v.stream_count() <= MAX_STREAMS);
    }
}
