//! The ground stations we talk to: a bounded table that forgets silent peers.

use std::net::SocketAddr;

/// Peers that sent valid MAVLink recently, plus the configured ones (which never expire).
#[derive(Debug, Clone)]
pub struct PeerTable {
    fixed: Vec<SocketAddr>,
    learned: Vec<(SocketAddr, u64)>,
    capacity: usize,
    expiry_us: u64,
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
        }
    }

    /// Records a valid message from `addr` at `now_us`. When the table is full the peer
    /// heard from longest ago is replaced. Call only after a frame decoded: garbage never
    /// gets a peer in.
    pub fn heard(&mut self, addr: SocketAddr, now_us: u64) {
        if self.fixed.contains(&addr) {
            return;
        }
        if let Some(p) = self.learned.iter_mut().find(|p| p.0 == addr) {
            p.1 = now_us;
            return;
        }
        if self.learned.len() < self.capacity {
            self.learned.push((addr, now_us));
        } else if let Some(oldest) = self.learned.iter_mut().min_by_key(|p| p.1) {
            *oldest = (addr, now_us);
        }
    }

    /// Forgets learned peers silent for longer than the expiry.
    pub fn expire(&mut self, now_us: u64) {
        let e = self.expiry_us;
        self.learned.retain(|p| now_us.saturating_sub(p.1) <= e);
    }

    /// Everyone to send to: fixed peers, then learned ones.
    pub fn targets(&self) -> impl Iterator<Item = SocketAddr> + '_ {
        self.fixed
            .iter()
            .copied()
            .chain(self.learned.iter().map(|p| p.0))
    }

    /// Number of learned peers.
    pub fn learned_len(&self) -> usize {
        self.learned.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a(p: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], p))
    }

    #[test]
    fn bounded_and_expiring() {
        let mut t = PeerTable::new(vec![a(14550)], 2, 1_000_000);
        t.heard(a(1), 0);
        t.heard(a(2), 10);
        t.heard(a(3), 20); // replaces a(1), the stalest
        t.heard(a(14550), 30); // fixed: not learned again
        let v: Vec<_> = t.targets().collect();
        assert_eq!(v, vec![a(14550), a(3), a(2)]);
        t.heard(a(2), 900_000);
        t.expire(1_500_000);
        let v: Vec<_> = t.targets().collect();
        assert_eq!(v, vec![a(14550), a(2)]);
        for p in 100..10_000 {
            t.heard(a(p), 1_500_000);
        }
        assert_eq!(t.learned_len(), 2);
    }
}
