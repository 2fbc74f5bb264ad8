//! `tern fleet`: K vehicles on one machine, each an autopilot and its plant in real time, as
//! PX4's SITL instances are: vehicle K has system id K + 1, its GCS link on 18570 + K and its
//! plant link on 14560 + K (or any free ports), every one streaming to the same ground
//! station (14550 by default), each plant with its own seed. Ready lines go to stdout once
//! every vehicle is up; Ctrl-C, SIGTERM or any daemon exiting stops them all.

use crate::orchestrate::{no_field, ready_field, spawn_ready, Daemons};
use crate::SitlError;
use std::net::SocketAddr;
use std::path::PathBuf;
use tokio::process::Child;

/// How a fleet is started.
#[derive(Debug, Clone)]
pub struct FleetOptions {
    /// Vehicles (1 to 249).
    pub count: u8,
    /// The scenario every vehicle flies.
    pub scenario: PathBuf,
    /// The first plant's seed; plant K flies `seed + K`.
    pub seed: u64,
    /// Where every autopilot streams (udpout:HOST:PORT strings, as `--gcs-peer` takes).
    pub gcs_peers: Vec<String>,
    /// Bind any free ports instead of the instance ports (tests, a busy machine).
    pub any_ports: bool,
    /// Simulated time over wall time, for every vehicle: each plant then runs in lockstep
    /// with its autopilot, paced at it (`None`: real time).
    pub speed: Option<f64>,
}

/// The daemons' time arguments: real time, or lockstep paced at a speed factor.
fn mode_args(speed: Option<f64>) -> Vec<String> {
    match speed {
        None => vec!["--mode".into(), "realtime".into()],
        Some(f) => vec![
            "--mode".into(),
            "lockstep".into(),
            "--speed".into(),
            f.to_string(),
        ],
    }
}

/// One vehicle, as started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Vehicle {
    /// Its instance number.
    pub instance: u8,
    /// Its MAVLink system id.
    pub system_id: u8,
    /// Where ground stations reach it.
    pub gcs: SocketAddr,
    /// Its plant link.
    pub plant_link: SocketAddr,
}

/// Starts the fleet, prints one line per vehicle and `fleet ready`, and runs until a
/// signal or a daemon's exit; then stops every daemon.
pub async fn run(daemons: &Daemons, o: &FleetOptions) -> Result<(), SitlError> {
    let mut children: Vec<Child> = Vec::new();
    let mut vehicles = Vec::new();
    let scenario = o.scenario.display().to_string();
    for k in 0..o.count {
        let mut ap_args: Vec<String> = vec![
            "--scenario".into(),
            scenario.clone(),
            "--instance".into(),
            k.to_string(),
        ];
        ap_args.extend(mode_args(o.speed));
        if o.any_ports {
            ap_args.extend(["--gcs".into(), "udpin:0.0.0.0:0".into()]);
            ap_args.extend(["--plant".into(), "udpin:127.0.0.1:0".into()]);
        }
        for p in &o.gcs_peers {
            ap_args.extend(["--gcs-peer".into(), p.clone()]);
        }
        let (ap, ready) = spawn_ready(&daemons.autopilot, &ap_args, "tern-autopilot").await?;
        children.push(ap);
        let plant_link = ready_field(&ready, "plant").ok_or_else(|| no_field("plant"))?;
        let gcs = ready_field(&ready, "gcs").ok_or_else(|| no_field("gcs"))?;
        let mut plant_args: Vec<String> = mode_args(o.speed);
        plant_args.extend([
            "--scenario".into(),
            scenario.clone(),
            "--forever".into(),
            "--instance".into(),
            k.to_string(),
            "--seed".into(),
            (o.seed + u64::from(k)).to_string(),
            "--autopilot".into(),
            format!("udpout:127.0.0.1:{}", plant_link.port()),
        ]);
        let (plant, _) = spawn_ready(&daemons.plant, &plant_args, "tern-plant").await?;
        children.push(plant);
        let v = Vehicle {
            instance: k,
            system_id: k + 1,
            gcs,
            plant_link,
        };
        println!(
            "vehicle {} sysid={} gcs={} plant={}",
            v.instance, v.system_id, v.gcs, v.plant_link
        );
        vehicles.push(v);
    }
    println!("fleet ready vehicles={}", vehicles.len());
    let first_exit = async {
        // Any daemon that stops (crashed, killed) ends the fleet: a half fleet is no fleet.
        let waits = children.iter_mut().map(|c| Box::pin(c.wait()));
        let (r, i, _) = futures_select_all(waits.collect()).await;
        (r, i)
    };
    let outcome = tokio::select! {
        _ = crate::shutdown_signal() => Ok(()),
        (r, i) = first_exit => Err(SitlError::Flight(format!("daemon {i} of the fleet exited: {r:?}"))),
    };
    for c in &mut children {
        let _ = c.start_kill();
    }
    for c in &mut children {
        let _ = c.wait().await;
    }
    outcome
}

/// The first of several futures to finish: its output, its index, the rest.
async fn futures_select_all<F: std::future::Future + Unpin>(
    mut futs: Vec<F>,
) -> (F::Output, usize, Vec<F>) {
    std::future::poll_fn(move |cx| {
        for i in 0..futs.len() {
            if let std::task::Poll::Ready(out) = std::pin::Pin::new(&mut futs[i]).poll(cx) {
                let mut rest = std::mem::take(&mut futs);
                rest.remove(i);
                return std::task::Poll::Ready((out, i, rest));
            }
        }
        std::task::Poll::Pending
    })
    .await
}
