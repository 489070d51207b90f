//! Test support shared by every crate: golden files written by tools/ and the one table
//! of tolerances.
//!
//! Goldens are safetensors files of f32/f64 tensors computed by torch on CPU. A port is
//! compared to the float64 result, so the bound is about f32 rounding, not about
//! implementation freedom: each tolerance below says which rounding it covers.

use crate::Tensor;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Absolute + relative bound: |a - e| <= abs + rel * |e| per element.
#[derive(Debug, Clone, Copy)]
pub struct Tolerance {
    pub abs: f32,
    pub rel: f32,
}

/// Element-wise ops computed in the same order as torch (activations, copies, layout,
/// pooling over <= 25 taps): a few f32 ulps at most.
pub const ELEMENTWISE: Tolerance = Tolerance {
    abs: 1e-6,
    rel: 4e-6,
};
/// Reductions and normalisations over up to ~10^4 elements in f32 (softmax, LayerNorm,
/// InstanceNorm over planes): error grows like sqrt(n) * eps * |value|.
pub const REDUCTION: Tolerance = Tolerance {
    abs: 2e-5,
    rel: 2e-5,
};
/// Softmax outputs (probabilities), element by element. Each p_i = exp(x_i - m) / S: the
/// rounding of x_i - m (|x_i - m| * 2^-24, with |x_i - m| <= ~40 in the goldens) becomes a
/// relative error of exp, and the f32 sum S of n <= ~300 terms adds <= n * 2^-24 / 2 in the
/// typical case; together well under 2e-5 *relative*. The absolute part is tiny on purpose:
/// REDUCTION's 2e-5 would accept any error below 2e-5 in a probability, which hides the
/// sink-competition +1e-6 (a plain softmax would pass as a sink softmax).
pub const PROBABILITY: Tolerance = Tolerance {
    abs: 1e-9,
    rel: 2e-5,
};
/// Dot products of length K up to ~5000 (convolutions, GEMM, attention) with unit-scale
/// inputs: the f32 error of a K-term sum is about sqrt(K) * 6e-8 * sum|a_i b_i|, i.e.
/// ~1e-5 relative to the terms for K = 5000.
pub const DOT: Tolerance = Tolerance {
    abs: 1e-4,
    rel: 1e-4,
};
/// One network block (great-model's tests/blocks.rs) in f32 against float64 on the same
/// f32 inputs and weights; `abs` is in units of the block's largest |output| (apply it with
/// [`Tolerance::scaled`]). A block is a short chain of f32 dot products of K <= ~3500
/// terms (ConvGRU: 384 x 3x3) and norms / softmaxes over <= ~1000 elements; a K-term sum
/// of mixed-sign terms rounds to ~sqrt(K) * 2^-24 of its largest partial sums, which for
/// these unit-scale blocks is of order 1e-6 of the output scale. Measured: torch's own f32
/// forward stays within 8.3e-7 of the scale on every block (tools/goldens/blocks.py
/// records it per case), ours within 1.0e-6; the bound is 2x that. DOT (1e-4) is far too
/// loose here: it accepts attention without its +1e-6 sink competition, which moves these
/// outputs by 0.4e-5..3e-5 of their scale.
pub const BLOCK: Tolerance = Tolerance {
    abs: 2e-6,
    rel: 2e-6,
};
/// Fast kernels against their own plain reference (both f32; they differ only in
/// summation order): same bound as DOT.
pub const FAST_VS_REFERENCE: Tolerance = DOT;
/// Winograd F(4x4, 3x3) against the plain f32 sum, unit-scale inputs. Its transforms scale
/// by up to 5 and 8 and add six terms per axis before and after the GEMM, which multiplies
/// the rounding of F(2x2) by about 10: simulated on 384-channel layers, 1.2e-5 against
/// 1.1e-6 of the output scale (a direct f32 sum: a few 1e-6); measured on the kernel test
/// cases, at most 2.1e-4 on outputs of scale ~10, twice DOT's bound. This bound is 5x DOT;
/// a wrong transform coefficient errs by O(1) of the scale.
pub const WINOGRAD_F4: Tolerance = Tolerance {
    abs: 5e-4,
    rel: 5e-4,
};
/// Winograd F(6x6, 3x3) against the plain f32 sum: [`WINOGRAD_F4`]'s bound, which it meets
/// with the same margin on the kernel test cases (at most 4.2e-4 on outputs of scale ~10,
/// 0.37 of the bound, against F(4x4)'s 2.3e-4 and 0.36): its rounding is 2-3x F(4x4)'s
/// in absolute terms, still far below the O(1) error of a wrong coefficient.
pub const WINOGRAD_F6: Tolerance = WINOGRAD_F4;
/// A block whose convolutions run on F(4x4, 3x3) (the update block's layers, see
/// great_model::layers::Conv2d::fast_winograd), against float64, `abs` in units of the
/// block's largest |output| as for [`BLOCK`]: BLOCK's rule (2x the measured error)
/// applied to F(4x4)'s measured error, 7.4e-6 of the scale on the ConvGRU block. The same
/// blocks are held to BLOCK with GREAT_KERNELS_WINOGRAD=2 (every layer on F(2x2)).
pub const BLOCK_WINOGRAD_F4: Tolerance = Tolerance {
    abs: 1.5e-5,
    rel: 2e-6,
};

/// A block whose convolutions run on F(6x6, 3x3) (the IGEV family's update block, the RAFT
/// family's ConvGRUs, at the AVX-512 level, see great_model::update::UpdateTiles), against
/// float64, as [`BLOCK_WINOGRAD_F4`]: 2x the largest measured error, 2.55e-5 of the scale on
/// Selective's 3x3 ConvGRU (F(4x4) there: 9.0e-6; F(6x6)'s transforms scale by up to
/// 21/4 and 32 over eight terms a side, about 2-3x F(4x4)'s rounding on these blocks).
pub const BLOCK_WINOGRAD_F6: Tolerance = Tolerance {
    abs: 5.1e-5,
    rel: 2e-6,
};

/// The bound for a block whose 3x3 convolutions run on the Winograd tile with `m`
/// outputs a side (great_kernels::WinogradTile::m of the tile the kernels run, e.g.
/// `UpdateTiles::IGEV.running_at(Isa::current())`): [`BLOCK_WINOGRAD_F4`] for 4,
/// [`BLOCK_WINOGRAD_F6`] for 6, [`BLOCK`] for F(2x2) and where the environment turns
/// Winograd off (`GREAT_KERNELS_WINOGRAD=0`; CI runs the model tests with `=2` too).
pub fn block_tolerance_winograd(m: usize) -> Tolerance {
    match (std::env::var("GREAT_KERNELS_WINOGRAD").as_deref(), m) {
        (Ok("0"), _) => BLOCK,
        (_, 6) => BLOCK_WINOGRAD_F6,
        (_, 4) => BLOCK_WINOGRAD_F4,
        _ => BLOCK,
    }
}

impl Tolerance {
    /// The same bound with `abs` multiplied by `scale` (for bounds, like [`BLOCK`], whose
    /// absolute part is relative to the size of the values compared).
    pub fn scaled(self, scale: f32) -> Tolerance {
        Tolerance {
            abs: self.abs * scale,
            rel: self.rel,
        }
    }
}

/// Summary of |actual - expected| over all elements.
#[derive(Debug, Clone, Copy)]
pub struct DiffStats {
    pub mean: f64,
    pub p99: f64,
    pub max: f64,
    /// Largest |d| / (abs + rel * |e|); <= 1 means within tolerance.
    pub worst_ratio: f64,
}

/// Compares element-wise; NaN anywhere in `actual` gives infinite stats.
pub fn diff_stats(actual: &[f32], expected: &[f32], tol: Tolerance) -> DiffStats {
    assert_eq!(actual.len(), expected.len(), "length mismatch");
    let mut diffs: Vec<f64> = Vec::with_capacity(actual.len());
    let mut worst = 0.0f64;
    for (&a, &e) in actual.iter().zip(expected) {
        let d = if a.is_finite() {
            (a as f64 - e as f64).abs()
        } else {
            f64::INFINITY
        };
        let bound = tol.abs as f64 + tol.rel as f64 * (e as f64).abs();
        worst = worst.max(d / bound);
        diffs.push(d);
    }
    let n = diffs.len().max(1) as f64;
    let mean = diffs.iter().sum::<f64>() / n;
    let max = diffs.iter().copied().fold(0.0, f64::max);
    diffs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let p99 = diffs
        .get(((diffs.len() as f64 * 0.99).ceil() as usize).saturating_sub(1))
        .copied()
        .unwrap_or(0.0);
    DiffStats {
        mean,
        p99,
        max,
        worst_ratio: worst,
    }
}

/// Panics (this is test code) with a readable report when `actual` is not within `tol`.
#[track_caller]
pub fn assert_close(name: &str, actual: &Tensor, expected: &Tensor, tol: Tolerance) {
    assert_eq!(actual.shape(), expected.shape(), "{name}: shape");
    let s = diff_stats(actual.data(), expected.data(), tol);
    assert!(
        s.worst_ratio <= 1.0,
        "{name}: outside tolerance {tol:?}: max |d| = {:.3e}, mean {:.3e}, p99 {:.3e}, worst ratio {:.2}",
        s.max,
        s.mean,
        s.p99,
        s.worst_ratio
    );
}

/// The repository root (two levels above a crate's manifest).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repo root")
}

/// `testdata/<rel>` under the repository root.
pub fn testdata(rel: &str) -> PathBuf {
    repo_root().join("testdata").join(rel)
}

/// Loads every tensor of a golden safetensors file as f32 (f64 and f16 are converted).
pub fn load_golden(path: &Path) -> HashMap<String, Tensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            safetensors::Dtype::F64 => raw
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32)
                .collect(),
            safetensors::Dtype::I64 => raw
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32)
                .collect(),
            safetensors::Dtype::I32 => raw
                .chunks_exact(4)
                .map(|b| i32::from_le_bytes(b.try_into().unwrap()) as f32)
                .collect(),
            d => panic!("{}: {name}: unsupported dtype {d:?}", path.display()),
        };
        out.insert(
            name.to_string(),
            Tensor::new(view.shape(), data).expect("golden shape"),
        );
    }
    out
}

/// Loads one f64 tensor exactly (for comparisons that need the float64 truth).
pub fn load_golden_f64(path: &Path, name: &str) -> (Vec<usize>, Vec<f64>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st
        .tensor(name)
        .unwrap_or_else(|e| panic!("{}: {name}: {e}", path.display()));
    let data = match v.dtype() {
        safetensors::Dtype::F64 => v
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
            .collect(),
        safetensors::Dtype::F32 => v
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64)
            .collect(),
        d => panic!("{name}: unsupported dtype {d:?}"),
    };
    (v.shape().to_vec(), data)
}

/// A fixed-seed generator for test inputs (splitmix64), so tests are reproducible.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }
    pub fn tensor(&mut self, shape: &[usize]) -> Tensor {
        Tensor::from_fn(shape, |_| self.uniform())
    }
}

/// A tensor of NaNs: fast kernels write into it so an element they skip fails the test.
pub fn nan_poisoned(shape: &[usize]) -> Tensor {
    Tensor::full(shape, f32::NAN)
}
