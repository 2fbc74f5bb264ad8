//! # tern-estimate: attitude observers
//!
//! The autopilot never sees the true state: it sees [`Measurement`]s (noisy Euler angles
//! and gyro rates) and knows the motor forces it commanded. An [`Observer`] turns those
//! into the state estimate the controller uses:
//!
//! - [`ParticleFilter`]: the chapter's observer. Particles over the full state
//!   `[φ, θ, ψ, P, Q, R]` are propagated through the autopilot's own copy of the model
//!   with the known motor forces (RK4), weighted by a likelihood on the measured angles
//!   *and* the measured body rates, and resampled (systematic) when the effective sample
//!   size drops below a threshold, at the start of the next step (so the path from a
//!   measurement to the estimate carries the weighting alone; the estimate in between is
//!   the weighted mean before resampling). After each resampling a Liu-West kernel move
//!   (shrink toward the mean, then jitter with the cloud's own covariance) restores diversity
//!   without inflating the posterior's covariance: that is what lets the filter keep
//!   learning when the process noise is small, where a bootstrap filter degenerates and
//!   stalls. Roll and yaw are averaged on the circle.
//! - [`Ekf`]: the usual choice, an extended Kalman filter on the same 6-state model and
//!   inputs (covariance through the Jacobian of the RK4 step), plain or with a per-component
//!   chi-square gate that refuses outliers ([`EkfConfig::gated`]).
//! - [`PassThrough`]: the no-filter baseline. It takes each measurement as the state and
//!   predicts between samples with the same model (so a 10 Hz sensor does not become a
//!   zero-order hold inside a 100 rad/s loop).
//!
//! None starts from a scenario's true initial state. The PF and the EKFs start once each
//! angle is corroborated by two samples that agree (`start`): under Gaussian noise at the
//! second sample, with both in the estimate; a wild first sample is passed over. The
//! pass-through starts from the first. A PF or gated EKF that started on outliers that
//! happened to agree moves onto the angle its later samples agree on ([`relock_offset`]).
//! The gated EKF takes a gyro axis at its start only where the last two samples agree. In
//! both filters a restart of a rate from a run of gyro samples beyond the gate ([`GYRO_RUN`]
//! in the EKF, two in the PF) stands only where the two samples after it bear it out: two or
//! three spikes of the gyro's the same way are not taken for a turn. From the angles alone an
//! EKF with torque states whose torque is pinned down finds a torque that begins in flight by
//! the shape of the innovations it leaves ([`onset`]).
//!
//! Boundaries: no I/O, no clock, no thread of its own. The filter's randomness comes from a
//! ChaCha8 generator seeded by the caller, so a run is reproducible bit for bit, on any
//! number of threads: large clouds (from 1536 particles) are propagated in 1024-particle
//! chunks taken by whichever thread is free, and the chunks' partial sums are added in
//! chunk order. Which threads those are is the caller's choice, handed over as a
//! [`Threads`] ([`ParticleFilter::set_threads`]; the caller's own thread alone by default):
//! the simulator and the daemons hand over `tern-crew`'s helpers.
//!
//! ```
//! use tern_estimate::{Observer, ParticleFilter, PfConfig};
//! use tern_model::{Measurement, VehicleParams};
//! let mut pf = ParticleFilter::new(VehicleParams::default(), PfConfig::default(), 1).unwrap();
//! assert!(pf.estimate().is_none());
//! // The three angles alone, as the chapter's sensor measures them.
//! pf.update(&Measurement::angles_only(0, [0.1, 0.0, 0.0]));
//! // One sample might be an outlier: the filter starts once a second agrees.
//! assert!(pf.estimate().is_none());
//! pf.update(&Measurement::angles_only(20_000, [0.12, 0.01, -0.02]));
//! pf.predict([1.226; 4], 0.004);
//! assert!(pf.estimate().unwrap().is_finite());
//! ```

mod ekf;
pub mod onset;
mod particle;
mod passthrough;
mod relock;
mod start;

pub use ekf::{
    Ekf, EkfConfig, DEFAULT_BIAS_PROCESS_NM2_S, DEFAULT_BIAS_STD_NM,
    DEFAULT_GYRO_BIAS_PROCESS_NM2_S, DEFAULT_GYRO_BIAS_WALK_RAD2_S3, GYRO_RUN, INERTIA_SHARE_RANGE,
    MAX_INERTIA_STD,
};
pub use particle::{
    ParticleFilter, PfConfig, DEFAULT_RATE_VARIANCE_RAD2_S2, GYRO_FOLLOW_GATE_SIGMA, MAX_PARTICLES,
    PARALLEL_MIN_PARTICLES,
};
pub use passthrough::PassThrough;
pub use relock::relock_offset;
pub use start::{AnglePosterior, FIRST_ESTIMATE_SAMPLES};
pub use tern_model::Measurement;

use tern_model::State;

/// How an observer is doing, for telemetry and failsafes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ObserverHealth {
    /// Effective sample size at the last update, as a fraction of the particle count
    /// (1.0 for observers without particles).
    pub ess_fraction: f64,
    /// Innovation of the last update: measured minus predicted angles, rad (wrapped).
    pub innovation_rad: [f64; 3],
    /// Number of updates so far.
    pub updates: u64,
    /// Number of resamplings so far.
    pub resamples: u64,
    /// Number of re-initialisations from a measurement (after collapse or bad input).
    pub reinits: u64,
    /// Number of times an angle was moved onto the mode its recent samples agree on (an
    /// observer that had started on outliers that happened to agree).
    pub relocks: u64,
}

/// Where a filter's work may run besides the caller's thread: `share_out` calls `job` on the
/// caller's thread and on up to `helpers` more at once (`usize::MAX`: as many as there are),
/// and returns when every call has. A job shares its work out itself (each call takes work
/// until none is left), so how many threads come, and when, changes only the speed.
pub trait Threads: Sync {
    /// Runs `job` as above.
    fn share_out(&self, helpers: usize, job: &(dyn Fn() + Sync));
}

/// The caller's thread alone: the default [`Threads`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CallerOnly;

impl Threads for CallerOnly {
    fn share_out(&self, _helpers: usize, job: &(dyn Fn() + Sync)) {
        job();
    }
}

/// A state observer fed with known inputs and measurements.
pub trait Observer: Send {
    /// Short name for logs and tables (`"pf"`, `"raw"`).
    fn name(&self) -> &'static str;
    /// Propagates the estimate over `dt_s` seconds with the motor forces `forces_n` (N)
    /// that acted over that interval. Does nothing before the first measurement.
    fn predict(&mut self, forces_n: [f64; 4], dt_s: f64);
    /// Incorporates a measurement. A non-finite measurement is ignored.
    fn update(&mut self, m: &Measurement);
    /// The current estimate, `None` before the first measurement.
    fn estimate(&self) -> Option<State>;
    /// Health figures.
    fn health(&self) -> ObserverHealth;
    /// Forgets everything; the next measurement starts it again.
    fn reset(&mut self);
    /// The torque on the vehicle its model does not explain, as this observer estimates
    /// it, N·m (body frame): what a controller should cancel. Zeros for observers that do
    /// not estimate it.
    fn torque_bias_nm(&self) -> [f64; 3] {
        [0.0; 3]
    }
    /// Tells the observer of a torque beyond the motors' to propagate with, N·m (an
    /// unexplained torque another observer estimates). Ignored by observers that estimate
    /// their own or use none.
    fn set_extra_torque_nm(&mut self, _torque_nm: [f64; 3]) {}
    /// Tells the observer of the vehicle's inertia as a share of its model's, per axis
    /// (what another observer estimates: 1 where the model is right), to propagate with.
    /// A value that is not finite and positive is ignored, as it is by observers that
    /// estimate their own or use none.
    fn set_inertia_share(&mut self, _share: [f64; 3]) {}
    /// Restarts axis `k` (0 roll, 1 pitch, 2 yaw) around what another observer, whose model
    /// explains the flight better, estimates: the angle (rad) and body rate (rad/s), each
    /// with its standard deviation. Ignored by observers that cannot.
    fn adopt_axis(&mut self, _k: usize, _angle: (f64, f64), _rate: (f64, f64)) {}
    /// Hands over the threads its work may also run on ([`Threads`]). Ignored by observers
    /// with no work to share.
    fn set_threads(&mut self, _threads: &'static dyn Threads) {}
}

/// A run of gyro samples off the prediction the same way, extended by one sample: the
/// run's length with its sign (positive for a gyro above the prediction), or 0 where this
/// sample is inside the gate. A sample beyond the gate on the other side starts a run of
/// its own: a lone spike of the gyro's, either way, is no run.
pub(crate) fn extend_gyro_run(run: i32, beyond_gate: bool, above: bool) -> i32 {
    match (beyond_gate, above) {
        (false, _) => 0,
        (true, true) => run.max(0) + 1,
        (true, false) => run.min(0) - 1,
    }
}

/// The samples after a restart of a rate from the gyro that may still undo it, where they
/// read the rate nearer the state before the restart than the restart: two spikes of the
/// gyro's the same way, or three (at 50 Hz with 5 % spikes, `gyro-spikes` seed 5). The
/// first sample that bears the restart out counts it.
pub(crate) const RESTART_JUDGED_SAMPLES: u8 = 2;

/// A restart of rates from the gyro that the samples after it are to judge, in the EKF and
/// the PF: what the filter held before it (`before`, a state whose elements 3..6 are the body
/// rates, rad/s, propagated alongside the filter), the axes restarted, and how many samples
/// have borne the restart out so far ([`RESTART_JUDGED_SAMPLES`]). A turn the model missed
/// goes on, and the gyro reads the rate nearer the filter's; spikes of the gyro's are gone,
/// and it reads the rate nearer `before`: the filter goes back there.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PendingRestart<S> {
    pub(crate) before: S,
    pub(crate) axes: [bool; 3],
    borne: u8,
}

/// What a gyro sample says of a [`PendingRestart`].
pub(crate) enum Judged<S> {
    /// The sample reads every restarted rate nearer the state before: go back to it.
    Undone(S),
    /// The restart stands: `counted` axes to count now (at the first sample that bears it
    /// out), and the judgement still open, if any.
    Stands {
        counted: u64,
        pending: Option<PendingRestart<S>>,
    },
}

impl<S: std::ops::Index<usize, Output = f64>> PendingRestart<S> {
    /// A restart of the rates of `axes` from `before`, not yet judged.
    pub(crate) fn new(before: S, axes: [bool; 3]) -> Self {
        Self {
            before,
            axes,
            borne: 0,
        }
    }

    /// Whether no sample has borne it out yet (it is uncounted).
    pub(crate) fn is_fresh(&self) -> bool {
        self.borne == 0
    }

    /// Judges by the gyro sample `gyro_rad_s` (none: the restart stands), the filter's
    /// rates being `now_rad_s`.
    pub(crate) fn judge(self, gyro_rad_s: Option<[f64; 3]>, now_rad_s: [f64; 3]) -> Judged<S> {
        let restarted = (0..3).filter(|&j| self.axes[j]);
        let nearer_before = gyro_rad_s.is_some_and(|r| {
            restarted
                .clone()
                .all(|j| (r[j] - self.before[3 + j]).abs() < (r[j] - now_rad_s[j]).abs())
        });
        if nearer_before {
            return Judged::Undone(self.before);
        }
        let counted = if self.is_fresh() {
            restarted.count() as u64
        } else {
            0
        };
        let pending = (self.borne + 1 < RESTART_JUDGED_SAMPLES).then_some(Self {
            borne: self.borne + 1,
            ..self
        });
        Judged::Stands { counted, pending }
    }
}

/// The most a restart from the gyro moves an angle by, rad: beyond it (a long gap between
/// samples, a pitch near ±90°) the samples, not the guess, are to move it.
pub const MAX_MISSED_ROTATION_RAD: f64 = 0.5;

/// What the angles took in while the rates were missed by `rate_miss_times_run_rad` (body
/// frame, the rates' miss at the end of a run of samples times the run's length, rad), at
/// roll `phi` and pitch `theta`: half of it through `η̇ = W(φ, θ) ω` (the miss grew from
/// nothing over the run), each angle within ±[`MAX_MISSED_ROTATION_RAD`]; `None` where it is
/// not finite.
pub(crate) fn missed_rotation_rad(
    phi: f64,
    theta: f64,
    rate_miss_times_run_rad: [f64; 3],
) -> Option<[f64; 3]> {
    let e = euler_rates_of(phi, theta, rate_miss_times_run_rad)
        .map(|v| (0.5 * v).clamp(-MAX_MISSED_ROTATION_RAD, MAX_MISSED_ROTATION_RAD));
    e.iter().all(|v| v.is_finite()).then_some(e)
}

/// `W(φ, θ) ω`: the Euler angle rates of body rates `omega` (roll φ, pitch θ, rad),
/// `η̇ = W ω` (the spec's kinematics; singular at θ = ±90°, where the result is not finite).
fn euler_rates_of(phi: f64, theta: f64, omega: [f64; 3]) -> [f64; 3] {
    let (sp, cp) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let [p, q, r] = omega;
    [
        p + (q * sp + r * cp) * st / ct,
        q * cp - r * sp,
        (q * sp + r * cp) / ct,
    ]
}

/// `W(φ, θ)⁻¹ η̇`: the body rates of Euler angle rates `euler_rate` at roll `phi` and pitch
/// `theta` (rad), the inverse of [`euler_rates_of`]; defined at every attitude.
pub(crate) fn body_rates_of(phi: f64, theta: f64, euler_rate: [f64; 3]) -> [f64; 3] {
    let (sp, cp) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let [dphi, dtheta, dpsi] = euler_rate;
    [
        dphi - dpsi * st,
        dtheta * cp + dpsi * sp * ct,
        -dtheta * sp + dpsi * cp * ct,
    ]
}

/// An angle (or an angle difference) of axis `k` (0 roll, 1 pitch, 2 yaw), rad: wrapped to
/// ±π for roll and yaw, on the line for pitch.
pub(crate) fn wrap_axis(k: usize, angle_rad: f64) -> f64 {
    if k == 1 {
        angle_rad
    } else {
        tern_model::wrap_pi(angle_rad)
    }
}

/// The clock of the samples an observer took: the time of the newest, µs, and the spacing
/// of the last two, s (kept over a sample that is not newer; 0 until there are two).
pub(crate) fn sample_clock(last: Option<(u64, f64)>, time_us: u64) -> (u64, f64) {
    match last {
        Some((t, _)) if time_us > t => (time_us, (time_us - t) as f64 * 1e-6),
        Some((_, period_s)) => (time_us, period_s),
        None => (time_us, 0.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Level, a body rate is its Euler rate; rolled 90°, a pitch rate turns yaw (by 1/cos θ
    /// at pitch θ); the move is half the miss, held to its bound (at 90° pitch too).
    #[test]
    fn the_missed_rotation_is_half_the_miss_through_the_kinematics() {
        assert_eq!(
            missed_rotation_rad(0.0, 0.0, [0.2, -0.1, 0.04]),
            Some([0.1, -0.05, 0.02])
        );
        let theta = 0.6_f64;
        let e = missed_rotation_rad(std::f64::consts::FRAC_PI_2, theta, [0.0, 0.2, 0.0]).unwrap();
        assert!((e[0] - 0.1 * theta.tan()).abs() < 1e-12, "{e:?}");
        assert!(e[1].abs() < 1e-12, "{e:?}");
        assert!((e[2] - 0.1 / theta.cos()).abs() < 1e-12, "{e:?}");
        assert_eq!(
            missed_rotation_rad(0.0, 0.0, [5.0, -5.0, 0.0]),
            Some([MAX_MISSED_ROTATION_RAD, -MAX_MISSED_ROTATION_RAD, 0.0])
        );
        assert_eq!(missed_rotation_rad(0.0, 0.0, [f64::NAN, 0.0, 0.0]), None);
        let e = missed_rotation_rad(0.0, std::f64::consts::FRAC_PI_2, [0.0, 0.0, 0.2]).unwrap();
        assert!(
            e.iter().all(|v| v.abs() <= MAX_MISSED_ROTATION_RAD) && e[2] == MAX_MISSED_ROTATION_RAD,
            "{e:?}"
        );
    }

    #[test]
    fn body_rates_invert_the_euler_rates() {
        for &(phi, theta) in &[(0.0, 0.0), (0.5, 0.78), (-2.0, -1.2), (3.0, 0.3)] {
            let omega = [0.3, -0.7, 1.1];
            let back = body_rates_of(phi, theta, euler_rates_of(phi, theta, omega));
            for k in 0..3 {
                assert!(
                    (back[k] - omega[k]).abs() < 1e-12,
                    "{phi} {theta}: {back:?}"
                );
            }
        }
    }
}
