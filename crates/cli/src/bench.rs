//! `tern bench`: the speed figures, measured on this machine in one session
//! (never asserted anywhere: machines are shared and noisy; compare ratios).

use crate::failure::{Failure, Outcome};
use crate::write_text;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use tern_estimate::{Observer, ParticleFilter, PfConfig};
use tern_model::{Dynamics, Measurement, VehicleParams};

/// Options of `tern bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Also run the NumPy peer (`bench/pf_numpy.py`: the same RK4 step, same N) in this
    /// session and report Tern's ratio to it.
    #[arg(long)]
    peer: bool,
    /// Python for the peer (default: `.venv/bin/python` if present, else `python3`).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Seconds per particle-filter measurement (each configuration's, in rounds taken in
    /// turn with the other's).
    #[arg(long, default_value_t = 1.0)]
    seconds: f64,
    /// Skip the SITL figures (lockstep through the daemons, real-time latency).
    #[arg(long)]
    no_sitl: bool,
    /// Scenario of the `tern sim` and SITL figures.
    #[arg(long, default_value = "sitl/scenarios/paper-1.toml")]
    scenario: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct PfFigure {
    particles: usize,
    single_thread_updates_per_s: f64,
    all_threads_updates_per_s: f64,
    /// Median over rounds of the all-thread rate over the single-thread rate measured
    /// just before it.
    all_threads_speedup: f64,
    /// Median over rounds of the summed rate of `threads` independent single-thread
    /// filters run at once, over the single-thread rate: what the machine itself allows
    /// (below `threads` where cores share their execution units or the host is busy).
    independent_speedup: f64,
    threads: usize,
    numpy_updates_per_s: Option<f64>,
}

#[derive(Serialize)]
struct Report {
    pf: Vec<PfFigure>,
    rk4_reference_updates_per_s: f64,
    rk4_fast_updates_per_s: f64,
    sim_realtime_factor: f64,
    sim_seeds_realtime_factor: f64,
    sim_seeds: u32,
    sim_particles: usize,
    lockstep: Vec<tern_bench::LockstepFigure>,
    realtime_latency: Option<tern_bench::LatencyFigure>,
    numpy: Option<String>,
}

/// A PF whose propagation is timed (one 4 ms RK4 step per call).
struct PfTimer {
    pf: ParticleFilter,
    n: usize,
}

const PF_FORCES_N: [f64; 4] = [1.3, 1.2, 1.25, 1.2];

impl PfTimer {
    fn new(n: usize, threads: usize) -> Option<Self> {
        let cfg = PfConfig {
            particles: n,
            threads,
            ..Default::default()
        };
        let mut pf = ParticleFilter::new(VehicleParams::default(), cfg, 1).ok()?;
        pf.set_threads(&tern_crew::CREW);
        let m = Measurement {
            time_us: 0,
            euler_rad: [0.1, -0.2, 0.3],
            rates_rad_s: Some([0.0; 3]),
        };
        // Two samples that agree start it (a filter not started propagates nothing).
        pf.update(&m);
        pf.update(&m);
        pf.estimate()?;
        pf.predict(PF_FORCES_N, 0.004); // warm-up (and the thread pool's start)
        Some(Self { pf, n })
    }

    /// Particle-updates per second over `seconds` (three calls at least).
    fn rate(&mut self, seconds: f64) -> f64 {
        let (mut calls, t0) = (0u64, Instant::now());
        while t0.elapsed().as_secs_f64() < seconds || calls < 3 {
            self.pf.predict(std::hint::black_box(PF_FORCES_N), 0.004);
            calls += 1;
        }
        (self.n as u64 * calls) as f64 / t0.elapsed().as_secs_f64()
    }
}

/// Rounds of the single- and all-thread measurements, taken in turn so that both see the
/// same machine (a shared machine's speed drifts by tens of per cent within seconds).
const PF_ROUNDS: usize = 5;

/// One row of the PF table: single- and all-thread rates, each the median of
/// [`PF_ROUNDS`] rounds taken in turn, the speed-up as the median of each round's ratio,
/// and the machine's own ceiling for it: as many single-thread filters as threads, each
/// on its own thread at once (their summed rate over the single-thread rate).
fn pf_figure(n: usize, threads: usize, seconds: f64) -> PfFigure {
    let timers = || -> Option<(PfTimer, PfTimer, Vec<PfTimer>)> {
        let independent: Option<Vec<PfTimer>> = (0..threads).map(|_| PfTimer::new(n, 1)).collect();
        Some((PfTimer::new(n, 1)?, PfTimer::new(n, 0)?, independent?))
    };
    let Some((mut one, mut all, mut independent)) = timers() else {
        return PfFigure {
            particles: n,
            single_thread_updates_per_s: f64::NAN,
            all_threads_updates_per_s: f64::NAN,
            all_threads_speedup: f64::NAN,
            independent_speedup: f64::NAN,
            threads,
            numpy_updates_per_s: None,
        };
    };
    let slice = seconds / PF_ROUNDS as f64;
    let rounds: Vec<[f64; 3]> = (0..PF_ROUNDS)
        .map(|_| {
            let single = one.rate(slice);
            let together = all.rate(slice);
            let at_once: f64 = std::thread::scope(|s| {
                let running: Vec<_> = independent
                    .iter_mut()
                    .map(|t| s.spawn(move || t.rate(slice)))
                    .collect();
                running.into_iter().filter_map(|r| r.join().ok()).sum()
            });
            [single, together, at_once]
        })
        .collect();
    let med = |f: &dyn Fn(&[f64; 3]) -> f64| {
        tern_bench::quantile(&mut rounds.iter().map(f).collect::<Vec<_>>(), 0.5)
    };
    PfFigure {
        particles: n,
        single_thread_updates_per_s: med(&|r| r[0]),
        all_threads_updates_per_s: med(&|r| r[1]),
        all_threads_speedup: med(&|r| r[1] / r[0]),
        independent_speedup: med(&|r| r[2] / r[0]),
        threads,
        numpy_updates_per_s: None,
    }
}

/// Particle-updates per second of the RK4 propagation of an SoA cloud of 10000 on one
/// thread: the reference step (the library's `sin_cos`, particle by particle) or the
/// vectorized one ([`Dynamics::propagate_soa`]).
fn kernel_rate(fast: bool, seconds: f64) -> f64 {
    let d = Dynamics::new(&VehicleParams::default());
    let n = 10_000;
    let mut x: [Vec<f64>; 6] = std::array::from_fn(|k| {
        (0..n)
            .map(|i| 0.1 * k as f64 - 0.2 + i as f64 * 1e-5)
            .collect()
    });
    let t = [0.01, -0.02, 0.001];
    let (mut rounds, t0) = (0u64, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds || rounds < 3 {
        let [a, b, c, e, f, g] = &mut x;
        if fast {
            d.propagate_soa([a, b, c, e, f, g], &t, 0.004, 1);
        } else {
            for i in 0..n {
                let s = d.rk4_step_array(&[a[i], b[i], c[i], e[i], f[i], g[i]], &t, 0.004);
                (a[i], b[i], c[i], e[i], f[i], g[i]) = (s[0], s[1], s[2], s[3], s[4], s[5]);
            }
        }
        rounds += 1;
    }
    std::hint::black_box(&x);
    (n as u64 * rounds) as f64 / t0.elapsed().as_secs_f64()
}

fn numpy_peer(
    python: &std::path::Path,
    sizes: &[usize],
    seconds: f64,
) -> Result<(String, Vec<f64>), String> {
    let script = PathBuf::from("bench/pf_numpy.py");
    let mut cmd = std::process::Command::new(python);
    cmd.arg(&script)
        .arg("--min-seconds")
        .arg(seconds.to_string())
        .arg("--particles");
    for n in sizes {
        cmd.arg(n.to_string());
    }
    let out = cmd
        .output()
        .map_err(|e| format!("cannot run {} {}: {e}", python.display(), script.display()))?;
    if !out.status.success() {
        return Err(format!(
            "the NumPy peer failed (is numpy installed? `pip install -r tests/requirements.txt`): {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("peer output: {e}"))?;
    let version = v["numpy"].as_str().unwrap_or("?").to_string();
    let rates = v["results"]
        .as_array()
        .ok_or("peer output: no results")?
        .iter()
        .map(|r| r["updates_per_s"].as_f64().unwrap_or(f64::NAN))
        .collect();
    Ok((version, rates))
}

/// Flights per lockstep figure (the best counts: a flight is a fraction of a second, and a
/// shared machine's slow moments only ever add).
const LOCKSTEP_TRIES: u32 = 3;

/// Runs `tern bench`.
pub fn main(a: BenchArgs) -> Outcome {
    let sizes = [100usize, 1000, 10_000, 100_000];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut pf: Vec<PfFigure> = sizes
        .iter()
        .map(|&n| pf_figure(n, threads, a.seconds))
        .collect();
    let mut numpy = None;
    if a.peer {
        let python = a.python.clone().unwrap_or_else(|| {
            let venv = PathBuf::from(".venv/bin/python");
            if venv.exists() {
                venv
            } else {
                PathBuf::from("python3")
            }
        });
        match numpy_peer(&python, &sizes, a.seconds) {
            Ok((version, rates)) => {
                for (f, r) in pf.iter_mut().zip(rates) {
                    f.numpy_updates_per_s = Some(r);
                }
                numpy = Some(version);
            }
            Err(e) => return Err(Failure::run(e)),
        }
    }
    let (rk4_reference_updates_per_s, rk4_fast_updates_per_s) =
        (kernel_rate(false, a.seconds), kernel_rate(true, a.seconds));
    let scn = match tern_sim::Scenario::load(&a.scenario) {
        Ok(s) => s,
        Err(e) => return Err(Failure::input(e)),
    };
    let t0 = Instant::now();
    if let Err(e) = tern_sim::run(&scn, scn.seed, false) {
        return Err(Failure::run(e));
    }
    let sim_realtime_factor = scn.duration_s / t0.elapsed().as_secs_f64();
    // As `tern sim --seeds N` flies: seeds in parallel on every core.
    let seeds = (2 * threads) as u32;
    let t0 = Instant::now();
    if let Err(e) = tern_sim::monte_carlo(&scn, scn.seed, seeds, &|| {}) {
        return Err(Failure::run(e));
    }
    let sim_seeds_realtime_factor = f64::from(seeds) * scn.duration_s / t0.elapsed().as_secs_f64();
    let (mut lockstep, mut realtime_latency) = (Vec::new(), None);
    if !a.no_sitl {
        let rt = tern_sitl::runtime()?;
        let daemons = tern_sitl::orchestrate::Daemons::beside_current_exe();
        rt.block_on(async {
            for n in [1000usize, 100] {
                let f =
                    tern_bench::lockstep(&daemons, &a.scenario, n, None, LOCKSTEP_TRIES).await?;
                lockstep.push(f);
            }
            // The same flight without a filter: what the exchange, the plant and the rest
            // of the vehicle cost a step.
            let raw = Some(tern_autopilot::EstimatorKind::Raw);
            lockstep
                .push(tern_bench::lockstep(&daemons, &a.scenario, 100, raw, LOCKSTEP_TRIES).await?);
            realtime_latency = Some(tern_bench::realtime_latency(&daemons, 1000).await?);
            Ok::<(), tern_sitl::SitlError>(())
        })?;
    }
    let report = Report {
        pf,
        rk4_reference_updates_per_s,
        rk4_fast_updates_per_s,
        sim_realtime_factor,
        sim_seeds_realtime_factor,
        sim_seeds: seeds,
        sim_particles: scn.autopilot.pf.particles,
        lockstep,
        realtime_latency,
        numpy,
    };
    let text = if a.json {
        serde_json::to_string(&report).unwrap_or_default() + "\n"
    } else {
        text(&report)
    };
    write_text(std::path::Path::new("-"), &text)
}

fn text(r: &Report) -> String {
    use std::fmt::Write as _;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "Particle filter, one RK4 step of 4 ms per particle (particle-updates/s):"
    );
    let _ = writeln!(
        o,
        "  {:>8} {:>12} {:>14} {:>8} {:>13} {:>12} {:>10}",
        "N", "1 thread", "all threads", "(x)", "ceiling (x)", "NumPy", "Tern/NumPy"
    );
    for f in &r.pf {
        let np = f.numpy_updates_per_s;
        let _ = writeln!(
            o,
            "  {:>8} {:>12.3e} {:>14.3e} {:>8.2} {:>13.2} {:>12} {:>10}",
            f.particles,
            f.single_thread_updates_per_s,
            f.all_threads_updates_per_s,
            f.all_threads_speedup,
            f.independent_speedup,
            np.map_or("-".into(), |v| format!("{v:.3e}")),
            np.map_or("-".into(), |v| format!(
                "{:.1}",
                f.single_thread_updates_per_s / v
            )),
        );
    }
    let _ = writeln!(
        o,
        "  ((x): all threads over one, the median of {PF_ROUNDS} rounds taken in turn; ceiling: as many \
         independent one-thread filters at once, over one alone)"
    );
    let _ = writeln!(
        o,
        "  ({} threads; NumPy {})",
        r.pf.first().map_or(1, |f| f.threads),
        r.numpy.as_deref().unwrap_or("not run: --peer")
    );
    let _ = writeln!(
        o,
        "RK4 propagation at N = 10000, one thread: reference (libm sin_cos) {:.3e}/s, vectorized {:.3e}/s ({:.2}x)",
        r.rk4_reference_updates_per_s,
        r.rk4_fast_updates_per_s,
        r.rk4_fast_updates_per_s / r.rk4_reference_updates_per_s
    );
    let _ = writeln!(
        o,
        "tern sim (N = {}): {:.1}x real time for one flight (one core); {:.1}x over {} seeds on all cores",
        r.sim_particles, r.sim_realtime_factor, r.sim_seeds_realtime_factor, r.sim_seeds
    );
    let raw = r.lockstep.iter().find(|l| l.estimator == "raw");
    for l in &r.lockstep {
        let what = match l.estimator {
            "pf" => format!("N = {}", l.particles),
            e => format!("{e} estimator, no filter"),
        };
        let _ = write!(
            o,
            "lockstep SITL over UDP ({what}): {:.1}x real time (best {:.3} s wall for {} s: {:.1} µs a step",
            l.realtime_factor, l.wall_s, l.sim_s, l.step_us
        );
        let _ = match raw {
            Some(w) if l.estimator != "raw" => {
                writeln!(o, ", of which the filter {:.1} µs)", l.step_us - w.step_us)
            }
            _ => writeln!(o, ": exchange, plant and vehicle)"),
        };
    }
    if let Some(l) = &r.realtime_latency {
        let _ = writeln!(
            o,
            "real-time ATTITUDE -> actuator on loopback ({} samples{}): to the answer's arrival at the \
             plant's socket (kernel stamp) p50 {:.0} µs, p99 {:.0} µs; in the plant's thread p50 {:.0} µs, \
             p99 {:.0} µs",
            l.samples,
            match l.unanswered {
                0 => String::new(),
                n => format!(", {n} more unanswered within 100 ms"),
            },
            l.arrival_p50_us,
            l.arrival_p99_us,
            l.p50_us,
            l.p99_us
        );
        if let (Some(w50), Some(w99)) = (l.work_p50_us, l.work_p99_us) {
            let _ = writeln!(
                o,
                "  of which the autopilot's own work, receipt to send (WORK_P50/99, its last {} samples): \
                 p50 {w50:.0} µs, p99 {w99:.0} µs",
                tern_sitl::timing::WORK_WINDOW
            );
        }
        let _ = writeln!(
            o,
            "  a datagram echoed by an idle thread, in turn with them: to its arrival p50 {:.0} µs, \
             p99 {:.0} µs; in the thread p50 {:.0} µs, p99 {:.0} µs",
            l.echo_arrival_p50_us, l.echo_arrival_p99_us, l.echo_p50_us, l.echo_p99_us
        );
    }
    o
}
