//! `tern sitl`: both daemons as child processes, a scenario flown through them in lockstep
//! as a ground station would fly it, scored with `tern sim`'s metrics.
//!
//! The plant is *gated*: it integrates only up to horizons this harness grants on the
//! truth channel. Before each horizon the harness sends the scenario's reference as
//! SET_ATTITUDE_TARGET and confirms it took effect (a REQUEST_MESSAGE for ATTITUDE_TARGET
//! in the same datagram is answered only after the setpoint was handled), so the
//! reference changes at exactly the simulation time the scenario says: the flight is
//! the in-process flight, bit for bit. Horizons are 0.5 s of simulation apart, which also
//! keeps the setpoint stream inside the vehicle's setpoint timeout (1 s by default).

use crate::args::ScenarioArgs;
use crate::SitlError;
use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};
use tern_link::codec::{self, Frame};
use tern_link::outbox::Outbox;
use tern_link::signing::{SigningKey, SigningState};
use tern_link::{convert, MavMessage, AUTOPILOT_COMPID, VEHICLE_SYSID};
use tern_link::{MavCmd, MavResult};
use tern_model::{Measurement, State};
use tern_node::truth::{Row, TruthMsg, MAX_DATAGRAM};
use tern_sim::{ControlRow, RunRecord, Sample, Scenario};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::net::UdpSocket;
use tokio::process::{Child, Command};

/// An autopilot's links on loopback, any ports, streaming to a discard port: the
/// arguments of an autopilot started for a measurement or a test.
pub const LOOPBACK_AUTOPILOT: [&str; 6] = [
    "--plant",
    "udpin:127.0.0.1:0",
    "--gcs",
    "udpin:127.0.0.1:0",
    "--gcs-peer",
    "udpout:127.0.0.1:9",
];

/// What one SITL flight produced.
#[derive(Debug, Clone)]
pub struct SitlFlight {
    /// The flight, in the in-process record's shape.
    pub record: RunRecord,
    /// Ticks the plant had to re-send.
    pub retries: u64,
    /// Wall time of the flight (daemons up to last row), s.
    pub wall_s: f64,
}

/// The two daemon executables.
#[derive(Debug, Clone)]
pub struct Daemons {
    /// `tern-plant`.
    pub plant: PathBuf,
    /// `tern-autopilot`.
    pub autopilot: PathBuf,
}

impl Daemons {
    /// Next to the running executable (cargo puts `tern`, `tern-plant` and
    /// `tern-autopilot` in one target folder), else on PATH.
    pub fn beside_current_exe() -> Self {
        Self {
            plant: daemon_path("tern-plant"),
            autopilot: daemon_path("tern-autopilot"),
        }
    }
}

/// Where a daemon binary is: next to the running executable, else on PATH.
pub fn daemon_path(name: &str) -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(|d| d.join(name)))
        .filter(|p| p.exists())
        .unwrap_or_else(|| PathBuf::from(name))
}

/// Starts `bin` with `args` and waits (up to 20 s) for its ready line, which it returns with
/// the child; `what` names it in errors. Its stdout is drained from then on.
pub async fn spawn_ready(
    bin: &Path,
    args: &[String],
    what: &str,
) -> Result<(Child, String), SitlError> {
    let mut child = Command::new(bin)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()
        .map_err(SitlError::io(format!("cannot start {}", bin.display())))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| SitlError::Flight(format!("{what}: no stdout")))?;
    let mut lines = BufReader::new(stdout).lines();
    let line = tokio::time::timeout(Duration::from_secs(20), lines.next_line())
        .await
        .map_err(|_| SitlError::Flight(format!("{what} did not report ready within 20 s")))?
        .map_err(SitlError::io(format!("read {what}'s output")))?
        .ok_or_else(|| SitlError::Flight(format!("{what} exited before it was ready")))?;
    if !line.contains(" ready ") {
        return Err(SitlError::Flight(format!(
            "{what}: unexpected first line {line:?}"
        )));
    }
    // Keep draining its stdout so the child never blocks on a full pipe.
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    Ok((child, line))
}

/// A ready line without the field `key=`.
pub fn no_field(key: &str) -> SitlError {
    SitlError::Flight(format!("autopilot ready line has no {key}="))
}

/// The value of `key=` in a ready line.
pub fn ready_field(line: &str, key: &str) -> Option<SocketAddr> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .and_then(|a| a.parse().ok())
}

/// A ground-station socket with a sequence number, signing when given a key.
pub struct GcsClient {
    /// The socket.
    pub sock: UdpSocket,
    /// The vehicle's GCS address.
    pub vehicle: SocketAddr,
    out: Outbox,
    signing: Option<SigningState>,
}

impl GcsClient {
    /// A client on `sock` towards `vehicle`.
    pub async fn new(sock: UdpSocket, vehicle: SocketAddr) -> Self {
        Self {
            sock,
            vehicle,
            out: Outbox::new(tern_link::GCS_SYSID, tern_link::GCS_COMPID),
            signing: None,
        }
    }

    /// Signs everything sent with `key` (link id `link_id`).
    pub fn with_signing(mut self, key: SigningKey, link_id: u8) -> Self {
        self.signing = Some(SigningState::new(key, link_id));
        self
    }

    /// Sends messages in one datagram.
    pub async fn send(&mut self, msgs: &[MavMessage]) -> Result<(), SitlError> {
        let mut d = Vec::new();
        let now = crate::signing_now();
        for m in msgs {
            let signing = self.signing.as_mut().map(|st| (st, now));
            self.out.encode_into(&mut d, m, signing);
        }
        self.sock
            .send_to(&d, self.vehicle)
            .await
            .map(|_| ())
            .map_err(SitlError::io("send to the vehicle"))
    }

    /// Sends `msgs` until a COMMAND_ACK for `cmd` arrives (5 tries, 1 s each); returns
    /// its result.
    pub async fn request(
        &mut self,
        msgs: &[MavMessage],
        cmd: MavCmd,
    ) -> Result<MavResult, SitlError> {
        let mut buf = vec![0u8; 4096];
        for _ in 0..5 {
            self.send(msgs).await?;
            let deadline = tokio::time::Instant::now() + Duration::from_secs(1);
            while let Ok(r) = tokio::time::timeout_at(deadline, self.sock.recv_from(&mut buf)).await
            {
                let Ok((n, _)) = r else { continue };
                for f in codec::decode(&buf[..n]).frames {
                    if let Frame::Message(_, MavMessage::COMMAND_ACK(a)) = f {
                        if a.command == cmd {
                            return Ok(a.result);
                        }
                    }
                }
            }
        }
        Err(SitlError::Flight(format!("no COMMAND_ACK for {cmd:?}")))
    }

    /// Waits for the vehicle's HEARTBEAT (up to `timeout`).
    pub async fn wait_heartbeat(&mut self, timeout: Duration) -> Result<(), SitlError> {
        let mut buf = vec![0u8; 4096];
        let deadline = tokio::time::Instant::now() + timeout;
        // A heartbeat of ours makes the vehicle learn us, in case it streams nowhere yet.
        self.send(&[convert::gcs_heartbeat()]).await?;
        while let Ok(r) = tokio::time::timeout_at(deadline, self.sock.recv_from(&mut buf)).await {
            let Ok((n, _)) = r else { continue };
            if codec::decode(&buf[..n])
                .frames
                .iter()
                .any(|f| matches!(f, Frame::Message(h, MavMessage::HEARTBEAT(_)) if h.system_id == u32::from(VEHICLE_SYSID)))
            {
                return Ok(());
            }
        }
        Err(SitlError::Flight("no HEARTBEAT from the vehicle".into()))
    }
}

fn override_flags(args: &ScenarioArgs, with_sensor: bool) -> Vec<String> {
    let mut v = vec![
        "--scenario".to_string(),
        args.scenario.display().to_string(),
    ];
    if let (true, Some(hz)) = (with_sensor, args.sensor_hz) {
        v.extend(["--sensor-hz".into(), hz.to_string()]);
    }
    if let Some(e) = args.estimator {
        v.extend(["--estimator".into(), e.as_str().to_string()]);
    }
    if let Some(c) = args.controller {
        v.extend(["--controller".into(), c.as_str().to_string()]);
    }
    if args.matched {
        v.push("--matched".into());
    }
    // The sensor set is the plant's; the autopilot reads it off each sample.
    if let (true, Some(r)) = (with_sensor, args.rates) {
        v.extend(["--rates".into(), r.as_str().to_string()]);
    }
    if let Some(n) = args.particles {
        v.extend(["--particles".into(), n.to_string()]);
    }
    v
}

/// Keeps the estimates of a record datagram (one or a batch).
fn take_estimates(bytes: &[u8], into: &mut HashMap<u64, [f64; 6]>) {
    match TruthMsg::from_bytes(bytes) {
        Some(TruthMsg::Estimate { t_us, estimate }) => {
            into.insert(t_us, estimate);
        }
        Some(TruthMsg::Estimates { estimates }) => into.extend(estimates),
        _ => {}
    }
}

/// Flies `scn` (loaded from `args`) once with `seed` through the two daemons in lockstep.
pub async fn fly(
    daemons: &Daemons,
    args: &ScenarioArgs,
    scn: &Scenario,
    seed: u64,
) -> Result<SitlFlight, SitlError> {
    let local = |_: ()| UdpSocket::bind("127.0.0.1:0");
    let truth_sock = local(())
        .await
        .map_err(SitlError::io("bind the truth socket"))?;
    let record_sock = local(())
        .await
        .map_err(SitlError::io("bind the record socket"))?;
    let gcs_sock = local(())
        .await
        .map_err(SitlError::io("bind the GCS socket"))?;
    let addr = |s: &UdpSocket| s.local_addr().map(|a| a.to_string()).unwrap_or_default();
    let mut ap_args = override_flags(args, false);
    ap_args.extend([
        "--seed".into(),
        seed.to_string(),
        "--plant".into(),
        "udpin:127.0.0.1:0".into(),
        "--gcs".into(),
        "udpin:127.0.0.1:0".into(),
        "--gcs-peer".into(),
        format!("udpout:{}", addr(&gcs_sock)),
        "--record".into(),
        format!("udpout:{}", addr(&record_sock)),
        "--mode".into(),
        "lockstep".into(),
    ]);
    let (_autopilot, ready) = spawn_ready(&daemons.autopilot, &ap_args, "tern-autopilot").await?;
    let plant_link = ready_field(&ready, "plant").ok_or_else(|| no_field("plant"))?;
    let gcs_addr = ready_field(&ready, "gcs").ok_or_else(|| no_field("gcs"))?;
    let mut gcs = GcsClient::new(gcs_sock, gcs_addr).await;
    gcs.wait_heartbeat(Duration::from_secs(10)).await?;
    // Force-arm: the flight starts at t = 0, before the first sample, as in-process.
    let r = gcs
        .request(
            &[convert::command_long(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                1.0,
                tern_link::FORCE_ARM_MAGIC,
            )],
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        )
        .await?;
    if r != MavResult::MAV_RESULT_ACCEPTED {
        return Err(SitlError::Flight(format!("arming refused: {r:?}")));
    }
    let mut plant_args = override_flags(args, true);
    plant_args.extend([
        "--seed".into(),
        seed.to_string(),
        "--autopilot".into(),
        format!("udpout:{plant_link}"),
        "--bind".into(),
        "udpin:127.0.0.1:0".into(),
        "--truth".into(),
        format!("udpout:{}", addr(&truth_sock)),
        "--gated".into(),
        "--mode".into(),
        "lockstep".into(),
    ]);
    tracing::debug!("autopilot up and armed");
    let spawned = Instant::now();
    let (_plant, ready) = spawn_ready(&daemons.plant, &plant_args, "tern-plant").await?;
    let plant_truth = ready_field(&ready, "truth")
        .ok_or_else(|| SitlError::Flight("plant ready line has no truth=".into()))?;
    // The flight's wall time runs from here: the plant is up and waits for its first
    // horizon (its start-up is a fixed cost, not part of the real-time factor).
    let started = Instant::now();
    tracing::debug!(after_s = spawned.elapsed().as_secs_f64(), "plant up");

    let steps = scn.control_steps();
    // The horizons: where `tern sim`'s in-memory ground station sends its setpoints.
    let boundaries = tern_sim::setpoint_times_us(scn);

    let mut rows: Vec<Row> = Vec::with_capacity(steps as usize);
    let mut estimates: HashMap<u64, [f64; 6]> = HashMap::new();
    let mut tbuf = vec![0u8; MAX_DATAGRAM];
    let mut rbuf = vec![0u8; MAX_DATAGRAM];
    let mut retries = 0;
    let mut done = false;
    let mut next = 0usize; // boundaries[next] is the pause we wait for
    let mut granted: Option<u64> = None;
    let stall = Duration::from_secs(30);
    while !done {
        tokio::select! {
            r = truth_sock.recv_from(&mut tbuf) => {
                let Ok((n, _)) = r else { continue };
                match TruthMsg::from_bytes(&tbuf[..n]) {
                    Some(TruthMsg::Row(r)) => rows.push(r),
                    Some(TruthMsg::Rows { rows: batch }) => rows.extend(batch),
                    Some(TruthMsg::Paused { t_us }) => {
                        if next < boundaries.len() - 1 && t_us == boundaries[next] {
                            let t0 = boundaries[next];
                            let reference = scn.reference_at(t0 as f64 * 1e-6);
                            let sp = convert::set_attitude_target((t0 / 1000) as u32, reference, VEHICLE_SYSID, AUTOPILOT_COMPID);
                            let rq = convert::command_long(MavCmd::MAV_CMD_REQUEST_MESSAGE, 83.0, 0.0);
                            let q0 = Instant::now();
                            let res = gcs.request(&[sp, rq], MavCmd::MAV_CMD_REQUEST_MESSAGE).await?;
                            tracing::trace!(us = q0.elapsed().as_micros() as u64, "setpoint confirmed");
                            if res != MavResult::MAV_RESULT_ACCEPTED {
                                return Err(SitlError::Flight(format!("setpoint confirmation refused: {res:?}")));
                            }
                            let t1 = boundaries[next + 1];
                            granted = Some(t1);
                            next += 1;
                        }
                        if let Some(t1) = granted {
                            // Also answers a repeated pause whose grant was lost.
                            let _ = truth_sock.send_to(&TruthMsg::RunUntil { t_us: t1 }.to_bytes(), plant_truth).await;
                        }
                    }
                    Some(TruthMsg::Done { retries: r, .. }) => {
                        retries = r;
                        done = true;
                    }
                    _ => {}
                }
            }
            r = record_sock.recv_from(&mut rbuf) => {
                let Ok((n, _)) = r else { continue };
                take_estimates(&rbuf[..n], &mut estimates);
            }
            _ = tokio::time::sleep(stall) => return Err(SitlError::Flight("SITL stalled: no truth for 30 s".into())),
        }
    }
    // Estimates may trail the last row by a datagram: take the ones still on the way, up to
    // the last sample's (the first samples may have none: the observer starts on them).
    let last_sample = rows
        .iter()
        .filter(|r| r.meas.is_some())
        .map(|r| r.t_us)
        .max();
    while last_sample.is_some_and(|t| !estimates.contains_key(&t)) {
        let Ok(Ok((n, _))) =
            tokio::time::timeout(Duration::from_millis(500), record_sock.recv_from(&mut rbuf))
                .await
        else {
            break;
        };
        take_estimates(&rbuf[..n], &mut estimates);
    }
    let wall_s = started.elapsed().as_secs_f64();
    if rows.len() as u64 != steps {
        return Err(SitlError::Flight(format!(
            "truth channel lost rows: {} of {steps}",
            rows.len()
        )));
    }
    rows.sort_by_key(|r| r.t_us);
    let fmax = scn.autopilot_config().model.motor.max_force_n;
    let mut record = RunRecord::default();
    for Row {
        t_us,
        truth,
        meas,
        applied_n,
        controls,
    } in rows
    {
        let truth = State::from_array(truth);
        let measurement =
            meas.map(|m| Measurement::from_wire(t_us, [m[0], m[1], m[2]], [m[3], m[4], m[5]]));
        let estimate = estimates.get(&t_us).map(|e| State::from_array(*e));
        // A sample without an estimate is one the observer waited on (its start), kept as
        // in-process runs keep it: for the noise and tracking columns, not the estimate's.
        if let Some(m) = measurement {
            record.samples.push(Sample {
                t_s: t_us as f64 * 1e-6,
                truth,
                measurement: m,
                estimate,
                reference_rad: scn.reference_at(t_us as f64 * 1e-6),
            });
        }
        record.rows.push(ControlRow {
            t_s: t_us as f64 * 1e-6,
            truth,
            measurement,
            estimate,
            reference_rad: scn.reference_at(t_us as f64 * 1e-6),
            motor_cmd_n: controls.map(|c| f64::from(c) * fmax),
            motor_applied_n: applied_n,
            saturation: Default::default(),
        });
    }
    Ok(SitlFlight {
        record,
        retries,
        wall_s,
    })
}
