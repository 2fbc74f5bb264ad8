//! The `tern-plant` daemon: a socket-and-timer pump around [`PlantNode`], which holds
//! the plant and all its protocol and timing state.

use crate::spin::SpinSocket;
use crate::{Mode, SitlError};
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use tern_node::plant::{PlantLink, PlantNode, PlantNodeOptions};
use tern_sim::Scenario;

pub use tern_node::plant::PlantReport;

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

/// With nothing due (a run that only a datagram moves on), the loop still wakes this often
/// (µs): an hour.
const IDLE_WAKE_US: u64 = 3_600_000_000;

/// Runs the plant until the scenario ends (or forever). Prints the ready line first.
pub async fn run(opts: PlantOptions) -> Result<PlantReport, SitlError> {
    let scn = &opts.scenario;
    let plant = tern_sim::plant_for(scn, opts.seed).map_err(|e| SitlError::Input(e.to_string()))?;
    let sock = SpinSocket::bind(opts.bind).map_err(SitlError::io(format!("bind {}", opts.bind)))?;
    let truth_sock = match opts.truth {
        Some(_) => Some(
            SpinSocket::bind(([127, 0, 0, 1], 0).into())
                .map_err(SitlError::io("bind the truth socket"))?,
        ),
        None => None,
    };
    println!(
        "tern-plant ready link={} truth={}",
        sock.tokio()
            .local_addr()
            .map_err(SitlError::io("plant link address"))?,
        truth_sock
            .as_ref()
            .and_then(|s| s.tokio().local_addr().ok())
            .map(|a| a.to_string())
            .unwrap_or_else(|| "-".into())
    );
    let hover = (scn.plant.hover_thrust_n() / 4.0 / scn.plant.motor.max_force_n) as f32;
    let mut node = PlantNode::new(
        plant,
        PlantNodeOptions {
            mode: opts.mode,
            autopilot: opts.autopilot,
            autopilot_sysid: opts.autopilot_sysid,
            control_period_us: scn.control_period_us(),
            steps_per_sample: scn.steps_per_sample(),
            steps: if opts.forever {
                u64::MAX
            } else {
                scn.control_steps()
            },
            speed: opts.speed,
            initial_controls: [hover; 4],
            gated: opts.gated,
            truth: opts.truth,
            answer_timeout_us: u64::try_from(opts.answer_timeout.as_micros()).unwrap_or(u64::MAX),
            max_retries: opts.max_retries,
            forever: opts.forever,
        },
    );
    let start = Instant::now();
    let now_us = || start.elapsed().as_micros() as u64;
    let mut buf = vec![0u8; crate::DATAGRAM_BYTES];
    let mut truth_buf = vec![0u8; crate::DATAGRAM_BYTES];
    let spin = if opts.mode == Mode::Lockstep {
        opts.spin
    } else {
        Duration::ZERO
    };
    let socks: Vec<&SpinSocket> = std::iter::once(&sock).chain(truth_sock.as_ref()).collect();
    loop {
        while let Some(t) = node.poll_transmit() {
            match t.link {
                PlantLink::Autopilot => {
                    let sent = sock.tokio().send_to(t.bytes, opts.autopilot).await;
                    if let (Err(e), Mode::Lockstep) = (sent, opts.mode) {
                        return Err(SitlError::io("send to the autopilot")(e));
                    }
                }
                // Awaited: a truth datagram is never dropped for a socket whose readiness
                // is not known yet.
                PlantLink::Truth => {
                    if let (Some(s), Some(to)) = (&truth_sock, opts.truth) {
                        let _ = s.tokio().send_to(t.bytes, to).await;
                    }
                }
            }
        }
        if let Some(r) = node.finished() {
            return r.clone().map_err(|e| SitlError::Flight(e.to_string()));
        }
        let due = node.poll_timeout();
        if due.is_some_and(|d| d <= now_us()) {
            node.handle_timeout(now_us());
            // A late plant catching up step by step still takes the commands that came
            // meanwhile, between its steps, as a plant running on time would.
            if opts.mode == Mode::Realtime {
                while let Ok((n, from)) = sock.tokio().try_recv_from(&mut buf) {
                    node.handle_autopilot(&buf[..n], from, now_us());
                }
            }
            continue;
        }
        // An answer or a horizon is usually microseconds away: poll a while before sleeping.
        crate::spin::wait_any(&socks, spin);
        // Capped: a deadline past what the clock can hold (a huge --answer-timeout-ms) is
        // an idle wake.
        let idle = now_us().saturating_add(IDLE_WAKE_US);
        let wake = start + Duration::from_micros(due.unwrap_or(idle).min(idle));
        let truth_recv = async {
            match &truth_sock {
                Some(s) => s.tokio().recv_from(&mut truth_buf).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            biased;
            r = sock.tokio().recv_from(&mut buf) => {
                if let Ok((n, from)) = r {
                    node.handle_autopilot(&buf[..n], from, now_us());
                }
            }
            r = truth_recv => {
                if let Ok((n, from)) = r {
                    node.handle_truth(&truth_buf[..n], from);
                }
            }
            _ = tokio::time::sleep_until(wake.into()) => {}
        }
    }
}
