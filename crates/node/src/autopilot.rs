//! The autopilot daemon's protocol and timing state without I/O: what `tern-autopilot`
//! does with each datagram on either link, each control tick and each telemetry tick.
//!
//! The daemon (`tern_sitl::autopilot::run`) only moves bytes and time: it hands every
//! datagram it receives to [`AutopilotNode::handle_plant`] or
//! [`AutopilotNode::handle_gcs`] with its source and the time, calls
//! [`AutopilotNode::handle_timeout`] when [`AutopilotNode::poll_timeout`] says, sends
//! what [`AutopilotNode::poll_transmit`] gives, and persists what
//! [`AutopilotNode::poll_event`] asks for. The fuzz targets and the property tests drive
//! these same methods, so what is fuzzed is what flies.

use crate::truth::{TruthMsg, ROWS_PER_BATCH};
use crate::Mode;
use std::collections::VecDeque;
use std::net::SocketAddr;
use tern_autopilot::{StepOutput, Vehicle};
use tern_link::codec::{self, Decoded, Frame};
use tern_link::gcs::GcsEndpoint;
use tern_link::outbox::Outbox;
use tern_link::peers::{PeerKind, PeerTable};
use tern_link::plantlink::{PlantLink, SampleVerdict, TickVerdict};
use tern_link::signing::{SigningSnapshot, SigningState};
use tern_link::{convert, MavMessage, AUTOPILOT_COMPID};
use tern_model::Measurement;

/// The parameter file's text for the vehicle's parameters now (TOML, `NAME = value`).
pub fn params_text(v: &Vehicle) -> String {
    let mut text = String::from("# Tern autopilot parameters (written by tern-autopilot)\n");
    for (name, value) in v.params() {
        text.push_str(&format!("{name} = {value:?}\n"));
    }
    text
}

/// Most learned ground stations.
pub const MAX_PEERS: usize = 16;
/// A learned ground station is forgotten after this long without a valid message.
pub const PEER_EXPIRY_US: u64 = 10_000_000;
/// The signing state is offered for saving at most this often (µs), besides a new stream.
pub const SIGNING_SAVE_PERIOD_US: u64 = 1_000_000;
/// Telemetry datagrams are cut at this size (bytes), well under a typical MTU.
const GCS_DATAGRAM_BYTES: usize = 1200;
/// Signing refusals are logged at most this often (µs), so a flood cannot flood the log.
const SIGN_REJECT_LOG_US: u64 = 1_000_000;

/// Which socket a datagram leaves by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Link {
    /// The plant link.
    Plant,
    /// The GCS link.
    Gcs,
    /// The recorder's channel (estimates for scoring), where one is set.
    Record,
}

/// Where a datagram goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// One address.
    One(SocketAddr),
    /// Every ground station in the peer table ([`AutopilotNode::gcs_peers`]).
    Peers,
    /// The recorder.
    Recorder,
}

/// One datagram to send.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Transmit {
    /// Its socket.
    pub link: Link,
    /// Its destination.
    pub to: Target,
    /// The bytes.
    pub bytes: Vec<u8>,
}

/// What the shell must persist.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The parameter table changed: its file's new text.
    ParamsChanged(String),
    /// The signing state to write. `before_acting`: a new stream's first frame is held
    /// until the shell has written it and called [`AutopilotNode::resume_gcs`].
    SaveSigning {
        /// The state.
        snapshot: SigningSnapshot,
        /// Whether frames wait for it.
        before_acting: bool,
    },
}

/// What a plant datagram did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlantOutcome {
    /// Real time: a sample was answered at once (restart the control period from here).
    pub answered_sample: bool,
}

/// The autopilot daemon's state.
pub struct AutopilotNode {
    vehicle: Vehicle,
    gcs: GcsEndpoint,
    peers: PeerTable,
    plant_from: PlantLink,
    signing: Option<SigningState>,
    persist_signing: bool,
    signing_offered: Option<SigningSnapshot>,
    signing_offered_at: u64,
    sign_reject_logged_at: u64,
    params_offered: u64,
    mode: Mode,
    arm_on_start: bool,
    /// Our frames to ground stations, and to the plant.
    gcs_out: Outbox,
    plant_out: Outbox,
    /// Lockstep: the sample waiting for its tick.
    pending: Option<Measurement>,
    /// Lockstep: the last tick answered and its answer, re-sent on a duplicate tick.
    last_tick: Option<(u64, Vec<u8>)>,
    /// Real time: the last stamp sent to the plant (they only ever increase).
    last_stamp: u64,
    deadline_misses: u64,
    record: bool,
    /// Lockstep: estimates not sent to the recorder yet.
    record_pending: Vec<(u64, [f64; 6])>,
    /// A GCS datagram whose frames wait for the signing state to be saved.
    held: Option<(Decoded, SocketAddr)>,
    /// What the last control step produced.
    last_output: Option<StepOutput>,
    timers: Timers,
    out: VecDeque<Transmit>,
    events: VecDeque<Event>,
}

/// How a node is set up.
pub struct NodeOptions {
    /// Lockstep or real time.
    pub mode: Mode,
    /// Ground stations to stream to before they speak.
    pub gcs_peers: Vec<SocketAddr>,
    /// The only plant address samples are taken from, if fixed.
    pub plant_peer: Option<SocketAddr>,
    /// Announce MAV_AUTOPILOT_GENERIC instead of PX4.
    pub generic: bool,
    /// The vehicle's MAVLink system id (one of a fleet: its instance + 1).
    pub system_id: u8,
    /// Arm as soon as the estimate exists.
    pub arm_on_start: bool,
    /// Whether estimates go to a recorder.
    pub record: bool,
    /// The signing state (restored), if the GCS link is signed.
    pub signing: Option<SigningState>,
    /// Whether the signing state is persisted (a state file is set).
    pub persist_signing: bool,
    /// Real time: the control period (µs of the node's clock); a control step runs every
    /// period between samples ([`AutopilotNode::poll_timeout`]).
    pub control_period_us: u64,
    /// Telemetry runs this often (µs of the node's clock).
    pub telemetry_period_us: u64,
    /// Real time faster than the wall clock: a late control step keeps its place on the
    /// grid and the next one follows at once (simulated time must not lose steps); at the
    /// wall clock's own pace a late step starts the grid again from now.
    pub catch_up: bool,
}

/// The node's timers (all in µs of its clock): what [`AutopilotNode::poll_timeout`] reports.
#[derive(Debug, Clone, Copy)]
struct Timers {
    control_period_us: u64,
    telemetry_period_us: u64,
    catch_up: bool,
    /// Real time: the next control step's time on the grid.
    next_control_us: Option<u64>,
    next_telemetry_us: u64,
    /// The latest time the vehicle stepped at: a grid step behind it is superseded.
    last_step_us: u64,
}

impl Timers {
    /// The next due time after one due at `due_us` ran at `now_us`: on the grid when on
    /// time (or catching up), else a period from now.
    fn next(due_us: u64, now_us: u64, period_us: u64, catch_up: bool) -> u64 {
        if catch_up || now_us <= due_us.saturating_add(period_us) {
            due_us.saturating_add(period_us)
        } else {
            now_us.saturating_add(period_us)
        }
    }
}

impl AutopilotNode {
    /// A node around `vehicle`.
    pub fn new(vehicle: Vehicle, o: NodeOptions) -> Self {
        let autopilot_type = if o.generic {
            tern_link::MavAutopilot::MAV_AUTOPILOT_GENERIC
        } else {
            tern_link::MavAutopilot::MAV_AUTOPILOT_PX4
        };
        let mut gcs = GcsEndpoint::new(autopilot_type).with_system_id(o.system_id);
        gcs.set_value("DL_MISS", 0.0);
        Self {
            params_offered: vehicle.param_generation(),
            vehicle,
            gcs,
            peers: PeerTable::new(o.gcs_peers, MAX_PEERS, PEER_EXPIRY_US),
            plant_from: PlantLink::new(o.plant_peer),
            signing: o.signing,
            persist_signing: o.persist_signing,
            signing_offered: None,
            signing_offered_at: 0,
            sign_reject_logged_at: 0,
            mode: o.mode,
            arm_on_start: o.arm_on_start,
            gcs_out: Outbox::new(o.system_id, AUTOPILOT_COMPID),
            plant_out: Outbox::new(o.system_id, AUTOPILOT_COMPID),
            pending: None,
            last_tick: None,
            last_stamp: 0,
            deadline_misses: 0,
            record: o.record,
            record_pending: Vec::with_capacity(ROWS_PER_BATCH),
            held: None,
            last_output: None,
            timers: Timers {
                control_period_us: o.control_period_us.max(1),
                telemetry_period_us: o.telemetry_period_us.max(1),
                catch_up: o.catch_up,
                next_control_us: (o.mode == Mode::Realtime).then_some(0),
                next_telemetry_us: 0,
                last_step_us: 0,
            },
            out: VecDeque::new(),
            events: VecDeque::new(),
        }
    }

    /// When (µs of the node's clock) [`AutopilotNode::handle_timeout`] is next due: the next
    /// telemetry, or in real time the next control step between samples.
    pub fn poll_timeout(&self) -> u64 {
        let t = &self.timers;
        t.next_control_us
            .map_or(t.next_telemetry_us, |c| c.min(t.next_telemetry_us))
    }

    /// Runs what is due at `now_us` (µs of the node's clock; `sign_now` in signing units):
    /// a real-time control step (counted as a deadline miss when it starts more than one
    /// period late), then telemetry.
    pub fn handle_timeout(&mut self, now_us: u64, sign_now: u64) {
        let t = self.timers;
        if let Some(due) = t.next_control_us.filter(|d| *d <= now_us) {
            if now_us - due > t.control_period_us {
                self.note_deadline_miss();
            }
            let step_us = if t.catch_up { due } else { now_us };
            if step_us > self.timers.last_step_us {
                self.control_tick(step_us);
                self.timers.last_step_us = step_us;
            }
            self.timers.next_control_us =
                Some(Timers::next(due, now_us, t.control_period_us, t.catch_up));
        }
        if t.next_telemetry_us <= now_us {
            self.poll_telemetry(now_us, sign_now);
            self.timers.next_telemetry_us =
                Timers::next(t.next_telemetry_us, now_us, t.telemetry_period_us, false);
        }
    }

    /// What the last control step produced (its estimate, reference, commands and what
    /// the mixer cut), once one has run.
    pub fn last_output(&self) -> Option<&StepOutput> {
        self.last_output.as_ref()
    }

    /// The vehicle inside.
    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// The ground-station endpoint (its counters).
    pub fn gcs(&self) -> &GcsEndpoint {
        &self.gcs
    }

    /// Every ground station a [`Target::Peers`] datagram goes to.
    pub fn gcs_peers(&self) -> impl Iterator<Item = SocketAddr> + '_ {
        self.peers.targets()
    }

    /// The plant link's peer, once known.
    pub fn plant_peer(&self) -> Option<SocketAddr> {
        self.plant_from.peer()
    }

    /// The next datagram to send.
    pub fn poll_transmit(&mut self) -> Option<Transmit> {
        self.out.pop_front()
    }

    /// The next thing to persist.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// Reports the shell's own handling time (µs) as `WORK_P50` / `WORK_P99`.
    pub fn report_work(&mut self, p50_us: f64, p99_us: f64) {
        self.gcs.set_value("WORK_P50", p50_us);
        self.gcs.set_value("WORK_P99", p99_us);
    }

    /// Counts a control step that started more than one period late (`DL_MISS`).
    fn note_deadline_miss(&mut self) {
        self.deadline_misses += 1;
        self.gcs.set_value("DL_MISS", self.deadline_misses as f64);
    }

    /// Lockstep: the simulated time of the last tick answered (none yet, or since the plant
    /// restarted).
    pub fn last_tick_us(&self) -> Option<u64> {
        self.last_tick.as_ref().map(|(t, _)| *t)
    }

    /// One datagram from the plant link, from `from`, at `now_us` (our clock).
    pub fn handle_plant(&mut self, bytes: &[u8], from: SocketAddr, now_us: u64) -> PlantOutcome {
        let mut outcome = PlantOutcome::default();
        let decoded = codec::decode(bytes);
        self.gcs
            .note_malformed(u64::from(decoded.malformed(bytes.len())));
        for f in decoded.frames {
            let Frame::Message(h, msg) = f else { continue };
            match msg {
                MavMessage::ATTITUDE(a) => {
                    let m = convert::measurement_from_attitude(&a);
                    // Only the plant link's one peer; reordered samples dropped here (NaN is
                    // counted by the core).
                    match self
                        .plant_from
                        .offer_sample(from, h.system_id, m.time_us, now_us)
                    {
                        SampleVerdict::Foreign | SampleVerdict::Stale => {
                            self.gcs.note_plant_rejected(1);
                            continue;
                        }
                        SampleVerdict::Accept { restarted: true } => self.plant_restarted(from),
                        SampleVerdict::Accept { restarted: false } => {}
                    }
                    if self.mode == Mode::Lockstep {
                        self.pending = Some(m);
                        continue;
                    }
                    // Real time: answer the sample at once.
                    let out = self.step(now_us, Some(&m));
                    let stamp = self.plant_stamp(now_us);
                    self.send_actuators(stamp, &out, false, from);
                    outcome.answered_sample = true;
                    // The control grid starts again half a period from here: a sensor whose
                    // period is a multiple of the control period then never finds a control
                    // step just begun ahead of its sample.
                    self.timers.last_step_us = self.timers.last_step_us.max(now_us);
                    self.timers.next_control_us =
                        Some(now_us.saturating_add(self.timers.control_period_us / 2));
                }
                MavMessage::SYSTEM_TIME(t) if self.mode == Mode::Lockstep => {
                    match self.plant_from.offer_tick(from, h.system_id, now_us) {
                        TickVerdict::Foreign => {
                            self.gcs.note_plant_rejected(1);
                            continue;
                        }
                        TickVerdict::Answer { restarted: true } => self.plant_restarted(from),
                        TickVerdict::Answer { restarted: false } => {}
                    }
                    let t_us = t.time_unix_usec;
                    if let Some((last, answer)) = &self.last_tick {
                        if *last == t_us {
                            // A re-request: same answer, no second step.
                            self.pending = None;
                            let bytes = answer.clone();
                            self.push(Link::Plant, Target::One(from), bytes);
                            continue;
                        }
                        if t_us < *last {
                            self.pending = None;
                            continue;
                        }
                    }
                    let m = self.pending.take();
                    let out = self.step(t_us, m.as_ref());
                    let answer = self.actuator_datagram(t_us, &out, true);
                    self.push(Link::Plant, Target::One(from), answer.clone());
                    self.last_tick = Some((t_us, answer));
                }
                _ => {}
            }
        }
        outcome
    }

    /// A new plant run (its first sample or tick): its clock, its ticks and the estimate
    /// start again.
    fn plant_restarted(&mut self, from: SocketAddr) {
        tracing::warn!(%from, "plant restarted");
        self.last_tick = None;
        self.last_stamp = 0;
        self.pending = None;
        self.vehicle.sensor_restarted();
    }

    /// Real time: one control step at `now_us` between samples; its output goes to the
    /// plant link's peer, once known.
    fn control_tick(&mut self, now_us: u64) {
        let out = self.step(now_us, None);
        if let Some(to) = self.plant_from.peer() {
            let stamp = self.plant_stamp(now_us);
            self.send_actuators(stamp, &out, false, to);
        }
    }

    /// One datagram from the GCS link, from `from`, at `now_us` (our clock) and `sign_now`
    /// (signing units). When it opens a new signed stream and the signing state persists,
    /// its frames wait for [`Event::SaveSigning`] to be written and
    /// [`AutopilotNode::resume_gcs`] to be called.
    pub fn handle_gcs(&mut self, bytes: &[u8], from: SocketAddr, now_us: u64, sign_now: u64) {
        if let Some((held, at)) = self.held.take() {
            // The shell did not resume: act on what was held first.
            self.act_on_gcs(held, at, now_us, sign_now);
        }
        let streams_before = self.signing.as_ref().map_or(0, SigningState::stream_count);
        let decoded = match &mut self.signing {
            Some(st) => codec::decode_with(bytes, Some(st), sign_now),
            None => codec::decode(bytes),
        };
        self.gcs
            .note_malformed(u64::from(decoded.malformed(bytes.len())));
        let rejected: u32 = decoded.sign_rejects.iter().sum();
        if rejected > 0 {
            self.gcs.note_sign_rejects(u64::from(rejected));
            if now_us.saturating_sub(self.sign_reject_logged_at) >= SIGN_REJECT_LOG_US {
                tracing::warn!(
                    unsigned = decoded.sign_rejects[0],
                    bad_signature = decoded.sign_rejects[1],
                    replay = decoded.sign_rejects[2],
                    stale_stream = decoded.sign_rejects[3],
                    total = self.gcs.stats().sign_rejected,
                    "GCS frames refused by signing"
                );
                self.sign_reject_logged_at = now_us;
            }
        }
        if decoded.frames.is_empty() {
            return;
        }
        let new_stream =
            self.signing.as_ref().map_or(0, SigningState::stream_count) > streams_before;
        if new_stream && self.persist_signing {
            // A new signed stream: its timestamp reaches the disk before anything it sent
            // is acted on, so a crash right after cannot let it be replayed.
            if let Some(st) = &self.signing {
                let snapshot = st.snapshot();
                self.signing_offered = Some(snapshot.clone());
                self.signing_offered_at = now_us;
                self.events.push_back(Event::SaveSigning {
                    snapshot,
                    before_acting: true,
                });
            }
            self.held = Some((decoded, from));
            return;
        }
        self.act_on_gcs(decoded, from, now_us, sign_now);
    }

    /// Acts on the frames held for the signing state's save (see
    /// [`AutopilotNode::handle_gcs`]).
    pub fn resume_gcs(&mut self, now_us: u64, sign_now: u64) {
        if let Some((held, from)) = self.held.take() {
            self.act_on_gcs(held, from, now_us, sign_now);
        }
    }

    fn act_on_gcs(&mut self, decoded: Decoded, from: SocketAddr, now_us: u64, sign_now: u64) {
        self.peers
            .heard(from, PeerKind::of(&decoded.frames), now_us);
        let mut replies = Vec::new();
        for f in &decoded.frames {
            replies.extend(self.gcs.handle(&mut self.vehicle, f, now_us));
        }
        for ack in self.gcs.take_unsupported_acks() {
            let d = self.gcs_out.encode_unsupported_ack(&ack);
            self.push(Link::Gcs, Target::One(from), d);
        }
        self.send_gcs(&replies, sign_now);
    }

    /// Telemetry due at `now_us`, the parameter table if it changed, the signing state
    /// every second if it changed.
    fn poll_telemetry(&mut self, now_us: u64, sign_now: u64) {
        if self.vehicle.param_generation() != self.params_offered {
            self.params_offered = self.vehicle.param_generation();
            self.events
                .push_back(Event::ParamsChanged(params_text(&self.vehicle)));
        }
        self.offer_signing(now_us, false);
        self.peers.expire(now_us);
        let msgs = self.gcs.poll(&mut self.vehicle, now_us);
        self.send_gcs(&msgs, sign_now);
    }

    /// The last word: motors to 0 on the plant link, disarmed, the last telemetry, and the
    /// signing state to save whatever its age.
    pub fn shutdown(&mut self, now_us: u64, sign_now: u64) {
        if let Some(to) = self.plant_from.peer() {
            let d = self.plant_out.encode(&convert::actuator_controls(
                u64::MAX,
                [0.0; 4],
                false,
                false,
            ));
            self.push(Link::Plant, Target::One(to), d);
        }
        self.vehicle.disarm();
        self.poll_telemetry(now_us, sign_now);
        self.offer_signing(now_us, true);
    }

    /// Lockstep: sends the estimates kept for the recorder, if any (the shell calls it when
    /// the links fall quiet).
    pub fn flush_record(&mut self) {
        if self.record_pending.is_empty() {
            return;
        }
        // A fresh batch keeps its capacity: no regrowth within the next batch.
        let batch = Vec::with_capacity(ROWS_PER_BATCH);
        let msg = TruthMsg::Estimates {
            estimates: std::mem::replace(&mut self.record_pending, batch),
        };
        self.push(Link::Record, Target::Recorder, msg.to_bytes());
    }

    fn offer_signing(&mut self, now_us: u64, force: bool) {
        let Some(st) = &self.signing else { return };
        if !self.persist_signing
            || (!force && now_us.saturating_sub(self.signing_offered_at) < SIGNING_SAVE_PERIOD_US)
        {
            return;
        }
        self.signing_offered_at = now_us;
        let snapshot = st.snapshot();
        if self.signing_offered.as_ref() == Some(&snapshot) {
            return;
        }
        self.signing_offered = Some(snapshot.clone());
        self.events.push_back(Event::SaveSigning {
            snapshot,
            before_acting: false,
        });
    }

    fn push(&mut self, link: Link, to: Target, bytes: Vec<u8>) {
        self.out.push_back(Transmit { link, to, bytes });
    }

    /// Encodes (and signs, on a signed link) `msgs` for every ground station, in datagrams
    /// of at most about [`GCS_DATAGRAM_BYTES`].
    fn send_gcs(&mut self, msgs: &[MavMessage], sign_now: u64) {
        if msgs.is_empty() {
            return;
        }
        let mut d = Vec::with_capacity(msgs.len() * 40);
        let mut frames = 0;
        for (i, m) in msgs.iter().enumerate() {
            let signing = self.signing.as_mut().map(|st| (st, sign_now));
            self.gcs_out.encode_into(&mut d, m, signing);
            frames += 1;
            // Within what a receiver takes from one datagram (ours included).
            if d.len() > GCS_DATAGRAM_BYTES
                || frames == codec::MAX_FRAMES_PER_DATAGRAM
                || i + 1 == msgs.len()
            {
                frames = 0;
                let cap = d.capacity();
                self.push(
                    Link::Gcs,
                    Target::Peers,
                    std::mem::replace(&mut d, Vec::with_capacity(cap)),
                );
            }
        }
    }

    fn step(&mut self, now_us: u64, m: Option<&Measurement>) -> StepOutput {
        if self.arm_on_start
            && self.vehicle.autopilot().estimate().is_some()
            && self.vehicle.arm(false).is_ok()
        {
            self.arm_on_start = false;
        }
        let out = self.vehicle.step(now_us, m);
        self.last_output = Some(out);
        self.gcs.observe(&out);
        if let (true, Some(_), Some(e)) = (self.record, m, out.estimate) {
            if self.mode == Mode::Lockstep {
                self.record_pending.push((now_us, e.to_array()));
                if self.record_pending.len() >= ROWS_PER_BATCH {
                    self.flush_record();
                }
            } else {
                let msg = TruthMsg::Estimate {
                    t_us: now_us,
                    estimate: e.to_array(),
                };
                self.push(Link::Record, Target::Recorder, msg.to_bytes());
            }
        }
        out
    }

    fn send_actuators(&mut self, stamp: u64, out: &StepOutput, lockstep: bool, to: SocketAddr) {
        let d = self.actuator_datagram(stamp, out, lockstep);
        self.push(Link::Plant, Target::One(to), d);
    }

    /// HIL_ACTUATOR_CONTROLS for one step's output, stamped `stamp` (µs), as one datagram.
    fn actuator_datagram(&mut self, stamp: u64, out: &StepOutput, lockstep: bool) -> Vec<u8> {
        let msg = convert::actuator_controls(stamp, out.controls, out.armed, lockstep);
        self.plant_out.encode(&msg)
    }

    /// The time stamp of an actuator output in real time: now in the plant's clock (our
    /// clock minus the offset the core measured over the fastest sample), never below a
    /// stamp already sent, so that the plant's ordering check never drops a fresh command
    /// because a sample happened to arrive late.
    fn plant_stamp(&mut self, now_us: u64) -> u64 {
        let mapped = match self.vehicle.autopilot().sensor_clock_offset_us() {
            Some(off) => (now_us as i128 - off).max(0) as u64,
            None => now_us,
        };
        let stamp = mapped.max(self.last_stamp + 1);
        self.last_stamp = stamp;
        stamp
    }
}

/// One `autopilot_datagram` fuzz input through two real nodes (lockstep and real time, the
/// raw observer so each input is cheap): the bytes as a GCS datagram and as a plant-link
/// datagram from the plant, then (the first two bytes picking the message id, its sender's
/// system id and whether the vehicle is armed) the rest as the payload of CRC-valid frames on
/// both links, with telemetry and control ticks between. The fuzz target and the corpus
/// replay both call this.
///
/// Invariants (a panic is what the fuzzer reports): every datagram to the plant is one
/// HIL_ACTUATOR_CONTROLS with finite controls within [0, 1]; every datagram to a ground
/// station is CRC-valid frames end to end (an UNSUPPORTED answer may carry a command number
/// our dialect cannot parse, but its frame is whole).
pub fn fuzz_input(data: &[u8]) {
    use tern_autopilot::{AutopilotConfig, EstimatorKind, VehicleSettings};
    use tern_link::fuzz::{frame, INTERESTING_IDS};
    let gcs_addr = SocketAddr::from(([127, 0, 0, 1], 14550));
    let plant_addr = SocketAddr::from(([127, 0, 0, 1], 40000));
    for mode in [Mode::Lockstep, Mode::Realtime] {
        let cfg = AutopilotConfig {
            estimator: EstimatorKind::Raw,
            ..Default::default()
        };
        let v = Vehicle::new(cfg, VehicleSettings::default(), 0).expect("default config");
        let mut node = AutopilotNode::new(
            v,
            NodeOptions {
                mode,
                gcs_peers: vec![gcs_addr],
                plant_peer: None,
                generic: false,
                system_id: tern_link::VEHICLE_SYSID,
                arm_on_start: false,
                record: true,
                signing: None,
                persist_signing: false,
                control_period_us: 4_000,
                telemetry_period_us: 10_000,
                catch_up: false,
            },
        );
        let sample = |t_ms: u32| {
            codec::encode(
                tern_link::PLANT_SYSID,
                1,
                0,
                &convert::attitude(t_ms, [0.1, -0.1, 0.2], [0.0; 3]),
            )
        };
        let tick = |t_us: u64| {
            codec::encode(
                tern_link::PLANT_SYSID,
                tern_link::PLANT_COMPID,
                0,
                &convert::tick(t_us),
            )
        };
        node.handle_plant(&sample(0), plant_addr, 0);
        node.handle_plant(&tick(0), plant_addr, 0);
        node.handle_gcs(data, gcs_addr, 1_000, 0);
        node.handle_plant(data, plant_addr, 2_000);
        if data.len() >= 2 {
            if data[1] & 1 == 1 {
                let _ = node.vehicle.arm(true);
            }
            let id = INTERESTING_IDS[data[0] as usize % INTERESTING_IDS.len()];
            node.handle_gcs(&frame(id, data[1], &data[2..]), gcs_addr, 5_000, 0);
            node.handle_plant(&frame(30, data[1], &data[2..]), plant_addr, 6_000);
            node.handle_plant(
                &frame(30, tern_link::PLANT_SYSID, &data[2..]),
                plant_addr,
                7_000,
            );
            node.handle_plant(
                &frame(2, tern_link::PLANT_SYSID, &data[2..]),
                plant_addr,
                8_000,
            );
        }
        node.handle_plant(&sample(20), plant_addr, 20_000);
        node.handle_plant(&tick(20_000), plant_addr, 20_000);
        if mode == Mode::Realtime {
            node.control_tick(24_000);
        }
        node.poll_telemetry(30_000, 0);
        node.flush_record();
        node.shutdown(40_000, 0);
        while node.poll_event().is_some() {}
        while let Some(t) = node.poll_transmit() {
            match t.link {
                Link::Plant => {
                    let d = codec::decode(&t.bytes);
                    assert_eq!(d.frames.len(), 1, "one frame per actuator datagram");
                    let Frame::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(h)) = &d.frames[0]
                    else {
                        panic!("not HIL_ACTUATOR_CONTROLS: {:?}", d.frames[0]);
                    };
                    let c = convert::controls_from_actuators(h);
                    assert!(
                        c.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)),
                        "controls {c:?}"
                    );
                }
                Link::Gcs => assert_whole_frames(&t.bytes),
                Link::Record => {}
            }
        }
    }
}

/// Panics unless `bytes` is CRC-valid MAVLink frames end to end, no more than a receiver
/// takes from one datagram.
fn assert_whole_frames(bytes: &[u8]) {
    match codec::whole_frames(bytes) {
        Ok(frames) => assert!(
            frames <= codec::MAX_FRAMES_PER_DATAGRAM,
            "{frames} frames in one datagram"
        ),
        Err(e) => panic!("a datagram to a ground station that is not whole frames: {e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tern_autopilot::{AutopilotConfig, EstimatorKind, VehicleSettings};

    fn lockstep_node() -> AutopilotNode {
        node(Mode::Lockstep, false)
    }

    fn node(mode: Mode, catch_up: bool) -> AutopilotNode {
        let cfg = AutopilotConfig {
            estimator: EstimatorKind::Raw,
            ..Default::default()
        };
        let v = Vehicle::new(cfg, VehicleSettings::default(), 0).expect("default config");
        AutopilotNode::new(
            v,
            NodeOptions {
                mode,
                gcs_peers: vec![],
                plant_peer: None,
                generic: false,
                system_id: tern_link::VEHICLE_SYSID,
                arm_on_start: false,
                record: false,
                signing: None,
                persist_signing: false,
                control_period_us: 4_000,
                telemetry_period_us: 10_000,
                catch_up,
            },
        )
    }

    /// Runs every timeout due up to `until_us`, at the times they are due (a shell that
    /// is never late); returns the times the vehicle stepped at.
    fn run_timers(node: &mut AutopilotNode, until_us: u64) -> Vec<u64> {
        let mut steps = Vec::new();
        while node.poll_timeout() <= until_us {
            let before = node.timers.last_step_us;
            node.handle_timeout(node.poll_timeout(), 0);
            if node.timers.last_step_us != before {
                steps.push(node.timers.last_step_us);
            }
        }
        steps
    }

    #[test]
    fn real_time_steps_on_its_grid_and_starts_it_again_half_a_period_after_a_sample() {
        let mut n = node(Mode::Realtime, false);
        assert_eq!(n.poll_timeout(), 0, "control and telemetry at once");
        n.handle_timeout(1, 0);
        assert_eq!(n.timers.last_step_us, 1);
        assert_eq!(run_timers(&mut n, 12_000), vec![4_000, 8_000, 12_000]);
        assert_eq!(n.poll_timeout(), 16_000);
        // A sample at 13 ms is answered at once; the grid restarts at 15 ms.
        let plant = SocketAddr::from(([127, 0, 0, 1], 40000));
        assert!(
            n.handle_plant(&sample(13, 0.1), plant, 13_000)
                .answered_sample
        );
        assert_eq!(n.poll_timeout(), 15_000);
        assert_eq!(run_timers(&mut n, 23_000), vec![15_000, 19_000, 23_000]);
        assert_eq!(n.deadline_misses, 0);
    }

    #[test]
    fn a_late_step_is_a_deadline_miss_and_restarts_the_grid_unless_catching_up() {
        // At the wall clock's pace: the late step runs now, and the grid starts from it.
        let mut n = node(Mode::Realtime, false);
        n.handle_timeout(1, 0);
        n.handle_timeout(4_000 + 4_001, 0);
        assert_eq!((n.deadline_misses, n.timers.last_step_us), (1, 8_001));
        assert_eq!(n.timers.next_control_us, Some(12_001));
        // Late by less than a period: no miss, and the grid holds.
        n.handle_timeout(12_001 + 3_999, 0);
        assert_eq!(n.deadline_misses, 1);
        assert_eq!(n.timers.next_control_us, Some(16_001));
        // Faster than real time: each late step keeps its grid time, one a call, until
        // the node has caught up.
        let mut f = node(Mode::Realtime, true);
        f.handle_timeout(0, 0);
        f.handle_timeout(20_000, 0);
        assert_eq!((f.deadline_misses, f.timers.last_step_us), (1, 4_000));
        let mut steps = vec![];
        while f.poll_timeout() <= 20_000 {
            f.handle_timeout(20_000, 0);
            steps.push(f.timers.last_step_us);
        }
        assert_eq!(steps, vec![8_000, 12_000, 16_000, 20_000]);
        assert_eq!(f.deadline_misses, 3, "the steps more than a period late");
    }

    #[test]
    fn lockstep_times_only_its_telemetry() {
        let mut n = lockstep_node();
        assert_eq!(n.poll_timeout(), 0);
        n.handle_timeout(0, 0);
        assert_eq!(n.poll_timeout(), 10_000);
        assert!(n.last_output().is_none(), "no control step of its own");
        // Telemetry went out (to nobody yet: no ground station known).
        n.handle_timeout(25_000, 0);
        assert_eq!(
            n.poll_timeout(),
            35_000,
            "late by more than a period: from now"
        );
    }

    fn sample(t_ms: u32, roll_rad: f64) -> Vec<u8> {
        codec::encode(
            tern_link::PLANT_SYSID,
            1,
            0,
            &convert::attitude(t_ms, [roll_rad, 0.0, 0.0], [0.0; 3]),
        )
    }

    fn tick(t_us: u64) -> Vec<u8> {
        codec::encode(
            tern_link::PLANT_SYSID,
            tern_link::PLANT_COMPID,
            0,
            &convert::tick(t_us),
        )
    }

    /// However many messages go out at once, each datagram holds no more frames than a
    /// receiver takes from one (small frames would fit many more in its byte budget).
    #[test]
    fn telemetry_datagrams_hold_at_most_the_frames_a_receiver_takes() {
        let mut node = lockstep_node();
        let hb = node.gcs.autopilot_version();
        let small = MavMessage::SYSTEM_TIME(tern_link::dialect::SYSTEM_TIME_DATA {
            time_unix_usec: 0,
            time_boot_ms: 0,
        });
        let msgs: Vec<_> = (0..100)
            .map(|k| {
                if k % 10 == 0 {
                    hb.clone()
                } else {
                    small.clone()
                }
            })
            .collect();
        node.send_gcs(&msgs, 0);
        let mut total = 0;
        while let Some(t) = node.poll_transmit() {
            let n = codec::decode(&t.bytes).frames.len();
            assert!(n <= codec::MAX_FRAMES_PER_DATAGRAM, "{n} frames");
            assert_whole_frames(&t.bytes);
            total += n;
        }
        assert_eq!(total, 100);
    }

    /// A lockstep plant killed and started on another port speaks first with a tick: the
    /// node takes it as the restart, so the new plant's samples (its clock from zero) are
    /// not refused as older than the old plant's, and the estimate is the new plant's.
    #[test]
    fn a_new_lockstep_plants_first_tick_restarts_the_estimate() {
        let mut node = lockstep_node();
        let old = SocketAddr::from(([127, 0, 0, 1], 40000));
        let new = SocketAddr::from(([127, 0, 0, 1], 40001));
        node.handle_plant(&sample(5_000, 0.3), old, 0);
        node.handle_plant(&tick(5_000_000), old, 0);
        let roll = |n: &AutopilotNode| n.vehicle().autopilot().estimate().unwrap().euler_rad[0];
        assert!((roll(&node) - 0.3).abs() < 1e-6);
        let later = tern_link::plantlink::PEER_SILENCE_US + 1;
        node.handle_plant(&tick(0), new, later);
        node.handle_plant(&sample(4, -0.2), new, later);
        node.handle_plant(&tick(4_000), new, later);
        assert_eq!(node.plant_peer(), Some(new));
        assert!((roll(&node) + 0.2).abs() < 1e-6, "{}", roll(&node));
        let answers: Vec<_> = std::iter::from_fn(|| node.poll_transmit())
            .filter(|t| t.link == Link::Plant)
            .map(|t| t.to)
            .collect();
        assert_eq!(answers.last(), Some(&Target::One(new)));
    }
}
