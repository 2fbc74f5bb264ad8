//! The `tern-autopilot` daemon: two sockets pumped around
//! [`tern_node::autopilot::AutopilotNode`] ([`run`]), with its disk state in
//! [`crate::persist`] and its clock and timings in [`crate::timing`].

use crate::persist::{
    load_params, restore_signing, write_atomically, ParamsWriter, SigningOptions,
};
use crate::signing_now;
use crate::spin::{self, SpinSocket};
use crate::timing::{measure_particle_limit, SimClock, WorkTimes};
use crate::Mode;
use crate::SitlError;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tern_autopilot::{AutopilotConfig, Vehicle, VehicleSettings};
use tern_node::autopilot::{AutopilotNode, Event, Link, NodeOptions, Target};
use tokio::net::UdpSocket;

/// Settings of the daemon.
#[derive(Debug, Clone)]
pub struct AutopilotOptions {
    /// The autopilot's configuration (its own model copy, LQR, observer).
    pub config: AutopilotConfig,
    /// Timeouts and stream rates.
    pub settings: VehicleSettings,
    /// Seed of the observer's randomness (derive it as `tern sim` does to compare runs).
    pub seed: u64,
    /// Plant link: where to listen for the plant.
    pub plant_bind: SocketAddr,
    /// Plant link: the only address samples are taken from (default: the first plant that
    /// sends, replaced only after it falls silent; [`tern_link::plantlink`]).
    pub plant_peer: Option<SocketAddr>,
    /// GCS link: where to listen for ground stations.
    pub gcs_bind: SocketAddr,
    /// Ground stations to stream to even before they speak (e.g. 127.0.0.1:14550).
    pub gcs_peers: Vec<SocketAddr>,
    /// Lockstep (step on the plant's ticks) or real time (step on our own clock).
    pub mode: Mode,
    /// Control period (simulated time).
    pub control_period: Duration,
    /// Simulated time over wall time; every timeout and stream rate is in simulated time,
    /// and so is what the vehicle stamps its MAVLink with. Real time runs at it (1 when
    /// `None`). Lockstep given a speed is paced by its plant ([`crate::plant::PlantOptions`]):
    /// the ground-station link then runs on the plant's ticks ([`SimClock`]); without one the
    /// plant runs as fast as it can and that link on the wall clock.
    pub speed: Option<f64>,
    /// Where to send the estimate after each measurement (scoring), if anywhere.
    pub record: Option<SocketAddr>,
    /// Announce MAV_AUTOPILOT_GENERIC instead of PX4 in the heartbeat.
    pub generic: bool,
    /// The vehicle's MAVLink system id (`None`: the `MAV_SYS_ID` parameter's, from the
    /// parameter file or its default).
    pub system_id: Option<u8>,
    /// Arm at start-up, as soon as possible (for unattended SITL).
    pub arm_on_start: bool,
    /// Parameter file: loaded at start, rewritten (atomically) after every change.
    pub params_file: Option<PathBuf>,
    /// MAVLink 2 signing on the GCS link: the key, and where its timestamps persist.
    pub signing: Option<SigningOptions>,
    /// Telemetry log: every CRC-valid frame sent or received on both links, stamped
    /// with the wall clock (`.tlog`, as MAVProxy writes them).
    pub tlog: Option<PathBuf>,
    /// Lockstep: poll the plant and GCS links this long for the next datagram before
    /// sleeping ([`crate::spin`]; zero never polls; real time never does).
    pub spin: Duration,
}

pub use tern_node::autopilot::params_text;

/// The vehicle the options describe: its parameter file loaded, the system id given
/// written into its table (else the table's own), its particles bounded by what fits
/// the wall-clock control period on this machine.
fn vehicle(opts: &AutopilotOptions) -> Result<(Vehicle, u8), SitlError> {
    let mut vehicle = Vehicle::new(opts.config, opts.settings, opts.seed)
        .map_err(|e| SitlError::Input(e.to_string()))?;
    vehicle.set_threads(&tern_crew::CREW);
    if let Some(path) = &opts.params_file {
        let n = load_params(&mut vehicle, path)?;
        tracing::info!(n, "parameters loaded from {}", path.display());
    }
    let system_id = match opts.system_id {
        Some(id) => {
            if vehicle.settings().system_id != id {
                let _ = vehicle.set_param("MAV_SYS_ID", f32::from(id));
            }
            id
        }
        None => vehicle.settings().system_id,
    };
    let wall_period = opts.control_period.div_f64(opts.speed.unwrap_or(1.0));
    let max_particles = measure_particle_limit(&opts.config, wall_period);
    vehicle.set_max_particles(max_particles);
    tracing::info!(max_particles, "particles that fit the control period");
    Ok((vehicle, system_id))
}

/// Runs the daemon until Ctrl-C / SIGTERM (then exits cleanly). Prints the ready line.
pub async fn run(opts: AutopilotOptions) -> Result<(), SitlError> {
    let (vehicle, system_id) = vehicle(&opts)?;
    let speed = opts.speed.unwrap_or(1.0);
    let (signing, signing_file) = restore_signing(opts.signing.as_ref())?;
    let plant_link = SpinSocket::bind(opts.plant_bind).map_err(SitlError::io(format!(
        "bind plant link {}",
        opts.plant_bind
    )))?;
    let plant_sock = plant_link.tokio();
    let gcs_link = SpinSocket::bind(opts.gcs_bind)
        .map_err(SitlError::io(format!("bind GCS link {}", opts.gcs_bind)))?;
    let gcs_sock = gcs_link.tokio();
    let record_sock = match opts.record {
        Some(to) => Some((
            UdpSocket::bind("127.0.0.1:0")
                .await
                .map_err(SitlError::io("bind the recorder's socket"))?,
            to,
        )),
        None => None,
    };
    let mut tlog = match &opts.tlog {
        Some(p) => Some(crate::flightlog::DaemonLog::create(p)?),
        None => None,
    };
    println!(
        "tern-autopilot ready plant={} gcs={}",
        plant_sock
            .local_addr()
            .map_err(SitlError::io("plant link address"))?,
        gcs_sock
            .local_addr()
            .map_err(SitlError::io("GCS link address"))?
    );
    let mut node = AutopilotNode::new(
        vehicle,
        NodeOptions {
            mode: opts.mode,
            gcs_peers: opts.gcs_peers.clone(),
            plant_peer: opts.plant_peer,
            generic: opts.generic,
            system_id,
            arm_on_start: opts.arm_on_start,
            record: record_sock.is_some(),
            persist_signing: signing_file.is_some(),
            signing,
            control_period_us: opts.control_period.as_micros() as u64,
            // Every 10 ms of wall time, at most every 500 µs of it faster than real time.
            telemetry_period_us: ((TELEMETRY_PERIOD.as_secs_f64() * 1e6) as u64)
                .max((TELEMETRY_MIN_WALL.as_secs_f64() * 1e6 * speed) as u64),
            // Faster than real time the wall control period falls near the timers'
            // millisecond: late steps keep their grid time, so the control rate in
            // simulated time holds.
            catch_up: speed != 1.0,
        },
    );
    let mut pump = Pump {
        plant: plant_sock,
        gcs: gcs_sock,
        record: record_sock,
        tlog: tlog.as_mut(),
        params: opts.params_file.clone().map(ParamsWriter::new),
        signing_file,
    };
    let start = Instant::now();
    let mut clock = SimClock::new(
        start,
        speed,
        opts.control_period.as_micros() as u64,
        opts.mode == Mode::Lockstep && opts.speed.is_some(),
    );
    let mut plant_buf = vec![0u8; crate::DATAGRAM_BYTES];
    let mut gcs_buf = vec![0u8; crate::DATAGRAM_BYTES];
    let mut work = WorkTimes::default();
    let shutdown = crate::shutdown_signal();
    tokio::pin!(shutdown);
    loop {
        // Lockstep: poll both links a while before sleeping (the next tick, or the
        // harness's setpoint at a horizon, is usually microseconds away). With nothing
        // within the poll (a pause, the end; or polling off) the recorder gets what we have.
        if opts.mode == Mode::Lockstep && !spin::wait_any(&[&plant_link, &gcs_link], opts.spin) {
            node.flush_record();
            pump.drain(&mut node, clock.now_us()).await;
        }
        // The node's timers first: a due control step or telemetry runs before any ground
        // station's datagram, so a flood on the GCS port can delay neither.
        let now_us = clock.now_us();
        let due_us = node.poll_timeout();
        if due_us <= now_us {
            node.handle_timeout(now_us, signing_now());
            pump.drain(&mut node, clock.now_us()).await;
            continue;
        }
        let wake =
            tokio::time::Instant::now() + Duration::from_micros(due_us - now_us).div_f64(speed);
        tokio::select! {
            // Priorities: samples, then the node's timers, then ground stations (each GCS
            // datagram's work is bounded by the decoder).
            biased;
            _ = &mut shutdown => break,
            r = plant_sock.recv_from(&mut plant_buf) => {
                let received = Instant::now();
                let Ok((n, from)) = r else { continue };
                pump.log(&plant_buf[..n]);
                let outcome = node.handle_plant(&plant_buf[..n], from, clock.now_us());
                clock.ticked(node.last_tick_us());
                pump.drain(&mut node, clock.now_us()).await;
                if outcome.answered_sample {
                    if let Some((p50, p99)) = work.push(received.elapsed().as_secs_f64() * 1e6) {
                        node.report_work(p50, p99);
                    }
                }
            }
            _ = tokio::time::sleep_until(wake) => {}
            r = gcs_sock.recv_from(&mut gcs_buf) => {
                let Ok((n, from)) = r else { continue };
                pump.log(&gcs_buf[..n]);
                node.handle_gcs(&gcs_buf[..n], from, clock.now_us(), signing_now());
                pump.drain(&mut node, clock.now_us()).await;
            }
        }
    }
    node.shutdown(clock.now_us(), signing_now());
    pump.drain(&mut node, clock.now_us()).await;
    Ok(())
}

/// Telemetry's period in wall time ...
const TELEMETRY_PERIOD: Duration = Duration::from_millis(10);
/// ... and at the most, faster than real time, this often in wall time.
const TELEMETRY_MIN_WALL: Duration = Duration::from_micros(500);

/// The daemon's I/O: the sockets, the telemetry log and the files a node asks to have
/// written.
struct Pump<'a> {
    plant: &'a UdpSocket,
    gcs: &'a UdpSocket,
    record: Option<(UdpSocket, SocketAddr)>,
    tlog: Option<&'a mut crate::flightlog::DaemonLog>,
    params: Option<ParamsWriter>,
    signing_file: Option<PathBuf>,
}

impl Pump<'_> {
    /// Logs a datagram's frames, when a telemetry log is open.
    fn log(&mut self, bytes: &[u8]) {
        if let Some(l) = self.tlog.as_deref_mut() {
            l.datagram(bytes);
        }
    }

    /// Sends what the node has to send and persists what it asks for (a signing state that
    /// frames wait for is written before they are acted on).
    async fn drain(&mut self, node: &mut AutopilotNode, now_us: u64) {
        loop {
            while let Some(ev) = node.poll_event() {
                match ev {
                    Event::ParamsChanged(text) => {
                        if let Some(w) = &self.params {
                            w.submit(text);
                        }
                    }
                    Event::SaveSigning {
                        snapshot,
                        before_acting,
                    } => {
                        if let Some(path) = &self.signing_file {
                            let bytes = serde_json::to_vec(&snapshot).unwrap_or_default();
                            if let Err(e) = write_atomically(path, &bytes) {
                                tracing::error!(%e, "cannot write {}", path.display());
                            }
                        }
                        if before_acting {
                            node.resume_gcs(now_us, signing_now());
                        }
                    }
                }
            }
            let Some(t) = node.poll_transmit() else { break };
            if t.link != Link::Record {
                self.log(&t.bytes);
            }
            match (t.link, t.to) {
                (Link::Plant, Target::One(to)) => {
                    let _ = self.plant.send_to(&t.bytes, to).await;
                }
                (Link::Gcs, Target::One(to)) => {
                    let _ = self.gcs.send_to(&t.bytes, to).await;
                }
                (Link::Gcs, Target::Peers) => {
                    for to in node.gcs_peers().collect::<Vec<_>>() {
                        let _ = self.gcs.send_to(&t.bytes, to).await;
                    }
                }
                (Link::Record, _) => {
                    if let Some((s, to)) = &self.record {
                        let _ = s.send_to(&t.bytes, *to).await;
                    }
                }
                _ => {}
            }
        }
    }
}
