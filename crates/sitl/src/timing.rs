//! The autopilot daemon's clock and its own timings: the simulated clock it gives the node
//! (the wall clock times the speed, or a paced plant's ticks), the particle budget measured
//! at start, and the handling time of its samples it reports (`WORK_P50`, `WORK_P99`).

use std::time::{Duration, Instant};
use tern_autopilot::AutopilotConfig;
use tern_model::Measurement;

/// The share of the control period a control step's particle filter may take.
pub const PF_BUDGET_SHARE: f64 = 0.5;

/// Particles the filter is timed with at start.
const PF_PROBE_PARTICLES: usize = 1000;

/// The most particles whose predict and update fit [`PF_BUDGET_SHARE`] of the control
/// period on this machine: the filter timed at start over a few control periods (a clock
/// read is the shell's job; the core takes the bound, [`tern_autopilot::Vehicle::set_max_particles`]).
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

/// Real-time samples over which the daemon's own handling time is reported.
pub const WORK_WINDOW: usize = 512;

/// Samples between two reports of the handling time.
pub const WORK_REPORT_EVERY: usize = 25;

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
