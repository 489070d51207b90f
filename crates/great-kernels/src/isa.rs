//! The instruction-set level of the hand-written kernels, chosen once per process from
//! what the CPU has (the shipped binary is built for plain x86-64, so nothing above SSE2
//! may run unless the CPU says it can).
//!
//! `GREAT_KERNELS_ISA=portable|avx2|avx512` caps the level (a level the CPU lacks is never
//! used): `portable` runs the plain-Rust / matrixmultiply paths only, to compare or to test
//! them on a machine that has more. Every kernel that has an ISA-specific version also
//! takes an explicit [`Isa`] so tests can run each level the machine supports.

use std::sync::OnceLock;

/// A kernel level, ordered from the most portable up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Plain Rust (baseline SSE2 on x86-64) and matrixmultiply, which dispatches itself.
    Portable,
    /// AVX2 with FMA (Haswell and later, AMD Zen).
    Avx2Fma,
    /// AVX-512F (Skylake-SP and later Xeons, Zen 4).
    Avx512,
}

impl Isa {
    /// The highest level this CPU supports.
    pub fn detected() -> Isa {
        static D: OnceLock<Isa> = OnceLock::new();
        *D.get_or_init(detect)
    }

    /// Every level this CPU can run, lowest first (for tests).
    pub fn available() -> Vec<Isa> {
        [Isa::Portable, Isa::Avx2Fma, Isa::Avx512]
            .into_iter()
            .filter(|&i| i <= Isa::detected())
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2Fma => "avx2+fma",
            Isa::Avx512 => "avx512f",
        }
    }

    /// The level the kernels use: [`Isa::detected`], capped by `GREAT_KERNELS_ISA`.
    pub fn current() -> Isa {
        static C: OnceLock<Isa> = OnceLock::new();
        *C.get_or_init(|| {
            let cap = match std::env::var("GREAT_KERNELS_ISA").as_deref() {
                Ok("portable") => Isa::Portable,
                Ok("avx2") => Isa::Avx2Fma,
                _ => Isa::Avx512,
            };
            cap.min(Isa::detected())
        })
    }
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Isa {
    if is_x86_feature_detected!("avx512f") {
        Isa::Avx512
    } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        Isa::Avx2Fma
    } else {
        Isa::Portable
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Isa {
    Isa::Portable
}

/// Asks the cache for the lines of `len` floats from `p`, for data a kernel will read soon
/// in a pattern the hardware prefetcher does not follow (no access is made: a prefetch
/// never faults and changes no value, so results stay bit for bit the same).
#[inline(always)]
pub(crate) fn prefetch_run(p: *const f32, len: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        if len == 0 {
            return;
        }
        // One prefetch per 16 floats and one for the last covers every line of the run,
        // however it is aligned.
        let mut off = 0;
        while off < len {
            // SAFETY: SSE is part of x86-64; a prefetch does not access memory.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(off) as *const i8) };
            off += 16;
        }
        // SAFETY: as above.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(len - 1) as *const i8) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, len);
}
