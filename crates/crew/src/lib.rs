//! # tern-crew: the threads a particle filter's large clouds are propagated on
//!
//! `tern-estimate` is pure: it spawns no thread and reads no clock. A caller that wants a
//! large cloud propagated on more than its own thread hands the filter a
//! [`tern_estimate::Threads`]; this crate's [`CREW`] is the one the simulator and the
//! daemons hand over. It is a crew of helper threads for the propagation: persistent
//! threads that keep spinning for a while after each job, so that a filter stepped every
//! few hundred microseconds finds its helpers awake (rayon's pool instead when the caller
//! is one of its workers).
//!
//! Why not rayon alone: a job handed to rayon from outside its pool wakes a worker (and the
//! worker wakes another, and the caller is woken at the end), and rayon's workers sleep
//! within microseconds of running out of work. On a virtual machine waking a sleeping
//! vCPU costs tens of microseconds (`tern bench` prints a datagram's round trip through
//! an idle thread; on the development machines its median was 60-100 µs), about as much
//! as a 10000-particle step on two threads. Here the caller
//! works from the start, the helpers join whenever they come, and they come at once when
//! the previous job ended less than [`SPIN`] ago.
//!
//! A job is a borrowed closure that every participant calls; it must share its work out
//! itself (the filter's closure drains a queue of chunks), so a helper that comes late, or
//! never, changes nothing but the speed. [`Crew::run`] returns only when no helper is left
//! inside the closure, which is what makes lending it a borrowed closure sound.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::SeqCst};
use std::sync::{Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// How long a helper spins for the next job after one ends, before it sleeps.
pub const SPIN: Duration = Duration::from_micros(500);

/// The job slot and the helpers' rendezvous.
struct Shared {
    /// Number of the open job; 0 when none is open.
    open: AtomicU64,
    /// Address of the open job's `&(dyn Fn() + Sync)`, valid while `open` is its number.
    job: AtomicUsize,
    /// Helpers inside the open job's closure (or about to check whether it is still open).
    inside: AtomicUsize,
    /// Most helpers the open job takes.
    wanted: AtomicUsize,
    /// A helper's closure panicked.
    panicked: AtomicBool,
    /// Helpers asleep (or about to sleep) on `bell`.
    sleepers: AtomicUsize,
    bell: (Mutex<()>, Condvar),
}

/// The helpers, shared by every filter of the process; one job at a time.
pub struct Crew {
    shared: &'static Shared,
    helpers: usize,
    /// Taken by the caller of a job; a second caller meanwhile runs its job alone.
    busy: Mutex<u64>,
}

type Job<'a> = &'a (dyn Fn() + Sync);

impl Crew {
    /// The process's crew: one helper per core beyond the first (none on one core).
    pub fn global() -> &'static Crew {
        static CREW: OnceLock<Crew> = OnceLock::new();
        CREW.get_or_init(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            Crew::new(cores.saturating_sub(1))
        })
    }

    fn new(helpers: usize) -> Crew {
        let shared: &'static Shared = Box::leak(Box::new(Shared {
            open: AtomicU64::new(0),
            job: AtomicUsize::new(0),
            inside: AtomicUsize::new(0),
            wanted: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            sleepers: AtomicUsize::new(0),
            bell: (Mutex::new(()), Condvar::new()),
        }));
        let mut started = 0;
        for k in 0..helpers {
            let spawned = std::thread::Builder::new()
                .name(format!("tern-crew-{k}"))
                .spawn(move || helper(shared));
            if spawned.is_ok() {
                started += 1;
            }
        }
        Crew {
            shared,
            helpers: started,
            busy: Mutex::new(0),
        }
    }

    /// Calls `job` on this thread and on up to `helpers` helper threads at once, and
    /// returns when every call has returned. The job shares its work out itself: each
    /// call takes work until none is left. A job that finds the crew busy (another
    /// thread's job) runs on this thread alone.
    pub fn run(&self, helpers: usize, job: Job<'_>) {
        let helpers = helpers.min(self.helpers);
        let busy = match self.busy.try_lock() {
            _ if helpers == 0 => None,
            Ok(g) => Some(g),
            // A job that panicked left nothing half-done here (`Close` ran).
            Err(std::sync::TryLockError::Poisoned(p)) => Some(p.into_inner()),
            Err(std::sync::TryLockError::WouldBlock) => None,
        };
        let Some(mut number) = busy else {
            job();
            return;
        };
        *number = number.wrapping_add(1).max(1);
        let s = self.shared;
        // The address of `job` (a fat reference, kept on this stack frame).
        let slot: *const Job<'_> = &job;
        s.job.store(slot as usize, SeqCst);
        s.wanted.store(helpers, SeqCst);
        s.open.store(*number, SeqCst);
        if s.sleepers.load(SeqCst) > 0 {
            let _g = s.bell.0.lock();
            s.bell.1.notify_all();
        }
        {
            // Closed however `job` returns, unwinding included: the helpers must be out
            // of it before this frame (and what `job` borrows) goes.
            let _close = Close(s);
            job();
        }
        if s.panicked.swap(false, SeqCst) {
            panic!("a crew helper panicked in a job");
        }
    }
}

/// Closes the open job on drop and waits until no helper is inside it.
struct Close(&'static Shared);

impl Drop for Close {
    fn drop(&mut self) {
        self.0.open.store(0, SeqCst);
        // A helper that came in before the close is still inside (or checking): wait.
        // No helper enters after it (it re-reads `open` once counted in).
        let mut polls = 0u32;
        while self.0.inside.load(SeqCst) != 0 {
            // A helper descheduled mid-chunk needs a core: give this one up now and then.
            polls = polls.wrapping_add(1);
            if polls.is_multiple_of(1024) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

/// The process's threads for particle filters: [`share_out`] behind
/// [`tern_estimate::Threads`].
pub static CREW: CrewThreads = CrewThreads;

/// [`share_out`] as a filter's [`tern_estimate::Threads`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CrewThreads;

impl tern_estimate::Threads for CrewThreads {
    fn share_out(&self, helpers: usize, job: &(dyn Fn() + Sync)) {
        share_out(helpers, job);
    }
}

/// Calls `job` on this thread and on up to `helpers` more at once (`usize::MAX`: every
/// core), returning when every call has: on the [`Crew`] from an ordinary thread, on
/// rayon's pool from one of its workers (a Monte-Carlo run's seeds keep the cores busy
/// already: the pool's workers take part only when idle, and no crew thread competes
/// with them).
pub fn share_out(helpers: usize, job: Job<'_>) {
    if helpers == 0 {
        job();
    } else if rayon::current_thread_index().is_some() {
        let helpers = helpers.min(rayon::current_num_threads().saturating_sub(1));
        rayon::in_place_scope(|s| {
            for _ in 0..helpers {
                s.spawn(|_| job());
            }
            job();
        });
    } else {
        Crew::global().run(helpers, job);
    }
}

fn helper(s: &'static Shared) {
    let mut last = 0u64;
    loop {
        let number = wait_for_job(s, last);
        last = number;
        let place = s.inside.fetch_add(1, SeqCst);
        // Still open (the caller has not closed it since `open` was read), and wanted.
        if s.open.load(SeqCst) == number && place < s.wanted.load(SeqCst) {
            let slot = s.job.load(SeqCst) as *const Job<'static>;
            // SAFETY: `slot` points at the open job's reference on the stack of the
            // caller of `Crew::run`, which stored it before opening job `number` and does
            // not leave that frame (returning or unwinding: `Close`), so the reference
            // and what it borrows live, until `inside` is back to zero after closing the
            // job; this helper is counted in `inside` and has seen the job open after
            // counting itself. The `'static` only names "valid until this helper leaves".
            #[allow(unsafe_code)]
            let job: Job<'static> = unsafe { *slot };
            if std::panic::catch_unwind(std::panic::AssertUnwindSafe(job)).is_err() {
                s.panicked.store(true, SeqCst);
            }
        }
        s.inside.fetch_sub(1, SeqCst);
    }
}

/// The number of the next job after `last`: spins [`SPIN`], then sleeps on the bell.
fn wait_for_job(s: &Shared, last: u64) -> u64 {
    let fresh = |n: u64| n != 0 && n != last;
    let t0 = Instant::now();
    let mut polls = 0u32;
    loop {
        let n = s.open.load(SeqCst);
        if fresh(n) {
            return n;
        }
        std::hint::spin_loop();
        polls = polls.wrapping_add(1);
        if polls.is_multiple_of(256) && t0.elapsed() >= SPIN {
            break;
        }
    }
    let mut g = s.bell.0.lock().unwrap_or_else(|e| e.into_inner());
    s.sleepers.fetch_add(1, SeqCst);
    let n = loop {
        let n = s.open.load(SeqCst);
        if fresh(n) {
            break n;
        }
        g = s.bell.1.wait(g).unwrap_or_else(|e| e.into_inner());
    };
    s.sleepers.fetch_sub(1, SeqCst);
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use tern_estimate::{Observer, ParticleFilter, PfConfig, PARALLEL_MIN_PARTICLES};
    use tern_model::{Measurement, VehicleParams};

    #[test]
    fn threads_change_nothing_bit_for_bit() {
        let p = VehicleParams::default();
        let fly = |threads: usize| {
            let cfg = PfConfig {
                particles: PARALLEL_MIN_PARTICLES + 1500,
                threads,
                ..Default::default()
            };
            let mut pf = ParticleFilter::new(p, cfg, 9).unwrap();
            pf.set_threads(&CREW);
            let mut out = Vec::new();
            for k in 0..30u64 {
                let a = 0.01 * k as f64;
                pf.update(&Measurement {
                    time_us: k * 4000,
                    euler_rad: [a, -a, 0.5 * a],
                    rates_rad_s: Some([0.1, -0.1, 0.05]),
                });
                pf.predict([1.3, 1.2, 1.25, 1.2], 0.004);
                out.push(pf.estimate());
            }
            out
        };
        let alone = fly(1);
        // On the crew (from this thread), and on rayon's pool (as a Monte-Carlo seed).
        assert_eq!(alone, fly(0));
        assert_eq!(alone, fly(2));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        assert_eq!(alone, pool.install(|| fly(0)));
    }

    use std::sync::atomic::AtomicU32;

    #[test]
    fn every_piece_of_work_is_done_once_whoever_does_it() {
        let crew = Crew::new(3);
        for round in 0..2000u32 {
            let next = AtomicU32::new(0);
            let done: Vec<AtomicU32> = (0..64).map(|_| AtomicU32::new(0)).collect();
            let job = || loop {
                let k = next.fetch_add(1, SeqCst) as usize;
                if k >= done.len() {
                    break;
                }
                done[k].fetch_add(round + 1, SeqCst);
            };
            crew.run((round % 4) as usize, &job);
            // Every piece once, and nobody still working on this round's borrowed state.
            assert!(done.iter().all(|d| d.load(SeqCst) == round + 1));
            if round % 500 == 499 {
                // Let the helpers fall asleep: the bell must wake them.
                std::thread::sleep(SPIN * 3);
            }
        }
    }

    fn on_helper() -> bool {
        std::thread::current()
            .name()
            .is_some_and(|n| n.starts_with("tern-crew"))
    }

    /// A job whose caller's share waits (2 ms at most) for a helper to come in.
    fn wait_for_a_helper(came: &AtomicBool) {
        if on_helper() {
            came.store(true, SeqCst);
        } else {
            let t0 = Instant::now();
            while !came.load(SeqCst) && t0.elapsed() < Duration::from_millis(2) {
                std::thread::yield_now();
            }
        }
    }

    #[test]
    fn a_panicking_job_waits_for_the_helpers_and_the_crew_goes_on() {
        let crew = Crew::new(1);
        let job = || {
            if !on_helper() {
                panic!("the caller's share fails");
            }
        };
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| crew.run(1, &job)));
        assert!(r.is_err());
        assert_eq!(crew.shared.inside.load(SeqCst), 0, "a helper still inside");
        // The helper takes part in the next jobs (the busy lock's poison is ignored).
        let came = AtomicBool::new(false);
        for _ in 0..100 {
            crew.run(1, &|| wait_for_a_helper(&came));
        }
        assert!(came.load(SeqCst), "the helper left the crew");
    }

    #[test]
    fn a_helper_that_panics_makes_the_caller_panic() {
        let crew = Crew::new(1);
        let came = AtomicBool::new(false);
        let job = || {
            wait_for_a_helper(&came);
            if on_helper() {
                panic!("the helper's share fails");
            }
        };
        let caught = (0..100).any(|_| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| crew.run(1, &job))).is_err()
        });
        assert!(caught, "the helper's panic was lost");
    }

    #[test]
    fn a_second_caller_runs_alone_meanwhile() {
        let crew = Crew::new(1);
        let total = AtomicU32::new(0);
        std::thread::scope(|sc| {
            for _ in 0..2 {
                sc.spawn(|| {
                    for _ in 0..500 {
                        let mine = AtomicU32::new(0);
                        let job = || {
                            while mine.fetch_add(1, SeqCst) < 10 {
                                total.fetch_add(1, SeqCst);
                            }
                        };
                        crew.run(1, &job);
                    }
                });
            }
        });
        assert_eq!(total.load(SeqCst), 2 * 500 * 10);
    }
}
