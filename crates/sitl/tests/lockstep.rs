//! Lockstep SITL over UDP reproduces the in-process flight exactly: the contract that
//! makes SITL results trustworthy. Same scenario, same seed: the same truth, the same
//! measurements, the same estimates, bit for bit.

use std::path::PathBuf;
use tern_sitl::args::ScenarioArgs;
use tern_sitl::orchestrate::{fly, Daemons};

fn daemons() -> Daemons {
    Daemons {
        plant: PathBuf::from(env!("CARGO_BIN_EXE_tern-plant")),
        autopilot: PathBuf::from(env!("CARGO_BIN_EXE_tern-autopilot")),
    }
}

fn args(name: &str, particles: usize, sensor_hz: u32) -> ScenarioArgs {
    ScenarioArgs {
        scenario: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../sitl/scenarios")
            .join(format!("{name}.toml")),
        seed: None,
        sensor_hz: Some(sensor_hz),
        estimator: None,
        controller: None,
        particles: Some(particles),
        matched: false,
        rates: None,
    }
}

fn check(name: &str, particles: usize, sensor_hz: u32, seed: u64) {
    check_args(name, args(name, particles, sensor_hz), seed);
}

/// Flies `a` over SITL and in-process, holds the two equal sample by sample, and hands back
/// the metrics against the ideal flight.
fn check_args(name: &str, a: ScenarioArgs, seed: u64) -> tern_sim::RunMetrics {
    let scn = a.load().unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let flight = rt.block_on(fly(&daemons(), &a, &scn, seed)).unwrap();
    let local = tern_sim::run(&scn, seed, false).unwrap();
    assert_eq!(flight.record.samples.len(), local.samples.len());
    for (k, (s, l)) in flight.record.samples.iter().zip(&local.samples).enumerate() {
        assert_eq!(s, l, "{name}: sample {k} differs");
    }
    // And the metrics, therefore, too.
    let ideal = tern_sim::run(&tern_sim::ideal(&scn), seed, false).unwrap();
    let metrics = tern_sim::RunMetrics::compute(&local, &ideal);
    assert_eq!(
        tern_sim::RunMetrics::compute(&flight.record, &ideal),
        metrics
    );
    metrics
}

#[test]
fn lockstep_sitl_equals_in_process_paper_1() {
    check("paper-1", 300, 10, 7);
}

#[test]
fn lockstep_sitl_equals_in_process_paper_2_at_50_hz() {
    check("paper-2", 200, 50, 3);
}

#[test]
fn lockstep_sitl_equals_in_process_with_the_baselines_and_matched_outliers() {
    // The command-line choices reach the daemon: the gated EKF and the cascaded PID, and
    // the observers matched to the scenario's noise, fly bit for bit as in-process.
    let mut a = args("paper-2", 100, 10);
    a.estimator = Some(tern_autopilot::EstimatorKind::EkfGated);
    a.controller = Some(tern_control::ControllerKind::Pid);
    a.matched = true;
    check_args("paper-2 ekf_gated/pid", a, 5);
}

#[test]
fn lockstep_sitl_equals_in_process_with_a_torque_that_begins_in_flight() {
    // With a gyro, the companion restarts a rate from the gyro once the torque begins and the
    // observer takes every axis from it (`tern_estimate::GYRO_RUN`): the daemon's clock of
    // samples and its restarts fly bit for bit as in-process.
    let mut a = args("robust/torque-late", 300, 10);
    a.rates = Some(tern_model::RateSensor::Gyro);
    let m = check_args("torque-late with a gyro", a, 2);
    // The torque was found: without the restart the vehicle turns over (radians off).
    for (axis, e) in m.tracking.max_abs_rad.iter().enumerate() {
        assert!(*e < 0.5, "axis {axis}: {:?}", m.tracking.max_abs_rad);
    }
}

#[test]
fn lockstep_sitl_equals_in_process_with_a_gyro_that_spikes() {
    // Seed 12's gyro reads two roll spikes the same way at 13.2 and 13.3 s: the companion
    // restarts the rate and, at the sample after, goes back to the state before, the same
    // over UDP as in-process.
    let a = args("robust/gyro-spikes", 300, 10);
    let m = check_args("gyro-spikes", a, 12);
    // Taken for a turn, the pair swings roll 0.25 rad off its designed response.
    assert!(
        m.tracking.max_abs_rad[0] < 0.1,
        "{:?}",
        m.tracking.max_abs_rad
    );
}

#[test]
fn lockstep_sitl_equals_in_process_with_a_gyro_that_spikes_at_50_hz() {
    // Seed 5's gyro at 50 Hz reads three pitch spikes the same way at 4.20-4.24 s: the
    // companion's restart is borne out by the third and undone by the true sample after
    // it, the same over UDP as in-process.
    let a = args("robust/gyro-spikes", 200, 50);
    let m = check_args("gyro-spikes at 50 Hz", a, 5);
    // Judged by one sample, the run was taken for a torque found in flight, and the
    // autopilot took every axis from the companion: roll and yaw 0.09-0.10 rad off their
    // designed response (0.05 and 0.04 with the two samples).
    for axis in [0, 2] {
        assert!(
            m.tracking.max_abs_rad[axis] < 0.07,
            "axis {axis}: {:?}",
            m.tracking.max_abs_rad
        );
    }
}

mod wire {
    //! The lockstep exchange itself, with the test playing the other side.

    use std::net::SocketAddr;
    use std::time::Duration;
    use tern_link::codec::{self, Frame};
    use tern_link::{convert, MavMessage};
    use tern_model::Measurement;
    use tern_sitl::orchestrate::{ready_field, spawn_ready, LOOPBACK_AUTOPILOT};

    use tokio::net::UdpSocket;
    use tokio::process::Child;

    async fn start(bin: &str, args: &[&str]) -> (Child, String) {
        let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
        spawn_ready(std::path::Path::new(bin), &args, bin)
            .await
            .expect("ready in time")
    }

    fn tick_datagram(t_us: u64, with_sample: bool) -> Vec<u8> {
        let mut d = Vec::new();
        if with_sample {
            let m = Measurement {
                time_us: t_us,
                euler_rad: [0.2, -0.1, 0.3],
                rates_rad_s: Some([0.0; 3]),
            };
            codec::encode_into(&mut d, 250, 1, 0, &convert::attitude_from_measurement(&m));
        }
        codec::encode_into(&mut d, 250, 1, 1, &convert::tick(t_us));
        d
    }

    async fn answer(sock: &UdpSocket, to: SocketAddr, d: &[u8], t_us: u64) -> Vec<u8> {
        sock.send_to(d, to).await.unwrap();
        let mut buf = vec![0u8; 2048];
        loop {
            let (n, _) = tokio::time::timeout(Duration::from_secs(5), sock.recv_from(&mut buf))
                .await
                .expect("an answer in time")
                .unwrap();
            let hit = codec::decode(&buf[..n]).frames.iter().any(|f| {
                matches!(f, Frame::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(h)) if h.time_usec == t_us)
            });
            if hit {
                return buf[..n].to_vec();
            }
        }
    }

    /// A re-requested tick gets the very same answer and does not step the autopilot
    /// twice: the next answer equals that of an autopilot that saw no duplicate.
    #[test]
    fn a_duplicate_tick_is_answered_again_without_a_second_step() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let mut args = LOOPBACK_AUTOPILOT.to_vec();
            args.extend(["--particles", "200", "--arm-on-start"]);
            let mut answers = Vec::new();
            for duplicate in [false, true] {
                let (_ap, ready) = start(env!("CARGO_BIN_EXE_tern-autopilot"), &args).await;
                let to = ready_field(&ready, "plant").unwrap();
                let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
                let a0 = answer(&sock, to, &tick_datagram(0, true), 0).await;
                if duplicate {
                    let again = answer(&sock, to, &tick_datagram(0, true), 0).await;
                    assert_eq!(again, a0, "same bytes for a re-requested tick");
                }
                let a1 = answer(&sock, to, &tick_datagram(4000, false), 4000).await;
                answers.push(a1);
            }
            // Sequence numbers aside (byte 4), the answers to the next tick are identical.
            let strip = |mut v: Vec<u8>| {
                v[4] = 0;
                let n = v.len();
                v.truncate(n - 2); // the CRC covers the sequence number
                v
            };
            assert_eq!(strip(answers[0].clone()), strip(answers[1].clone()));
        });
    }

    /// The plant re-sends a tick whose answer does not come, and goes on once it does.
    #[test]
    fn the_plant_re_requests_a_lost_answer_and_never_hangs() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let me = UdpSocket::bind("127.0.0.1:0").await.unwrap();
            let scn = concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../sitl/scenarios/paper-1.toml"
            );
            let autopilot = format!("udpout:{}", me.local_addr().unwrap());
            let (_plant, _) = start(
                env!("CARGO_BIN_EXE_tern-plant"),
                &[
                    "--scenario",
                    scn,
                    "--autopilot",
                    &autopilot,
                    "--bind",
                    "udpin:127.0.0.1:0",
                    "--answer-timeout-ms",
                    "50",
                ],
            )
            .await;
            let mut buf = vec![0u8; 2048];
            let mut ticks = Vec::new();
            // Ignore the first tick; answer everything after; stop at t = 8 ms.
            while ticks.last() != Some(&8000) {
                let (n, from) =
                    tokio::time::timeout(Duration::from_secs(5), me.recv_from(&mut buf))
                        .await
                        .expect("the plant keeps asking")
                        .unwrap();
                for f in codec::decode(&buf[..n]).frames {
                    if let Frame::Message(_, MavMessage::SYSTEM_TIME(t)) = f {
                        ticks.push(t.time_unix_usec);
                        if ticks.len() > 1 {
                            let a = convert::actuator_controls(
                                t.time_unix_usec,
                                [0.245; 4],
                                true,
                                true,
                            );
                            me.send_to(&codec::encode(1, 1, 0, &a), from).await.unwrap();
                        }
                    }
                }
            }
            assert_eq!(ticks, vec![0, 0, 4000, 8000]);
        });
    }
}
