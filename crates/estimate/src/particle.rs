//! The particle filter.

use crate::{AnglePosterior, CallerOnly, Observer, ObserverHealth, Threads};
use nalgebra::{Matrix6, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use tern_model::simd::Lanes;
use tern_model::{
    require_non_negative, require_positive, torques_from_forces, wrap_pi, Dynamics, FieldError,
    Measurement, NoiseSpec, State, VehicleParams,
};

/// The observers' default spread of the body rates they start from without a gyro, rad/s
/// (about 11 °/s: a vehicle at rest or in a steady hover).
pub const DEFAULT_INITIAL_RATE_STD_RAD_S: f64 = 0.2;

/// The share of outliers the default angle likelihood allows for: a Gaussian core of the
/// nominal variance with this much probability spread uniformly over the circle, so that a
/// wild sample nobody announced moves the filter by a bounded amount.
pub const DEFAULT_OUTLIER_SHARE: f64 = 0.05;

/// The default variance of the gyro error in the PF's likelihood, (rad/s)²: far wider than
/// a good gyro's own (1e-4 in the scenarios). Between two samples the filter's model
/// predicts the rates from its own inertia and forces; a model a little wrong (inertia
/// ±20 %) misses them by much more than the gyro's error, and a likelihood as tight as the
/// gyro then starves the cloud. Measured over 20 seeds of paper-1 with a gyro: the nominal
/// figures stay within 2 % (better at 50 Hz) and a ±20 % inertia tracks within 1.3 times the
/// nominal flight, where the gyro's own variance gave 1.7-2.7 times (`docs/science.md`).
pub const DEFAULT_RATE_VARIANCE_RAD2_S2: f64 = 3e-2;

/// Largest particle count accepted (memory stays below ~60 MB).
pub const MAX_PARTICLES: usize = 1_000_000;

/// Settings of the particle filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PfConfig {
    /// Number of particles N.
    pub particles: usize,
    /// Likelihood of the angle error (measured − particle), per axis; its variance, rad²,
    /// should be the total attitude noise (internal + external: 0.03 in the paper).
    pub angle_likelihood: NoiseSpec,
    /// Variance of the gyro error in the likelihood, (rad/s)² (used on samples that carry
    /// rates; the default, [`DEFAULT_RATE_VARIANCE_RAD2_S2`], leaves room for the model's
    /// error between samples).
    pub rate_variance_rad2_s2: f64,
    /// Standard deviation of the body rates the filter starts from when a sample carries no
    /// rates, rad/s, around zero (the vehicle is near rest when the filter starts) or, on a
    /// restart in flight, around the rates estimated so far.
    pub initial_rate_std_rad_s: f64,
    /// Process noise on the angles, rad²/s (added at each update for the elapsed time).
    pub process_angle_rad2_s: f64,
    /// Process noise on the body rates, (rad/s)²/s.
    pub process_rate_rad2_s3: f64,
    /// Resample when ESS < this fraction of N.
    pub resample_threshold: f64,
    /// Liu-West shrinkage a in (0, 1]: after resampling each particle moves to
    /// `a x + (1 − a) mean + sqrt(1 − a²) L ε` (L the cloud's Cholesky factor). 1 disables
    /// the move.
    pub shrinkage: f64,
    /// Longest RK4 step of the propagation, s.
    pub max_step_s: f64,
    /// Divergence gate: an update whose largest angle innovation exceeds this many
    /// standard deviations of the angle likelihood counts as a miss (0 disables).
    pub gate_sigma: f64,
    /// Threads for the propagation of large clouds (from 1536 particles), the caller's
    /// included: 1 keeps it on the caller's thread, 0 uses every one the caller handed over
    /// ([`ParticleFilter::set_threads`]; none by default). The result is the same bit for
    /// bit either way.
    pub threads: usize,
    /// Consecutive misses of one axis that make the filter re-initialise that axis, or
    /// consecutive ESS collapses below two particles that make it re-initialise entirely,
    /// from the median of the last few samples (robust to outliers, unlike the sample at
    /// hand).
    pub gate_count: u32,
    /// On a sample that carries rates, the share of the gap between the gyro's reading and
    /// the cloud's rates by which the whole cloud moves before it is weighed, axis by axis,
    /// its angles by the rotation that share missed since the last sample (0, the default,
    /// leaves the rates to the weights alone). The weights select among the particles; they
    /// cannot move a narrow cloud that a model a little wrong has carried off the rates as
    /// one, and this does. It takes the gyro's zero for exact: a gyro whose zero is off is
    /// followed off, and its angles drift with it. Only within [`GYRO_FOLLOW_GATE_SIGMA`]
    /// standard deviations of the rate likelihood (a spike beyond it moves nothing).
    /// Measured in `docs/science.md` (*Off the ideal*).
    pub gyro_follow: f64,
}

/// The gap between a gyro reading and the cloud's rates within which the cloud follows the
/// gyro ([`PfConfig::gyro_follow`]), in standard deviations of the rate likelihood.
pub const GYRO_FOLLOW_GATE_SIGMA: f64 = 2.0;

impl Default for PfConfig {
    fn default() -> Self {
        Self {
            particles: 1000,
            angle_likelihood: NoiseSpec::Outliers {
                variance: 0.03,
                probability: DEFAULT_OUTLIER_SHARE,
                half_width: std::f64::consts::PI,
            },
            rate_variance_rad2_s2: DEFAULT_RATE_VARIANCE_RAD2_S2,
            initial_rate_std_rad_s: DEFAULT_INITIAL_RATE_STD_RAD_S,
            process_angle_rad2_s: 1e-8,
            process_rate_rad2_s3: 1e-6,
            resample_threshold: 0.5,
            shrinkage: 0.5,
            max_step_s: 0.005,
            gate_sigma: 4.0,
            threads: 0,
            gate_count: 6,
            gyro_follow: 0.0,
        }
    }
}

impl PfConfig {
    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.particles == 0 || self.particles > MAX_PARTICLES {
            return Err(FieldError::new(
                "particles",
                format!("must be in 1..={MAX_PARTICLES} (got {})", self.particles),
            ));
        }
        self.angle_likelihood
            .validate()
            .map_err(|e| e.within("angle_likelihood"))?;
        require_positive(
            "angle_likelihood.variance",
            self.angle_likelihood.variance(),
        )?;
        require_positive("rate_variance_rad2_s2", self.rate_variance_rad2_s2)?;
        require_positive("initial_rate_std_rad_s", self.initial_rate_std_rad_s)?;
        require_non_negative("process_angle_rad2_s", self.process_angle_rad2_s)?;
        require_non_negative("process_rate_rad2_s3", self.process_rate_rad2_s3)?;
        if !(self.resample_threshold > 0.0 && self.resample_threshold <= 1.0) {
            return Err(FieldError::new(
                "resample_threshold",
                format!("must be in (0, 1] (got {:?})", self.resample_threshold),
            ));
        }
        if !(self.shrinkage > 0.0 && self.shrinkage <= 1.0) {
            return Err(FieldError::new(
                "shrinkage",
                format!("must be in (0, 1] (got {:?})", self.shrinkage),
            ));
        }
        tern_model::require_step("max_step_s", self.max_step_s)?;
        require_non_negative("gate_sigma", self.gate_sigma)?;
        if self.gate_count == 0 {
            return Err(FieldError::new("gate_count", "must be >= 1"));
        }
        if !(0.0..=1.0).contains(&self.gyro_follow) {
            return Err(FieldError::new(
                "gyro_follow",
                format!("must be in [0, 1] (got {:?})", self.gyro_follow),
            ));
        }

        Ok(())
    }
}

/// A particle filter over `[φ, θ, ψ, P, Q, R]`, stored as structure of arrays.
#[derive(Debug, Clone)]
pub struct ParticleFilter {
    cfg: PfConfig,
    model: VehicleParams,
    dynamics: Dynamics,
    rng: ChaCha8Rng,
    /// Particle components, `x[k][i]` is component k of particle i.
    x: [Vec<f64>; 6],
    /// Scratch copy used by resampling.
    scratch: [Vec<f64>; 6],
    /// Per-chunk partial sums of the weighted mean (allocated once).
    partials: Vec<[f64; 6]>,
    /// Log weights (normalised so that the largest is 0 after each update).
    log_w: Vec<f64>,
    /// Normalised weights of the last update.
    w: Vec<f64>,
    initialized: bool,
    /// Time propagated since the last update, s (sets the process noise).
    since_update_s: f64,
    /// The last update called for resampling, not done yet ([`ParticleFilter::settle`]).
    resample_due: bool,
    /// Standard normal draws for the next update's process noise, per component (drawn
    /// ahead, off the measurement's path; only components with a process variance).
    unit_noise: [Vec<f64>; 6],
    /// `unit_noise` holds draws not used yet.
    noise_ready: bool,
    estimate: State,
    health: ObserverHealth,
    /// Consecutive ESS collapses.
    misses: u32,
    /// Consecutive gated updates per angle axis.
    axis_misses: [u32; 3],
    /// Consecutive updates per axis whose measured rate is outside the gate the same way
    /// (negative for a gyro below the estimate).
    rate_misses: [i32; 3],
    /// A restart of rates from the gyro ([`RATE_GATE_COUNT`]) that the gyro samples after it
    /// are to judge: the cloud's mean (roll, pitch, yaw rad; p, q, r rad/s) as it would have
    /// been without the restart, propagated alongside the cloud with its torques. Where a
    /// sample reads the rates nearer it than the cloud's, the cloud moves back by the
    /// difference, its spread (grown by the restart) kept.
    pending_restart: Option<crate::PendingRestart<[f64; 6]>>,
    /// The time of the last sample taken, µs, and the spacing of the last two, s.
    last_sample: Option<(u64, f64)>,
    /// The last [`RECENT`] measured angles per axis, newest at `recent_at`.
    recent: [[f64; RECENT]; 3],
    recent_len: usize,
    recent_at: usize,
    /// Recent innovations, for leaving a wrong mode ([`crate::relock`]).
    innovations: crate::relock::Innovations,
    /// The samples seen before the start.
    start: crate::start::Start,
    /// Torque beyond the motors' to propagate with, N·m ([`Observer::set_extra_torque_nm`]).
    extra_torque_nm: [f64; 3],
    /// The vehicle's inertia as a share of the model's, per axis, that `dynamics` is of
    /// ([`Observer::set_inertia_share`]).
    inertia_share: [f64; 3],
    /// Where the propagation of large clouds may run ([`ParticleFilter::set_threads`]).
    threads: &'static dyn Threads,
}

impl std::fmt::Debug for dyn Threads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Threads")
    }
}

/// Consecutive updates whose measured rate is outside the gate ([`PfConfig::gate_sigma`]
/// standard deviations of the gyro likelihood) that restart that axis's rates from the gyro.
/// Two: a gyro's own error never leaves the gate (it is a small part of the likelihood's
/// width), so a miss is the model's or a spike's; measured over 40 seeds of the
/// off-the-ideal scenarios with a gyro it changes only the flight with every model error at
/// once, and the fewest misses did best there. Two or three spikes the same way are told
/// from a turn by the samples after them ([`crate::PendingRestart`]).
const RATE_GATE_COUNT: i32 = 2;

/// Angle samples per axis kept for a robust re-initialisation.
const RECENT: usize = 9;

/// Roll and yaw on the circle, pitch and the rates on the line: component `k` of a state
/// (roll, pitch, yaw rad; p, q, r rad/s) moved to `v`.
fn wrapped(k: usize, v: f64) -> f64 {
    if k == 0 || k == 2 {
        wrap_pi(v)
    } else {
        v
    }
}

impl ParticleFilter {
    /// A filter using the model `model` (its own copy: it may differ from the plant's),
    /// seeded with `seed`.
    pub fn new(model: VehicleParams, cfg: PfConfig, seed: u64) -> Result<Self, FieldError> {
        cfg.validate()?;
        model.validate().map_err(|e| e.within("model"))?;
        let n = cfg.particles;
        Ok(Self {
            cfg,
            model,
            dynamics: Dynamics::new(&model),
            rng: ChaCha8Rng::seed_from_u64(seed),
            x: std::array::from_fn(|_| vec![0.0; n]),
            scratch: std::array::from_fn(|_| vec![0.0; n]),
            partials: vec![[0.0; 6]; n.div_ceil(PARALLEL_CHUNK)],
            log_w: vec![0.0; n],
            w: vec![1.0 / n as f64; n],
            initialized: false,
            since_update_s: 0.0,
            resample_due: false,
            unit_noise: std::array::from_fn(|_| vec![0.0; n]),
            noise_ready: false,
            estimate: State::default(),
            health: ObserverHealth {
                ess_fraction: 1.0,
                ..Default::default()
            },
            misses: 0,
            axis_misses: [0; 3],
            rate_misses: [0; 3],
            pending_restart: None,
            last_sample: None,
            recent: [[0.0; RECENT]; 3],
            recent_len: 0,
            recent_at: 0,
            innovations: crate::relock::Innovations::default(),
            start: crate::start::Start::default(),
            extra_torque_nm: [0.0; 3],
            inertia_share: [1.0; 3],
            threads: &CallerOnly,
        })
    }

    /// Hands over the threads the propagation of large clouds (from
    /// [`PARALLEL_MIN_PARTICLES`]) may also run on, as many as [`PfConfig::threads`] asks for;
    /// the result is the same bit for bit on any.
    pub fn set_threads(&mut self, threads: &'static dyn Threads) {
        self.threads = threads;
    }

    /// Remembers the angles of `m` for a robust re-initialisation.
    fn remember(&mut self, m: &Measurement) {
        self.recent_at = (self.recent_at + 1) % RECENT;
        for k in 0..3 {
            self.recent[k][self.recent_at] = m.euler_rad[k];
        }
        self.recent_len = (self.recent_len + 1).min(RECENT);
    }

    /// Moves angle `k` of every particle by `offset_rad` (the cloud's shape, its rates and
    /// weights kept).
    fn shift_axis(&mut self, k: usize, offset_rad: f64) {
        for a in &mut self.x[k] {
            *a = if k == 1 {
                *a + offset_rad
            } else {
                wrap_pi(*a + offset_rad)
            };
        }
        self.axis_misses[k] = 0;
        self.health.relocks += 1;
    }

    /// Moves the cloud toward the gyro's reading `r` (rad/s) by [`PfConfig::gyro_follow`]
    /// of the gap, on the axes not `restarted` from it at this sample and within
    /// [`GYRO_FOLLOW_GATE_SIGMA`], and its angles by the rotation that part of the gap
    /// missed since the last sample (half of it times the sample period: it grew from
    /// nothing).
    fn follow_gyro(&mut self, r: [f64; 3], restarted: [bool; 3]) {
        let gate = GYRO_FOLLOW_GATE_SIGMA * self.cfg.rate_variance_rad2_s2.sqrt();
        let rates = self.estimate.rates_rad_s;
        let shift: [f64; 3] = std::array::from_fn(|k| {
            let gap = r[k] - rates[k];
            if restarted[k] || !gap.is_finite() || gap.abs() > gate {
                0.0
            } else {
                self.cfg.gyro_follow * gap
            }
        });
        if shift == [0.0; 3] {
            return;
        }
        let period_s = self.last_sample.map_or(0.0, |(_, p)| p);
        let [phi, theta, _] = self.estimate.euler_rad;
        let turned =
            crate::missed_rotation_rad(phi, theta, shift.map(|v| v * period_s)).unwrap_or([0.0; 3]);
        self.shift_cloud([
            turned[0], turned[1], turned[2], shift[0], shift[1], shift[2],
        ]);
    }

    /// Moves every particle by `d` (roll, pitch, yaw rad; p, q, r rad/s), the cloud's shape
    /// and weights kept, and refreshes the estimate.
    fn shift_cloud(&mut self, d: [f64; 6]) {
        for (k, (column, dk)) in self.x.iter_mut().zip(d).enumerate() {
            for v in column.iter_mut() {
                *v = wrapped(k, *v + dk);
            }
        }
        self.refresh_estimate();
    }

    /// The medoid of the recent samples of angle `k`: robust to a minority of outliers,
    /// and on the circle for roll and yaw.
    fn recent_median(&self, k: usize) -> f64 {
        tern_model::angle_medoid(self.recent_samples(k), k != 1)
    }

    /// The recent samples of angle `k`, newest first (at least one slot).
    fn recent_samples(&self, k: usize) -> impl Iterator<Item = f64> + Clone + '_ {
        // The ring holds the newest `recent_len` entries ending at `recent_at`.
        let at = self.recent_at;
        (0..self.recent_len.max(1)).map(move |j| self.recent[k][(at + RECENT - j) % RECENT])
    }

    /// Restarts angle `k` (and its body rate) of every particle: the angle drawn by
    /// `draw_angle`, the rate around the measured one (without one: the rate estimated so
    /// far, zero at the start, spread by [`PfConfig::initial_rate_std_rad_s`]).
    fn reinit_axis_with(
        &mut self,
        k: usize,
        mut draw_angle: impl FnMut(&mut ChaCha8Rng) -> f64,
        m: &Measurement,
    ) {
        let (rate, sr) = match m.rates_rad_s {
            Some(r) => (r[k], self.cfg.rate_variance_rad2_s2.sqrt()),
            None => (
                if self.initialized {
                    self.estimate.rates_rad_s[k]
                } else {
                    0.0
                },
                self.cfg.initial_rate_std_rad_s,
            ),
        };
        for i in 0..self.cfg.particles {
            let a = draw_angle(&mut self.rng);
            self.x[k][i] = if k == 1 { a } else { wrap_pi(a) };
            self.x[3 + k][i] = rate + sr * self.normal();
        }
        self.innovations.forget(k);
    }

    /// Restarts angle `k` around `c`, the angles drawn from the angle likelihood itself
    /// (the posterior of one sample at `c` under a flat prior).
    fn reinit_axis_at(&mut self, k: usize, c: f64, m: &Measurement) {
        let lik = self.cfg.angle_likelihood;
        self.reinit_axis_with(k, |rng| c + lik.sample(rng), m);
    }

    /// The configuration in use.
    pub fn config(&self) -> &PfConfig {
        &self.cfg
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.cfg.particles
    }

    /// Always false: a filter has at least one particle.
    pub fn is_empty(&self) -> bool {
        false
    }

    fn normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    /// Starts again around the medoid of the recent samples (a restart in flight).
    fn initialize(&mut self, m: &Measurement) {
        let centres = std::array::from_fn(|k| self.recent_median(k));
        self.initialize_at(centres, m);
    }

    /// Starts around the angles `centres` (the rates from `m`, or from what is known).
    fn initialize_at(&mut self, centres: [f64; 3], m: &Measurement) {
        for k in 0..3 {
            self.reinit_axis_at(k, centres[k], m);
        }
        self.finish_start(centres, m);
    }

    /// Starts from a start's posteriors of the angles (every sample seen already in them).
    fn initialize_from(&mut self, posteriors: &[AnglePosterior; 3], m: &Measurement) {
        let n = self.cfg.particles;
        // The posterior away from an angle's mode keeps its share of the cloud: a start on
        // two outliers that happened to agree then still holds the true sample's mode, and
        // the next true samples move the weight there. Each axis takes its own particles
        // for it, from the end of the cloud (their other angles stay near their modes; the
        // draws near the mode are independent, so which ones give way does not matter).
        let mut taken = 0;
        for (k, p) in posteriors.iter().enumerate() {
            self.reinit_axis_with(k, |rng| p.draw(rng), m);
            let away = p.elsewhere_quantiles(n - taken);
            for (j, a) in away.iter().enumerate() {
                self.x[k][n - 1 - taken - j] = if k == 1 { *a } else { wrap_pi(*a) };
            }
            taken += away.len();
        }
        self.finish_start(posteriors.each_ref().map(AnglePosterior::mean), m);
    }

    /// The bookkeeping of a start with the particles drawn: equal weights, the estimate the
    /// cloud's mean (around `centres`).
    fn finish_start(&mut self, centres: [f64; 3], m: &Measurement) {
        let rates_so_far = if self.initialized {
            self.estimate.rates_rad_s
        } else {
            [0.0; 3]
        };
        self.axis_misses = [0; 3];
        self.rate_misses = [0; 3];
        self.pending_restart = None;
        self.misses = 0;
        let n = self.cfg.particles as f64;
        self.log_w.fill(0.0);
        self.w.fill(1.0 / n);
        self.initialized = true;
        self.since_update_s = 0.0;
        self.resample_due = false;
        let mut start = m.as_state_or(rates_so_far);
        start.euler_rad = centres.map(wrap_pi);
        start.euler_rad[1] = centres[1];
        self.estimate = start;
        self.refresh_estimate();
    }

    /// Weighted mean; roll and yaw on the circle (around the previous estimate, which is
    /// exact for clouds narrower than ±π and needs no trigonometry). Summed in fixed
    /// chunks whose partial sums are added in order, so the result is the same bits on one
    /// thread or many; large clouds are summed in parallel.
    fn refresh_estimate(&mut self) {
        self.chunk_pass(&[0.0; 3], 0.0, 0);
    }

    /// Propagates every particle `steps` RK4 steps of `h` with `torque` (none for
    /// `steps = 0`) and refreshes the weighted mean, in one pass per chunk while it is in
    /// cache: chunks in parallel for large clouds, each compiled for AVX2 where the CPU has
    /// it ([`tern_model::simd`]). Same bits on any thread count.
    fn chunk_pass(&mut self, torque: &[f64; 3], h: f64, steps: usize) {
        let dynamics = self.dynamics;
        let (c0, c2) = (self.estimate.euler_rad[0], self.estimate.euler_rad[2]);
        let work = |x: [&mut [f64]; 6], w: &[f64]| -> [f64; 6] {
            tern_model::simd::dispatch(ChunkStep {
                d: &dynamics,
                x,
                w,
                torque,
                h,
                steps,
                c0,
                c2,
            })
        };
        let threads = self.threads;
        let [x0, x1, x2, x3, x4, x5] = &mut self.x;
        let ch = PARALLEL_CHUNK;
        let mut chunks = self
            .partials
            .iter_mut()
            .zip(x0.chunks_mut(ch))
            .zip(x1.chunks_mut(ch))
            .zip(x2.chunks_mut(ch))
            .zip(x3.chunks_mut(ch))
            .zip(x4.chunks_mut(ch))
            .zip(x5.chunks_mut(ch))
            .zip(self.w.chunks(ch))
            .map(|(((((((p, a), b), c), d), e), f), w)| (p, [a, b, c, d, e, f], w));
        let helpers = match self.cfg.threads {
            _ if self.cfg.particles < PARALLEL_MIN_PARTICLES => 0,
            0 => usize::MAX, // every core
            t => t - 1,
        };
        if helpers == 0 {
            chunks.for_each(|(p, x, w)| *p = work(x, w));
        } else {
            // Whoever runs this takes the next chunk until none is left (the lock is held
            // only to take one).
            let queue = std::sync::Mutex::new(&mut chunks);
            let drain = || {
                while let Some((p, x, w)) = queue.lock().ok().and_then(|mut q| q.next()) {
                    *p = work(x, w);
                }
            };
            threads.share_out(helpers, &drain);
        }
        self.finish_estimate(c0, c2);
    }

    /// The estimate from the chunks' partial sums, added in order.
    fn finish_estimate(&mut self, c0: f64, c2: f64) {
        let mut acc = [0.0; 6];
        for p in &self.partials {
            for k in 0..6 {
                acc[k] += p[k];
            }
        }
        let est = State::new(
            [wrap_pi(c0 + acc[0]), acc[1], wrap_pi(c2 + acc[2])],
            [acc[3], acc[4], acc[5]],
        );
        if est.is_finite() {
            self.estimate = est;
        }
    }

    /// Draws the next update's standard normals, unless drawn already.
    fn draw_process_noise(&mut self) {
        if std::mem::replace(&mut self.noise_ready, true) {
            return;
        }
        for k in 0..6 {
            let variance = if k < 3 {
                self.cfg.process_angle_rad2_s
            } else {
                self.cfg.process_rate_rad2_s3
            };
            if variance > 0.0 {
                for z in &mut self.unit_noise[k] {
                    *z = StandardNormal.sample(&mut self.rng);
                }
            }
        }
    }

    /// The process noise of the time propagated since the last update, from the draws
    /// made ahead.
    fn add_process_noise(&mut self) {
        let t = self.since_update_s;
        self.since_update_s = 0.0;
        let sa = (self.cfg.process_angle_rad2_s * t).sqrt();
        let sr = (self.cfg.process_rate_rad2_s3 * t).sqrt();
        if sa == 0.0 && sr == 0.0 {
            return;
        }
        self.draw_process_noise();
        self.noise_ready = false;
        for k in 0..6 {
            let s = if k < 3 { sa } else { sr };
            if s != 0.0 {
                for (x, z) in self.x[k].iter_mut().zip(&self.unit_noise[k]) {
                    *x += s * *z;
                }
            }
        }
    }

    /// The resampling (and Liu-West move) the last update called for, if not done yet,
    /// then the next update's process-noise draws. An update only marks resampling due,
    /// so the path from a measurement to the estimate (and on to the actuator output)
    /// carries the weighting alone; the next predict or update settles it first. The
    /// estimate in between is the weighted mean before resampling, which resampling would
    /// only add Monte-Carlo noise to.
    fn settle(&mut self) {
        if std::mem::take(&mut self.resample_due) {
            self.resample();
            self.kernel_move();
            self.refresh_estimate();
        }
        self.draw_process_noise();
    }

    /// Systematic resampling: one uniform offset, N evenly spaced pointers.
    fn resample(&mut self) {
        let n = self.cfg.particles;
        let step = 1.0 / n as f64;
        let mut u = self.rng.random::<f64>() * step;
        let mut j = 0usize;
        let mut cum = self.w[0];
        for i in 0..n {
            // The guard on j keeps rounding in the cumulative sum from running past N.
            while u > cum && j + 1 < n {
                j += 1;
                cum += self.w[j];
            }
            for k in 0..6 {
                self.scratch[k][i] = self.x[k][j];
            }
            u += step;
        }
        std::mem::swap(&mut self.x, &mut self.scratch);
        self.log_w.fill(0.0);
        self.w.fill(step);
        self.health.resamples += 1;
    }

    /// Liu-West move: keeps the cloud's mean and covariance, restores diversity.
    fn kernel_move(&mut self) {
        let a = self.cfg.shrinkage;
        if a >= 1.0 {
            return;
        }
        let n = self.cfg.particles;
        self.refresh_estimate();
        let c = self.estimate.to_array();
        let dev = |x: &[Vec<f64>; 6], k: usize, i: usize| {
            let d = x[k][i] - c[k];
            if k == 0 || k == 2 {
                wrap_pi(d)
            } else {
                d
            }
        };
        let [x0, x1, x2, x3, x4, x5] = &self.x;
        let sums = tern_model::simd::dispatch(CloudCov {
            x: [x0, x1, x2, x3, x4, x5],
            centre: c,
        });
        let mut cov = Matrix6::<f64>::from_fn(|r, k| sums[r.min(k)][r.max(k)]);
        cov /= n as f64;
        for k in 0..6 {
            cov[(k, k)] += 1e-14;
        }
        let Some(chol) = cov.cholesky() else {
            return;
        };
        let l = chol.l();
        let h = (1.0 - a * a).sqrt();
        for i in 0..n {
            let e = Vector6::from_fn(|_, _| StandardNormal.sample(&mut self.rng));
            let jitter = l * e;
            for k in 0..6 {
                let v = c[k] + a * dev(&self.x, k, i) + h * jitter[k];
                self.x[k][i] = if k == 0 || k == 2 { wrap_pi(v) } else { v };
            }
        }
    }
}

/// `Σ d dᵀ` over a cloud, `d` its deviation from `centre` (roll and yaw wrapped to ±π
/// without branches): the upper triangle, four particles at a time (compiled for AVX2 where
/// the CPU has it).
struct CloudCov<'a> {
    x: [&'a [f64]; 6],
    centre: [f64; 6],
}

impl tern_model::simd::Kernel for CloudCov<'_> {
    type Output = [[f64; 6]; 6];
    #[inline(always)]
    fn run(self) -> [[f64; 6]; 6] {
        let n = self.x.iter().map(|s| s.len()).min().unwrap_or(0);
        let mut acc = [[Lanes::<4>::splat(0.0); 6]; 6];
        let vectors = n - n % 4;
        for i in (0..vectors).step_by(4) {
            // `black_box`: one vector per component already; no vectorizing across.
            add_outer(&mut acc, self.x, self.centre, std::hint::black_box(i));
        }
        let mut tail = [[Lanes::<1>::splat(0.0); 6]; 6];
        for i in vectors..n {
            add_outer(&mut tail, self.x, self.centre, i);
        }
        std::array::from_fn(|r| std::array::from_fn(|k| lane_total(acc[r][k], tail[r][k])))
    }
}

/// New log weights of particles `i..i + L`, given their current ones: what one likelihood
/// adds to a measurement update.
trait Weigh {
    /// Particles it can weigh (the shortest of its component slices).
    fn len(&self) -> usize;
    /// The new log weights of particles `i..i + L`, from `log_w`'s current ones.
    fn lanes<const L: usize>(&self, log_w: &[f64], i: usize) -> Lanes<L>;
}

/// Runs a [`Weigh`] over every particle, four at a time, writing the new log weights into
/// `log_w`; returns the largest (NaN ones ignored). Compiled for AVX2 where the CPU has it.
struct Weights<'a, W> {
    weigh: W,
    log_w: &'a mut [f64],
}

impl<W: Weigh> tern_model::simd::Kernel for Weights<'_, W> {
    type Output = f64;
    #[inline(always)]
    fn run(self) -> f64 {
        let n = self.weigh.len().min(self.log_w.len());
        let vectors = n - n % 4;
        let mut best = Lanes::<4>::splat(f64::NEG_INFINITY);
        for i in (0..vectors).step_by(4) {
            // `black_box`: one vector per component already; no vectorizing across.
            let l = self.weigh.lanes::<4>(self.log_w, std::hint::black_box(i));
            l.store(self.log_w, i);
            best = l.max(best);
        }
        let mut max = best
            .0
            .into_iter()
            .fold(f64::NEG_INFINITY, |a, b| if b > a { b } else { a });
        for i in vectors..n {
            let l = self.weigh.lanes::<1>(self.log_w, i);
            l.store(self.log_w, i);
            if l.0[0] > max {
                max = l.0[0];
            }
        }
        max
    }
}

/// The Gaussian log-likelihood of a measurement `m` (`[φ, θ, ψ, P, Q, R]`), `inv_2v` being
/// `1/(2σ²)` of the angles and of the rates.
struct GaussianWeights<'a> {
    x: [&'a [f64]; 6],
    m: [f64; 6],
    inv_2v: [f64; 2],
}

impl Weigh for GaussianWeights<'_> {
    #[inline(always)]
    fn len(&self) -> usize {
        self.x.iter().map(|s| s.len()).fold(usize::MAX, usize::min)
    }

    #[inline(always)]
    fn lanes<const L: usize>(&self, log_w: &[f64], i: usize) -> Lanes<L> {
        let mut l = Lanes::<L>::load(log_w, i);
        for k in 0..6 {
            let d = Lanes::splat(self.m[k]) - Lanes::load(self.x[k], i);
            let (e, s) = if k < 3 {
                (wrap_lanes(d), self.inv_2v[0])
            } else {
                (d, self.inv_2v[1])
            };
            l = (e * Lanes::splat(-s)).mul_add(e, l);
        }
        l
    }
}

/// The outlier mixture's log-likelihood, `ln((1 − p) N(e; 0, v) + p / (2 w))`, as
/// [`NoiseSpec::observer_log_likelihood`] has it: for every error where `p > 0`, else
/// `ln((1 − p) N(e; 0, v))` beyond `w`.
#[derive(Debug, Clone, Copy)]
struct Mixture {
    /// `(1 − p) / sqrt(2π v)`, floored away from zero.
    core: f64,
    /// `ln core`.
    ln_core: f64,
    /// `p / (2 w)`, floored away from zero.
    floor: f64,
    /// `1 / (2 v)`.
    inv_2v: f64,
    /// How far the floor reaches: everywhere where `p > 0`, else `w`.
    half_width: f64,
}

impl Mixture {
    fn new(variance: f64, probability: f64, half_width: f64) -> Self {
        let core = ((1.0 - probability) / (2.0 * std::f64::consts::PI * variance).sqrt())
            .max(f64::MIN_POSITIVE);
        Self {
            core,
            ln_core: core.ln(),
            floor: (probability / (2.0 * half_width)).max(f64::MIN_POSITIVE),
            inv_2v: 0.5 / variance,
            half_width: if probability > 0.0 {
                f64::INFINITY
            } else {
                half_width
            },
        }
    }
}

/// The outlier mixture's log-likelihood of the measured angles (and the Gaussian one of the
/// rates, `inv_2vr` being `1/(2σ²)`, 0 without rates): the three angles' densities are
/// multiplied (each at least the floor, so the product stays normal) and one logarithm
/// taken.
struct MixtureWeights<'a> {
    x: [&'a [f64]; 6],
    m: [f64; 6],
    mix: Mixture,
    inv_2vr: f64,
}

impl Weigh for MixtureWeights<'_> {
    #[inline(always)]
    fn len(&self) -> usize {
        self.x.iter().map(|s| s.len()).fold(usize::MAX, usize::min)
    }

    #[inline(always)]
    fn lanes<const L: usize>(&self, log_w: &[f64], i: usize) -> Lanes<L> {
        let mix = self.mix;
        let mut l = Lanes::<L>::load(log_w, i);
        let mut product = Lanes::<L>::splat(1.0);
        for k in 0..3 {
            let d = Lanes::splat(self.m[k]) - Lanes::load(self.x[k], i);
            let e = if k == 1 { d } else { wrap_lanes(d) };
            let q = e * e * Lanes::splat(mix.inv_2v);
            let inside = e.abs().le(Lanes::splat(mix.half_width));
            let dens = Lanes::splat(mix.core).mul_add((-q).exp(), Lanes::splat(mix.floor));
            product = product * Lanes::select(inside, dens, Lanes::splat(1.0));
            // Beyond the floor's reach, the core alone (in logs, so it cannot underflow).
            l = l + Lanes::select(inside, Lanes::splat(0.0), Lanes::splat(mix.ln_core) - q);
        }
        for k in 3..6 {
            let d = Lanes::splat(self.m[k]) - Lanes::load(self.x[k], i);
            l = (d * Lanes::splat(-self.inv_2vr)).mul_add(d, l);
        }
        l + product.ln()
    }
}

/// Angles wrapped to ±π without branches.
#[inline(always)]
fn wrap_lanes<const L: usize>(d: Lanes<L>) -> Lanes<L> {
    use std::f64::consts::TAU;
    (-Lanes::splat(TAU)).mul_add((d * Lanes::splat(1.0 / TAU)).round_even(), d)
}

/// Adds `d dᵀ` (upper triangle) of particles `i..i + L` to `acc`.
#[inline(always)]
fn add_outer<const L: usize>(
    acc: &mut [[Lanes<L>; 6]; 6],
    x: [&[f64]; 6],
    centre: [f64; 6],
    i: usize,
) {
    let d: [Lanes<L>; 6] = std::array::from_fn(|k| {
        let v = Lanes::<L>::load(x[k], i) - Lanes::splat(centre[k]);
        if k == 0 || k == 2 {
            wrap_lanes(v)
        } else {
            v
        }
    });
    for r in 0..6 {
        for k in r..6 {
            acc[r][k] = d[r].mul_add(d[k], acc[r][k]);
        }
    }
}

/// Particle counts from which propagation is split over threads. With the crew (helper
/// threads awake between steps, `crew`), two 1024-particle chunks already gain: on a
/// 2-core development machine (a Zen 4 guest) `cargo bench -p tern-estimate --bench
/// pf_step -- "predict, .*/(1536|2048)$"` gave 1.46x at 1536 and 1.45x at 2048 (the
/// host's noise moves such figures by a quarter between runs). Below this the second
/// chunk is too small to pay.
pub const PARALLEL_MIN_PARTICLES: usize = 1536;
/// Particles per parallel task.
const PARALLEL_CHUNK: usize = 1024;

/// One chunk of a prediction: propagate it, then its share of the weighted mean, compiled
/// for AVX2 where the CPU has it.
struct ChunkStep<'a> {
    d: &'a Dynamics,
    x: [&'a mut [f64]; 6],
    w: &'a [f64],
    torque: &'a [f64; 3],
    h: f64,
    steps: usize,
    c0: f64,
    c2: f64,
}

impl tern_model::simd::Kernel for ChunkStep<'_> {
    type Output = [f64; 6];
    #[inline(always)]
    fn run(self) -> [f64; 6] {
        let [a, b, c, d, e, f] = self.x;
        self.d.propagate_soa_inline(
            [&mut *a, &mut *b, &mut *c, &mut *d, &mut *e, &mut *f],
            self.torque,
            self.h,
            self.steps,
        );
        weighted_sums(self.w, [a, b, c, d, e, f], self.c0, self.c2)
    }
}

/// `Σ w_i x_i` over one chunk, roll and yaw as offsets from `c0`, `c2` wrapped to ±π
/// without branches, in four interleaved partial sums (so the loop vectorizes; the
/// order is fixed, so is the result).
#[inline(always)]
fn weighted_sums(w: &[f64], x: [&[f64]; 6], c0: f64, c2: f64) -> [f64; 6] {
    let n = x.iter().map(|s| s.len()).fold(w.len(), usize::min);
    let mut acc = [Lanes::<4>::splat(0.0); 6];
    let vectors = n - n % 4;
    for i in (0..vectors).step_by(4) {
        // `black_box`: each iteration is already one vector per component; the compiler
        // must not vectorize across iterations as well (shuffles).
        acc = add_weighted(acc, w, x, std::hint::black_box(i), [c0, c2]);
    }
    let mut tail = [Lanes::<1>::splat(0.0); 6];
    for i in vectors..n {
        tail = add_weighted(tail, w, x, i, [c0, c2]);
    }
    std::array::from_fn(|k| lane_total(acc[k], tail[k]))
}

/// A four-lane partial sum and its tail as one number, added in a fixed order.
#[inline(always)]
fn lane_total(acc: Lanes<4>, tail: Lanes<1>) -> f64 {
    let a = acc.0;
    ((a[0] + a[1]) + (a[2] + a[3])) + tail.0[0]
}

/// `acc` plus `w_i x_i` of particles `i..i + L` (roll and yaw as offsets from `centre`,
/// wrapped to ±π).
#[inline(always)]
fn add_weighted<const L: usize>(
    acc: [Lanes<L>; 6],
    w: &[f64],
    x: [&[f64]; 6],
    i: usize,
    centre: [f64; 2],
) -> [Lanes<L>; 6] {
    let wrap = wrap_lanes::<L>;
    let wv = Lanes::<L>::load(w, i);
    let v = |k: usize| Lanes::<L>::load(x[k], i);
    [
        wv.mul_add(wrap(v(0) - Lanes::splat(centre[0])), acc[0]),
        wv.mul_add(v(1), acc[1]),
        wv.mul_add(wrap(v(2) - Lanes::splat(centre[1])), acc[2]),
        wv.mul_add(v(3), acc[3]),
        wv.mul_add(v(4), acc[4]),
        wv.mul_add(v(5), acc[5]),
    ]
}

impl Observer for ParticleFilter {
    fn set_threads(&mut self, threads: &'static dyn Threads) {
        ParticleFilter::set_threads(self, threads);
    }

    fn adopt_axis(&mut self, k: usize, angle: (f64, f64), rate: (f64, f64)) {
        if !self.initialized
            || k > 2
            || ![angle.0, angle.1, rate.0, rate.1]
                .iter()
                .all(|v| v.is_finite())
        {
            return;
        }
        self.settle();
        for i in 0..self.cfg.particles {
            let a = angle.0 + angle.1 * self.normal();
            self.x[k][i] = if k == 1 { a } else { wrap_pi(a) };
            self.x[3 + k][i] = rate.0 + rate.1 * self.normal();
        }
        self.log_w.fill(0.0);
        self.w.fill(1.0 / self.cfg.particles as f64);
        self.axis_misses[k] = 0;
        self.pending_restart = None;
        self.innovations.forget(k);
        self.health.reinits += 1;
        self.refresh_estimate();
    }

    fn name(&self) -> &'static str {
        "pf"
    }

    fn predict(&mut self, forces_n: [f64; 4], dt_s: f64) {
        if !(self.initialized && dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let mut torque = torques_from_forces(&self.model, forces_n);
        if self.extra_torque_nm != [0.0; 3] {
            for k in 0..3 {
                torque[k] += self.extra_torque_nm[k];
            }
        }
        if !torque.iter().all(|t| t.is_finite()) {
            return;
        }
        self.settle();
        let steps = (dt_s / self.cfg.max_step_s).ceil().max(1.0) as usize;
        let h = dt_s / steps as f64;
        self.chunk_pass(&torque, h, steps);
        if let Some(p) = &mut self.pending_restart {
            for _ in 0..steps {
                p.before = self.dynamics.rk4_step_array(&p.before, &torque, h);
            }
            if !p.before.iter().all(|v| v.is_finite()) {
                // Nothing to judge by: the restart stands.
                if p.is_fresh() {
                    self.health.reinits += 1;
                }
                self.pending_restart = None;
            }
        }
        self.since_update_s += dt_s;
    }

    fn update(&mut self, m: &Measurement) {
        if !m.is_valid() {
            return;
        }
        self.health.updates += 1;
        self.last_sample = Some(crate::sample_clock(self.last_sample, m.time_us));
        self.remember(m);
        if !self.initialized {
            self.innovations.wait(m.euler_rad);
            // Not before the angles' posterior has settled; it holds this sample already.
            let lik = crate::start::start_likelihood(&self.cfg.angle_likelihood);
            if let Some(posteriors) = self.start.offer(m, &lik) {
                self.initialize_from(&posteriors, m);
                self.innovations.started(self.estimate.euler_rad);
            }
            return;
        }
        self.settle();
        if let Some(p) = self.pending_restart.take() {
            match p.judge(m.rates_rad_s, self.estimate.rates_rad_s) {
                crate::Judged::Undone(before) => {
                    let now = self.estimate.to_array();
                    self.shift_cloud(std::array::from_fn(|k| wrapped(k, before[k] - now[k])));
                }
                crate::Judged::Stands { counted, pending } => {
                    if counted > 0 {
                        self.health.reinits += 1;
                    }
                    self.pending_restart = pending;
                }
            }
        }
        self.health.innovation_rad =
            std::array::from_fn(|k| wrap_pi(m.euler_rad[k] - self.estimate.euler_rad[k]));
        let sigma = self.cfg.angle_likelihood.variance().sqrt();
        let mut restarted = false;
        let mut relocked = false;
        // What a rate restart from the gyro moved the cloud's mean by (below).
        let mut rate_restart: Option<([f64; 6], [bool; 3])> = None;
        // Pitch on the line, as the likelihood weighs it.
        let mut e = self.health.innovation_rad;
        e[1] = m.euler_rad[1] - self.estimate.euler_rad[1];
        // Started on the wrong mode: the recent samples agree on an angle away from the
        // filter's.
        let moves = self
            .innovations
            .push_and_look(e, &self.cfg.angle_likelihood);
        for (k, d) in moves.into_iter().enumerate() {
            if let Some(offset) = d {
                self.shift_axis(k, offset);
                self.health.innovation_rad[k] = wrap_pi(self.health.innovation_rad[k] - offset);
                relocked = true;
            }
        }
        // Divergence: one axis's innovations far outside what the noise explains, several
        // updates in a row (a lone outlier gates one update of one axis, rarely more).
        for k in 0..3 {
            let miss = self.cfg.gate_sigma > 0.0
                && self.health.innovation_rad[k].abs() > self.cfg.gate_sigma * sigma;
            self.axis_misses[k] = if miss { self.axis_misses[k] + 1 } else { 0 };
            if self.axis_misses[k] >= self.cfg.gate_count {
                // Only where the recent samples agree on an angle: a run of outliers
                // scatters, and a restart on it would be a guess.
                let lik = self.cfg.angle_likelihood;
                if let Some(c) = crate::start::settled_mean(self.recent_samples(k), k != 1, &lik) {
                    self.axis_misses[k] = 0;
                    self.reinit_axis_at(k, c, m);
                    restarted = true;
                }
            }
        }
        // The same for a measured rate: a cloud whose rates a wrong model has carried away
        // from the gyro's, several updates in a row, takes that axis's rates from the gyro
        // again, and its angles take in the rotation it missed (below).
        if let Some(r) = m.rates_rad_s {
            let sr = self.cfg.rate_variance_rad2_s2.sqrt();
            let run_s = RATE_GATE_COUNT as f64 * self.last_sample.map_or(0.0, |(_, p)| p);
            let mut missed_rad = [0.0; 3];
            for k in 0..3 {
                let off = r[k] - self.estimate.rates_rad_s[k];
                let miss = self.cfg.gate_sigma > 0.0 && off.abs() > self.cfg.gate_sigma * sr;
                self.rate_misses[k] = crate::extend_gyro_run(self.rate_misses[k], miss, off > 0.0);
                if self.rate_misses[k].abs() >= RATE_GATE_COUNT {
                    self.rate_misses[k] = 0;
                    missed_rad[k] = (r[k] - self.estimate.rates_rad_s[k]) * run_s;
                    let (moved, axes) = rate_restart.get_or_insert(([0.0; 6], [false; 3]));
                    axes[k] = true;
                    for i in 0..self.cfg.particles {
                        let v = r[k] + sr * self.normal();
                        moved[3 + k] += self.w[i] * (v - self.x[3 + k][i]);
                        self.x[3 + k][i] = v;
                    }
                }
            }
            if missed_rad.iter().any(|&v| v != 0.0) {
                // The angles took the rotation the cloud missed over the run in, through
                // η̇ = W(φ, θ) ω: half the rate's miss times the run (it grew from nothing),
                // known to about as much again. The cloud moves there and spreads along it.
                let [phi, theta, _] = self.estimate.euler_rad;
                if let Some(e) = crate::missed_rotation_rad(phi, theta, missed_rad) {
                    let mut mean_spread = 0.0;
                    for i in 0..self.cfg.particles {
                        let spread = 1.0 + self.normal();
                        mean_spread += self.w[i] * spread;
                        for (a, ea) in e.iter().enumerate() {
                            let v = self.x[a][i] + ea * spread;
                            self.x[a][i] = if a == 1 { v } else { wrap_pi(v) };
                        }
                    }
                    if let Some((moved, _)) = &mut rate_restart {
                        for (a, ea) in e.iter().enumerate() {
                            moved[a] += ea * mean_spread;
                        }
                    }
                }
            }
        }
        if restarted {
            self.health.reinits += 1;
        }
        if restarted || relocked || rate_restart.is_some() {
            self.refresh_estimate();
        }
        if let (Some(r), true) = (m.rates_rad_s, self.cfg.gyro_follow > 0.0) {
            let restarted = rate_restart.as_ref().map_or([false; 3], |(_, axes)| *axes);
            self.follow_gyro(r, restarted);
        }
        self.add_process_noise();
        let lik = self.cfg.angle_likelihood;
        // Without measured rates the rate terms vanish (zero weight on a zero residual).
        let (rates, inv_2vr) = match m.rates_rad_s {
            Some(r) => (r, 0.5 / self.cfg.rate_variance_rad2_s2),
            None => ([0.0; 3], 0.0),
        };
        let n = self.cfg.particles;
        let max_lw = if let NoiseSpec::Outliers {
            variance,
            probability,
            half_width,
        } = lik
        {
            // The default, vectorized: a Gaussian core with a floor, per angle.
            let [x0, x1, x2, x3, x4, x5] = &self.x;
            let [a, b, c] = m.euler_rad;
            let [p, q, r] = rates;
            tern_model::simd::dispatch(Weights {
                weigh: MixtureWeights {
                    x: [x0, x1, x2, x3, x4, x5],
                    m: [a, b, c, p, q, r],
                    mix: Mixture::new(variance, probability, half_width),
                    inv_2vr,
                },
                log_w: &mut self.log_w,
            })
        } else if let NoiseSpec::Gaussian { variance } = lik {
            // The usual case, vectorized: every term a square.
            let [x0, x1, x2, x3, x4, x5] = &self.x;
            let [a, b, c] = m.euler_rad;
            let [p, q, r] = rates;
            tern_model::simd::dispatch(Weights {
                weigh: GaussianWeights {
                    x: [x0, x1, x2, x3, x4, x5],
                    m: [a, b, c, p, q, r],
                    inv_2v: [0.5 / variance, inv_2vr],
                },
                log_w: &mut self.log_w,
            })
        } else {
            let mut max_lw = f64::NEG_INFINITY;
            for i in 0..n {
                let mut l = self.log_w[i];
                for k in 0..3 {
                    l += lik.observer_log_likelihood(wrap_pi(m.euler_rad[k] - self.x[k][i]));
                    if inv_2vr > 0.0 {
                        let er = rates[k] - self.x[3 + k][i];
                        l -= er * er * inv_2vr;
                    }
                }
                self.log_w[i] = l;
                if l > max_lw {
                    max_lw = l;
                }
            }
            max_lw
        };
        if !max_lw.is_finite() {
            // Every particle is impossible under this measurement: start again from it.
            self.health.reinits += 1;
            self.initialize(m);
            return;
        }
        let mut sum = 0.0;
        for i in 0..n {
            self.log_w[i] -= max_lw;
            let w = self.log_w[i].exp();
            self.w[i] = w;
            sum += w;
        }
        let mut sum_sq = 0.0;
        for w in &mut self.w {
            *w /= sum;
            sum_sq += *w * *w;
        }
        let ess = 1.0 / sum_sq;
        self.health.ess_fraction = ess / n as f64;
        if ess < 2.0 && n >= 4 {
            // Collapse onto one particle: counts as a miss too.
            self.misses += 1;
            if self.misses >= self.cfg.gate_count {
                self.misses = 0;
                self.health.reinits += 1;
                self.initialize(m);
                return;
            }
        }
        self.refresh_estimate();
        self.resample_due = ess < self.cfg.resample_threshold * n as f64;
        if let Some((moved, axes)) = rate_restart {
            // Judged by the next gyro samples (counted once one bears it out); a restart
            // still being judged is replaced.
            let restarted = self.estimate.to_array();
            let before = std::array::from_fn(|k| wrapped(k, restarted[k] - moved[k]));
            self.pending_restart = Some(crate::PendingRestart::new(before, axes));
        }
    }

    fn estimate(&self) -> Option<State> {
        (self.initialized && self.health.updates >= 2).then_some(self.estimate)
    }

    fn health(&self) -> ObserverHealth {
        self.health
    }

    fn reset(&mut self) {
        self.initialized = false;
        self.innovations.clear();
        self.since_update_s = 0.0;
        self.resample_due = false;
        self.pending_restart = None;
        self.start.clear();
    }

    fn set_extra_torque_nm(&mut self, torque_nm: [f64; 3]) {
        if torque_nm.iter().all(|t| t.is_finite()) {
            self.extra_torque_nm = torque_nm;
        }
    }

    fn set_inertia_share(&mut self, share: [f64; 3]) {
        if share.iter().all(|s| s.is_finite() && *s > 0.0) && share != self.inertia_share {
            self.inertia_share = share;
            self.dynamics = Dynamics::new(&self.model).with_inertia_share(share);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::Normal;

    /// Open-loop truth under a known, varying torque; the filter sees noisy samples at
    /// 10 Hz and the same forces.
    fn run(cfg: PfConfig, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let p = VehicleParams::default();
        let d = Dynamics::new(&p);
        let mut pf = ParticleFilter::new(p, cfg, seed).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let noise = Normal::new(0.0, 0.03f64.sqrt()).unwrap();
        let gyro = Normal::new(0.0, 0.01).unwrap();
        let mut x = State::new([0.2, -0.1, 0.5], [0.0; 3]);
        let (mut est_err, mut meas_err) = (vec![], vec![]);
        let dt = 0.004;
        for k in 0..2500 {
            let t = k as f64 * dt;
            let hover = p.hover_thrust_n() / 4.0;
            let f = [
                hover - 0.05 * (0.7 * t).sin(),
                hover - 0.04 * (0.5 * t).cos(),
                hover + 0.05 * (0.7 * t).sin(),
                hover + 0.04 * (0.5 * t).cos(),
            ];
            if k % 25 == 0 {
                let m = Measurement {
                    time_us: (t * 1e6) as u64,
                    euler_rad: std::array::from_fn(|i| x.euler_rad[i] + noise.sample(&mut rng)),
                    rates_rad_s: Some(std::array::from_fn(|i| {
                        x.rates_rad_s[i] + gyro.sample(&mut rng)
                    })),
                };
                pf.update(&m);
                // The start waits for two samples that agree.
                let Some(e) = pf.estimate() else {
                    pf.predict(f, dt);
                    let tq = torques_from_forces(&p, f);
                    for _ in 0..4 {
                        x = d.rk4_step(&x, tq, dt / 4.0);
                    }
                    continue;
                };
                for i in 0..3 {
                    est_err.push(wrap_pi(e.euler_rad[i] - x.euler_rad[i]));
                    meas_err.push(m.euler_rad[i] - x.euler_rad[i]);
                }
            }
            pf.predict(f, dt);
            let tq = torques_from_forces(&p, f);
            for _ in 0..4 {
                x = d.rk4_step(&x, tq, dt / 4.0);
            }
        }
        (est_err, meas_err)
    }

    fn rms(v: &[f64]) -> f64 {
        (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
    }

    /// A filter told the vehicle's inertia is `s` times its model's propagates a torque on
    /// that inertia: from rest the roll rate under a constant torque `τ` against the drag
    /// `k_r` is `τ / k_r (1 − exp(−k_r t / (J s)))` (the coupling is nil with the other
    /// axes at rest), so the rate after 0.1 s is that closed form's ratio to the model's
    /// own flight. One told an invalid share keeps the one it had.
    #[test]
    fn a_filter_told_an_inertia_share_propagates_on_it() {
        let p = VehicleParams::default();
        let cfg = PfConfig {
            threads: 1,
            ..PfConfig::default()
        };
        let roll_rate_after = |share: Option<[f64; 3]>| {
            let mut pf = ParticleFilter::new(p, cfg, 4).unwrap();
            let m = Measurement {
                time_us: 0,
                euler_rad: [0.0; 3],
                rates_rad_s: Some([0.0; 3]),
            };
            pf.update(&m);
            pf.update(&m);
            if let Some(s) = share {
                pf.set_inertia_share(s);
            }
            let h = p.hover_thrust_n() / 4.0;
            // 0.02 N·m on roll.
            let d = 0.01 / p.arm_length_m;
            let rate0 = pf.estimate().unwrap().rates_rad_s[0];
            pf.predict([h, h - d, h, h + d], 0.1);
            pf.estimate().unwrap().rates_rad_s[0] - rate0
        };
        let nominal = roll_rate_after(None);
        assert!(nominal > 0.3, "{nominal}");
        let a = p.rot_drag_nm_s * 0.1 / p.inertia_kg_m2[0];
        for s in [0.8, 2.0] {
            let ratio = roll_rate_after(Some([s, 1.0, 1.0])) / nominal;
            let want = (1.0 - (-a / s).exp()) / (1.0 - (-a).exp());
            assert!(
                (ratio / want - 1.0).abs() < 0.01,
                "share {s}: {ratio} vs {want}"
            );
        }
        for bad in [[f64::NAN, 1.0, 1.0], [0.0, 1.0, 1.0], [-1.0, 1.0, 1.0]] {
            assert_eq!(roll_rate_after(Some(bad)), nominal, "{bad:?}");
        }
    }

    #[test]
    fn an_adopted_axis_starts_again_where_it_is_told_and_the_others_stay() {
        let cfg = PfConfig {
            threads: 1,
            ..PfConfig::default()
        };
        let mut pf = ParticleFilter::new(VehicleParams::default(), cfg, 5).unwrap();
        let m = Measurement {
            time_us: 0,
            euler_rad: [0.1, 0.2, 0.3],
            rates_rad_s: None,
        };
        // Nothing to restart before the start.
        pf.adopt_axis(0, (1.0, 0.01), (0.5, 0.01));
        assert!(pf.estimate().is_none());
        for k in 0..3 {
            pf.update(&Measurement {
                time_us: k * 100_000,
                ..m
            });
        }
        let before = pf.estimate().unwrap();
        pf.adopt_axis(0, (1.0, 0.01), (0.5, 0.02));
        let after = pf.estimate().unwrap();
        assert!((after.euler_rad[0] - 1.0).abs() < 0.005, "{after:?}");
        assert!((after.rates_rad_s[0] - 0.5).abs() < 0.005, "{after:?}");
        // The others only settle (a resampling the last update called for).
        assert!((after.euler_rad[1] - before.euler_rad[1]).abs() < 0.01);
        assert!((after.rates_rad_s[2] - before.rates_rad_s[2]).abs() < 0.01);
        // What is not finite is refused.
        pf.adopt_axis(1, (f64::NAN, 0.01), (0.0, 0.01));
        assert_eq!(pf.estimate().unwrap().euler_rad[1], after.euler_rad[1]);
    }

    #[test]
    fn a_gyro_far_outside_the_cloud_two_updates_running_restarts_that_axis_s_rates() {
        let run = |gate_sigma: f64| {
            let cfg = PfConfig {
                threads: 1,
                gate_sigma,
                ..PfConfig::default()
            };
            let mut pf = ParticleFilter::new(VehicleParams::default(), cfg, 9).unwrap();
            let mut t_us = 0;
            let mut sample = |pf: &mut ParticleFilter, rate: f64| {
                pf.update(&Measurement {
                    time_us: t_us,
                    euler_rad: [0.0; 3],
                    rates_rad_s: Some([rate, 0.0, 0.0]),
                });
                t_us += 100_000;
            };
            for _ in 0..20 {
                sample(&mut pf, 0.0);
            }
            // The vehicle turns at 1.5 rad/s where the model had it at rest (a torque it
            // does not know): the angles have not moved yet, the gyro sees it at once.
            for _ in 0..RATE_GATE_COUNT {
                sample(&mut pf, 1.5);
            }
            pf.estimate().unwrap()
        };
        let gated = run(4.0);
        let ungated = run(0.0);
        assert!((gated.rates_rad_s[0] - 1.5).abs() < 0.1, "{gated:?}");
        assert!(
            (ungated.rates_rad_s[0] - 1.5).abs() > 2.0 * (gated.rates_rad_s[0] - 1.5).abs(),
            "without the gate {ungated:?}, with it {gated:?}"
        );
        assert!(
            gated.rates_rad_s[1].abs() < 0.1,
            "the other axes kept: {gated:?}"
        );
    }

    /// A cloud told to follow the gyro ([`PfConfig::gyro_follow`]) moves to its reading, all
    /// of the way or the share set, and not to a reading beyond the gate.
    #[test]
    fn a_cloud_told_to_follow_the_gyro_moves_to_it_within_the_gate_only() {
        let p = VehicleParams::default();
        let hover = [p.hover_thrust_n() / 4.0; 4];
        // At rest for ten samples (the cloud's rates narrow around zero), then one gyro
        // reading of `last` on roll.
        let run = |follow: f64, last: f64| {
            let cfg = PfConfig {
                threads: 1,
                gyro_follow: follow,
                ..PfConfig::default()
            };
            let mut pf = ParticleFilter::new(p, cfg, 3).unwrap();
            for k in 0..11u64 {
                if k > 0 {
                    pf.predict(hover, 0.1);
                }
                let rate = if k == 10 { last } else { 0.0 };
                pf.update(&Measurement {
                    time_us: k * 100_000,
                    euler_rad: [0.0; 3],
                    rates_rad_s: Some([rate, 0.0, 0.0]),
                });
            }
            pf.estimate().unwrap().rates_rad_s[0]
        };
        // Within the gate (2 σ of the 0.17 rad/s rate likelihood): the whole cloud moves
        // there, where the weights alone leave a narrow cloud near where it was.
        let (followed, weighed) = (run(1.0, 0.2), run(0.0, 0.2));
        assert!((followed - 0.2).abs() < 0.02, "{followed}");
        assert!(weighed.abs() < 0.1, "{weighed}");
        // Half the way at a share of one half.
        let half = run(0.5, 0.2);
        assert!((half - 0.1).abs() < 0.02, "{half}");
        // Beyond the gate (a spike) nothing moves.
        let spike = run(1.0, 0.6);
        assert!(spike.abs() < 0.1, "{spike}");
    }

    /// Two gyro samples beyond the gate the same way restart the rate from the gyro, and the
    /// samples after them judge the restart: where the gyro reads the vehicle at rest again
    /// (two spikes, or three), the cloud goes back to where it would have been without them;
    /// where it reads the turn still (a torque the model missed), the restart stands. It is
    /// counted once the first sample after it bears it out.
    #[test]
    fn the_samples_after_a_rate_restart_say_whether_it_was_a_turn_or_spikes() {
        let p = VehicleParams::default();
        let hover = [p.hover_thrust_n() / 4.0; 4];
        let run = |third: f64, fourth: f64| {
            let cfg = PfConfig {
                threads: 1,
                ..PfConfig::default()
            };
            let mut pf = ParticleFilter::new(p, cfg, 9).unwrap();
            for k in 0..24u64 {
                let rate = match k {
                    20 | 21 => 1.5,
                    22 => third,
                    23 => fourth,
                    _ => 0.0,
                };
                // A turn that goes on rolls the vehicle at its rate from the first sample.
                let roll = if fourth == 0.0 {
                    0.0
                } else {
                    0.15 * k.saturating_sub(20) as f64
                };
                if k > 0 {
                    pf.predict(hover, 0.1);
                }
                pf.update(&Measurement {
                    time_us: k * 100_000,
                    euler_rad: [roll, 0.0, 0.0],
                    rates_rad_s: Some([rate, 0.0, 0.0]),
                });
            }
            (pf.estimate().unwrap(), pf.health().reinits)
        };
        let (spikes, spikes_reinits) = run(0.0, 0.0);
        assert_eq!(spikes_reinits, 0, "{spikes:?}");
        assert!(spikes.rates_rad_s[0].abs() < 0.1, "{spikes:?}");
        assert!(spikes.euler_rad[0].abs() < 0.05, "{spikes:?}");
        // Three spikes: the third bears the restart out (it is counted), the next undoes it.
        let (three, three_reinits) = run(1.5, 0.0);
        assert_eq!(three_reinits, 1, "{three:?}");
        assert!(three.rates_rad_s[0].abs() < 0.1, "{three:?}");
        assert!(three.euler_rad[0].abs() < 0.05, "{three:?}");
        let (turn, turn_reinits) = run(1.5, 1.5);
        assert_eq!(turn_reinits, 1, "{turn:?}");
        // The model's drag slows the rate between samples where the gyro reads it steady.
        assert!(turn.rates_rad_s[0] > 1.0, "{turn:?}");
        assert!((turn.euler_rad[0] - 0.45).abs() < 0.1, "{turn:?}");
    }

    /// Two gyro samples beyond the gate on opposite sides (spikes, each way once) are no
    /// run: the cloud keeps its rates. Counted regardless of side they restarted the rate
    /// from the second spike.
    #[test]
    fn two_gyro_spikes_the_opposite_ways_do_not_restart_the_rates() {
        let cfg = PfConfig {
            threads: 1,
            ..PfConfig::default()
        };
        let mut pf = ParticleFilter::new(VehicleParams::default(), cfg, 9).unwrap();
        let gate = cfg.gate_sigma * cfg.rate_variance_rad2_s2.sqrt();
        for (k, rate) in (0..22).map(|k| match k {
            20 => (k, 1.5 * gate),
            21 => (k, -1.5 * gate),
            _ => (k, 0.0),
        }) {
            pf.update(&Measurement {
                time_us: k * 100_000,
                euler_rad: [0.0; 3],
                rates_rad_s: Some([rate, 0.0, 0.0]),
            });
        }
        let reinits = pf.health().reinits;
        let est = pf.estimate().unwrap();
        assert_eq!(reinits, 0, "{est:?}");
        // Both spikes weigh in the likelihood and pull about equally the two ways.
        assert!(est.rates_rad_s[0].abs() < 0.5 * gate, "{est:?}");
    }

    #[test]
    fn converges_on_a_known_trajectory() {
        let (est, meas) = run(PfConfig::default(), 1);
        // Over the last 3 s (30 samples × 3 axes) the estimate must be far better than
        // the raw measurement: an optimal smoother of a constant gets σ/√k.
        let tail = est.len() - 90;
        let r_est = rms(&est[tail..]);
        let r_meas = rms(&meas[tail..]);
        assert!(r_meas > 0.12, "noise as configured: {r_meas}");
        assert!(
            r_est < r_meas / 4.0,
            "estimate {r_est} vs measurement {r_meas}"
        );
    }

    #[test]
    fn an_update_only_weighs_and_the_next_step_resamples() {
        let mut pf = ParticleFilter::new(VehicleParams::default(), PfConfig::default(), 3).unwrap();
        let m = |t_us: u64, roll: f64| Measurement {
            time_us: t_us,
            euler_rad: [roll, 0.0, 0.0],
            rates_rad_s: Some([0.0; 3]),
        };
        // Two agreeing samples start it.
        pf.update(&m(0, 0.0));
        pf.update(&m(0, 0.0));
        pf.predict([1.226; 4], 0.02);
        // A sample 2 σ off: most of the weight moves, the ESS drops below N/2.
        pf.update(&m(20_000, 0.35));
        let h = pf.health();
        assert!(h.ess_fraction < 0.5, "{}", h.ess_fraction);
        assert_eq!(h.resamples, 0, "the update must not resample");
        // Its estimate is the weighted mean of the cloud as it is.
        let e = pf.estimate().unwrap();
        let mean: f64 = pf.x[0].iter().zip(&pf.w).map(|(x, w)| x * w).sum();
        assert!(
            (e.euler_rad[0] - mean).abs() < 1e-12,
            "{} vs {mean}",
            e.euler_rad[0]
        );
        // The next step resamples first: equal weights again, one resampling counted.
        pf.predict([1.226; 4], 0.004);
        assert_eq!(pf.health().resamples, 1);
        assert!(pf.w.iter().all(|&w| w == 1.0 / pf.len() as f64));
    }

    #[test]
    fn the_vectorized_gaussian_weights_are_the_likelihoods() {
        // Against NoiseSpec::log_likelihood particle by particle, roll near ±π, N not a
        // multiple of four, one NaN particle (its weight NaN, never the maximum).
        let n = 1003;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut x: [Vec<f64>; 6] = std::array::from_fn(|k| {
            (0..n)
                .map(|_| if k == 0 { 3.1 } else { 0.1 } + 0.2 * rng.random::<f64>() - 0.1)
                .collect()
        });
        x[1][7] = f64::NAN;
        let start: Vec<f64> = (0..n).map(|i| -(i as f64) * 1e-3).collect();
        let mut log_w = start.clone();
        let m = [-3.1, 0.05, 0.1, 0.02, -0.01, 0.0];
        let (va, vr) = (0.03, 1e-4);
        let [a, b, c, d, e, f] = &x;
        let max = tern_model::simd::dispatch(Weights {
            weigh: GaussianWeights {
                x: [a, b, c, d, e, f],
                m,
                inv_2v: [0.5 / va, 0.5 / vr],
            },
            log_w: &mut log_w,
        });
        let lik = NoiseSpec::gaussian(va);
        let mut want_max = f64::NEG_INFINITY;
        for i in 0..n {
            let mut want = start[i];
            for k in 0..3 {
                want += lik.log_likelihood(wrap_pi(m[k] - x[k][i]));
                want -= (m[3 + k] - x[3 + k][i]).powi(2) * 0.5 / vr;
            }
            if i == 7 {
                assert!(log_w[i].is_nan());
                continue;
            }
            want_max = want_max.max(want);
            assert!(
                (log_w[i] - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{i}: {} vs {want}",
                log_w[i]
            );
        }
        assert!(
            (max - want_max).abs() <= 1e-12 * want_max.abs().max(1.0),
            "{max} vs {want_max}"
        );
    }

    #[test]
    fn the_vectorized_mixture_weights_are_the_likelihoods() {
        // Against NoiseSpec::observer_log_likelihood particle by particle: roll near ±π,
        // pitch beyond the floor's half width for some particles (where the floor still
        // holds), N not a multiple of four, with and without rates.
        let n = 1003;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let x: [Vec<f64>; 6] = std::array::from_fn(|k| {
            (0..n)
                .map(|_| match k {
                    0 => 3.0 + 0.4 * rng.random::<f64>() - 0.2,
                    1 => 8.0 * rng.random::<f64>() - 4.0,
                    _ => rng.random::<f64>() - 0.5,
                })
                .collect()
        });
        let lik = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.05,
            half_width: std::f64::consts::PI,
        };
        for inv_2vr in [0.0, 0.5 / 1e-4] {
            let start: Vec<f64> = (0..n).map(|i| -(i as f64) * 1e-3).collect();
            let mut log_w = start.clone();
            let m = [-3.1, 0.05, 0.1, 0.02, -0.01, 0.0];
            let [a, b, c, d, e, f] = &x;
            let max = tern_model::simd::dispatch(Weights {
                weigh: MixtureWeights {
                    x: [a, b, c, d, e, f],
                    m,
                    mix: Mixture::new(0.03, 0.05, std::f64::consts::PI),
                    inv_2vr,
                },
                log_w: &mut log_w,
            });
            let mut want_max = f64::NEG_INFINITY;
            let mut beyond = 0;
            for i in 0..n {
                let mut want = start[i];
                for k in 0..3 {
                    let d = m[k] - x[k][i];
                    want += lik.observer_log_likelihood(if k == 1 { d } else { wrap_pi(d) });
                    want -= (m[3 + k] - x[3 + k][i]).powi(2) * inv_2vr;
                }
                if (m[1] - x[1][i]).abs() > std::f64::consts::PI {
                    beyond += 1;
                }
                want_max = want_max.max(want);
                assert!(
                    (log_w[i] - want).abs() <= 1e-12 * want.abs().max(1.0),
                    "{i}: {} vs {want}",
                    log_w[i]
                );
            }
            assert!((max - want_max).abs() <= 1e-12 * want_max.abs().max(1.0));
            assert!(
                beyond > 100,
                "{beyond} particles beyond the floor's half width"
            );
        }
    }

    #[test]
    fn the_vectorized_cloud_covariance_is_the_sum_of_outer_products() {
        // A cloud straddling ±π in roll and yaw, N not a multiple of four.
        let n = 1003;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let centre = [3.1, 0.2, -3.1, 0.5, -0.5, 0.0];
        let x: [Vec<f64>; 6] = std::array::from_fn(|k| {
            (0..n)
                .map(|_| wrap_pi(centre[k] + 0.1 * rng.random::<f64>() - 0.05))
                .collect()
        });
        let [a, b, c, d, e, f] = &x;
        let got = tern_model::simd::dispatch(CloudCov {
            x: [a, b, c, d, e, f],
            centre,
        });
        for r in 0..6 {
            for k in r..6 {
                let dev = |j: usize, i: usize| {
                    let v = x[j][i] - centre[j];
                    if j == 0 || j == 2 {
                        wrap_pi(v)
                    } else {
                        v
                    }
                };
                let want: f64 = (0..n).map(|i| dev(r, i) * dev(k, i)).sum();
                assert!(
                    (got[r][k] - want).abs() <= 1e-12 * want.abs().max(1e-3),
                    "{r}{k}: {} vs {want}",
                    got[r][k]
                );
            }
        }
    }

    #[test]
    fn same_seed_same_estimates_bit_for_bit() {
        let a = run(PfConfig::default(), 5).0;
        let b = run(PfConfig::default(), 5).0;
        assert_eq!(a, b);
        let c = run(PfConfig::default(), 6).0;
        assert_ne!(a, c);
    }

    #[test]
    fn kernel_move_keeps_the_learning_going_where_bootstrap_stalls() {
        // Without the Liu-West move (shrinkage 1) and with tiny process noise the cloud
        // degenerates; with it the error keeps shrinking.
        let bootstrap = PfConfig {
            shrinkage: 1.0,
            ..Default::default()
        };
        let mut r_boot = 0.0;
        let mut r_lw = 0.0;
        for seed in 0..4 {
            let n = 150; // last 5 s
            let b = run(bootstrap, seed).0;
            let l = run(PfConfig::default(), seed).0;
            r_boot += rms(&b[b.len() - n..]);
            r_lw += rms(&l[l.len() - n..]);
        }
        assert!(r_lw < r_boot, "liu-west {r_lw} vs bootstrap {r_boot}");
    }

    #[test]
    fn never_nan_on_hostile_measurements() {
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(
            p,
            PfConfig {
                particles: 200,
                ..Default::default()
            },
            3,
        )
        .unwrap();
        let hostile = [
            [0.0, 0.0, 0.0],
            [1e308, -1e308, 0.0],
            [f64::NAN, 0.0, 0.0],
            [
                std::f64::consts::PI,
                std::f64::consts::FRAC_PI_2 - 1e-9,
                -std::f64::consts::PI,
            ],
            [1e6, 1e6, 1e6],
        ];
        for (k, a) in hostile.iter().cycle().take(50).enumerate() {
            pf.update(&Measurement {
                time_us: k as u64,
                euler_rad: *a,
                rates_rad_s: Some([a[1], 1e9, -1e9]),
            });
            pf.predict([1.0, 5.0, 0.0, 2.5], 0.1);
            // It may wait for samples that agree, never longer than the start's window
            // (checked at the end).
            if let Some(e) = pf.estimate() {
                assert!(e.is_finite(), "{e:?}");
            }
            assert!(pf.health().ess_fraction.is_finite());
        }
        assert!(pf.estimate().is_some(), "it never started");
    }

    /// A sample of roll `roll` (rad) at rest, taken at `t` µs.
    fn roll_sample(t: u64, roll: f64) -> Measurement {
        Measurement {
            time_us: t,
            euler_rad: [roll, 0.0, 0.0],
            rates_rad_s: Some([0.0; 3]),
        }
    }

    /// Updates with each `(t, roll)` sample, then predicts 0.1 s at the hover split.
    fn feed(pf: &mut ParticleFilter, samples: impl Iterator<Item = (u64, f64)>) {
        let hover = VehicleParams::default().hover_thrust_n() / 4.0;
        for (t, roll) in samples {
            pf.update(&roll_sample(t, roll));
            pf.predict([hover; 4], 0.1);
        }
    }

    #[test]
    fn a_pitch_sample_beyond_the_floors_edge_neither_moves_nor_collapses_the_cloud() {
        // Pitch is weighed on the line: on a vehicle pitched 0.7 rad, an outlier near +π
        // lands near 0.7 + π, beyond the floor's half width from every particle. Under the
        // exact mixture the core alone would weigh it, and the particle with the largest
        // pitch would take nearly all the weight; the robust floor says it tells nothing.
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(p, PfConfig::default(), 7).unwrap();
        let hover = p.hover_thrust_n() / 4.0;
        for t in 0..60u64 {
            let pitch = 0.7 + if t % 2 == 0 { 0.1 } else { -0.1 };
            pf.update(&Measurement::angles_only(t, [0.0, pitch, 0.0]));
            pf.predict([hover; 4], 0.02);
        }
        let before = pf.estimate().unwrap().euler_rad[1];
        assert!((before - 0.7).abs() < 0.02, "{before}");
        pf.update(&Measurement::angles_only(60, [0.0, 0.7 + 3.2, 0.0]));
        let after = pf.estimate().unwrap().euler_rad[1];
        assert!((after - before).abs() < 1e-3, "{before} -> {after}");
        assert!(pf.health().ess_fraction > 0.9, "{:?}", pf.health());
    }

    #[test]
    fn a_jump_long_after_the_start_restarts_the_axis_on_six_agreeing_samples() {
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(p, PfConfig::default(), 4).unwrap();
        feed(&mut pf, (0..40).map(|k| (k, 0.0)));
        // The attitude "jumps" by 2 rad (a sensor swap, a bad model): six gated updates,
        // the last nine samples agreeing on the new angle, restart the roll axis there.
        feed(&mut pf, (40..45).map(|k| (k, 2.0)));
        assert_eq!(pf.health().reinits, 0, "five could be outliers");
        assert!(pf.estimate().unwrap().euler_rad[0].abs() < 0.1);
        feed(&mut pf, (45..46).map(|k| (k, 2.0)));
        assert_eq!(pf.health().reinits, 1);
        assert_eq!(
            pf.health().relocks,
            0,
            "long after the start: restarted, not moved"
        );
        assert!((pf.estimate().unwrap().euler_rad[0] - 2.0).abs() < 0.2);
        // Pitch and yaw were never off: they were not restarted.
        assert!(pf.estimate().unwrap().euler_rad[1].abs() < 0.1);
    }

    #[test]
    fn a_start_on_an_agreeing_pair_keeps_the_lone_sample_s_mode_and_goes_there() {
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(p, PfConfig::default(), 5).unwrap();
        // A wild roll, a true one, then a wild one that agrees with the first: the first
        // two disagree, so the start waits; the third settles it on the pair.
        feed(&mut pf, [(0, 1.2), (1, 0.0)].into_iter());
        assert!(pf.estimate().is_none());
        feed(&mut pf, [(2, 1.25)].into_iter());
        let started = pf.estimate().expect("started").euler_rad[0];
        assert!((started - 1.22).abs() < 0.1, "{started}");
        // The lone sample's mode is kept on particles of its own: one more true sample
        // moves the estimate most of the way there (a cloud around the pair alone would
        // take it for an outlier and stay)...
        feed(&mut pf, [(3, 0.02)].into_iter());
        let roll = pf.estimate().unwrap().euler_rad[0];
        assert!(roll < 0.9, "{roll}");
        // ...and the next ones settle it on the truth by the weights alone: neither
        // relocked nor restarted.
        feed(&mut pf, [(4, -0.01), (5, 0.01), (6, 0.0)].into_iter());
        let roll = pf.estimate().unwrap().euler_rad[0];
        assert!(roll.abs() < 0.1, "{roll}");
        assert_eq!(pf.health().relocks, 0);
        assert_eq!(pf.health().reinits, 0);
    }

    #[test]
    fn a_start_on_two_agreeing_outliers_is_left_once_the_samples_agree_on_the_truth() {
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(p, PfConfig::default(), 5).unwrap();
        // The first two rolls are wild and agree: they settle the start.
        feed(&mut pf, [(0, 1.2), (1, 1.22)].into_iter());
        let started = pf.estimate().expect("started").euler_rad[0];
        assert!((started - 1.21).abs() < 0.1, "{started}");
        // The truth's samples then agree on another angle, and the filter ends there.
        feed(&mut pf, (2..6).zip([0.0, 0.02, -0.01, 0.01]));
        let roll = pf.estimate().unwrap().euler_rad[0];
        assert!(roll.abs() < 0.1, "{roll}");
    }

    #[test]
    fn a_long_run_of_scattered_outliers_neither_moves_nor_restarts_the_default_filter() {
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(p, PfConfig::default(), 6).unwrap();
        feed(&mut pf, (0..20).map(|k| (k, 0.0)));
        // Eight wild samples in a row, beyond the gate's six: three pairs of them agree
        // with each other, none with most of the nine remembered.
        let wild = [2.9, -1.1, 2.9, 2.5, -1.1, -1.3, 1.6, 1.65];
        feed(&mut pf, (20..).zip(wild));
        pf.update(&roll_sample(30, 0.0));
        assert_eq!(pf.health().reinits, 0);
        assert_eq!(pf.health().relocks, 0);
        assert!(pf.estimate().unwrap().euler_rad[0].abs() < 0.05);
    }

    #[test]
    fn a_diverged_filter_whose_samples_agree_at_rest_re_initialises_there() {
        // The innovations drift (the filter's rates are wrong), so no constant offset
        // explains them, but the vehicle's samples agree: six gated updates restart the
        // axis on them.
        let p = VehicleParams::default();
        let mut pf = ParticleFilter::new(p, PfConfig::default(), 7).unwrap();
        feed(&mut pf, (0..20).map(|k| (k, 0.0)));
        pf.adopt_axis(0, (-1.5, 0.01), (3.0, 0.01));
        feed(&mut pf, (20..26).map(|k| (k, 0.0)));
        assert!(pf.health().reinits >= 2, "{:?}", pf.health());
        assert!(pf.estimate().unwrap().euler_rad[0].abs() < 0.2);
    }

    #[test]
    fn a_run_of_outliers_does_not_restart_a_filter_matched_to_them() {
        let p = VehicleParams::default();
        let lik = NoiseSpec::Outliers {
            variance: 0.03,
            probability: 0.2,
            half_width: std::f64::consts::PI,
        };
        let cfg = PfConfig {
            angle_likelihood: lik,
            gate_count: 6,
            ..Default::default()
        };
        let mut pf = ParticleFilter::new(p, cfg, 4).unwrap();
        feed(&mut pf, (0..20).map(|k| (k, 0.0)));
        // Five wild samples in a row, then the truth again.
        feed(&mut pf, (20..).zip([2.5, -2.0, 3.0, -2.8, 1.9]));
        pf.update(&roll_sample(30, 0.0));
        assert_eq!(pf.health().reinits, 0);
        assert!(pf.estimate().unwrap().euler_rad[0].abs() < 0.05);
    }

    #[test]
    fn zero_particles_is_a_field_error() {
        let cfg = PfConfig {
            particles: 0,
            ..Default::default()
        };
        let e = ParticleFilter::new(VehicleParams::default(), cfg, 0).unwrap_err();
        assert_eq!(e.field, "particles");
    }
}
