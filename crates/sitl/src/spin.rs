//! A UDP socket that is read two ways: awaited through tokio, or polled for a short while
//! first.
//!
//! In lockstep the two daemons answer each other within tens of microseconds, and on a
//! virtual machine a sleeping thread takes about as long again to be woken (an
//! inter-processor interrupt and a trip through the host). [`SpinSocket::recv_from`]
//! therefore polls a non-blocking clone of the socket's descriptor for up to a bounded
//! time, yielding the CPU between polls (so that a thread with work on the same core runs
//! first), and only then sleeps in tokio. Real time, where the next datagram is
//! milliseconds away, never spins.

use std::io;
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;

/// How long [`SpinSocket::recv_from`] polls before it sleeps, unless told otherwise.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(500);

/// A bound UDP socket with a pollable clone.
#[derive(Debug)]
pub struct SpinSocket {
    sock: UdpSocket,
    poll: std::net::UdpSocket,
}

impl SpinSocket {
    /// Binds `addr` (port 0 for any).
    pub fn bind(addr: SocketAddr) -> io::Result<Self> {
        let s = std::net::UdpSocket::bind(addr)?;
        s.set_nonblocking(true)?;
        let poll = s.try_clone()?;
        Ok(Self {
            sock: UdpSocket::from_std(s)?,
            poll,
        })
    }

    /// The tokio socket (for sends and plain awaits).
    pub fn tokio(&self) -> &UdpSocket {
        &self.sock
    }

    /// The next datagram: polled for up to `spin`, then awaited.
    pub async fn recv_from(
        &self,
        buf: &mut [u8],
        spin: Duration,
    ) -> io::Result<(usize, SocketAddr)> {
        if let Some(r) = self.poll_for(buf, spin) {
            return r;
        }
        self.sock.recv_from(buf).await
    }

    /// True when a datagram is waiting (without taking it).
    fn has_datagram(&self) -> bool {
        let mut b = [0u8; 1];
        match self.poll.peek_from(&mut b) {
            Ok(_) => true,
            // A datagram larger than the peek buffer is still a datagram.
            Err(e) => e.kind() != io::ErrorKind::WouldBlock,
        }
    }

    /// Polls for a datagram for up to `spin`; `None` if none came.
    fn poll_for(&self, buf: &mut [u8], spin: Duration) -> Option<io::Result<(usize, SocketAddr)>> {
        poll_until(spin, || match self.poll.recv_from(buf) {
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => None,
            r => Some(r),
        })
    }
}

/// Polls `socks` for up to `spin` until one has a datagram waiting (left in place for the
/// next receive); returns whether one had.
pub fn wait_any(socks: &[&SpinSocket], spin: Duration) -> bool {
    poll_until(spin, || {
        socks.iter().any(|s| s.has_datagram()).then_some(())
    })
    .is_some()
}

/// `poll` until it gives something or `spin` has passed (not at all for zero), yielding
/// the CPU between polls.
fn poll_until<T>(spin: Duration, mut poll: impl FnMut() -> Option<T>) -> Option<T> {
    if spin.is_zero() {
        return None;
    }
    let start = Instant::now();
    loop {
        if let Some(v) = poll() {
            return Some(v);
        }
        if start.elapsed() >= spin {
            return None;
        }
        std::thread::yield_now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_datagram_is_received_by_polling_or_by_awaiting() {
        let a = SpinSocket::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let b = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let to = a.tokio().local_addr().unwrap();
        let mut buf = [0u8; 16];
        // Already there: the poll finds it.
        b.send_to(b"one", to).await.unwrap();
        let (n, from) = tokio::time::timeout(
            Duration::from_secs(5),
            a.recv_from(&mut buf, Duration::from_secs(1)),
        )
        .await
        .unwrap()
        .unwrap();
        assert_eq!((&buf[..n], from), (&b"one"[..], b.local_addr().unwrap()));
        // Nothing within the spin: it falls back to awaiting, and the next one arrives
        // through tokio.
        let recv = a.recv_from(&mut buf, Duration::from_micros(10));
        let send = async {
            tokio::task::yield_now().await;
            b.send_to(b"two", to).await.unwrap();
        };
        let (r, ()) =
            tokio::time::timeout(Duration::from_secs(5), async { tokio::join!(recv, send) })
                .await
                .unwrap();
        let (n, _) = r.unwrap();
        assert_eq!(&buf[..n], b"two");
    }

    #[tokio::test]
    async fn waiting_on_several_sockets_finds_the_one_with_a_datagram_and_leaves_it() {
        let a = SpinSocket::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let b = SpinSocket::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        assert!(!wait_any(&[&a, &b], Duration::from_micros(50)));
        let tx = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        tx.send_to(b"x", b.tokio().local_addr().unwrap())
            .await
            .unwrap();
        assert!(wait_any(&[&a, &b], Duration::from_secs(5)));
        // Still there for tokio.
        let mut buf = [0u8; 4];
        let (n, _) = tokio::time::timeout(Duration::from_secs(5), b.tokio().recv_from(&mut buf))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(&buf[..n], b"x");
    }
}
