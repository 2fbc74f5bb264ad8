//! Run-time dispatch to code compiled for AVX2 and FMA: one binary runs everywhere, and
//! where the CPU has them the hot loops run four `f64` lanes wide with fused
//! multiply-adds.
//!
//! A [`Kernel`] is a piece of work whose [`Kernel::run`] is `#[inline(always)]` (and so is
//! everything it calls): [`dispatch`] runs it inside a function compiled for AVX2 and FMA
//! when the CPU has both, so the whole kernel is compiled for them there, and generically
//! elsewhere. Both give the same bits: the compiler never contracts `a × b + c` on its
//! own, and an explicit `mul_add` is correctly rounded either way (the FMA instruction,
//! or the C library's `fma` on a CPU without one, which is slow but exact).

pub use crate::lanes::{Lanes, Mask};

/// Work to run with the widest vectors the CPU has.
pub trait Kernel {
    /// What the work returns.
    type Output;
    /// Does the work. Implementations must be `#[inline(always)]`, and so must what they
    /// call in their hot loops, for [`dispatch`] to compile it for AVX2 and FMA.
    fn run(self) -> Self::Output;
}

/// Runs `k`, compiled for AVX2 and FMA when the CPU has them.
#[inline]
pub fn dispatch<K: Kernel>(k: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // The workspace denies unsafe code; this is one of its two exceptions (the
            // other lends a borrowed closure to tern-estimate's helper threads).
            #[allow(unsafe_code)]
            // SAFETY: calling a function compiled for AVX2 and FMA needs a CPU with both,
            // which was checked just above.
            return unsafe { run_avx2_fma(k) };
        }
    }
    k.run()
}

/// [`Kernel::run`] compiled for AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2_fma<K: Kernel>(k: K) -> K::Output {
    k.run()
}
