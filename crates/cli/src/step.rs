//! `tern step`: attitude steps against any MAVLink vehicle (Tern's first).
//!
//! Connects, optionally arms, streams SET_ATTITUDE_TARGET at a fixed rate (≥ 10 Hz) with the
//! step schedule (on the vehicle's clock: its ATTITUDE stamps, from the first heard; a step's
//! setpoint goes out when it is due), records every ATTITUDE the vehicle sends at its stamp,
//! and reports per step and axis
//! the rise time, overshoot, settling time (2 % band, at least 0.5°) and steady-state error.

use crate::failure::{Failure, Outcome};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tern_link::addr::Endpoint;
use tern_link::codec::{self, Frame};
use tern_link::{convert, MavMessage, AUTOPILOT_COMPID, VEHICLE_SYSID};
use tern_link::{MavCmd, MavResult, COMMAND_LONG_DATA};
use tern_sim::stepinfo::{step_info, StepInfo};
use tern_sitl::orchestrate::GcsClient;
use tokio::net::UdpSocket;

/// Arguments of `tern step`.
#[derive(clap::Args, Debug, Clone)]
pub struct StepArgs {
    /// The vehicle: `udpout:HOST:PORT` (send to it, e.g. Tern's 127.0.0.1:18570) or
    /// `udpin:HOST:PORT` (listen where it streams, e.g. 0.0.0.0:14550).
    #[arg(long, value_parser = tern_sitl::args::endpoint, default_value = "udpout:127.0.0.1:18570")]
    pub connect: Endpoint,
    /// Arm before the first step (and disarm at the end).
    #[arg(long)]
    pub arm: bool,
    /// A step: `T:roll=DEG,pitch=DEG,yaw=DEG` (T in s from the start; omitted axes 0).
    #[arg(long = "at", value_parser = parse_at)]
    pub at: Vec<Step>,
    /// Steps from a TOML file: `[[step]]` tables with `t_s`, `roll_deg`, `pitch_deg`,
    /// `yaw_deg`.
    #[arg(long)]
    pub steps: Option<PathBuf>,
    /// Length of the run, s (default: 5 s after the last step).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Setpoint stream rate, Hz (at least 10).
    #[arg(long, default_value_t = 20.0)]
    pub rate_hz: f64,
    /// Write every ATTITUDE received (and the active setpoint) to this CSV.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Target system id.
    #[arg(long, default_value_t = VEHICLE_SYSID)]
    pub target_system: u8,
    /// The vehicle's speed factor (`tern-autopilot --speed F`): the stream rate is in the
    /// vehicle's simulated time, as the schedule and the figures always are.
    #[arg(long, value_parser = tern_sitl::args::speed, default_value_t = 1.0)]
    pub speed: f64,
}

/// One attitude step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    /// When, s from the start.
    pub t_s: f64,
    /// Roll, deg.
    #[serde(default)]
    pub roll_deg: f64,
    /// Pitch, deg.
    #[serde(default)]
    pub pitch_deg: f64,
    /// Yaw, deg.
    #[serde(default)]
    pub yaw_deg: f64,
}

impl Step {
    fn rad(&self) -> [f64; 3] {
        [self.roll_deg, self.pitch_deg, self.yaw_deg].map(f64::to_radians)
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StepFile {
    step: Vec<Step>,
}

/// Parses `T:roll=DEG,pitch=DEG,yaw=DEG`.
pub fn parse_at(s: &str) -> Result<Step, String> {
    let (t, rest) = s.split_once(':').ok_or("expected T:axis=DEG,...")?;
    let mut st = Step {
        t_s: t.trim().parse().map_err(|_| format!("bad time {t:?}"))?,
        roll_deg: 0.0,
        pitch_deg: 0.0,
        yaw_deg: 0.0,
    };
    for kv in rest.split(',').filter(|p| !p.trim().is_empty()) {
        let (k, v) = kv.split_once('=').ok_or_else(|| format!("bad {kv:?}"))?;
        let v: f64 = v.trim().parse().map_err(|_| format!("bad angle {v:?}"))?;
        match k.trim() {
            "roll" => st.roll_deg = v,
            "pitch" => st.pitch_deg = v,
            "yaw" => st.yaw_deg = v,
            other => return Err(format!("unknown axis {other:?} (roll, pitch, yaw)")),
        }
    }
    st.validate()?;
    Ok(st)
}

/// The longest schedule, s (a day, as a scenario's `duration_s`).
pub const MAX_SCHEDULE_S: f64 = 86_400.0;

/// The largest pitch a step may command, deg (inside the Euler angles' singularity at 90°;
/// the vehicle clamps further to its own gimbal guard).
pub const MAX_STEP_PITCH_DEG: f64 = 89.0;

impl Step {
    /// Checks one step: a time in `[0, MAX_SCHEDULE_S]`, roll and yaw in `[−180°, 180°]`,
    /// pitch within `±MAX_STEP_PITCH_DEG` (an angle out of range is refused, not wrapped
    /// into another one).
    pub fn validate(&self) -> Result<(), String> {
        if !(self.t_s.is_finite() && (0.0..=MAX_SCHEDULE_S).contains(&self.t_s)) {
            return Err(format!(
                "step time must be in [0, {MAX_SCHEDULE_S}] s (got {:?})",
                self.t_s
            ));
        }
        for (name, v, limit) in [
            ("roll", self.roll_deg, 180.0),
            ("pitch", self.pitch_deg, MAX_STEP_PITCH_DEG),
            ("yaw", self.yaw_deg, 180.0),
        ] {
            if !(v.is_finite() && v.abs() <= limit) {
                return Err(format!(
                    "step at {} s: {name} must be in [-{limit}, {limit}] deg (got {v:?})",
                    self.t_s
                ));
            }
        }
        Ok(())
    }
}

/// Checks a whole schedule as given (the `--at` steps, then the file's): every step valid,
/// times strictly increasing, a duration (if given) finite, positive, at most
/// [`MAX_SCHEDULE_S`] and not before the last step, and a stream rate in 10..=1000 Hz.
pub fn validate_schedule(
    steps: &[Step],
    duration_s: Option<f64>,
    rate_hz: f64,
) -> Result<(), String> {
    if steps.is_empty() {
        return Err("no steps: give --at T:roll=DEG,... or --steps FILE".into());
    }
    for s in steps {
        s.validate()?;
    }
    for w in steps.windows(2) {
        if w[1].t_s <= w[0].t_s {
            return Err(format!(
                "step times must increase: {} s after {} s",
                w[1].t_s, w[0].t_s
            ));
        }
    }
    if let Some(d) = duration_s {
        let last = steps[steps.len() - 1].t_s;
        if !(d.is_finite() && d > 0.0 && d <= MAX_SCHEDULE_S && d >= last) {
            return Err(format!(
                "--duration must be in ({last}, {MAX_SCHEDULE_S}] s, after the last step (got {d:?})"
            ));
        }
    }
    if !(rate_hz.is_finite() && (10.0..=1000.0).contains(&rate_hz)) {
        return Err(format!("--rate-hz must be in [10, 1000] (got {rate_hz:?})"));
    }
    Ok(())
}

/// The figures of one step.
#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    /// The step.
    pub step: Step,
    /// Roll, pitch, yaw figures (angles in deg); `None` for an axis that did not step.
    pub axes: [Option<StepInfo>; 3],
}

/// Figures of every step in `log` (t s, [φ, θ, ψ] rad), each over its window up to the
/// next step (or the end).
pub fn analyse(steps: &[Step], log: &[(f64, [f64; 3])], end_s: f64) -> Vec<StepReport> {
    let mut out = Vec::new();
    for (i, s) in steps.iter().enumerate() {
        let t1 = steps.get(i + 1).map_or(end_s, |n| n.t_s);
        let window: Vec<&(f64, [f64; 3])> =
            log.iter().filter(|(t, _)| *t >= s.t_s && *t < t1).collect();
        let before = log
            .iter()
            .rev()
            .find(|(t, _)| *t < s.t_s)
            .or(window.first().copied());
        let target = s.rad();
        let prev = if i == 0 {
            None
        } else {
            Some(steps[i - 1].rad())
        };
        let axes = std::array::from_fn(|a| {
            // An axis steps when its setpoint changes (the first step: from where it was).
            if prev.is_some_and(|p| (p[a] - target[a]).abs() < 1e-9) {
                return None;
            }
            let y0 = before?.1[a].to_degrees();
            if prev.is_none() && (y0 - target[a].to_degrees()).abs() < 1.0 {
                return None;
            }
            let samples: Vec<(f64, f64)> = window
                .iter()
                .map(|(t, e)| (t - s.t_s, e[a].to_degrees()))
                .collect();
            step_info(&samples, y0, target[a].to_degrees(), 0.02, 0.5)
        });
        out.push(StepReport { step: *s, axes });
    }
    out
}

async fn run(a: &StepArgs, steps: &[Step]) -> Result<(Vec<(f64, [f64; 3])>, f64), String> {
    let (sock, vehicle) = match a.connect {
        Endpoint::Out(addr) => (
            UdpSocket::bind("0.0.0.0:0")
                .await
                .map_err(|e| e.to_string())?,
            Some(addr),
        ),
        Endpoint::In(addr) => (
            UdpSocket::bind(addr).await.map_err(|e| e.to_string())?,
            None,
        ),
    };
    let vehicle = match vehicle {
        Some(v) => v,
        None => {
            // Listen for the vehicle's heartbeat to learn where it is.
            let mut buf = vec![0u8; 4096];
            let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
            loop {
                let (n, from) = tokio::time::timeout_at(deadline, sock.recv_from(&mut buf))
                    .await
                    .map_err(|_| "no vehicle heartbeat within 10 s".to_string())?
                    .map_err(|e| e.to_string())?;
                if codec::decode(&buf[..n])
                    .frames
                    .iter()
                    .any(|f| matches!(f, Frame::Message(_, MavMessage::HEARTBEAT(_))))
                {
                    break from;
                }
            }
        }
    };
    let mut gcs = GcsClient::new(sock, vehicle).await;
    gcs.wait_heartbeat(Duration::from_secs(10))
        .await
        .map_err(|e| e.to_string())?;
    let arm_cmd = |p1: f32| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: a.target_system,
            target_component: AUTOPILOT_COMPID,
            ..Default::default()
        })
    };
    let end_s = a
        .duration
        .unwrap_or_else(|| steps.last().map_or(0.0, |s| s.t_s) + 5.0);
    if a.arm {
        // The vehicle may need a first measurement before it accepts: retry for 5 s.
        let t0 = Instant::now();
        loop {
            let r = gcs
                .request(&[arm_cmd(1.0)], MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
                .await
                .map_err(|e| e.to_string())?;
            if r == MavResult::MAV_RESULT_ACCEPTED {
                break;
            }
            if t0.elapsed() > Duration::from_secs(5) {
                return Err(format!("arming refused: {r:?}"));
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    let period = Duration::from_secs_f64(1.0 / (a.rate_hz * a.speed));
    let mut tick = tokio::time::interval(period);
    let mut log = Vec::new();
    let mut buf = vec![0u8; 4096];
    let mut csv = match &a.csv {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).map_err(|e| e.to_string())?,
        )),
        None => None,
    };
    if let Some(w) = csv.as_mut() {
        writeln!(
            w,
            "t_s,roll_deg,pitch_deg,yaw_deg,sp_roll_deg,sp_pitch_deg,sp_yaw_deg"
        )
        .map_err(|e| e.to_string())?;
    }
    let active = |t: f64| {
        steps
            .iter()
            .rev()
            .find(|s| s.t_s <= t)
            .map_or([0.0; 3], |s| s.rad())
    };
    // The schedule runs on the vehicle's clock (its ATTITUDE stamps), so neither the
    // network's delay nor this process's scheduling shifts a step or a sample.
    let mut clock = VehicleClock::new(a.speed);
    let started = Instant::now();
    let mut sent: Option<[f64; 3]> = None;
    loop {
        let t = clock.schedule_s();
        if t.is_some_and(|t| t >= end_s) {
            break;
        }
        if t.is_none() && started.elapsed() > Duration::from_secs(5) {
            return Err(format!(
                "no ATTITUDE from system {} within 5 s",
                a.target_system
            ));
        }
        // The next step, in wall time: its setpoint goes out when it is due, not at the
        // next stream tick.
        let next_step = t
            .and_then(|t| steps.iter().find(|s| s.t_s > t))
            .map(|s| s.t_s);
        let due = next_step
            .and_then(|n| clock.wall_at(n))
            .unwrap_or_else(|| Instant::now() + Duration::from_secs(3600));
        let sp_due = t.is_some_and(|t| sent != Some(active(t)));
        tokio::select! {
            _ = tick.tick() => {}
            _ = tokio::time::sleep_until(due.into()) => {}
            _ = std::future::ready(()), if sp_due => {}
            r = gcs.sock.recv_from(&mut buf) => {
                let Ok((n, _)) = r else { continue };
                for f in codec::decode(&buf[..n]).frames {
                    if let Frame::Message(h, MavMessage::ATTITUDE(att)) = f {
                        if h.system_id != u32::from(a.target_system) {
                            continue;
                        }
                        let Some(t) = clock.heard(att.time_boot_ms) else { continue };
                        let e = [att.roll, att.pitch, att.yaw].map(f64::from);
                        if let Some(w) = csv.as_mut() {
                            let sp = active(t).map(f64::to_degrees);
                            let _ = writeln!(w, "{t:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
                                e[0].to_degrees(), e[1].to_degrees(), e[2].to_degrees(), sp[0], sp[1], sp[2]);
                        }
                        log.push((t, e));
                    }
                }
                continue;
            }
        }
        let sp = active(clock.schedule_s().unwrap_or(0.0));
        let stamp_ms = (clock.schedule_s().unwrap_or(0.0) * 1e3) as u32;
        gcs.send(&[convert::set_attitude_target(
            stamp_ms,
            sp,
            a.target_system,
            AUTOPILOT_COMPID,
        )])
        .await
        .map_err(|e| e.to_string())?;
        sent = clock.schedule_s().map(|_| sp);
    }
    if a.arm {
        let _ = gcs
            .request(&[arm_cmd(0.0)], MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
            .await;
    }
    if let Some(mut w) = csv {
        w.flush().map_err(|e| e.to_string())?;
    }
    Ok((log, end_s))
}

/// The vehicle's clock as its ATTITUDE stamps (`time_boot_ms`) give it: the schedule's
/// zero is the first stamp heard; between stamps it runs on at the speed factor.
struct VehicleClock {
    speed: f64,
    /// The first stamp, s.
    origin_s: Option<f64>,
    /// The latest stamp, s, and when it was heard.
    last: Option<(f64, Instant)>,
}

impl VehicleClock {
    fn new(speed: f64) -> Self {
        Self {
            speed,
            origin_s: None,
            last: None,
        }
    }

    /// A stamp heard now: its schedule time, or `None` for one before the schedule's zero
    /// or behind the latest (a reordered datagram, a vehicle that restarted).
    fn heard(&mut self, time_boot_ms: u32) -> Option<f64> {
        let s = f64::from(time_boot_ms) * 1e-3;
        let origin = *self.origin_s.get_or_insert(s);
        if s < origin || self.last.is_some_and(|(l, _)| s < l) {
            return None;
        }
        self.last = Some((s, Instant::now()));
        Some(s - origin)
    }

    /// The schedule's time now, s (`None` before the first stamp).
    fn schedule_s(&self) -> Option<f64> {
        let (last, at) = self.last?;
        Some(last + at.elapsed().as_secs_f64() * self.speed - self.origin_s?)
    }

    /// The wall-clock instant the schedule reaches `t_s`, as far as the clock can say.
    fn wall_at(&self, t_s: f64) -> Option<Instant> {
        let (last, at) = self.last?;
        let ahead_s = (t_s + self.origin_s? - last) / self.speed;
        Some(at + Duration::from_secs_f64(ahead_s.clamp(0.0, 3600.0)))
    }
}

fn fmt_opt(v: Option<f64>, unit: &str) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.3}{unit}"))
}

/// Runs `tern step`.
pub fn main(a: StepArgs) -> Outcome {
    let mut steps = a.at.clone();
    if let Some(p) = &a.steps {
        match tern_sim::files::read_text(p)
            .map_err(|e| e.to_string())
            .and_then(|t| toml::from_str::<StepFile>(&t).map_err(|e| e.to_string()))
        {
            Ok(f) => steps.extend(f.step),
            Err(e) => return Err(Failure::Input(format!("{}: {e}", p.display()))),
        }
    }
    if let Err(e) = validate_schedule(&steps, a.duration, a.rate_hz) {
        return Err(Failure::input(e));
    }
    let rt = tern_sitl::runtime()?;
    let (log, end_s) = match rt.block_on(run(&a, &steps)) {
        Ok(x) => x,
        Err(e) => return Err(Failure::run(e)),
    };
    let reports = analyse(&steps, &log, end_s);
    if a.json {
        println!(
            "{}",
            serde_json::json!({ "samples": log.len(), "steps": reports })
        );
    } else {
        println!("{} ATTITUDE samples", log.len());
        for r in &reports {
            println!(
                "step at {:.2} s to roll {:.1}°, pitch {:.1}°, yaw {:.1}°",
                r.step.t_s, r.step.roll_deg, r.step.pitch_deg, r.step.yaw_deg
            );
            for (name, ax) in ["roll", "pitch", "yaw"].iter().zip(&r.axes) {
                match ax {
                    Some(i) => println!(
                        "  {name:<6} rise {:>9}  overshoot {:>6.1} %  settling {:>9}  steady-state error {:>7.3}°",
                        fmt_opt(i.rise_time_s, " s"),
                        i.overshoot_pct,
                        fmt_opt(i.settling_time_s, " s"),
                        i.steady_state_error
                    ),
                    None => println!("  {name:<6} (no step)"),
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_specs_parse_and_bad_ones_are_refused() {
        let s = parse_at("1.5:roll=20,yaw=-10").unwrap();
        assert_eq!(
            (s.t_s, s.roll_deg, s.pitch_deg, s.yaw_deg),
            (1.5, 20.0, 0.0, -10.0)
        );
        assert!(parse_at("x:roll=1").is_err());
        assert!(parse_at("1:bank=1").is_err());
        assert!(parse_at("1:roll=nan").is_err());
        assert!(
            parse_at("1:roll=1e6").is_err(),
            "wrapped into another angle"
        );
        assert!(parse_at("1:pitch=90").is_err());
        assert!(parse_at("-1:roll=1").is_err());
        assert!(parse_at("inf:roll=1").is_err());
        assert!(parse_at("1:roll=180,pitch=-89,yaw=-180").is_ok());
    }

    #[test]
    fn schedules_are_refused_out_of_order_or_with_a_bad_duration() {
        let st = |t: f64| Step {
            t_s: t,
            roll_deg: 10.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
        };
        assert!(validate_schedule(&[st(1.0), st(2.0)], None, 20.0).is_ok());
        assert!(validate_schedule(&[st(1.0), st(2.0)], Some(2.0), 20.0).is_ok());
        assert!(validate_schedule(&[], None, 20.0).is_err());
        assert!(validate_schedule(&[st(2.0), st(1.0)], None, 20.0).is_err());
        assert!(validate_schedule(&[st(1.0), st(1.0)], None, 20.0).is_err());
        assert!(validate_schedule(&[st(f64::NAN)], None, 20.0).is_err());
        for d in [f64::NAN, 0.0, -1.0, 0.5, f64::INFINITY, 1e9] {
            assert!(validate_schedule(&[st(1.0)], Some(d), 20.0).is_err(), "{d}");
        }
        for r in [f64::NAN, 5.0, 1e6] {
            assert!(validate_schedule(&[st(1.0)], None, r).is_err(), "{r}");
        }
        let mut bad = st(1.0);
        bad.yaw_deg = f64::INFINITY;
        assert!(validate_schedule(&[bad], None, 20.0).is_err());
    }

    proptest::proptest! {
        /// Whatever the text, `--at` parses or is refused without a panic, and what is
        /// accepted is a step Tern can command as given.
        #[test]
        fn any_at_spec_is_refused_or_in_range(t in proptest::prelude::any::<f64>(),
                                               v in proptest::prelude::any::<f64>(),
                                               axis in 0usize..3,
                                               junk in "[ -~]{0,12}") {
            let name = ["roll", "pitch", "yaw"][axis];
            for spec in [format!("{t}:{name}={v}"), format!("{t}:{junk}"), junk.clone()] {
                if let Ok(st) = parse_at(&spec) {
                    proptest::prop_assert!(st.t_s.is_finite() && st.t_s >= 0.0);
                    proptest::prop_assert!(st.roll_deg.abs() <= 180.0 && st.yaw_deg.abs() <= 180.0);
                    proptest::prop_assert!(st.pitch_deg.abs() <= MAX_STEP_PITCH_DEG);
                }
            }
        }

        /// Any schedule is refused or strictly increasing, in range, with its duration
        /// after its last step.
        #[test]
        fn any_schedule_is_refused_or_sound(times in proptest::collection::vec(proptest::prelude::any::<f64>(), 0..5),
                                            d in proptest::option::of(proptest::prelude::any::<f64>()),
                                            rate in proptest::prelude::any::<f64>()) {
            let steps: Vec<Step> = times.iter().map(|&t| Step { t_s: t, roll_deg: 5.0, pitch_deg: 0.0, yaw_deg: 0.0 }).collect();
            if validate_schedule(&steps, d, rate).is_ok() {
                proptest::prop_assert!(steps.windows(2).all(|w| w[0].t_s < w[1].t_s));
                proptest::prop_assert!(d.is_none_or(|d| d >= steps[steps.len() - 1].t_s && d <= MAX_SCHEDULE_S));
                proptest::prop_assert!((10.0..=1000.0).contains(&rate));
            }
        }
    }

    #[test]
    fn analysis_finds_a_first_order_step() {
        let steps = [Step {
            t_s: 1.0,
            roll_deg: 20.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
        }];
        let log: Vec<(f64, [f64; 3])> = (0..600)
            .map(|k| {
                let t = k as f64 * 0.01;
                let r = if t < 1.0 {
                    0.0
                } else {
                    20f64.to_radians() * (1.0 - (-(t - 1.0) / 0.3).exp())
                };
                (t, [r, 0.0, 0.0])
            })
            .collect();
        let rep = analyse(&steps, &log, 6.0);
        let roll = rep[0].axes[0].unwrap();
        assert!((roll.rise_time_s.unwrap() - 0.3 * 9f64.ln()).abs() < 0.02);
        assert!(rep[0].axes[1].is_none() && rep[0].axes[2].is_none());
    }
}
