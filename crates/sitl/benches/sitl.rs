//! SITL speed, measured (not asserted): `cargo bench -p tern-sitl --bench sitl`.
//!
//! 1. Lockstep: paper-1 (20 s, 250 Hz control, 10 Hz sensor) flown through the two real
//!    daemons over loopback UDP; simulated seconds per wall second, at N = 1000 and 100.
//! 2. Real time: ATTITUDE → HIL_ACTUATOR_CONTROLS round trip on loopback against the real
//!    `tern-autopilot` (PF, N = 1000), p50 and p99 over 1000 samples. Outputs are stamped in
//!    the plant's clock, so the answer to a sample is the first one stamped at or after it.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};
use tern_link::codec::{self, Frame};
use tern_link::{convert, MavMessage};
use tern_model::Measurement;
use tern_sitl::args::ScenarioArgs;
use tern_sitl::orchestrate::{fly, ready_field, Daemons, GcsClient};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::net::UdpSocket;

fn scenario(particles: usize) -> ScenarioArgs {
    ScenarioArgs {
        scenario: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../sitl/scenarios/paper-1.toml"),
        seed: None,
        sensor_hz: None,
        estimator: None,
        controller: None,
        particles: Some(particles),
        matched: false,
    }
}

async fn lockstep(daemons: &Daemons) {
    for n in [1000usize, 100] {
        let a = scenario(n);
        let scn = a.load().unwrap();
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let f = fly(daemons, &a, &scn, 1).await.unwrap();
            best = best.min(f.wall_s);
        }
        println!(
            "lockstep SITL paper-1, N = {n}: {:.1}x real time (best of 3: {:.3} s wall for {} s)",
            scn.duration_s / best,
            best,
            scn.duration_s
        );
    }
}

async fn latency(daemons: &Daemons) {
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
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let ready = lines.next_line().await.unwrap().unwrap();
    let plant_addr: SocketAddr = ready_field(&ready, "plant").unwrap();
    let gcs_addr: SocketAddr = ready_field(&ready, "gcs").unwrap();
    let plant = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut gcs = GcsClient::new(UdpSocket::bind("127.0.0.1:0").await.unwrap(), gcs_addr).await;
    let mut buf = vec![0u8; 2048];
    let mut samples = Vec::new();
    let start = Instant::now();
    for k in 0..1200u64 {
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
            .await
            .unwrap();
        }
        let t_us = (k + 1) * 20_000;
        let m = Measurement {
            time_us: t_us,
            euler_rad: [0.1, -0.05, 0.2],
            rates_rad_s: [0.0; 3],
        };
        let d = codec::encode(250, 1, k as u8, &convert::attitude_from_measurement(&m));
        let sent = Instant::now();
        plant.send_to(&d, plant_addr).await.unwrap();
        let deadline = tokio::time::Instant::now() + Duration::from_millis(100);
        'wait: while let Ok(Ok((n, _))) =
            tokio::time::timeout_at(deadline, plant.recv_from(&mut buf)).await
        {
            for f in codec::decode(&buf[..n]).frames {
                if let Frame::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f {
                    // The answer to this sample: the first stamped at or after it.
                    if h.time_usec >= t_us {
                        if k >= 200 {
                            samples.push(sent.elapsed().as_secs_f64() * 1e6);
                        }
                        break 'wait;
                    }
                }
            }
        }
        // Pace the samples at 50 Hz of wall time.
        let next = start + Duration::from_micros(t_us);
        tokio::time::sleep_until(tokio::time::Instant::from_std(next)).await;
    }
    samples.sort_by(f64::total_cmp);
    let pct = |p: f64| samples[((samples.len() as f64 - 1.0) * p).round() as usize];
    println!(
        "real-time ATTITUDE -> actuator round trip on loopback (PF N = 1000, {} samples): p50 {:.0} µs, p99 {:.0} µs",
        samples.len(),
        pct(0.5),
        pct(0.99)
    );
    let _ = child.kill().await;
}

fn main() {
    // `cargo bench` passes --bench; `cargo test --benches` would too: run only under bench.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let daemons = Daemons {
        plant: PathBuf::from(env!("CARGO_BIN_EXE_tern-plant")),
        autopilot: PathBuf::from(env!("CARGO_BIN_EXE_tern-autopilot")),
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        lockstep(&daemons).await;
        latency(&daemons).await;
    });
}
