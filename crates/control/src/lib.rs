//! # tern-control: feedback linearization, LQR and the mixer
//!
//! The attitude controller of the chapter, as independent pieces:
//!
//! - [`FeedbackLinearization`]: the linearizing law `u = J W⁻¹ (v − Ẇ ω) − c(ω)`
//!   (eq. 8.49-8.53), which turns the attitude dynamics into three double integrators
//!   `η̈ = v` (Brunovsky form, eq. 8.54). Near gimbal lock (cos θ → 0) the law evaluates
//!   its kinematic matrices at a clamped pitch, so it never yields NaN, and every torque it
//!   returns is finite;
//! - [`riccati`]: general continuous (CARE, matrix-sign-function method) and discrete (DARE,
//!   structured doubling) algebraic Riccati solvers on `nalgebra`, with [`riccati::lqr`] and
//!   [`riccati::dlqr`] on top, and [`riccati::c2d_zoh`] for zero-order-hold discretisation;
//! - [`BrunovskyLqr`]: the paper's outer loop `v = −K (z − z_ref)` on
//!   `z = [φ, φ̇, θ, θ̇, ψ, ψ̇]`, designed in continuous time (Q = 100 I6, R = 0.01 I3, as in
//!   the paper) or for a sampled loop;
//! - the baselines it is compared with: [`HoverLqr`] (the same weights on the model
//!   linearized at hover, no cancellation) and [`Pid`] (PX4's cascade: quaternion attitude
//!   error → body-rate setpoint → rate PID), selected by [`ControllerKind`];
//! - [`Mixer`]: torques and collective thrust to four motor forces, with explicit
//!   saturation handling (roll and pitch keep priority over yaw) and a report of what was
//!   cut.
//!
//! Boundaries: pure functions of their inputs; no I/O, no clock, no randomness. The
//! estimator that feeds the controller lives in `tern-estimate`; the pipeline that wires
//! them together lives in `tern-autopilot`.
//!
//! ```
//! use tern_control::{BrunovskyLqr, LqrConfig};
//! let lqr = BrunovskyLqr::design(&LqrConfig::default(), 0.004).unwrap();
//! let k = lqr.axis_gain(0);
//! assert!((k[0] - 100.0).abs() < 1e-6 && (k[1] - 10200f64.sqrt()).abs() < 1e-6);
//! ```

mod baseline;
mod fl;
mod lqr;
mod mixer;
pub mod riccati;

pub use baseline::{ControllerKind, HoverLqr, Pid, PidConfig};
pub use fl::FeedbackLinearization;
pub use lqr::{BrunovskyLqr, LqrConfig, LqrDesign};
pub use mixer::{MixOutput, Mixer, Saturation};
