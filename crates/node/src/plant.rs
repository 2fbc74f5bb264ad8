//! The plant daemon's protocol and timing state without I/O: when the plant steps, what it
//! sends, which actuator commands it takes, when a lockstep tick is re-sent and when a
//! gated run pauses.
//!
//! The daemon (`tern_sitl::plant::run`) only moves bytes and time, as the autopilot's does
//! around [`crate::autopilot::AutopilotNode`]: it asks [`PlantNode::poll_timeout`] when the node
//! next wants to run and calls [`PlantNode::handle_timeout`] then, hands each datagram from
//! the plant link to [`PlantNode::handle_autopilot`] and each from the truth channel to
//! [`PlantNode::handle_truth`], sends what [`PlantNode::poll_transmit`] gives, and stops
//! when [`PlantNode::finished`] says so. Time is the shell's monotonic clock in µs from the
//! run's start; the node turns it into simulated time with the speed factor. The
//! `plant_datagram` fuzz target ([`fuzz_input`]) drives these same methods.

use crate::truth::{Row, TruthMsg, ROWS_PER_BATCH};
use crate::Mode;
use std::collections::VecDeque;
use std::net::SocketAddr;
use tern_link::codec::{self, Frame};
use tern_link::convert;
use tern_link::outbox::Outbox;
use tern_link::{MavHeader, MavMessage, PLANT_COMPID, PLANT_SYSID, VEHICLE_SYSID};
use tern_model::Measurement;
use tern_plant::{Plant, Truth};

/// A command this far (µs) behind the last one taken comes from an autopilot that
/// started again (its clock elsewhere): it is taken, and ordering starts from it.
pub const COMMAND_RESTART_US: u64 = 1_000_000;
/// A gated plant re-reports its pause this often (µs of wall time) ...
pub const HORIZON_REPORT_US: u64 = 1_000_000;
/// ... and gives up after this many reports without a horizon.
pub const HORIZON_REPORTS: u32 = 60;
/// A plant behind its speed factor says so at most this often (µs of wall time).
pub const LAG_REPORT_US: u64 = 5_000_000;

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

/// The speed factor achieved after `sim_s` of simulated time in `wall_s` of wall time,
/// when it falls more than 5 % short of the `asked` one (the machine cannot keep up).
pub fn lagging(sim_s: f64, wall_s: f64, asked: f64) -> Option<f64> {
    let achieved = sim_s / wall_s.max(1e-9);
    (achieved < 0.95 * asked).then_some(achieved)
}

/// Which actuator commands the plant applies, from the datagrams of its link.
#[derive(Debug, Clone)]
struct CommandIntake {
    autopilot: SocketAddr,
    system_id: u8,
    last_cmd_us: Option<u64>,
    refused: u64,
}

impl CommandIntake {
    fn new(autopilot: SocketAddr, system_id: u8) -> Self {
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
    fn realtime(&mut self, bytes: &[u8], from: SocketAddr) -> Option<[f32; 4]> {
        let mut taken = None;
        for f in codec::decode(bytes).frames {
            let Frame::Message(hd, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f else {
                continue;
            };
            if !self.admits(&hd, from) {
                continue;
            }
            if accept_command(&mut self.last_cmd_us, h.time_usec) {
                taken = Some(convert::controls_from_actuators(&h));
            }
        }
        taken
    }

    /// Lockstep: the controls that answer tick `t_us` in one datagram from `from`, if it
    /// holds the answer (a stranger's are refused and counted, other ticks' ignored).
    fn lockstep(&mut self, bytes: &[u8], from: SocketAddr, t_us: u64) -> Option<[f32; 4]> {
        for f in codec::decode(bytes).frames {
            let Frame::Message(hd, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = f else {
                continue;
            };
            if self.admits(&hd, from) && h.time_usec == t_us {
                return Some(convert::controls_from_actuators(&h));
            }
        }
        None
    }

    fn admits(&mut self, hd: &MavHeader, from: SocketAddr) -> bool {
        let ok = from_autopilot(from, hd, self.autopilot, self.system_id);
        if !ok {
            self.refused += 1;
            if self.refused.is_power_of_two() {
                tracing::warn!(%from, refused = self.refused, "actuator commands from a stranger refused");
            }
        }
        ok
    }
}

/// How a plant node is set up (the scenario's timing and the daemon's options).
#[derive(Debug, Clone)]
pub struct PlantNodeOptions {
    /// Lockstep or real time.
    pub mode: Mode,
    /// Where the autopilot's plant link listens: the only address commands come from.
    pub autopilot: SocketAddr,
    /// The system id the autopilot's commands come from (its vehicle's).
    pub autopilot_sysid: u8,
    /// Control period, µs of simulated time.
    pub control_period_us: u64,
    /// Control steps per sensor sample.
    pub steps_per_sample: u64,
    /// Control steps to fly (`u64::MAX`: until stopped).
    pub steps: u64,
    /// Simulated time over wall time. Real time runs at it (1 when `None`); lockstep is
    /// paced at it when given and runs as fast as its answers come when `None`.
    pub speed: Option<f64>,
    /// Real time: the controls applied before the first command (the hover split).
    pub initial_controls: [f32; 4],
    /// Lockstep: advance only up to horizons received on the truth channel.
    pub gated: bool,
    /// The truth channel's scorer, if one is set: rows and pauses go to it, and only its
    /// horizons are taken (a gated plant without one runs on).
    pub truth: Option<SocketAddr>,
    /// Lockstep: re-send a tick after this long (µs of wall time) without its answer.
    pub answer_timeout_us: u64,
    /// Lockstep: give up after this many re-sends of one tick (never when `forever`).
    pub max_retries: u32,
    /// Keep waiting for an absent autopilot as long as it takes.
    pub forever: bool,
}

/// Which socket a plant datagram leaves by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlantLink {
    /// To the autopilot's plant link.
    Autopilot,
    /// To the truth channel's scorer.
    Truth,
}

/// One datagram to send, borrowed from the node until the next call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlantTransmit<'a> {
    /// Its socket and destination.
    pub link: PlantLink,
    /// The bytes.
    pub bytes: &'a [u8],
}

/// What a queued datagram holds.
#[derive(Debug)]
enum Payload {
    /// The lockstep step's datagram, as kept for its re-sends (no copy per step).
    Step,
    /// Bytes of their own.
    Owned(Vec<u8>),
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlantReport {
    /// Control steps flown.
    pub steps: u64,
    /// Ticks re-sent (lockstep).
    pub retries: u64,
}

/// Why a run stopped short.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PlantFailure {
    /// Lockstep: the tick at `t_us` went unanswered `tries` times.
    NoAnswer {
        /// The tick, µs of simulated time.
        t_us: u64,
        /// Sends of it.
        tries: u32,
    },
    /// A gated run got no horizon for [`HORIZON_REPORTS`] reports.
    NoHorizon,
}

impl std::fmt::Display for PlantFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoAnswer { t_us, tries } => {
                write!(
                    f,
                    "no actuator answer for t = {t_us} µs after {tries} tries"
                )
            }
            Self::NoHorizon => write!(
                f,
                "no horizon from the truth channel for {} s",
                u64::from(HORIZON_REPORTS) * HORIZON_REPORT_US / 1_000_000
            ),
        }
    }
}

/// Where the node is between two calls.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// The next step starts when due.
    Ready,
    /// Gated: paused before the next step, reported at `reported_us`.
    Paused { reported_us: u64, reports: u32 },
    /// Lockstep: the tick at `t_us` was sent; re-sent at `deadline_us`.
    Waiting {
        t_us: u64,
        deadline_us: u64,
        tries: u32,
    },
    /// Done, or given up.
    Finished,
}

/// The plant daemon's state: the plant itself and its side of both links.
pub struct PlantNode {
    plant: Plant,
    o: PlantNodeOptions,
    intake: CommandIntake,
    out: Outbox,
    /// The step about to be flown.
    k: u64,
    /// The controls in force (real time), or the last answer (lockstep).
    controls: [f32; 4],
    phase: Phase,
    horizon_us: u64,
    retries: u64,
    /// Lockstep: the step's truth and measurement, kept for its row while it waits.
    step_truth: Option<(Truth, Option<Measurement>)>,
    /// Lockstep: the step's datagram (its sample and the tick), re-sent as it is.
    datagram: Vec<u8>,
    rows: Vec<Row>,
    /// When (shell µs) the pace was last checked.
    lag_checked_us: u64,
    transmits: VecDeque<(PlantLink, Payload)>,
    /// The owned datagram [`PlantNode::poll_transmit`] last handed out.
    handed: Vec<u8>,
    result: Option<Result<PlantReport, PlantFailure>>,
}

impl PlantNode {
    /// A node around `plant`, its run starting at the shell's time 0.
    pub fn new(plant: Plant, o: PlantNodeOptions) -> Self {
        let gated = o.gated && o.truth.is_some() && o.mode == Mode::Lockstep;
        Self {
            plant,
            intake: CommandIntake::new(o.autopilot, o.autopilot_sysid),
            out: Outbox::new(PLANT_SYSID, PLANT_COMPID),
            k: 0,
            controls: o.initial_controls,
            phase: if o.steps == 0 {
                Phase::Finished
            } else {
                Phase::Ready
            },
            horizon_us: if gated { 0 } else { u64::MAX },
            retries: 0,
            step_truth: None,
            datagram: Vec::with_capacity(96),
            rows: Vec::with_capacity(ROWS_PER_BATCH),
            lag_checked_us: 0,
            transmits: VecDeque::new(),
            handed: Vec::new(),
            result: (o.steps == 0).then_some(Ok(PlantReport {
                steps: 0,
                retries: 0,
            })),
            o,
        }
    }

    /// Control steps flown so far.
    pub fn steps_done(&self) -> u64 {
        self.k
    }

    /// Commands refused as a stranger's.
    pub fn refused(&self) -> u64 {
        self.intake.refused
    }

    /// Lockstep: the tick waiting for its answer, if one is.
    pub fn waiting_for(&self) -> Option<u64> {
        match self.phase {
            Phase::Waiting { t_us, .. } => Some(t_us),
            _ => None,
        }
    }

    /// Lockstep: the truth and the measurement (if one was due) of the step waiting for
    /// its answer, as the plant took them before the step's command.
    pub fn waiting_step(&self) -> Option<(&Truth, Option<&Measurement>)> {
        match (self.phase, &self.step_truth) {
            (Phase::Waiting { .. }, Some((truth, meas))) => Some((truth, meas.as_ref())),
            _ => None,
        }
    }

    /// How the run ended, once it has.
    pub fn finished(&self) -> Option<&Result<PlantReport, PlantFailure>> {
        self.result.as_ref()
    }

    /// The next datagram to send.
    pub fn poll_transmit(&mut self) -> Option<PlantTransmit<'_>> {
        let (link, payload) = self.transmits.pop_front()?;
        let bytes = match payload {
            Payload::Step => &self.datagram,
            Payload::Owned(v) => {
                self.handed = v;
                &self.handed
            }
        };
        Some(PlantTransmit { link, bytes })
    }

    /// When (the shell's µs) [`PlantNode::handle_timeout`] is next due; `None` when only
    /// a datagram can move the node on (or it is finished).
    pub fn poll_timeout(&self) -> Option<u64> {
        match self.phase {
            Phase::Ready => Some(self.due_us(self.k)),
            Phase::Paused { reported_us, .. } => Some(reported_us + HORIZON_REPORT_US),
            Phase::Waiting { deadline_us, .. } => Some(deadline_us),
            Phase::Finished => None,
        }
    }

    /// The wall time (shell µs) step `k` is due at: at once in unpaced lockstep.
    fn due_us(&self, k: u64) -> u64 {
        match (self.o.mode, self.o.speed) {
            (Mode::Lockstep, None) => 0,
            (_, speed) => {
                let sim_us = k.saturating_mul(self.o.control_period_us) as f64;
                (sim_us / speed.unwrap_or(1.0)) as u64
            }
        }
    }

    /// Runs what is due at `now_us`: the next step (one per call; a late shell calls
    /// again at once), a pause's report, or a tick's re-send.
    pub fn handle_timeout(&mut self, now_us: u64) {
        if self.poll_timeout().is_none_or(|due| due > now_us) {
            return;
        }
        match self.phase {
            Phase::Ready => self.start_step(now_us),
            Phase::Paused { reports, .. } => {
                if reports >= HORIZON_REPORTS {
                    self.fail(PlantFailure::NoHorizon);
                } else {
                    self.report_pause(now_us, reports + 1);
                }
            }
            Phase::Waiting { t_us, tries, .. } => {
                self.retries += 1;
                if self.o.forever && tries.is_multiple_of(self.o.max_retries.max(1)) {
                    tracing::warn!(
                        t_us,
                        tries,
                        "no actuator answer yet; waiting for the autopilot"
                    );
                }
                if tries > self.o.max_retries && !self.o.forever {
                    self.fail(PlantFailure::NoAnswer { t_us, tries });
                    return;
                }
                self.transmits
                    .push_back((PlantLink::Autopilot, Payload::Step));
                self.phase = Phase::Waiting {
                    t_us,
                    deadline_us: now_us.saturating_add(self.o.answer_timeout_us),
                    tries: tries + 1,
                };
            }
            Phase::Finished => {}
        }
    }

    /// A datagram from the plant link: an actuator command, if it is the autopilot's and
    /// (lockstep) answers the tick waiting, or (real time) is newer than the last.
    /// (`_now_us`, the shell's time of receipt, is taken for symmetry with the other
    /// inputs: no decision depends on it yet.)
    pub fn handle_autopilot(&mut self, bytes: &[u8], from: SocketAddr, _now_us: u64) {
        self.handle_autopilot_observed(bytes, from, &mut |_, _, _| {});
    }

    /// [`PlantNode::handle_autopilot`], telling `each_step(state, torque_nm, dt_s)` of
    /// every physics step a lockstep answer makes the plant integrate
    /// ([`Plant::advance_observed`]): what a caller watching the truth from outside needs.
    pub fn handle_autopilot_observed(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        each_step: &mut dyn FnMut(&tern_model::State, [f64; 3], f64),
    ) {
        match (self.o.mode, self.phase) {
            (Mode::Realtime, _) => {
                if let Some(c) = self.intake.realtime(bytes, from) {
                    self.controls = c;
                }
            }
            (Mode::Lockstep, Phase::Waiting { t_us, .. }) => {
                if let Some(c) = self.intake.lockstep(bytes, from, t_us) {
                    self.controls = c;
                    self.finish_step(each_step);
                }
            }
            // Nothing waits for it: a late answer, or a stranger's (counted).
            (Mode::Lockstep, _) => {
                let _ = self.intake.lockstep(bytes, from, u64::MAX);
            }
        }
    }

    /// A datagram from the truth channel, from `from`: a paused plant's next horizon, if
    /// it comes from the scorer the rows go to (anyone else's is ignored).
    pub fn handle_truth(&mut self, bytes: &[u8], from: SocketAddr) {
        if self.o.truth != Some(from) {
            return;
        }
        if let (Phase::Paused { .. }, Some(TruthMsg::RunUntil { t_us })) =
            (self.phase, TruthMsg::from_bytes(bytes))
        {
            if t_us > self.t_us() {
                self.horizon_us = t_us;
                self.phase = Phase::Ready;
            }
        }
    }

    fn t_us(&self) -> u64 {
        self.k.saturating_mul(self.o.control_period_us)
    }

    fn start_step(&mut self, now_us: u64) {
        let t_us = self.t_us();
        if t_us >= self.horizon_us {
            self.flush_rows();
            self.report_pause(now_us, 1);
            return;
        }
        self.check_pace(now_us);
        let truth = self.plant.truth();
        let meas = self
            .k
            .is_multiple_of(self.o.steps_per_sample)
            .then(|| self.plant.sample());
        match self.o.mode {
            Mode::Lockstep => {
                self.datagram.clear();
                if let Some(m) = &meas {
                    self.out.encode_into(
                        &mut self.datagram,
                        &convert::attitude_from_measurement(m),
                        None,
                    );
                }
                self.out
                    .encode_into(&mut self.datagram, &convert::tick(t_us), None);
                self.transmits
                    .push_back((PlantLink::Autopilot, Payload::Step));
                self.step_truth = Some((truth, meas));
                self.phase = Phase::Waiting {
                    t_us,
                    deadline_us: now_us.saturating_add(self.o.answer_timeout_us),
                    tries: 1,
                };
            }
            Mode::Realtime => {
                if let Some(m) = &meas {
                    // Stamped with the simulation time of the state it measures (which the
                    // wall clock paces), so a late step shows up as latency, not as news.
                    let mut d = Vec::with_capacity(64);
                    self.out
                        .encode_into(&mut d, &convert::attitude_from_measurement(m), None);
                    self.transmits
                        .push_back((PlantLink::Autopilot, Payload::Owned(d)));
                }
                let r = row(t_us, &truth, meas.as_ref(), self.controls);
                self.send_truth(&TruthMsg::Row(r));
                self.advance(&mut |_, _, _| {});
            }
        }
    }

    /// Lockstep: the answer came; the step is flown.
    fn finish_step(&mut self, each_step: &mut dyn FnMut(&tern_model::State, [f64; 3], f64)) {
        if let Some((truth, meas)) = self.step_truth.take() {
            self.rows
                .push(row(self.t_us(), &truth, meas.as_ref(), self.controls));
            if self.rows.len() == ROWS_PER_BATCH {
                self.flush_rows();
            }
        }
        self.phase = Phase::Ready;
        self.advance(each_step);
    }

    fn advance(&mut self, each_step: &mut dyn FnMut(&tern_model::State, [f64; 3], f64)) {
        self.plant.set_controls(self.controls);
        self.plant
            .advance_observed(self.o.control_period_us, |x, tq, dt| each_step(x, tq, dt));
        self.k += 1;
        if self.k >= self.o.steps {
            self.flush_rows();
            self.send_truth(&TruthMsg::Done {
                steps: self.k,
                retries: self.retries,
            });
            self.finish(Ok(PlantReport {
                steps: self.k,
                retries: self.retries,
            }));
        }
    }

    fn fail(&mut self, why: PlantFailure) {
        self.finish(Err(why));
    }

    /// The one place a run ends: the phase and the result together.
    fn finish(&mut self, result: Result<PlantReport, PlantFailure>) {
        self.phase = Phase::Finished;
        self.result = Some(result);
    }

    fn report_pause(&mut self, now_us: u64, reports: u32) {
        self.send_truth(&TruthMsg::Paused { t_us: self.t_us() });
        self.phase = Phase::Paused {
            reported_us: now_us,
            reports,
        };
    }

    /// Where a speed was asked for and the machine cannot keep it, says so (every
    /// [`LAG_REPORT_US`] of wall time).
    fn check_pace(&mut self, now_us: u64) {
        let paced = self.o.mode == Mode::Realtime || self.o.speed.is_some();
        if !paced || now_us < self.lag_checked_us + LAG_REPORT_US {
            return;
        }
        self.lag_checked_us = now_us;
        let asked = self.o.speed.unwrap_or(1.0);
        if let Some(achieved) = lagging(self.t_us() as f64 * 1e-6, now_us as f64 * 1e-6, asked) {
            tracing::warn!(
                achieved,
                asked,
                "the machine cannot keep up: simulated time runs {achieved:.2} times the wall clock, not {asked}"
            );
        }
    }

    fn send_truth(&mut self, msg: &TruthMsg) {
        if self.o.truth.is_some() {
            self.transmits
                .push_back((PlantLink::Truth, Payload::Owned(msg.to_bytes())));
        }
    }

    /// Sends the rows kept so far as one datagram, if any.
    fn flush_rows(&mut self) {
        if !self.rows.is_empty() {
            // A fresh batch keeps its capacity: no regrowth within the next batch.
            let rows = std::mem::replace(&mut self.rows, Vec::with_capacity(ROWS_PER_BATCH));
            self.send_truth(&TruthMsg::Rows { rows });
        }
    }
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

/// The truth channel's scorer in [`fuzz_input`] and the tests.
const FUZZ_SCORER: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST), 9000);

/// The autopilot's address in [`fuzz_input`] and the tests.
const FUZZ_AUTOPILOT: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST), 14560);

/// A small node for [`fuzz_input`] and the tests: the default vehicle with the default
/// noise at the paper's rates (1 kHz physics, 250 Hz control, 10 Hz samples), `steps` steps.
fn fuzz_node(mode: Mode, steps: u64) -> PlantNode {
    let plant = Plant::new(
        tern_model::VehicleParams::default(),
        tern_plant::SensorNoise::default(),
        tern_model::State::default(),
        1_000,
        1,
    )
    .expect("the default plant builds");
    PlantNode::new(
        plant,
        PlantNodeOptions {
            mode,
            autopilot: FUZZ_AUTOPILOT,
            autopilot_sysid: VEHICLE_SYSID,
            control_period_us: 4_000,
            steps_per_sample: 25,
            steps,
            speed: None,
            initial_controls: [0.5; 4],
            gated: false,
            truth: Some(FUZZ_SCORER),
            answer_timeout_us: 1_000,
            max_retries: 2,
            forever: false,
        },
    )
}

/// One `plant_datagram` fuzz input through the plant's own per-datagram code (real
/// [`PlantNode`]s, both loops): the bytes as a datagram from the autopilot and from a
/// stranger, then as the payload of CRC-valid HIL_ACTUATOR_CONTROLS frames from each (the
/// first byte picking the sender's system id), each while a tick waits. The fuzz target and
/// the corpus replay both call this. Invariants: nothing a stranger sends moves the plant
/// or its controls; whatever the plant applies is finite and within [0, 1].
pub fn fuzz_input(data: &[u8]) {
    let stranger = SocketAddr::from(([127, 0, 0, 1], 40000));
    let sysid = data.first().copied().unwrap_or(VEHICLE_SYSID);
    let framed = tern_link::fuzz::frame(93, sysid, data.get(1..).unwrap_or(&[]));
    let own = tern_link::fuzz::frame(93, VEHICLE_SYSID, data.get(1..).unwrap_or(&[]));
    let in_range = |c: [f32; 4]| c.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x));
    for mode in [Mode::Lockstep, Mode::Realtime] {
        let mut node = fuzz_node(mode, 4);
        let mut now = 0;
        for bytes in [data, &framed, &own] {
            node.handle_timeout(now);
            let (k, controls) = (node.steps_done(), node.controls);
            node.handle_autopilot(bytes, stranger, now);
            assert_eq!(
                (node.steps_done(), node.controls),
                (k, controls),
                "a stranger moved it"
            );
            node.handle_autopilot(bytes, FUZZ_AUTOPILOT, now);
            assert!(in_range(node.controls), "controls {:?}", node.controls);
            while node.poll_transmit().is_some() {}
            now += 4_000;
        }
    }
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
        let ap = FUZZ_AUTOPILOT;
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

    /// The autopilot's answer to tick `t_us`, as its own outbox frames it.
    fn answer(t_us: u64, c: [f32; 4]) -> Vec<u8> {
        let mut out = Outbox::new(VEHICLE_SYSID, tern_link::AUTOPILOT_COMPID);
        let mut b = Vec::new();
        out.encode_into(
            &mut b,
            &convert::actuator_controls(t_us, c, true, true),
            None,
        );
        b
    }

    /// What the node sent to the autopilot and to the truth channel, in order.
    fn drain(node: &mut PlantNode) -> (Vec<Vec<u8>>, Vec<TruthMsg>) {
        let (mut ap, mut truth) = (Vec::new(), Vec::new());
        while let Some(t) = node.poll_transmit() {
            match t.link {
                PlantLink::Autopilot => ap.push(t.bytes.to_vec()),
                PlantLink::Truth => truth.push(TruthMsg::from_bytes(t.bytes).unwrap()),
            }
        }
        (ap, truth)
    }

    fn ticks_in(datagram: &[u8]) -> Vec<u64> {
        codec::decode(datagram)
            .frames
            .into_iter()
            .filter_map(|f| match f {
                Frame::Message(_, MavMessage::SYSTEM_TIME(s)) => Some(s.time_unix_usec),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn lockstep_steps_on_each_answer_and_resends_a_tick_left_unanswered() {
        let mut node = fuzz_node(Mode::Lockstep, 3);
        let dt = 4_000;
        // Unpaced: the first step is due at once.
        assert_eq!(node.poll_timeout(), Some(0));
        node.handle_timeout(0);
        assert_eq!(node.waiting_for(), Some(0));
        let (sent, _) = drain(&mut node);
        assert_eq!(sent.len(), 1);
        assert_eq!(ticks_in(&sent[0]), vec![0]);
        // Nothing moves it before its deadline; then the same datagram again.
        assert_eq!(node.poll_timeout(), Some(1_000));
        node.handle_timeout(999);
        assert!(drain(&mut node).0.is_empty());
        node.handle_timeout(1_000);
        assert_eq!(
            drain(&mut node).0,
            sent,
            "the re-send is the datagram as sent"
        );
        // An answer to another tick, or a stranger's, does not step it.
        node.handle_autopilot(&answer(dt, [0.3; 4]), FUZZ_AUTOPILOT, 1_100);
        node.handle_autopilot(
            &answer(0, [0.3; 4]),
            SocketAddr::from(([127, 0, 0, 1], 9)),
            1_100,
        );
        assert_eq!((node.steps_done(), node.refused()), (0, 1));
        node.handle_autopilot(&answer(0, [0.3; 4]), FUZZ_AUTOPILOT, 1_200);
        assert_eq!(node.steps_done(), 1);
        for k in 1..3 {
            node.handle_timeout(1_300);
            assert_eq!(ticks_in(&drain(&mut node).0[0]), vec![k * dt]);
            node.handle_autopilot(&answer(k * dt, [0.4; 4]), FUZZ_AUTOPILOT, 1_400);
        }
        assert_eq!(
            node.finished(),
            Some(&Ok(PlantReport {
                steps: 3,
                retries: 1
            }))
        );
        let (_, truth) = drain(&mut node);
        let rows: Vec<_> = truth
            .iter()
            .flat_map(|m| match m {
                TruthMsg::Rows { rows } => rows.clone(),
                _ => Vec::new(),
            })
            .collect();
        assert_eq!(
            rows.iter().map(|r| r.t_us).collect::<Vec<_>>(),
            vec![0, dt, 2 * dt]
        );
        assert_eq!(rows[0].controls, [0.3; 4]);
        assert_eq!(
            truth.last(),
            Some(&TruthMsg::Done {
                steps: 3,
                retries: 1
            })
        );
        assert_eq!(node.poll_timeout(), None);
    }

    #[test]
    fn lockstep_gives_up_after_its_retries_unless_told_to_wait_forever() {
        let mut node = fuzz_node(Mode::Lockstep, 3);
        let mut now = 0;
        while node.finished().is_none() && now < 1_000_000 {
            node.handle_timeout(now);
            now += 1_000;
        }
        assert_eq!(
            node.finished(),
            Some(&Err(PlantFailure::NoAnswer { t_us: 0, tries: 3 }))
        );
        let mut forever = fuzz_node(Mode::Lockstep, 3);
        forever.o.forever = true;
        for now in (0..100).map(|i| i * 1_000) {
            forever.handle_timeout(now);
        }
        assert_eq!(forever.finished(), None);
        assert_eq!(forever.waiting_for(), Some(0));
    }

    #[test]
    fn a_gated_plant_pauses_at_its_horizon_and_goes_on_past_a_new_one() {
        let mut node = fuzz_node(Mode::Lockstep, 10);
        node.o.gated = true;
        node.horizon_us = 0;
        node.handle_timeout(0);
        let (ap, truth) = drain(&mut node);
        assert!(ap.is_empty());
        assert_eq!(truth, vec![TruthMsg::Paused { t_us: 0 }]);
        // A horizon not past the pause changes nothing; one past it lets two steps run.
        node.handle_truth(&TruthMsg::RunUntil { t_us: 0 }.to_bytes(), FUZZ_SCORER);
        assert_eq!(node.poll_timeout(), Some(HORIZON_REPORT_US));
        // A horizon from anyone but the scorer is ignored.
        let other = SocketAddr::from(([127, 0, 0, 1], 9001));
        node.handle_truth(&TruthMsg::RunUntil { t_us: 8_000 }.to_bytes(), other);
        assert_eq!(node.poll_timeout(), Some(HORIZON_REPORT_US));
        node.handle_truth(&TruthMsg::RunUntil { t_us: 8_000 }.to_bytes(), FUZZ_SCORER);
        for k in 0..2 {
            node.handle_timeout(10);
            node.handle_autopilot(&answer(k * 4_000, [0.5; 4]), FUZZ_AUTOPILOT, 10);
        }
        node.handle_timeout(20);
        let (_, truth) = drain(&mut node);
        assert!(matches!(truth.first(), Some(TruthMsg::Rows { rows }) if rows.len() == 2));
        assert_eq!(truth.last(), Some(&TruthMsg::Paused { t_us: 8_000 }));
        // Silence: re-reported each second, then given up.
        let mut now = 20;
        while node.finished().is_none() {
            now += HORIZON_REPORT_US;
            node.handle_timeout(now);
        }
        assert_eq!(node.finished(), Some(&Err(PlantFailure::NoHorizon)));
        let reports = drain(&mut node).1.len();
        assert_eq!(reports as u32, HORIZON_REPORTS - 1);
    }

    #[test]
    fn real_time_steps_on_its_clock_with_the_newest_command() {
        let mut node = fuzz_node(Mode::Realtime, 100);
        let dt = 4_000;
        // On the wall clock's grid: nothing before a step is due; a late shell catches up
        // one step a call.
        assert_eq!(node.poll_timeout(), Some(0));
        node.handle_timeout(0);
        assert_eq!(node.poll_timeout(), Some(dt));
        node.handle_timeout(dt - 1);
        assert_eq!(node.steps_done(), 1);
        node.handle_timeout(3 * dt);
        node.handle_timeout(3 * dt);
        assert_eq!(node.steps_done(), 3);
        node.handle_autopilot(&answer(10_000, [0.2; 4]), FUZZ_AUTOPILOT, 3 * dt);
        node.handle_autopilot(&answer(9_000, [0.9; 4]), FUZZ_AUTOPILOT, 3 * dt);
        assert_eq!(node.controls, [0.2; 4], "an older command is not applied");
        let (_, truth) = drain(&mut node);
        let first = match &truth[0] {
            TruthMsg::Row(r) => r.clone(),
            other => panic!("{other:?}"),
        };
        assert_eq!(
            first.controls, [0.5; 4],
            "the initial controls until a command"
        );
        node.handle_timeout(3 * dt);
        match drain(&mut node).1.last() {
            Some(TruthMsg::Row(r)) => assert_eq!((r.t_us, r.controls), (3 * dt, [0.2; 4])),
            other => panic!("{other:?}"),
        }
    }
}
