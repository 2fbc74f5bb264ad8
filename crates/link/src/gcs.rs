//! The vehicle as a ground station sees it, sans IO.
//!
//! [`GcsEndpoint::handle`] takes one decoded frame from a ground station and returns the
//! messages to send back; [`GcsEndpoint::poll`] returns whatever telemetry is due at
//! `now_us` (the link's clock, µs since the daemon started). Both drive a
//! [`Vehicle`]; neither touches a socket.

// MAVProxy and QGroundControl still send the deprecated REQUEST_DATA_STREAM and
// REQUEST_AUTOPILOT_CAPABILITIES; a vehicle must still answer them.
#![allow(deprecated)]

use crate::codec::{Frame, UnsupportedAck};
use crate::convert::{setpoint_from_target, Setpoint, SetpointReject};
use crate::{AUTOPILOT_COMPID, VEHICLE_SYSID};
use mavlink::dialects::common::*;
use mavlink::types::CharArray;
use mavlink::{MavHeader, MessageData};
use std::collections::VecDeque;
use tern_autopilot::{FlightMode, Severity, StepOutput, SystemState, Vehicle};
use tern_model::euler_to_quat;

use crate::{modes, services};

/// Counters of what arrived and what was refused, per reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GcsStats {
    /// Frames handled.
    pub frames: u64,
    /// Messages addressed to another system or component.
    pub wrong_target: u64,
    /// SET_ATTITUDE_TARGET refused (bad quaternion or rates, nothing set, wrong mode).
    pub setpoint_rejected: u64,
    /// SET_ATTITUDE_TARGET applied.
    pub setpoint_applied: u64,
    /// SET_ATTITUDE_TARGET older than one already applied from the same sender.
    pub setpoint_stale: u64,
    /// Commands answered UNSUPPORTED.
    pub command_unsupported: u64,
    /// PARAM_SET refused.
    pub param_rejected: u64,
    /// SET_MODE for a mode the vehicle does not fly.
    pub mode_rejected: u64,
    /// MANUAL_CONTROL with an axis beyond full travel.
    pub manual_rejected: u64,
    /// Messages we do not act on.
    pub ignored: u64,
    /// Frames refused by signing (unsigned, bad signature, replay, stale stream).
    pub sign_rejected: u64,
    /// On either link: CRC-valid frames that do not decode (an unknown message, a bad enum
    /// value), frames beyond the per-datagram bound, and datagrams with no frame at all.
    pub malformed: u64,
    /// On the plant link: samples and ticks refused (another sender than the plant link's
    /// peer, another system id, older than the last sample); see
    /// [`crate::plantlink`].
    pub plant_rejected: u64,
    /// Refusals the core counted (non-finite or stale measurements, non-finite
    /// references), as of the last telemetry.
    pub core_rejected: u64,
}

impl GcsStats {
    /// Every refusal, of every kind and on both links: what SYS_STATUS `errors_comm` and
    /// the `RX_REJECT` NAMED_VALUE_FLOAT report (the one counter to watch).
    pub fn refused(&self) -> u64 {
        self.wrong_target
            + self.setpoint_rejected
            + self.setpoint_stale
            + self.param_rejected
            + self.mode_rejected
            + self.manual_rejected
            + self.sign_rejected
            + self.malformed
            + self.plant_rejected
            + self.core_rejected
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stream {
    Heartbeat,
    SysStatus,
    Attitude,
    AttitudeQuaternion,
    AttitudeTarget,
    ServoOutput,
    Observer,
}

const STREAMS: [Stream; 7] = [
    Stream::Heartbeat,
    Stream::SysStatus,
    Stream::Attitude,
    Stream::AttitudeQuaternion,
    Stream::AttitudeTarget,
    Stream::ServoOutput,
    Stream::Observer,
];

impl Stream {
    fn message_id(self) -> u32 {
        match self {
            Stream::Heartbeat => HEARTBEAT_DATA::ID,
            Stream::SysStatus => SYS_STATUS_DATA::ID,
            Stream::Attitude => ATTITUDE_DATA::ID,
            Stream::AttitudeQuaternion => ATTITUDE_QUATERNION_DATA::ID,
            Stream::AttitudeTarget => ATTITUDE_TARGET_DATA::ID,
            Stream::ServoOutput => SERVO_OUTPUT_RAW_DATA::ID,
            Stream::Observer => NAMED_VALUE_FLOAT_DATA::ID,
        }
    }

    fn param(self) -> Option<&'static str> {
        match self {
            Stream::Heartbeat => None,
            Stream::SysStatus => Some("SR_SYS_HZ"),
            Stream::Attitude => Some("SR_ATT_HZ"),
            Stream::AttitudeQuaternion => Some("SR_ATTQ_HZ"),
            Stream::AttitudeTarget => Some("SR_ATTTGT_HZ"),
            Stream::ServoOutput => Some("SR_SERVO_HZ"),
            Stream::Observer => Some("SR_OBS_HZ"),
        }
    }

    fn from_message_id(id: u32) -> Option<Stream> {
        STREAMS.into_iter().find(|s| s.message_id() == id)
    }
}

/// The ground-station side of the vehicle.
pub struct GcsEndpoint {
    next_due_us: [u64; 7],
    param_queue: VecDeque<usize>,
    last_output: Option<StepOutput>,
    stats: GcsStats,
    autopilot_type: MavAutopilot,
    unknown_acks: VecDeque<UnsupportedAck>,
    /// Values the daemon reports beside the observer's (e.g. control deadline misses).
    shell_values: Vec<(&'static str, f64)>,
    /// Newest SET_ATTITUDE_TARGET `time_boot_ms` per sender (bounded), so that a delayed
    /// or reordered setpoint never replaces a newer one.
    setpoint_times: Vec<((u32, u8), u32)>,
    /// The (flown, intended) modes last reported in CURRENT_MODE, and when it is due again.
    mode_reported: Option<(FlightMode, FlightMode)>,
    current_mode_due_us: u64,
    system_id: u8,
}

/// CURRENT_MODE goes out on every change and every this many µs (0.5 Hz, as the
/// standard modes protocol asks).
const CURRENT_MODE_INTERVAL_US: u64 = 2_000_000;

/// Senders whose setpoint time is remembered.
const MAX_SETPOINT_SENDERS: usize = 16;
/// A setpoint this far (ms) behind its sender's newest is a restarted sender, not a stale one.
const SENDER_RESTART_MS: u32 = 10_000;

/// How many queued PARAM_VALUEs go out per poll (a gentle burst, as PX4 does).
const PARAMS_PER_POLL: usize = 8;

/// COMMAND_ACKs for commands the dialect cannot name, queued for the daemon at most (a
/// flood of them is answered up to this many per datagram handled).
const MAX_UNKNOWN_ACKS: usize = 16;

/// SERVO_OUTPUT_RAW: a motor at zero, µs, and the span to full force.
const PWM_MIN_US: u16 = 1000;
const PWM_SPAN_US: f32 = 1000.0;

fn ack(h: &MavHeader, command: MavCmd, result: MavResult) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: h.system_id as u8,
        target_component: h.component_id,
    })
}

fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: CharArray::from(text),
        id: 0,
        chunk_seq: 0,
    })
}

/// The vehicle's HEARTBEAT: announced as `autopilot`, flying `mode`, armed or not, in
/// `state`. The daemon streams it; the in-process flight log writes the same.
pub fn heartbeat(
    autopilot: MavAutopilot,
    mode: FlightMode,
    armed: bool,
    state: SystemState,
) -> MavMessage {
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    match mode {
        FlightMode::Offboard => base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED,
        FlightMode::Hold => base |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED,
        FlightMode::Stabilized => {}
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: modes::info(mode).custom_mode(),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot,
        base_mode: base,
        system_status: match state {
            SystemState::Standby => MavState::MAV_STATE_STANDBY,
            SystemState::Active => MavState::MAV_STATE_ACTIVE,
            SystemState::Critical => MavState::MAV_STATE_CRITICAL,
        },
        mavlink_version: 3,
    })
}

impl Default for GcsEndpoint {
    /// Announced as PX4, whose mode numbers Tern's modes use.
    fn default() -> Self {
        Self::new(MavAutopilot::MAV_AUTOPILOT_PX4)
    }
}

impl GcsEndpoint {
    /// An endpoint that announces itself as `autopilot` in its HEARTBEAT: PX4 (the default,
    /// whose mode numbers Tern's modes use, so MAVProxy, QGroundControl and MAVSDK name
    /// them), or GENERIC (stations then show the numbers; AVAILABLE_MODES still names
    /// them).
    pub fn new(autopilot: MavAutopilot) -> Self {
        Self {
            next_due_us: [0; 7],
            param_queue: VecDeque::new(),
            last_output: None,
            stats: GcsStats::default(),
            autopilot_type: autopilot,
            unknown_acks: VecDeque::new(),
            setpoint_times: Vec::new(),
            shell_values: Vec::new(),
            mode_reported: None,
            current_mode_due_us: 0,
            system_id: VEHICLE_SYSID,
        }
    }

    /// The same endpoint speaking for system `id` (one vehicle of a fleet; the default is
    /// [`VEHICLE_SYSID`]): what is addressed to another system is refused and counted.
    pub fn with_system_id(mut self, id: u8) -> Self {
        self.system_id = id;
        self
    }

    /// The vehicle's system id.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    fn addressed_to_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == self.system_id || target_system == 0)
            && (target_component == AUTOPILOT_COMPID || target_component == 0)
    }

    /// ACKs owed for unknown command numbers (at most 16 are kept).
    pub fn take_unsupported_acks(&mut self) -> Vec<UnsupportedAck> {
        self.unknown_acks.drain(..).collect()
    }

    /// Sets a value reported as NAMED_VALUE_FLOAT with the observer stream (at most 8
    /// names are kept; `name` at most 10 characters).
    pub fn set_value(&mut self, name: &'static str, value: f64) {
        if let Some(e) = self.shell_values.iter_mut().find(|e| e.0 == name) {
            e.1 = value;
        } else if self.shell_values.len() < 8 {
            self.shell_values.push((name, value));
        }
    }

    /// Counts frames the link layer refused by signing.
    pub fn note_sign_rejects(&mut self, n: u64) {
        self.stats.sign_rejected += n;
    }

    /// Counts malformed input on either link ([`crate::codec::Decoded::malformed`]).
    pub fn note_malformed(&mut self, n: u64) {
        self.stats.malformed += n;
    }

    /// Counts samples or ticks the plant link refused.
    pub fn note_plant_rejected(&mut self, n: u64) {
        self.stats.plant_rejected += n;
    }

    /// Counters.
    pub fn stats(&self) -> GcsStats {
        self.stats
    }

    /// Records the latest control step, for the telemetry that reports it.
    pub fn observe(&mut self, out: &StepOutput) {
        self.last_output = Some(*out);
    }

    fn interval_us(v: &Vehicle, s: Stream) -> Option<u64> {
        let hz = match s.param() {
            None => 1.0,
            Some(name) => {
                let i = tern_autopilot::params::param_index(name)?;
                f64::from(v.param(i)?.1)
            }
        };
        (hz > 0.0).then(|| (1e6 / hz) as u64)
    }

    fn set_rate(v: &mut Vehicle, s: Stream, hz: f32) -> bool {
        match s.param() {
            Some(name) => v.set_param(name, hz).is_ok(),
            None => false,
        }
    }

    /// Handles one frame from a ground station; returns the replies.
    pub fn handle(&mut self, v: &mut Vehicle, frame: &Frame, now_us: u64) -> Vec<MavMessage> {
        self.stats.frames += 1;
        let (h, msg) = match frame {
            Frame::UnknownCommand {
                header,
                command,
                target_system,
                target_component,
            } => {
                if !self.addressed_to_us(*target_system, *target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                self.stats.command_unsupported += 1;
                // The dialect has no variant for this number; the daemon encodes the ACK
                // with the raw number ([`crate::codec::encode_unsupported_ack`]).
                if self.unknown_acks.len() < MAX_UNKNOWN_ACKS {
                    self.unknown_acks.push_back(UnsupportedAck {
                        command: *command,
                        target_system: header.system_id as u8,
                        target_component: header.component_id,
                    });
                }
                return vec![];
            }
            Frame::Message(h, m) => (h, m),
        };
        match msg {
            MavMessage::SET_ATTITUDE_TARGET(t) => {
                match setpoint_from_target(t, self.system_id, AUTOPILOT_COMPID) {
                    Ok(_) if !self.newer_setpoint(h, t.time_boot_ms) => {
                        self.stats.setpoint_stale += 1;
                    }
                    Ok(sp) => {
                        let applied = match sp {
                            Setpoint::Attitude(euler) => v.set_attitude_target(euler).map(|_| ()),
                            Setpoint::BodyRates(w) => v.set_rate_target(w),
                        };
                        match applied {
                            Ok(()) => self.stats.setpoint_applied += 1,
                            Err(_) => self.stats.setpoint_rejected += 1,
                        }
                    }
                    Err(SetpointReject::WrongTarget) => self.stats.wrong_target += 1,
                    Err(_) => self.stats.setpoint_rejected += 1,
                }
                vec![]
            }
            MavMessage::PARAM_REQUEST_LIST(p) => {
                if !self.addressed_to_us(p.target_system, p.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                self.param_queue = (0..v.param_count()).collect();
                vec![]
            }
            MavMessage::PARAM_REQUEST_READ(p) => {
                if !self.addressed_to_us(p.target_system, p.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                let index = if p.param_index >= 0 {
                    Some(p.param_index as usize)
                } else {
                    p.param_id
                        .to_str()
                        .ok()
                        .and_then(|n| tern_autopilot::params::param_index(n.trim_end_matches('\0')))
                };
                match index.and_then(|i| self.param_value(v, i)) {
                    Some(m) => vec![m],
                    None => {
                        self.stats.ignored += 1;
                        vec![]
                    }
                }
            }
            MavMessage::PARAM_SET(p) => {
                if !self.addressed_to_us(p.target_system, p.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                let name = p
                    .param_id
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                match v.set_param(&name, p.param_value) {
                    Ok((i, value)) => {
                        let mut out: Vec<MavMessage> = self.param_value(v, i).into_iter().collect();
                        if name == "MAV_SYS_ID" && value != f32::from(self.system_id) {
                            out.push(statustext(
                                MavSeverity::MAV_SEVERITY_NOTICE,
                                &format!("MAV_SYS_ID {value} applies at the next start"),
                            ));
                        }
                        out
                    }
                    Err(e) => {
                        self.stats.param_rejected += 1;
                        let mut out = vec![statustext(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &format!("{e}"),
                        )];
                        // Answer with the value in force, as the protocol asks.
                        if let Some(i) = tern_autopilot::params::param_index(&name) {
                            out.extend(self.param_value(v, i));
                        }
                        out
                    }
                }
            }
            MavMessage::COMMAND_LONG(c) => {
                if !self.addressed_to_us(c.target_system, c.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                self.command(v, h, c, now_us)
            }
            MavMessage::COMMAND_INT(c) => {
                if !self.addressed_to_us(c.target_system, c.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                // The same commands as COMMAND_LONG; x, y, z are its param5..7.
                let long = COMMAND_LONG_DATA {
                    param1: c.param1,
                    param2: c.param2,
                    param3: c.param3,
                    param4: c.param4,
                    param5: c.x as f32,
                    param6: c.y as f32,
                    param7: c.z,
                    command: c.command,
                    target_system: c.target_system,
                    target_component: c.target_component,
                    confirmation: 0,
                };
                self.command(v, h, &long, now_us)
            }
            MavMessage::REQUEST_DATA_STREAM(r) => {
                if !self.addressed_to_us(r.target_system, r.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                let hz = if r.start_stop == 0 {
                    0.0
                } else {
                    f32::from(r.req_message_rate).min(200.0)
                };
                let streams: &[Stream] = match r.req_stream_id {
                    MavDataStream::MAV_DATA_STREAM_ALL => &STREAMS[1..],
                    MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS => &[Stream::SysStatus],
                    MavDataStream::MAV_DATA_STREAM_EXTRA1 => {
                        &[Stream::Attitude, Stream::AttitudeQuaternion]
                    }
                    MavDataStream::MAV_DATA_STREAM_RAW_CONTROLLER => {
                        &[Stream::AttitudeTarget, Stream::ServoOutput]
                    }
                    MavDataStream::MAV_DATA_STREAM_EXTRA3 => &[Stream::Observer],
                    _ => &[],
                };
                for s in streams {
                    Self::set_rate(v, *s, hz);
                }
                vec![]
            }
            MavMessage::TIMESYNC(t) => {
                if t.tc1 == 0 {
                    vec![MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: (now_us as i64).saturating_mul(1000),
                        ts1: t.ts1,
                        target_system: h.system_id as u8,
                        target_component: h.component_id,
                    })]
                } else {
                    vec![]
                }
            }
            MavMessage::HEARTBEAT(hb) => {
                if hb.mavtype == MavType::MAV_TYPE_GCS && h.system_id != u32::from(self.system_id) {
                    v.gcs_heartbeat();
                }
                vec![]
            }
            MavMessage::SET_MODE(m) => {
                if m.target_system != self.system_id {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                // SET_MODE has no answer of its own; the HEARTBEAT shows the mode.
                match modes::from_custom_mode(m.custom_mode) {
                    Some(mode)
                        if m.base_mode
                            .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) =>
                    {
                        v.set_mode(mode);
                        vec![]
                    }
                    _ => {
                        self.stats.mode_rejected += 1;
                        vec![statustext(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &format!("Mode 0x{:08x} not available", m.custom_mode),
                        )]
                    }
                }
            }
            MavMessage::MANUAL_CONTROL(m) => {
                if m.target != self.system_id {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                // −1000..1000 per axis; INT16_MAX marks an axis the sender does not have.
                let axis = |a: i16| {
                    if a == i16::MAX {
                        0.0
                    } else {
                        f64::from(a) / 1000.0
                    }
                };
                match v.manual_control(axis(m.x), axis(m.y), axis(m.r)) {
                    Ok(()) => {}
                    Err(tern_autopilot::SetpointError::WrongMode) => self.stats.ignored += 1,
                    Err(_) => self.stats.manual_rejected += 1,
                }
                vec![]
            }
            MavMessage::FILE_TRANSFER_PROTOCOL(f) => {
                if !self.addressed_to_us(f.target_system, f.target_component) {
                    self.stats.wrong_target += 1;
                    return vec![];
                }
                services::ftp_reply(h, f).into_iter().collect()
            }
            MavMessage::SETUP_SIGNING(_) => {
                // Keys are provisioned out of band; a network peer never sets them.
                self.stats.ignored += 1;
                vec![statustext(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "SETUP_SIGNING refused over the network",
                )]
            }
            other => match services::mission_target(other) {
                // The mission protocol (its messages share no variant to match on).
                Some((ts, tc)) if !self.addressed_to_us(ts, tc) => {
                    self.stats.wrong_target += 1;
                    vec![]
                }
                Some(_) => services::mission_reply(h, other).into_iter().collect(),
                None => {
                    self.stats.ignored += 1;
                    vec![]
                }
            },
        }
    }

    /// Records `time_boot_ms` of a setpoint from `h`; false when it is older than the
    /// newest one seen from that sender (and not so much older that the sender restarted).
    fn newer_setpoint(&mut self, h: &MavHeader, t_ms: u32) -> bool {
        let key = (h.system_id, h.component_id);
        if let Some(e) = self.setpoint_times.iter_mut().find(|e| e.0 == key) {
            if t_ms < e.1 && e.1 - t_ms < SENDER_RESTART_MS {
                return false;
            }
            e.1 = t_ms;
            return true;
        }
        if self.setpoint_times.len() >= MAX_SETPOINT_SENDERS {
            self.setpoint_times.remove(0);
        }
        self.setpoint_times.push((key, t_ms));
        true
    }

    fn command(
        &mut self,
        v: &mut Vehicle,
        h: &MavHeader,
        c: &COMMAND_LONG_DATA,
        now_us: u64,
    ) -> Vec<MavMessage> {
        use MavCmd::*;
        use MavResult::*;
        // NaN means "unset" in MAVLink command parameters; infinities are never valid.
        let params = [
            c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
        ];
        if params.iter().any(|p| p.is_infinite()) {
            return vec![ack(h, c.command, MAV_RESULT_DENIED)];
        }
        match c.command {
            MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 {
                    match v.arm(c.param2 == crate::FORCE_ARM_MAGIC) {
                        Ok(()) => vec![ack(h, c.command, MAV_RESULT_ACCEPTED)],
                        Err(why) => vec![
                            ack(h, c.command, MAV_RESULT_TEMPORARILY_REJECTED),
                            statustext(
                                MavSeverity::MAV_SEVERITY_WARNING,
                                &format!("Arming denied: {why}"),
                            ),
                        ],
                    }
                } else if c.param1 == 0.0 {
                    v.disarm();
                    vec![ack(h, c.command, MAV_RESULT_ACCEPTED)]
                } else {
                    vec![ack(h, c.command, MAV_RESULT_DENIED)]
                }
            }
            MAV_CMD_DO_SET_MODE => {
                let custom = (c.param1 as u32) & 1 != 0;
                // PX4's split: param2 the main mode, param3 the sub-mode (NaN: none).
                let byte =
                    |p: f32| (p.fract() == 0.0 && (0.0..=255.0).contains(&p)).then_some(p as u8);
                let sub = if c.param3.is_nan() {
                    Some(0)
                } else {
                    byte(c.param3)
                };
                let mode = match (custom, byte(c.param2), sub) {
                    (true, Some(main), Some(sub)) => modes::from_px4(main, sub),
                    _ => None,
                };
                match mode {
                    Some(m) => {
                        v.set_mode(m);
                        vec![ack(h, c.command, MAV_RESULT_ACCEPTED)]
                    }
                    None => vec![ack(h, c.command, MAV_RESULT_DENIED)],
                }
            }
            // None of the vehicle's modes is a standard one (AVAILABLE_MODES lists them as
            // custom): the protocol asks for FAILED.
            MAV_CMD_DO_SET_STANDARD_MODE => vec![ack(h, c.command, MAV_RESULT_FAILED)],
            MAV_CMD_SET_MESSAGE_INTERVAL => {
                let stream =
                    Stream::from_message_id(c.param1 as u32).filter(|s| s.param().is_some());
                let interval = c.param2;
                let hz = if interval < 0.0 {
                    Some(0.0)
                } else if interval == 0.0 {
                    Some(stream.map(default_hz).unwrap_or(0.0))
                } else if interval >= crate::MIN_MESSAGE_INTERVAL_US {
                    Some(1e6 / interval)
                } else {
                    None
                };
                match (stream, hz) {
                    (Some(s), Some(hz)) if Self::set_rate(v, s, hz) => {
                        vec![ack(h, c.command, MAV_RESULT_ACCEPTED)]
                    }
                    _ => vec![ack(h, c.command, MAV_RESULT_DENIED)],
                }
            }
            MAV_CMD_GET_MESSAGE_INTERVAL => match Stream::from_message_id(c.param1 as u32) {
                Some(s) => {
                    let us = Self::interval_us(v, s).map(|u| u as i32).unwrap_or(-1);
                    vec![
                        ack(h, c.command, MAV_RESULT_ACCEPTED),
                        MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA {
                            interval_us: us,
                            message_id: s.message_id() as u16,
                        }),
                    ]
                }
                None => vec![ack(h, c.command, MAV_RESULT_DENIED)],
            },
            MAV_CMD_REQUEST_MESSAGE => {
                let id = c.param1 as u32;
                let msgs = match id {
                    AUTOPILOT_VERSION_DATA::ID => vec![self.autopilot_version()],
                    HOME_POSITION_DATA::ID => vec![services::home_position(now_us)],
                    // param2: 0 for every mode, else the 1-based index of one.
                    AVAILABLE_MODES_DATA::ID if c.param2 == 0.0 || c.param2.is_nan() => (1
                        ..=modes::MODES.len())
                        .filter_map(modes::available_mode)
                        .map(MavMessage::AVAILABLE_MODES)
                        .collect(),
                    AVAILABLE_MODES_DATA::ID if c.param2.fract() == 0.0 && c.param2 > 0.0 => {
                        modes::available_mode(c.param2 as usize)
                            .map(MavMessage::AVAILABLE_MODES)
                            .into_iter()
                            .collect()
                    }
                    CURRENT_MODE_DATA::ID => vec![self.current_mode(v)],
                    _ => Stream::from_message_id(id)
                        .and_then(|s| self.render(v, s, now_us))
                        .into_iter()
                        .collect(),
                };
                if msgs.is_empty() {
                    vec![ack(h, c.command, MAV_RESULT_DENIED)]
                } else {
                    std::iter::once(ack(h, c.command, MAV_RESULT_ACCEPTED))
                        .chain(msgs)
                        .collect()
                }
            }
            MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                vec![
                    ack(h, c.command, MAV_RESULT_ACCEPTED),
                    self.autopilot_version(),
                ]
            }
            _ => {
                self.stats.command_unsupported += 1;
                vec![ack(h, c.command, MAV_RESULT_UNSUPPORTED)]
            }
        }
    }

    fn param_value(&self, v: &Vehicle, index: usize) -> Option<MavMessage> {
        let (name, value) = v.param(index)?;
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: value,
            param_count: v.param_count() as u16,
            param_index: index as u16,
            param_id: CharArray::from(name),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }))
    }

    /// AUTOPILOT_VERSION with Tern's capabilities.
    pub fn autopilot_version(&self) -> MavMessage {
        let ver: Vec<u32> = env!("CARGO_PKG_VERSION")
            .split('.')
            .map(|p| p.parse().unwrap_or(0))
            .collect();
        let sw = (ver.first().copied().unwrap_or(0) << 24)
            | (ver.get(1).copied().unwrap_or(0) << 16)
            | (ver.get(2).copied().unwrap_or(0) << 8)
            | 0xFF; // FIRMWARE_VERSION_TYPE_OFFICIAL
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
            uid: 0x5445_524E_0000_0001,
            flight_sw_version: sw,
            middleware_sw_version: 0,
            os_sw_version: 0,
            board_version: 0,
            vendor_id: 0,
            product_id: 0,
            flight_custom_version: [0; 8],
            middleware_custom_version: [0; 8],
            os_custom_version: [0; 8],
            uid2: [0; 18],
        })
    }

    /// CURRENT_MODE: the mode flown and the one last asked for.
    fn current_mode(&self, v: &Vehicle) -> MavMessage {
        MavMessage::CURRENT_MODE(modes::current_mode(v.mode(), v.intended_mode()))
    }

    fn heartbeat(&self, v: &Vehicle) -> MavMessage {
        heartbeat(self.autopilot_type, v.mode(), v.armed(), v.system_state())
    }

    fn render(&self, v: &Vehicle, s: Stream, now_us: u64) -> Option<MavMessage> {
        let t_ms = (now_us / 1000) as u32;
        let est = v.autopilot().estimate();
        Some(match s {
            Stream::Heartbeat => self.heartbeat(v),
            Stream::SysStatus => {
                let present = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS;
                let hl = v.health();
                // No geofence, so never breached: its health bit is set (as ArduPilot does
                // without a fence), or MAVProxy announces "fence breach" on connect.
                let mut health = present | MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE;
                if hl.sensor_lost {
                    health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO);
                    health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION);
                }
                if hl.setpoint_lost {
                    health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION);
                }
                let mut enabled = present;
                if !v.armed() {
                    enabled.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS);
                }
                let st = self.stats;
                MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    onboard_control_sensors_present: present,
                    onboard_control_sensors_enabled: enabled,
                    onboard_control_sensors_health: health,
                    load: 0,
                    voltage_battery: u16::MAX,
                    current_battery: -1,
                    battery_remaining: -1,
                    drop_rate_comm: 0,
                    errors_comm: st.refused().min(u64::from(u16::MAX)) as u16,
                    ..Default::default()
                })
            }
            Stream::Attitude => {
                let e = est?;
                crate::convert::attitude(t_ms, e.euler_rad, e.rates_rad_s)
            }
            Stream::AttitudeQuaternion => {
                let e = est?;
                let q = euler_to_quat(e.euler_rad).map(|x| x as f32);
                MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: t_ms,
                    q1: q[0],
                    q2: q[1],
                    q3: q[2],
                    q4: q[3],
                    rollspeed: e.rates_rad_s[0] as f32,
                    pitchspeed: e.rates_rad_s[1] as f32,
                    yawspeed: e.rates_rad_s[2] as f32,
                    repr_offset_q: [0.0; 4],
                })
            }
            Stream::AttitudeTarget => {
                crate::convert::attitude_target(t_ms, v.autopilot().reference_rad())
            }
            Stream::ServoOutput => {
                let c = self.last_output.map(|o| o.controls).unwrap_or([0.0; 4]);
                let pwm = c.map(|x| PWM_MIN_US + (x.clamp(0.0, 1.0) * PWM_SPAN_US) as u16);
                MavMessage::SERVO_OUTPUT_RAW(SERVO_OUTPUT_RAW_DATA {
                    time_usec: (now_us & 0xFFFF_FFFF) as u32,
                    servo1_raw: pwm[0],
                    servo2_raw: pwm[1],
                    servo3_raw: pwm[2],
                    servo4_raw: pwm[3],
                    ..Default::default()
                })
            }
            // Sent as NAMED_VALUE_FLOATs by `poll`.
            Stream::Observer => return None,
        })
    }

    fn observer_values(&self, now_us: u64) -> Vec<MavMessage> {
        let Some(o) = self.last_output else {
            return vec![];
        };
        let innov = o
            .health
            .innovation_rad
            .iter()
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt();
        let t = (now_us / 1000) as u32;
        let rejected = self.stats.refused() as f64;
        [
            ("PF_ESS", o.health.ess_fraction),
            ("PF_INNOV", innov),
            ("RX_REJECT", rejected),
        ]
        .iter()
        .chain(self.shell_values.iter())
        .map(|(n, val)| {
            MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                time_boot_ms: t,
                value: *val as f32,
                name: CharArray::from(*n),
            })
        })
        .collect()
    }

    /// Telemetry due at `now_us`, queued parameters, and the vehicle's events as
    /// STATUSTEXT.
    pub fn poll(&mut self, v: &mut Vehicle, now_us: u64) -> Vec<MavMessage> {
        let core = v.autopilot().rejections();
        self.stats.core_rejected = core.measurement_non_finite
            + core.measurement_stale
            + core.measurement_late
            + core.time_backwards
            + core.time_jumps;
        let mut out = Vec::new();
        for (i, s) in STREAMS.into_iter().enumerate() {
            let Some(iv) = Self::interval_us(v, s) else {
                continue;
            };
            if now_us >= self.next_due_us[i] {
                // Keep the phase, but never burst to catch up after a stall.
                self.next_due_us[i] = (self.next_due_us[i] + iv).max(now_us + iv / 2);
                if s == Stream::Observer {
                    out.extend(self.observer_values(now_us));
                } else if let Some(m) = self.render(v, s, now_us) {
                    out.push(m);
                }
            }
        }
        let modes_now = (v.mode(), v.intended_mode());
        if self.mode_reported != Some(modes_now) || now_us >= self.current_mode_due_us {
            self.mode_reported = Some(modes_now);
            self.current_mode_due_us = now_us + CURRENT_MODE_INTERVAL_US;
            out.push(self.current_mode(v));
        }
        for _ in 0..PARAMS_PER_POLL {
            let Some(i) = self.param_queue.pop_front() else {
                break;
            };
            out.extend(self.param_value(v, i));
        }
        for e in v.drain_events() {
            let sev = match e.severity {
                Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
                Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
                Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
            };
            out.push(statustext(sev, &e.text));
        }
        out
    }
}

fn default_hz(s: Stream) -> f32 {
    let d = tern_autopilot::VehicleSettings::default().stream_hz;
    (match s {
        Stream::Heartbeat => 1.0,
        Stream::SysStatus => d.sys_status,
        Stream::Attitude => d.attitude,
        Stream::AttitudeQuaternion => d.attitude_quaternion,
        Stream::AttitudeTarget => d.attitude_target,
        Stream::ServoOutput => d.servo_output,
        Stream::Observer => d.observer,
    }) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use tern_autopilot::{AutopilotConfig, EstimatorKind, VehicleSettings};
    use tern_model::Measurement;

    fn gcs() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        }
    }

    fn vehicle() -> Vehicle {
        let cfg = AutopilotConfig {
            estimator: EstimatorKind::Raw,
            ..Default::default()
        };
        let mut v = Vehicle::new(cfg, VehicleSettings::default(), 1).unwrap();
        v.step(
            0,
            Some(&Measurement {
                time_us: 0,
                euler_rad: [0.0; 3],
                rates_rad_s: Some([0.0; 3]),
            }),
        );
        v
    }

    fn cmd(command: MavCmd, p1: f32, p2: f32) -> Frame {
        Frame::Message(
            gcs(),
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p1,
                param2: p2,
                command,
                target_system: 1,
                target_component: 1,
                ..Default::default()
            }),
        )
    }

    fn cmd3(command: MavCmd, p1: f32, p2: f32, p3: f32) -> Frame {
        let Frame::Message(h, MavMessage::COMMAND_LONG(mut c)) = cmd(command, p1, p2) else {
            unreachable!()
        };
        c.param3 = p3;
        Frame::Message(h, MavMessage::COMMAND_LONG(c))
    }

    fn ack_of(out: &[MavMessage]) -> MavResult {
        out.iter()
            .find_map(|m| match m {
                MavMessage::COMMAND_ACK(a) => Some(a.result),
                _ => None,
            })
            .expect("a COMMAND_ACK")
    }

    /// MAVSDK's `offboard.stop()` asks for PX4's Hold (AUTO.LOITER: main 4, sub 3): the
    /// vehicle levels at its yaw and reports Hold in its HEARTBEAT; PX4 modes it does not
    /// fly (POSCTL, AUTO.MISSION), a fractional or out-of-range number are denied.
    #[test]
    fn px4_hold_is_accepted_and_reported_and_other_px4_modes_are_denied() {
        let mut g = GcsEndpoint::default();
        let mut v = vehicle();
        v.set_attitude_target([0.3, 0.0, 0.5]).unwrap();
        let out = g.handle(&mut v, &cmd3(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0, 3.0), 0);
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.mode(), FlightMode::Hold);
        assert_eq!(v.autopilot().reference_rad()[..2], [0.0, 0.0]);
        let MavMessage::HEARTBEAT(hb) = g.heartbeat(&v) else {
            panic!()
        };
        assert_eq!((hb.custom_mode >> 16) & 0xFF, 4);
        assert_eq!(hb.custom_mode >> 24, 3);
        assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        for (main, sub) in [
            (3.0, 0.0),
            (4.0, 4.0),
            (6.5, 0.0),
            (300.0, 0.0),
            (-6.0, 0.0),
        ] {
            let out = g.handle(
                &mut v,
                &cmd3(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, main, sub),
                0,
            );
            assert_eq!(ack_of(&out), MavResult::MAV_RESULT_DENIED, "{main}/{sub}");
        }
        assert_eq!(v.mode(), FlightMode::Hold);
        // OFFBOARD as MAVSDK and QGroundControl ask for it (sub-mode NaN or 0).
        let out = g.handle(
            &mut v,
            &cmd3(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0, f32::NAN),
            0,
        );
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.mode(), FlightMode::Offboard);
    }

    /// A station that knows neither autopilot lists the modes by name (AVAILABLE_MODES,
    /// all at once or one by index), selects one with SET_MODE and the custom_mode it was
    /// given, and sees CURRENT_MODE when the mode changes; standard modes are FAILED.
    #[test]
    fn the_standard_modes_protocol_lists_selects_and_reports_modes() {
        let mut g = GcsEndpoint::new(MavAutopilot::MAV_AUTOPILOT_GENERIC);
        let mut v = vehicle();
        let out = g.handle(&mut v, &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 435.0, 0.0), 0);
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_ACCEPTED);
        let listed: Vec<_> = out
            .iter()
            .filter_map(|m| match m {
                MavMessage::AVAILABLE_MODES(a) => Some(a.clone()),
                _ => None,
            })
            .collect();
        let names: Vec<_> = listed
            .iter()
            .map(|a| a.mode_name.to_str().unwrap().to_string())
            .collect();
        assert_eq!(names, ["Offboard", "Stabilized", "Hold"]);
        let out = g.handle(&mut v, &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 435.0, 2.0), 0);
        assert!(matches!(&out[1], MavMessage::AVAILABLE_MODES(a) if a.mode_index == 2));
        let out = g.handle(&mut v, &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 435.0, 9.0), 0);
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_DENIED);
        // Telemetry starts with CURRENT_MODE, then again only on change (or after 2 s).
        let current = |msgs: Vec<MavMessage>| {
            msgs.into_iter().find_map(|m| match m {
                MavMessage::CURRENT_MODE(c) => Some(c),
                _ => None,
            })
        };
        let c = current(g.poll(&mut v, 0)).expect("CURRENT_MODE at start");
        assert_eq!(
            modes::from_custom_mode(c.custom_mode),
            Some(FlightMode::Offboard)
        );
        assert!(current(g.poll(&mut v, 10_000)).is_none());
        let hold = listed
            .iter()
            .find(|a| a.mode_name.to_str().unwrap() == "Hold")
            .unwrap();
        let set = Frame::Message(
            gcs(),
            MavMessage::SET_MODE(SET_MODE_DATA {
                custom_mode: hold.custom_mode,
                target_system: 1,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            }),
        );
        assert!(g.handle(&mut v, &set, 20_000).is_empty());
        assert_eq!(v.mode(), FlightMode::Hold);
        let c = current(g.poll(&mut v, 30_000)).expect("CURRENT_MODE on change");
        assert_eq!(c.custom_mode, hold.custom_mode);
        assert_eq!(c.intended_custom_mode, hold.custom_mode);
        // A mode not flown: refused, counted, said.
        let bad = Frame::Message(
            gcs(),
            MavMessage::SET_MODE(SET_MODE_DATA {
                custom_mode: 3 << 16,
                target_system: 1,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            }),
        );
        let out = g.handle(&mut v, &bad, 40_000);
        assert!(matches!(&out[0], MavMessage::STATUSTEXT(_)));
        assert_eq!(g.stats().mode_rejected, 1);
        assert_eq!(v.mode(), FlightMode::Hold);
        let out = g.handle(
            &mut v,
            &cmd(MavCmd::MAV_CMD_DO_SET_STANDARD_MODE, 1.0, 0.0),
            0,
        );
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_FAILED);
    }

    /// MANUAL_CONTROL: addressed to us, each axis within ±1000 (INT16_MAX: an axis the
    /// sender lacks, read as centred); beyond travel refused and counted; outside
    /// Stabilized not used (and not a refusal: QGroundControl's joystick streams anyway).
    #[test]
    fn manual_control_is_checked_and_flies_only_stabilized() {
        let mut g = GcsEndpoint::default();
        let mut v = vehicle();
        let sticks = |target: u8, x: i16, y: i16, r: i16| {
            Frame::Message(
                gcs(),
                MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
                    x,
                    y,
                    z: 500,
                    r,
                    target,
                    ..Default::default()
                }),
            )
        };
        g.handle(&mut v, &sticks(1, 0, 1000, 0), 0);
        assert_eq!(
            (g.stats().ignored, g.stats().refused()),
            (1, 0),
            "Offboard: not used"
        );
        v.set_mode(FlightMode::Stabilized);
        g.handle(&mut v, &sticks(1, i16::MAX, 1000, i16::MAX), 0);
        v.step(4_000, None);
        let r = v.autopilot().reference_rad();
        assert!(
            (r[0].to_degrees() - 30.0).abs() < 1e-9 && r[1] == 0.0,
            "{r:?}"
        );
        g.handle(&mut v, &sticks(1, 0, 1001, 0), 0);
        g.handle(&mut v, &sticks(1, -1001, 0, 0), 0);
        assert_eq!(g.stats().manual_rejected, 2);
        g.handle(&mut v, &sticks(9, 0, 0, 0), 0);
        assert_eq!(g.stats().wrong_target, 1);
        assert_eq!(g.stats().refused(), 3);
    }

    /// One vehicle of a fleet answers to its own system id only; MAV_SYS_ID written over
    /// the link is kept for the next start, and said so.
    #[test]
    fn a_fleet_vehicle_keeps_to_its_system_id() {
        let mut g = GcsEndpoint::default().with_system_id(2);
        let mut v = vehicle();
        let arm = |target_system| {
            Frame::Message(
                gcs(),
                MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    param1: 1.0,
                    param2: 21196.0,
                    command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    target_system,
                    target_component: 1,
                    ..Default::default()
                }),
            )
        };
        assert!(
            g.handle(&mut v, &arm(1), 0).is_empty(),
            "vehicle 1's command"
        );
        assert_eq!(g.stats().wrong_target, 1);
        assert!(!v.armed());
        assert_eq!(
            ack_of(&g.handle(&mut v, &arm(2), 0)),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert!(v.armed());
        let set = Frame::Message(
            gcs(),
            MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: 5.0,
                target_system: 2,
                target_component: 1,
                param_id: CharArray::from("MAV_SYS_ID"),
                param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
            }),
        );
        let out = g.handle(&mut v, &set, 0);
        assert!(matches!(&out[0], MavMessage::PARAM_VALUE(p) if p.param_value == 5.0));
        assert!(
            matches!(&out[1], MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap().contains("next start"))
        );
        assert_eq!(g.system_id(), 2, "until the next start");
    }

    /// COMMAND_INT is answered as COMMAND_LONG is (x, y, z as param5..7): a mode change
    /// through it, a COMMAND_ACK either way, and nothing for another vehicle.
    #[test]
    fn command_int_is_a_command_too() {
        let mut g = GcsEndpoint::default();
        let mut v = vehicle();
        let c = |target_system| {
            Frame::Message(
                gcs(),
                MavMessage::COMMAND_INT(COMMAND_INT_DATA {
                    param1: 1.0,
                    param2: 7.0,
                    command: MavCmd::MAV_CMD_DO_SET_MODE,
                    target_system,
                    target_component: 1,
                    ..Default::default()
                }),
            )
        };
        let out = g.handle(&mut v, &c(1), 0);
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.mode(), FlightMode::Stabilized);
        assert!(g.handle(&mut v, &c(5), 0).is_empty());
        assert_eq!(g.stats().wrong_target, 1);
    }

    /// What QGroundControl and MAVSDK ask on connect is answered, so neither retries:
    /// HOME_POSITION (the local origin), the mission lists (empty), FTP (NAK).
    #[test]
    fn connect_time_requests_are_answered() {
        let mut g = GcsEndpoint::default();
        let mut v = vehicle();
        let out = g.handle(&mut v, &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 242.0, 0.0), 0);
        assert_eq!(ack_of(&out), MavResult::MAV_RESULT_ACCEPTED);
        assert!(matches!(&out[1], MavMessage::HOME_POSITION(p) if p.x == 0.0 && p.q[0].is_nan()));
        let list = Frame::Message(
            gcs(),
            MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
                mission_type: MavMissionType::MAV_MISSION_TYPE_FENCE,
            }),
        );
        let out = g.handle(&mut v, &list, 0);
        assert!(
            matches!(&out[0], MavMessage::MISSION_COUNT(c) if c.count == 0 && c.target_system == 255)
        );
        let mut other = list.clone();
        if let Frame::Message(_, MavMessage::MISSION_REQUEST_LIST(r)) = &mut other {
            r.target_system = 7;
        }
        assert!(g.handle(&mut v, &other, 0).is_empty(), "another vehicle's");
        let mut payload = [0u8; 251];
        payload[3] = 4; // OpenFileRO
        let ftp = Frame::Message(
            gcs(),
            MavMessage::FILE_TRANSFER_PROTOCOL(FILE_TRANSFER_PROTOCOL_DATA {
                target_network: 0,
                target_system: 1,
                target_component: 1,
                payload,
            }),
        );
        let out = g.handle(&mut v, &ftp, 0);
        assert!(matches!(&out[0], MavMessage::FILE_TRANSFER_PROTOCOL(f) if f.payload[3] == 129));
    }

    /// Every kind of refusal lands in the one counter, and SYS_STATUS and RX_REJECT
    /// report the same number.
    #[test]
    fn every_refusal_is_in_the_one_counter_both_reports_carry() {
        let mut g =
            GcsEndpoint::new(mavlink::dialects::common::MavAutopilot::MAV_AUTOPILOT_GENERIC);
        let mut v = vehicle();
        g.note_sign_rejects(2);
        g.note_malformed(3);
        g.note_plant_rejected(5);
        // A non-finite sample the core refuses.
        let out = v.step(
            4_000,
            Some(&Measurement {
                time_us: 4_000,
                euler_rad: [f64::NAN, 0.0, 0.0],
                rates_rad_s: None,
            }),
        );
        g.observe(&out);
        let mut sys = None;
        let mut rx = None;
        for k in 0..300u64 {
            for m in g.poll(&mut v, k * 10_000) {
                match m {
                    MavMessage::SYS_STATUS(s) => sys = Some(s.errors_comm),
                    MavMessage::NAMED_VALUE_FLOAT(n)
                        if n.name.to_str().unwrap_or("") == "RX_REJECT" =>
                    {
                        rx = Some(n.value)
                    }
                    _ => {}
                }
            }
            if sys.is_some() && rx.is_some() {
                break;
            }
        }
        let total = g.stats().refused();
        assert_eq!(total, 2 + 3 + 5 + 1);
        assert_eq!(sys, Some(total as u16));
        let rx = rx.expect("RX_REJECT streamed");
        assert_eq!(rx, total as f32);
    }

    fn result_of(out: &[MavMessage]) -> Option<MavResult> {
        out.iter().find_map(|m| match m {
            MavMessage::COMMAND_ACK(a) => Some(a.result),
            _ => None,
        })
    }

    #[test]
    fn every_command_gets_an_ack() {
        let mut v = vehicle();
        let mut g = GcsEndpoint::default();
        use MavCmd::*;
        let cases = [
            (
                MAV_CMD_COMPONENT_ARM_DISARM,
                1.0,
                0.0,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            (
                MAV_CMD_COMPONENT_ARM_DISARM,
                0.0,
                0.0,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            (
                MAV_CMD_DO_SET_MODE,
                1.0,
                7.0,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            (MAV_CMD_DO_SET_MODE, 1.0, 3.0, MavResult::MAV_RESULT_DENIED),
            (
                MAV_CMD_SET_MESSAGE_INTERVAL,
                30.0,
                20_000.0,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            (
                MAV_CMD_SET_MESSAGE_INTERVAL,
                9999.0,
                20_000.0,
                MavResult::MAV_RESULT_DENIED,
            ),
            (
                MAV_CMD_REQUEST_MESSAGE,
                148.0,
                0.0,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            (
                MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                1.0,
                0.0,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            (
                MAV_CMD_NAV_TAKEOFF,
                0.0,
                0.0,
                MavResult::MAV_RESULT_UNSUPPORTED,
            ),
        ];
        for (c, p1, p2, want) in cases {
            let out = g.handle(&mut v, &cmd(c, p1, p2), 0);
            assert_eq!(result_of(&out), Some(want), "{c:?} {p1} {p2}");
        }
        let i = tern_autopilot::params::param_index("SR_ATT_HZ").unwrap();
        assert_eq!(v.param(i).unwrap().1, 50.0);
    }

    #[test]
    fn param_list_streams_every_parameter_with_count_and_index() {
        let mut v = vehicle();
        let mut g = GcsEndpoint::default();
        let req = Frame::Message(
            gcs(),
            MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            }),
        );
        g.handle(&mut v, &req, 0);
        let mut seen = vec![];
        for k in 0..20 {
            for m in g.poll(&mut v, k * 1000) {
                if let MavMessage::PARAM_VALUE(p) = m {
                    assert_eq!(p.param_count as usize, v.param_count());
                    seen.push(p.param_index);
                }
            }
        }
        assert_eq!(seen, (0..v.param_count() as u16).collect::<Vec<_>>());
    }

    #[test]
    fn wrong_target_and_bad_setpoints_are_counted_not_applied() {
        let mut v = vehicle();
        let mut g = GcsEndpoint::default();
        let mut t = match crate::convert::set_attitude_target(0, [0.2, 0.0, 0.0], 1, 1) {
            MavMessage::SET_ATTITUDE_TARGET(t) => t,
            _ => unreachable!(),
        };
        g.handle(
            &mut v,
            &Frame::Message(gcs(), MavMessage::SET_ATTITUDE_TARGET(t.clone())),
            0,
        );
        let r = v.autopilot().reference_rad();
        assert!((r[0] - 0.2).abs() < 1e-6);
        t.target_system = 7;
        t.q = [1.0, 0.0, 0.0, 0.0];
        g.handle(
            &mut v,
            &Frame::Message(gcs(), MavMessage::SET_ATTITUDE_TARGET(t.clone())),
            0,
        );
        t.target_system = 1;
        t.q = [f32::NAN, 0.0, 0.0, 0.0];
        g.handle(
            &mut v,
            &Frame::Message(gcs(), MavMessage::SET_ATTITUDE_TARGET(t.clone())),
            0,
        );
        assert_eq!(v.autopilot().reference_rad(), r, "previous reference kept");
        let s = g.stats();
        assert_eq!(
            (s.setpoint_applied, s.wrong_target, s.setpoint_rejected),
            (1, 1, 1)
        );
    }

    #[test]
    fn a_reordered_setpoint_never_replaces_a_newer_one() {
        let mut v = vehicle();
        let mut g = GcsEndpoint::default();
        let sp = |t: u32, roll: f64| {
            Frame::Message(
                gcs(),
                crate::convert::set_attitude_target(t, [roll, 0.0, 0.0], 1, 1),
            )
        };
        g.handle(&mut v, &sp(30_000, 0.3), 0);
        g.handle(&mut v, &sp(29_900, -0.3), 0); // late: dropped
        assert!((v.autopilot().reference_rad()[0] - 0.3).abs() < 1e-6);
        assert_eq!(g.stats().setpoint_stale, 1);
        g.handle(&mut v, &sp(30_100, 0.1), 0);
        assert!((v.autopilot().reference_rad()[0] - 0.1).abs() < 1e-6);
        // A sender whose clock went back by more than 10 s restarted: accepted.
        g.handle(&mut v, &sp(20, -0.2), 0);
        assert!((v.autopilot().reference_rad()[0] + 0.2).abs() < 1e-6);
    }

    #[test]
    fn q_and_minus_q_command_the_same_attitude() {
        let mut a = vehicle();
        let mut b = vehicle();
        let mut g = GcsEndpoint::default();
        for (i, e) in [[0.3, -0.4, 2.9], [-1.0, 0.7, -3.0], [0.0, 1.2, 0.5]]
            .iter()
            .enumerate()
        {
            let MavMessage::SET_ATTITUDE_TARGET(mut t) =
                crate::convert::set_attitude_target(i as u32, *e, 1, 1)
            else {
                unreachable!()
            };
            g.handle(
                &mut a,
                &Frame::Message(gcs(), MavMessage::SET_ATTITUDE_TARGET(t.clone())),
                0,
            );
            t.q = t.q.map(|x| -x);
            let mut g2 = GcsEndpoint::default();
            g2.handle(
                &mut b,
                &Frame::Message(gcs(), MavMessage::SET_ATTITUDE_TARGET(t)),
                0,
            );
            let (ra, rb) = (a.autopilot().reference_rad(), b.autopilot().reference_rad());
            for k in 0..3 {
                assert!((ra[k] - rb[k]).abs() < 1e-6, "{ra:?} vs {rb:?}");
            }
            let m = tern_model::Measurement {
                time_us: 0,
                euler_rad: [0.1, 0.1, 0.1],
                rates_rad_s: Some([0.0; 3]),
            };
            a.arm(true).unwrap();
            b.arm(true).unwrap();
            let (oa, ob) = (
                a.step(4000 * (i as u64 + 1), Some(&m)),
                b.step(4000 * (i as u64 + 1), Some(&m)),
            );
            assert_eq!(oa.motor_cmd_n, ob.motor_cmd_n);
        }
    }

    #[test]
    fn heartbeat_reports_mode_arming_and_state() {
        let mut v = vehicle();
        let mut g = GcsEndpoint::default();
        let out = g.poll(&mut v, 0);
        let hb = out.iter().find_map(|m| match m {
            MavMessage::HEARTBEAT(h) => Some(h.clone()),
            _ => None,
        });
        let hb = hb.unwrap();
        assert_eq!(
            hb.custom_mode,
            modes::info(FlightMode::Offboard).custom_mode()
        );
        assert!(!hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
        assert_eq!(hb.system_status, MavState::MAV_STATE_STANDBY);
        v.arm(false).unwrap();
        let hb = match g.render(&v, Stream::Heartbeat, 0) {
            Some(MavMessage::HEARTBEAT(h)) => h,
            _ => unreachable!(),
        };
        assert!(hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
        assert_eq!(hb.system_status, MavState::MAV_STATE_ACTIVE);
    }
}
