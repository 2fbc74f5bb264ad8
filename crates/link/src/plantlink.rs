//! Who the autopilot takes its samples from: the plant link's peer, its clock and its
//! restarts, without I/O (the daemon hands in each sample's source, system id and time,
//! and its own clock).
//!
//! - Only the plant's system id ([`crate::PLANT_SYSID`]) is taken, and only from one peer
//!   at a time: the one configured, or the first that sends. While that peer is alive
//!   (heard within [`PEER_SILENCE_US`]) anyone else is refused and counted, so a spoofer
//!   cannot steer the estimate, nor make the vehicle think its sensor restarted.
//! - A peer silent for that long is gone (a plant killed and started again gets a new
//!   port): the next sender becomes the peer, and that is a restart.
//! - A sample from the same peer whose clock is more than [`PLANT_RESTART_US`] behind the
//!   last one's is a restart too (a plant started again on the same port); one that is
//!   merely older than the last (reordered, duplicated) is refused as stale.

use std::net::SocketAddr;

/// A sample this far (µs) behind the last one means the plant started again.
pub const PLANT_RESTART_US: u64 = 1_000_000;

/// A peer not heard from for this long (µs, the daemon's clock) may be replaced.
pub const PEER_SILENCE_US: u64 = 500_000;

/// What to do with one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleVerdict {
    /// Take it; `restarted`: the plant started again (forget its clock and what was
    /// estimated from it).
    Accept {
        /// Whether this sample begins a new plant run.
        restarted: bool,
    },
    /// Older than the last one taken (reordered or duplicated): drop it.
    Stale,
    /// Not from the plant link's peer, or not the plant's system id: refuse it.
    Foreign,
}

/// What to do with one lockstep tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickVerdict {
    /// Answer it; `restarted`: it is a new plant's first word (forget the old plant's
    /// clock, its ticks and what was estimated from it).
    Answer {
        /// Whether this tick begins a new plant run.
        restarted: bool,
    },
    /// Not from the plant link's peer, or not the plant's system id: refuse it.
    Foreign,
}

/// Counts of what the plant link refused.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlantLinkStats {
    /// Samples or ticks from another address or system id than the peer's.
    pub foreign: u64,
    /// Samples older than the last one taken.
    pub stale: u64,
    /// Restarts seen (a new peer after silence, or the clock far back).
    pub restarts: u64,
}

/// The plant link's peer and clock.
#[derive(Debug, Clone)]
pub struct PlantLink {
    pinned: Option<SocketAddr>,
    peer: Option<SocketAddr>,
    heard_us: u64,
    last_sample_us: Option<u64>,
    stats: PlantLinkStats,
}

impl PlantLink {
    /// A link that takes its peer from the first sender, or only ever `pinned`.
    pub fn new(pinned: Option<SocketAddr>) -> Self {
        Self {
            pinned,
            peer: pinned,
            heard_us: 0,
            last_sample_us: None,
            stats: PlantLinkStats::default(),
        }
    }

    /// The peer now (where actuator outputs go), once one has sent.
    pub fn peer(&self) -> Option<SocketAddr> {
        self.peer
    }

    /// What was refused so far.
    pub fn stats(&self) -> PlantLinkStats {
        self.stats
    }

    /// Whether `from` (sending as `system_id`) may speak for the plant at `now_us`; a
    /// different sender replaces a silent peer.
    fn admit(&mut self, from: SocketAddr, system_id: u32, now_us: u64) -> Option<bool> {
        if system_id != u32::from(crate::PLANT_SYSID) {
            self.stats.foreign += 1;
            return None;
        }
        if let Some(p) = self.pinned {
            if from != p {
                self.stats.foreign += 1;
                return None;
            }
            return Some(false);
        }
        match self.peer {
            Some(p) if p == from => Some(false),
            Some(_) if now_us.saturating_sub(self.heard_us) < PEER_SILENCE_US => {
                self.stats.foreign += 1;
                None
            }
            Some(_) => Some(true),
            None => Some(false),
        }
    }

    /// One ATTITUDE sample stamped `sample_us` (the plant's clock) from `from`, at
    /// `now_us` (ours).
    pub fn offer_sample(
        &mut self,
        from: SocketAddr,
        system_id: u32,
        sample_us: u64,
        now_us: u64,
    ) -> SampleVerdict {
        let Some(new_peer) = self.admit(from, system_id, now_us) else {
            return SampleVerdict::Foreign;
        };
        let clock_back = self
            .last_sample_us
            .is_some_and(|t| sample_us.saturating_add(PLANT_RESTART_US) < t);
        let restarted = new_peer || clock_back;
        if !restarted && self.last_sample_us.is_some_and(|t| sample_us <= t) {
            self.stats.stale += 1;
            return SampleVerdict::Stale;
        }
        if restarted {
            self.stats.restarts += 1;
        }
        self.peer = Some(from);
        self.heard_us = now_us;
        self.last_sample_us = Some(sample_us);
        SampleVerdict::Accept { restarted }
    }

    /// One lockstep tick (SYSTEM_TIME) from `from`: whether to answer it, and whether it
    /// is a new plant's (a new sender after the peer's silence, before its first sample).
    pub fn offer_tick(&mut self, from: SocketAddr, system_id: u32, now_us: u64) -> TickVerdict {
        match self.admit(from, system_id, now_us) {
            Some(false) => {
                self.peer = Some(from);
                self.heard_us = now_us;
                TickVerdict::Answer { restarted: false }
            }
            Some(true) => {
                // A new plant's first tick before its first sample: take it as the peer.
                self.stats.restarts += 1;
                self.peer = Some(from);
                self.heard_us = now_us;
                self.last_sample_us = None;
                TickVerdict::Answer { restarted: true }
            }
            None => TickVerdict::Foreign,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    const PLANT_SYSID: u32 = crate::PLANT_SYSID as u32;

    fn addr(port: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], port))
    }

    #[test]
    fn the_first_sender_is_the_peer_and_others_are_refused_while_it_talks() {
        let mut l = PlantLink::new(None);
        assert_eq!(
            l.offer_sample(addr(1), PLANT_SYSID, 100, 0),
            SampleVerdict::Accept { restarted: false }
        );
        // A spoofer with a future clock, while the plant is alive: refused, no restart.
        assert_eq!(
            l.offer_sample(addr(2), PLANT_SYSID, 9_000_000_000, 1_000),
            SampleVerdict::Foreign
        );
        assert_eq!(
            l.offer_sample(addr(1), PLANT_SYSID, 200, 2_000),
            SampleVerdict::Accept { restarted: false }
        );
        // The plant's own system id only.
        assert_eq!(
            l.offer_sample(addr(1), 1, 300, 3_000),
            SampleVerdict::Foreign
        );
        assert_eq!(
            l.offer_tick(addr(2), PLANT_SYSID, 3_000),
            TickVerdict::Foreign
        );
        assert_eq!(l.stats().foreign, 3);
        assert_eq!(l.peer(), Some(addr(1)));
    }

    #[test]
    fn reordered_samples_are_stale_and_a_clock_far_back_is_a_restart() {
        let mut l = PlantLink::new(None);
        let _ = l.offer_sample(addr(1), PLANT_SYSID, 5_000_000, 0);
        assert_eq!(
            l.offer_sample(addr(1), PLANT_SYSID, 4_950_000, 10),
            SampleVerdict::Stale
        );
        assert_eq!(
            l.offer_sample(addr(1), PLANT_SYSID, 5_000_000, 20),
            SampleVerdict::Stale
        );
        assert_eq!(
            l.offer_sample(addr(1), PLANT_SYSID, 10, 30),
            SampleVerdict::Accept { restarted: true }
        );
        assert_eq!(
            l.stats(),
            PlantLinkStats {
                foreign: 0,
                stale: 2,
                restarts: 1
            }
        );
    }

    #[test]
    fn a_silent_peer_is_replaced_and_that_is_a_restart() {
        let mut l = PlantLink::new(None);
        let _ = l.offer_sample(addr(1), PLANT_SYSID, 3_000_000, 0);
        // A new plant (new port, its clock from zero) after the old one went quiet.
        assert_eq!(
            l.offer_sample(addr(9), PLANT_SYSID, 0, PEER_SILENCE_US - 1),
            SampleVerdict::Foreign
        );
        assert_eq!(
            l.offer_sample(addr(9), PLANT_SYSID, 100_000, PEER_SILENCE_US + 1),
            SampleVerdict::Accept { restarted: true }
        );
        assert_eq!(l.peer(), Some(addr(9)));
        // The old one is now the stranger.
        assert_eq!(
            l.offer_sample(addr(1), PLANT_SYSID, 3_100_000, PEER_SILENCE_US + 2),
            SampleVerdict::Foreign
        );
    }

    /// A new lockstep plant speaks first with a tick: that tick is the restart, and its
    /// first sample, with a clock from zero, is then no longer stale.
    #[test]
    fn a_new_plants_first_tick_is_the_restart() {
        let mut l = PlantLink::new(None);
        let _ = l.offer_sample(addr(1), PLANT_SYSID, 3_000_000, 0);
        assert_eq!(
            l.offer_tick(addr(1), PLANT_SYSID, 1_000),
            TickVerdict::Answer { restarted: false }
        );
        assert_eq!(
            l.offer_tick(addr(9), PLANT_SYSID, 2_000),
            TickVerdict::Foreign
        );
        assert_eq!(
            l.offer_tick(addr(9), PLANT_SYSID, 1_000 + PEER_SILENCE_US + 1),
            TickVerdict::Answer { restarted: true }
        );
        assert_eq!(
            l.offer_sample(addr(9), PLANT_SYSID, 0, 1_000 + PEER_SILENCE_US + 2),
            SampleVerdict::Accept { restarted: false }
        );
        assert_eq!(l.stats().restarts, 1);
    }

    #[test]
    fn a_pinned_peer_is_never_replaced() {
        let mut l = PlantLink::new(Some(addr(7)));
        assert_eq!(l.peer(), Some(addr(7)));
        assert_eq!(
            l.offer_sample(addr(8), PLANT_SYSID, 1, 10 * PEER_SILENCE_US),
            SampleVerdict::Foreign
        );
        assert_eq!(
            l.offer_sample(addr(7), PLANT_SYSID, 1, 10 * PEER_SILENCE_US),
            SampleVerdict::Accept { restarted: false }
        );
    }

    proptest::proptest! {
        /// Whatever arrives from whom, a spoofer never makes a restart while the peer
        /// keeps talking, and accepted samples of one peer run forward unless restarted.
        #[test]
        fn a_talking_peer_keeps_its_link(events in proptest::collection::vec((0u16..3, proptest::prelude::any::<u64>()), 1..60)) {
            let mut l = PlantLink::new(None);
            let mut now = 0u64;
            let mut last: Option<u64> = None;
            let _ = l.offer_sample(addr(0), PLANT_SYSID, 1_000, now);
            for (k, (who, t)) in events.into_iter().enumerate() {
                now += 1_000;
                // The real plant speaks every other event, so it never goes silent.
                if k % 2 == 0 {
                    let v = l.offer_sample(addr(0), PLANT_SYSID, 2_000 + k as u64 * 10, now);
                    proptest::prop_assert_eq!(v, SampleVerdict::Accept { restarted: false });
                    last = Some(2_000 + k as u64 * 10);
                }
                if who != 0 {
                    let v = l.offer_sample(addr(who), PLANT_SYSID, t, now);
                    proptest::prop_assert_eq!(v, SampleVerdict::Foreign);
                }
            }
            proptest::prop_assert_eq!(l.stats().restarts, 0);
            proptest::prop_assert!(last.is_none() || l.peer() == Some(addr(0)));
        }
    }
}
