//! # tern-autopilot: the autopilot core
//!
//! [`Autopilot`] is the whole attitude pipeline of the chapter as one deterministic state
//! machine with no I/O and no clock:
//!
//! ```text
//! measurement ─► observer (PF | raw) ─► x̂ ─► z = Φ(x̂) ─► v = −K (z − z_ref) ─► u = α + β v ─► mixer ─► F1..F4
//!                       ▲                                                                      │
//!                       └──────────── known motor forces (own motor-model copy) ◄──────────────┘
//! ```
//!
//! The caller drives it with [`Autopilot::step`]`(now_us, measurement)` at the control
//! rate and gets motor force commands back. The seams a daemon needs are methods:
//! [`Autopilot::set_reference`] (validated, pitch clamped away from gimbal lock),
//! [`Autopilot::arm`] / [`Autopilot::disarm`], [`Autopilot::reconfigure`] (parameters), and
//! [`Autopilot::rejections`] (counted bad input). Time is only what the caller passes in.
//!
//! The autopilot holds its *own* copy of the vehicle model ([`AutopilotConfig::model`]),
//! which may differ from the plant's to study mismatch; it never sees ground truth.
//!
//! [`Vehicle`] wraps it with what a ground station deals with: modes (offboard,
//! stabilized), arming checks, the setpoint-timeout and sensor-loss failsafes, events
//! (STATUSTEXT) and the parameter table ([`params`]). Still pure.
//!
//! Outputs are always finite and within `[0, max_force_n]`: disarmed gives 0 N on every
//! motor, armed without an estimate yet gives the level hover split `m g / 4`.

mod evidence;
pub mod params;
mod vehicle;

pub use params::{ManualSettings, ParamError, StreamRates, VehicleSettings};
pub use vehicle::{
    Event, FlightMode, Health, SetpointError, Severity, SystemState, Vehicle, MAX_BODY_RATE_RAD_S,
};

use evidence::Evidence;
use serde::{Deserialize, Serialize};
use tern_control::{
    BrunovskyLqr, ControllerKind, FeedbackLinearization, HoverLqr, LqrConfig, Mixer, Pid,
    PidConfig, Saturation,
};
use tern_estimate::{
    Ekf, EkfConfig, Observer, ObserverHealth, ParticleFilter, PassThrough, PfConfig,
};
use tern_model::{FieldError, Measurement, Motors, State, VehicleParams};

/// Which observer feeds the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorKind {
    /// The particle filter (the chapter's method).
    #[default]
    Pf,
    /// The raw measurement, predicted between samples by the model (no filter).
    Raw,
    /// Extended Kalman filter on the same model and inputs.
    Ekf,
    /// The EKF with a chi-square gate against outliers.
    EkfGated,
}

impl EstimatorKind {
    /// Short name, as on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            EstimatorKind::Pf => "pf",
            EstimatorKind::Raw => "raw",
            EstimatorKind::Ekf => "ekf",
            EstimatorKind::EkfGated => "ekf_gated",
        }
    }

    /// Whether it expects outliers (a robust likelihood, a gate): the observers whose loss
    /// of the vehicle the torque-bias companion may act on ([`TorqueBiasConfig::when_lost`]).
    /// The plain EKF and the pass-through lose it to outliers alone.
    pub fn is_robust(&self) -> bool {
        matches!(self, EstimatorKind::Pf | EstimatorKind::EkfGated)
    }

    /// Every kind, in a fixed order (also the `EST_TYPE` parameter's numbering).
    pub const ALL: [EstimatorKind; 4] = [
        EstimatorKind::Pf,
        EstimatorKind::Raw,
        EstimatorKind::Ekf,
        EstimatorKind::EkfGated,
    ];
}

impl std::str::FromStr for EstimatorKind {
    type Err = tern_model::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "pf" => Ok(Self::Pf),
            "raw" => Ok(Self::Raw),
            "ekf" => Ok(Self::Ekf),
            "ekf_gated" | "ekf-gated" => Ok(Self::EkfGated),
            _ => Err(tern_model::UnknownName::new(
                "estimator",
                s,
                "pf, raw, ekf, ekf_gated",
            )),
        }
    }
}

/// Everything the autopilot is configured with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotConfig {
    /// The autopilot's own vehicle model (defaults to Table 8.1).
    pub model: VehicleParams,
    /// Outer-loop weights and design.
    pub lqr: LqrConfig,
    /// Observer choice.
    pub estimator: EstimatorKind,
    /// Particle filter settings (used when `estimator = "pf"`).
    pub pf: PfConfig,
    /// EKF settings (`estimator = "ekf"` ignores the gate, `"ekf_gated"` uses it).
    pub ekf: EkfConfig,
    /// Attitude law.
    pub controller: ControllerKind,
    /// Cascaded PID gains (used when `controller = "pid"`).
    pub pid: PidConfig,
    /// Largest |pitch| the controller uses or accepts as a reference, deg (gimbal guard).
    pub max_pitch_deg: f64,
    /// Nominal control period, s (used by the discrete LQR design).
    pub control_period_s: f64,
    /// Step of the autopilot's copy of the motor model, s (the plant's physics period).
    pub motor_model_step_s: f64,
    /// Estimating and cancelling the torque the model does not explain.
    pub torque_bias: TorqueBiasConfig,
}

/// The torque the autopilot's model does not explain (a centre of gravity off the axis, a
/// bent arm, a model that is a little wrong): a companion EKF with three torque-bias states
/// (`ekf`'s settings, gated, with its own gyro likelihood) estimates it from the same samples
/// and forces as the observer; once an axis's estimate is significant (beyond `on_sigma` of
/// its own standard deviation, until it falls below `off_sigma`), the observer starts that
/// axis again from the companion's estimate (every axis, where the companion found the
/// torque in flight: `tern_estimate::GYRO_RUN`) and propagates with the torque, and the
/// controller cancels it. A bias that is not significant is not acted on, so the nominal
/// flight stays the observer's alone, bit for bit. Where the samples carry rates it also
/// learns the vehicle's inertia as a share of the model's ([`TorqueBiasConfig::inertia_std`]),
/// which the observer and the law take on each axis while the flight tells it from a torque
/// ([`SHARE_TOLD_MAX_CORRELATION`]).
///
/// When it may act:
/// - where the samples carry body rates (`with_gyro`, on by default): measured over 40
///   seeds of paper-1 with a gyro at 10 Hz, its torque never acts on the Gaussian,
///   Student-t, uniform and outlier flights (its inertia share moves them within 2 %) and it
///   brings a 0.02 N·m torque on roll and pitch from a runaway to 0.8-1.4 times the nominal
///   tracking error (the torque pushing the way the reference step goes, or against it);
/// - from the angles alone, once the observer has lost the vehicle (`when_lost`, on by
///   default): the companion predicted some axis's last 30 samples decisively better (the
///   autopilot's evidence, scored under the observer's robust likelihood, which outliers
///   nobody announced do not make). Measured over 100 seeds of paper-1 and paper-2 at
///   10 Hz, the PF's flights under Gaussian noise and 20 % outliers are unchanged, and a
///   0.02 N·m torque on roll and pitch is tracked several times better than with the
///   companion off (`docs/science.md`, *Off the ideal*); once the observer has lost the
///   vehicle, the controller flies on the companion's estimate
///   ([`Autopilot::flies_on_companion`]);
/// - always (`enabled`, off by default): then 20 % outliers nobody announced fool it in some
///   angles-only flights before a real torque is told from them (`docs/science.md`, *Off the
///   ideal*);
/// - always, and the controller flies on it from the first sample (`leads`, off by default):
///   a disturbance-observer autopilot, for a vehicle known to carry a torque. Measured on
///   paper-1 at 10 Hz from the angles alone, it tracks a 0.02 N·m torque on roll and pitch
///   about twice as well as the default, and costs about twice the estimate error in flights
///   without a torque (its torque states are never known to be zero).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TorqueBiasConfig {
    /// Whether it is estimated and cancelled on every sensor set (off by default).
    pub enabled: bool,
    /// Whether it is estimated and cancelled where the samples carry body rates (on by
    /// default).
    pub with_gyro: bool,
    /// Whether, from the angles alone, it is estimated and cancelled once the observer (a
    /// robust one: [`EstimatorKind::is_robust`]) has lost the vehicle: predicted some axis's
    /// recent samples decisively worse than the companion did (on by default).
    pub when_lost: bool,
    /// Whether it is estimated and cancelled on every sensor set and the controller flies on
    /// the companion's estimate from the first sample, not on the observer's (off by
    /// default).
    pub leads: bool,
    /// Spread of the torque the companion starts from, N·m.
    pub initial_std_nm: f64,
    /// Its random walk from the angles alone, (N·m)²/s.
    pub process_nm2_s: f64,
    /// Its random walk while the samples carry body rates, (N·m)²/s.
    pub gyro_process_nm2_s: f64,
    /// Variance of the gyro error in the companion's likelihood, (rad/s)²: wider than a
    /// good gyro's own, as the PF's ([`tern_estimate::DEFAULT_RATE_VARIANCE_RAD2_S2`]), so
    /// that an inertia a little wrong is not taken for a torque.
    pub rate_variance_rad2_s2: f64,
    /// Spread of the gyro's bias the companion starts from, rad/s (0, the default: it takes
    /// the gyro's zero for exact). A gyro whose zero is off tells of a rate the angles do
    /// not show, and a companion without this state takes that for a torque: measured on
    /// paper-1 with a gyro, 40 seeds, a bias of 0.1 rad/s on each axis costs the default
    /// nothing, 0.2 rad/s takes the vehicle 22-34° off its reference for good. At 0.01
    /// the companion tells 0.2 rad/s from a torque, but it finds a real torque later: the
    /// torque flights with a gyro track 11-42 % worse (`docs/science.md`, *Off the
    /// ideal*).
    pub gyro_bias_std_rad_s: f64,
    /// The random walk of the gyro's bias in the companion, (rad/s)²/s.
    pub gyro_bias_walk_rad2_s3: f64,
    /// Spread of the vehicle's inertia the companion starts from, as a share of the
    /// model's, around one (0: it takes the model's inertia for exact). An inertia a little
    /// wrong turns every torque on the vehicle into an acceleration the model does not
    /// predict, in proportion to the torque: no constant torque explains it. Measured on
    /// paper-1 with a gyro, 100 seeds, 0.1 against 0: the inertia 20 % low tracks 1.20 /
    /// 1.28 / 1.09 times nominal against 1.31 / 1.33 / 1.15, every model error at once 1.21 /
    /// 1.27 / 1.18 against 1.36 / 1.57 / 1.30, a torque against the reference step 1.26 /
    /// 1.32 / 1.13 against 1.27 / 1.31 / 1.14 (`docs/science.md`, *Off the ideal*). Wherever
    /// the companion's torque may act, the controller's law and the observer take the
    /// model's inertia times the companion's estimate, axis by axis (within
    /// [`INERTIA_SHARE_ACTED_ON`]), where the samples carry rates (from the angles alone the
    /// share is barely told from the noise) and while the flight tells the share from a
    /// torque ([`SHARE_TOLD_MAX_CORRELATION`]); no significance switch: the estimate is its
    /// posterior mean, which the small prior spread keeps near one until the flight tells
    /// otherwise.
    pub inertia_std: f64,
    /// The random walk of the inertia share in the companion, 1/s.
    pub inertia_process_1_s: f64,
    /// Significance that turns an axis's cancellation on, in standard deviations.
    pub on_sigma: f64,
    /// Significance below which it turns off again.
    pub off_sigma: f64,
}

/// The companion's default gyro variance, (rad/s)² (measured: 1e-3 takes a 20 % inertia
/// error for a torque in some flights, 3e-2 finds a 0.02 N·m torque a third as well).
pub const COMPANION_RATE_VARIANCE_RAD2_S2: f64 = 3e-3;

/// The range of the inertia share (of the model's) the controller and the observer act on.
pub const INERTIA_SHARE_ACTED_ON: (f64, f64) = (0.5, 2.0);

/// The largest correlation of the companion's torque and inertia-share estimates on an
/// axis at which the share is acted on. Above it the flight has not told the two apart
/// (the motors' torque one way all along, as at the start of a manoeuvre), and the
/// autopilot takes the model's inertia on that axis, and the torque that goes with it
/// (`tern_estimate::Ekf::torque_bias_given_unit_shares_nm`). Measured on paper-1 with a gyro,
/// 100 seeds, against acting on the share throughout: the torque against the reference
/// step tracks 1.31 / 1.35 / 1.10 times nominal against 1.34 / 1.39 / 1.12, every model
/// error at once 1.13 / 1.16 / 1.10 against 1.16 / 1.16 / 1.13, the rest the same within
/// 2 % (`docs/science.md`, *Off the ideal*).
pub const SHARE_TOLD_MAX_CORRELATION: f64 = 0.55;

/// The companion's default spread of the inertia share.
pub const DEFAULT_INERTIA_STD: f64 = 0.1;

/// The companion's default random walk of the inertia share, 1/s.
pub const DEFAULT_INERTIA_PROCESS_1_S: f64 = 1e-5;

impl Default for TorqueBiasConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            with_gyro: true,
            when_lost: true,
            leads: false,
            initial_std_nm: tern_estimate::DEFAULT_BIAS_STD_NM,
            process_nm2_s: tern_estimate::DEFAULT_BIAS_PROCESS_NM2_S,
            gyro_process_nm2_s: tern_estimate::DEFAULT_GYRO_BIAS_PROCESS_NM2_S,
            rate_variance_rad2_s2: COMPANION_RATE_VARIANCE_RAD2_S2,
            gyro_bias_std_rad_s: 0.0,
            gyro_bias_walk_rad2_s3: tern_estimate::DEFAULT_GYRO_BIAS_WALK_RAD2_S3,
            inertia_std: DEFAULT_INERTIA_STD,
            inertia_process_1_s: DEFAULT_INERTIA_PROCESS_1_S,
            on_sigma: 4.0,
            off_sigma: 1.0,
        }
    }
}

impl TorqueBiasConfig {
    /// Never estimated or cancelled.
    pub fn off() -> Self {
        Self {
            enabled: false,
            with_gyro: false,
            when_lost: false,
            leads: false,
            ..Self::default()
        }
    }

    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        tern_model::require_positive("initial_std_nm", self.initial_std_nm)?;
        tern_model::require_non_negative("process_nm2_s", self.process_nm2_s)?;
        tern_model::require_non_negative("gyro_process_nm2_s", self.gyro_process_nm2_s)?;
        tern_model::require_positive("rate_variance_rad2_s2", self.rate_variance_rad2_s2)?;
        tern_model::require_non_negative("gyro_bias_std_rad_s", self.gyro_bias_std_rad_s)?;
        tern_model::require_non_negative("gyro_bias_walk_rad2_s3", self.gyro_bias_walk_rad2_s3)?;
        tern_model::require_non_negative("inertia_std", self.inertia_std)?;
        if self.inertia_std > tern_estimate::MAX_INERTIA_STD {
            return Err(FieldError::new(
                "inertia_std",
                format!(
                    "must be at most {} (got {})",
                    tern_estimate::MAX_INERTIA_STD,
                    self.inertia_std
                ),
            ));
        }
        tern_model::require_non_negative("inertia_process_1_s", self.inertia_process_1_s)?;
        tern_model::require_non_negative("off_sigma", self.off_sigma)?;
        if !(self.on_sigma.is_finite() && self.on_sigma >= self.off_sigma) {
            return Err(FieldError::new(
                "on_sigma",
                format!("must be finite and >= off_sigma (got {})", self.on_sigma),
            ));
        }
        Ok(())
    }
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        Self {
            model: VehicleParams::default(),
            lqr: LqrConfig::default(),
            estimator: EstimatorKind::Pf,
            pf: PfConfig::default(),
            ekf: EkfConfig::gated(),
            controller: ControllerKind::FlLqr,
            pid: PidConfig::default(),
            max_pitch_deg: 85.0,
            control_period_s: 0.004,
            motor_model_step_s: 0.001,
            torque_bias: TorqueBiasConfig::default(),
        }
    }
}

impl AutopilotConfig {
    /// Validates every field; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        self.design().map(|_| ())
    }

    /// Validates every field and designs the two LQR gains these weights (and, for the
    /// hover LQR, this model) give: one Riccati solve each, done once per configuration.
    fn design(&self) -> Result<(BrunovskyLqr, HoverLqr), FieldError> {
        self.model.validate().map_err(|e| e.within("model"))?;
        self.lqr.validate().map_err(|e| e.within("lqr"))?;
        self.pf.validate().map_err(|e| e.within("pf"))?;
        self.ekf.validate().map_err(|e| e.within("ekf"))?;
        self.pid.validate().map_err(|e| e.within("pid"))?;
        if !(self.max_pitch_deg > 0.0 && self.max_pitch_deg < 90.0) {
            return Err(FieldError::new(
                "max_pitch_deg",
                format!("must be in (0, 90) (got {})", self.max_pitch_deg),
            ));
        }
        self.torque_bias
            .validate()
            .map_err(|e| e.within("torque_bias"))?;
        tern_model::require_positive("control_period_s", self.control_period_s)?;
        tern_model::require_step("motor_model_step_s", self.motor_model_step_s)?;
        // The gains must exist for these weights (and, for the hover LQR, this model).
        let lqr = BrunovskyLqr::design(&self.lqr, self.control_period_s)
            .map_err(|e| FieldError::new("lqr", format!("no LQR gain: {e}")))?;
        let hover =
            HoverLqr::design(&self.lqr, &self.model, self.control_period_s).map_err(|e| {
                FieldError::new("lqr", format!("no hover LQR gain for this model: {e}"))
            })?;
        Ok((lqr, hover))
    }
}

/// Counts of input the autopilot refused, per reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rejections {
    /// Malformed measurements: a non-finite angle, or rates neither all finite nor all NaN
    /// (NaN rates are a sensor without a gyro; see [`Measurement`]).
    pub measurement_non_finite: u64,
    /// Measurements older than the last one accepted.
    pub measurement_stale: u64,
    /// Measurements that arrived more than [`MAX_SAMPLE_AGE_S`] after they were taken (the
    /// backlog a paused autopilot finds queued): they describe a past the vehicle has left.
    pub measurement_late: u64,
    /// References with NaN or infinite angles.
    pub reference_non_finite: u64,
    /// Steps whose time went backwards.
    pub time_backwards: u64,
    /// Steps more than [`MAX_STEP_GAP_S`] after the last one (a pause, a clock jump): the
    /// estimate started again from the next samples.
    pub time_jumps: u64,
}

/// The longest interval between two control steps that the observer is carried over, s. A
/// longer gap means the autopilot was not running (the process paused, a tick from a clock
/// that jumped): what it believes the motors did meanwhile is void, and predicting over the
/// gap would cost work in proportion to it. The estimate then starts again from the next
/// samples, as on a sensor restart, with the sensor's clock kept. Far above any control
/// period or sample interval the scenarios allow.
pub const MAX_STEP_GAP_S: f64 = 0.25;

/// The oldest a measurement may be on arrival, s, its age measured against the fastest
/// transport seen (see [`Autopilot::sensor_clock_offset_us`]). Older samples (the queue a
/// paused autopilot finds) are refused and counted in [`Rejections::measurement_late`]. A
/// backlog drains in a burst; samples that are all late for longer than this (a transport
/// that became slower for good) re-base the offset instead, and are used again.
pub const MAX_SAMPLE_AGE_S: f64 = 0.25;

/// What a reference update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReferenceOutcome {
    /// Accepted as given.
    Accepted,
    /// Accepted with the pitch clamped to the gimbal guard (the value used, rad).
    PitchClamped(f64),
}

/// One control step's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutput {
    /// Normalised motor commands `[0, 1]` of the model's maximum force, single precision:
    /// what goes to the plant (HIL_ACTUATOR_CONTROLS `controls[0..4]`).
    pub controls: [f32; 4],
    /// Motor force commands `[F1..F4]`, N, finite and within the motor range.
    pub motor_cmd_n: [f64; 4],
    /// The estimate the controller used (`None` before the first measurement).
    pub estimate: Option<State>,
    /// The active reference `[φ, θ, ψ]`, rad.
    pub reference_rad: [f64; 3],
    /// What the mixer had to cut.
    pub saturation: Saturation,
    /// Observer health (as it stopped, while the controller flies on the torque-bias
    /// companion: [`Autopilot::flies_on_companion`]).
    pub health: ObserverHealth,
    /// Whether the outputs are live (armed).
    pub armed: bool,
}

/// The autopilot core.
pub struct Autopilot {
    cfg: AutopilotConfig,
    seed: u64,
    observer: Box<dyn Observer>,
    /// The companion that estimates the unexplained torque ([`TorqueBiasConfig`]).
    companion: Option<Ekf>,
    /// Per axis, whether the companion's estimate is being cancelled.
    bias_on: [bool; 3],
    /// Per axis, whether the companion's inertia share is acted on (where its torque may
    /// be, the samples carry rates, and the flight has told the share from a torque:
    /// [`SHARE_TOLD_MAX_CORRELATION`]).
    inertia_acts: [bool; 3],
    /// The companion's gyro restarts (`Ekf::gyro_restarts`) as of the last axis the
    /// observer took from it.
    restarts_adopted: u64,
    /// How much better the companion predicted the recent samples than the observer did.
    evidence: Evidence,
    /// Whether the observer has lost the vehicle since its start (predicted some axis's
    /// recent samples decisively worse than the companion): its model has failed to
    /// explain the flight.
    observer_lost: bool,
    fl: FeedbackLinearization,
    lqr: BrunovskyLqr,
    hover_lqr: HoverLqr,
    pid: Pid,
    mixer: Mixer,
    motors: Motors,
    reference_rad: [f64; 3],
    /// Euler-angle rates the reference moves at (a rate setpoint), rad/s; zero for an
    /// attitude setpoint.
    reference_rate_rad_s: [f64; 3],
    armed: bool,
    last_step_us: Option<u64>,
    last_measurement_us: Option<u64>,
    last_cmd_n: [f64; 4],
    rejections: Rejections,
    /// Smallest (our clock − sample clock) seen, µs: the clocks' offset.
    clock_offset_us: Option<i128>,
    /// Our time of the first of an unbroken run of late samples.
    late_since_us: Option<u64>,
    /// The estimate at each recent step, `(our time µs, estimate)`, newest last: what
    /// a late sample is compared against.
    history: std::collections::VecDeque<(u64, State)>,
    /// Whether the latest sample taken carried body rates (a gyro).
    gyro_seen: bool,
    /// The threads the observer's work may also run on ([`Autopilot::set_threads`]).
    threads: &'static dyn tern_estimate::Threads,
}

/// Steps of estimate history kept for latency compensation (0.5 s at 250 Hz).
const HISTORY_LEN: usize = 128;

fn build_observer(cfg: &AutopilotConfig, seed: u64) -> Result<Box<dyn Observer>, FieldError> {
    Ok(match cfg.estimator {
        EstimatorKind::Pf => {
            Box::new(ParticleFilter::new(cfg.model, cfg.pf, seed).map_err(|e| e.within("pf"))?)
        }
        EstimatorKind::Raw => Box::new(PassThrough::new(cfg.model)),
        EstimatorKind::Ekf => Box::new(
            Ekf::new(
                cfg.model,
                EkfConfig {
                    gate_chi2: 0.0,
                    ..cfg.ekf
                },
            )
            .map_err(|e| e.within("ekf"))?,
        ),
        EstimatorKind::EkfGated => {
            Box::new(Ekf::new(cfg.model, cfg.ekf).map_err(|e| e.within("ekf"))?)
        }
    })
}

/// The feedback-linearizing law of `cfg`'s model and pitch guard, on the model's inertia
/// times `share` (as the observers propagate on it: [`FeedbackLinearization::with_inertia_share`]).
fn law(cfg: &AutopilotConfig, share: [f64; 3]) -> FeedbackLinearization {
    FeedbackLinearization::new(&cfg.model)
        .with_inertia_share(share)
        .with_max_pitch_rad(cfg.max_pitch_deg.to_radians())
}

/// The companion EKF that estimates the unexplained torque.
fn build_companion(cfg: &AutopilotConfig) -> Result<Option<Ekf>, FieldError> {
    let t = cfg.torque_bias;
    if !t.enabled && !t.with_gyro && !t.when_lost && !t.leads {
        return Ok(None);
    }
    let gate = if cfg.ekf.gate_chi2 > 0.0 {
        cfg.ekf.gate_chi2
    } else {
        EkfConfig::gated().gate_chi2
    };
    Ekf::new(
        cfg.model,
        EkfConfig {
            gate_chi2: gate,
            initial_bias_std_nm: cfg.torque_bias.initial_std_nm,
            bias_process_nm2_s: cfg.torque_bias.process_nm2_s,
            rate_variance_rad2_s2: cfg.torque_bias.rate_variance_rad2_s2,
            initial_gyro_bias_std_rad_s: cfg.torque_bias.gyro_bias_std_rad_s,
            gyro_bias_process_rad2_s3: cfg.torque_bias.gyro_bias_walk_rad2_s3,
            initial_inertia_std: cfg.torque_bias.inertia_std,
            inertia_process_1_s: cfg.torque_bias.inertia_process_1_s,
            // It runs beside the observer on every step: its covariance propagated once
            // per sample, not per step, keeps it to a small part of the step.
            jacobian_per_sample: true,
            ..cfg.ekf
        },
    )
    .map(Some)
    .map_err(|e| e.within("ekf"))
}

impl Autopilot {
    /// An autopilot, disarmed, reference level, observer seeded with `seed`.
    pub fn new(cfg: AutopilotConfig, seed: u64) -> Result<Self, FieldError> {
        let (lqr, hover_lqr) = cfg.design()?;
        Ok(Self {
            observer: build_observer(&cfg, seed)?,
            companion: build_companion(&cfg)?,
            bias_on: [false; 3],
            inertia_acts: [false; 3],
            restarts_adopted: 0,
            evidence: Evidence::default(),
            observer_lost: false,
            hover_lqr,
            pid: Pid::new(cfg.pid, &cfg.model),
            fl: law(&cfg, [1.0; 3]),
            lqr,
            mixer: Mixer::new(&cfg.model),
            // Tern's plant starts airborne, motors at the hover force.
            motors: Motors::with_forces(cfg.model.motor, [cfg.model.hover_thrust_n() / 4.0; 4]),
            reference_rad: [0.0; 3],
            reference_rate_rad_s: [0.0; 3],
            armed: false,
            last_step_us: None,
            last_measurement_us: None,
            last_cmd_n: [cfg.model.hover_thrust_n() / 4.0; 4],
            rejections: Rejections::default(),
            clock_offset_us: None,
            late_since_us: None,
            history: std::collections::VecDeque::with_capacity(HISTORY_LEN),
            gyro_seen: false,
            threads: &tern_estimate::CallerOnly,
            cfg,
            seed,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &AutopilotConfig {
        &self.cfg
    }

    /// Hands the observer the threads its work may also run on (the caller's thread alone
    /// by default; the result is the same bit for bit on any): the simulator and the daemons
    /// hand over `tern-crew`'s.
    pub fn set_threads(&mut self, threads: &'static dyn tern_estimate::Threads) {
        self.threads = threads;
        self.observer.set_threads(threads);
    }

    /// Applies a new configuration. Everything is validated first; on error nothing
    /// changes. The observer keeps its state unless its kind or settings changed.
    pub fn reconfigure(&mut self, cfg: AutopilotConfig) -> Result<(), FieldError> {
        let (lqr, hover_lqr) = cfg.design()?;
        if cfg.estimator != self.cfg.estimator
            || cfg.pf != self.cfg.pf
            || cfg.ekf != self.cfg.ekf
            || cfg.model != self.cfg.model
        {
            self.observer = build_observer(&cfg, self.seed)?;
            self.observer.set_threads(self.threads);
            self.companion = build_companion(&cfg)?;
            self.forget_torque_bias();
        }
        if cfg.torque_bias != self.cfg.torque_bias {
            // A companion that led left the observer resting where it stopped.
            if self.companion_leads() {
                self.observer.reset();
            }
            self.companion = build_companion(&cfg)?;
            self.forget_torque_bias();
        }
        if cfg.controller != self.cfg.controller
            || cfg.pid != self.cfg.pid
            || cfg.model != self.cfg.model
        {
            self.pid = Pid::new(cfg.pid, &cfg.model);
        }
        self.lqr = lqr;
        self.hover_lqr = hover_lqr;
        self.fl = law(&cfg, [1.0; 3]);
        self.mixer = Mixer::new(&cfg.model);
        self.cfg = cfg;
        Ok(())
    }

    /// Arms: outputs go live. The motor-model copy goes on from the state it tracked while
    /// disarmed (the motors spinning down under the 0 N commands), as the real motors do.
    pub fn arm(&mut self) {
        if !self.armed {
            self.pid.reset();
        }
        self.armed = true;
    }

    /// Disarms: every motor command becomes 0 N.
    pub fn disarm(&mut self) {
        self.armed = false;
    }

    /// Whether the outputs are live.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The active reference `[φ, θ, ψ]`, rad.
    pub fn reference_rad(&self) -> [f64; 3] {
        self.reference_rad
    }

    /// Sets the attitude reference `[φ, θ, ψ]` (rad). Non-finite values are rejected and
    /// counted (the previous reference stays); a pitch beyond the guard is clamped.
    pub fn set_reference(&mut self, euler_rad: [f64; 3]) -> Result<ReferenceOutcome, FieldError> {
        if !euler_rad.iter().all(|v| v.is_finite()) {
            self.rejections.reference_non_finite += 1;
            return Err(FieldError::new("reference", "angles must be finite"));
        }
        let max = self.cfg.max_pitch_deg.to_radians();
        let pitch = euler_rad[1].clamp(-max, max);
        self.reference_rate_rad_s = [0.0; 3];
        self.reference_rad = [
            tern_model::wrap_pi(euler_rad[0]),
            pitch,
            tern_model::wrap_pi(euler_rad[2]),
        ];
        Ok(if pitch != euler_rad[1] {
            ReferenceOutcome::PitchClamped(pitch)
        } else {
            ReferenceOutcome::Accepted
        })
    }

    /// Sets a rate reference: the attitude reference moves from where it is at the
    /// Euler-angle rates `[φ̇, θ̇, ψ̇]` (rad/s), and the controller tracks the rates as well
    /// as their integral (the pitch stops at the guard). Non-finite rates are rejected and
    /// counted; an attitude reference ([`Autopilot::set_reference`]) ends it.
    pub fn set_reference_rate(&mut self, euler_rate_rad_s: [f64; 3]) -> Result<(), FieldError> {
        if !euler_rate_rad_s.iter().all(|v| v.is_finite()) {
            self.rejections.reference_non_finite += 1;
            return Err(FieldError::new("reference", "rates must be finite"));
        }
        self.reference_rate_rad_s = euler_rate_rad_s;
        Ok(())
    }

    /// The rates the reference moves at, rad/s (zero unless a rate setpoint is active).
    pub fn reference_rate_rad_s(&self) -> [f64; 3] {
        self.reference_rate_rad_s
    }

    /// Moves the reference along its rates over `dt_s`; at the pitch guard the pitch rate
    /// stops.
    fn advance_reference(&mut self, dt_s: f64) {
        if self.reference_rate_rad_s == [0.0; 3] || dt_s <= 0.0 {
            return;
        }
        let r = self.reference_rate_rad_s;
        let max = self.cfg.max_pitch_deg.to_radians();
        let pitch = self.reference_rad[1] + r[1] * dt_s;
        if pitch.abs() >= max {
            self.reference_rate_rad_s[1] = 0.0;
        }
        self.reference_rad = [
            tern_model::wrap_pi(self.reference_rad[0] + r[0] * dt_s),
            pitch.clamp(-max, max),
            tern_model::wrap_pi(self.reference_rad[2] + r[2] * dt_s),
        ];
    }

    /// The sensor clock's offset from ours (µs, ours minus the sensor's, over the fastest
    /// sample seen), once a sample has arrived: `now_us − offset` is "now" in the sensor's
    /// clock, which is how a shell stamps its actuator outputs for the plant.
    pub fn sensor_clock_offset_us(&self) -> Option<i128> {
        self.clock_offset_us
    }

    /// Forgets the last measurement's time (the sensor's clock restarted), so that newer
    /// samples with smaller time stamps are accepted again.
    pub fn reset_sensor_clock(&mut self) {
        self.last_measurement_us = None;
        self.clock_offset_us = None;
        self.late_since_us = None;
        self.history.clear();
    }

    /// The sensor started again (a plant restarted: another vehicle state, another
    /// clock): forgets its clock and everything estimated from it. The observer starts
    /// again from the next samples as at power-up (robustly, from a settled posterior); in
    /// between, an armed vehicle holds hover thrust.
    pub fn sensor_restarted(&mut self) {
        self.reset_sensor_clock();
        self.restart_estimate();
    }

    /// Forgets the estimate and everything learnt with it (the companion's torque bias, the
    /// PID's integral, the estimate history), keeping the sensor's clock.
    fn restart_estimate(&mut self) {
        self.history.clear();
        self.observer.reset();
        if let Some(c) = self.companion.as_mut() {
            c.reset();
        }
        self.forget_torque_bias();
        self.pid.reset();
    }

    /// Stops cancelling any torque and forgets the evidence that the observer lost the
    /// vehicle (a new observer or companion starts from nothing).
    fn forget_torque_bias(&mut self) {
        self.bias_on = [false; 3];
        self.inertia_acts = [false; 3];
        // The companion's restarts so far are of the estimate forgotten.
        self.restarts_adopted = self.companion.as_ref().map_or(0, Ekf::gyro_restarts);
        self.evidence = Evidence::default();
        self.observer_lost = false;
    }

    /// Whether the companion runs from the angles alone to act once the observer has lost
    /// the vehicle ([`TorqueBiasConfig::when_lost`], a robust observer).
    fn waits_for_a_lost_observer(&self) -> bool {
        self.cfg.torque_bias.when_lost && self.cfg.estimator.is_robust()
    }

    /// The companion, where it may act: when enabled or `when_lost` (with a robust
    /// observer), else once a sample carried rates (so that a flight from the angles alone
    /// need not pay for it).
    fn companion_in_use(&mut self) -> Option<&mut Ekf> {
        let t = self.cfg.torque_bias;
        if t.enabled || t.leads || self.waits_for_a_lost_observer() || self.gyro_seen {
            self.companion.as_mut()
        } else {
            None
        }
    }

    /// Counts of refused input.
    pub fn rejections(&self) -> Rejections {
        self.rejections
    }

    /// The torque the model does not explain, as cancelled now, N·m (body frame; zero on
    /// the axes whose estimate is not significant, and without [`TorqueBiasConfig`]).
    pub fn torque_bias_nm(&self) -> [f64; 3] {
        let Some(c) = &self.companion else {
            return [0.0; 3];
        };
        // The torque that goes with the share acted on: the joint estimate where the
        // share is, the one given a share of one where it is not.
        let b = c.torque_bias_given_unit_shares_nm(self.inertia_acts.map(|acts| !acts));
        std::array::from_fn(|k| {
            if self.bias_on[k] && b[k].is_finite() {
                b[k]
            } else {
                0.0
            }
        })
    }

    /// The vehicle's inertia as a share of the model's, as acted on now, per axis (ones
    /// where the companion may not act, the samples carry no rates or the flight has not
    /// told the share from a torque on that axis ([`SHARE_TOLD_MAX_CORRELATION`]), and
    /// without [`TorqueBiasConfig::inertia_std`]; within [`INERTIA_SHARE_ACTED_ON`]).
    pub fn inertia_share(&self) -> [f64; 3] {
        let Some(c) = &self.companion else {
            return [1.0; 3];
        };
        let s = c.inertia_share();
        let (lo, hi) = INERTIA_SHARE_ACTED_ON;
        std::array::from_fn(|k| {
            if self.inertia_acts[k] && s[k].is_finite() {
                s[k].clamp(lo, hi)
            } else {
                1.0
            }
        })
    }

    /// Scores the observer's and the companion's predictions of sample `m` (before either
    /// takes it) under the observer's robust angle likelihood ([`Evidence`]).
    fn weigh_evidence(&mut self, m: &Measurement) {
        let Some(predicted) = self.observer.estimate() else {
            return;
        };
        let Some(companion) = self.companion_in_use().and_then(|c| c.estimate()) else {
            return;
        };
        let likelihood = self.cfg.pf.angle_likelihood;
        self.evidence.push(std::array::from_fn(|k| {
            let log_likelihood = |x: &State| {
                let d = m.euler_rad[k] - x.euler_rad[k];
                likelihood.observer_log_likelihood(if k == 1 { d } else { tern_model::wrap_pi(d) })
            };
            log_likelihood(&companion) - log_likelihood(&predicted)
        }));
    }

    /// Turns each axis's cancellation on or off by the significance of its estimate.
    fn refresh_bias_switches(&mut self) {
        let leads = self.companion_leads();
        let Some(c) = &self.companion else { return };
        // A torque is significant as a companion that takes the model's inertia for exact
        // would judge it: its estimate and spread given every inertia share at one. At the
        // start of a manoeuvre (the motors near their limit for a while) an inertia a
        // little off and a torque explain the missing acceleration alike, and the joint
        // estimate splits it between them; judged on that split, a real torque turned on a
        // sample or two later. Once on, what is cancelled is the torque that goes with the
        // share acted on (`torque_bias_nm`, `inertia_share`).
        let (b, sd) = (
            c.torque_bias_given_model_inertia_nm(),
            c.torque_bias_std_given_inertia_nm(),
        );
        let t = self.cfg.torque_bias;
        // From the angles alone, only once the observer has lost the vehicle: before, a
        // torque is not told from outliers nobody announced.
        let may_act = t.enabled
            || t.leads
            || (t.with_gyro && self.gyro_seen)
            || (self.waits_for_a_lost_observer() && self.observer_lost);
        for k in 0..3 {
            let z = if sd[k] > 0.0 { b[k].abs() / sd[k] } else { 0.0 };
            if z > t.on_sigma && may_act {
                // Turning on: the observer, whose model missed the torque so far, starts
                // this axis again from the companion's estimate, which explained it (not
                // where the companion leads: the observer rests then).
                if !self.bias_on[k] && !leads {
                    // Where the companion found the torque in flight (it restarted a rate
                    // from the gyro since the observer last took an axis from it), the turn
                    // before it was found reached every angle through the kinematics (at a
                    // pitch, a roll and pitch turn moves yaw): the observer takes every axis
                    // not yet cancelling from the companion, not just this one.
                    let found_in_flight = c.gyro_restarts() > self.restarts_adopted;
                    self.restarts_adopted = c.gyro_restarts();
                    if let (Some(x), Some(p)) = (c.estimate(), c.covariance()) {
                        for j in 0..3 {
                            if j == k || (found_in_flight && !self.bias_on[j]) {
                                self.observer.adopt_axis(
                                    j,
                                    (x.euler_rad[j], p[(j, j)].max(0.0).sqrt()),
                                    (x.rates_rad_s[j], p[(3 + j, 3 + j)].max(0.0).sqrt()),
                                );
                            }
                        }
                    }
                }
                self.bias_on[k] = true;
            } else if z < t.off_sigma || !may_act {
                self.bias_on[k] = false;
            }
        }
        // From the angles alone an inertia share is barely told from the noise (measured on
        // the model-error scenarios: no gain), so only where the samples carry rates; and
        // on an axis only while the flight tells it from a torque.
        let rho = c.torque_bias_inertia_correlation();
        self.inertia_acts = std::array::from_fn(|k| {
            may_act && self.gyro_seen && rho[k].abs() < SHARE_TOLD_MAX_CORRELATION
        });
    }

    /// The estimate the controller flies on now: the observer's, or, once the observer has
    /// lost the vehicle or where the companion leads ([`Autopilot::flies_on_companion`]), the
    /// torque-bias companion's.
    pub fn estimate(&self) -> Option<State> {
        match (&self.companion, self.companion_leads()) {
            (Some(c), true) => c.estimate(),
            _ => self.observer.estimate(),
        }
    }

    /// Whether the controller flies on the torque-bias companion's estimate: where it leads
    /// ([`TorqueBiasConfig::leads`]), and once the observer has lost the vehicle (the
    /// companion predicted some axis's recent samples decisively better): the model that
    /// explained the flight then leads until the estimate starts again (a restart, a
    /// reconfiguration), and the observer rests (neither propagated nor updated). Measured on the angles-only torque scenario, the PF, which adopts
    /// the companion's axes but whose model has no way to learn what it missed, then stays
    /// up to degrees off for seconds; the companion, which estimates the torque, does not
    /// (steady state within 0.25° against 1.3°, `docs/science.md`, *Off the ideal*).
    pub fn flies_on_companion(&self) -> bool {
        self.companion_leads()
            && self
                .companion
                .as_ref()
                .is_some_and(|c| c.estimate().is_some())
    }

    /// Whether the companion's estimate is the one to fly on: once the observer has lost the
    /// vehicle, or from the start where it leads ([`TorqueBiasConfig::leads`]).
    fn companion_leads(&self) -> bool {
        self.observer_lost || self.cfg.torque_bias.leads
    }

    /// Whether the observer has lost the vehicle since its start: the companion predicted
    /// some axis's recent samples decisively better (the crate's `evidence` module).
    pub fn observer_lost(&self) -> bool {
        self.observer_lost
    }

    /// One control step at time `now_us`: propagate the observer over the time since the
    /// last step with the forces the motors produced, take `measurement` if one arrived,
    /// and compute the next motor commands.
    pub fn step(&mut self, now_us: u64, measurement: Option<&Measurement>) -> StepOutput {
        let mut dt_s = 0.0;
        match self.last_step_us {
            Some(last) if now_us < last => {
                self.rejections.time_backwards += 1;
            }
            Some(last) if (now_us - last) as f64 * 1e-6 > MAX_STEP_GAP_S => {
                self.rejections.time_jumps += 1;
                self.restart_estimate();
                // The motors ran on the last command all along.
                let _ = self.propagate_motors(MAX_STEP_GAP_S);
                self.last_step_us = Some(now_us);
            }
            Some(last) => {
                dt_s = (now_us - last) as f64 * 1e-6;
                let forces = self.propagate_motors(dt_s);
                // Where the companion leads, the observer is not flown: it rests until
                // the estimate starts again.
                if !self.companion_leads() {
                    self.observer.predict(forces, dt_s);
                }
                if let Some(c) = self.companion_in_use() {
                    c.predict(forces, dt_s);
                }
                self.last_step_us = Some(now_us);
            }
            None => self.last_step_us = Some(now_us),
        }
        if let Some(m) = measurement {
            if !m.is_valid() {
                self.rejections.measurement_non_finite += 1;
            } else if self.last_measurement_us.is_some_and(|t| m.time_us <= t) {
                // Not newer than the last one taken: reordered, or the same sample again
                // (no new information), as the plant link judges it too.
                self.rejections.measurement_stale += 1;
            } else if self.is_late(now_us, m) {
                self.rejections.measurement_late += 1;
            } else {
                self.last_measurement_us = Some(m.time_us);
                let m = self.compensate_latency(now_us, m);
                self.gyro_seen = m.rates_rad_s.is_some();
                let t = self.cfg.torque_bias;
                let process = if self.gyro_seen {
                    t.gyro_process_nm2_s
                } else {
                    t.process_nm2_s
                };
                if let Some(c) = self.companion.as_mut() {
                    c.set_bias_process_nm2_s(process);
                }
                if !self.companion_leads() {
                    self.weigh_evidence(&m);
                    self.observer.update(&m);
                    self.observer_lost |= self.evidence.observer_lost();
                }
                if let Some(c) = self.companion_in_use() {
                    c.update(&m);
                }
            }
        }
        self.advance_reference(dt_s);
        self.refresh_bias_switches();
        let bias_nm = self.torque_bias_nm();
        self.observer.set_extra_torque_nm(bias_nm);
        // The observer propagates on, and the law is of, the inertia the companion explains
        // the flight with.
        let share = self.inertia_share();
        self.observer.set_inertia_share(share);
        self.fl = law(&self.cfg, share);
        let estimate = self.estimate();
        if let Some(x) = estimate {
            if self.history.len() == HISTORY_LEN {
                self.history.pop_front();
            }
            self.history.push_back((now_us, x));
        }
        let hover_n = self.cfg.model.hover_thrust_n();
        let (cmd, saturation) = match (self.armed, estimate) {
            (false, _) => ([0.0; 4], Saturation::default()),
            (true, None) => ([hover_n / 4.0; 4], Saturation::default()),
            (true, Some(x)) => {
                let u = match self.cfg.controller {
                    ControllerKind::FlLqr => {
                        let z = self.fl.brunovsky_state(&x);
                        let v = self.lqr.tracking_input(
                            &z,
                            &self.reference_rad,
                            &self.reference_rate_rad_s,
                        );
                        self.fl.torque(&x, v)
                    }
                    // Designed on the model's inertia, linear in it.
                    ControllerKind::LqrHover => {
                        let u = self.hover_lqr.torque(&x, &self.reference_rad);
                        std::array::from_fn(|k| u[k] * share[k])
                    }
                    ControllerKind::Pid => {
                        let u = self.pid.torque(&x, &self.reference_rad, dt_s);
                        std::array::from_fn(|k| u[k] * share[k])
                    }
                };
                let u: [f64; 3] = std::array::from_fn(|k| u[k] - bias_nm[k]);
                let u = u.map(|t| if t.is_finite() { t } else { 0.0 });
                let out = self.mixer.mix(u, hover_n);
                (out.forces_n, out.saturation)
            }
        };
        self.last_cmd_n = cmd;
        let fmax = self.cfg.model.motor.max_force_n;
        StepOutput {
            controls: cmd.map(|f| ((f / fmax) as f32).clamp(0.0, 1.0)),
            motor_cmd_n: cmd,
            estimate,
            reference_rad: self.reference_rad,
            saturation,
            health: self.observer.health(),
            armed: self.armed,
        }
    }

    /// How long ago, µs, the sample was taken, against the fastest transport seen so far
    /// (which this sample may lower: the clocks' offset is the smallest difference seen).
    fn sample_age_us(&mut self, now_us: u64, m: &Measurement) -> u64 {
        let diff = now_us as i128 - m.time_us as i128;
        let offset = match self.clock_offset_us {
            Some(o) if diff >= o => o,
            _ => {
                self.clock_offset_us = Some(diff);
                diff
            }
        };
        u64::try_from(diff - offset).unwrap_or(u64::MAX)
    }

    /// Whether the sample is older than [`MAX_SAMPLE_AGE_S`] on arrival, and not one of a run
    /// of late samples long enough to re-base the clocks' offset on.
    fn is_late(&mut self, now_us: u64, m: &Measurement) -> bool {
        let limit_us = (MAX_SAMPLE_AGE_S * 1e6) as u64;
        if self.sample_age_us(now_us, m) <= limit_us {
            self.late_since_us = None;
            return false;
        }
        let since = *self.late_since_us.get_or_insert(now_us);
        if now_us.saturating_sub(since) > limit_us {
            self.clock_offset_us = Some(now_us as i128 - m.time_us as i128);
            self.late_since_us = None;
            return false;
        }
        true
    }

    /// A sample taken at `m.time_us` (the sensor's clock) that arrives at `now_us` (ours):
    /// the smallest difference seen is the clocks' offset, anything above it is transport
    /// delay. The sample is carried forward over that delay by what the estimate did
    /// meanwhile: `m + (x̂(now) − x̂(taken))`, angles and body rates, with `x̂(taken)` the
    /// estimate of the last step at or before the sample's time (first order with the
    /// estimated rates when the history does not reach back that far). So late samples
    /// neither bias the angles nor, during a manoeuvre, contradict the predicted rates.
    /// In lockstep and in-process runs the delay is zero and the sample is used as is.
    fn compensate_latency(&mut self, now_us: u64, m: &Measurement) -> Measurement {
        let delay_us = self.sample_age_us(now_us, m);
        let Some(x) = self.estimate() else {
            return *m;
        };
        if delay_us == 0 {
            return *m;
        }
        let taken_us = now_us.saturating_sub(delay_us);
        let then = self
            .history
            .iter()
            .rev()
            .find(|(t, _)| *t <= taken_us)
            .map(|(_, e)| *e);
        let mut out = *m;
        match then {
            Some(e) => {
                for k in 0..3 {
                    let d = tern_model::wrap_pi(x.euler_rad[k] - e.euler_rad[k]);
                    let a = m.euler_rad[k] + d;
                    out.euler_rad[k] = if k == 1 { a } else { tern_model::wrap_pi(a) };
                }
                out.rates_rad_s = m
                    .rates_rad_s
                    .map(|r| std::array::from_fn(|k| r[k] + (x.rates_rad_s[k] - e.rates_rad_s[k])));
            }
            None => {
                let delay_s = delay_us as f64 * 1e-6;
                let z = self.fl.brunovsky_state(&x);
                out.euler_rad = [
                    tern_model::wrap_pi(m.euler_rad[0] + z[1] * delay_s),
                    m.euler_rad[1] + z[3] * delay_s,
                    tern_model::wrap_pi(m.euler_rad[2] + z[5] * delay_s),
                ];
            }
        }
        out
    }

    /// Tells the core that the shell sent `forces_n` instead of the last step's command
    /// (a failsafe's safe state), so that the motor-model copy, and with it the observer's
    /// process model, follows what the motors were really told.
    pub fn override_last_command(&mut self, forces_n: [f64; 4]) {
        self.last_cmd_n = forces_n.map(|f| if f.is_finite() { f } else { 0.0 });
    }

    /// Steps the motor-model copy over `dt_s` with the last command; returns the mean
    /// force over the interval (what the observer's process model integrates).
    fn propagate_motors(&mut self, dt_s: f64) -> [f64; 4] {
        let n = (dt_s / self.cfg.motor_model_step_s).round().max(1.0) as usize;
        let h = dt_s / n as f64;
        let mut sum = [0.0; 4];
        for _ in 0..n {
            let f = self.motors.step(self.last_cmd_n, h);
            for i in 0..4 {
                sum[i] += f[i];
            }
        }
        sum.map(|s| s / n as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// An autopilot with the pass-through observer (cheap, deterministic).
    fn raw_autopilot() -> Autopilot {
        let cfg = AutopilotConfig {
            estimator: EstimatorKind::Raw,
            ..Default::default()
        };
        Autopilot::new(cfg, 1).unwrap()
    }

    fn meas(t: u64, a: [f64; 3]) -> Measurement {
        Measurement {
            time_us: t,
            euler_rad: a,
            rates_rad_s: Some([0.0; 3]),
        }
    }

    #[test]
    fn disarmed_is_zero_and_armed_without_estimate_is_level() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 1).unwrap();
        assert_eq!(ap.step(0, None).motor_cmd_n, [0.0; 4]);
        ap.arm();
        let out = ap.step(4000, None);
        let hover = VehicleParams::default().hover_thrust_n() / 4.0;
        assert_eq!(out.motor_cmd_n, [hover; 4]);
    }

    #[test]
    fn a_roll_error_commands_a_roll_torque_of_the_right_sign() {
        let mut ap = raw_autopilot();
        ap.arm();
        ap.set_reference([0.3, 0.0, 0.0]).unwrap();
        let out = ap.step(0, Some(&meas(0, [0.0; 3])));
        // Positive roll torque: F4 > F2 (eq. 8.12).
        assert!(out.motor_cmd_n[3] > out.motor_cmd_n[1]);
    }

    #[test]
    fn bad_input_is_counted_and_changes_nothing() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 1).unwrap();
        ap.arm();
        ap.set_reference([0.1, 0.2, 0.3]).unwrap();
        assert!(ap.set_reference([f64::NAN, 0.0, 0.0]).is_err());
        assert_eq!(ap.reference_rad(), [0.1, 0.2, 0.3]);
        ap.step(0, Some(&meas(0, [0.0; 3])));
        ap.step(4000, Some(&meas(10, [0.0; 3])));
        ap.step(8000, Some(&meas(20, [f64::NAN, 0.0, 0.0])));
        ap.step(9000, Some(&meas(5, [0.0; 3])));
        // The same sample again is no news either.
        ap.step(9500, Some(&meas(10, [0.0; 3])));
        ap.step(7000, None);
        let r = ap.rejections();
        assert_eq!(
            (
                r.reference_non_finite,
                r.measurement_non_finite,
                r.measurement_stale,
                r.time_backwards
            ),
            (1, 1, 2, 1)
        );
        assert_eq!(
            ap.set_reference([0.0, 1.6, 0.0]).unwrap(),
            ReferenceOutcome::PitchClamped(85f64.to_radians())
        );
    }

    #[test]
    fn an_overridden_command_is_what_the_observer_propagates() {
        let roll_rate_after = |override_it: bool| {
            let mut ap = raw_autopilot();
            ap.arm();
            ap.set_reference([0.5, 0.0, 0.0]).unwrap();
            ap.step(0, Some(&meas(0, [0.0; 3])));
            if override_it {
                ap.override_last_command([VehicleParams::default().hover_thrust_n() / 4.0; 4]);
            }
            ap.step(100_000, None).estimate.unwrap().rates_rad_s[0]
        };
        // The controller's command rolls the model; the hover split does not.
        assert!(roll_rate_after(false) > 0.1);
        assert!(roll_rate_after(true).abs() < 1e-9);
    }

    #[test]
    fn a_late_sample_is_carried_forward_by_what_the_estimate_did_meanwhile() {
        // Disarmed (0 N on every motor, no torque): the model rolls at ~1 rad/s, slowed
        // by the rotational drag. A twin that gets no late sample gives the model's own
        // trajectory: x̂(67 ms) and x̂(107 ms), our clock.
        let first = Measurement {
            time_us: 0,
            euler_rad: [0.0; 3],
            rates_rad_s: Some([1.0, 0.0, 0.0]),
        };
        let fly = |late: Option<Measurement>| {
            let mut ap = raw_autopilot();
            // The first sample arrives at once: ours = theirs + 7 ms.
            ap.step(7_000, Some(&first));
            let mut at_67 = None;
            for k in 1..25u64 {
                let out = ap.step(7_000 + k * 4_000, None);
                if k == 15 {
                    at_67 = out.estimate;
                }
            }
            (
                at_67.unwrap(),
                ap.step(107_000, late.as_ref()).estimate.unwrap(),
            )
        };
        let (x67, x107) = fly(None);
        // A sample of that very trajectory taken at 60 ms (theirs) = 67 ms (ours) arrives
        // at 107 ms, 40 ms late: carried forward it agrees with x̂(107 ms), angle and rate.
        let late = Measurement {
            time_us: 60_000,
            euler_rad: x67.euler_rad,
            rates_rad_s: Some(x67.rates_rad_s),
        };
        let (_, got) = fly(Some(late));
        assert!(
            x107.euler_rad[0] - x67.euler_rad[0] > 0.03,
            "the model moved"
        );
        for k in 0..3 {
            assert!(
                (got.euler_rad[k] - x107.euler_rad[k]).abs() < 1e-9,
                "{got:?} {x107:?}"
            );
            assert!((got.rates_rad_s[k] - x107.rates_rad_s[k]).abs() < 1e-9);
        }
        // On time, a sample is used as is.
        let mut on_time = raw_autopilot();
        on_time.step(7_000, Some(&first));
        let mut m = late;
        m.euler_rad[0] = 0.5;
        let out = on_time.step(67_000, Some(&m));
        assert_eq!(out.estimate.unwrap().euler_rad[0], 0.5);
    }

    /// A step far after the last (a paused process, a tick from a clock that jumped) costs
    /// one gap's work, not work in proportion to the jump, and is counted.
    #[test]
    fn a_clock_jump_is_carried_over_one_gap_only() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 1).unwrap();
        let m = Measurement {
            time_us: 0,
            euler_rad: [0.1, 0.0, 0.0],
            rates_rad_s: None,
        };
        ap.step(0, Some(&m));
        ap.step(
            100_000,
            Some(&Measurement {
                time_us: 100_000,
                ..m
            }),
        );
        // 31 years later: without the bound, 1e12 motor-model steps.
        let out = ap.step(1_000_000_000_000_000, None);
        assert_eq!(ap.rejections().time_jumps, 1);
        assert!(out.motor_cmd_n.iter().all(|f| f.is_finite()));
    }

    /// The autopilot paused for a second while the vehicle turned: the queue it finds is
    /// refused as late, the estimate starts again, and the fresh samples put it on the new
    /// attitude within a second; carried over the pause, it would weigh them against a
    /// confident cloud that predicted a second of forces the motors never saw.
    #[test]
    fn a_paused_autopilot_refuses_the_backlog_and_restarts_its_estimate() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 5).unwrap();
        let sample = |t_us: u64, euler_rad: [f64; 3]| Measurement {
            time_us: t_us,
            euler_rad,
            rates_rad_s: None,
        };
        let a = [0.1, 0.0, 0.0];
        let b = [0.5, -0.2, 0.3];
        // 2 s at rest in a, a sample every 0.1 s arriving 2 ms after it was taken.
        for k in 0..500u64 {
            let t = k * 4_000;
            let m = (k % 25 == 0).then(|| sample(t, a));
            ap.step(t + 2_000, m.as_ref());
        }
        // Paused from 2 s to 3 s: the ten samples taken meanwhile (the vehicle moved to b)
        // arrive at once on resuming; the eight taken more than 0.25 s before are late.
        let resume_us = 3_000_000 + 2_000;
        for k in 0..10u64 {
            ap.step(resume_us, Some(&sample(2_000_000 + k * 100_000, b)));
        }
        assert_eq!(ap.rejections().time_jumps, 1);
        assert_eq!(ap.rejections().measurement_late, 8);
        for k in 1..250u64 {
            let t = 3_000_000 + k * 4_000;
            let m = (k % 25 == 0).then(|| sample(t, b));
            ap.step(t + 2_000, m.as_ref());
        }
        assert_eq!(ap.rejections().measurement_late, 8, "fresh samples used");
        let x = ap.estimate().expect("estimating again").euler_rad;
        for i in 0..3 {
            assert!(
                (x[i] - b[i]).abs() < 2f64.to_radians(),
                "{x:?} against {b:?}"
            );
        }
    }

    /// A transport that became slower for good (every sample 0.4 s old from some moment
    /// on) is not a backlog: after a quarter second of late samples the offset is re-based
    /// and the samples are used again.
    #[test]
    fn a_lasting_delay_rebases_the_clock_offset() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 5).unwrap();
        let sample = |t_us: u64| Measurement {
            time_us: t_us,
            euler_rad: [0.2, 0.0, 0.0],
            rates_rad_s: None,
        };
        let mut delay_us = 1_000;
        let mut late = Vec::new();
        for k in 0..2_000u64 {
            let t = k * 4_000;
            if k == 500 {
                delay_us = 400_000;
            }
            let m = (k % 25 == 0 && t >= delay_us).then(|| sample(t - delay_us));
            ap.step(t, m.as_ref());
            late.push(ap.rejections().measurement_late);
        }
        let refused = *late.last().unwrap();
        assert!((1..=4).contains(&refused), "{refused} refused");
        assert_eq!(late[1_500], late[1_999], "used again after the re-base");
        assert_eq!(ap.rejections().time_jumps, 0);
    }

    /// A plant that restarts in another attitude: the default PF, told of the restart,
    /// is near the new attitude within a few samples; without being told it would carry
    /// its old estimate (the samples of the old clock's future are refused as stale until
    /// the clock is reset, and then weighed against a confident wrong cloud).
    #[test]
    fn a_restarted_sensor_restarts_the_estimate() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 3).unwrap();
        let sample = |t_us: u64, euler_rad: [f64; 3]| Measurement {
            time_us: t_us,
            euler_rad,
            rates_rad_s: None,
        };
        let a = [0.4, -0.3, 1.0];
        let b = [-0.2, 0.25, -2.0];
        // 3 s at rest in attitude a, a sample every 0.1 s (noise-free: the truth exact).
        for k in 0..750u64 {
            let t = k * 4_000;
            let m = (k % 25 == 0).then(|| sample(t, a));
            ap.step(t, m.as_ref());
        }
        let before = ap.estimate().unwrap().euler_rad;
        assert!(
            (0..3).all(|i| (before[i] - a[i]).abs() < 0.05),
            "{before:?}"
        );
        ap.sensor_restarted();
        assert!(
            ap.estimate().is_none(),
            "nothing estimated from the old plant"
        );
        // The new plant, its clock from zero, in attitude b.
        let t0 = 750 * 4_000;
        for k in 0..100u64 {
            let m = (k % 25 == 0).then(|| sample(k * 4_000, b));
            ap.step(t0 + k * 4_000, m.as_ref());
        }
        let after = ap.estimate().expect("estimating again");
        for i in 0..3 {
            let e = tern_model::wrap_pi(after.euler_rad[i] - b[i]);
            assert!(
                e.abs() < 3f64.to_radians(),
                "axis {i}: {after:?} against {b:?}"
            );
        }
    }

    /// Where the companion leads, the observer rests (it takes no sample) and the estimate
    /// is the companion's; a reconfiguration that stops the lead starts the observer again
    /// from the samples that follow, not from where it rested.
    #[test]
    fn a_leading_companion_rests_the_observer_until_a_reconfiguration() {
        let leading = AutopilotConfig {
            torque_bias: TorqueBiasConfig {
                leads: true,
                ..TorqueBiasConfig::default()
            },
            ..AutopilotConfig::default()
        };
        let fly = |ap: &mut Autopilot, from: u64, angles: [f64; 3]| {
            let mut out = None;
            for i in from..from + 5 {
                let t = i * 100_000;
                out = Some(ap.step(t, Some(&Measurement::angles_only(t, angles))));
                for j in 1..25 {
                    ap.step(t + j * 4000, None);
                }
            }
            out.unwrap()
        };
        let mut ap = Autopilot::new(AutopilotConfig::default(), 1).unwrap();
        let before = fly(&mut ap, 0, [0.2, 0.0, 0.0]).health.updates;
        assert!(before > 0 && !ap.flies_on_companion());
        ap.reconfigure(leading).unwrap();
        let out = fly(&mut ap, 5, [0.5, 0.0, 0.0]);
        assert!(ap.flies_on_companion());
        assert_eq!(
            out.health.updates, before,
            "the resting observer took samples"
        );
        assert!((out.estimate.unwrap().euler_rad[0] - 0.5).abs() < 0.05);
        ap.reconfigure(AutopilotConfig::default()).unwrap();
        assert!(!ap.flies_on_companion());
        assert!(
            ap.estimate().is_none(),
            "the observer was flown from where it rested"
        );
        let out = fly(&mut ap, 10, [-0.3, 0.0, 0.0]);
        assert!(out.health.updates > before);
        assert!((out.estimate.unwrap().euler_rad[0] + 0.3).abs() < 0.05);
    }

    #[test]
    fn reconfigure_validates_before_changing_anything() {
        let mut ap = Autopilot::new(AutopilotConfig::default(), 1).unwrap();
        let mut bad = AutopilotConfig::default();
        bad.lqr.r = -1.0;
        assert_eq!(ap.reconfigure(bad).unwrap_err().field, "lqr.r");
        assert_eq!(ap.config().lqr.r, 0.01);
        let mut good = AutopilotConfig::default();
        good.lqr.q_angle = 25.0;
        ap.reconfigure(good).unwrap();
        assert_eq!(ap.config().lqr.q_angle, 25.0);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// The default autopilot (PF and torque-bias companion) on a gyro that reads the
        /// truth (rest) but for spikes of any size, anywhere: its rate restarts, their undoing
        /// and the start's doubt keep the motor commands finite and in range and the
        /// estimate finite.
        #[test]
        fn a_gyro_that_spikes_anywhere_never_breaks_the_default_autopilot(
            spikes in proptest::collection::vec(
                (0usize..30, 0usize..3, prop_oneof![-1e3f64..1e3, -2f64..2.0]),
                0..12,
            ),
        ) {
            let mut cfg = AutopilotConfig::default();
            cfg.pf.particles = 64;
            let mut ap = Autopilot::new(cfg, 3).unwrap();
            ap.arm();
            let _ = ap.set_reference([0.3, -0.2, 0.5]);
            for k in 0..750u64 {
                let t_us = k * 4000;
                let sample = (k % 25 == 0).then(|| {
                    let n = (k / 25) as usize;
                    let mut rates = [0.0; 3];
                    for &(at, axis, v) in &spikes {
                        if at == n {
                            rates[axis] = v;
                        }
                    }
                    Measurement { time_us: t_us, euler_rad: [0.0; 3], rates_rad_s: Some(rates) }
                });
                let out = ap.step(t_us, sample.as_ref());
                prop_assert!(out.motor_cmd_n.iter().all(|f| f.is_finite() && (0.0..=5.0).contains(f)));
                if let Some(x) = ap.estimate() {
                    prop_assert!(x.euler_rad.iter().chain(&x.rates_rad_s).all(|v| v.is_finite()), "{x:?}");
                }
            }
        }
    }

    proptest! {
        #[test]
        fn outputs_are_finite_and_in_range_for_any_measurement_and_reference(
            a in proptest::array::uniform3(-1e3f64..1e3),
            r in proptest::array::uniform3(-1e3f64..1e3),
            refr in proptest::array::uniform3(-10f64..10.0),
        ) {
            let mut ap = Autopilot::new(AutopilotConfig {
                estimator: EstimatorKind::Raw, ..Default::default() }, 1).unwrap();
            ap.arm();
            let _ = ap.set_reference(refr);
            for k in 0..3u64 {
                let out = ap.step(k * 4000, Some(&Measurement { time_us: k * 4000, euler_rad: a, rates_rad_s: Some(r) }));
                prop_assert!(out.motor_cmd_n.iter().all(|f| f.is_finite() && (0.0..=5.0).contains(f)));
            }
        }
    }
}
