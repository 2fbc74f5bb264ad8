//! The `tern-plant` daemon.

use crate::spin::SpinSocket;
use crate::truth::{Row, TruthMsg, ROWS_PER_BATCH};
use crate::Mode;
use std::net::SocketAddr;
use std::time::Duration;
use tern_link::codec::{self, Frame};
use tern_link::convert;
use tern_link::outbox::Outbox;
use tern_link::{MavHeader, MavMessage, PLANT_COMPID, PLANT_SYSID, VEHICLE_SYSID};
use tern_model::Measurement;
use tern_plant::{Plant, Truth};
use tern_sim::Scenario;
use tokio::net::UdpSocket;

/// A command this far (µs) behind the last one taken comes from an autopilot that
/// started again (its clock elsewhere): it is taken, and ordering starts from it.
pub const COMMAND_RESTART_US: u64 = 1_000_000;

/// Whether a frame from `from` with `header` speaks for the autopilot: its address (the
/// one the plant sends to) and its vehicle's system id. Anyone else is refused.
pub fn from_autopilot(
    from: SocketAddr,
    header: &MavHeader,
    autopilot: SocketAddr,
    system_id: u8,
) -> bool {
    from == autopilot && header.system_id == u32::from(system_id)
}

/// Whether to apply a real-time command stamped `stamp_us`, given the stamp of the last
/// one applied: newer ones are; reordered or duplicated ones are not (they would roll the
/// motors back); one far older ([`COMMAND_RESTART_US`]) is a restarted autopilot's and is.
pub fn accept_command(last_us: &mut Option<u64>, stamp_us: u64) -> bool {
    let take = match *last_us {
        None => true,
        Some(t) => stamp_us > t || stamp_us.saturating_add(COMMAND_RESTART_US) < t,
    };
    if take {
        *last_us = Some(stamp_us);
    }
    take
}

/// The plant's side of the plant link without I/O: which actuator commands it applies.
/// Both loops hand each datagram received in here, with its source; the fuzz target
/// ([`fuzz_input`]) drives the same code.
#[derive(Debug, Clone)]
pub struct CommandIntake {
    autopilot: SocketAddr,
    system_id: u8,
    last_cmd_us: Option<u64>,
    refused: u64,
}

impl CommandIntake {
    /// Commands are taken from `autopilot` only (the address the plant sends to), sent as
    /// `system_id` (its vehicle's).
    pub fn new(autopilot: SocketAddr, system_id: u8) -> Self {
        Self {
            autopilot,
            system_id,
            last_cmd_us: None,
            refused: 0,
        }
    }

    /// Real time: the controls of the newest command in one datagram from `from`, if it
    /// holds one to apply (ordered by [`accept_command`]); a stranger's are refused and
    /// counted.
    pub fn realtime(&mut self, bytes: &[u8], from: SocketAddr) -> Option<[f32; 4]> {
        let mut taken = None;
        for f in codec::decode(bytes).frames {
            let Frame::Message(hd, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f else {
                continue;
            };
            if !from_autopilot(from, &hd, self.autopilot, self.system_id) {
                self.refused += 1;
                if self.refused.is_power_of_two() {
                    tracing::warn!(%from, refused = self.refused, "actuator commands from a stranger refused");
                }
                continue;
            }
            if accept_command(&mut self.last_cmd_us, h.time_usec) {
                taken = Some(convert::controls_from_actuators(&h));
            }
        }
        taken
    }

    /// Lockstep: the controls that answer tick `t_us` in one datagram from `from`, if
    /// it holds the answer (a stranger's are refused and counted, other ticks' ignored).
    pub fn lockstep(&mut self, bytes: &[u8], from: SocketAddr, t_us: u64) -> Option<[f32; 4]> {
        for f in codec::decode(bytes).frames {
            let Frame::Message(hd, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f else {
                continue;
            };
            if !from_autopilot(from, &hd, self.autopilot, self.system_id) {
                self.refused += 1;
                continue;
            }
            if h.time_usec == t_us {
                return Some(convert::controls_from_actuators(&h));
            }
        }
        None
    }

    /// Commands refused as a stranger's.
    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// Whether a datagram from `from` (not the autopilot) leaves the commands untouched.
    fn stranger_refused(&mut self, bytes: &[u8], from: SocketAddr) -> bool {
        let before = self.last_cmd_us;
        self.realtime(bytes, from).is_none() && self.last_cmd_us == before
    }
}

/// One `plant_datagram` fuzz input through the plant's own per-datagram code
/// ([`CommandIntake`], both loops): the bytes as a datagram from the autopilot and from a
/// stranger, then as the payload of CRC-valid HIL_ACTUATOR_CONTROLS frames from each
/// (the first byte picking the sender's system id). The fuzz target and the corpus replay
/// both call this. Invariants: every control taken is finite and within [0, 1]; nothing
/// is taken from a stranger.
pub fn fuzz_input(data: &[u8]) {
    let ap = SocketAddr::from(([127, 0, 0, 1], 14560));
    let stranger = SocketAddr::from(([127, 0, 0, 1], 40000));
    let sysid = data.first().copied().unwrap_or(VEHICLE_SYSID);
    let framed = tern_link::fuzz::frame(93, sysid, data.get(1..).unwrap_or(&[]));
    let own = tern_link::fuzz::frame(93, VEHICLE_SYSID, data.get(1..).unwrap_or(&[]));
    let mut rt = CommandIntake::new(ap, VEHICLE_SYSID);
    let mut ls = CommandIntake::new(ap, VEHICLE_SYSID);
    let in_range = |c: [f32; 4]| c.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x));
    for bytes in [data, &framed, &own] {
        assert!(rt.stranger_refused(bytes, stranger));
        if let Some(c) = rt.realtime(bytes, ap) {
            assert!(in_range(c), "controls {c:?}");
        }
        for t_us in [0, 4_000, u64::MAX] {
            assert_eq!(ls.lockstep(bytes, stranger, t_us), None);
            if let Some(c) = ls.lockstep(bytes, ap, t_us) {
                assert!(in_range(c), "controls {c:?}");
            }
        }
    }
}

/// The speed factor achieved after `sim_s` of simulated time in `wall_s` of wall time,
/// when it falls more than 5 % short of the `asked` one (the machine cannot keep up).
pub fn lagging(sim_s: f64, wall_s: f64, asked: f64) -> Option<f64> {
    let achieved = sim_s / wall_s.max(1e-9);
    (achieved < 0.95 * asked).then_some(achieved)
}

/// Where the machine cannot keep up, the plant says so: the achieved factor, every 5 s of
/// wall time.
struct Pace {
    started: std::time::Instant,
    next_report_s: f64,
    speed: f64,
}

impl Pace {
    fn new(speed: f64) -> Self {
        Self {
            started: std::time::Instant::now(),
            next_report_s: 5.0,
            speed,
        }
    }

    /// The wall-clock instant simulated time `t_us` is due at.
    fn due(&self, t_us: u64) -> std::time::Instant {
        self.started + Duration::from_micros(t_us).div_f64(self.speed)
    }

    /// Warns when the simulated time flown, `sim_us`, lags the wall clock's pace.
    fn check(&mut self, sim_us: u64) {
        let wall_s = self.started.elapsed().as_secs_f64();
        if wall_s >= self.next_report_s {
            self.next_report_s += 5.0;
            if let Some(achieved) = lagging(sim_us as f64 * 1e-6, wall_s, self.speed) {
                tracing::warn!(
                    achieved,
                    asked = self.speed,
                    "the machine cannot keep up: simulated time runs {achieved:.2} times the wall clock, not {}",
                    self.speed
                );
            }
        }
    }
}

/// Settings of one plant run.
#[derive(Debug, Clone)]
pub struct PlantOptions {
    /// What to fly.
    pub scenario: Scenario,
    /// Run seed (the plant's noise stream is derived from it as in `tern sim`).
    pub seed: u64,
    /// Where the autopilot's plant link listens.
    pub autopilot: SocketAddr,
    /// The system id the autopilot's commands come from (its vehicle's).
    pub autopilot_sysid: u8,
    /// Simulated time over wall time. Real time runs at it (1 when `None`). Lockstep is
    /// paced at it when given (each step still waits for its answer, so the autopilot never
    /// falls behind the plant, as PX4's lockstep with a speed factor), and runs as fast as
    /// it can when `None`.
    pub speed: Option<f64>,
    /// Local address of the plant's socket (port 0 for any).
    pub bind: SocketAddr,
    /// Where truth goes, if anywhere.
    pub truth: Option<SocketAddr>,
    /// Lockstep or real time.
    pub mode: Mode,
    /// Lockstep only: wait for `RunUntil` horizons on the truth channel.
    pub gated: bool,
    /// Lockstep: re-send a tick after this long without its answer.
    pub answer_timeout: Duration,
    /// Lockstep: give up after this many re-sends of one tick.
    pub max_retries: u32,
    /// Run past the scenario's duration until killed (for containers and fleets); in
    /// lockstep also wait for an absent autopilot as long as it takes.
    pub forever: bool,
    /// Lockstep: poll for the answer this long before sleeping ([`crate::spin`]; zero
    /// never polls).
    pub spin: Duration,
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlantReport {
    /// Control steps flown.
    pub steps: u64,
    /// Ticks re-sent (lockstep).
    pub retries: u64,
}

/// The truth row of one control step.
fn row(t_us: u64, truth: &Truth, meas: Option<&Measurement>, controls: [f32; 4]) -> Row {
    Row {
        t_us,
        truth: truth.state.to_array(),
        meas: meas.map(|m| {
            let [a, b, c] = m.euler_rad;
            let [p, q, r] = m.wire_rates();
            [a, b, c, p, q, r]
        }),
        applied_n: truth.applied_forces_n,
        controls,
    }
}

/// Runs the plant until the scenario ends (or forever). Prints the ready line first.
pub async fn run(opts: PlantOptions) -> Result<PlantReport, String> {
    let scn = &opts.scenario;
    let mut plant = tern_sim::plant_for(scn, opts.seed).map_err(|e| e.to_string())?;
    let sock = SpinSocket::bind(opts.bind).map_err(|e| format!("bind {}: {e}", opts.bind))?;
    let truth_sock = match opts.truth {
        Some(_) => Some(
            SpinSocket::bind(([127, 0, 0, 1], 0).into())
                .map_err(|e| format!("truth socket: {e}"))?,
        ),
        None => None,
    };
    println!(
        "tern-plant ready link={} truth={}",
        sock.tokio().local_addr().map_err(|e| e.to_string())?,
        truth_sock
            .as_ref()
            .and_then(|s| s.tokio().local_addr().ok())
            .map(|a| a.to_string())
            .unwrap_or_else(|| "-".into())
    );
    let truth = TruthOut {
        sock: truth_sock,
        to: opts.truth,
        spin: opts.spin,
    };
    match opts.mode {
        Mode::Lockstep => lockstep(&opts, &mut plant, &sock, &truth).await,
        Mode::Realtime => realtime(&opts, &mut plant, sock.tokio(), &truth).await,
    }
}

/// The truth channel's sending end (awaited sends: a datagram is never dropped for a
/// socket whose readiness is not known yet).
struct TruthOut {
    sock: Option<SpinSocket>,
    to: Option<SocketAddr>,
    /// How long to poll for a horizon before sleeping.
    spin: Duration,
}

impl TruthOut {
    async fn send(&self, msg: &TruthMsg) {
        if let (Some(s), Some(to)) = (&self.sock, self.to) {
            let _ = s.tokio().send_to(&msg.to_bytes(), to).await;
        }
    }

    /// Sends the rows kept so far as one datagram, if any.
    async fn flush(&self, rows: &mut Vec<Row>) {
        if !rows.is_empty() {
            // A fresh batch keeps its capacity: no regrowth within the next batch.
            let batch = Vec::with_capacity(ROWS_PER_BATCH);
            self.send(&TruthMsg::Rows {
                rows: std::mem::replace(rows, batch),
            })
            .await;
        }
    }
}

async fn lockstep(
    opts: &PlantOptions,
    plant: &mut Plant,
    sock: &SpinSocket,
    truth_out: &TruthOut,
) -> Result<PlantReport, String> {
    let scn = &opts.scenario;
    let dt_us = scn.control_period_us();
    let per_sample = scn.steps_per_sample();
    let steps = if opts.forever {
        u64::MAX
    } else {
        scn.control_steps()
    };
    let mut pace = opts.speed.map(Pace::new);
    let mut horizon_us = if opts.gated { 0 } else { u64::MAX };
    let mut retries = 0u64;
    let mut out = Outbox::new(PLANT_SYSID, PLANT_COMPID);
    let mut buf = vec![0u8; 2048];
    let mut rows = Vec::with_capacity(ROWS_PER_BATCH);
    // The step's datagram (a sample and the tick), reused.
    let mut datagram = Vec::with_capacity(96);
    let mut intake = CommandIntake::new(opts.autopilot, opts.autopilot_sysid);
    for k in 0..steps {
        let t_us = k * dt_us;
        while t_us >= horizon_us {
            truth_out.flush(&mut rows).await;
            horizon_us = wait_for_horizon(truth_out, t_us).await?;
        }
        if let Some(p) = pace.as_mut() {
            let due = p.due(t_us);
            if due > std::time::Instant::now() {
                tokio::time::sleep_until(due.into()).await;
            }
            p.check(t_us);
        }
        let truth = plant.truth();
        let meas = k.is_multiple_of(per_sample).then(|| plant.sample());
        datagram.clear();
        if let Some(m) = &meas {
            out.encode_into(&mut datagram, &convert::attitude_from_measurement(m), None);
        }
        out.encode_into(&mut datagram, &convert::tick(t_us), None);
        let mut tries = 0u32;
        let controls = 'answer: loop {
            sock.tokio()
                .send_to(&datagram, opts.autopilot)
                .await
                .map_err(|e| format!("send to autopilot: {e}"))?;
            let deadline = tokio::time::Instant::now() + opts.answer_timeout;
            loop {
                let answer = sock.recv_from(&mut buf, opts.spin);
                match tokio::time::timeout_at(deadline, answer).await {
                    Err(_) => break,
                    Ok(Err(_)) => continue,
                    Ok(Ok((n, from))) => {
                        if let Some(c) = intake.lockstep(&buf[..n], from, t_us) {
                            break 'answer c;
                        }
                    }
                }
            }
            tries += 1;
            retries += 1;
            if opts.forever && tries.is_multiple_of(opts.max_retries.max(1)) {
                tracing::warn!(
                    t_us,
                    tries,
                    "no actuator answer yet; waiting for the autopilot"
                );
            }
            if tries > opts.max_retries && !opts.forever {
                return Err(format!(
                    "no actuator answer for t = {t_us} µs after {tries} tries"
                ));
            }
        };
        rows.push(row(t_us, &truth, meas.as_ref(), controls));
        if rows.len() == ROWS_PER_BATCH {
            truth_out.flush(&mut rows).await;
        }
        plant.set_controls(controls);
        plant.advance(dt_us);
    }
    truth_out.flush(&mut rows).await;
    truth_out.send(&TruthMsg::Done { steps, retries }).await;
    Ok(PlantReport { steps, retries })
}

/// Reports the pause and waits for the next horizon; re-reports every second and gives up
/// after 60 s of silence.
async fn wait_for_horizon(truth: &TruthOut, t_us: u64) -> Result<u64, String> {
    let Some(s) = &truth.sock else {
        return Ok(u64::MAX);
    };
    let mut buf = vec![0u8; 1024];
    for _ in 0..60 {
        truth.send(&TruthMsg::Paused { t_us }).await;
        if let Ok(Ok((n, _))) =
            tokio::time::timeout(Duration::from_secs(1), s.recv_from(&mut buf, truth.spin)).await
        {
            if let Some(TruthMsg::RunUntil { t_us: h }) = TruthMsg::from_bytes(&buf[..n]) {
                if h > t_us {
                    return Ok(h);
                }
            }
        }
    }
    Err("no horizon from the truth channel for 60 s".into())
}

async fn realtime(
    opts: &PlantOptions,
    plant: &mut Plant,
    sock: &UdpSocket,
    truth_out: &TruthOut,
) -> Result<PlantReport, String> {
    let scn = &opts.scenario;
    let dt_us = scn.control_period_us();
    let per_sample = scn.steps_per_sample();
    let steps = if opts.forever {
        u64::MAX
    } else {
        scn.control_steps()
    };
    let mut controls = [0f32; 4];
    let hover = (scn.plant.hover_thrust_n() / 4.0 / scn.plant.motor.max_force_n) as f32;
    controls.fill(hover);
    let mut intake = CommandIntake::new(opts.autopilot, opts.autopilot_sysid);
    let mut out = Outbox::new(PLANT_SYSID, PLANT_COMPID);
    let mut buf = vec![0u8; 2048];
    let speed = opts.speed.unwrap_or(1.0);
    let mut tick = tokio::time::interval(Duration::from_micros(dt_us).div_f64(speed));
    let mut pace = Pace::new(speed);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut k = 0u64;
    while k < steps {
        tokio::select! {
            _ = tick.tick() => {
                let t_us = k * dt_us;
                let truth = plant.truth();
                let meas = k.is_multiple_of(per_sample).then(|| plant.sample());
                if let Some(m) = &meas {
                    let mut d = Vec::with_capacity(64);
                    // Stamped with the simulation time of the state it measures (which the
                    // wall clock paces), so a late tick shows up as latency, not as news.
                    out.encode_into(&mut d, &convert::attitude_from_measurement(m), None);
                    let _ = sock.send_to(&d, opts.autopilot).await;
                }
                truth_out.send(&TruthMsg::Row(row(t_us, &truth, meas.as_ref(), controls))).await;
                plant.set_controls(controls);
                plant.advance(dt_us);
                k += 1;
                pace.check(k * dt_us);
            }
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                if let Some(c) = intake.realtime(&buf[..n], from) {
                    controls = c;
                }
            }
        }
    }
    truth_out
        .send(&TruthMsg::Done {
            steps: k,
            retries: 0,
        })
        .await;
    Ok(PlantReport {
        steps: k,
        retries: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_run_forward_but_a_restarted_autopilot_is_followed() {
        let mut last = None;
        assert!(accept_command(&mut last, 5_000_000));
        assert!(!accept_command(&mut last, 4_990_000), "reordered");
        assert!(!accept_command(&mut last, 5_000_000), "duplicated");
        assert!(accept_command(&mut last, 5_004_000));
        // A new autopilot whose stamps start over: followed, then ordered from there.
        assert!(accept_command(&mut last, 1_000));
        assert!(!accept_command(&mut last, 900));
        assert!(accept_command(&mut last, 5_000));
    }

    #[test]
    fn a_plant_behind_its_speed_says_by_how_much() {
        assert_eq!(lagging(50.0, 10.0, 5.0), None, "on time");
        assert_eq!(lagging(48.0, 10.0, 5.0), None, "within 5 %");
        assert_eq!(lagging(30.0, 10.0, 5.0), Some(3.0));
    }

    #[test]
    fn only_the_autopilot_commands_the_plant() {
        let ap = SocketAddr::from(([127, 0, 0, 1], 14560));
        let other = SocketAddr::from(([127, 0, 0, 1], 40000));
        let h = |system_id| MavHeader {
            system_id,
            component_id: 1,
            sequence: 0,
        };
        assert!(from_autopilot(
            ap,
            &h(u32::from(VEHICLE_SYSID)),
            ap,
            VEHICLE_SYSID
        ));
        assert!(!from_autopilot(
            other,
            &h(u32::from(VEHICLE_SYSID)),
            ap,
            VEHICLE_SYSID
        ));
        // A fleet's vehicle 2 commands its own plant only.
        assert!(from_autopilot(ap, &h(2), ap, 2));
        assert!(!from_autopilot(ap, &h(u32::from(VEHICLE_SYSID)), ap, 2));
        assert!(!from_autopilot(ap, &h(255), ap, VEHICLE_SYSID));
    }
}
