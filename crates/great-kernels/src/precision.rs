//! The precision of the packed-weight GEMMs: f32 (the default, and the only one the
//! goldens' acceptance rule holds for) or bf16 products with f32 accumulation, an explicit
//! choice (`--precision bf16`) on CPUs with AVX512_BF16.
//!
//! The choice is read when weights are packed ([`crate::PackedMatrix`]'s constructors,
//! that is when a model is built), so it is process-wide: set it once, before loading.
//! bf16 rounds both operands of each product to 8 significant bits (round to nearest
//! even) and sums in f32 (`vdpbf16ps`: two products per lane and instruction, twice the
//! f32 FMA rate, half the bytes of the transformed inputs and weights). Only the packed
//! GEMMs change (the Winograd convolutions and the packed 1x1 ones: the GRU and the
//! encoders' 3x3 layers); everything else stays f32.

use std::sync::atomic::{AtomicU8, Ordering::Relaxed};

/// Precision of the products of the packed GEMMs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    F32,
    /// bf16 operands, f32 sums.
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            other => Err(format!(
                "unknown precision `{other}` (expected f32 or bf16)"
            )),
        }
    }
}

/// Why a precision cannot be used on this machine.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PrecisionError {
    #[error("--precision bf16 needs a CPU with AVX512_BF16 (and AVX-512F/BW enabled for the kernels); this one has {found} (AMD Zen 4/5 and Intel Sapphire Rapids or later have it)")]
    Bf16Unavailable { found: String },
}

static WEIGHT_PRECISION: AtomicU8 = AtomicU8::new(0);

/// Whether the bf16 kernels can run: the CPU has AVX-512F, AVX-512BW and AVX512_BF16, and
/// the kernel level ([`crate::Isa::current`], capped by `GREAT_KERNELS_ISA`) is AVX-512.
pub fn bf16_available() -> bool {
    bf16_cpu() && crate::Isa::current() == crate::Isa::Avx512
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn bf16_cpu() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
pub(crate) fn bf16_cpu() -> bool {
    false
}

/// Sets the precision of the weights packed from now on; bf16 is refused where
/// [`bf16_available`] is false.
pub fn set_weight_precision(p: Precision) -> std::result::Result<(), PrecisionError> {
    if p == Precision::Bf16 && !bf16_available() {
        let found = if bf16_cpu() {
            format!(
                "AVX512_BF16 but the kernels capped at {}",
                crate::Isa::current().name()
            )
        } else {
            format!(
                "kernels at {} and no AVX512_BF16",
                crate::Isa::detected().name()
            )
        };
        return Err(PrecisionError::Bf16Unavailable { found });
    }
    WEIGHT_PRECISION.store(p as u8, Relaxed);
    Ok(())
}

/// The precision newly packed weights get.
pub fn weight_precision() -> Precision {
    match WEIGHT_PRECISION.load(Relaxed) {
        0 => Precision::F32,
        _ => Precision::Bf16,
    }
}

/// f32 to bf16, rounded to nearest even (what `vcvtne2ps2bf16` does; NaN stays NaN).
pub fn f32_to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// bf16 to f32 (exact).
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even() {
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1).
        assert_eq!(f32_to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: even is 1 + 2^-6.
        assert_eq!(f32_to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        // Just above halfway rounds up.
        assert_eq!(f32_to_bf16(1.0 + 1.0 / 256.0 + 1.0 / 65536.0), 0x3f81);
        assert_eq!(bf16_to_f32(f32_to_bf16(-2.5)), -2.5);
        assert!(bf16_to_f32(f32_to_bf16(f32::NAN)).is_nan());
        assert_eq!(f32_to_bf16(f32::INFINITY), 0x7f80);
    }

    #[test]
    fn parses_and_refuses_unknown_names() {
        assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
        assert_eq!("f32".parse::<Precision>(), Ok(Precision::F32));
        assert!("fp16".parse::<Precision>().unwrap_err().contains("fp16"));
    }
}
