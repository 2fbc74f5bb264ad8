//! # tern-model: the quadrotor's attitude physics
//!
//! This crate is the single source of truth for the physics that both the plant (the
//! "real" vehicle) and the autopilot's own model (its copy, possibly mismatched) use:
//!
//! - [`VehicleParams`]: Table 8.1 of the chapter (mass, inertia, arm length, drag ratio,
//!   rotational drag) plus the motor limits, loadable through `serde` and checked by
//!   [`VehicleParams::validate`];
//! - [`State`] and [`Dynamics`]: the attitude state `x = [φ, θ, ψ, P, Q, R]` (ZYX Euler
//!   angles of FRD body relative to NED, rad; body rates, rad/s) and eq. 8.20-8.25, with a
//!   fixed-step classical RK4 integrator ([`Dynamics::rk4_step`]);
//! - [`torques_from_forces`]: the torque map of eq. 8.12-8.14 (motor forces in N to roll,
//!   pitch and yaw torques in N·m);
//! - [`Motors`]: each force saturated to `[0, max_force_n]` and rate-limited to
//!   `±rate_limit_n_s` before it reaches the dynamics;
//! - [`euler_to_quat`], [`euler_from_wire_quat`]: attitude as MAVLink carries it (q = w, x,
//!   y, z, NED to FRD) and the validated single-precision wire path;
//! - [`Measurement`]: a time-stamped sensor sample (noisy angles, and body rates where a gyro
//!   measures them, [`RateSensor`]);
//! - [`NoiseSpec`]: zero-mean noise families (Gaussian, Student-t, uniform, Gaussian with
//!   outliers), each parameterised by its variance, sampled from a caller-provided RNG.
//!
//! Boundaries: no I/O, no clock, no global RNG. Time steps and random number generators
//! are always passed in, so every simulation is reproducible from its seed.
//!
//! ```
//! use tern_model::{Dynamics, State, VehicleParams};
//! let p = VehicleParams::default();
//! let dynamics = Dynamics::new(&p);
//! // A pure roll torque from rest spins the vehicle up about its x axis.
//! let x = dynamics.rk4_step(&State::default(), [0.01, 0.0, 0.0], 0.001);
//! assert!(x.rates_rad_s[0] > 0.0 && x.rates_rad_s[1] == 0.0);
//! ```

mod attitude;
mod dynamics;
mod lanes;
mod motor;
mod noise;
mod params;
mod sensor;
pub mod simd;

pub use attitude::{
    euler_from_wire_quat, euler_to_quat, quat_to_euler, to_wire_f32, wire_quat_from_euler,
    QuatError, UNIT_QUAT_TOLERANCE,
};
pub use dynamics::{
    angle_medoid, kinetic_energy_j, round_even, sin_cos_poly, torques_from_forces, wrap_pi,
    Dynamics, State,
};
pub use motor::Motors;
pub use noise::{
    location_fisher_information, NoiseFamily, NoiseSpec, MAX_DOF, MAX_HALF_WIDTH,
    MAX_NOISE_VARIANCE,
};
pub use params::{
    exact_array, require_in, require_non_negative, require_positive, require_step, FieldError,
    MotorParams, UnknownName, VehicleParams, MAX_STEP_S, MIN_STEP_S,
};
pub use sensor::{Measurement, RateSensor};
