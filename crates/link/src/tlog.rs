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

/// Reads a whole log: every entry whose frame is CRC-valid and known to the dialect, in
/// order. Damaged stretches (a truncated tail, foreign bytes) are skipped a byte at a
/// time until a time stamp and a frame line up again, as pymavlink does.
pub fn read(bytes: &[u8]) -> Vec<TlogEntry> {
    let mut out = Vec::new();
    let mut p = 0usize;
    while p + 8 < bytes.len() {
        let time_us = u64::from_be_bytes(bytes[p..p + 8].try_into().unwrap_or([0; 8]));
        let rest = &bytes[p + 8..];
        let mut reader = MavlinkReader::new(rest);
        match reader.read_any_raw_message::<MavMessage>() {
            // The frame must start right after the time stamp, else this was no entry.
            Ok(raw) if rest.starts_with(raw_bytes(&raw)) => {
                let len = raw_bytes(&raw).len();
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
                p += 8 + len;
            }
            _ => p += 1,
        }
    }
    out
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
}
