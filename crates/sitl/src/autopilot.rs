//! The `tern-autopilot` daemon.

use crate::signing_now;
use crate::spin::{self, SpinSocket};
use crate::Mode;
use crate::SitlError;
use std::collections::BTreeMap;
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tern_autopilot::{AutopilotConfig, Vehicle, VehicleSettings};
use tern_link::signing::{SigningKey, SigningSnapshot, SigningState};
use tern_model::Measurement;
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

/// Signing settings of the GCS link.
#[derive(Debug, Clone)]
pub struct SigningOptions {
    /// The key (never logged).
    pub key: SigningKey,
    /// Our link id in outgoing signatures.
    pub link_id: u8,
    /// Timestamp file (JSON), loaded at start and rewritten atomically every second.
    pub state_file: Option<PathBuf>,
}

/// Timestamps restored after a restart are advanced by this much (signing units, 10 µs):
/// twice the persistence period, so nothing accepted before a crash can be replayed.
pub const SIGNING_RESTORE_MARGIN: u64 = 200_000;

fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Loads `NAME = value` lines (TOML) into the vehicle; returns how many applied. Values
/// that are unknown or refused are skipped with a warning, as a real autopilot does with a
/// stale parameter file.
pub fn load_params(v: &mut Vehicle, path: &Path) -> Result<usize, SitlError> {
    let text = match tern_sim::files::read_text(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(SitlError::Input(format!("{}: {e}", path.display()))),
    };
    let table: BTreeMap<String, f64> =
        toml::from_str(&text).map_err(|e| SitlError::Input(format!("{}: {e}", path.display())))?;
    let mut applied = 0;
    for (name, value) in table {
        match v.set_param(&name, value as f32) {
            Ok(_) => applied += 1,
            Err(e) => tracing::warn!(%name, %e, "parameter in {} skipped", path.display()),
        }
    }
    Ok(applied)
}

pub use tern_node::autopilot::params_text;

/// Writes every parameter to `path` atomically: a temporary file in the same folder,
/// flushed to disk, then renamed over the old one (a crash leaves the old or the new file,
/// never half of one).
pub fn save_params(v: &Vehicle, path: &Path) -> std::io::Result<()> {
    write_atomically(path, params_text(v).as_bytes())
}

/// The share of the control period a control step's particle filter may take.
pub const PF_BUDGET_SHARE: f64 = 0.5;

/// Particles the filter is timed with at start.
const PF_PROBE_PARTICLES: usize = 1000;

/// The most particles whose predict and update fit [`PF_BUDGET_SHARE`] of the control
/// period on this machine: the filter timed at start over a few control periods (a clock
/// read is the shell's job; the core takes the bound, [`Vehicle::set_max_particles`]).
pub fn measure_particle_limit(cfg: &AutopilotConfig, control_period: Duration) -> usize {
    use tern_estimate::{Observer, ParticleFilter, PfConfig};
    let pf_cfg = PfConfig {
        particles: PF_PROBE_PARTICLES,
        ..cfg.pf
    };
    let Ok(mut pf) = ParticleFilter::new(cfg.model, pf_cfg, 1) else {
        return tern_estimate::MAX_PARTICLES;
    };
    pf.set_threads(&tern_crew::CREW);
    let dt = control_period.as_secs_f64();
    let hover = [cfg.model.hover_thrust_n() / 4.0; 4];
    let sample = |k: u64| Measurement {
        time_us: k * 100_000,
        euler_rad: [0.01 * k as f64, 0.0, 0.0],
        rates_rad_s: None,
    };
    for k in 0..3 {
        pf.update(&sample(k));
        pf.predict(hover, dt);
    }
    let cycles = 20u32;
    let t0 = Instant::now();
    for k in 0..u64::from(cycles) {
        pf.predict(hover, dt);
        pf.update(&sample(3 + k));
    }
    let per_particle_s = t0.elapsed().as_secs_f64() / f64::from(cycles) / PF_PROBE_PARTICLES as f64;
    if per_particle_s.is_nan() || per_particle_s <= 0.0 {
        return tern_estimate::MAX_PARTICLES;
    }
    ((PF_BUDGET_SHARE * dt / per_particle_s) as usize).clamp(100, tern_estimate::MAX_PARTICLES)
}

/// The shortest time between two writes of the parameter file.
pub const PARAMS_WRITE_PERIOD: Duration = Duration::from_millis(500);

/// Persists the parameter file off the control path: a thread of its own writes the
/// latest table it was handed (older ones still waiting are dropped), at most once per
/// [`PARAMS_WRITE_PERIOD`], so a PARAM_SET flood costs the event loop a string, not an
/// fsync each. Dropping it writes what is still pending and waits for that write.
pub struct ParamsWriter {
    pending: std::sync::Arc<(std::sync::Mutex<WriterState>, std::sync::Condvar)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Default)]
struct WriterState {
    text: Option<String>,
    closing: bool,
    written: u64,
}

impl ParamsWriter {
    /// A writer of `path`.
    pub fn new(path: PathBuf) -> Self {
        let pending = std::sync::Arc::new((
            std::sync::Mutex::new(WriterState::default()),
            std::sync::Condvar::new(),
        ));
        let shared = pending.clone();
        let thread = std::thread::Builder::new()
            .name("params-writer".into())
            .spawn(move || Self::serve(&shared, &path))
            .ok();
        Self { pending, thread }
    }

    fn serve(shared: &(std::sync::Mutex<WriterState>, std::sync::Condvar), path: &Path) {
        let (lock, ready) = shared;
        let mut last_write: Option<Instant> = None;
        loop {
            let text = {
                let Ok(mut st) = lock.lock() else { return };
                while st.text.is_none() && !st.closing {
                    st = match ready.wait(st) {
                        Ok(s) => s,
                        Err(_) => return,
                    };
                }
                // Rate limit: wait out the period since the last write (a close cuts it
                // short), taking whatever newer table arrives meanwhile.
                while let Some(t) = last_write {
                    let left = PARAMS_WRITE_PERIOD.saturating_sub(t.elapsed());
                    if left.is_zero() || st.closing {
                        break;
                    }
                    st = match ready.wait_timeout(st, left) {
                        Ok((s, _)) => s,
                        Err(_) => return,
                    };
                }
                match st.text.take() {
                    Some(t) => t,
                    None => return, // closing with nothing left to write
                }
            };
            match write_atomically(path, text.as_bytes()) {
                Ok(()) => {
                    if let Ok(mut st) = lock.lock() {
                        st.written += 1;
                    }
                }
                Err(e) => tracing::error!(%e, "cannot write {}", path.display()),
            }
            last_write = Some(Instant::now());
        }
    }

    /// Hands over the table to write (replacing one not written yet).
    pub fn submit(&self, text: String) {
        let (lock, ready) = &*self.pending;
        if let Ok(mut st) = lock.lock() {
            st.text = Some(text);
            ready.notify_one();
        }
    }

    /// Writes done so far.
    pub fn written(&self) -> u64 {
        self.pending.0.lock().map_or(0, |st| st.written)
    }
}

impl Drop for ParamsWriter {
    fn drop(&mut self) {
        let (lock, ready) = &*self.pending;
        if let Ok(mut st) = lock.lock() {
            st.closing = true;
            ready.notify_one();
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Real-time samples over which the daemon's own handling time is reported.
pub const WORK_WINDOW: usize = 512;

/// Samples between two reports of the handling time.
const WORK_REPORT_EVERY: usize = 25;

/// The daemon's own time from a real-time sample's receipt (the receive returned) to its
/// answer's send (returned), over the last [`WORK_WINDOW`] samples: what the autopilot
/// adds to a sample's latency besides the kernel's and the host's wake-ups. Reported as
/// NAMED_VALUE_FLOAT `WORK_P50` and `WORK_P99` (µs) with the observer stream.
#[derive(Debug, Default)]
pub struct WorkTimes {
    us: Vec<f64>,
    next: usize,
    since_report: usize,
    sorted: Vec<f64>,
}

impl WorkTimes {
    /// Records one sample's handling time; every [`WORK_REPORT_EVERY`] samples, returns
    /// the window's median and 99th percentile (nearest rank).
    pub fn push(&mut self, us: f64) -> Option<(f64, f64)> {
        if self.us.len() < WORK_WINDOW {
            self.us.push(us);
        } else {
            self.us[self.next] = us;
        }
        self.next = (self.next + 1) % WORK_WINDOW;
        self.since_report += 1;
        if self.since_report < WORK_REPORT_EVERY {
            return None;
        }
        self.since_report = 0;
        self.sorted.clone_from(&self.us); // no allocation once the window is full
        Some(crate::stats::percentiles(&mut self.sorted))
    }
}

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

/// The GCS link's signing state, restored from its state file where one exists, and
/// that file.
fn signing(opts: &AutopilotOptions) -> Result<(Option<SigningState>, Option<PathBuf>), SitlError> {
    let Some(so) = &opts.signing else {
        return Ok((None, None));
    };
    let mut st = SigningState::new(so.key.clone(), so.link_id);
    if let Some(path) = &so.state_file {
        let refused =
            |e: &dyn std::fmt::Display| SitlError::Input(format!("{}: {e}", path.display()));
        match tern_sim::files::read_capped(path, tern_sim::files::MAX_INPUT_BYTES) {
            Ok(b) => {
                let snap =
                    serde_json::from_slice::<SigningSnapshot>(&b).map_err(|e| refused(&e))?;
                st.restore(&snap, SIGNING_RESTORE_MARGIN);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(refused(&e)),
        }
    }
    Ok((Some(st), so.state_file.clone()))
}

/// Runs the daemon until Ctrl-C / SIGTERM (then exits cleanly). Prints the ready line.
pub async fn run(opts: AutopilotOptions) -> Result<(), SitlError> {
    let (vehicle, system_id) = vehicle(&opts)?;
    let speed = opts.speed.unwrap_or(1.0);
    let (signing, signing_file) = signing(&opts)?;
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

/// The daemon's clock in simulated µs: the wall clock times the speed, or, in lockstep
/// paced by its plant, the plant's ticks (between two ticks it runs on, at most one control
/// period past the last). It never runs backwards: when ticks resume after a pause, or a
/// plant starts again from zero, it goes on from where it was.
pub struct SimClock {
    start: Instant,
    speed: f64,
    period_us: u64,
    /// Whether the plant's ticks drive it.
    ticks: bool,
    /// Added to a tick's time.
    offset_us: u64,
    /// The last tick seen, and when.
    last: Option<(u64, Instant)>,
    /// The latest time given out.
    floor_us: std::cell::Cell<u64>,
}

/// Ticks older than this (wall time) no longer drive the clock: the plant paused or left,
/// and the link's timeouts run on.
const TICKS_STALE: Duration = Duration::from_millis(250);

impl SimClock {
    /// A clock from `start`; `ticks` makes the plant's ticks drive it.
    pub fn new(start: Instant, speed: f64, period_us: u64, ticks: bool) -> Self {
        Self {
            start,
            speed,
            period_us,
            ticks,
            offset_us: 0,
            last: None,
            floor_us: std::cell::Cell::new(0),
        }
    }

    /// Simulated µs in `d` of wall time.
    fn scaled_us(&self, d: Duration) -> u64 {
        (d.as_secs_f64() * 1e6 * self.speed) as u64
    }

    /// Now, simulated µs.
    pub fn now_us(&self) -> u64 {
        let t = match self.last {
            Some((t, at)) if self.ticks => {
                let e = at.elapsed();
                // Between ticks: on, but never past where the next tick will be; once
                // the ticks are stale, on at the speed.
                // Saturating: a tick's time is the plant's word, whatever it says.
                self.offset_us
                    .saturating_add(t)
                    .saturating_add(match e.checked_sub(TICKS_STALE) {
                        None => self.scaled_us(e).min(self.period_us),
                        Some(past) => self.period_us.saturating_add(self.scaled_us(past)),
                    })
            }
            _ => self.scaled_us(self.start.elapsed()),
        };
        let t = t.max(self.floor_us.get());
        self.floor_us.set(t);
        t
    }

    /// The node's last tick after a plant datagram (lockstep).
    pub fn ticked(&mut self, tick_us: Option<u64>) {
        if !self.ticks {
            return;
        }
        let Some(t) = tick_us else { return };
        if self.last.is_some_and(|(l, _)| l == t) {
            return;
        }
        let now = self.now_us();
        // A tick behind the clock (the first, a restarted plant, ticks after a pause):
        // the offset carries the clock on from where it is.
        if self.offset_us.saturating_add(t) < now {
            self.offset_us = now - t;
        }
        self.last = Some((t, Instant::now()));
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_paced_lockstep_clock_follows_the_ticks_and_never_runs_back() {
        let period_us = 4_000;
        let mut c = SimClock::new(Instant::now(), 5.0, period_us, true);
        // A plant that starts after us: its first tick carries the clock on, not back.
        let before = c.now_us();
        c.ticked(Some(0));
        assert!(c.now_us() >= before);
        // Ticks ahead of the clock drive it, and between two it stays within one period.
        c.ticked(Some(8_000_000));
        let t = c.now_us();
        assert!((8_000_000..=8_000_000 + period_us).contains(&t), "{t}");
        c.ticked(Some(8_004_000));
        assert!(c.now_us() >= 8_004_000);
        // A restarted plant (its ticks from zero) moves it on from where it was.
        let at = c.now_us();
        c.ticked(Some(0));
        assert!(c.now_us() >= at);
        c.ticked(Some(period_us));
        assert!(c.now_us() >= at + period_us, "its ticks drive it again");
        // A wild tick (the largest time there is) neither panics nor runs it backwards.
        let at = c.now_us();
        c.ticked(Some(u64::MAX));
        assert!(c.now_us() >= at);
        c.ticked(Some(0));
        assert!(c.now_us() >= at);
        // Without ticks driving it, it is the wall clock times the speed (near 0 here).
        let mut f = SimClock::new(Instant::now(), 5.0, period_us, false);
        f.ticked(Some(8_000_000));
        assert!(f.now_us() < 1_000_000);
    }

    #[test]
    fn a_flood_of_tables_is_written_a_few_times_ending_with_the_last() {
        let dir = std::env::temp_dir().join(format!("tern-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("params.toml");
        let w = ParamsWriter::new(path.clone());
        // As fast as the event loop can hand them over: no wait on the disk here.
        for k in 0..5000 {
            w.submit(format!("K = {k}\n"));
        }
        drop(w); // closes: what is pending is written before it returns
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "K = 4999\n");
        let w = ParamsWriter::new(path.clone());
        w.submit("A = 1\n".into());
        w.submit("A = 2\n".into());
        drop(w);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "A = 2\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_writer_waits_out_its_period_between_writes() {
        let dir = std::env::temp_dir().join(format!("tern-params-p-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let w = ParamsWriter::new(dir.join("p.toml"));
        let t0 = Instant::now();
        let mut submitted = 0u32;
        // Submit for 1.2 s (a bounded loop on the test's own clock, checking the writer's
        // count, not waiting on it).
        while t0.elapsed() < Duration::from_millis(1200) {
            w.submit(format!("K = {submitted}\n"));
            submitted += 1;
            std::thread::yield_now();
        }
        let written = w.written();
        assert!(submitted > 1000, "{submitted}");
        // The first write at once, then at most one per period: 1.2 s / 0.5 s -> 3.
        assert!(
            (1..=3).contains(&written),
            "{written} writes of {submitted} tables"
        );
        drop(w);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn handling_times_are_reported_over_the_last_window() {
        // Against a model: the last WORK_WINDOW values kept in order, ranked by sorting.
        let mut w = WorkTimes::default();
        let mut model: std::collections::VecDeque<f64> = Default::default();
        let mut x = 12345u64;
        let mut reports = 0;
        for k in 1..=3 * WORK_WINDOW + 7 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let us = (x >> 40) as f64; // up to 2^24 µs, in no order
            model.push_back(us);
            if model.len() > WORK_WINDOW {
                model.pop_front();
            }
            match w.push(us) {
                Some((p50, p99)) => {
                    reports += 1;
                    assert_eq!(k % WORK_REPORT_EVERY, 0, "a report only every few samples");
                    let mut v: Vec<f64> = model.iter().copied().collect();
                    v.sort_by(f64::total_cmp);
                    let rank = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
                    assert_eq!((p50, p99), (rank(0.5), rank(0.99)), "after {k} samples");
                }
                None => assert_ne!(k % WORK_REPORT_EVERY, 0),
            }
        }
        assert_eq!(reports, (3 * WORK_WINDOW + 7) / WORK_REPORT_EVERY);
    }
}
