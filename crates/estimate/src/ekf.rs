//! The extended Kalman filter baseline, plain or gated.

use crate::{AnglePosterior, Observer, ObserverHealth};
use nalgebra::{Matrix6, SMatrix, SVector};

/// Length of the filter's state: `[φ, θ, ψ, P, Q, R, b_φ, b_θ, b_ψ, g_P, g_Q, g_R, j_x, j_y,
/// j_z]`: angles (rad), body rates (rad/s), the torque on the vehicle its model does not
/// explain (N·m), the gyro's bias (rad/s) and the vehicle's inertia as a share of the
/// model's, less one (dimensionless: the inertia is `J (1 + j)` axis by axis).
const N: usize = 15;
/// The filter's state.
type VecN = SVector<f64, N>;
/// Its covariance.
type MatN = SMatrix<f64, N, N>;
use serde::{Deserialize, Serialize};
use tern_model::{
    require_non_negative, require_positive, torques_from_forces, wrap_pi, Dynamics, FieldError,
    Measurement, NoiseSpec, State, VehicleParams,
};

/// The default spread of the unexplained torque the torque-bias companion starts from, N·m
/// (a centre of gravity 4 mm off the axis of Table 8.1's vehicle). Chosen by measurement
/// with the defaults below and the autopilot's significance switch: the nominal paper
/// flights unchanged bit for bit over 40 seeds, a 0.02 N·m torque on roll and pitch
/// tracked four times better than without.
pub const DEFAULT_BIAS_STD_NM: f64 = 0.02;

/// The default random walk of the unexplained torque, (N·m)²/s, from the angles alone.
pub const DEFAULT_BIAS_PROCESS_NM2_S: f64 = 1e-8;

/// The default random walk of the unexplained torque where the samples carry body rates,
/// (N·m)²/s: a gyro tells a torque from the noise within a few samples, and a looser walk
/// lets its estimate follow what the model misses in a manoeuvre. Measured over 40 seeds
/// of paper-1 at 10 Hz with a gyro, against [`DEFAULT_BIAS_PROCESS_NM2_S`]: a 0.02 N·m
/// torque on roll and pitch tracked 6-15 % better with it and 5-9 % better against it,
/// every model error at once 6-18 %, the steady roll error from +0.41 to -0.16 degree; the
/// torque-free flights within 1 % (the companion's torque never acts on them). From the angles
/// alone the same walk made the torque flights up to 12 % worse.
pub const DEFAULT_GYRO_BIAS_PROCESS_NM2_S: f64 = 1e-6;

/// A random walk for the gyro's bias where it is estimated, (rad/s)²/s: a drift of about
/// 0.002 rad/s (0.1 °/s) over a 20 s flight.
pub const DEFAULT_GYRO_BIAS_WALK_RAD2_S3: f64 = 2e-7;

/// Index of the first torque-bias state.
const TORQUE_BIAS: usize = 6;

/// Index of the first gyro-bias state.
const GYRO_BIAS: usize = 9;

/// Index of the first inertia state.
const INERTIA: usize = 12;

/// The largest spread of the inertia an EKF may start from (a share of the model's).
pub const MAX_INERTIA_STD: f64 = 1.0;

/// The range of the inertia share an EKF propagates with (a state beyond it is taken at its
/// nearer end).
pub const INERTIA_SHARE_RANGE: (f64, f64) = (0.25, 4.0);

/// Consecutive gyro samples of one axis beyond the gate, off the prediction the same way,
/// at which the gated EKF takes that axis's rate from the gyro, moves and widens its angles
/// by the rotation it missed, and starts the torque on that axis again from its initial
/// spread (where the torque and not the gyro's bias is estimated): a torque that begins
/// after the filter has pinned the torque down turns the vehicle faster than its random walk
/// lets the estimate follow, and the gate would refuse the gyro until the vehicle had
/// turned over. Two, not one: a lone spike of the gyro's does not restart the rate (with 5 %
/// of the gyro's samples uniform within ±1 rad/s one did, and cost three times the tracking
/// error). Two spikes the same way still make a run, so the two samples after a restart
/// judge it: where one reads the rate nearer the state before the restart (propagated
/// alongside) than the restart, the filter goes back to that state, and only a restart the
/// first sample after it bears out counts ([`Ekf::gyro_restarts`]). With those spikes the
/// default autopilot tracks 1.02 / 1.15 / 0.97 times nominal
/// (`sitl/scenarios/robust/gyro-spikes.toml`, 40 seeds). Measured on paper-1 with a gyro
/// and a 0.02 N·m torque on roll and pitch from 10 s
/// (`sitl/scenarios/robust/torque-late.toml`, `docs/science.md`, *Off the ideal*); the
/// other gyro flights of the tables there, checked over 40 seeds each, are the same bit for
/// bit with it and without (it never fires in them).
pub const GYRO_RUN: i32 = 2;

/// Samples per component kept for a robust restart.
const RECENT: usize = 9;

/// The share of its initial spread within which the torque counts as pinned down, and a
/// torque beginning in flight is looked for from the angles alone ([`crate::onset`]).
pub const ONSET_PINNED_SHARE: f64 = 0.1;

/// A torque found beginning in flight may be at most this many times the spread the torque
/// starts from ([`crate::onset`]).
pub const ONSET_MAX_SIGMA: f64 = 4.0;

/// Settings of the EKF. A table that names some of them (a scenario's `[autopilot.ekf]`)
/// takes the rest from [`EkfConfig::gated`], the autopilot's default, so that setting one
/// key does not take the gate away from `ekf_gated` (`ekf` ignores the gate anyway).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default = "EkfConfig::gated")]
pub struct EkfConfig {
    /// Variance of the measured angles, rad² (the total attitude noise: 0.03 in the paper).
    pub angle_variance_rad2: f64,
    /// Variance of the measured body rates, (rad/s)² (on samples that carry rates).
    pub rate_variance_rad2_s2: f64,
    /// Standard deviation of the body rates the filter starts from when a sample carries
    /// no rates, rad/s, around zero (or, on a restart, the rates estimated so far).
    pub initial_rate_std_rad_s: f64,
    /// Process noise on the angles, rad²/s.
    pub process_angle_rad2_s: f64,
    /// Process noise on the body rates, (rad/s)²/s.
    pub process_rate_rad2_s3: f64,
    /// Chi-square gate on each measured component's normalised innovation `y² / S`
    /// (one degree of freedom; 6.63 is the 99 % point). 0 disables gating: the plain EKF.
    pub gate_chi2: f64,
    /// When the smoothed fraction of gated samples of one component (smoothing factor 0.2
    /// per sample) exceeds this, the component is taken again with its uncertainty reset:
    /// the filter, not the sensor, is wrong. Outliers alone gate a fraction of samples,
    /// never most of them; a lock onto an outlier (say, the very first sample) gates
    /// nearly all. From the angles alone an angle restarts with its rate and torque state.
    pub gate_reset_fraction: f64,
    /// Longest RK4 step of the propagation, s.
    pub max_step_s: f64,
    /// Standard deviation of the unexplained roll torque the filter starts from, N·m,
    /// around zero (a centre of gravity off the axis, a bent arm, a model that is a little
    /// wrong); pitch and yaw start from the same spread of angular acceleration (this times
    /// their inertia over roll's). 0 (the default) estimates none. The autopilot's
    /// torque-bias companion sets it ([`DEFAULT_BIAS_STD_NM`]).
    pub initial_bias_std_nm: f64,
    /// Random walk of the unexplained torque, (N·m)²/s: how fast it may change.
    pub bias_process_nm2_s: f64,
    /// Standard deviation of the gyro's bias the filter starts from, rad/s, around zero
    /// (three states more: the measured rates are the body rates plus this bias, which
    /// only the angles can tell from a rate). 0 (the default) estimates none: the gyro's
    /// zero is taken for exact.
    pub initial_gyro_bias_std_rad_s: f64,
    /// Random walk of the gyro's bias, (rad/s)²/s (for example
    /// [`DEFAULT_GYRO_BIAS_WALK_RAD2_S3`]).
    pub gyro_bias_process_rad2_s3: f64,
    /// Standard deviation of the vehicle's inertia the filter starts from, as a share of
    /// the model's, around one (a model a little wrong: a battery moved, a payload). Three
    /// states more: the vehicle's inertia is the model's times `(1 + j)`, axis by axis, as
    /// the torques on it feel it (the motors', the drag's; the gyroscopic coupling keeps the
    /// model's ratios: `Dynamics::with_inertia_share`). 0 (the default) estimates none: the
    /// model's inertia is taken for exact. At most [`MAX_INERTIA_STD`].
    pub initial_inertia_std: f64,
    /// Random walk of the inertia share, 1/s (a share squared per second).
    pub inertia_process_1_s: f64,
    /// Whether the covariance is propagated once per sample: the mean at every step, the
    /// covariance at the next sample over all the steps since, through the Jacobian of the
    /// first of them (so between samples [`Ekf::covariance`] is the last sample's). At a
    /// control rate many times the sample rate this spares nearly all the Jacobian's
    /// propagations (18 per step with the torque states) and matrix products; the
    /// autopilot's torque-bias companion, which runs beside the observer, takes it. Off
    /// (every step) by default.
    pub jacobian_per_sample: bool,
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            angle_variance_rad2: 0.03,
            rate_variance_rad2_s2: 1e-4,
            initial_rate_std_rad_s: crate::particle::DEFAULT_INITIAL_RATE_STD_RAD_S,
            process_angle_rad2_s: 1e-8,
            process_rate_rad2_s3: 1e-6,
            gate_chi2: 0.0,
            gate_reset_fraction: 0.75,
            max_step_s: 0.005,
            initial_bias_std_nm: 0.0,
            bias_process_nm2_s: 0.0,
            initial_gyro_bias_std_rad_s: 0.0,
            gyro_bias_process_rad2_s3: 0.0,
            initial_inertia_std: 0.0,
            inertia_process_1_s: 0.0,
            jacobian_per_sample: false,
        }
    }
}

impl EkfConfig {
    /// The gated variant: a 99 % chi-square gate per component.
    pub fn gated() -> Self {
        Self {
            gate_chi2: 6.63,
            ..Self::default()
        }
    }

    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        require_positive("angle_variance_rad2", self.angle_variance_rad2)?;
        require_positive("rate_variance_rad2_s2", self.rate_variance_rad2_s2)?;
        require_positive("initial_rate_std_rad_s", self.initial_rate_std_rad_s)?;
        require_non_negative("process_angle_rad2_s", self.process_angle_rad2_s)?;
        require_non_negative("process_rate_rad2_s3", self.process_rate_rad2_s3)?;
        require_non_negative("gate_chi2", self.gate_chi2)?;
        if !(self.gate_reset_fraction > 0.0 && self.gate_reset_fraction <= 1.0) {
            return Err(FieldError::new(
                "gate_reset_fraction",
                format!("must be in (0, 1] (got {:?})", self.gate_reset_fraction),
            ));
        }
        require_non_negative("initial_bias_std_nm", self.initial_bias_std_nm)?;
        require_non_negative("bias_process_nm2_s", self.bias_process_nm2_s)?;
        require_non_negative(
            "initial_gyro_bias_std_rad_s",
            self.initial_gyro_bias_std_rad_s,
        )?;
        require_non_negative("gyro_bias_process_rad2_s3", self.gyro_bias_process_rad2_s3)?;
        require_non_negative("initial_inertia_std", self.initial_inertia_std)?;
        if self.initial_inertia_std > MAX_INERTIA_STD {
            return Err(FieldError::new(
                "initial_inertia_std",
                format!(
                    "must be at most {MAX_INERTIA_STD} (got {:?})",
                    self.initial_inertia_std
                ),
            ));
        }
        require_non_negative("inertia_process_1_s", self.inertia_process_1_s)?;
        tern_model::require_step("max_step_s", self.max_step_s)
    }
}

/// An EKF over `[φ, θ, ψ, P, Q, R]` on the same model and inputs as the particle filter,
/// and the torque its model does not explain (`b`, three states more, a random walk;
/// [`EkfConfig::initial_bias_std_nm`] 0 leaves it out), and the gyro's bias (`g`, three
/// more, a random walk; a measured rate is the rate plus `g`;
/// [`EkfConfig::initial_gyro_bias_std_rad_s`] 0 leaves it out): the mean is propagated by
/// RK4 with the known motor forces plus `b`, the covariance by the Jacobian of that very
/// step (central differences; or once per sample, [`EkfConfig::jacobian_per_sample`]), and
/// every sample is taken as scalar updates (exact for the diagonal measurement noise), each
/// optionally gated.
#[derive(Debug, Clone)]
pub struct Ekf {
    cfg: EkfConfig,
    model: VehicleParams,
    dynamics: Dynamics,
    x: Option<VecN>,
    p: MatN,
    health: ObserverHealth,
    /// Smoothed fraction of gated samples per component.
    gated_score: [f64; 6],
    /// Consecutive gated gyro samples per axis whose innovations had the same sign (negative
    /// for negative innovations), for a torque that began after the start ([`GYRO_RUN`]).
    gyro_run: [i32; 3],
    /// The time of the last sample taken, µs, and the spacing of the last two, s.
    last_sample: Option<(u64, f64)>,
    /// The last [`RECENT`] samples of each component, newest at `recent_at`.
    recent: [[f64; RECENT]; 6],
    recent_len: usize,
    recent_at: usize,
    /// Measurement components refused by the gate so far.
    gated_total: u64,
    /// Rates restarted from the gyro by a run of gated samples so far ([`GYRO_RUN`]), each
    /// counted once the sample after it has borne it out.
    gyro_restarts: u64,
    /// The state as it was before a restart from the gyro ([`GYRO_RUN`]), propagated
    /// alongside until the samples after it say which of the two the gyro bears out.
    before_restart: Option<crate::PendingRestart<VecN>>,
    /// The samples seen before the start.
    start: crate::start::Start,
    /// Recent angle innovations, for leaving a wrong mode (the gated filter only;
    /// [`crate::relock`]).
    innovations: crate::relock::Innovations,
    /// Recent angle innovations from the angles alone, for a torque that begins in flight
    /// ([`crate::onset`]).
    onset: crate::onset::Onset,
    /// Torques found beginning in flight from the angles alone so far ([`crate::onset`]).
    torque_onsets: u64,
    /// Torque beyond the motors' to propagate with, N·m ([`Observer::set_extra_torque_nm`]).
    extra_torque_nm: [f64; 3],
    /// The inertia share to propagate with, where it is not estimated here
    /// ([`Observer::set_inertia_share`]).
    inertia_share: [f64; 3],
    /// The Jacobian of the first step since the last sample, the step length it is for and
    /// the steps taken since, whose covariance waits for the next sample
    /// ([`EkfConfig::jacobian_per_sample`]).
    jacobian: Option<(MatN, f64, u32)>,
}

impl Ekf {
    /// An EKF using the model `model`.
    pub fn new(model: VehicleParams, cfg: EkfConfig) -> Result<Self, FieldError> {
        cfg.validate()?;
        model.validate().map_err(|e| e.within("model"))?;
        Ok(Self {
            cfg,
            model,
            dynamics: Dynamics::new(&model),
            x: None,
            p: MatN::zeros(),
            health: ObserverHealth {
                ess_fraction: 1.0,
                ..Default::default()
            },
            gated_score: [0.0; 6],
            gyro_run: [0; 3],
            last_sample: None,
            recent: [[0.0; RECENT]; 6],
            recent_len: 0,
            recent_at: 0,
            gated_total: 0,
            gyro_restarts: 0,
            before_restart: None,
            start: crate::start::Start::default(),
            innovations: crate::relock::Innovations::default(),
            onset: crate::onset::Onset::default(),
            torque_onsets: 0,
            extra_torque_nm: [0.0; 3],
            inertia_share: [1.0; 3],
            jacobian: None,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &EkfConfig {
        &self.cfg
    }

    /// Measurement components the gate has refused so far.
    pub fn gated(&self) -> u64 {
        self.gated_total
    }

    /// Rates restarted from the gyro by a run of gated samples so far ([`GYRO_RUN`]) that
    /// the sample after bore out: each a change the filter's model did not have, found in
    /// flight. A restart the next sample undoes (two spikes of the gyro's) does not count;
    /// one the sample after that undoes (three) stays counted.
    pub fn gyro_restarts(&self) -> u64 {
        self.gyro_restarts
    }

    /// Torques found beginning in flight from the angles alone so far ([`crate::onset`]):
    /// as [`Ekf::gyro_restarts`], a change the filter's model did not have.
    pub fn torque_onsets(&self) -> u64 {
        self.torque_onsets
    }

    /// The covariance of the estimate (rad², (rad/s)²), once initialised (with
    /// [`EkfConfig::jacobian_per_sample`], as of the last sample).
    pub fn covariance(&self) -> Option<Matrix6<f64>> {
        self.x.map(|_| self.p.fixed_view::<6, 6>(0, 0).into_owned())
    }

    /// The torque the model does not explain, as estimated, N·m (body frame; zeros before
    /// the start or when not estimated).
    pub fn torque_bias_nm(&self) -> [f64; 3] {
        self.x.map_or([0.0; 3], |x| [x[6], x[7], x[8]])
    }

    /// Sets the torque-bias random walk, (N·m)²/s, from the next step on (a negative or
    /// non-finite value is ignored).
    pub fn set_bias_process_nm2_s(&mut self, process_nm2_s: f64) {
        if process_nm2_s.is_finite() && process_nm2_s >= 0.0 {
            self.cfg.bias_process_nm2_s = process_nm2_s;
        }
    }

    /// The standard deviation of each torque-bias estimate, N·m (zeros before the start or
    /// when not estimated).
    pub fn torque_bias_std_nm(&self) -> [f64; 3] {
        match self.x {
            Some(_) => std::array::from_fn(|k| self.p[(6 + k, 6 + k)].max(0.0).sqrt()),
            None => [0.0; 3],
        }
    }

    fn measurement_variance(&self, k: usize) -> f64 {
        if k < 3 {
            self.cfg.angle_variance_rad2
        } else {
            self.cfg.rate_variance_rad2_s2
        }
    }

    /// Starts from `m` itself (a restart after a non-finite result).
    fn initialize(&mut self, m: &Measurement) {
        self.initialize_at(m.euler_rad, m);
    }

    /// Starts from a start's posteriors of the angles: their means and variances (every
    /// sample seen already in them), the rates of `m` (or what is known of them).
    fn initialize_from(&mut self, posteriors: &[AnglePosterior; 3], m: &Measurement) {
        self.initialize_at(posteriors.each_ref().map(AnglePosterior::mean), m);
        if self.cfg.gate_chi2 > 0.0 {
            // A rate whose last two samples disagree starts wide, for the next to settle.
            let doubts = self.start.doubtful_rates(self.cfg.rate_variance_rad2_s2);
            let r = self.cfg.rate_variance_rad2_s2;
            for (k, median) in doubts.into_iter().enumerate() {
                let last = m.rates_rad_s.map_or(f64::NAN, |w| w[k]);
                if let (Some(median), Some(x)) = (median, self.x.as_mut()) {
                    x[3 + k] = median - x[GYRO_BIAS + k];
                    self.forget_component(3 + k, r + (last - median).powi(2));
                }
            }
        }
        for (k, p) in posteriors.iter().enumerate() {
            self.p[(k, k)] = p.variance().max(1e-12);
            if k != 1 {
                if let Some(x) = self.x.as_mut() {
                    x[k] = wrap_pi(x[k]);
                }
            }
        }
        if !self.x.is_some_and(|x| x.iter().all(|v| v.is_finite())) {
            // Nothing a state can be made of (hostile samples): wait for better ones.
            self.x = None;
        }
    }

    /// The angle likelihood it judges a wrong mode by: the plain EKF's Gaussian, the gated
    /// one's Gaussian with a floor for what its gate would refuse (as the PF's default).
    fn robust_likelihood(&self) -> NoiseSpec {
        let v = self.cfg.angle_variance_rad2;
        if self.cfg.gate_chi2 > 0.0 {
            NoiseSpec::Outliers {
                variance: v,
                probability: crate::particle::DEFAULT_OUTLIER_SHARE,
                half_width: std::f64::consts::PI,
            }
        } else {
            NoiseSpec::gaussian(v)
        }
    }

    /// The angle likelihood its start weighs samples by: the robust one, with the floor a
    /// start allows for (as the PF's).
    fn start_likelihood(&self) -> NoiseSpec {
        crate::start::start_likelihood(&self.robust_likelihood())
    }

    /// Starts from the angles `centres`, the rates of `m` (or what is known of them).
    fn initialize_at(&mut self, centres: [f64; 3], m: &Measurement) {
        let rates_so_far = self.x.map_or([0.0; 3], |x| [x[3], x[4], x[5]]);
        // What was learnt of the gyro stays: a restart is the estimate's, not the gyro's.
        let gyro_bias = self.x.map_or([0.0; 3], |x| self.gyro_bias_of(&x));
        // So does what was learnt of the vehicle's inertia.
        let inertia = self
            .x
            .map_or([0.0; 3], |x| std::array::from_fn(|k| x[INERTIA + k]));
        let measured = m.rates_rad_s.is_some();
        let mut start = m.as_state_or(rates_so_far);
        start.euler_rad = centres;
        if measured {
            for k in 0..3 {
                start.rates_rad_s[k] -= gyro_bias[k];
            }
        }
        let s = start.to_array();
        self.x = Some(VecN::from_fn(|i, _| match i {
            0..=5 => s[i],
            GYRO_BIAS..INERTIA => gyro_bias[i - GYRO_BIAS],
            INERTIA.. => inertia[i - INERTIA],
            _ => 0.0,
        }));
        let rate0 = self.cfg.initial_rate_std_rad_s.powi(2);
        let b0 = self.gyro_bias_variance();
        let j0 = self.cfg.initial_inertia_std.powi(2);
        self.p = MatN::from_fn(|i, j| match (i == j, i) {
            (false, _) => 0.0,
            (true, 0..=2) => self.measurement_variance(i),
            (true, 3..=5) => rate0,
            (true, TORQUE_BIAS..GYRO_BIAS) => self.initial_bias_variance(i - TORQUE_BIAS),
            (true, GYRO_BIAS..INERTIA) => b0,
            (true, _) => j0,
        });
        if measured {
            for k in 0..3 {
                self.rate_from_gyro(k, self.measurement_variance(3 + k));
            }
        }
        self.gated_score = [0.0; 6];
        self.gyro_run = [0; 3];
        self.before_restart = None;
        self.recent_len = 0;
        for k in 0..3 {
            self.innovations.forget(k);
        }
    }

    /// The variance axis `k`'s torque starts from, (N·m)²: the same angular acceleration
    /// on every axis (a yaw torque as large as the roll one would be a much wilder one on
    /// the yaw axis's small inertia).
    fn initial_bias_variance(&self, k: usize) -> f64 {
        let inertia = self.model.inertia_kg_m2;
        self.cfg.initial_bias_std_nm.powi(2) * (inertia[k] / inertia[0]).powi(2)
    }

    /// The variance the gyro's bias starts from, (rad/s)² (0 where it is not estimated).
    fn gyro_bias_variance(&self) -> f64 {
        self.cfg.initial_gyro_bias_std_rad_s.powi(2)
    }

    /// The gyro's bias in state `x`, rad/s (zeros where it is not estimated).
    fn gyro_bias_of(&self, x: &VecN) -> [f64; 3] {
        std::array::from_fn(|k| x[GYRO_BIAS + k])
    }

    /// The gyro's bias as estimated, rad/s (`[P, Q, R]`; zeros before the start or when not
    /// estimated, [`EkfConfig::initial_gyro_bias_std_rad_s`]).
    pub fn gyro_bias_rad_s(&self) -> [f64; 3] {
        self.x.map_or([0.0; 3], |x| self.gyro_bias_of(&x))
    }

    /// Each torque-bias estimate were the vehicle's inertia the model's (the posterior
    /// conditioned on every inertia share at one, where they are estimated; else
    /// [`Ekf::torque_bias_nm`]), N·m: the torque a filter that takes the model's inertia
    /// for exact would estimate from the same samples, to first order. Its spread is
    /// [`Ekf::torque_bias_std_given_inertia_nm`].
    pub fn torque_bias_given_model_inertia_nm(&self) -> [f64; 3] {
        self.torque_bias_given_unit_shares_nm([true; 3])
    }

    /// Each torque-bias estimate given the inertia share at one on the axes `at_one` names
    /// (0 roll, 1 pitch, 2 yaw) and as estimated on the others, N·m: the torque that goes
    /// with a share of one on those axes (none named: [`Ekf::torque_bias_nm`]; all:
    /// [`Ekf::torque_bias_given_model_inertia_nm`]).
    pub fn torque_bias_given_unit_shares_nm(&self, at_one: [bool; 3]) -> [f64; 3] {
        let b = self.torque_bias_nm();
        let (Some(x), Some(gain)) = (self.x, self.torque_on_inertia(at_one)) else {
            return b;
        };
        let j = nalgebra::Vector3::from_fn(|k, _| x[INERTIA + k]);
        let shift = gain * j;
        std::array::from_fn(|k| {
            let v = b[k] - shift[k];
            if v.is_finite() {
                v
            } else {
                b[k]
            }
        })
    }

    /// The regression of the torque-bias states on the inertia states `at_one` names,
    /// `P_bs P_ss⁻¹` (zero columns for the others): what knowing those shares moves the
    /// torque by, per unit. None before the start, where the inertia is not estimated, no
    /// axis is named or that block of the covariance is singular.
    fn torque_on_inertia(&self, at_one: [bool; 3]) -> Option<nalgebra::Matrix3<f64>> {
        if self.x.is_none() || !self.has_inertia() || !at_one.contains(&true) {
            return None;
        }
        // The axes not named take no part: identity rows in the inverted block, no
        // correlation.
        let pss = nalgebra::Matrix3::from_fn(|r, c| match (at_one[r], at_one[c]) {
            (true, true) => self.p[(INERTIA + r, INERTIA + c)],
            _ if r == c => 1.0,
            _ => 0.0,
        });
        let pbs = nalgebra::Matrix3::from_fn(|r, c| {
            if at_one[c] {
                self.p[(TORQUE_BIAS + r, INERTIA + c)]
            } else {
                0.0
            }
        });
        pss.try_inverse().map(|inv| pbs * inv)
    }

    /// Per axis, the correlation of the torque-bias estimate with the inertia-share estimate
    /// (zeros before the start or where the inertia is not estimated). Near ±1 where the
    /// flight has not told the two apart (the motors' torque one way all along, as at the
    /// start of a manoeuvre: an inertia a little off and a torque explain the same
    /// acceleration); it falls once the motors' torque has changed enough.
    pub fn torque_bias_inertia_correlation(&self) -> [f64; 3] {
        if self.x.is_none() || !self.has_inertia() {
            return [0.0; 3];
        }
        std::array::from_fn(|k| {
            let (b, j) = (TORQUE_BIAS + k, INERTIA + k);
            let d = (self.p[(b, b)] * self.p[(j, j)]).sqrt();
            let r = self.p[(b, j)] / d;
            if r.is_finite() {
                r.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        })
    }

    /// The standard deviation of each torque-bias estimate were the inertia known (given
    /// the inertia states, where they are estimated; else [`Ekf::torque_bias_std_nm`]),
    /// N·m.
    pub fn torque_bias_std_given_inertia_nm(&self) -> [f64; 3] {
        let Some(gain) = self.torque_on_inertia([true; 3]) else {
            return self.torque_bias_std_nm();
        };
        let pbs = self.p.fixed_view::<3, 3>(TORQUE_BIAS, INERTIA);
        let given = gain * pbs.transpose();
        std::array::from_fn(|k| {
            let i = TORQUE_BIAS + k;
            (self.p[(i, i)] - given[(k, k)]).max(0.0).sqrt()
        })
    }

    /// The vehicle's inertia as a share of the model's, as estimated, per axis (ones before
    /// the start or when not estimated, [`EkfConfig::initial_inertia_std`]; within
    /// [`INERTIA_SHARE_RANGE`]).
    pub fn inertia_share(&self) -> [f64; 3] {
        self.x.map_or([1.0; 3], |x| inertia_share_of(&x.into()))
    }

    /// The standard deviation of each inertia-share estimate (zeros before the start or
    /// when not estimated).
    pub fn inertia_share_std(&self) -> [f64; 3] {
        match self.x {
            Some(_) => std::array::from_fn(|k| {
                let i = INERTIA + k;
                self.p[(i, i)].max(0.0).sqrt()
            }),
            None => [0.0; 3],
        }
    }

    /// Takes body rate `k` (of `[P, Q, R]`) from a gyro reading of variance `r`, forgetting
    /// what was known of it: the rate is the reading less the gyro's bias where that is
    /// estimated, so its covariance with every other state is the bias's negated and its
    /// variance `r` plus the bias's (what the bias is, the rate is not); otherwise just `r`.
    fn rate_from_gyro(&mut self, k: usize, r: f64) {
        let rate = 3 + k;
        self.forget_component(rate, r);
        if self.cfg.initial_gyro_bias_std_rad_s > 0.0 {
            let g = GYRO_BIAS + k;
            for j in (0..N).filter(|&j| j != rate) {
                self.p[(rate, j)] = -self.p[(g, j)];
                self.p[(j, rate)] = -self.p[(g, j)];
            }
            self.p[(rate, rate)] = r + self.p[(g, g)];
        }
    }

    /// Whether the torque is pinned down on every axis: its spread within
    /// [`ONSET_PINNED_SHARE`] of the one it started from. Only then is a torque beginning in
    /// flight looked for ([`crate::onset`]): before, the filter is still learning the torque
    /// there is, and its innovations while it does are not an onset's.
    fn torque_pinned(&self) -> bool {
        (0..3).all(|k| {
            let v = self.p[(TORQUE_BIAS + k, TORQUE_BIAS + k)];
            v < ONSET_PINNED_SHARE.powi(2) * self.initial_bias_variance(k)
        })
    }

    /// The largest angular acceleration a torque found beginning in flight may have, rad/s²:
    /// [`ONSET_MAX_SIGMA`] times the spread the torque starts from (the same acceleration
    /// on every axis).
    fn onset_max_accel(&self) -> f64 {
        ONSET_MAX_SIGMA * self.cfg.initial_bias_std_nm / self.model.inertia_kg_m2[0]
    }

    /// Takes a torque found beginning in flight ([`crate::onset`]) into state `x`: the
    /// angles' acceleration since the onset becomes a body torque (through the kinematics
    /// and the inertia), the rate it built up and the angle it moved are added, and their
    /// covariance starts again: the spreads of a start plus what the fit leaves open,
    /// correlated as the fit's one unknown per angle makes them.
    fn take_onset(&mut self, x: &mut VecN, f: &crate::onset::Found) {
        let (phi, theta) = (x[0], x[1]);
        let since = f.since_s;
        let share = if self.has_inertia() {
            inertia_share_of(&(*x).into())
        } else {
            self.inertia_share
        };
        let inertia: [f64; 3] = std::array::from_fn(|k| self.model.inertia_kg_m2[k] * share[k]);
        // Columns: what one rad/s² on angle j does to the state (angles, rates, torques).
        let column = |j: usize| -> [f64; 9] {
            let mut a = [0.0; 3];
            a[j] = 1.0;
            let w = crate::body_rates_of(phi, theta, a);
            let mut c = [0.0; 9];
            c[j] = 0.5 * since * since;
            for k in 0..3 {
                c[3 + k] = w[k] * since;
                c[6 + k] = w[k] * inertia[k];
            }
            c
        };
        let columns: [[f64; 9]; 3] = std::array::from_fn(column);
        let delta: [f64; 9] =
            std::array::from_fn(|i| (0..3).map(|j| columns[j][i] * f.accel_rad_s2[j]).sum());
        if !delta.iter().all(|d| d.is_finite()) {
            return;
        }
        for (i, d) in delta.iter().enumerate() {
            x[i] += d;
        }
        // The angles, rates and torques start again from the fit (their earlier confidence
        // is what the samples refused): the angles as known as one sample, the rates and
        // torques as open as at the start of a flight, each grown by what the fit leaves
        // open. A fit that is a little wrong is then corrected by the samples that follow.
        let r = self.cfg.angle_variance_rad2;
        let rate_var = self.cfg.initial_rate_std_rad_s.powi(2);
        let floor: [f64; 9] = std::array::from_fn(|k| match k {
            0..3 => r,
            3..6 => rate_var,
            _ => self.initial_bias_variance(k - TORQUE_BIAS),
        });
        for k in 0..TORQUE_BIAS + 3 {
            self.forget_component(k, 0.0);
        }
        for a in 0..9 {
            for b in 0..9 {
                let v: f64 = (0..3)
                    .map(|j| columns[j][a] * columns[j][b] * f.accel_var[j])
                    .sum();
                self.p[(a, b)] += v;
            }
        }
        for (k, v) in floor.iter().enumerate() {
            self.p[(k, k)] += v;
        }
        self.torque_onsets += 1;
        self.health.reinits += 1;
    }

    /// Forgets what was known of state component `k`: no correlation with the others, and
    /// `variance` (its value is kept).
    fn forget_component(&mut self, k: usize, variance: f64) {
        for j in 0..N {
            self.p[(k, j)] = 0.0;
            self.p[(j, k)] = 0.0;
        }
        self.p[(k, k)] = variance;
    }

    /// The medoid of the recent samples of component `k` (robust to a minority of
    /// outliers, unlike the sample that just tripped the gate; on the circle for roll
    /// and yaw).
    fn recent_median(&self, k: usize) -> f64 {
        let n = self.recent_len.max(1);
        tern_model::angle_medoid(self.recent[k][..n].iter().copied(), k == 0 || k == 2)
    }

    /// The Jacobian of the discrete step from `xa` under the motors' `torque` over `dt_s`,
    /// column by column by central differences, over the states that act on the vehicle
    /// ([`Ekf::acting`]; the others' columns are the identity's).
    fn jacobian_of_step(&self, xa: &[f64; N], torque: &[f64; 3], dt_s: f64) -> MatN {
        let mut f = MatN::identity();
        for j in self.acting() {
            let h = 1e-6 * (1.0 + xa[j].abs());
            let (mut plus, mut minus) = (*xa, *xa);
            plus[j] += h;
            minus[j] -= h;
            let (a, b) = (
                self.propagate(&plus, torque, dt_s),
                self.propagate(&minus, torque, dt_s),
            );
            for i in 0..N {
                f[(i, j)] = (a[i] - b[i]) / (2.0 * h);
            }
        }
        f
    }

    /// Whether the torque states are estimated.
    fn has_torque_bias(&self) -> bool {
        self.cfg.initial_bias_std_nm > 0.0
    }

    /// Whether the inertia states are estimated.
    fn has_inertia(&self) -> bool {
        self.cfg.initial_inertia_std > 0.0
    }

    /// The states the step's Jacobian has columns for: the angles and rates, and the torque
    /// and inertia states where they are estimated (the gyro's bias does not act on the
    /// vehicle: its block of the Jacobian is the identity).
    fn acting(&self) -> impl Iterator<Item = usize> {
        let bias = if self.has_torque_bias() { 3 } else { 0 };
        let inertia = if self.has_inertia() { 3 } else { 0 };
        (0..TORQUE_BIAS + bias).chain(INERTIA..INERTIA + inertia)
    }

    /// The process noise of one step of `dt_s` (each state's only where it is estimated).
    fn process_noise(&self, dt_s: f64) -> MatN {
        let bias_q = if self.has_torque_bias() {
            self.cfg.bias_process_nm2_s * dt_s
        } else {
            0.0
        };
        let inertia_q = if self.has_inertia() {
            self.cfg.inertia_process_1_s * dt_s
        } else {
            0.0
        };
        let gyro_q = if self.cfg.initial_gyro_bias_std_rad_s > 0.0 {
            self.cfg.gyro_bias_process_rad2_s3 * dt_s
        } else {
            0.0
        };
        MatN::from_fn(|i, j| match (i == j, i) {
            (false, _) => 0.0,
            (true, 0..=2) => self.cfg.process_angle_rad2_s * dt_s,
            (true, 3..=5) => self.cfg.process_rate_rad2_s3 * dt_s,
            (true, TORQUE_BIAS..GYRO_BIAS) => bias_q,
            (true, GYRO_BIAS..INERTIA) => gyro_q,
            (true, _) => inertia_q,
        })
    }

    /// With [`EkfConfig::jacobian_per_sample`]: takes the covariance over the steps since
    /// the last sample, `P ← Fⁿ P Fⁿᵀ + n Q` with `F` the Jacobian of the first of them
    /// (`n Q` for the sum of `Fⁱ Q Fⁱᵀ`: over a sample period the process noise barely
    /// moves through `F`), and forgets that Jacobian.
    fn propagate_covariance(&mut self) {
        let Some((f, dt_s, steps)) = self.jacobian.take() else {
            return;
        };
        if steps == 0 {
            return;
        }
        // Fⁿ by squaring.
        let (mut power, mut base, mut n) = (MatN::identity(), f, steps);
        while n > 0 {
            if n & 1 == 1 {
                power *= base;
            }
            base *= base;
            n >>= 1;
        }
        let p = power * self.p * power.transpose() + self.process_noise(dt_s) * steps as f64;
        if p.iter().all(|v| v.is_finite()) {
            self.p = 0.5 * (p + p.transpose());
        }
    }

    /// The state after `dt_s` under the motors' `torque` plus the extra torque it is told
    /// of and the state's own bias, on the vehicle of the state's own inertia where that is
    /// estimated.
    fn propagate(&self, x: &[f64; N], torque: &[f64; 3], dt_s: f64) -> [f64; N] {
        let n = (dt_s / self.cfg.max_step_s).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        let total: [f64; 3] =
            std::array::from_fn(|k| torque[k] + self.extra_torque_nm[k] + x[TORQUE_BIAS + k]);
        let own;
        let dynamics = if self.has_inertia() {
            own = self.dynamics.with_inertia_share(inertia_share_of(x));
            &own
        } else {
            &self.dynamics
        };
        let mut s = [x[0], x[1], x[2], x[3], x[4], x[5]];
        for _ in 0..n {
            s = dynamics.rk4_step_array(&s, &total, h);
        }
        let mut next = *x;
        next[..6].copy_from_slice(&s);
        next
    }
}

/// The inertia share in state `x`, held to [`INERTIA_SHARE_RANGE`] (ones where it is not
/// estimated: those states stay zero).
fn inertia_share_of(x: &[f64; N]) -> [f64; 3] {
    let (lo, hi) = INERTIA_SHARE_RANGE;
    std::array::from_fn(|k| {
        let s = 1.0 + x[INERTIA + k];
        if s.is_finite() {
            s.clamp(lo, hi)
        } else {
            1.0
        }
    })
}

impl Observer for Ekf {
    fn name(&self) -> &'static str {
        if self.cfg.gate_chi2 > 0.0 {
            "ekf_gated"
        } else {
            "ekf"
        }
    }

    fn predict(&mut self, forces_n: [f64; 4], dt_s: f64) {
        let Some(x) = self.x else { return };
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let torque = torques_from_forces(&self.model, forces_n);
        if !torque.iter().all(|t| t.is_finite()) {
            return;
        }
        let xa: [f64; N] = x.into();
        let next = self.propagate(&xa, &torque, dt_s);
        if let Some(before) = self.before_restart.as_ref().map(|p| p.before) {
            let mut b = VecN::from_column_slice(&self.propagate(&before.into(), &torque, dt_s));
            b[0] = wrap_pi(b[0]);
            b[2] = wrap_pi(b[2]);
            match self.before_restart.as_mut() {
                Some(p) if b.iter().all(|v| v.is_finite()) => p.before = b,
                _ => self.before_restart = None,
            }
        }
        let mut next = VecN::from_column_slice(&next);
        next[0] = wrap_pi(next[0]);
        next[2] = wrap_pi(next[2]);
        if !next.iter().all(|v| v.is_finite()) {
            return;
        }
        if self.cfg.jacobian_per_sample {
            // The mean now; the covariance at the next sample, through this Jacobian.
            match self.jacobian {
                Some((_, dt, _)) if dt == dt_s => {}
                _ => {
                    self.propagate_covariance();
                    let f = self.jacobian_of_step(&xa, &torque, dt_s);
                    self.jacobian = Some((f, dt_s, 0));
                }
            }
            if let Some((_, _, steps)) = self.jacobian.as_mut() {
                *steps += 1;
            }
            self.x = Some(next);
            return;
        }
        let f = self.jacobian_of_step(&xa, &torque, dt_s);
        let p = f * self.p * f.transpose() + self.process_noise(dt_s);
        if p.iter().all(|v| v.is_finite()) {
            self.x = Some(next);
            self.p = 0.5 * (p + p.transpose());
        }
    }

    fn update(&mut self, m: &Measurement) {
        if !m.is_valid() {
            return;
        }
        self.health.updates += 1;
        self.last_sample = Some(crate::sample_clock(self.last_sample, m.time_us));
        self.propagate_covariance();
        let robust = self.cfg.gate_chi2 > 0.0;
        let Some(mut x) = self.x else {
            self.innovations.wait(m.euler_rad);
            // Not before the angles' posterior has settled; it holds this sample already.
            if let Some(posteriors) = self.start.offer(m, &self.start_likelihood()) {
                self.initialize_from(&posteriors, m);
                if let Some(x) = self.x {
                    self.innovations.started([x[0], x[1], x[2]]);
                }
            }
            return;
        };
        if robust {
            // Started on the wrong mode: the recent samples agree on an angle away from
            // the filter's. Move it there, keeping its covariance.
            let e = std::array::from_fn(|k| crate::wrap_axis(k, m.euler_rad[k] - x[k]));
            let moves = self.innovations.push_and_look(e, &self.robust_likelihood());
            for (k, d) in moves.into_iter().enumerate() {
                if let Some(d) = d {
                    x[k] = crate::wrap_axis(k, x[k] + d);
                    self.gated_score[k] = 0.0;
                    self.health.relocks += 1;
                }
            }
        }
        let mut onset_taken = false;
        if robust && m.rates_rad_s.is_none() && self.has_torque_bias() && self.torque_pinned() {
            // From the angles alone: a torque that began after the filter had pinned its
            // torque down shows as innovations that grow as the square of the time since.
            let e = std::array::from_fn(|k| crate::wrap_axis(k, m.euler_rad[k] - x[k]));
            let t_s = m.time_us as f64 * 1e-6;
            let r = self.cfg.angle_variance_rad2;
            let sd = std::array::from_fn(|k| (self.p[(k, k)] + r).max(0.0).sqrt());
            if let Some(f) = self.onset.push_and_look(
                t_s,
                e,
                sd,
                &self.robust_likelihood(),
                self.onset_max_accel(),
            ) {
                self.take_onset(&mut x, &f);
                onset_taken = true;
            }
        }
        let z = m.as_state_or([f64::NAN; 3]).to_array();
        if let Some(p) = self.before_restart.take() {
            // The samples after a restart from the gyro say which it was: the filter goes
            // back to the state before (its covariance, grown by the restart, kept) where
            // one reads the rates nearer it ([`crate::PendingRestart`]). A restart is
            // counted once the first sample after it bears it out; a spike there too (a
            // third the same way) is undone by the next.
            match p.judge(m.rates_rad_s, [x[3], x[4], x[5]]) {
                crate::Judged::Undone(before) => x = before,
                crate::Judged::Stands { counted, pending } => {
                    self.gyro_restarts += counted;
                    self.before_restart = pending;
                }
            }
        }
        let components = if m.rates_rad_s.is_some() { 6 } else { 3 };
        self.recent_at = (self.recent_at + 1) % RECENT;
        for (k, zk) in z.iter().enumerate() {
            self.recent[k][self.recent_at] = *zk;
        }
        self.recent_len = (self.recent_len + 1).min(RECENT);
        self.health.innovation_rad = std::array::from_fn(|k| wrap_pi(z[k] - x[k]));
        let gyro_bias = self.cfg.initial_gyro_bias_std_rad_s > 0.0;
        // The body rotation each rate restarted from the gyro missed, rad ([`GYRO_RUN`]).
        let mut missed_rad = [0.0; 3];
        for k in 0..components {
            if onset_taken && k < 3 {
                // The onset's fit has this sample's angles in already (the newest it fitted,
                // or left out as an outlier): taken again they would count twice, and an
                // outlier among them, met with the restart's wide spread, would carry the
                // rates away.
                continue;
            }
            let r = self.measurement_variance(k);
            // A measured rate is the rate plus the gyro's bias, where that is estimated:
            // H = e_k + e_b.
            let b = (gyro_bias && k >= 3).then_some(GYRO_BIAS + k - 3);
            let predicted = x[k] + b.map_or(0.0, |b| x[b]);
            let y = if k == 0 || k == 2 {
                wrap_pi(z[k] - predicted)
            } else {
                z[k] - predicted
            };
            let ph: VecN = match b {
                Some(b) => self.p.column(k) + self.p.column(b),
                None => self.p.column(k).into_owned(),
            };
            let s = ph[k] + b.map_or(0.0, |b| ph[b]) + r;
            let gated = self.cfg.gate_chi2 > 0.0 && y * y / s > self.cfg.gate_chi2;
            self.gated_score[k] = 0.8 * self.gated_score[k] + if gated { 0.2 } else { 0.0 };
            if k >= 3 {
                let run = self.gyro_run[k - 3];
                self.gyro_run[k - 3] = crate::extend_gyro_run(run, gated, y > 0.0);
            }
            if gated {
                self.gated_total += 1;
                if b.is_none()
                    && k >= 3
                    && self.has_torque_bias()
                    && self.gyro_run[k - 3].abs() >= GYRO_RUN
                {
                    // The gyro has read the rate the same way off the prediction, beyond the
                    // gate, sample after sample: the vehicle turns under a torque that began
                    // after the filter had pinned the torque down. The rate is the gyro's, and
                    // the torque on it starts again from its initial spread around the value
                    // it had, so that the next samples move it; else the rate runs off again.
                    self.health.reinits += 1;
                    match &mut self.before_restart {
                        // Another axis of this sample's restart.
                        Some(p) if p.is_fresh() => p.axes[k - 3] = true,
                        // A new restart replaces one still being judged.
                        _ => {
                            let mut axes = [false; 3];
                            axes[k - 3] = true;
                            self.before_restart = Some(crate::PendingRestart::new(x, axes));
                        }
                    }
                    // The rate's miss now times the run's length: what the angles took in
                    // over the run is about half of it (the miss grew from nothing).
                    let run_s = GYRO_RUN as f64 * self.last_sample.map_or(0.0, |(_, p)| p);
                    missed_rad[k - 3] = (z[k] - x[k]) * run_s;
                    x[k] = z[k];
                    self.rate_from_gyro(k - 3, r);
                    self.forget_component(TORQUE_BIAS + k - 3, self.initial_bias_variance(k - 3));
                    self.gyro_run[k - 3] = 0;
                    self.gated_score[k] = 0.0;
                    continue;
                }
                if self.gated_score[k] <= self.cfg.gate_reset_fraction {
                    continue;
                }
                // The filter has been refusing this component for a while: it is the
                // estimate that is off. Restart it from the median of the recent samples
                // (not from this one, which tripped the gate and may well be an outlier)
                // and forget what we knew of it.
                self.health.reinits += 1;
                x[k] = self.recent_median(k) - b.map_or(0.0, |b| x[b]);
                if k < 3 {
                    self.innovations.forget(k);
                    self.forget_component(k, r);
                } else {
                    self.rate_from_gyro(k - 3, r);
                }
                if k < 3 && components == 3 {
                    // From the angles alone, what carried this angle away is its rate (or
                    // the torque on it), estimated with a confidence the samples have just
                    // refused: both start again from their initial spread, around the
                    // values they had, or the angle runs off again at once.
                    self.forget_component(3 + k, self.cfg.initial_rate_std_rad_s.powi(2));
                    if self.has_torque_bias() {
                        self.forget_component(TORQUE_BIAS + k, self.initial_bias_variance(k));
                    }
                }
                self.gated_score[k] = 0.0;
                continue;
            }
            // Scalar update with H = e_k (+ e_b); Joseph-equivalent symmetric form.
            let gain = ph / s;
            x += gain * y;
            self.p -= gain * ph.transpose();
            self.p = 0.5 * (self.p + self.p.transpose());
        }
        if missed_rad.iter().any(|&m| m != 0.0) {
            // The angles took the missed rotation in, through η̇ = W(φ, θ) ω: half the
            // rate's miss times the run, known to about as much again. They move there,
            // and their covariance grows by its outer product, so that the next samples
            // move them on.
            if let Some(e) = crate::missed_rotation_rad(x[0], x[1], missed_rad) {
                for i in 0..3 {
                    x[i] += e[i];
                    for j in 0..3 {
                        self.p[(i, j)] += e[i] * e[j];
                    }
                }
            }
        }
        x[0] = wrap_pi(x[0]);
        x[2] = wrap_pi(x[2]);
        if x.iter().all(|v| v.is_finite()) {
            self.x = Some(x);
        } else {
            self.health.reinits += 1;
            self.initialize(m);
        }
    }

    fn estimate(&self) -> Option<State> {
        self.x
            .map(|x| State::from_array([x[0], x[1], x[2], x[3], x[4], x[5]]))
    }

    fn torque_bias_nm(&self) -> [f64; 3] {
        Ekf::torque_bias_nm(self)
    }

    fn set_extra_torque_nm(&mut self, torque_nm: [f64; 3]) {
        // One that estimates its own has it in its state already.
        if !self.has_torque_bias() && torque_nm.iter().all(|t| t.is_finite()) {
            self.extra_torque_nm = torque_nm;
        }
    }

    fn set_inertia_share(&mut self, share: [f64; 3]) {
        if !self.has_inertia()
            && share.iter().all(|s| s.is_finite() && *s > 0.0)
            && share != self.inertia_share
        {
            self.inertia_share = share;
            self.dynamics = Dynamics::new(&self.model).with_inertia_share(share);
        }
    }

    fn health(&self) -> ObserverHealth {
        self.health
    }

    fn reset(&mut self) {
        self.x = None;
        self.jacobian = None;
        self.before_restart = None;
        self.start.clear();
        self.innovations.clear();
        self.onset.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn on_a_linear_axis_the_covariance_matches_the_kalman_closed_form() {
        // Hover, no torque, no drag effect at rest: the roll axis is a double integrator
        // observed directly. With zero process noise and a static state, the posterior
        // variance of the angle after k samples of variance r is r / k (and the rate's
        // likewise): the information adds up.
        let mut cfg = EkfConfig {
            process_angle_rad2_s: 0.0,
            process_rate_rad2_s3: 0.0,
            ..Default::default()
        };
        cfg.angle_variance_rad2 = 0.03;
        let p = VehicleParams::default();
        let mut ekf = Ekf::new(p, cfg).unwrap();
        let m = Measurement {
            time_us: 0,
            euler_rad: [0.0; 3],
            rates_rad_s: Some([0.0; 3]),
        };
        for _ in 0..10 {
            ekf.update(&m);
        }
        let cov = ekf.covariance().unwrap();
        assert!((cov[(0, 0)] - 0.03 / 10.0).abs() < 1e-12, "{}", cov[(0, 0)]);
        assert!((cov[(3, 3)] - 1e-4 / 10.0).abs() < 1e-15);
    }

    /// An EKF on the default vehicle, started on one sample of a vehicle level at rest.
    fn started_at_rest(cfg: EkfConfig) -> Ekf {
        let mut ekf = Ekf::new(VehicleParams::default(), cfg).unwrap();
        ekf.update(&Measurement {
            time_us: 0,
            euler_rad: [0.0; 3],
            rates_rad_s: Some([0.0; 3]),
        });
        ekf
    }

    #[test]
    fn the_propagated_covariance_grows_as_a_double_integrator() {
        // At rest the roll axis is η' = ω (W = I at level): over dt the angle variance
        // becomes P_ηη + 2 dt P_ηω + dt² P_ωω (+ the rotational drag's small effect).
        let p = VehicleParams::default();
        let cfg = EkfConfig {
            process_angle_rad2_s: 0.0,
            process_rate_rad2_s3: 0.0,
            ..Default::default()
        };
        let mut ekf = started_at_rest(cfg);
        let dt = 0.1;
        ekf.predict([p.hover_thrust_n() / 4.0; 4], dt);
        let cov = ekf.covariance().unwrap();
        let expect = 0.03 + dt * dt * 1e-4;
        assert!(
            (cov[(0, 0)] - expect).abs() / expect < 1e-3,
            "{}",
            cov[(0, 0)]
        );
        assert!(cov[(0, 3)] > 0.0, "angle and rate become correlated");
    }

    /// A vehicle hovering level at rest under a gyro whose zero is off. With the gyro-bias
    /// states the filter learns the bias from the angles, which show no rate, and its
    /// angles are as good as from an exact gyro: after k samples at rest the angle's
    /// variance is σ²/k, so over samples 200..299 the RMS is
    /// `sqrt(σ² ln(300/200) / 100)` ≈ 0.011 rad. The bias is known to about 0.0013 rad/s
    /// after 30 s (the angles pin the rate to `σ sqrt(12 / (f T³))` ≈ 0.0012 rad/s, the
    /// gyro the rate plus bias to 0.01 / sqrt(300)). Without them the gyro's pull and the
    /// model's damping fight, and the angles drift: twice the error.
    #[test]
    fn a_gyro_whose_zero_is_off_is_learnt_from_the_angles() {
        let p = VehicleParams::default();
        let bias = [0.05, -0.03, 0.02];
        let s2 = 0.03;
        let fly = |gyro_bias_std: f64| {
            let mut ekf = Ekf::new(
                p,
                EkfConfig {
                    initial_gyro_bias_std_rad_s: gyro_bias_std,
                    ..Default::default()
                },
            )
            .unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let angle = Normal::new(0.0, f64::sqrt(s2)).unwrap();
            let gyro = Normal::new(0.0, 0.01).unwrap();
            let mut late_sq = 0.0;
            for k in 0..300u64 {
                if k > 0 {
                    ekf.predict([p.hover_thrust_n() / 4.0; 4], 0.1);
                }
                ekf.update(&Measurement {
                    time_us: k * 100_000,
                    euler_rad: std::array::from_fn(|_| angle.sample(&mut rng)),
                    rates_rad_s: Some(std::array::from_fn(|i| bias[i] + gyro.sample(&mut rng))),
                });
                if k >= 200 {
                    let e = ekf.estimate().unwrap().euler_rad;
                    late_sq += e.iter().map(|a| a * a).sum::<f64>() / 3.0;
                }
            }
            (ekf, (late_sq / 100.0).sqrt())
        };
        let closed_form = (s2 * 1.5f64.ln() / 100.0).sqrt();
        let (with, rms) = fly(0.1);
        assert!(
            (0.6..1.5).contains(&(rms / closed_form)),
            "{rms} vs {closed_form}"
        );
        let learnt = with.gyro_bias_rad_s();
        for k in 0..3 {
            let sd = with.p[(GYRO_BIAS + k, GYRO_BIAS + k)].sqrt();
            assert!((0.0005..0.003).contains(&sd), "axis {k}: {sd}");
            assert!(
                (learnt[k] - bias[k]).abs() < 4.0 * sd,
                "axis {k}: {learnt:?}"
            );
        }
        let (without, drifted) = fly(0.0);
        assert_eq!(without.gyro_bias_rad_s(), [0.0; 3]);
        assert!(drifted > 1.5 * rms, "{drifted} vs {rms}");
    }

    /// Motor forces about the hover split that give the body torques `torque_nm` on `p`.
    fn forces_for(p: &VehicleParams, torque_nm: [f64; 3]) -> [f64; 4] {
        let h = p.hover_thrust_n() / 4.0;
        let (l, d) = (p.arm_length_m, p.drag_thrust_ratio_m);
        let [x, y, z] = torque_nm;
        [
            h - y / (2.0 * l) + z / (4.0 * d),
            h - x / (2.0 * l) - z / (4.0 * d),
            h + y / (2.0 * l) + z / (4.0 * d),
            h + x / (2.0 * l) - z / (4.0 * d),
        ]
    }

    /// Flies `ekf` on samples of `truth` every 0.1 s, `samples` of them: the angles with
    /// noise of variance 0.03 rad², the rates with a gyro's of 0.01 rad/s (seeded by
    /// `seed`). Between sample `k − 1` and `k` the motors give the torque `motors_nm(k)`
    /// (the forces the filter is told of) and the vehicle feels `disturbance_nm(k)` besides;
    /// `after(k, ekf)` sees the filter once it has taken sample `k`.
    fn fly_sampled(
        ekf: &mut Ekf,
        truth: &Dynamics,
        seed: u64,
        samples: u64,
        motors_nm: impl Fn(u64) -> [f64; 3],
        disturbance_nm: impl Fn(u64) -> [f64; 3],
        mut after: impl FnMut(u64, &Ekf),
    ) {
        let p = ekf.model;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let angle = Normal::new(0.0, f64::sqrt(0.03)).unwrap();
        let gyro = Normal::new(0.0, 0.01).unwrap();
        let mut x = State::default();
        for k in 0..samples {
            if k > 0 {
                ekf.predict(forces_for(&p, motors_nm(k)), 0.1);
            }
            ekf.update(&Measurement {
                time_us: k * 100_000,
                euler_rad: std::array::from_fn(|i| x.euler_rad[i] + angle.sample(&mut rng)),
                rates_rad_s: Some(std::array::from_fn(|i| {
                    x.rates_rad_s[i] + gyro.sample(&mut rng)
                })),
            });
            after(k, ekf);
            // The next interval's forces act on the truth from here.
            let motors = torques_from_forces(&p, forces_for(&p, motors_nm(k + 1)));
            let disturbance = disturbance_nm(k + 1);
            let torque = std::array::from_fn(|i| motors[i] + disturbance[i]);
            for _ in 0..100 {
                x = truth.rk4_step(&x, torque, 0.001);
            }
        }
    }

    /// On a vehicle whose inertia is 1.25 times its model's, rocked by torques that change
    /// sign every half second, an EKF with the inertia states learns the share from a gyro:
    /// within four of its own standard deviations of the truth on every axis, and those
    /// under 0.05; without the states it stays at one.
    #[test]
    fn an_inertia_the_model_has_wrong_is_learnt_from_a_gyro() {
        let p = VehicleParams::default();
        let truth_share = [1.25; 3];
        let truth = Dynamics::new(&p.with_inertia_share(truth_share));
        let torque_nm = [0.01, -0.01, 0.002];
        assert_eq!(
            torques_from_forces(&p, forces_for(&p, torque_nm)).map(|t| (t * 1e9).round()),
            torque_nm.map(|t| (t * 1e9).round())
        );
        let fly = |inertia_std: f64| {
            let mut ekf = Ekf::new(
                p,
                EkfConfig {
                    initial_inertia_std: inertia_std,
                    ..Default::default()
                },
            )
            .unwrap();
            // +, then -, +, ... from a quarter period in: the rates swing about zero.
            let motors_nm = |k: u64| {
                let sign = if ((k + 2) / 5).is_multiple_of(2) {
                    1.0
                } else {
                    -1.0
                };
                torque_nm.map(|t| sign * t)
            };
            fly_sampled(
                &mut ekf,
                &truth,
                11,
                100,
                motors_nm,
                |_| [0.0; 3],
                |_, _| {},
            );
            ekf
        };
        let with = fly(0.3);
        let (share, sd) = (with.inertia_share(), with.inertia_share_std());
        for k in 0..3 {
            assert!(sd[k] < 0.05, "axis {k}: {sd:?}");
            assert!(
                (share[k] - truth_share[k]).abs() < 4.0 * sd[k],
                "axis {k}: {share:?} ± {sd:?}"
            );
        }
        assert_eq!(fly(0.0).inertia_share(), [1.0; 3]);
    }

    /// Under a torque the model does not know and motors held one way (the start of a
    /// manoeuvre, where an inertia error and a torque look alike), an EKF with inertia
    /// states splits the unexplained acceleration between the two; its torque given the
    /// model's inertia is what a filter without the inertia states estimates from the same
    /// samples (to first order: within 5 % of the torque, and closer than the joint
    /// estimate), and its spread given the inertia is that filter's spread (within 5 %).
    /// Without the states both are the torque's own, exactly.
    #[test]
    fn the_torque_given_the_model_s_inertia_is_a_filter_without_inertia_states() {
        let p = VehicleParams::default();
        let truth = Dynamics::new(&p);
        let disturbance_nm = [-0.02, -0.02, 0.0];
        let motors_nm = [0.2, 0.2, 0.02];
        let fly = |inertia_std: f64| {
            let mut ekf = Ekf::new(
                p,
                EkfConfig {
                    initial_bias_std_nm: 0.02,
                    initial_inertia_std: inertia_std,
                    ..Default::default()
                },
            )
            .unwrap();
            fly_sampled(
                &mut ekf,
                &truth,
                5,
                3,
                |_| motors_nm,
                |_| disturbance_nm,
                |_, _| {},
            );
            ekf
        };
        let (with, without) = (fly(0.1), fly(0.0));
        let (given, alone) = (
            with.torque_bias_given_model_inertia_nm(),
            without.torque_bias_nm(),
        );
        let (sd_given, sd_alone) = (
            with.torque_bias_std_given_inertia_nm(),
            without.torque_bias_std_nm(),
        );
        for k in 0..2 {
            // The joint estimate gives the inertia a share of the deficit; the conditioned
            // one takes it back.
            let joint = with.torque_bias_nm()[k];
            assert!(
                (given[k] - alone[k]).abs() < 0.05 * disturbance_nm[k].abs(),
                "axis {k}: {given:?} vs {alone:?}"
            );
            assert!(
                (given[k] - alone[k]).abs() < 0.5 * (joint - alone[k]).abs(),
                "axis {k}: given {given:?}, joint {joint}, without the states {alone:?}"
            );
            assert!(
                (sd_given[k] / sd_alone[k] - 1.0).abs() < 0.05,
                "axis {k}: {sd_given:?} vs {sd_alone:?}"
            );
        }
        assert_eq!(without.torque_bias_given_model_inertia_nm(), alone);
        assert_eq!(without.torque_bias_std_given_inertia_nm(), sd_alone);
    }

    /// A torque that begins 5 s into a flight at rest, once the gated filter has pinned its
    /// torque states down near zero, is learnt from the gyro within a second: the first
    /// two readings of the turn fall outside the gate the same way ([`GYRO_RUN`]), and the
    /// rate and the torque start again from the gyro and the torque's initial spread. The
    /// gate alone would refuse the gyro for most of a second and leave the torque pinned.
    #[test]
    fn a_torque_that_begins_in_flight_is_learnt_from_a_gyro() {
        let p = VehicleParams::default();
        let truth = Dynamics::new(&p);
        let mut ekf = Ekf::new(
            p,
            EkfConfig {
                initial_bias_std_nm: 0.02,
                bias_process_nm2_s: DEFAULT_GYRO_BIAS_PROCESS_NM2_S,
                rate_variance_rad2_s2: 3e-3,
                ..EkfConfig::gated()
            },
        )
        .unwrap();
        let torque_nm = [0.01, -0.01, 0.0];
        let onset = 50;
        let mut before = None;
        fly_sampled(
            &mut ekf,
            &truth,
            4,
            onset + 10,
            |_| [0.0; 3],
            |k| if k > onset { torque_nm } else { [0.0; 3] },
            |k, ekf| {
                if k == onset {
                    before = Some((ekf.torque_bias_nm(), ekf.torque_bias_std_nm()));
                }
            },
        );
        let (b0, sd0) = before.unwrap();
        let b = ekf.torque_bias_nm();
        // The samples after the restart bore it out: a turn, counted.
        assert!(ekf.gyro_restarts() >= 1, "{}", ekf.gyro_restarts());
        for k in 0..2 {
            // Pinned down before: the torque to come is many spreads away.
            assert!(
                b0[k].abs() < 0.002 && torque_nm[k].abs() > 5.0 * sd0[k],
                "axis {k}: {b0:?} ± {sd0:?}"
            );
            assert!(
                (b[k] - torque_nm[k]).abs() < 0.3 * torque_nm[k].abs(),
                "axis {k}: {b:?} a second after {torque_nm:?} began"
            );
        }
    }

    /// From the angles alone: the gated EKF with torque states, the vehicle at rest and
    /// `torque_nm` from sample `onset` on (none if `None`), flown `samples` samples at
    /// 10 Hz; returns the filter.
    fn at_rest_from_the_angles(onset: Option<u64>, samples: u64, seed: u64) -> Ekf {
        let p = VehicleParams::default();
        let truth = Dynamics::new(&p);
        let mut ekf = Ekf::new(
            p,
            EkfConfig {
                initial_bias_std_nm: DEFAULT_BIAS_STD_NM,
                bias_process_nm2_s: DEFAULT_BIAS_PROCESS_NM2_S,
                ..EkfConfig::gated()
            },
        )
        .unwrap();
        let torque_nm = [0.02, 0.02, 0.0];
        let hover = forces_for(&p, [0.0; 3]);
        let motors = torques_from_forces(&p, hover);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let angle = Normal::new(0.0, f64::sqrt(0.03)).unwrap();
        let mut x = State::default();
        for k in 0..samples {
            if k > 0 {
                ekf.predict(hover, 0.1);
            }
            ekf.update(&Measurement {
                time_us: k * 100_000,
                euler_rad: std::array::from_fn(|i| x.euler_rad[i] + angle.sample(&mut rng)),
                rates_rad_s: None,
            });
            let on = onset.is_some_and(|o| k + 1 >= o);
            let torque = std::array::from_fn(|i| motors[i] + if on { torque_nm[i] } else { 0.0 });
            for _ in 0..100 {
                x = truth.rk4_step(&x, torque, 0.001);
            }
        }
        ekf
    }

    /// A torque that begins once the filter has pinned its torque down is found from the
    /// angles alone by the shape of its innovations ([`crate::onset`]) within a second and
    /// taken in, and two seconds on the filter has it within a third; without a torque
    /// nothing is found.
    #[test]
    fn a_torque_that_begins_in_flight_is_found_from_the_angles() {
        for seed in 0..4 {
            let before = at_rest_from_the_angles(None, 150, seed);
            assert!(before.torque_pinned(), "seed {seed}");
            assert_eq!(before.torque_onsets(), 0, "seed {seed}");
            let found = at_rest_from_the_angles(Some(150), 161, seed);
            assert_eq!(found.torque_onsets(), 1, "seed {seed}");
            let later = at_rest_from_the_angles(Some(150), 170, seed);
            let b = later.torque_bias_nm();
            for k in 0..2 {
                assert!(
                    (b[k] - 0.02).abs() < 0.02 / 3.0,
                    "seed {seed}, axis {k}: {b:?}"
                );
            }
            let quiet = at_rest_from_the_angles(None, 200, seed);
            assert_eq!(quiet.torque_onsets(), 0, "seed {seed}");
        }
    }

    /// The companion's EKF (gated, with torque states) on a vehicle at rest, the gyro at
    /// zero but for `spikes` (sample, roll rate read, rad/s): its roll rate and roll torque
    /// after `samples` samples, and its gyro restarts ([`Ekf::gyro_restarts`]).
    fn at_rest_with_gyro_spikes(spikes: &[(u64, f64)], samples: u64) -> (f64, f64, u64) {
        let mut ekf = Ekf::new(
            VehicleParams::default(),
            EkfConfig {
                initial_bias_std_nm: 0.02,
                bias_process_nm2_s: DEFAULT_GYRO_BIAS_PROCESS_NM2_S,
                ..EkfConfig::gated()
            },
        )
        .unwrap();
        let hover = forces_for(&ekf.model, [0.0; 3]);
        for k in 0..samples {
            if k > 0 {
                ekf.predict(hover, 0.1);
            }
            let roll_rate = spikes.iter().find(|s| s.0 == k).map_or(0.0, |s| s.1);
            ekf.update(&Measurement {
                time_us: k * 100_000,
                euler_rad: [0.0; 3],
                rates_rad_s: Some([roll_rate, 0.0, 0.0]),
            });
        }
        let x = ekf.estimate().unwrap();
        (
            x.rates_rad_s[0],
            ekf.torque_bias_nm()[0],
            ekf.gyro_restarts(),
        )
    }

    /// A start does not take a rate from a sample that disagrees with the one before: on a
    /// spike of the gyro's at the sample the filter starts on, its rate starts wide, the next
    /// samples settle it, and no torque is made of it. Started tight on the spike, the gate
    /// refused the true samples after it until a run of them restarted the rate.
    #[test]
    fn a_gyro_spike_at_the_start_is_not_taken_for_the_rate() {
        // Exact angles settle the start on the second sample (the first estimate's).
        let start = crate::start::FIRST_ESTIMATE_SAMPLES as u64 - 1;
        for spike_at in [start, start - 1] {
            let (rate, _, restarts) = at_rest_with_gyro_spikes(&[(spike_at, 0.5)], start + 2);
            assert!(rate.abs() < 0.05, "spike at {spike_at}: {rate} rad/s");
            assert_eq!(restarts, 0, "spike at {spike_at}");
            let (_, torque, _) = at_rest_with_gyro_spikes(&[(spike_at, 0.5)], start + 4);
            assert!(torque.abs() < 0.002, "spike at {spike_at}: {torque} N·m");
        }
    }

    /// Two gyro spikes the same way, beyond the gate, make a run and restart the rate, but
    /// the sample after them reads the rate nearer the state before the restart than the
    /// restart: the filter goes back to that state and counts no restart, whichever of the
    /// two spikes was the larger. Kept, the restart's tight rate refused the true samples
    /// after it, which restarted it once more, back, and its torque made a torque of the
    /// return (0.04 N·m).
    #[test]
    fn a_pair_of_gyro_spikes_is_not_taken_for_a_turn() {
        let k0 = 20;
        for pair in [[(k0, 0.8), (k0 + 1, 0.3)], [(k0, 0.3), (k0 + 1, 0.8)]] {
            let (rate, torque, restarts) = at_rest_with_gyro_spikes(&pair, k0 + 3);
            assert_eq!(restarts, 0, "{pair:?}");
            assert!(rate.abs() < 0.05, "{pair:?}: {rate} rad/s");
            assert!(torque.abs() < 0.002, "{pair:?}: {torque} N·m");
        }
        // Three the same way: the third bears the restart out (it is counted), the sample
        // after them undoes it.
        let three = [(k0, 0.8), (k0 + 1, 0.6), (k0 + 2, 0.5)];
        let (rate, torque, restarts) = at_rest_with_gyro_spikes(&three, k0 + 4);
        assert_eq!(restarts, 1);
        assert!(rate.abs() < 0.05, "{rate} rad/s");
        assert!(torque.abs() < 0.002, "{torque} N·m");
    }

    /// The torque and the inertia share are one explanation while the motors' torque is
    /// one way (their estimates' correlation near ±1 on the loaded axes, the torque given a
    /// unit share there that of the model's inertia), and two once it has reversed (the
    /// correlation well under the autopilot's 0.55). Conditioning on no axis is the joint
    /// estimate.
    #[test]
    fn a_torque_and_an_inertia_share_are_told_apart_once_the_motors_reverse() {
        let p = VehicleParams::default();
        let truth = Dynamics::new(&p);
        let mut ekf = Ekf::new(
            p,
            EkfConfig {
                initial_bias_std_nm: 0.02,
                initial_inertia_std: 0.1,
                ..Default::default()
            },
        )
        .unwrap();
        // One way for the first 0.3 s, then reversing every half second.
        let motors_nm = |k: u64| {
            let sign = if k < 3 || (k / 5).is_multiple_of(2) {
                1.0
            } else {
                -1.0
            };
            [0.2, 0.2, 0.0].map(|t| sign * t)
        };
        let mut after_one_way = None;
        fly_sampled(
            &mut ekf,
            &truth,
            9,
            60,
            motors_nm,
            |_| [0.0; 3],
            |k, ekf| {
                if k == 3 {
                    after_one_way = Some(ekf.torque_bias_inertia_correlation());
                }
            },
        );
        let one_way = after_one_way.unwrap();
        let reversed = ekf.torque_bias_inertia_correlation();
        for k in 0..2 {
            assert!(one_way[k].abs() > 0.8, "axis {k}: {one_way:?}");
            assert!(reversed[k].abs() < 0.3, "axis {k}: {reversed:?}");
        }
        assert_eq!(
            ekf.torque_bias_given_unit_shares_nm([false; 3]),
            ekf.torque_bias_nm()
        );
        assert_eq!(
            ekf.torque_bias_given_unit_shares_nm([true; 3]),
            ekf.torque_bias_given_model_inertia_nm()
        );
        let without = Ekf::new(p, EkfConfig::default()).unwrap();
        assert_eq!(without.torque_bias_inertia_correlation(), [0.0; 3]);
    }

    /// A rate taken from a gyro reading (a start, or a restart the gate forced) is the
    /// reading less the bias: the sum rate + bias is then exactly the reading, of its
    /// variance and correlated with nothing, and the covariance stays positive definite.
    #[test]
    fn a_rate_from_the_gyro_is_the_reading_less_the_bias() {
        let p = VehicleParams::default();
        let mut ekf = Ekf::new(
            p,
            EkfConfig {
                initial_gyro_bias_std_rad_s: 0.05,
                ..Default::default()
            },
        )
        .unwrap();
        for k in 0..30u64 {
            if k > 0 {
                ekf.predict([p.hover_thrust_n() / 4.0; 4], 0.1);
            }
            ekf.update(&Measurement {
                time_us: k * 100_000,
                euler_rad: [0.01 * k as f64, 0.0, 0.0],
                rates_rad_s: Some([0.02, 0.0, -0.01]),
            });
        }
        let r = 1e-4;
        ekf.rate_from_gyro(0, r);
        let (rate, g) = (3, GYRO_BIAS);
        let pp = ekf.p;
        let sum_var = pp[(rate, rate)] + 2.0 * pp[(rate, g)] + pp[(g, g)];
        assert!((sum_var - r).abs() < 1e-15, "{sum_var}");
        for j in (0..N).filter(|&j| j != rate && j != g) {
            assert!((pp[(rate, j)] + pp[(g, j)]).abs() < 1e-18, "state {j}");
        }
        // Over the states it carries (no torque states here).
        let carried = [0, 1, 2, 3, 4, 5, 9, 10, 11];
        let sub = nalgebra::SMatrix::<f64, 9, 9>::from_fn(|i, j| pp[(carried[i], carried[j])]);
        assert!(sub.cholesky().is_some(), "not positive definite");
    }

    #[test]
    fn the_torque_s_random_walk_is_the_one_set_last() {
        // The torque states are a random walk: between samples their variance grows by the
        // walk's rate times the time, whatever the vehicle does.
        let p = VehicleParams::default();
        let cfg = EkfConfig {
            initial_bias_std_nm: 0.02,
            bias_process_nm2_s: 1e-8,
            ..Default::default()
        };
        let mut ekf = started_at_rest(cfg);
        let var = |e: &Ekf| e.torque_bias_std_nm().map(|s| s * s);
        let hover = [p.hover_thrust_n() / 4.0; 4];
        let fly = |e: &mut Ekf| (0..250).for_each(|_| e.predict(hover, 0.004));
        let v0 = var(&ekf);
        fly(&mut ekf);
        let v1 = var(&ekf);
        ekf.set_bias_process_nm2_s(1e-6);
        fly(&mut ekf);
        let v2 = var(&ekf);
        ekf.set_bias_process_nm2_s(f64::NAN);
        ekf.set_bias_process_nm2_s(-1.0);
        fly(&mut ekf);
        let v3 = var(&ekf);
        for k in 0..3 {
            assert!((v1[k] - v0[k] - 1e-8).abs() < 1e-12, "{v0:?} -> {v1:?}");
            assert!((v2[k] - v1[k] - 1e-6).abs() < 1e-12, "{v1:?} -> {v2:?}");
            assert!((v3[k] - v2[k] - 1e-6).abs() < 1e-12, "{v2:?} -> {v3:?}");
        }
    }

    fn flight(cfg: EkfConfig, outliers: bool, seed: u64) -> f64 {
        let p = VehicleParams::default();
        let d = Dynamics::new(&p);
        let mut ekf = Ekf::new(p, cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 0.03f64.sqrt()).unwrap();
        let mut x = State::new([0.2, -0.1, 0.5], [0.0; 3]);
        let hover = p.hover_thrust_n() / 4.0;
        let mut sq = 0.0;
        let mut n = 0;
        for k in 0..2500 {
            let t = k as f64 * 0.004;
            let f = [
                hover - 0.05 * (0.7 * t).sin(),
                hover,
                hover + 0.05 * (0.7 * t).sin(),
                hover,
            ];
            if k % 25 == 0 {
                let mut a: [f64; 3] =
                    std::array::from_fn(|i| x.euler_rad[i] + noise.sample(&mut rng));
                if outliers && k % 125 == 0 {
                    a[0] += 2.0;
                }
                ekf.update(&Measurement {
                    time_us: k,
                    euler_rad: a,
                    rates_rad_s: Some(x.rates_rad_s),
                });
                if k > 1000 {
                    let e = wrap_pi(ekf.estimate().unwrap().euler_rad[0] - x.euler_rad[0]);
                    sq += e * e;
                    n += 1;
                }
            }
            ekf.predict(f, 0.004);
            x = d.rk4_step(&x, torques_from_forces(&p, f), 0.004);
        }
        (sq / n as f64).sqrt()
    }

    /// The covariance propagated once per sample (over the 25 control steps since, through
    /// the first one's Jacobian) tracks as propagating it every step does, with the torque
    /// states and a tight gyro: the mean roll error over eight flights within 10 % (measured
    /// 4 % above; single flights differ by up to a third either way).
    #[test]
    fn the_covariance_once_per_sample_tracks_as_every_step() {
        let per_step = EkfConfig {
            initial_bias_std_nm: DEFAULT_BIAS_STD_NM,
            bias_process_nm2_s: DEFAULT_BIAS_PROCESS_NM2_S,
            ..EkfConfig::gated()
        };
        let per_sample = EkfConfig {
            jacobian_per_sample: true,
            ..per_step
        };
        let (mut a, mut b) = (0.0, 0.0);
        for seed in 0..8 {
            let (x, y) = (
                flight(per_step, false, seed),
                flight(per_sample, false, seed),
            );
            assert!(x != y, "seed {seed}: the option changed nothing");
            a += x;
            b += y;
        }
        assert!((a - b).abs() < 0.1 * a, "per step {a}, per sample {b}");
    }

    #[test]
    fn the_gate_keeps_outliers_out_that_drag_the_plain_filter() {
        let (mut plain, mut gated, mut clean) = (0.0, 0.0, 0.0);
        for seed in 0..4 {
            clean += flight(EkfConfig::default(), false, seed);
            plain += flight(EkfConfig::default(), true, seed);
            gated += flight(EkfConfig::gated(), true, seed);
        }
        // Without outliers the EKF averages the 0.17 rad noise down by far.
        assert!(clean / 4.0 < 0.05, "clean {clean}");
        assert!(gated < 0.6 * plain, "gated {gated} vs plain {plain}");
    }

    #[test]
    fn the_gate_refuses_a_far_sample_and_counts_it_the_plain_filter_takes_it() {
        let p = VehicleParams::default();
        let at = |roll: f64| Measurement {
            time_us: 0,
            euler_rad: [roll, 0.0, 0.0],
            rates_rad_s: Some([0.0; 3]),
        };
        let mut gated = Ekf::new(p, EkfConfig::gated()).unwrap();
        let mut plain = Ekf::new(p, EkfConfig::default()).unwrap();
        for f in [&mut gated, &mut plain] {
            for _ in 0..10 {
                f.update(&at(0.0));
            }
            f.update(&at(2.0)); // 2 rad off: y²/S ≈ 4 / 0.033 ≫ 6.63
        }
        assert_eq!((gated.gated(), plain.gated()), (1, 0));
        assert!(gated.estimate().unwrap().euler_rad[0].abs() < 1e-6);
        assert!(plain.estimate().unwrap().euler_rad[0] > 0.1);
    }

    #[test]
    fn never_nan_on_hostile_measurements() {
        let p = VehicleParams::default();
        let mut ekf = Ekf::new(p, EkfConfig::gated()).unwrap();
        for (k, a) in [
            [0.0, 0.0, 0.0],
            [1e308, -1e308, 0.0],
            [f64::NAN, 0.0, 0.0],
            [1e6; 3],
        ]
        .iter()
        .cycle()
        .take(40)
        .enumerate()
        {
            ekf.update(&Measurement {
                time_us: k as u64,
                euler_rad: *a,
                rates_rad_s: Some([a[1], 1e9, -1e9]),
            });
            ekf.predict([1.0, 5.0, 0.0, 2.5], 0.1);
            // It may wait for samples that agree, never longer than the start's window
            // (checked at the end).
            if let Some(e) = ekf.estimate() {
                assert!(e.is_finite());
            }
        }
        assert!(ekf.estimate().is_some(), "it never started");
    }

    /// From the angles alone, a rate the filter learnt confidently and the samples then
    /// refuse (a wrong model: the vehicle stops where the filter's model says nothing stops
    /// it) gates the angle until it restarts; the rate restarts with it, so the filter
    /// settles on the samples instead of running off again after every restart.
    #[test]
    fn a_refused_angle_restarts_its_rate_from_the_angles_alone() {
        // No rotational drag: a steady rate needs no torque, and the filter can be sure of
        // one.
        let p = VehicleParams {
            rot_drag_nm_s: 0.0,
            ..VehicleParams::default()
        };
        let hover = [p.hover_thrust_n() / 4.0; 4];
        let mut ekf = Ekf::new(p, EkfConfig::gated()).unwrap();
        let dt = 0.1;
        let sample = |k: u64, roll: f64| Measurement::angles_only(k * 100_000, [roll, 0.0, 0.0]);
        // Five seconds of a roll at 0.5 rad/s, noise-free: the filter is sure of the rate.
        for k in 0..50u64 {
            ekf.update(&sample(k, 0.5 * k as f64 * dt));
            ekf.predict(hover, dt);
        }
        let learnt = ekf.estimate().unwrap();
        assert!((learnt.rates_rad_s[0] - 0.5).abs() < 0.05, "{learnt:?}");
        // Then the samples stay at 2.5 rad.
        let mut worst_late = 0.0f64;
        for k in 50..150u64 {
            ekf.update(&sample(k, 2.5));
            if k >= 100 {
                let e = ekf.estimate().unwrap();
                worst_late = worst_late.max((e.euler_rad[0] - 2.5).abs());
            }
            ekf.predict(hover, dt);
        }
        assert!(ekf.health().reinits >= 1);
        let e = ekf.estimate().unwrap();
        assert!(e.rates_rad_s[0].abs() < 0.05, "{e:?}");
        // Over the last five seconds the angle stays on the samples.
        assert!(worst_late < 0.1, "{worst_late} rad off, {e:?}");
    }
}
