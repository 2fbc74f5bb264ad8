//! # tern-bench: SITL speed measurements
//!
//! Shared by `cargo bench -p tern-sitl --bench sitl` and `tern bench`: measured, never
//! asserted. Measurement code only, kept out of the daemons' library (`tern-sitl`), which
//! it drives from the outside as a user's processes would.
//!
//! - [`lockstep`]: a scenario flown through the two real daemons over loopback UDP in
//!   lockstep; simulated seconds per wall second (best of a few flights).
//! - [`realtime_latency`]: ATTITUDE → HIL_ACTUATOR_CONTROLS round trip on loopback against
//!   the real `tern-autopilot` in real time, to the answer's arrival at the plant's socket
//!   (the kernel's receive stamp) and to the plant's thread; outputs are stamped in the
//!   plant's clock, so the answer to a sample is the first one stamped at or after it.

use nix::sys::socket::{recvmsg, setsockopt, sockopt, ControlMessageOwned, MsgFlags, SockaddrIn};
use nix::sys::time::TimeSpec;
use serde::Serialize;
use std::io;
use std::net::SocketAddr;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tern_autopilot::EstimatorKind;
use tern_link::codec::{self, Frame};
use tern_link::{convert, MavMessage};
use tern_model::Measurement;
use tern_sitl::args::ScenarioArgs;
use tern_sitl::orchestrate::{
    fly, no_field, ready_field, spawn_ready, Daemons, GcsClient, LOOPBACK_AUTOPILOT,
};
pub use tern_sitl::stats::{percentiles, quantile};
use tern_sitl::SitlError;
use tokio::io::Interest;
use tokio::net::UdpSocket;

/// A lockstep speed figure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LockstepFigure {
    /// The observer flown (`pf`, or `raw` for the exchange without a filter).
    pub estimator: &'static str,
    /// Particle count (of the PF).
    pub particles: usize,
    /// Simulated seconds per wall second (best flight).
    pub realtime_factor: f64,
    /// Wall time of the best flight, s.
    pub wall_s: f64,
    /// Simulated time of a flight, s.
    pub sim_s: f64,
    /// Wall time per control step of the best flight, µs.
    pub step_us: f64,
}

/// Flies `scenario` with `particles` particles (or, with `estimator`, another observer)
/// `tries` times through the daemons.
pub async fn lockstep(
    daemons: &Daemons,
    scenario: &Path,
    particles: usize,
    estimator: Option<EstimatorKind>,
    tries: u32,
) -> Result<LockstepFigure, SitlError> {
    let a = ScenarioArgs {
        scenario: scenario.to_path_buf(),
        seed: None,
        sensor_hz: None,
        estimator,
        controller: None,
        particles: Some(particles),
        matched: false,
        rates: None,
    };
    let scn = a.load().map_err(|e| SitlError::Input(e.to_string()))?;
    let mut best = f64::INFINITY;
    for _ in 0..tries.max(1) {
        let f = fly(daemons, &a, &scn, 1).await?;
        best = best.min(f.wall_s);
    }
    Ok(LockstepFigure {
        estimator: scn.autopilot.estimator.as_str(),
        particles,
        realtime_factor: scn.duration_s / best,
        wall_s: best,
        sim_s: scn.duration_s,
        step_us: best * 1e6 / scn.control_steps() as f64,
    })
}

/// A latency figure: each sample's round trip two ways, at the plant's socket (the
/// kernel's arrival stamp of the answer: the autopilot's latency) and as the plant's
/// thread sees it (that plus the plant's own wake-up), with an echo for comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencyFigure {
    /// Round trips measured.
    pub samples: usize,
    /// Samples after the warm-up that no answer followed within 100 ms.
    pub unanswered: usize,
    /// Median from the sample's send to its answer's arrival at the plant's socket, µs.
    pub arrival_p50_us: f64,
    /// 99th percentile of the same, µs.
    pub arrival_p99_us: f64,
    /// Median from the send to the answer in the plant's hands (its thread woken), µs.
    pub p50_us: f64,
    /// 99th percentile of the same, µs.
    pub p99_us: f64,
    /// For comparison, under the same pacing and in turn with the samples (half a period
    /// after each): median round trip of a datagram echoed by a thread blocked on a
    /// plain socket, to its arrival, µs (one wake-up of an idle thread and the loopback).
    pub echo_arrival_p50_us: f64,
    /// 99th percentile of the echo to its arrival, µs.
    pub echo_arrival_p99_us: f64,
    /// Median of the echo to the plant's hands, µs (two wake-ups).
    pub echo_p50_us: f64,
    /// 99th percentile of the echo to the plant's hands, µs.
    pub echo_p99_us: f64,
    /// The autopilot's own time from a sample's receipt to its answer's send, median over
    /// its last [`tern_sitl::timing::WORK_WINDOW`] samples, as it reports it (`WORK_P50`), µs.
    pub work_p50_us: Option<f64>,
    /// The same, 99th percentile (`WORK_P99`), µs.
    pub work_p99_us: Option<f64>,
}

/// The autopilot's `WORK_P50` and `WORK_P99` as it reports them now (NAMED_VALUE_FLOAT on
/// the observer stream; a heartbeat first, so that it streams to us again).
async fn reported_work(gcs: &mut GcsClient) -> (Option<f64>, Option<f64>) {
    let mut buf = vec![0u8; 4096];
    // What queued during the run (bounded: a socket's buffer holds far fewer).
    for _ in 0..100_000 {
        if gcs.sock.try_recv_from(&mut buf).is_err() {
            break;
        }
    }
    let (mut p50, mut p99) = (None, None);
    if gcs.send(&[convert::gcs_heartbeat()]).await.is_err() {
        return (p50, p99);
    }
    let deadline = tokio::time::Instant::now() + Duration::from_secs(2);
    while let Ok(Ok((n, _))) = tokio::time::timeout_at(deadline, gcs.sock.recv_from(&mut buf)).await
    {
        for f in codec::decode(&buf[..n]).frames {
            if let Frame::Message(_, MavMessage::NAMED_VALUE_FLOAT(v)) = f {
                match v.name.to_str() {
                    Ok("WORK_P50") => p50 = Some(f64::from(v.value)),
                    Ok("WORK_P99") => p99 = Some(f64::from(v.value)),
                    _ => {}
                }
            }
        }
        if p50.is_some() && p99.is_some() {
            break;
        }
    }
    (p50, p99)
}

/// A thread echoing every datagram on a blocking socket, until an empty one: a round trip
/// through an idle thread is its wake-up and the kernel's loopback, nothing of ours.
fn echo_thread() -> Result<SocketAddr, SitlError> {
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").map_err(SitlError::io("bind the echo"))?;
    let addr = sock
        .local_addr()
        .map_err(SitlError::io("the echo's address"))?;
    std::thread::Builder::new()
        .name("tern-bench-echo".into())
        .spawn(move || {
            let mut buf = [0u8; 512];
            while let Ok((n @ 1.., from)) = sock.recv_from(&mut buf) {
                if sock.send_to(&buf[..n], from).is_err() {
                    break;
                }
            }
        })
        .map_err(SitlError::io("start the echo thread"))?;
    Ok(addr)
}

/// A loopback socket whose datagrams carry the kernel's arrival time (`SO_TIMESTAMPNS`).
async fn stamped_socket() -> Result<UdpSocket, SitlError> {
    let s = UdpSocket::bind("127.0.0.1:0")
        .await
        .map_err(SitlError::io("bind a stamped socket"))?;
    setsockopt(&s, sockopt::ReceiveTimestampns, &true)
        .map_err(|e| SitlError::io("SO_TIMESTAMPNS")(e.into()))?;
    Ok(s)
}

/// The next datagram on a [`stamped_socket`], with the wall-clock time the kernel
/// received it (`None` if it carried no stamp).
async fn recv_stamped(sock: &UdpSocket, buf: &mut [u8]) -> io::Result<(usize, Option<SystemTime>)> {
    loop {
        sock.readable().await?;
        let r = sock.try_io(Interest::READABLE, || {
            let mut iov = [io::IoSliceMut::new(buf)];
            let mut space = nix::cmsg_space!(TimeSpec);
            let msg = recvmsg::<SockaddrIn>(
                sock.as_raw_fd(),
                &mut iov,
                Some(&mut space),
                MsgFlags::empty(),
            )
            .map_err(io::Error::from)?;
            let at = msg
                .cmsgs()
                .ok()
                .into_iter()
                .flatten()
                .find_map(|c| match c {
                    ControlMessageOwned::ScmTimestampns(t) => {
                        let ns = u64::try_from(t.tv_sec()).ok()? * 1_000_000_000
                            + u64::try_from(t.tv_nsec()).ok()?;
                        Some(UNIX_EPOCH + Duration::from_nanos(ns))
                    }
                    _ => None,
                });
            Ok((msg.bytes, at))
        });
        match r {
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => continue,
            r => return r,
        }
    }
}

/// µs from `sent` to `at` (zero if the wall clock stepped back in between).
fn micros_since(sent: SystemTime, at: SystemTime) -> f64 {
    at.duration_since(sent)
        .map_or(0.0, |d| d.as_secs_f64() * 1e6)
}

/// Round trips of one kind: to the answer's arrival, and to the plant's hands (µs).
#[derive(Default)]
struct Trips {
    arrival_us: Vec<f64>,
    seen_us: Vec<f64>,
}

impl Trips {
    fn push(&mut self, sent: (Instant, SystemTime), arrived: Option<SystemTime>) {
        let seen = sent.0.elapsed().as_secs_f64() * 1e6;
        self.seen_us.push(seen);
        // No stamp: the arrival is bounded by the sight of it.
        self.arrival_us
            .push(arrived.map_or(seen, |at| micros_since(sent.1, at).min(seen)));
    }
}

/// Sends `samples` ATTITUDE samples at 50 Hz of wall time to a real-time autopilot (the
/// PF at its default N = 1000), armed after the first 50, and times each answer; the first
/// 200 are warm-up. Half a period after each sample, a datagram of the same size goes to an
/// echo thread ([`LatencyFigure::echo_p50_us`]). At the end, the autopilot's own report of
/// its share ([`LatencyFigure::work_p50_us`]).
pub async fn realtime_latency(daemons: &Daemons, samples: u64) -> Result<LatencyFigure, SitlError> {
    let args: Vec<String> = ["--mode", "realtime"]
        .iter()
        .chain(LOOPBACK_AUTOPILOT.iter())
        .map(|a| a.to_string())
        .collect();
    let (mut child, ready) = spawn_ready(&daemons.autopilot, &args, "tern-autopilot").await?;
    let plant_addr: SocketAddr = ready_field(&ready, "plant").ok_or_else(|| no_field("plant"))?;
    let gcs_addr: SocketAddr = ready_field(&ready, "gcs").ok_or_else(|| no_field("gcs"))?;
    let plant = stamped_socket().await?;
    let gcs_sock = UdpSocket::bind("127.0.0.1:0")
        .await
        .map_err(SitlError::io("bind the GCS socket"))?;
    let mut gcs = GcsClient::new(gcs_sock, gcs_addr).await;
    let echo_addr = echo_thread()?;
    let echo = stamped_socket().await?;
    let mut buf = vec![0u8; 2048];
    let (mut answers, mut echoes) = (Trips::default(), Trips::default());
    let mut unanswered = 0;
    let start = Instant::now();
    let mut out = tern_link::outbox::Outbox::new(tern_link::PLANT_SYSID, tern_link::PLANT_COMPID);
    for k in 0..samples.max(250) {
        if k == 50 {
            // Force-arm once the filter has started, so the answers are real control.
            let arm = convert::command_long(
                tern_link::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                1.0,
                tern_link::FORCE_ARM_MAGIC,
            );
            gcs.request(&[arm], tern_link::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
                .await?;
        }
        // Stamped with the time it is sent, as a plant stamps its samples (ATTITUDE's
        // clock is in ms): the autopilot's outputs then map onto this clock to within a
        // millisecond, and a control step's output 2 ms ahead of the sample is stamped
        // before it.
        let sent = (Instant::now(), SystemTime::now());
        let t_us = (sent.0.duration_since(start).as_millis() as u64 + 1) * 1000;
        let m = Measurement {
            time_us: t_us,
            euler_rad: [0.1, -0.05, 0.2],
            rates_rad_s: Some([0.0; 3]),
        };
        let d = out.encode(&convert::attitude_from_measurement(&m));
        plant
            .send_to(&d, plant_addr)
            .await
            .map_err(SitlError::io("send a sample"))?;
        let deadline = tokio::time::Instant::now() + Duration::from_millis(100);
        let mut answered = false;
        'wait: while let Ok(Ok((n, at))) =
            tokio::time::timeout_at(deadline, recv_stamped(&plant, &mut buf)).await
        {
            // Anything the kernel received before the sample was sent is not its answer.
            if at.is_some_and(|at| at < sent.1) {
                continue;
            }
            for f in codec::decode(&buf[..n]).frames {
                if let Frame::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f {
                    if h.time_usec >= t_us {
                        if k >= 200 {
                            answers.push(sent, at);
                        }
                        answered = true;
                        break 'wait;
                    }
                }
            }
        }
        unanswered += usize::from(!answered && k >= 200);
        // Half a period later, the comparison: the same datagram, echoed.
        let half = start + Duration::from_micros(k * 20_000 + 10_000);
        tokio::time::sleep_until(tokio::time::Instant::from_std(half)).await;
        let sent = (Instant::now(), SystemTime::now());
        echo.send_to(&d, echo_addr)
            .await
            .map_err(SitlError::io("send to the echo"))?;
        let echoed =
            tokio::time::timeout(Duration::from_millis(100), recv_stamped(&echo, &mut buf));
        if let Ok(Ok((_, at))) = echoed.await {
            if k >= 200 {
                echoes.push(sent, at);
            }
        }
        // Pace the samples at 50 Hz of wall time.
        let next = start + Duration::from_micros((k + 1) * 20_000);
        tokio::time::sleep_until(tokio::time::Instant::from_std(next)).await;
    }
    let (work_p50_us, work_p99_us) = reported_work(&mut gcs).await;
    let _ = child.kill().await;
    let _ = echo.send_to(&[], echo_addr).await; // the echo thread's end
    if answers.seen_us.is_empty() || echoes.seen_us.is_empty() {
        return Err(SitlError::Flight("no answers".into()));
    }
    let (arrival_p50_us, arrival_p99_us) = percentiles(&mut answers.arrival_us);
    let (p50_us, p99_us) = percentiles(&mut answers.seen_us);
    let (echo_arrival_p50_us, echo_arrival_p99_us) = percentiles(&mut echoes.arrival_us);
    let (echo_p50_us, echo_p99_us) = percentiles(&mut echoes.seen_us);
    Ok(LatencyFigure {
        samples: answers.seen_us.len(),
        unanswered,
        arrival_p50_us,
        arrival_p99_us,
        p50_us,
        p99_us,
        echo_arrival_p50_us,
        echo_arrival_p99_us,
        echo_p50_us,
        echo_p99_us,
        work_p50_us,
        work_p99_us,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_stamped_datagram_carries_its_arrival_between_send_and_receipt() {
        let rx = stamped_socket().await.unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let mut buf = [0u8; 64];
        for len in [1usize, 40] {
            let before = SystemTime::now();
            tx.send_to(&vec![7u8; len], rx.local_addr().unwrap())
                .await
                .unwrap();
            let (n, at) = tokio::time::timeout(Duration::from_secs(5), recv_stamped(&rx, &mut buf))
                .await
                .unwrap()
                .unwrap();
            let after = SystemTime::now();
            assert_eq!(n, len);
            let at = at.expect("the kernel stamps every datagram");
            assert!(
                before <= at && at <= after,
                "{before:?} <= {at:?} <= {after:?}"
            );
        }
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        assert_eq!(quantile(&mut v, 0.5), 51.0); // rank round(99 × 0.5) = 50, from 0
        assert_eq!(quantile(&mut v, 0.99), 99.0);
        assert_eq!(quantile(&mut v, 0.0), 1.0);
        assert_eq!(quantile(&mut [3.0, 1.0, 2.0], 0.5), 2.0);
        assert!(quantile(&mut [], 0.5).is_nan());
        // Both percentiles from one sort, the same ranks.
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        assert_eq!(percentiles(&mut v), (51.0, 99.0));
        let (a, b) = percentiles(&mut []);
        assert!(a.is_nan() && b.is_nan());
    }
}
