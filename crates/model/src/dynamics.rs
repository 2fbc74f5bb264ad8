//! The attitude state, eq. 8.20-8.25 and the RK4 integrator.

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

    /// [`Dynamics::rk4_step_array`] without a library call, agreeing with it to rounding
    /// (tested to 1e-12): the rotated step ([`Dynamics::rk4_step_rotated`]) where it is
    /// exact, else the polynomial one ([`Dynamics::rk4_step_poly`]).
    #[inline(always)]
    pub fn rk4_step_fast(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [f64; 6] {
        let (y, exact) = self.rk4_step_rotated(x, torque_nm, dt_s);
        if exact {
            y
        } else {
            self.rk4_step_poly(x, torque_nm, dt_s)
        }
    }

    /// [`Dynamics::rk4_step_array`] with [`sin_cos_poly`] at every stage.
    #[inline(always)]
    pub fn rk4_step_poly(&self, x: &[f64; 6], torque_nm: &[f64; 3], dt_s: f64) -> [f64; 6] {
        let f = |y: &[f64; 6]| {
            let (sp, cp) = sin_cos_poly(y[0]);
            let (st, ct) = sin_cos_poly(y[1]);
            self.derivative_sc(y, [sp, cp, st, ct], torque_nm)
        };
        let k1 = f(x);
        let k2 = f(&axpy(x, &k1, 0.5 * dt_s));
        let k3 = f(&axpy(x, &k2, 0.5 * dt_s));
        let k4 = f(&axpy(x, &k3, dt_s));
        rk4_combine(x, [&k1, &k2, &k3, &k4], dt_s)
    }

    /// The cheapest step: `sin`/`cos` of roll and pitch by [`sin_cos_poly`] at the first
    /// stage only, and at the later ones by rotating those by the stage's increment `δ`
    /// (Taylor series of `sin δ`, `cos δ`, exact to rounding for `|δ| ≤ 0.25`). Returns the
    /// step and whether every increment was within that range (a step near gimbal lock or
    /// at extreme rates is not, and must be redone with [`Dynamics::rk4_step_poly`]).
    /// Branch-free, so a loop of it vectorizes.
    #[inline(always)]
    pub fn rk4_step_rotated(
        &self,
        x: &[f64; 6],
        torque_nm: &[f64; 3],
        dt_s: f64,
    ) -> ([f64; 6], bool) {
        let (sp, cp) = sin_cos_poly(x[0]);
        let (st, ct) = sin_cos_poly(x[1]);
        let at = |k: &[f64; 6], h: f64| -> [f64; 4] {
            let (a, b) = rotate(sp, cp, h * k[0]);
            let (c, d) = rotate(st, ct, h * k[1]);
            [a, b, c, d]
        };
        let half = 0.5 * dt_s;
        let k1 = self.derivative_sc(x, [sp, cp, st, ct], torque_nm);
        let k2 = self.derivative_sc(&axpy(x, &k1, half), at(&k1, half), torque_nm);
        let k3 = self.derivative_sc(&axpy(x, &k2, half), at(&k2, half), torque_nm);
        let k4 = self.derivative_sc(&axpy(x, &k3, dt_s), at(&k3, dt_s), torque_nm);
        let worst = (half * k1[0])
            .abs()
            .max((half * k1[1]).abs())
            .max((half * k2[0]).abs())
            .max((half * k2[1]).abs())
            .max((dt_s * k3[0]).abs())
            .max((dt_s * k3[1]).abs());
        let y = rk4_combine(x, [&k1, &k2, &k3, &k4], dt_s);
        (y, worst <= ROTATE_MAX)
    }

    /// `steps` RK4 steps of `dt_s` for every particle of a cloud stored as six component
    /// slices (`x[k][i]` is component k of particle i), with the torque held, compiled for
    /// AVX2 where the CPU has it ([`crate::simd`]).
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
    #[inline(always)]
    pub fn propagate_soa_inline(
        &self,
        x: [&mut [f64]; 6],
        torque_nm: &[f64; 3],
        dt_s: f64,
        steps: usize,
    ) {
        const B: usize = 64;
        if steps == 0 {
            return;
        }
        let [x0, x1, x2, x3, x4, x5] = x;
        let n = x0
            .len()
            .min(x1.len())
            .min(x2.len())
            .min(x3.len())
            .min(x4.len())
            .min(x5.len());
        // The block's inputs, kept for the few particles the rotated step cannot do
        // exactly (allocated, and zeroed, once per call).
        let mut keep = [[0.0; B]; 6];
        let mut redo = [0u8; B];
        let mut start = 0;
        while start < n {
            let len = B.min(n - start);
            let r = start..start + len;
            let (a, b, c) = (&mut x0[r.clone()], &mut x1[r.clone()], &mut x2[r.clone()]);
            let (d, e, f) = (&mut x3[r.clone()], &mut x4[r.clone()], &mut x5[r]);
            for _ in 0..steps {
                // The loop over the block vectorizes.
                for i in 0..len {
                    let s = [a[i], b[i], c[i], d[i], e[i], f[i]];
                    for k in 0..6 {
                        keep[k][i] = s[k];
                    }
                    let (y, exact) = self.rk4_step_rotated(&s, torque_nm, dt_s);
                    redo[i] = u8::from(!exact);
                    a[i] = y[0];
                    b[i] = y[1];
                    c[i] = y[2];
                    d[i] = y[3];
                    e[i] = y[4];
                    f[i] = y[5];
                }
                if redo[..len].iter().any(|&r| r != 0) {
                    for i in (0..len).filter(|&i| redo[i] != 0) {
                        let s = std::array::from_fn(|k| keep[k][i]);
                        let y = self.rk4_step_poly(&s, torque_nm, dt_s);
                        a[i] = y[0];
                        b[i] = y[1];
                        c[i] = y[2];
                        d[i] = y[3];
                        e[i] = y[4];
                        f[i] = y[5];
                    }
                }
            }
            start += len;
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

/// Largest stage increment `δ` the rotated step takes exactly.
const ROTATE_MAX: f64 = 0.25;

/// `(sin(a + δ), cos(a + δ))` from `sin a`, `cos a` and a small `δ` (clamped to
/// ±[`ROTATE_MAX`], beyond which the caller redoes the step).
#[inline(always)]
fn rotate(sin_a: f64, cos_a: f64, delta: f64) -> (f64, f64) {
    let d = delta.clamp(-ROTATE_MAX, ROTATE_MAX);
    let z = d * d;
    // Taylor to δ¹¹ and δ¹²: truncation below 3e-18 for |δ| ≤ 0.25.
    let sd = d
        * (1.0
            + z * (-1.0 / 6.0
                + z * (1.0 / 120.0
                    + z * (-1.0 / 5040.0 + z * (1.0 / 362_880.0 + z * (-1.0 / 39_916_800.0))))));
    let cd = 1.0
        + z * (-0.5
            + z * (1.0 / 24.0
                + z * (-1.0 / 720.0
                    + z * (1.0 / 40_320.0
                        + z * (-1.0 / 3_628_800.0 + z * (1.0 / 479_001_600.0))))));
    (sin_a * cd + cos_a * sd, cos_a * cd - sin_a * sd)
}

/// `x` rounded to the nearest integer (ties to even) by the 1.5 × 2⁵² trick: plain
/// arithmetic, so it vectorizes on any x86-64 (`round` is a library call without
/// SSE4.1). Exact for `|x| < 2⁵¹`; larger values come back as they are or off by one
/// unit of their own magnitude, finite.
#[inline(always)]
pub fn round_even(x: f64) -> f64 {
    const M: f64 = 6_755_399_441_055_744.0;
    (x + M) - M
}

/// `sin x` and `cos x` without a library call and without branches (so that loops over
/// many angles vectorize): Cody-Waite reduction to `|r| ≤ π/4` with a two-part `π/2`, then
/// the Taylor series of both to `r¹⁷`/`r¹⁸` (truncation below 5e-17) and the quadrant
/// chosen by selects. Within 1e-15 of the library's for `|x| ≤ 10π` (tested), 1e-12 at
/// 1e4; beyond `1e6`, or NaN (a diverged particle, never an attitude), it gives `(0, 1)`:
/// finite, so one bad particle cannot poison the weights of the rest.
#[inline(always)]
pub fn sin_cos_poly(x: f64) -> (f64, f64) {
    const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;
    // π/2 split so that n × PIO2_HI is exact for |n| < 2^20.
    const PIO2_HI: f64 = 1.570_796_326_734_125_6;
    const PIO2_LO: f64 = 6.077_100_506_506_192e-11;
    let n = round_even(x * TWO_OVER_PI);
    let r = (x - n * PIO2_HI) - n * PIO2_LO;
    let z = r * r;
    let s = r
        * (1.0
            + z * (-1.0 / 6.0
                + z * (1.0 / 120.0
                    + z * (-1.0 / 5040.0
                        + z * (1.0 / 362_880.0
                            + z * (-1.0 / 39_916_800.0
                                + z * (1.0 / 6_227_020_800.0
                                    + z * (-1.0 / 1_307_674_368_000.0))))))));
    let c = 1.0
        + z * (-0.5
            + z * (1.0 / 24.0
                + z * (-1.0 / 720.0
                    + z * (1.0 / 40_320.0
                        + z * (-1.0 / 3_628_800.0
                            + z * (1.0 / 479_001_600.0
                                + z * (-1.0 / 87_178_291_200.0
                                    + z * (1.0 / 20_922_789_888_000.0))))))));
    // Quadrant q = n mod 4, in floating point (vectorizes without integer conversions).
    // floor(n / 4) for integer n: n / 4 − 0.375 is never a tie.
    let q = n - 4.0 * round_even(n * 0.25 - 0.375);
    let odd = q == 1.0 || q == 3.0;
    let (s1, c1) = if odd { (c, s) } else { (s, c) };
    let sin = if q >= 2.0 { -s1 } else { s1 };
    let cos = if q == 1.0 || q == 2.0 { -c1 } else { c1 };
    if x.abs() <= 1e6 {
        (sin, cos)
    } else {
        (0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn the_fast_rk4_step_is_the_reference_step_to_rounding(
            a in proptest::array::uniform3(-3.1f64..3.1),
            w in proptest::array::uniform3(-20.0f64..20.0),
            t in proptest::array::uniform3(-0.5f64..0.5),
            h in 1e-4f64..0.02,
        ) {
            let d = Dynamics::new(&VehicleParams::default());
            let x = [a[0], a[1].clamp(-1.5, 1.5), a[2], w[0], w[1], w[2]];
            let r = d.rk4_step_array(&x, &t, h);
            let f = d.rk4_step_fast(&x, &t, h);
            for i in 0..6 {
                prop_assert!((r[i] - f[i]).abs() <= 1e-12 * (1.0 + r[i].abs()), "{i}: {} vs {}", r[i], f[i]);
            }
        }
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
