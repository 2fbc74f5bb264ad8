//! The attitude state, eq. 8.20-8.25 and the RK4 integrator.

use crate::lanes::{horner, Lanes};
use crate::VehicleParams;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Attitude state `x = [φ, θ, ψ, P, Q, R]` (eq. 8.42).
///
/// `euler_rad` are the ZYX (yaw-pitch-roll) Euler angles of the FRD body frame relative to
/// NED, rad; `rates_rad_s` are the body angular rates about the FRD axes, rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct State {
    /// `[φ, θ, ψ]` roll, pitch, yaw, rad.
    pub euler_rad: [f64; 3],
    /// `[P, Q, R]` body rates, rad/s.
    pub rates_rad_s: [f64; 3],
}

impl State {
    /// Builds a state from angles (rad) and body rates (rad/s).
    pub fn new(euler_rad: [f64; 3], rates_rad_s: [f64; 3]) -> Self {
        Self {
            euler_rad,
            rates_rad_s,
        }
    }

    /// The state as a flat array `[φ, θ, ψ, P, Q, R]`.
    pub fn to_array(&self) -> [f64; 6] {
        let [a, b, c] = self.euler_rad;
        let [p, q, r] = self.rates_rad_s;
        [a, b, c, p, q, r]
    }

    /// The state from a flat array `[φ, θ, ψ, P, Q, R]`.
    pub fn from_array(x: [f64; 6]) -> Self {
        Self::new([x[0], x[1], x[2]], [x[3], x[4], x[5]])
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    if a > -PI && a <= PI {
        return a;
    }
    let w = a.rem_euclid(2.0 * PI);
    if w > PI {
        w - 2.0 * PI
    } else {
        w
    }
}

/// The medoid of a few angles: the sample with the smallest sum of distances to the
/// others (distances on the circle when `circular`), a median that needs no ordering and
/// ignores a minority of outliers. 0 for no samples.
pub fn angle_medoid(samples: impl Iterator<Item = f64> + Clone, circular: bool) -> f64 {
    let dist = |a: f64, b: f64| {
        if circular {
            wrap_pi(a - b).abs()
        } else {
            (a - b).abs()
        }
    };
    let mut best = (f64::INFINITY, 0.0);
    for a in samples.clone() {
        let cost: f64 = samples.clone().map(|b| dist(a, b)).sum();
        if cost < best.0 {
            best = (cost, a);
        }
    }
    best.1
}

/// Roll, pitch and yaw torques (N·m) from the four motor forces (N), eq. 8.12-8.14.
pub fn torques_from_forces(p: &VehicleParams, forces_n: [f64; 4]) -> [f64; 3] {
    let [f1, f2, f3, f4] = forces_n;
    [
        p.arm_length_m * (f4 - f2),
        p.arm_length_m * (f3 - f1),
        p.drag_thrust_ratio_m * (f1 - f2 + f3 - f4),
    ]
}

/// Rotational kinetic energy `½ ωᵀ J ω`, J.
pub fn kinetic_energy_j(p: &VehicleParams, rates_rad_s: [f64; 3]) -> f64 {
    let j = p.inertia_kg_m2;
    0.5 * (0..3).map(|i| j[i] * rates_rad_s[i].powi(2)).sum::<f64>()
}

/// The attitude dynamics of eq. 8.20-8.25 with precomputed coefficients.
///
/// The kinematics `η̇ = W(η) ω` are singular at cos θ = 0 (gimbal lock); the plant integrates
/// them as written, so a trajectory that reaches ±90° pitch leaves the model's domain. The
/// controller guards that region (see `tern-control`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// `1/Ix, 1/Iy, 1/Iz`, 1/(kg·m²).
    inv_inertia: [f64; 3],
    /// `Iy − Iz, Iz − Ix, Ix − Iy`, kg·m².
    gyro_coeff: [f64; 3],
    /// k_r, N·m·s.
    kr: f64,
}

impl Dynamics {
    /// Precomputes the coefficients of eq. 8.20-8.22 from `p`.
    pub fn new(p: &VehicleParams) -> Self {
        let [ix, iy, iz] = p.inertia_kg_m2;
        Self {
            inv_inertia: [1.0 / ix, 1.0 / iy, 1.0 / iz],
            gyro_coeff: [iy - iz, iz - ix, ix - iy],
            kr: p.rot_drag_nm_s,
        }
    }

    /// The same dynamics on a vehicle whose inertia is this one's times `share`, axis by
    /// axis, as the torques on it feel it (the motors', the drag's), the gyroscopic coupling
    /// keeping this inertia's ratios (exact where the share is the same on every axis: the
    /// coupling depends on the ratios alone; an estimate of three shares that differ only
    /// by their errors would move it otherwise).
    pub fn with_inertia_share(mut self, share: [f64; 3]) -> Self {
        for k in 0..3 {
            self.inv_inertia[k] /= share[k];
            self.gyro_coeff[k] *= share[k];
        }
        self
    }

    /// `ẋ = f(x, u)`: the time derivative of the state for body torques `torque_nm`.
    #[inline]
    pub fn derivative(&self, x: &[f64; 6], torque_nm: &[f64; 3]) -> [f64; 6] {
        let (sphi, cphi) = x[0].sin_cos();
        let (stheta, ctheta) = x[1].sin_cos();
        self.derivative_sc(x, [sphi, cphi, stheta, ctheta], torque_nm)
    }

    /// One classical fourth-order Runge-Kutta step of length `dt_s` with the torque held
    /// constant over the step.
    pub fn rk4_step(&self, x: &State, torque_nm: [f64; 3], dt_s: f64) -> State {
        State::from_array(self.rk4_step_array(&x.to_array(), &torque_nm, dt_s))
    }

    /// [`Dynamics::rk4_step`] on the flat state array.
    #[inline]
    pub fn rk4_step_array(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [f64; 6] {
        let k1 = self.derivative(x, torque_nm);
        let k2 = self.derivative(&axpy(x, &k1, 0.5 * dt_s), torque_nm);
        let k3 = self.derivative(&axpy(x, &k2, 0.5 * dt_s), torque_nm);
        let k4 = self.derivative(&axpy(x, &k3, dt_s), torque_nm);
        rk4_combine(x, [&k1, &k2, &k3, &k4], dt_s)
    }

    /// `∂f/∂x`, the Jacobian of [`Dynamics::derivative`] with respect to the state at `x`
    /// (rows: the derivative's components; columns: the state's), analytic.
    pub fn derivative_jacobian(&self, x: &[f64; 6]) -> [[f64; 6]; 6] {
        let [_, _, _, p, q, r] = *x;
        let (sphi, cphi) = x[0].sin_cos();
        let (stheta, ctheta) = x[1].sin_cos();
        let (inv_c, tan_t) = (1.0 / ctheta, stheta / ctheta);
        let qs_rc = q * sphi + r * cphi;
        let qc_rs = q * cphi - r * sphi;
        let [gx, gy, gz] = self.gyro_coeff;
        let [ix, iy, iz] = self.inv_inertia;
        let kr = self.kr;
        [
            [
                qc_rs * tan_t,
                qs_rc * inv_c * inv_c,
                0.0,
                1.0,
                sphi * tan_t,
                cphi * tan_t,
            ],
            [-qs_rc, 0.0, 0.0, 0.0, cphi, -sphi],
            [
                qc_rs * inv_c,
                qs_rc * stheta * inv_c * inv_c,
                0.0,
                0.0,
                sphi * inv_c,
                cphi * inv_c,
            ],
            [0.0, 0.0, 0.0, -kr * ix, gx * r * ix, gx * q * ix],
            [0.0, 0.0, 0.0, gy * r * iy, -kr * iy, gy * p * iy],
            [0.0, 0.0, 0.0, gz * q * iz, gz * p * iz, -kr * iz],
        ]
    }

    /// `∂x'/∂x`, the Jacobian of one [`Dynamics::rk4_step_array`] of length `dt_s` under the
    /// constant torque `torque_nm` with respect to its starting state, analytic (the chain
    /// rule through the four stages): what carries Fisher information or a covariance along
    /// the plant's exact discrete step.
    pub fn rk4_jacobian(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [[f64; 6]; 6] {
        type M = [[f64; 6]; 6];
        let mul = |a: &M, b: &M| -> M {
            std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..6).map(|k| a[i][k] * b[k][j]).sum())
            })
        };
        // I + c·D
        let id_plus = |d: &M, c: f64| -> M {
            std::array::from_fn(|i| {
                std::array::from_fn(|j| f64::from(u8::from(i == j)) + c * d[i][j])
            })
        };
        let h = dt_s;
        let k1 = self.derivative(x, torque_nm);
        let x2 = axpy(x, &k1, 0.5 * h);
        let k2 = self.derivative(&x2, torque_nm);
        let x3 = axpy(x, &k2, 0.5 * h);
        let k3 = self.derivative(&x3, torque_nm);
        let x4 = axpy(x, &k3, h);
        let d1 = self.derivative_jacobian(x);
        let d2 = mul(&self.derivative_jacobian(&x2), &id_plus(&d1, 0.5 * h));
        let d3 = mul(&self.derivative_jacobian(&x3), &id_plus(&d2, 0.5 * h));
        let d4 = mul(&self.derivative_jacobian(&x4), &id_plus(&d3, h));
        std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                let sum = d1[i][j] + 2.0 * d2[i][j] + 2.0 * d3[i][j] + d4[i][j];
                f64::from(u8::from(i == j)) + h / 6.0 * sum
            })
        })
    }

    /// [`Dynamics::derivative`] with `sin`/`cos` of roll and pitch given.
    #[inline(always)]
    fn derivative_sc(&self, x: &[f64; 6], sc: [f64; 4], torque_nm: &[f64; 3]) -> [f64; 6] {
        let [_, _, _, p, q, r] = *x;
        let [sphi, cphi, stheta, ctheta] = sc;
        let inv_c = 1.0 / ctheta;
        let tan_t = stheta * inv_c;
        let qs_rc = q * sphi + r * cphi;
        [
            p + qs_rc * tan_t,
            q * cphi - r * sphi,
            qs_rc * inv_c,
            (self.gyro_coeff[0] * q * r + torque_nm[0] - self.kr * p) * self.inv_inertia[0],
            (self.gyro_coeff[1] * r * p + torque_nm[1] - self.kr * q) * self.inv_inertia[1],
            (self.gyro_coeff[2] * p * q + torque_nm[2] - self.kr * r) * self.inv_inertia[2],
        ]
    }

    /// The coefficients of the fast derivative for body torques `torque_nm`.
    #[inline(always)]
    fn rate_coef(&self, torque_nm: &[f64; 3]) -> RateCoef {
        RateCoef {
            gyro: std::array::from_fn(|k| self.gyro_coeff[k] * self.inv_inertia[k]),
            torque: std::array::from_fn(|k| torque_nm[k] * self.inv_inertia[k]),
            neg_drag: std::array::from_fn(|k| -self.kr * self.inv_inertia[k]),
        }
    }

    /// [`Dynamics::rk4_step_array`] without a library call, agreeing with it to rounding:
    /// within 1e-13 of `1 + |x|`, divided by the smallest `cos θ` the step reaches (tested
    /// by property), and within 1e-15 over 2·10⁵ random steps of up to 5 ms with `|θ| ≤ 1`
    /// rad and rates up to 10 rad/s (tested; the test prints the worst). The rotated step
    /// ([`Dynamics::rk4_step_rotated`]) where it applies, else the polynomial one
    /// ([`Dynamics::rk4_step_poly`]). The same bits as each particle of
    /// [`Dynamics::propagate_soa`].
    #[inline(always)]
    pub fn rk4_step_fast(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [f64; 6] {
        let (y, exact) = self.rk4_step_rotated(x, torque_nm, dt_s);
        if exact {
            y
        } else {
            self.rk4_step_poly(x, torque_nm, dt_s)
        }
    }

    /// The RK4 step with [`sin_cos_poly`] at every stage (and the fast derivative, whose
    /// rate equations are divided through by the inertia beforehand and fused).
    #[inline(always)]
    pub fn rk4_step_poly(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [f64; 6] {
        let co = self.rate_coef(torque_nm);
        let xs = x.map(|v| Lanes([v]));
        let f = |y: &[Lanes<1>; 6]| {
            let (sp, cp) = sin_cos_lanes(y[0]);
            let (st, ct) = sin_cos_lanes(y[1]);
            derivative_lanes(&co, &[y[3], y[4], y[5]], [sp, cp, st, ct])
        };
        let stage = |k: &[Lanes<1>; 6], h: f64| -> [Lanes<1>; 6] {
            std::array::from_fn(|i| k[i].mul_add(Lanes::splat(h), xs[i]))
        };
        let k1 = f(&xs);
        let k2 = f(&stage(&k1, 0.5 * dt_s));
        let k3 = f(&stage(&k2, 0.5 * dt_s));
        let k4 = f(&stage(&k3, dt_s));
        let two = Lanes::splat(2.0);
        std::array::from_fn(|i| {
            let acc = k3[i].mul_add(two, k2[i].mul_add(two, k1[i])) + k4[i];
            acc.mul_add(Lanes::splat(dt_s / 6.0), xs[i]).0[0]
        })
    }

    /// The cheapest step: `sin`/`cos` of roll and pitch by [`sin_cos_poly`] at the first
    /// stage only, and at the later ones by rotating those by the stage's increment `δ`
    /// (Taylor series of `sin δ`, `cos δ`, exact to rounding for `|δ| ≤ 1/16`: near
    /// gimbal lock `1/cos θ` magnifies any error in them). Returns the step and whether
    /// every increment was within that range (a step near gimbal lock or at extreme rates
    /// is not, and must be redone with [`Dynamics::rk4_step_poly`]). Branch-free: the same
    /// code, four lanes wide, is the vectorized propagation.
    #[inline(always)]
    pub fn rk4_step_rotated(
        &self,
        x: &[f64; 6],
        torque_nm: &[f64; 3],
        dt_s: f64,
    ) -> ([f64; 6], bool) {
        let co = self.rate_coef(torque_nm);
        let xs = x.map(|v| Lanes([v]));
        let half = stages_12(&co, &xs, dt_s);
        let (y, worst) = stages_34(&co, &xs, &half, dt_s);
        (y.map(|v| v.0[0]), worst.le(Lanes::splat(ROTATE_MAX))[0])
    }

    /// `steps` RK4 steps of `dt_s` for every particle of a cloud stored as six component
    /// slices (`x[k][i]` is component k of particle i), with the torque held, compiled for
    /// AVX2 and FMA where the CPU has them ([`crate::simd`]). Each particle gets exactly
    /// [`Dynamics::rk4_step_fast`].
    pub fn propagate_soa(&self, x: [&mut [f64]; 6], torque_nm: &[f64; 3], dt_s: f64, steps: usize) {
        struct Propagate<'a> {
            d: &'a Dynamics,
            x: [&'a mut [f64]; 6],
            torque_nm: &'a [f64; 3],
            dt_s: f64,
            steps: usize,
        }
        impl crate::simd::Kernel for Propagate<'_> {
            type Output = ();
            #[inline(always)]
            fn run(self) {
                self.d
                    .propagate_soa_inline(self.x, self.torque_nm, self.dt_s, self.steps);
            }
        }
        crate::simd::dispatch(Propagate {
            d: self,
            x,
            torque_nm,
            dt_s,
            steps,
        });
    }

    /// [`Dynamics::propagate_soa`] without the dispatch, always inlined: for callers that
    /// run it inside their own [`crate::simd::Kernel`] (with more work per chunk).
    ///
    /// The cloud goes in blocks of 64 particles, and each step over a block in two
    /// passes (RK4 stages 1-2, then 3-4) four particles at a time, the first pass leaving
    /// what the second needs in a scratch block that stays in L1: a whole step per loop
    /// iteration holds more values than the CPU has vector registers, and the spills cost
    /// more than the scratch. The few particles the rotated step cannot take keep their
    /// state through the passes and are redone with [`Dynamics::rk4_step_poly`].
    #[inline(always)]
    pub fn propagate_soa_inline(
        &self,
        x: [&mut [f64]; 6],
        torque_nm: &[f64; 3],
        dt_s: f64,
        steps: usize,
    ) {
        if steps == 0 {
            return;
        }
        let n = x.iter().map(|s| s.len()).min().unwrap_or(0);
        let [x0, x1, x2, x3, x4, x5] = x;
        let co = self.rate_coef(torque_nm);
        // Zeroed once per call, 8 KiB.
        let mut scratch = Scratch::default();
        let (c0, r0) = x0[..n].as_chunks_mut::<BLOCK>();
        let (c1, r1) = x1[..n].as_chunks_mut::<BLOCK>();
        let (c2, r2) = x2[..n].as_chunks_mut::<BLOCK>();
        let (c3, r3) = x3[..n].as_chunks_mut::<BLOCK>();
        let (c4, r4) = x4[..n].as_chunks_mut::<BLOCK>();
        let (c5, r5) = x5[..n].as_chunks_mut::<BLOCK>();
        for (((((a, b), c), d), e), f) in c0.iter_mut().zip(c1).zip(c2).zip(c3).zip(c4).zip(c5) {
            let mut block = [a, b, c, d, e, f];
            for _ in 0..steps {
                self.step_block(&co, torque_nm, &mut block, &mut scratch, BLOCK, dt_s);
            }
        }
        // The last, partial block goes through a copy padded with zeros (a state like any
        // other, whose result is dropped) to a whole number of vectors.
        let tail = [r0, r1, r2, r3, r4, r5];
        let len = tail[0].len();
        if len > 0 {
            let mut pad = [[0.0; BLOCK]; 6];
            for k in 0..6 {
                pad[k][..len].copy_from_slice(&tail[k][..len]);
            }
            let [a, b, c, d, e, f] = &mut pad;
            let mut block = [a, b, c, d, e, f];
            for _ in 0..steps {
                self.step_block(&co, torque_nm, &mut block, &mut scratch, len, dt_s);
            }
            for k in 0..6 {
                tail[k][..len].copy_from_slice(&pad[k][..len]);
            }
        }
    }

    /// One RK4 step of the first `len` particles of a block (rounded up to whole vectors):
    /// stages 1-2, then 3-4, then the redo of any particle the rotated step cannot take.
    #[inline(always)]
    fn step_block(
        &self,
        co: &RateCoef,
        torque_nm: &[f64; 3],
        b: &mut [&mut [f64; BLOCK]; 6],
        s: &mut Scratch,
        len: usize,
        dt_s: f64,
    ) {
        let vectors = len.div_ceil(4).min(BLOCK / 4);
        // `black_box` on the index: the compiler must not vectorize across iterations
        // (each already is four lanes wide; doing it again means shuffles and spills).
        for j in 0..vectors {
            first_pass::<4>(co, b, s, std::hint::black_box(4 * j), dt_s);
        }
        let mut redo = false;
        for j in 0..vectors {
            redo |= second_pass::<4>(co, b, s, std::hint::black_box(4 * j), dt_s);
        }
        if redo {
            // `is_none_or`: a NaN increment is redone too.
            let inexact = |w: f64| w.partial_cmp(&ROTATE_MAX).is_none_or(|o| o.is_gt());
            for i in (0..4 * vectors).filter(|&i| inexact(s.worst[i])) {
                let x = std::array::from_fn(|k| b[k][i]);
                let y = self.rk4_step_poly(&x, torque_nm, dt_s);
                for k in 0..6 {
                    b[k][i] = y[k];
                }
            }
        }
    }
}

/// `a + h k`.
#[inline(always)]
fn axpy(a: &[f64; 6], k: &[f64; 6], h: f64) -> [f64; 6] {
    std::array::from_fn(|i| a[i] + h * k[i])
}

/// The classical RK4 combination `x + h/6 (k1 + 2 k2 + 2 k3 + k4)`.
#[inline(always)]
fn rk4_combine(x: &[f64; 6], k: [&[f64; 6]; 4], dt_s: f64) -> [f64; 6] {
    let [k1, k2, k3, k4] = k;
    std::array::from_fn(|i| x[i] + dt_s / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]))
}

/// `[f(0), f(1), f(2)]`, built in place (`from_fn` of vectors goes through copies).
#[inline(always)]
fn each3<T>(f: impl Fn(usize) -> T) -> [T; 3] {
    [f(0), f(1), f(2)]
}

/// `[f(0), …, f(5)]`, built in place.
#[inline(always)]
fn each6<T>(f: impl Fn(usize) -> T) -> [T; 6] {
    [f(0), f(1), f(2), f(3), f(4), f(5)]
}

/// Particles per block of the vectorized propagation.
const BLOCK: usize = 64;

/// The rate equations 8.20-8.22 divided through by the inertia: `Ṗ = gyro₀ Q R + torque₀
/// + neg_drag₀ P` and likewise for Q and R.
#[derive(Debug, Clone, Copy)]
struct RateCoef {
    gyro: [f64; 3],
    torque: [f64; 3],
    neg_drag: [f64; 3],
}

/// `ẋ` for body rates `w` and `[sin φ, cos φ, sin θ, cos θ]` given.
#[inline(always)]
fn derivative_lanes<const L: usize>(
    co: &RateCoef,
    w: &[Lanes<L>; 3],
    sc: [Lanes<L>; 4],
) -> [Lanes<L>; 6] {
    let [p, q, r] = *w;
    let [sp, cp, st, ct] = sc;
    let psi_dot = q.mul_add(sp, r * cp) * (Lanes::splat(1.0) / ct);
    let rate = |k: usize, u: Lanes<L>, v: Lanes<L>, own: Lanes<L>| {
        (Lanes::splat(co.gyro[k]) * u).mul_add(
            v,
            Lanes::splat(co.neg_drag[k]).mul_add(own, Lanes::splat(co.torque[k])),
        )
    };
    [
        psi_dot.mul_add(st, p),
        q.mul_add(cp, -(r * sp)),
        psi_dot,
        rate(0, q, r, p),
        rate(1, r, p, q),
        rate(2, p, q, r),
    ]
}

/// What RK4 stages 1 and 2 leave for stages 3 and 4.
#[derive(Debug, Clone, Copy)]
struct FirstHalf<const L: usize> {
    /// `sin φ, cos φ, sin θ, cos θ` at the start of the step.
    sc: [Lanes<L>; 4],
    /// `k₁ + 2 k₂`.
    acc: [Lanes<L>; 6],
    /// Stage 3's angle increments `(h/2) k₂` of φ and θ.
    delta: [Lanes<L>; 2],
    /// Stage 3's body rates.
    rates: [Lanes<L>; 3],
    /// The largest `|δ|` so far.
    worst: Lanes<L>,
}

/// RK4 stages 1 and 2 of the rotated step.
#[inline(always)]
fn stages_12<const L: usize>(co: &RateCoef, x: &[Lanes<L>; 6], h: f64) -> FirstHalf<L> {
    let (sp, cp) = sin_cos_lanes(x[0]);
    let (st, ct) = sin_cos_lanes(x[1]);
    let half = Lanes::splat(0.5 * h);
    let w = [x[3], x[4], x[5]];
    let k1 = derivative_lanes(co, &w, [sp, cp, st, ct]);
    let d1 = [half * k1[0], half * k1[1]];
    let (a, b) = rotate(sp, cp, d1[0]);
    let (c, d) = rotate(st, ct, d1[1]);
    let w2 = each3(|i| k1[3 + i].mul_add(half, w[i]));
    let k2 = derivative_lanes(co, &w2, [a, b, c, d]);
    let d2 = [half * k2[0], half * k2[1]];
    let two = Lanes::splat(2.0);
    FirstHalf {
        sc: [sp, cp, st, ct],
        acc: each6(|i| k2[i].mul_add(two, k1[i])),
        delta: d2,
        rates: each3(|i| k2[3 + i].mul_add(half, w[i])),
        worst: d1[0]
            .abs()
            .max(d1[1].abs())
            .max(d2[0].abs())
            .max(d2[1].abs()),
    }
}

/// RK4 stages 3 and 4 and the combination: the step and the largest `|δ|` of the step.
#[inline(always)]
fn stages_34<const L: usize>(
    co: &RateCoef,
    x: &[Lanes<L>; 6],
    f: &FirstHalf<L>,
    h: f64,
) -> ([Lanes<L>; 6], Lanes<L>) {
    let [sp, cp, st, ct] = f.sc;
    let (a, b) = rotate(sp, cp, f.delta[0]);
    let (c, d) = rotate(st, ct, f.delta[1]);
    let k3 = derivative_lanes(co, &f.rates, [a, b, c, d]);
    let full = Lanes::splat(h);
    let d3 = [full * k3[0], full * k3[1]];
    let (a, b) = rotate(sp, cp, d3[0]);
    let (c, d) = rotate(st, ct, d3[1]);
    let w4 = each3(|i| k3[3 + i].mul_add(full, x[3 + i]));
    let k4 = derivative_lanes(co, &w4, [a, b, c, d]);
    let (two, h6) = (Lanes::splat(2.0), Lanes::splat(h / 6.0));
    let y = each6(|i| (k3[i].mul_add(two, f.acc[i]) + k4[i]).mul_add(h6, x[i]));
    (y, f.worst.max(d3[0].abs()).max(d3[1].abs()))
}

/// [`FirstHalf`] of a block, stored by field (`x[k][i]`).
struct Scratch {
    sc: [[f64; BLOCK]; 4],
    acc: [[f64; BLOCK]; 6],
    delta: [[f64; BLOCK]; 2],
    rates: [[f64; BLOCK]; 3],
    worst: [f64; BLOCK],
}

impl Default for Scratch {
    fn default() -> Self {
        Self {
            sc: [[0.0; BLOCK]; 4],
            acc: [[0.0; BLOCK]; 6],
            delta: [[0.0; BLOCK]; 2],
            rates: [[0.0; BLOCK]; 3],
            worst: [0.0; BLOCK],
        }
    }
}

/// Stages 1-2 of particles `i..i + L` of block `b`, into `s`.
#[inline(always)]
fn first_pass<const L: usize>(
    co: &RateCoef,
    b: &[&mut [f64; BLOCK]; 6],
    s: &mut Scratch,
    i: usize,
    h: f64,
) {
    let x = each6(|k| Lanes::<L>::load(&b[k][..], i));
    let f = stages_12(co, &x, h);
    for k in 0..4 {
        f.sc[k].store(&mut s.sc[k], i);
    }
    for k in 0..6 {
        f.acc[k].store(&mut s.acc[k], i);
    }
    for k in 0..2 {
        f.delta[k].store(&mut s.delta[k], i);
    }
    for k in 0..3 {
        f.rates[k].store(&mut s.rates[k], i);
    }
    f.worst.store(&mut s.worst, i);
}

/// Stages 3-4 of particles `i..i + L` of block `b` from `s`: writes the step where the
/// rotated step applies (and leaves the state as it was elsewhere), the step's largest
/// `|δ|` to `s.worst`, and returns whether any particle must be redone.
#[inline(always)]
fn second_pass<const L: usize>(
    co: &RateCoef,
    b: &mut [&mut [f64; BLOCK]; 6],
    s: &mut Scratch,
    i: usize,
    h: f64,
) -> bool {
    let x = each6(|k| Lanes::<L>::load(&b[k][..], i));
    let f = FirstHalf {
        sc: [0, 1, 2, 3].map(|k| Lanes::load(&s.sc[k], i)),
        acc: each6(|k| Lanes::load(&s.acc[k], i)),
        delta: [0, 1].map(|k| Lanes::load(&s.delta[k], i)),
        rates: each3(|k| Lanes::load(&s.rates[k], i)),
        worst: Lanes::load(&s.worst, i),
    };
    let (y, worst) = stages_34(co, &x, &f, h);
    let exact = worst.le(Lanes::splat(ROTATE_MAX));
    for k in 0..6 {
        Lanes::select(exact, y[k], x[k]).store(&mut b[k][..], i);
    }
    worst.store(&mut s.worst, i);
    exact.iter().any(|&e| !e)
}

/// Largest stage increment `δ` the rotated step takes.
const ROTATE_MAX: f64 = 1.0 / 16.0;

/// `(sin(a + δ), cos(a + δ))` from `sin a`, `cos a` and a small `δ`: Taylor series to
/// `δ⁷` and `δ⁸` (truncation below 5e-17 and 2e-19 for `|δ| ≤ 1/16`, so exact to
/// rounding; larger `δ` give garbage that the caller discards).
#[inline(always)]
fn rotate<const L: usize>(sin_a: Lanes<L>, cos_a: Lanes<L>, d: Lanes<L>) -> (Lanes<L>, Lanes<L>) {
    let z = d * d;
    let sd = (d * z).mul_add(horner(z, &[-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0]), d);
    let cd = z.mul_add(
        horner(z, &[-0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40_320.0]),
        Lanes::splat(1.0),
    );
    (
        sin_a.mul_add(cd, cos_a * sd),
        cos_a.mul_add(cd, -(sin_a * sd)),
    )
}

/// `x` rounded to the nearest integer (ties to even) by the 1.5 × 2⁵² trick: plain
/// arithmetic, so it vectorizes on any x86-64 (`round` is a library call without
/// SSE4.1). Exact for `|x| < 2⁵¹`; larger values come back as they are or off by one
/// unit of their own magnitude, finite.
#[inline(always)]
pub fn round_even(x: f64) -> f64 {
    (x + ROUND_SHIFT) - ROUND_SHIFT
}

/// 1.5 × 2⁵²: `x + ROUND_SHIFT` rounds `x` to an integer, held in the low mantissa bits.
const ROUND_SHIFT: f64 = 6_755_399_441_055_744.0;

/// `sin x` and `cos x` without a library call and without branches (so that loops over
/// many angles vectorize): Cody-Waite reduction to `|r| ≤ π/4` with a two-part `π/2`,
/// then Taylor series to `r¹⁵`/`r¹⁶` (truncation below 5e-17 and 2e-18), the quadrant
/// from the low bits of the rounded multiple of π/2. Within 1e-15 of the library's for
/// `|x| ≤ 10π` (tested), 1e-12 at 1e4; beyond `1e6`, or NaN (a diverged particle, never
/// an attitude), it gives `(0, 1)`: finite, so one bad particle cannot poison the weights
/// of the rest.
#[inline(always)]
pub fn sin_cos_poly(x: f64) -> (f64, f64) {
    let (s, c) = sin_cos_lanes(Lanes([x]));
    (s.0[0], c.0[0])
}

/// [`sin_cos_poly`] per lane.
#[inline(always)]
fn sin_cos_lanes<const L: usize>(x: Lanes<L>) -> (Lanes<L>, Lanes<L>) {
    // π/2 in two parts; the reduction is fused, so r is x − n π/2 to ~1e-21 |n|.
    const PIO2_HI: f64 = 1.570_796_326_734_125_6;
    const PIO2_LO: f64 = 6.077_100_506_506_192e-11;
    const SIN: [f64; 7] = [
        -1.0 / 6.0,
        1.0 / 120.0,
        -1.0 / 5040.0,
        1.0 / 362_880.0,
        -1.0 / 39_916_800.0,
        1.0 / 6_227_020_800.0,
        -1.0 / 1_307_674_368_000.0,
    ];
    const COS: [f64; 8] = [
        -0.5,
        1.0 / 24.0,
        -1.0 / 720.0,
        1.0 / 40_320.0,
        -1.0 / 3_628_800.0,
        1.0 / 479_001_600.0,
        -1.0 / 87_178_291_200.0,
        1.0 / 20_922_789_888_000.0,
    ];
    // t = n + 1.5 × 2⁵² with n = round(x 2/π): its mantissa holds 2⁵¹ + n.
    let t = x.mul_add(
        Lanes::splat(std::f64::consts::FRAC_2_PI),
        Lanes::splat(ROUND_SHIFT),
    );
    let n = t - Lanes::splat(ROUND_SHIFT);
    let r = (-n).mul_add(
        Lanes::splat(PIO2_LO),
        (-n).mul_add(Lanes::splat(PIO2_HI), x),
    );
    let z = r * r;
    let s = (r * z).mul_add(horner(z, &SIN), r);
    let c = z.mul_add(horner(z, &COS), Lanes::splat(1.0));
    // Quadrant n mod 4 = the low two bits of t: odd quadrants swap sin and cos, sin is
    // negative in quadrants 2 and 3, cos in 1 and 2.
    let q = t.to_bits();
    let odd = q.map(|b| b & 1 != 0);
    let sin = Lanes::select(odd, c, s).flip_sign(q.map(|b| (b >> 1) & 1));
    let cos = Lanes::select(odd, s, c).flip_sign(q.map(|b| (b.wrapping_add(1) >> 1) & 1));
    let ok = x.abs().le(Lanes::splat(1e6));
    (
        Lanes::select(ok, sin, Lanes::splat(0.0)),
        Lanes::select(ok, cos, Lanes::splat(1.0)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A vehicle of the same inertia shares on every axis is a vehicle of that inertia
    /// (the coupling depends on the inertia's ratios alone); with shares that differ, the
    /// torques and the drag act on the scaled inertia and the coupling stays the model's.
    #[test]
    fn an_inertia_share_scales_what_the_torques_do() {
        let p = VehicleParams::default();
        let x = [0.3, -0.2, 0.9, 0.7, -1.1, 2.3];
        let torque = [0.03, -0.02, 0.004];
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + b.abs());
        for s in [0.8, 1.25] {
            let shared = Dynamics::new(&p)
                .with_inertia_share([s; 3])
                .derivative(&x, &torque);
            let scaled = Dynamics::new(&p.with_inertia_share([s; 3])).derivative(&x, &torque);
            for i in 0..6 {
                assert!(close(shared[i], scaled[i]), "{s}: {shared:?} vs {scaled:?}");
            }
        }
        let share = [0.8, 1.0, 1.5];
        let model = Dynamics::new(&p);
        let shared = model.with_inertia_share(share);
        // The coupling alone (no torque, no drag): the model's.
        let coupling = |d: &Dynamics| {
            let no_drag = Dynamics { kr: 0.0, ..*d };
            no_drag.derivative(&x, &[0.0; 3])
        };
        let (a, b) = (coupling(&shared), coupling(&model));
        for i in 0..6 {
            assert!(close(a[i], b[i]), "{a:?} vs {b:?}");
        }
        // A torque at rest: its acceleration over the scaled inertia.
        let rest = shared.derivative(&[0.0; 6], &torque);
        for k in 0..3 {
            let want = torque[k] / (p.inertia_kg_m2[k] * share[k]);
            assert!(close(rest[3 + k], want), "axis {k}: {rest:?}");
        }
    }

    #[test]
    fn the_analytic_rk4_jacobian_matches_central_differences() {
        let d = Dynamics::new(&VehicleParams::default());
        let torque = [0.03, -0.02, 0.004];
        for x in [
            [0.0; 6],
            [0.5, 0.7, 1.0, 0.3, -0.4, 0.8],
            [-2.9, -1.2, 3.1, -5.0, 4.0, -6.0],
        ] {
            for h in [0.001, 0.004] {
                let got = d.rk4_jacobian(&x, &torque, h);
                for j in 0..6 {
                    let e = 1e-6;
                    let (mut a, mut b) = (x, x);
                    a[j] += e;
                    b[j] -= e;
                    let (fa, fb) = (
                        d.rk4_step_array(&a, &torque, h),
                        d.rk4_step_array(&b, &torque, h),
                    );
                    for i in 0..6 {
                        let fd = (fa[i] - fb[i]) / (2.0 * e);
                        assert!(
                            (got[i][j] - fd).abs() < 1e-7 * (1.0 + fd.abs()),
                            "x {x:?} h {h}: d{i}/d{j} {} vs {fd}",
                            got[i][j]
                        );
                    }
                }
            }
        }
    }
    use proptest::prelude::*;

    proptest! {
        /// Agreement to rounding, as well conditioned as the step is: near gimbal lock
        /// `1/cos θ` magnifies any rounding difference (both are correct to rounding), so
        /// the bound is 1e-13 relative divided by the smallest `cos θ` the step can reach
        /// (at `|θ| + h (|Q| + |R|)`). A step that could reach within 0.02 rad of ±90°
        /// pitch (out of the model's domain) is shortened.
        #[test]
        fn the_fast_rk4_step_is_the_reference_step_to_rounding(
            a in proptest::array::uniform3(-3.1f64..3.1),
            pitch in -1.5f64..1.5,
            w in proptest::array::uniform3(-20.0f64..20.0),
            t in proptest::array::uniform3(-0.5f64..0.5),
            h in 1e-4f64..0.02,
        ) {
            let d = Dynamics::new(&VehicleParams::default());
            let x = [a[0], pitch, a[2], w[0], w[1], w[2]];
            // Shorten the step that could reach within 0.02 rad of ±90° pitch.
            let h = h.min((PI / 2.0 - 0.02 - pitch.abs()) / (w[1].abs() + w[2].abs()));
            let r = d.rk4_step_array(&x, &t, h);
            let f = d.rk4_step_fast(&x, &t, h);
            let c = (pitch.abs() + h * (w[1].abs() + w[2].abs())).cos();
            for i in 0..6 {
                let tol = 1e-13 * (1.0 + r[i].abs()) / c;
                prop_assert!((r[i] - f[i]).abs() <= tol, "{i}: {} vs {} (tol {tol})", r[i], f[i]);
            }
        }
    }

    #[test]
    fn away_from_gimbal_lock_the_fast_step_is_the_reference_to_an_ulp_or_two() {
        let d = Dynamics::new(&VehicleParams::default());
        let mut s: u64 = 12345;
        let mut u = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut worst = 0.0f64;
        for _ in 0..200_000 {
            let mut x = [0.0; 6];
            for (k, v) in x.iter_mut().enumerate() {
                *v = match k {
                    0 | 2 => 6.2 * u() - 3.1,
                    1 => 2.0 * u() - 1.0,
                    _ => 20.0 * u() - 10.0,
                };
            }
            let t = [u() - 0.5, u() - 0.5, 0.1 * u() - 0.05];
            let h = 0.005 * u() + 1e-4;
            let (r, f) = (d.rk4_step_array(&x, &t, h), d.rk4_step_fast(&x, &t, h));
            for i in 0..6 {
                worst = worst.max((r[i] - f[i]).abs() / (1.0 + r[i].abs()));
            }
        }
        println!("worst |fast − reference| / (1 + |reference|): {worst:.2e}");
        assert!(worst <= 1e-15, "{worst}");
    }

    #[test]
    fn round_even_rounds_to_the_nearest_integer_ties_to_even() {
        for (x, r) in [
            (0.4, 0.0),
            (0.5, 0.0),
            (1.5, 2.0),
            (2.5, 2.0),
            (-2.5, -2.0),
            (-0.6, -1.0),
            (1e9 + 0.7, 1e9 + 1.0),
        ] {
            assert_eq!(round_even(x), r, "{x}");
        }
        for k in -1000..1000 {
            let x = k as f64 * 0.37 + 0.01;
            if (x.abs().fract() - 0.5).abs() > 1e-9 {
                // Away from ties it is `round`.
                assert_eq!(round_even(x), x.round(), "{x}");
            }
        }
    }

    #[test]
    fn the_polynomial_sin_cos_is_the_librarys_to_rounding() {
        let mut worst = 0.0f64;
        for k in -200_000..=200_000 {
            let x = k as f64 * 5e-5 * std::f64::consts::PI; // ±10π, every quadrant
            let (s, c) = sin_cos_poly(x);
            worst = worst.max((s - x.sin()).abs()).max((c - x.cos()).abs());
        }
        assert!(worst < 1e-15, "worst {worst}");
        let (s, c) = sin_cos_poly(12_345.678);
        assert!((s - 12_345.678f64.sin()).abs() < 1e-12 && (c - 12_345.678f64.cos()).abs() < 1e-12);
        // A diverged particle stays finite.
        assert_eq!(sin_cos_poly(1e300), (0.0, 1.0));
        assert_eq!(sin_cos_poly(f64::NAN), (0.0, 1.0));
    }

    #[test]
    fn the_soa_propagation_is_the_fast_step_per_particle_and_the_reference_to_rounding() {
        let d = Dynamics::new(&VehicleParams::default());
        let n = 37; // not a multiple of any vector width
        let mut cloud: [Vec<f64>; 6] = std::array::from_fn(|k| {
            (0..n)
                .map(|i| 0.01 * (i as f64) * (k as f64 + 1.0) - 0.2)
                .collect()
        });
        // Two particles whose stage increments exceed the rotated step's range (near
        // gimbal lock, fast): the block redoes them with the all-polynomial step.
        for (i, v) in [
            (5, [0.3, 1.55, 0.1, 20.0, -15.0, 10.0]),
            (36, [-2.0, -1.52, 3.0, -30.0, 25.0, 5.0]),
        ] {
            for k in 0..6 {
                cloud[k][i] = v[k];
            }
        }
        let dd = Dynamics::new(&VehicleParams::default());
        let (_, exact) =
            dd.rk4_step_rotated(&[0.3, 1.55, 0.1, 20.0, -15.0, 10.0], &[0.0; 3], 0.002);
        assert!(!exact, "the test must exercise the redo path");
        let t = [0.02, -0.01, 0.003];
        let expect: Vec<[f64; 6]> = (0..n)
            .map(|i| {
                let mut s: [f64; 6] = std::array::from_fn(|k| cloud[k][i]);
                for _ in 0..3 {
                    s = d.rk4_step_fast(&s, &t, 0.002);
                }
                s
            })
            .collect();
        let start = cloud.clone();
        let [a, b, c, e, f, g] = &mut cloud;
        d.propagate_soa([a, b, c, e, f, g], &t, 0.002, 3);
        for (i, s) in expect.iter().enumerate() {
            let mut r: [f64; 6] = std::array::from_fn(|k| start[k][i]);
            for _ in 0..3 {
                r = d.rk4_step_array(&r, &t, 0.002);
            }
            for k in 0..6 {
                assert_eq!(cloud[k][i], s[k], "particle {i} component {k}");
                assert!(
                    (cloud[k][i] - r[k]).abs() <= 1e-12 * (1.0 + r[k].abs()),
                    "particle {i} component {k}"
                );
            }
        }
    }

    #[test]
    fn the_medoid_ignores_a_minority_of_outliers_and_wraps_on_the_circle() {
        let v = [0.1, 0.12, 3.0, 0.09, -2.5, 0.11, 0.1];
        assert_eq!(angle_medoid(v.iter().copied(), false), 0.1);
        // Around ±π: 3.1 and −3.1 are 0.08 rad apart, 0.0 is the outlier.
        let w = [3.1, -3.1, 3.12, 0.0, -3.13];
        let m = angle_medoid(w.iter().copied(), true);
        assert!(m.abs() > 3.0, "{m}");
        assert_eq!(angle_medoid(std::iter::empty(), true), 0.0);
    }

    #[test]
    fn torque_free_rk4_without_drag_keeps_kinetic_energy() {
        // With k_r = 0 and no torque, Euler's equations conserve ½ωᵀJω exactly; RK4 at
        // 1 kHz must hold it to 1e-6 (relative) over 10 s even for a tumbling body.
        let p = VehicleParams {
            rot_drag_nm_s: 0.0,
            ..Default::default()
        };
        let d = Dynamics::new(&p);
        let mut x = State::new([0.1, 0.2, 0.3], [2.0, -1.5, 3.0]);
        let e0 = kinetic_energy_j(&p, x.rates_rad_s);
        for _ in 0..10_000 {
            x = d.rk4_step(&x, [0.0; 3], 1e-3);
        }
        let e1 = kinetic_energy_j(&p, x.rates_rad_s);
        assert!(((e1 - e0) / e0).abs() < 1e-6, "energy drift {e0} -> {e1}");
        // The motion was not trivial: the rates changed direction.
        assert!((x.rates_rad_s[0] - 2.0).abs() > 1e-3);
    }

    #[test]
    fn rate_drag_decays_exponentially_in_closed_form() {
        // A pure yaw rate with no torque obeys Ṙ = −k_r R / Iz (gyroscopic terms vanish).
        let p = VehicleParams::default();
        let d = Dynamics::new(&p);
        let mut x = State::new([0.0; 3], [0.0, 0.0, 1.0]);
        for _ in 0..1000 {
            x = d.rk4_step(&x, [0.0; 3], 1e-3);
        }
        let expect = (-p.rot_drag_nm_s / p.inertia_kg_m2[2] * 1.0).exp();
        assert!((x.rates_rad_s[2] - expect).abs() < 1e-9);
        // and ψ = ∫R = Iz/k_r (1 − e^{−k_r t/Iz}).
        let psi = p.inertia_kg_m2[2] / p.rot_drag_nm_s * (1.0 - expect);
        assert!((x.euler_rad[2] - psi).abs() < 1e-9);
    }

    #[test]
    fn torque_map_matches_eq_8_12_to_8_14() {
        let p = VehicleParams::default();
        let u = torques_from_forces(&p, [1.0, 2.0, 3.0, 4.0]);
        assert!((u[0] - 0.255 * 2.0).abs() < 1e-15);
        assert!((u[1] - 0.255 * 2.0).abs() < 1e-15);
        assert!((u[2] - 2.4e-3 * (-2.0)).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn wrap_pi_lands_in_range_and_keeps_the_angle(a in -1e4f64..1e4) {
            let w = wrap_pi(a);
            prop_assert!(w > -PI - 1e-12 && w <= PI + 1e-12);
            prop_assert!(((a - w) / (2.0 * PI)).fract().abs() < 1e-9
                || (1.0 - ((a - w) / (2.0 * PI)).fract().abs()) < 1e-9);
        }
    }
}
