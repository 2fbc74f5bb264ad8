//! `L` values of `f64` operated on together: the vocabulary of the vectorized propagation.
//!
//! Every operation is a loop over the lanes that the compiler turns into one vector
//! instruction for `L = 4` under AVX2 ([`crate::simd`]) and into plain scalar code for
//! `L = 1`, so one generic function serves the vectorized cloud and the single particle,
//! with the same bits. [`Lanes::mul_add`] is fused (one rounding) on every CPU: an FMA
//! instruction where the CPU has one, the correctly rounded library `fma` elsewhere.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// `L` lanes of `f64`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lanes<const L: usize>(pub [f64; L]);

/// A per-lane condition.
pub type Mask<const L: usize> = [bool; L];

impl<const L: usize> Lanes<L> {
    /// Every lane `a`.
    #[inline(always)]
    pub fn splat(a: f64) -> Self {
        Self([a; L])
    }

    /// The lanes `s[i..i + L]`.
    #[inline(always)]
    pub fn load(s: &[f64], i: usize) -> Self {
        let s = &s[i..i + L];
        Self(std::array::from_fn(|l| s[l]))
    }

    /// Writes the lanes to `s[i..i + L]`.
    #[inline(always)]
    pub fn store(self, s: &mut [f64], i: usize) {
        s[i..i + L].copy_from_slice(&self.0);
    }

    #[inline(always)]
    fn zip(self, o: Self, f: impl Fn(f64, f64) -> f64) -> Self {
        Self(std::array::from_fn(|l| f(self.0[l], o.0[l])))
    }

    /// `self × b + c` with one rounding.
    #[inline(always)]
    pub fn mul_add(self, b: Self, c: Self) -> Self {
        Self(std::array::from_fn(|l| self.0[l].mul_add(b.0[l], c.0[l])))
    }

    /// `|self|`.
    #[inline(always)]
    pub fn abs(self) -> Self {
        Self(self.0.map(f64::abs))
    }

    /// The larger of each pair (`o` where either is NaN).
    #[inline(always)]
    pub fn max(self, o: Self) -> Self {
        self.zip(o, |a, b| if a > b { a } else { b })
    }

    /// `self ≤ o` per lane (false for NaN).
    #[inline(always)]
    pub fn le(self, o: Self) -> Mask<L> {
        std::array::from_fn(|l| self.0[l] <= o.0[l])
    }

    /// `a` where `m`, else `b`.
    #[inline(always)]
    pub fn select(m: Mask<L>, a: Self, b: Self) -> Self {
        Self(std::array::from_fn(|l| if m[l] { a.0[l] } else { b.0[l] }))
    }

    /// Each lane rounded to the nearest integer, as [`crate::round_even`].
    #[inline(always)]
    pub fn round_even(self) -> Self {
        Self(self.0.map(crate::round_even))
    }

    /// The lanes' bit patterns.
    #[inline(always)]
    pub fn to_bits(self) -> [u64; L] {
        self.0.map(f64::to_bits)
    }

    /// `eˣ` per lane, within 2 ulp of the library's (tested): `x = k ln 2 + r` with
    /// `|r| ≤ ln 2 / 2`, a degree-13 Taylor polynomial of `eʳ`, scaled by `2ᵏ` in two halves
    /// (so results down to the subnormal range come out right). 0 below −745, +∞ above 709.8,
    /// NaN for NaN.
    #[inline(always)]
    pub fn exp(self) -> Self {
        const LN2_HI: f64 = 6.931_471_803_691_238e-1;
        const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
        // 1.5 × 2⁵²: adding it leaves an integer-valued f64's value in the low mantissa bits.
        const SHIFT: f64 = 6_755_399_441_055_744.0;
        const C: [f64; 14] = [
            1.0,
            1.0,
            1.0 / 2.0,
            1.0 / 6.0,
            1.0 / 24.0,
            1.0 / 120.0,
            1.0 / 720.0,
            1.0 / 5_040.0,
            1.0 / 40_320.0,
            1.0 / 362_880.0,
            1.0 / 3_628_800.0,
            1.0 / 39_916_800.0,
            1.0 / 479_001_600.0,
            1.0 / 6_227_020_800.0,
        ];
        let x = Self(self.0.map(|v| v.clamp(-746.0, 710.0)));
        let k = (x * Self::splat(std::f64::consts::LOG2_E)).round_even();
        let r = (-k).mul_add(Self::splat(LN2_HI), x);
        let r = (-k).mul_add(Self::splat(LN2_LO), r);
        let p = horner(r, &C);
        let kb = (k + Self::splat(SHIFT)).to_bits();
        let out: [f64; L] = std::array::from_fn(|l| {
            // k as an integer (two's complement in the low bits), split in two halves.
            let ki = kb[l].wrapping_sub(SHIFT.to_bits()) as i64;
            let k1 = ki >> 1;
            let k2 = ki - k1;
            let pow = |e: i64| f64::from_bits(((e + 1023) as u64) << 52);
            p.0[l] * pow(k1) * pow(k2)
        });
        Self(std::array::from_fn(|l| {
            if self.0[l].is_nan() {
                f64::NAN
            } else {
                out[l]
            }
        }))
    }

    /// `ln x` per lane for positive normal `x`, within 2 ulp of the library's (tested):
    /// `x = 2ᵉ m` with `m` in [√½, √2), `ln m = 2 atanh((m − 1)/(m + 1))` by its series.
    /// Zero, subnormal and negative lanes give −∞, NaN or garbage: callers keep `x` normal.
    #[inline(always)]
    pub fn ln(self) -> Self {
        const LN2_HI: f64 = 6.931_471_803_691_238e-1;
        const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
        // 2 / (2j + 1) for the series of 2 atanh(s) = Σ 2 s^(2j+1) / (2j + 1).
        const C: [f64; 11] = [
            2.0,
            2.0 / 3.0,
            2.0 / 5.0,
            2.0 / 7.0,
            2.0 / 9.0,
            2.0 / 11.0,
            2.0 / 13.0,
            2.0 / 15.0,
            2.0 / 17.0,
            2.0 / 19.0,
            2.0 / 21.0,
        ];
        let bits = self.to_bits();
        let mut e = [0.0; L];
        let mut m = [0.0; L];
        for l in 0..L {
            let raw_e = ((bits[l] >> 52) & 0x7ff) as i64 - 1023;
            let mant = f64::from_bits((bits[l] & 0x000f_ffff_ffff_ffff) | (1023u64 << 52));
            let big = mant > std::f64::consts::SQRT_2;
            m[l] = if big { mant * 0.5 } else { mant };
            e[l] = (raw_e + i64::from(big)) as f64;
        }
        let m = Self(m);
        let e = Self(e);
        let s = (m - Self::splat(1.0)) / (m + Self::splat(1.0));
        let z = s * s;
        let ln_m = s * horner(z, &C);
        let out = e.mul_add(Self::splat(LN2_LO), ln_m);
        let out = e.mul_add(Self::splat(LN2_HI), out);
        Self(std::array::from_fn(|l| {
            let x = self.0[l];
            if x == 0.0 {
                f64::NEG_INFINITY
            } else if x == f64::INFINITY {
                f64::INFINITY
            } else {
                out.0[l]
            }
        }))
    }

    /// Flips the sign of the lanes where `bit` (a 0-or-1 per lane) is 1.
    #[inline(always)]
    pub fn flip_sign(self, bit: [u64; L]) -> Self {
        Self(std::array::from_fn(|l| {
            f64::from_bits(self.0[l].to_bits() ^ (bit[l] << 63))
        }))
    }
}

impl<const L: usize> Add for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        self.zip(o, |a, b| a + b)
    }
}

impl<const L: usize> Sub for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        self.zip(o, |a, b| a - b)
    }
}

impl<const L: usize> Mul for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        self.zip(o, |a, b| a * b)
    }
}

impl<const L: usize> Div for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        self.zip(o, |a, b| a / b)
    }
}

impl<const L: usize> Neg for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        Self(self.0.map(|a| -a))
    }
}

/// `c[0] + z (c[1] + z (c[2] + …))` by Horner's rule, fused.
#[inline(always)]
pub(crate) fn horner<const L: usize>(z: Lanes<L>, c: &[f64]) -> Lanes<L> {
    let mut acc = Lanes::splat(c[c.len() - 1]);
    for &k in c[..c.len() - 1].iter().rev() {
        acc = acc.mul_add(z, Lanes::splat(k));
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place.
    fn ulps(a: f64, b: f64) -> u64 {
        if a == b {
            return 0;
        }
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn exp_and_ln_are_the_library_s_within_two_ulp() {
        let mut worst = (0, 0);
        // A log-spaced sweep plus the edges.
        let mut xs: Vec<f64> = (0..20_001)
            .map(|i| -745.0 + i as f64 * (1454.7 / 20_000.0))
            .collect();
        xs.extend([
            0.0,
            -0.0,
            1e-300,
            -1e-300,
            0.5,
            -0.5,
            1e-8,
            0.34657359,
            -0.34657359,
            709.7,
        ]);
        for x in xs.chunks(4).filter(|c| c.len() == 4) {
            let got = Lanes::<4>([x[0], x[1], x[2], x[3]]).exp();
            for l in 0..4 {
                let want = x[l].exp();
                if want.is_normal() {
                    worst.0 = worst.0.max(ulps(got.0[l], want));
                } else {
                    assert!(
                        (got.0[l] - want).abs() <= 1e-320,
                        "exp({}) {} vs {want}",
                        x[l],
                        got.0[l]
                    );
                }
            }
        }
        let ys: Vec<f64> = (0..20_000)
            .map(|i| (-700.0 + i as f64 * 0.07).exp())
            .collect();
        for y in ys.chunks(4) {
            let got = Lanes::<4>([y[0], y[1], y[2], y[3]]).ln();
            for l in 0..4 {
                worst.1 = worst.1.max(ulps(got.0[l], y[l].ln()));
            }
        }
        assert!(
            worst.0 <= 2 && worst.1 <= 2,
            "worst ulps exp {} ln {}",
            worst.0,
            worst.1
        );
        assert_eq!(Lanes::<1>([-800.0]).exp().0[0], 0.0);
        assert_eq!(Lanes::<1>([800.0]).exp().0[0], f64::INFINITY);
        assert!(Lanes::<1>([f64::NAN]).exp().0[0].is_nan());
        assert_eq!(Lanes::<1>([0.0]).ln().0[0], f64::NEG_INFINITY);
        assert_eq!(Lanes::<1>([1.0]).ln().0[0], 0.0);
    }

    #[test]
    fn lanes_are_their_scalar_operations() {
        let a = Lanes([1.5, -2.0, 0.25, 3.0]);
        let b = Lanes([2.0, 0.5, -4.0, f64::NAN]);
        assert_eq!((a + b).0[..3], [3.5, -1.5, -3.75]);
        assert_eq!((a * b).0[..3], [3.0, -1.0, -1.0]);
        assert_eq!((a - b).0[..3], [-0.5, -2.5, 4.25]);
        assert_eq!((a / b).0[..3], [0.75, -4.0, -0.0625]);
        assert_eq!((-a).0, [-1.5, 2.0, -0.25, -3.0]);
        assert_eq!(a.abs().0, [1.5, 2.0, 0.25, 3.0]);
        // max takes the second where either is NaN; le is false for NaN.
        assert_eq!(a.max(b).0[..3], [2.0, 0.5, 0.25]);
        assert!(a.max(b).0[3].is_nan());
        assert_eq!(a.le(b), [true, true, false, false]);
        assert_eq!(
            Lanes::select([true, false, true, false], a, b).0[..3],
            [1.5, 0.5, 0.25]
        );
        assert_eq!(a.flip_sign([1, 0, 1, 0]).0, [-1.5, -2.0, -0.25, 3.0]);
        // One rounding: (1 + 2⁻⁵²)² − 1 keeps the 2⁻¹⁰⁴ term a separate multiply loses.
        let e = f64::EPSILON;
        let x = Lanes([1.0 + e]);
        assert_eq!(x.mul_add(x, Lanes([-1.0])).0[0], 2.0 * e + e * e);
        assert_eq!(
            horner(Lanes([2.0]), &[1.0, 3.0, 5.0]).0[0],
            1.0 + 2.0 * (3.0 + 2.0 * 5.0)
        );
    }
}
