//! SITL speed measurements, shared by `cargo bench -p tern-sitl --bench sitl` and
//! `tern bench`: measured, never asserted.
//!
//! - [`lockstep`]: a scenario flown through the two real daemons over loopback UDP in
//!   lockstep; simulated seconds per wall second (best of a few flights).
//! - [`realtime_latency`]: ATTITUDE → HIL_ACTUATOR_CONTROLS round trip on loopback against
//!   the real `tern-autopilot` in real time; outputs are stamped in the plant's clock, so the
//!   answer to a sample is the first one stamped at or after it.

use crate::args::ScenarioArgs;
use crate::orchestrate::{fly, ready_field, Daemons, GcsClient};
use serde::Serialize;
use std::net::SocketAddr;
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};
use tern_autopilot::EstimatorKind;
use tern_link::codec::{self, Frame};
use tern_link::{convert, MavMessage};
use tern_model::Measurement;
use tokio::io::{AsyncBufReadExt, BufReader};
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
) -> Result<LockstepFigure, String> {
    let a = ScenarioArgs {
        scenario: scenario.to_path_buf(),
        seed: None,
        sensor_hz: None,
        estimator,
        controller: None,
        particles: Some(particles),
        matched: false,
    };
    let scn = a.load().map_err(|e| e.to_string())?;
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

/// A latency figure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencyFigure {
    /// Round trips measured.
    pub samples: usize,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// For comparison, under the same pacing and in turn with the samples (half a period
    /// after each): median round trip of a datagram echoed by a thread blocked on a
    /// plain socket, µs (what waking an idle thread twice costs on this machine).
    pub echo_p50_us: f64,
    /// 99th percentile of the echo, µs.
    pub echo_p99_us: f64,
}

/// A thread echoing every datagram on a blocking socket, until an empty one: a round trip
/// through an idle thread is two wake-ups and the kernel's loopback, nothing of ours.
fn echo_thread() -> Result<SocketAddr, String> {
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    let addr = sock.local_addr().map_err(|e| e.to_string())?;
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
        .map_err(|e| e.to_string())?;
    Ok(addr)
}

/// The `p` quantile of `v` by nearest rank (sorting `v`); NaN for none.
pub fn quantile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n => v[((n as f64 - 1.0) * p).round() as usize],
    }
}

/// The 50th and 99th percentiles of `times`.
fn percentiles(times: &mut [f64]) -> (f64, f64) {
    (quantile(times, 0.5), quantile(times, 0.99))
}

/// Sends `samples` ATTITUDE samples at 50 Hz of wall time to a real-time autopilot (the
/// PF at its default N = 1000), armed after the first 50, and times each answer; the
/// first 200 are warm-up. Half a period after each sample, a datagram of the same size goes
/// to an echo thread ([`LatencyFigure::echo_p50_us`]).
pub async fn realtime_latency(daemons: &Daemons, samples: u64) -> Result<LatencyFigure, String> {
    let mut child = tokio::process::Command::new(&daemons.autopilot)
        .args([
            "--mode",
            "realtime",
            "--plant",
            "udpin:127.0.0.1:0",
            "--gcs",
            "udpin:127.0.0.1:0",
        ])
        .args(["--gcs-peer", "udpout:127.0.0.1:9"])
        .stdout(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| format!("cannot start {}: {e}", daemons.autopilot.display()))?;
    let stdout = child.stdout.take().ok_or("no stdout")?;
    let mut lines = BufReader::new(stdout).lines();
    let ready = tokio::time::timeout(Duration::from_secs(10), lines.next_line())
        .await
        .map_err(|_| "the autopilot did not report ready")?
        .map_err(|e| e.to_string())?
        .ok_or("the autopilot exited")?;
    let plant_addr: SocketAddr = ready_field(&ready, "plant").ok_or("no plant address")?;
    let gcs_addr: SocketAddr = ready_field(&ready, "gcs").ok_or("no gcs address")?;
    let plant = UdpSocket::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let gcs_sock = UdpSocket::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let mut gcs = GcsClient::new(gcs_sock, gcs_addr).await;
    let echo_addr = echo_thread()?;
    let echo = UdpSocket::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let mut buf = vec![0u8; 2048];
    let (mut times, mut echoed_us) = (Vec::new(), Vec::new());
    let start = Instant::now();
    for k in 0..samples.max(250) {
        if k == 50 {
            // Force-arm once the filter has started, so the answers are real control.
            let arm = MavMessage::COMMAND_LONG(mavlink::dialects::common::COMMAND_LONG_DATA {
                param1: 1.0,
                param2: 21196.0,
                command: mavlink::dialects::common::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                target_system: 1,
                target_component: 1,
                ..Default::default()
            });
            gcs.request(
                &[arm],
                mavlink::dialects::common::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            )
            .await?;
        }
        let t_us = (k + 1) * 20_000;
        let m = Measurement {
            time_us: t_us,
            euler_rad: [0.1, -0.05, 0.2],
            rates_rad_s: [0.0; 3],
        };
        let d = codec::encode(250, 1, k as u8, &convert::attitude_from_measurement(&m));
        let sent = Instant::now();
        plant
            .send_to(&d, plant_addr)
            .await
            .map_err(|e| e.to_string())?;
        let deadline = tokio::time::Instant::now() + Duration::from_millis(100);
        'wait: while let Ok(Ok((n, _))) =
            tokio::time::timeout_at(deadline, plant.recv_from(&mut buf)).await
        {
            for f in codec::decode(&buf[..n]).frames {
                if let Frame::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f {
                    if h.time_usec >= t_us {
                        if k >= 200 {
                            times.push(sent.elapsed().as_secs_f64() * 1e6);
                        }
                        break 'wait;
                    }
                }
            }
        }
        // Half a period later, the comparison: the same datagram, echoed.
        let half = start + Duration::from_micros(t_us - 10_000);
        tokio::time::sleep_until(tokio::time::Instant::from_std(half)).await;
        let sent = Instant::now();
        echo.send_to(&d, echo_addr)
            .await
            .map_err(|e| e.to_string())?;
        let echoed = tokio::time::timeout(Duration::from_millis(100), echo.recv_from(&mut buf));
        if let Ok(Ok(_)) = echoed.await {
            if k >= 200 {
                echoed_us.push(sent.elapsed().as_secs_f64() * 1e6);
            }
        }
        // Pace the samples at 50 Hz of wall time.
        let next = start + Duration::from_micros(t_us);
        tokio::time::sleep_until(tokio::time::Instant::from_std(next)).await;
    }
    let _ = child.kill().await;
    let _ = echo.send_to(&[], echo_addr).await; // the echo thread's end
    if times.is_empty() || echoed_us.is_empty() {
        return Err("no answers".into());
    }
    let (p50_us, p99_us) = percentiles(&mut times);
    let (echo_p50_us, echo_p99_us) = percentiles(&mut echoed_us);
    Ok(LatencyFigure {
        samples: times.len(),
        p50_us,
        p99_us,
        echo_p50_us,
        echo_p99_us,
    })
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn quantiles_by_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        assert_eq!(quantile(&mut v, 0.5), 51.0); // rank round(99 × 0.5) = 50, from 0
        assert_eq!(quantile(&mut v, 0.99), 99.0);
        assert_eq!(quantile(&mut v, 0.0), 1.0);
        assert_eq!(quantile(&mut [3.0, 1.0, 2.0], 0.5), 2.0);
        assert!(quantile(&mut [], 0.5).is_nan());
    }
}
