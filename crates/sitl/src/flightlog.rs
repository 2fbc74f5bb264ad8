//! Flight logs: a flown [`RunRecord`] as a MAVLink `.tlog`, and back.
//!
//! Per sensor sample the log holds what each party said at that instant: the plant's
//! ATTITUDE (the measurement, system [`PLANT_SYSID`]) and its SIM_STATE (the ground truth,
//! same sender, for scoring only), and the vehicle's ATTITUDE (its estimate) and
//! ATTITUDE_TARGET (its reference), system [`VEHICLE_SYSID`]; plus the vehicle's HEARTBEAT
//! once per second; first of all, a STATUSTEXT naming the flight ([`FlightInfo`]: scenario,
//! seed, sensor rate). pymavlink, `mavlogdump.py` and MAVExplorer read it like any other log,
//! and [`record_from_tlog`] rebuilds the samples so that `tern report` scores a log exactly
//! as `tern sim` scores a run.

use crate::SitlError;
use std::collections::BTreeMap;
use std::path::Path;
use tern_link::dialect::*;
use tern_link::tlog::{TlogEntry, TlogWriter};
use tern_link::Message;
use tern_link::{codec, convert, AUTOPILOT_COMPID, PLANT_SYSID, VEHICLE_SYSID};
use tern_model::{Measurement, State};
use tern_sim::{RunRecord, Sample, Scenario};

/// The HEARTBEAT the daemon streams while it flies a scenario: PX4's identity, OFFBOARD,
/// armed, active.
fn vehicle_heartbeat() -> MavMessage {
    tern_link::gcs::heartbeat(
        MavAutopilot::MAV_AUTOPILOT_PX4,
        tern_autopilot::FlightMode::Offboard,
        true,
        tern_autopilot::SystemState::Active,
    )
}

/// What flight a log holds: the vehicle's first STATUSTEXT in it, `tern scenario=NAME
/// seed=N sensor_hz=H` (the name cut to fit MAVLink's 50 characters).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlightInfo {
    /// The scenario's name.
    pub scenario: String,
    /// The run seed.
    pub seed: u64,
    /// The sensor rate, Hz.
    pub sensor_hz: u32,
}

impl FlightInfo {
    const PREFIX: &'static str = "tern scenario=";

    /// The STATUSTEXT text.
    fn text(&self) -> String {
        let tail = format!(" seed={} sensor_hz={}", self.seed, self.sensor_hz);
        let room = 50usize.saturating_sub(Self::PREFIX.len() + tail.len());
        let name: String = self
            .scenario
            .chars()
            .map(|c| if c.is_whitespace() { '_' } else { c })
            .take(room)
            .collect();
        format!("{}{name}{tail}", Self::PREFIX)
    }

    /// Whether this is a flight of the scenario named `name` (as far as the log's cut name
    /// tells).
    pub fn is_of(&self, name: &str) -> bool {
        let other = FlightInfo {
            scenario: name.to_string(),
            ..self.clone()
        };
        FlightInfo::parse(&other.text()).is_some_and(|o| o.scenario == self.scenario)
    }

    /// Reads a STATUSTEXT text written by `FlightInfo::text`.
    pub fn parse(text: &str) -> Option<Self> {
        let rest = text.trim_end_matches('\0').strip_prefix(Self::PREFIX)?;
        let mut parts = rest.split(' ');
        let scenario = parts.next()?.to_string();
        let seed = parts.next()?.strip_prefix("seed=")?.parse().ok()?;
        let sensor_hz = parts.next()?.strip_prefix("sensor_hz=")?.parse().ok()?;
        Some(Self {
            scenario,
            seed,
            sensor_hz,
        })
    }
}

/// Writes `rec` (a flight of `scn` with `seed`) as a `.tlog` at `path`, the flight
/// starting at `start_unix_us` (µs since the Unix epoch); returns the number of frames
/// written.
pub fn write_tlog(
    path: &Path,
    scn: &Scenario,
    seed: u64,
    rec: &RunRecord,
    start_unix_us: u64,
) -> Result<u64, SitlError> {
    let file = std::fs::File::create(path)
        .map_err(SitlError::io(format!("cannot write {}", path.display())))?;
    let mut w = TlogWriter::new(std::io::BufWriter::new(file));
    let mut seq = [0u8; 2];
    let mut next_heartbeat_s = 0.0;
    let io = |e: std::io::Error| SitlError::io(format!("cannot write {}", path.display()))(e);
    let info = FlightInfo {
        scenario: scn.name.clone(),
        seed,
        sensor_hz: scn.sensor_hz,
    };
    let header = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity: MavSeverity::MAV_SEVERITY_INFO,
        text: tern_link::CharArray::from(info.text().as_str()),
        id: 0,
        chunk_seq: 0,
    });
    w.frame(
        start_unix_us,
        &codec::encode(VEHICLE_SYSID, AUTOPILOT_COMPID, 0, &header),
    )
    .map_err(io)?;
    seq[1] = 1;
    // Every sample the plant took (the observer's first samples have no estimate yet).
    let taken: Vec<(
        f64,
        &tern_model::Measurement,
        &tern_model::State,
        Option<&tern_model::State>,
    )> = rec
        .samples
        .iter()
        .map(|s| (s.t_s, &s.measurement, &s.truth, s.estimate.as_ref()))
        .collect();
    for (t_s, measurement, truth, estimate) in taken {
        let t_us = (t_s * 1e6).round() as u64;
        let t_ms = (t_us / 1000) as u32;
        let stamp = start_unix_us + t_us;
        let mut put = |w: &mut TlogWriter<_>, sys: u8, msg: &MavMessage| {
            let k = usize::from(sys == VEHICLE_SYSID);
            let frame = codec::encode(sys, AUTOPILOT_COMPID, seq[k], msg);
            seq[k] = seq[k].wrapping_add(1);
            w.frame(stamp, &frame)
        };
        if t_s >= next_heartbeat_s {
            put(&mut w, VEHICLE_SYSID, &vehicle_heartbeat()).map_err(io)?;
            next_heartbeat_s += 1.0;
        }
        put(
            &mut w,
            PLANT_SYSID,
            &convert::attitude_from_measurement(measurement),
        )
        .map_err(io)?;
        put(&mut w, PLANT_SYSID, &convert::sim_state(truth)).map_err(io)?;
        if let Some(e) = estimate {
            put(
                &mut w,
                VEHICLE_SYSID,
                &convert::attitude(t_ms, e.euler_rad, e.rates_rad_s),
            )
            .map_err(io)?;
        }
        put(
            &mut w,
            VEHICLE_SYSID,
            &convert::attitude_target(t_ms, scn.reference_at(t_s)),
        )
        .map_err(io)?;
    }
    w.flush().map_err(io)?;
    Ok(w.frames())
}

/// What a log held, per sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogSamples {
    /// Samples with measurement, (if logged) truth and the estimate where there was one, in
    /// time order.
    pub record: RunRecord,
    /// Whether every sample had its SIM_STATE (ground truth).
    pub has_truth: bool,
    /// Messages read, by name.
    pub counts: BTreeMap<String, u64>,
    /// Plant samples, estimates and truths left out for a non-finite angle (what the
    /// autopilot itself refuses), which no figure can be made of.
    pub non_finite: u64,
    /// The flight, where the log names it (Tern's own logs; not a ground station's).
    pub flight: Option<FlightInfo>,
}

/// Rebuilds the samples of a log: each plant ATTITUDE is a measurement; the plant's
/// SIM_STATE stamped at the same instant is its truth; the vehicle's ATTITUDE with the
/// same `time_boot_ms` is the estimate after it (a `tern sitl` or `tern sim` log, which has
/// the truth: a sample without such an estimate is one the observer had not started on),
/// or else, in a log without truth, the first vehicle ATTITUDE logged within 100 ms after
/// the sample (a daemon's log, where the vehicle streams on its own clock). A sample without
/// an estimate is kept where the log has its truth (for the noise and tracking columns),
/// else left out. A ground-station recording without SIM_STATE gives samples
/// without truth (`has_truth` false; their truth is the estimate, so only
/// measurement-vs-estimate figures mean anything).
pub fn record_from_tlog(entries: &[TlogEntry]) -> LogSamples {
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut meas: Vec<(u64, Measurement)> = Vec::new();
    let mut truth: BTreeMap<u64, State> = BTreeMap::new();
    let mut est: BTreeMap<u32, State> = BTreeMap::new();
    let mut est_by_stamp: Vec<(u64, State)> = Vec::new();
    let mut non_finite = 0u64;
    let mut flight = None;
    let finite = |a: &[f64; 3]| a.iter().all(|v| v.is_finite());
    for e in entries {
        *counts
            .entry(e.message.message_name().to_string())
            .or_default() += 1;
        let sys = e.header.system_id;
        match &e.message {
            MavMessage::ATTITUDE(a) if sys == u32::from(PLANT_SYSID) => {
                let m = convert::measurement_from_attitude(a);
                if !finite(&m.euler_rad) {
                    non_finite += 1;
                    continue;
                }
                meas.push((e.time_us, m));
            }
            MavMessage::STATUSTEXT(t) if sys == u32::from(VEHICLE_SYSID) && flight.is_none() => {
                flight = t.text.to_str().ok().and_then(FlightInfo::parse);
            }
            MavMessage::SIM_STATE(s) if sys == u32::from(PLANT_SYSID) => {
                let t = convert::state_from_sim_state(s);
                if !finite(&t.euler_rad) {
                    non_finite += 1;
                    continue;
                }
                truth.insert(e.time_us, t);
            }
            MavMessage::ATTITUDE(a) if sys == u32::from(VEHICLE_SYSID) => {
                let m = convert::measurement_from_attitude(a);
                if !finite(&m.euler_rad) {
                    non_finite += 1;
                    continue;
                }
                est.insert(a.time_boot_ms, State::new(m.euler_rad, m.wire_rates()));
                est_by_stamp.push((e.time_us, State::new(m.euler_rad, m.wire_rates())));
            }
            _ => {}
        }
    }
    let mut has_truth = !meas.is_empty();
    let mut samples = Vec::with_capacity(meas.len());
    // A log written with the flight (`tern sitl`, `tern sim`: the ones with the plant's
    // SIM_STATE) stamps each estimate with its sample's time: there a sample without one is
    // a sample the observer had not started on, not one to pair with a later estimate. A
    // daemon's log (no truth; the vehicle streams on its own clock) pairs within 100 ms.
    let stamped = !truth.is_empty();
    for (stamp, m) in meas {
        let after = || {
            let i = est_by_stamp.partition_point(|(t, _)| *t < stamp);
            est_by_stamp
                .get(i)
                .filter(|(t, _)| *t - stamp <= 100_000)
                .map(|(_, s)| *s)
        };
        let exact = est.get(&((m.time_us / 1000) as u32)).copied();
        let e = if stamped { exact } else { exact.or_else(after) };
        let t = match (truth.get(&stamp), e) {
            (Some(t), _) => *t,
            // Without its truth a sample is kept for its estimate alone, which then stands
            // in for the truth; without either it says nothing.
            (None, Some(e)) => {
                has_truth = false;
                e
            }
            (None, None) => continue,
        };
        samples.push(Sample {
            t_s: m.time_us as f64 * 1e-6,
            truth: t,
            measurement: m,
            estimate: e,
            // Known from the scenario flown, where the reader is told it.
            reference_rad: [f64::NAN; 3],
        });
    }
    LogSamples {
        record: RunRecord {
            samples,
            rows: Vec::new(),
        },
        has_truth,
        counts,
        non_finite,
        flight,
    }
}

/// Now, µs since the Unix epoch (the shell's clock; 0 if the clock is before 1970).
pub fn unix_now_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// A `.tlog` of everything a daemon sends and receives, stamped with the wall clock.
pub struct DaemonLog {
    w: TlogWriter<std::io::BufWriter<std::fs::File>>,
    failed: bool,
}

impl DaemonLog {
    /// Creates (truncates) the log at `path`.
    pub fn create(path: &Path) -> Result<Self, SitlError> {
        let f = std::fs::File::create(path)
            .map_err(SitlError::io(format!("cannot write {}", path.display())))?;
        Ok(Self {
            w: TlogWriter::new(std::io::BufWriter::new(f)),
            failed: false,
        })
    }

    /// Logs the CRC-valid frames of a datagram. A write error is reported once and
    /// logging stops; flying never does.
    pub fn datagram(&mut self, bytes: &[u8]) {
        if self.failed {
            return;
        }
        if let Err(e) = self.w.datagram(unix_now_us(), bytes) {
            tracing::error!("tlog write failed, logging stops: {e}");
            self.failed = true;
        }
    }

    /// Flushes what is buffered.
    pub fn flush(&mut self) {
        if !self.failed {
            if let Err(e) = self.w.flush() {
                tracing::error!("tlog flush failed: {e}");
            }
        }
    }
}

impl Drop for DaemonLog {
    fn drop(&mut self) {
        self.flush();
    }
}

/// What a ground-station recording shows without the plant's samples: the vehicle's
/// estimate against its own reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReferenceTracking {
    /// Vehicle ATTITUDE messages used.
    pub attitudes: usize,
    /// Reference changes seen (ATTITUDE_TARGET whose attitude moved by more than 0.5°).
    pub steps: usize,
    /// RMS of estimate − active reference per axis over the log, rad (transients included).
    pub rms_rad: [f64; 3],
    /// Step figures of the first reference change, per axis with a step (angles in deg).
    pub first_step: Vec<(usize, tern_sim::stepinfo::StepInfo)>,
}

/// The estimate against the reference, from the vehicle's ATTITUDE and ATTITUDE_TARGET
/// (both as any ground station records them); `None` if either is missing.
pub fn reference_tracking(entries: &[TlogEntry]) -> Option<ReferenceTracking> {
    let vehicle = u32::from(VEHICLE_SYSID);
    let mut reference: Option<[f64; 3]> = None;
    let mut changes: Vec<(u64, [f64; 3], [f64; 3])> = Vec::new();
    let mut attitudes: Vec<(u64, [f64; 3], [f64; 3])> = Vec::new();
    for e in entries.iter().filter(|e| e.header.system_id == vehicle) {
        match &e.message {
            MavMessage::ATTITUDE_TARGET(t) => {
                let Ok(r) = tern_model::euler_from_wire_quat(t.q) else {
                    continue;
                };
                if let Some(old) = reference {
                    let moved = (0..3)
                        .any(|k| tern_model::wrap_pi(r[k] - old[k]).abs() > 0.5f64.to_radians());
                    if moved {
                        changes.push((e.time_us, old, r));
                    }
                }
                reference = Some(r);
            }
            MavMessage::ATTITUDE(a) => {
                let x = [a.roll, a.pitch, a.yaw].map(f64::from);
                if let (Some(r), true) = (reference, x.iter().all(|v| v.is_finite())) {
                    attitudes.push((e.time_us, x, r));
                }
            }
            _ => {}
        }
    }
    if attitudes.is_empty() {
        return None;
    }
    let n = attitudes.len() as f64;
    let rms_rad = std::array::from_fn(|k| {
        (attitudes
            .iter()
            .map(|(_, x, r)| tern_model::wrap_pi(x[k] - r[k]).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
    });
    let mut first_step = Vec::new();
    if let Some((t0, from, to)) = changes.first() {
        let end = changes.get(1).map(|c| c.0).unwrap_or(u64::MAX);
        for k in 0..3 {
            let samples: Vec<(f64, f64)> = attitudes
                .iter()
                .filter(|(t, _, _)| *t >= *t0 && *t < end)
                .map(|(t, x, _)| ((t - t0) as f64 * 1e-6, x[k].to_degrees()))
                .collect();
            if let Some(info) = tern_sim::stepinfo::step_info(
                &samples,
                from[k].to_degrees(),
                to[k].to_degrees(),
                0.02,
                0.5,
            ) {
                first_step.push((k, info));
            }
        }
    }
    Some(ReferenceTracking {
        attitudes: attitudes.len(),
        steps: changes.len(),
        rms_rad,
        first_step,
    })
}
