//! Run-time dispatch to code compiled for AVX2: one binary runs everywhere, and where the
//! CPU has AVX2 the hot loops run four `f64` lanes wide.
//!
//! A [`Kernel`] is a piece of work whose [`Kernel::run`] is `#[inline(always)]` (and so is
//! everything it calls): [`dispatch`] runs it inside a function compiled for AVX2 when the
//! CPU has it, so the whole kernel is compiled for AVX2 there, and generically elsewhere.
//! Nothing is FMA-contracted (Rust never contracts on its own), so both give the same bits.

/// Work to run with the widest vectors the CPU has.
pub trait Kernel {
    /// What the work returns.
    type Output;
    /// Does the work. Implementations must be `#[inline(always)]`, and so must what they
    /// call in their hot loops, for [`dispatch`] to compile it for AVX2.
    fn run(self) -> Self::Output;
}

/// Runs `k`, compiled for AVX2 when the CPU has it.
#[inline]
pub fn dispatch<K: Kernel>(k: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // The workspace denies unsafe code; this is its one exception.
            #[allow(unsafe_code)]
            // SAFETY: calling a function compiled for AVX2 needs a CPU with AVX2, which
            // was checked just above.
            return unsafe { run_avx2(k) };
        }
    }
    k.run()
}

/// [`Kernel::run`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn run_avx2<K: Kernel>(k: K) -> K::Output {
    k.run()
}
