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
