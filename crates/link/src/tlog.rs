//! MAVLink telemetry logs (`.tlog`), the format of MAVProxy, QGroundControl and
//! pymavlink: each frame as sent on the wire, preceded by its time as an 8-byte
//! big-endian count of microseconds since the Unix epoch.

use crate::MavHeader;
use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkMessageRaw, MavlinkReader, Message};
use std::io::{self, Write};

/// Writes frames to a `.tlog`.
pub struct TlogWriter<W: Write> {
    out: W,
    frames: u64,
}

impl<W: Write> TlogWriter<W> {
    /// A writer onto `out` (buffer it: every frame is a small write).
    pub fn new(out: W) -> Self {
        Self { out, frames: 0 }
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Writes one whole frame (as [`crate::codec::encode`] makes it) stamped `time_us`.
    pub fn frame(&mut self, time_us: u64, frame: &[u8]) -> io::Result<()> {
        self.out.write_all(&time_us.to_be_bytes())?;
        self.out.write_all(frame)?;
        self.frames += 1;
        Ok(())
    }

    /// Writes every CRC-valid frame of a datagram (garbage between or around them is not
    /// logged), each stamped `time_us`; returns how many.
    pub fn datagram(&mut self, time_us: u64, datagram: &[u8]) -> io::Result<usize> {
        let mut reader = MavlinkReader::new(datagram);
        let mut n = 0;
        for _ in 0..crate::codec::MAX_FRAMES_PER_DATAGRAM + 8 {
            match reader.read_any_raw_message::<MavMessage>() {
                Ok(raw) => {
                    self.frame(time_us, raw_bytes(&raw))?;
                    n += 1;
                }
                Err(mavlink::error::MessageReadError::Io(_)) => break,
                Err(_) => {}
            }
        }
        Ok(n)
    }

    /// Flushes the underlying writer.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

fn raw_bytes(raw: &MAVLinkMessageRaw) -> &[u8] {
    match raw {
        MAVLinkMessageRaw::V1(r) => r.raw_bytes(),
        MAVLinkMessageRaw::V2(r) => r.raw_bytes(),
    }
}

/// One decoded entry of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct TlogEntry {
    /// Its time stamp, µs since the Unix epoch.
    pub time_us: u64,
    /// Sender.
    pub header: MavHeader,
    /// The message.
    pub message: MavMessage,
}

/// MAVLink 2's start byte.
const MAGIC_V2: u8 = 0xFD;
/// MAVLink 1's start byte.
const MAGIC_V1: u8 = 0xFE;
/// A MAVLink 2 frame's bytes besides its payload: 10 of header, 2 of checksum.
const V2_OVERHEAD: usize = 12;
/// A MAVLink 2 signature's bytes (when the incompatibility flags' bit 0 is set).
const V2_SIGNATURE: usize = 13;
/// A MAVLink 1 frame's bytes besides its payload: 6 of header, 2 of checksum.
const V1_OVERHEAD: usize = 8;
/// A log entry's time stamp, bytes.
const STAMP: usize = 8;

/// The length of the frame that starts at `bytes[0]`, as its header says (`None` where no
/// start byte is, or the header is cut short).
fn frame_len_at(bytes: &[u8]) -> Option<usize> {
    match *bytes.first()? {
        MAGIC_V2 => {
            let len = usize::from(*bytes.get(1)?);
            let signed = bytes.get(2)? & 0x01 != 0;
            Some(V2_OVERHEAD + len + if signed { V2_SIGNATURE } else { 0 })
        }
        MAGIC_V1 => Some(V1_OVERHEAD + usize::from(*bytes.get(1)?)),
        _ => None,
    }
}

/// Reads a whole log: every entry whose frame is CRC-valid and known to the dialect, in
/// order. Damaged stretches (a truncated tail, foreign bytes) are skipped a byte at a
/// time until a time stamp and a frame line up again, as pymavlink does. Linear in the
/// log's length: at each offset only the one frame its header announces is checked.
pub fn read(bytes: &[u8]) -> Vec<TlogEntry> {
    read_counting(bytes).0
}

/// [`read`], and how many bytes it handed to the frame parser in all (at most a frame's
/// largest size per offset: the measure of its linearity that the tests check).
pub fn read_counting(bytes: &[u8]) -> (Vec<TlogEntry>, usize) {
    let mut out = Vec::new();
    let mut examined = 0usize;
    let mut p = 0usize;
    while p + STAMP < bytes.len() {
        let time_us = u64::from_be_bytes(bytes[p..p + STAMP].try_into().unwrap_or([0; 8]));
        let rest = &bytes[p + STAMP..];
        // The frame must start right after the time stamp, else this was no entry.
        let frame = frame_len_at(rest).and_then(|len| rest.get(..len));
        let Some(frame) = frame else {
            p += 1;
            continue;
        };
        examined += frame.len();
        let mut reader = MavlinkReader::new(frame);
        match reader.read_any_raw_message::<MavMessage>() {
            Ok(raw) if raw_bytes(&raw) == frame => {
                if let Ok(message) =
                    MavMessage::parse(raw.version(), raw.message_id(), raw.payload())
                {
                    out.push(TlogEntry {
                        time_us,
                        header: MavHeader {
                            system_id: raw.system_id(),
                            component_id: raw.component_id(),
                            sequence: raw.sequence(),
                        },
                        message,
                    });
                }
                p += STAMP + frame.len();
            }
            _ => p += 1,
        }
    }
    (out, examined)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::encode;
    use crate::convert;

    #[test]
    fn frames_round_trip_with_their_big_endian_stamps() {
        let mut buf = Vec::new();
        let mut w = TlogWriter::new(&mut buf);
        let a = encode(
            1,
            1,
            7,
            &convert::attitude(1234, [0.1, -0.2, 0.3], [0.0; 3]),
        );
        let b = encode(250, 1, 8, &convert::gcs_heartbeat());
        w.frame(1_700_000_000_000_001, &a).unwrap();
        // A datagram with garbage around two frames logs the two frames only.
        let mut d = vec![0xAA, 0x00];
        d.extend_from_slice(&b);
        d.extend_from_slice(&[1, 2, 3]);
        d.extend_from_slice(&a);
        assert_eq!(w.datagram(1_700_000_000_000_002, &d).unwrap(), 2);
        assert_eq!(w.frames(), 3);
        // The layout, byte for byte: stamp then frame.
        assert_eq!(&buf[..8], &1_700_000_000_000_001u64.to_be_bytes());
        assert_eq!(&buf[8..8 + a.len()], &a[..]);
        assert_eq!(buf.len(), 3 * 8 + 2 * a.len() + b.len());
        let log = read(&buf);
        assert_eq!(log.len(), 3);
        assert_eq!(log[0].time_us, 1_700_000_000_000_001);
        assert_eq!(log[1].header.system_id, 250);
        assert!(matches!(log[2].message, MavMessage::ATTITUDE(ref m) if m.time_boot_ms == 1234));
    }

    #[test]
    fn a_damaged_log_yields_what_is_intact() {
        let a = encode(1, 1, 0, &convert::attitude(5, [0.0; 3], [0.0; 3]));
        let mut buf = Vec::new();
        let mut w = TlogWriter::new(&mut buf);
        for t in 0..3u64 {
            w.frame(t, &a).unwrap();
        }
        // Corrupt the middle frame's payload (its CRC fails) and cut the tail.
        let mid = 8 + a.len() + 8 + 12;
        buf[mid] ^= 0xFF;
        buf.truncate(buf.len() - 5);
        let log = read(&buf);
        assert_eq!(log.len(), 1);
        assert_eq!(log[0].time_us, 0);
        assert!(read(&[0u8; 3]).is_empty());
    }

    /// The largest frame, bytes (a signed MAVLink 2 frame of 255 payload bytes).
    const MAX_FRAME: usize = V2_OVERHEAD + 255 + V2_SIGNATURE;

    #[test]
    fn signed_frames_are_read_whole() {
        use crate::signing::{SigningKey, SigningState};
        let mut st = SigningState::new(SigningKey::from_passphrase("k"), 1);
        let mut frame = Vec::new();
        let header = MavHeader {
            system_id: 7,
            component_id: 1,
            sequence: 3,
        };
        st.sign_into(&mut frame, header, &convert::gcs_heartbeat(), 1000);
        let mut buf = Vec::new();
        let mut w = TlogWriter::new(&mut buf);
        w.frame(42, &frame).unwrap();
        w.frame(43, &frame).unwrap();
        let log = read(&buf);
        assert_eq!(log.len(), 2);
        assert_eq!((log[1].time_us, log[1].header.system_id), (43, 7));
    }

    /// Hostile logs (a start byte at every offset, announcing the longest frame) cost the
    /// parser at most one frame's bytes per offset: linear, not a rescan to the end.
    #[test]
    fn start_bytes_everywhere_cost_one_frame_per_offset() {
        for fill in [0xFDu8, 0xFE] {
            let bytes = vec![fill; 40_000];
            let (log, examined) = read_counting(&bytes);
            assert!(log.is_empty());
            assert!(examined <= MAX_FRAME * bytes.len(), "{examined}");
        }
        let mut alternating = Vec::new();
        for _ in 0..10_000 {
            alternating.extend_from_slice(&[0xFD, 0xFF, 0x01]);
        }
        let (_, examined) = read_counting(&alternating);
        assert!(examined <= MAX_FRAME * alternating.len());
    }

    proptest::proptest! {
        /// Arbitrary bytes: no panic, bounded work.
        #[test]
        fn any_bytes_read_in_linear_work(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..4000)) {
            let (_, examined) = read_counting(&bytes);
            proptest::prop_assert!(examined <= MAX_FRAME * bytes.len());
        }

        /// Intact entries between arbitrary garbage are all found, in order.
        #[test]
        fn entries_survive_garbage_between_them(
            garbage in proptest::collection::vec(proptest::collection::vec(proptest::prelude::any::<u8>(), 0..64), 1..8)
        ) {
            let mut buf = Vec::new();
            let mut stamps = Vec::new();
            for (i, g) in garbage.iter().enumerate() {
                buf.extend_from_slice(g);
                let t = 1_000_000 + i as u64;
                let mut w = TlogWriter::new(&mut buf);
                w.frame(t, &encode(1, 1, i as u8, &convert::attitude(i as u32, [0.1; 3], [0.0; 3]))).unwrap();
                stamps.push(t);
            }
            let found: Vec<u64> = read(&buf)
                .iter()
                .filter(|e| matches!(e.message, MavMessage::ATTITUDE(_)) && e.header.system_id == 1)
                .map(|e| e.time_us)
                .collect();
            let mut it = found.iter();
            for t in &stamps {
                proptest::prop_assert!(it.any(|f| f == t), "entry {} lost: {:?}", t, found);
            }
        }
    }
}
