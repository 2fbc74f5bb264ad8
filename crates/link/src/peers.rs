//! The ground stations we talk to: a bounded table that forgets silent peers.
//!
//! When it is full a newcomer takes the slot of a peer that has gone quiet (nothing for
//! [`QUIET_US`]), never of one that is talking, so a crowd of chatty sockets cannot push
//! out a ground station that is flying the vehicle. A station (a GCS heartbeat, a setpoint,
//! a command, a parameter or mission request) may also take the slot of the stalest peer
//! that is no station, however chatty. Where every slot holds a talking station the
//! newcomer is not learned (it can still command us; it gets no telemetry until a slot
//! frees): on an unsigned link, first come first served, and signing keeps strangers out.

use std::net::SocketAddr;

/// A learned peer silent this long (µs) may give up its slot to a newcomer.
pub const QUIET_US: u64 = 2_000_000;

/// What a datagram showed its sender to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerKind {
    /// A ground station: a GCS heartbeat, or a message a ground station sends us.
    Station,
    /// Anything else that decoded.
    Other,
}

impl PeerKind {
    /// What the frames of one datagram show their sender to be.
    // MAVProxy and QGroundControl still send the deprecated REQUEST_DATA_STREAM.
    #[allow(deprecated)]
    pub fn of(frames: &[crate::codec::Frame]) -> PeerKind {
        use crate::codec::Frame;
        use mavlink::dialects::common::{MavMessage as M, MavType};
        let station = frames.iter().any(|f| match f {
            Frame::UnknownCommand { .. } => true,
            Frame::Message(_, m) => {
                matches!(
                    m,
                    M::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_GCS
                ) || matches!(
                    m,
                    M::SET_ATTITUDE_TARGET(_)
                        | M::COMMAND_LONG(_)
                        | M::COMMAND_INT(_)
                        | M::PARAM_SET(_)
                        | M::PARAM_REQUEST_LIST(_)
                        | M::PARAM_REQUEST_READ(_)
                        | M::MISSION_REQUEST_LIST(_)
                        | M::REQUEST_DATA_STREAM(_)
                )
            }
        });
        if station {
            PeerKind::Station
        } else {
            PeerKind::Other
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Peer {
    addr: SocketAddr,
    heard_us: u64,
    station: bool,
}

/// Peers that sent valid MAVLink recently, plus the configured ones (which never expire).
#[derive(Debug, Clone)]
pub struct PeerTable {
    fixed: Vec<SocketAddr>,
    learned: Vec<Peer>,
    capacity: usize,
    expiry_us: u64,
    refused: u64,
}

impl PeerTable {
    /// A table with `fixed` peers, room for `capacity` learned ones, which expire after
    /// `expiry_us` without a valid message.
    pub fn new(fixed: Vec<SocketAddr>, capacity: usize, expiry_us: u64) -> Self {
        Self {
            fixed,
            learned: Vec::with_capacity(capacity),
            capacity,
            expiry_us,
            refused: 0,
        }
    }

    /// Records a valid message from `addr` at `now_us`; `kind` says what it showed the
    /// sender to be. Returns whether `addr` is (now) in the table. Call only after a frame
    /// decoded: garbage never gets a peer in.
    pub fn heard(&mut self, addr: SocketAddr, kind: PeerKind, now_us: u64) -> bool {
        if self.fixed.contains(&addr) {
            return true;
        }
        let station = kind == PeerKind::Station;
        if let Some(p) = self.learned.iter_mut().find(|p| p.addr == addr) {
            p.heard_us = now_us;
            p.station |= station;
            return true;
        }
        let newcomer = Peer {
            addr,
            heard_us: now_us,
            station,
        };
        if self.learned.len() < self.capacity {
            self.learned.push(newcomer);
            return true;
        }
        let quiet = |p: &Peer| now_us.saturating_sub(p.heard_us) >= QUIET_US;
        let slot = self
            .learned
            .iter_mut()
            .filter(|p| quiet(p) || (station && !p.station))
            .min_by_key(|p| (p.station, p.heard_us));
        match slot {
            Some(p) => {
                *p = newcomer;
                true
            }
            None => {
                self.refused += 1;
                false
            }
        }
    }

    /// Forgets learned peers silent for longer than the expiry.
    pub fn expire(&mut self, now_us: u64) {
        let e = self.expiry_us;
        self.learned
            .retain(|p| now_us.saturating_sub(p.heard_us) <= e);
    }

    /// Everyone to send to: fixed peers, then learned ones.
    pub fn targets(&self) -> impl Iterator<Item = SocketAddr> + '_ {
        self.fixed
            .iter()
            .copied()
            .chain(self.learned.iter().map(|p| p.addr))
    }

    /// Number of learned peers.
    pub fn learned_len(&self) -> usize {
        self.learned.len()
    }

    /// Newcomers not learned because every slot held a talking peer.
    pub fn refused(&self) -> u64 {
        self.refused
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a(p: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], p))
    }

    const O: PeerKind = PeerKind::Other;
    const S: PeerKind = PeerKind::Station;

    #[test]
    fn bounded_and_expiring() {
        let mut t = PeerTable::new(vec![a(14550)], 2, 10_000_000);
        t.heard(a(1), O, 0);
        t.heard(a(2), O, 10);
        // Both still talking: no room for a third.
        assert!(!t.heard(a(3), O, 20));
        // a(1) quiet for 2 s: replaced by the newcomer.
        t.heard(a(2), O, QUIET_US);
        assert!(t.heard(a(3), O, QUIET_US + 1));
        t.heard(a(14550), O, QUIET_US); // fixed: not learned again
        let v: Vec<_> = t.targets().collect();
        assert_eq!(v, vec![a(14550), a(3), a(2)]);
        t.heard(a(2), O, 9_000_000);
        t.expire(12_500_000);
        let v: Vec<_> = t.targets().collect();
        assert_eq!(v, vec![a(14550), a(2)]);
        for p in 100..10_000 {
            t.heard(a(p), O, 12_500_000);
        }
        assert_eq!(t.learned_len(), 2);
    }

    #[test]
    fn a_crowd_of_chatty_sockets_cannot_push_out_a_talking_station() {
        let mut t = PeerTable::new(vec![], 16, 10_000_000);
        let gcs = a(14550);
        t.heard(gcs, S, 0);
        let mut now = 0;
        // 16 sockets chattering (any kind) round after round, the station talking at 20 Hz.
        for round in 0..200u64 {
            now = round * 50_000;
            t.heard(gcs, S, now);
            for k in 0..16 {
                t.heard(
                    a(20_000 + k),
                    if k % 2 == 0 { S } else { O },
                    now + 1 + k as u64,
                );
            }
            assert!(t.targets().any(|p| p == gcs), "evicted in round {round}");
        }
        assert!(t.refused() > 0);
        // A station arriving into a table full of non-stations takes a slot at once.
        let mut u = PeerTable::new(vec![], 4, 10_000_000);
        for k in 0..4 {
            u.heard(a(30_000 + k), O, now);
        }
        assert!(u.heard(gcs, S, now + 1));
        assert!(u.targets().any(|p| p == gcs));
    }
}
