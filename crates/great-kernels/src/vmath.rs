//! sigmoid, tanh and SiLU over slices, for the ConvGRU gates (32 iterations x 3 levels x
//! every pixel and channel: libm's scalar expf / tanhf / expm1f were 6.6% of a GREAT-IGEV
//! run) and the attention blocks' activations; and GREAT's outlook attention core
//! ([`outlook_attention`]), whose softmaxes are of rows of 9-49 logits.
//!
//! exp is evaluated as 2^n * p(r) with x = n ln2 + r, |r| <= ln2 / 2 (Cody-Waite split of
//! ln2, round-to-nearest by the 1.5 * 2^23 trick) and tanh below 0.625 as an odd
//! polynomial, above it as 1 - 2 / (exp(2|x|) + 1). The coefficients come from
//! tools/numerics/fit_vmath.py. Everything is plain branch-free f32 arithmetic without
//! FMA, so the loops vectorise at every kernel level and every level gives the same bits;
//! the AVX2 / AVX-512 builds only widen the vectors. Measured against float64 on every
//! 97th float (tests below): exp within 1 ulp; sigmoid 2.48 ulp, the same as
//! 1 / (1 + libm expf(-x)) (the formula's own roundings dominate); tanh 1.31 ulp
//! (libm tanhf: 2.13 on the same sweep). NaN propagates.

use crate::isa::Isa;

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 = LN2_HI + LN2_LO, LN2_HI with 9 significant bits so n * LN2_HI is exact.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Adding and subtracting 1.5 * 2^23 rounds an f32 of magnitude < 2^22 to an integer;
/// the sum's low mantissa bits then hold that integer.
const ROUND: f32 = 12_582_912.0;
/// exp(r) = 1 + r + r^2 (Q0 + Q1 r + ... + Q4 r^4) on |r| <= ln2 / 2.
const EXP_Q: [f32; 5] = [
    0.499_999_94,
    0.166_665_21,
    0.041_668_385,
    0.008_368_677,
    0.001_381_447_2,
];
/// tanh(x) = x + x^3 (P0 + P1 x^2 + ... + P4 x^8) on |x| <= TANH_SMALL.
const TANH_P: [f32; 5] = [
    -0.333_332_8,
    0.133_314_45,
    -0.053_739_917,
    0.020_639_762,
    -0.005_705_754,
];
const TANH_SMALL: f32 = 0.625;

/// `lo <= x <= hi` clamped, NaN kept (`f32::clamp` would keep it too, but this form is
/// two compares and selects the vectoriser maps to min/max-free blends).
#[inline(always)]
fn clamp_keep_nan(x: f32, lo: f32, hi: f32) -> f32 {
    let x = if x > hi { hi } else { x };
    if x < lo {
        lo
    } else {
        x
    }
}

/// e^x for x in [-87, 88] (outside it, the value at the nearer end: 1.6e-38 and 1.7e38;
/// the gates only need 1 / (1 + e^x) and 2 / (e^x + 1) there, which it keeps exact).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = clamp_keep_nan(x, -87.0, 88.0);
    let v = x * LOG2E + ROUND;
    let n = v - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let q = (((EXP_Q[4] * r + EXP_Q[3]) * r + EXP_Q[2]) * r + EXP_Q[1]) * r + EXP_Q[0];
    let p = ((r * r) * q + r) + 1.0;
    // 2^n from the integer in v's low bits (n in -126..=127 after the clamp).
    let e = (v.to_bits() as i32)
        .wrapping_sub(ROUND.to_bits() as i32)
        .wrapping_add(127);
    p * f32::from_bits((e as u32) << 23)
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let p = (((TANH_P[4] * z + TANH_P[3]) * z + TANH_P[2]) * z + TANH_P[1]) * z + TANH_P[0];
    let small = x + (x * z) * p;
    let big = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    // Both halves are odd; the sign is put back last so that tanh(-0) = -0.
    let t = if a < TANH_SMALL { small } else { big };
    t.copysign(x)
}

/// Runs `body` compiled for the widest level this CPU has and the caller allows.
macro_rules! per_isa {
    ($isa:expr, $body:ident ( $($arg:expr),* )) => {{
        match $isa.min(Isa::detected()) {
            // SAFETY: the level is one the CPU has.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { x86::$body::avx512($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => unsafe { x86::$body::avx2($($arg),*) },
            _ => $body($($arg),*),
        }
    }};
}

/// In place: `x = sigmoid(x + c)` (`sigmoid(x)` without `c`). `c` must be as long as `x`.
pub fn sigmoid_add_(x: &mut [f32], c: Option<&[f32]>) {
    sigmoid_add_at(Isa::current(), x, c)
}

/// `out = tanh(x + c)` (`tanh(x)` without `c`); all slices of one length.
pub fn tanh_add(out: &mut [f32], x: &[f32], c: Option<&[f32]>) {
    tanh_add_at(Isa::current(), out, x, c)
}

/// In place: `x = x * sigmoid(x)` (SiLU, as `torch.nn.SiLU` computes it).
pub fn silu_(x: &mut [f32]) {
    silu_at(Isa::current(), x)
}

/// In place: the softmax of `x`, then with `sink_eps = Some(e)` GREAT's sink competition
/// (+ e, divided by the new sum). The sums run in 8 interleaved lanes (the same lanes at
/// every level, so the same bits), the exponentials are [`exp`]'s. `x` must not be empty.
pub fn softmax_(x: &mut [f32], sink_eps: Option<f32>) {
    softmax_at(Isa::current(), x, sink_eps)
}

/// [`softmax_`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn softmax_at(isa: Isa, x: &mut [f32], sink_eps: Option<f32>) {
    per_isa!(isa, softmax_body(x, sink_eps))
}

/// [`silu_`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn silu_at(isa: Isa, x: &mut [f32]) {
    per_isa!(isa, silu_body(x))
}

/// [`sigmoid_add_`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn sigmoid_add_at(isa: Isa, x: &mut [f32], c: Option<&[f32]>) {
    per_isa!(isa, sigmoid_add_body(x, c))
}

/// [`tanh_add`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn tanh_add_at(isa: Isa, out: &mut [f32], x: &[f32], c: Option<&[f32]>) {
    per_isa!(isa, tanh_add_body(out, x, c))
}

#[inline(always)]
fn sigmoid_add_body(x: &mut [f32], c: Option<&[f32]>) {
    match c {
        Some(c) => {
            let c = &c[..x.len()];
            for (v, &b) in x.iter_mut().zip(c) {
                *v = sigmoid(*v + b);
            }
        }
        None => x.iter_mut().for_each(|v| *v = sigmoid(*v)),
    }
}

/// [`softmax_`] of each column of `s` ([rows][cols], row-major) after scaling it by
/// `scale`, for `cols` (at most 32) columns side by side, the vector lanes: each column
/// gets the bits [`softmax_`] gives it as a row (its sums kept in the same 8 interleaved
/// partial sums, row i in lane i % 8, added in the same tree).
pub fn softmax_columns_(s: &mut [f32], cols: usize, scale: f32, sink_eps: Option<f32>) {
    softmax_columns_at(Isa::current(), s, cols, scale, sink_eps)
}

/// [`softmax_columns_`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn softmax_columns_at(isa: Isa, s: &mut [f32], cols: usize, scale: f32, sink_eps: Option<f32>) {
    per_isa!(isa, softmax_columns_body(s, cols, scale, sink_eps))
}

/// Columns [`softmax_columns_`] takes at most.
pub const SOFTMAX_COLUMNS: usize = 32;

#[inline(always)]
fn softmax_columns_body(s: &mut [f32], cols: usize, scale: f32, sink_eps: Option<f32>) {
    const C: usize = SOFTMAX_COLUMNS;
    assert!(cols > 0 && cols <= C && s.len().is_multiple_of(cols));
    let mut m = [f32::NEG_INFINITY; C];
    for row in s.chunks_exact_mut(cols) {
        for (a, v) in m.iter_mut().zip(row.iter_mut()) {
            *v *= scale;
            *a = if *v > *a { *v } else { *a };
        }
    }
    // x = f(x) down each column, with row i's value added to lane i % LANES of its
    // column's sums; then each column's lane_sum. A macro, not a closure: a closure's
    // body would not get the caller's target features (it ran as calls).
    macro_rules! map_sums {
        (|$v:ident, $j:ident| $f:expr) => {{
            let mut lanes = [[0.0f32; C]; LANES];
            let mut blocks = s.chunks_exact_mut(LANES * cols);
            for block in &mut blocks {
                for (acc, row) in lanes.iter_mut().zip(block.chunks_exact_mut(cols)) {
                    for ($j, (a, x)) in acc.iter_mut().zip(row.iter_mut()).enumerate() {
                        let $v = *x;
                        *x = $f;
                        *a += *x;
                    }
                }
            }
            // The last, shorter block apart: one loop over `chunks_mut` (whole and
            // short blocks alike) made the row attention 35% slower (AMD EPYC Zen 5).
            let rest = blocks.into_remainder();
            for (acc, row) in lanes.iter_mut().zip(rest.chunks_exact_mut(cols)) {
                for ($j, (a, x)) in acc.iter_mut().zip(row.iter_mut()).enumerate() {
                    let $v = *x;
                    *x = $f;
                    *a += *x;
                }
            }
            let mut sums = [0.0f32; C];
            for (j, sj) in sums.iter_mut().enumerate() {
                let mut l = [0.0f32; LANES];
                for (k, lk) in l.iter_mut().enumerate() {
                    *lk = lanes[k][j];
                }
                *sj = lane_sum(&l);
            }
            sums
        }};
    }
    let sum = map_sums!(|v, j| exp(v - m[j]));
    for row in s.chunks_exact_mut(cols) {
        for (v, &a) in row.iter_mut().zip(&sum) {
            *v /= a;
        }
    }
    if let Some(eps) = sink_eps {
        let sum = map_sums!(|v, _j| v + eps);
        for row in s.chunks_exact_mut(cols) {
            for (v, &a) in row.iter_mut().zip(&sum) {
                *v /= a;
            }
        }
    }
}

/// Lanes of the interleaved sums and maxima (one AVX2 register; two SSE2 ones).
const LANES: usize = 8;

/// The lanes' sum, in one fixed tree.
#[inline(always)]
fn lane_sum(a: &[f32; LANES]) -> f32 {
    ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]))
}

#[inline(always)]
fn softmax_body(x: &mut [f32], sink_eps: Option<f32>) {
    // The maximum (a NaN is skipped, as f32::max does; it reaches the output through exp).
    let mut m = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in m.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    let max = chunks
        .remainder()
        .iter()
        .chain(m.iter())
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    let sum = map_lane_sum(x, |v| exp(v - max));
    normalise(x, sum, sink_eps);
}

/// The end of a softmax of `x` (its exponentials, summing to `sum`): divided by the sum,
/// then with `sink_eps = Some(e)` the sink competition (+ e, divided by the new sum).
#[inline(always)]
fn normalise(x: &mut [f32], sum: f32, sink_eps: Option<f32>) {
    x.iter_mut().for_each(|v| *v /= sum);
    if let Some(eps) = sink_eps {
        let sum = map_lane_sum(x, |v| v + eps);
        x.iter_mut().for_each(|v| *v /= sum);
    }
}

/// `x = f(x)` element-wise, returning the sum of the results with element i in lane
/// i % LANES.
#[inline(always)]
fn map_lane_sum(x: &mut [f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut s = [0.0f32; LANES];
    let mut chunks = x.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (a, v) in s.iter_mut().zip(c.iter_mut()) {
            *v = f(*v);
            *a += *v;
        }
    }
    for (a, v) in s.iter_mut().zip(chunks.into_remainder()) {
        *v = f(*v);
        *a += *v;
    }
    lane_sum(&s)
}

#[inline(always)]
fn silu_body(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v *= sigmoid(*v));
}

#[inline(always)]
fn tanh_add_body(out: &mut [f32], x: &[f32], c: Option<&[f32]>) {
    let x = &x[..out.len()];
    match c {
        Some(c) => {
            let c = &c[..out.len()];
            for ((o, &v), &b) in out.iter_mut().zip(x).zip(c) {
                *o = tanh(v + b);
            }
        }
        None => {
            for (o, &v) in out.iter_mut().zip(x) {
                *o = tanh(v);
            }
        }
    }
}

/// One image's outlook attention layer for [`outlook_attention`]: where its logits come
/// from (`to_attn`, a 1x1 convolution of the normalised features to k^4 channels), its
/// window and its softmax.
pub struct OutlookLogits<'a> {
    /// The image's features `[C, H * W]`; the values have as many channels.
    pub feats: &'a [f32],
    pub channels: usize,
    /// H * W.
    pub positions: usize,
    /// `to_attn`'s weights `[k^4, C]` and bias `[k^4]`.
    pub weight: &'a [f32],
    pub bias: Option<&'a [f32]>,
    /// k^2, the window's size.
    pub kk: usize,
    /// The logits' scale, and GREAT's sink competition's epsilon.
    pub scale: f32,
    pub sink_eps: Option<f32>,
}

/// Positions handled by one work item of [`outlook_attention`].
const OUTLOOK_BLOCK: usize = 16;

/// GREAT's outlook attention core (`OutlookAttention` of the context refiner) for the
/// positions `p0 .. p0 + P` of one image, P = `out.len() / (kk * C)`: the logits of
/// position p are the floats p * kk^2 .. (p + 1) * kk^2 of the NCHW map `to_attn(feats)`
/// (`[kk^2, H, W]`, read as `[kk, kk]`: the reshape without a permute the checkpoints
/// were trained with), each row scaled and softmaxed (with GREAT's sink competition
/// where `sink_eps` is given), then multiplied by the position's value windows `v`
/// (`[P, kk, C]`) into `out` (`[P, kk, C]`).
///
/// Computing each block of positions' logits as it is needed keeps the k^4-channel map
/// (288 MB at 1/4 of 384x1248 for k = 7) from ever being made; the scale and softmax
/// over it and the per-position 49 x 49 x c products had taken 195 and 128 ms there
/// (1.47 M rows of 49 each a task of their own, libm's expf; small matmuls). Each logit
/// is its C products summed in channel order from +0, then the bias; each output the
/// kk products summed in order from +0; no FMA: the same bits at every kernel level and
/// whatever the thread count or the positions' range.
pub fn outlook_attention(l: &OutlookLogits<'_>, p0: usize, v: &[f32], out: &mut [f32]) {
    outlook_attention_at(Isa::current(), l, p0, v, out)
}

/// [`outlook_attention`] compiled for `isa` (lowered to what the CPU has), for tests.
pub fn outlook_attention_at(
    isa: Isa,
    l: &OutlookLogits<'_>,
    p0: usize,
    v: &[f32],
    out: &mut [f32],
) {
    use rayon::prelude::*;
    let (kk, c) = (l.kk, l.channels);
    let per = kk * c;
    if per == 0 {
        return;
    }
    assert!(v.len() >= out.len() && out.len().is_multiple_of(per));
    assert!(l.weight.len() >= kk * kk * l.channels && l.feats.len() >= l.channels * l.positions);
    assert!(p0 + out.len() / per <= l.positions);
    out.par_chunks_mut(OUTLOOK_BLOCK * per)
        .enumerate()
        .for_each_init(Vec::new, |scratch, (b, o)| {
            let first = b * OUTLOOK_BLOCK;
            let vb = &v[first * per..first * per + o.len()];
            per_isa!(isa, outlook_block_body(l, p0 + first, vb, o, scratch))
        });
}

/// The positions `p ..` of one block of [`outlook_attention`].
#[inline(always)]
fn outlook_block_body(
    l: &OutlookLogits<'_>,
    p: usize,
    v: &[f32],
    out: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let (kk, c) = (l.kk, l.channels);
    let (k4, per) = (kk * kk, kk * c);
    let count = out.len() / per;
    // The block's logits: floats f0 .. f1 of the [k4, HW] map, in runs along one channel.
    let (f0, f1) = (p * k4, (p + count) * k4);
    scratch.clear();
    scratch.resize(f1 - f0, 0.0);
    let hw = l.positions;
    let mut f = f0;
    while f < f1 {
        let (ch, q) = (f / hw, f % hw);
        let run = (hw - q).min(f1 - f);
        let dst = &mut scratch[f - f0..f - f0 + run];
        for ci in 0..l.channels {
            let w = l.weight[ch * l.channels + ci];
            let src = &l.feats[ci * hw + q..ci * hw + q + run];
            for (d, &x) in dst.iter_mut().zip(src) {
                *d += w * x;
            }
        }
        let b = l.bias.map_or(0.0, |b| b[ch]);
        dst.iter_mut().for_each(|d| *d += b);
        f += run;
    }
    softmax_rows(scratch, kk, l.scale, l.sink_eps);
    for (i, (o, vp)) in out
        .chunks_exact_mut(per)
        .zip(v.chunks_exact(per))
        .enumerate()
    {
        let a = &scratch[i * k4..(i + 1) * k4];
        for (row, orow) in a.chunks_exact(kk).zip(o.chunks_exact_mut(c)) {
            // 8 outputs at a time in a local vector (GREAT's layers have 8-48 channels:
            // a loop of runtime length 8 ran the vectoriser's scalar remainder, and sums
            // kept in `out` went through memory at every term).
            let mut cc = 0;
            while cc + 8 <= c {
                let mut acc = [0.0f32; 8];
                for (&aj, vj) in row.iter().zip(vp.chunks_exact(c)) {
                    let v: &[f32; 8] = vj[cc..cc + 8].try_into().expect("8 values");
                    for k in 0..8 {
                        acc[k] += aj * v[k];
                    }
                }
                orow[cc..cc + 8].copy_from_slice(&acc);
                cc += 8;
            }
            for (k, o) in orow.iter_mut().enumerate().skip(cc) {
                let mut acc = 0.0f32;
                for (&aj, vj) in row.iter().zip(vp.chunks_exact(c)) {
                    acc += aj * vj[k];
                }
                *o = acc;
            }
        }
    }
}

/// The softmax of each row of `len` floats of `s` after scaling it by `scale`, with
/// `sink_eps` GREAT's sink competition: [`softmax_body`]'s steps and sums (8 interleaved
/// lanes, the same tree), but the scaling and the exponentials as passes over all the
/// rows at once (inlined on rows of 49, the exponentials of [`softmax_body`] vectorised
/// into 4-wide pieces with shuffles).
#[inline(always)]
fn softmax_rows(s: &mut [f32], len: usize, scale: f32, sink_eps: Option<f32>) {
    s.iter_mut().for_each(|x| *x *= scale);
    for row in s.chunks_exact_mut(len) {
        let m = row
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, |a, v| if v > a { v } else { a });
        row.iter_mut().for_each(|x| *x -= m);
    }
    s.iter_mut().for_each(|x| *x = exp(*x));
    for row in s.chunks_exact_mut(len) {
        let sum = map_lane_sum(row, |v| v);
        normalise(row, sum, sink_eps);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    /// target_feature copies of one body (the arithmetic is the same; only the vector
    /// width changes, so the bits do not).
    macro_rules! wrap {
        ($name:ident ( $($arg:ident : $ty:ty),* )) => {
            pub(super) mod $name {
                #[target_feature(enable = "avx2,fma")]
                pub(crate) unsafe fn avx2($($arg: $ty),*) {
                    super::super::$name($($arg),*)
                }
                #[target_feature(enable = "avx512f")]
                pub(crate) unsafe fn avx512($($arg: $ty),*) {
                    super::super::$name($($arg),*)
                }
            }
        };
    }
    wrap!(sigmoid_add_body(x: &mut [f32], c: Option<&[f32]>));
    wrap!(tanh_add_body(out: &mut [f32], x: &[f32], c: Option<&[f32]>));
    wrap!(silu_body(x: &mut [f32]));
    wrap!(softmax_body(x: &mut [f32], sink_eps: Option<f32>));
    wrap!(softmax_columns_body(s: &mut [f32], cols: usize, scale: f32, sink_eps: Option<f32>));
    wrap!(outlook_block_body(
        l: &crate::vmath::OutlookLogits<'_>,
        p: usize,
        v: &[f32],
        out: &mut [f32],
        scratch: &mut Vec<f32>
    ));
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units of the last place of the float32 nearest to `want`.
    fn ulps(got: f32, want: f64) -> f64 {
        let w = want as f32;
        let ulp = (f32::from_bits(w.abs().to_bits() + 1) - w.abs()) as f64;
        (got as f64 - want).abs() / ulp
    }

    /// Every 97th float32 in [lo, hi] (~10^6 points per decade of range near 1).
    fn sweep(lo: f32, hi: f32) -> impl Iterator<Item = f32> {
        let key = |x: f32| {
            let b = x.to_bits() as i64;
            if x < 0.0 {
                -(b & 0x7fff_ffff)
            } else {
                b
            }
        };
        let unkey = |k: i64| {
            if k < 0 {
                f32::from_bits(((-k) as u32) | 0x8000_0000)
            } else {
                f32::from_bits(k as u32)
            }
        };
        (key(lo)..=key(hi)).step_by(97).map(unkey)
    }

    fn worst(f: impl Fn(f32) -> f32, truth: impl Fn(f64) -> f64, lo: f32, hi: f32) -> f64 {
        sweep(lo, hi)
            .map(|x| ulps(f(x), truth(x as f64)))
            .fold(0.0, f64::max)
    }

    #[test]
    fn exp_is_within_one_ulp() {
        let w = worst(exp, f64::exp, -87.0, 88.0);
        assert!(w <= 1.0, "exp: {w} ulp");
    }

    #[test]
    fn sigmoid_and_tanh_are_within_a_few_ulps() {
        let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
        // Below -87 the true sigmoid is under 1.6e-38, subnormal: not measured in ulps.
        let w = worst(sigmoid, sig, -87.0, 40.0);
        let libm = worst(|x| 1.0 / (1.0 + (-x).exp()), sig, -87.0, 40.0);
        eprintln!("sigmoid: {w} ulp (libm expf: {libm})");
        assert!(w <= 2.5, "sigmoid: {w} ulp");
        let w = worst(tanh, f64::tanh, -20.0, 20.0);
        let libm = worst(f32::tanh, f64::tanh, -20.0, 20.0);
        eprintln!("tanh: {w} ulp (libm tanhf: {libm})");
        assert!(w <= 2.0, "tanh: {w} ulp");
    }

    #[test]
    fn ends_zero_and_nan() {
        assert_eq!(tanh(0.0).to_bits(), 0f32.to_bits());
        assert_eq!(tanh(-0.0).to_bits(), (-0f32).to_bits());
        assert_eq!(tanh(f32::INFINITY), 1.0);
        assert_eq!(tanh(f32::NEG_INFINITY), -1.0);
        assert_eq!(sigmoid(f32::INFINITY), 1.0);
        assert!(sigmoid(f32::NEG_INFINITY) < 1e-37);
        assert_eq!(sigmoid(0.0), 0.5);
        assert!(sigmoid(f32::NAN).is_nan() && tanh(f32::NAN).is_nan());
        assert!(exp(f32::NAN).is_nan());
    }

    /// The slice functions at every level this CPU runs give the scalar functions' bits,
    /// with and without the added context, NaN included.
    #[test]
    fn slices_match_the_scalar_functions() {
        let x: Vec<f32> = (0..1037).map(|i| (i as f32 - 500.0) * 0.037).collect();
        let c: Vec<f32> = (0..1037)
            .map(|i| ((i * 7919) % 101) as f32 * 0.01 - 0.5)
            .collect();
        let mut xs = x.clone();
        xs[3] = f32::NAN;
        for (isa, cc) in Isa::available()
            .into_iter()
            .flat_map(|i| [(i, None), (i, Some(&c[..]))])
        {
            let add = |i: usize| xs[i] + cc.map_or(0.0, |c| c[i]);
            let mut s = xs.clone();
            sigmoid_add_at(isa, &mut s, cc);
            let mut t = vec![0.0; xs.len()];
            tanh_add_at(isa, &mut t, &xs, cc);
            let mut u = xs.clone();
            silu_at(isa, &mut u);
            for i in 0..xs.len() {
                let name = isa.name();
                assert_eq!(
                    s[i].to_bits(),
                    sigmoid(add(i)).to_bits(),
                    "sigmoid {i} {name}"
                );
                assert_eq!(t[i].to_bits(), tanh(add(i)).to_bits(), "tanh {i} {name}");
                let (x, want) = (xs[i], xs[i] * sigmoid(xs[i]));
                // NaN in, NaN out (its sign bit may differ between the vector and scalar code).
                let same = u[i].to_bits() == want.to_bits() || (u[i].is_nan() && want.is_nan());
                assert!(same, "silu {i} {name}: {} vs {want} at {x}", u[i]);
            }
        }
    }

    /// softmax_ against the float64 softmax (and sink) for rows of several lengths: within
    /// a few float32 roundings relative to the largest probability; the same bits at every
    /// level; a NaN reaches every element as libm's order does.
    #[test]
    fn softmax_matches_float64_at_every_level() {
        for len in [1usize, 3, 8, 13, 64, 312, 1001] {
            let x: Vec<f32> = (0..len)
                .map(|i| ((i * 7919 + 13) % 997) as f32 * 0.021 - 9.0)
                .collect();
            for sink in [None, Some(1e-6f32)] {
                let m = x.iter().fold(f64::NEG_INFINITY, |a, &v| a.max(v as f64));
                let e: Vec<f64> = x.iter().map(|&v| (v as f64 - m).exp()).collect();
                let s: f64 = e.iter().sum();
                let mut p: Vec<f64> = e.iter().map(|v| v / s).collect();
                if let Some(eps) = sink {
                    let s2: f64 = p.iter().map(|v| v + eps as f64).sum();
                    p.iter_mut().for_each(|v| *v = (*v + eps as f64) / s2);
                }
                let top = p.iter().copied().fold(0.0, f64::max);
                let mut first: Option<Vec<f32>> = None;
                for isa in Isa::available() {
                    let mut y = x.clone();
                    softmax_at(isa, &mut y, sink);
                    for (i, (&a, &b)) in y.iter().zip(&p).enumerate() {
                        // exp's 1 ulp, the sum's ~log2(len) roundings and two divisions.
                        let tol = 8.0 * f32::EPSILON as f64 * top;
                        assert!(
                            (a as f64 - b).abs() <= tol,
                            "{isa:?} len {len} sink {sink:?} [{i}]: {a} vs {b}"
                        );
                    }
                    match &first {
                        None => first = Some(y),
                        Some(f) => assert!(
                            f.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{isa:?} len {len}: bits differ from the portable level"
                        ),
                    }
                }
            }
        }
        let mut y = vec![0.5, f32::NAN, -1.0];
        softmax_(&mut y, None);
        assert!(y.iter().all(|v| v.is_nan()));
    }

    /// softmax_columns_ gives each column the bits softmax_ gives it as a row (scaled
    /// first), at every level, for columns shorter and longer than the 8 lanes.
    #[test]
    fn softmax_columns_give_softmax_bits() {
        for (rows, cols) in [
            (1usize, 1usize),
            (5, 3),
            (8, 16),
            (13, 32),
            (312, 32),
            (70, 7),
        ] {
            let x: Vec<f32> = (0..rows * cols)
                .map(|i| ((i * 7919 + 13) % 997) as f32 * 0.021 - 9.0)
                .collect();
            for sink in [None, Some(1e-6f32)] {
                for isa in Isa::available() {
                    let mut s = x.clone();
                    softmax_columns_at(isa, &mut s, cols, 0.7, sink);
                    for j in 0..cols {
                        let mut col: Vec<f32> = (0..rows).map(|i| x[i * cols + j] * 0.7).collect();
                        softmax_at(isa, &mut col, sink);
                        for (i, want) in col.iter().enumerate() {
                            assert_eq!(
                                s[i * cols + j].to_bits(),
                                want.to_bits(),
                                "{isa:?} {rows}x{cols} sink {sink:?} [{i}][{j}]"
                            );
                        }
                    }
                }
            }
        }
    }

    /// The outlook attention core against float64 (logits by the quirk's mapping, softmax,
    /// sink, product) for k = 3 and 5 with 8 and 12 channels: at every level the same
    /// bits, on one thread and on three, and for positions taken in two ranges.
    #[test]
    fn outlook_attention_matches_float64() {
        let mut seed = 0x1234_5678u32;
        let mut rand = || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            (seed >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        };
        for &(k, c, h, w, sink) in &[
            (3usize, 8usize, 5usize, 7usize, None),
            (5, 12, 4, 9, Some(1e-3f32)),
        ] {
            let (kk, hw) = (k * k, h * w);
            let k4 = kk * kk;
            let feats: Vec<f32> = (0..c * hw).map(|_| rand()).collect();
            let weight: Vec<f32> = (0..k4 * c).map(|_| rand()).collect();
            let bias: Vec<f32> = (0..k4).map(|_| rand()).collect();
            let v: Vec<f32> = (0..hw * kk * c).map(|_| rand()).collect();
            let scale = 0.7f32;
            let l = OutlookLogits {
                feats: &feats,
                channels: c,
                positions: hw,
                weight: &weight,
                bias: Some(&bias),
                kk,
                scale,
                sink_eps: sink,
            };
            let run = |isa: Isa, p0: usize, n: usize| {
                let mut out = vec![f32::NAN; n * kk * c];
                let vv = &v[p0 * kk * c..(p0 + n) * kk * c];
                outlook_attention_at(isa, &l, p0, vv, &mut out);
                out
            };
            let first = run(Isa::Portable, 0, hw);
            for p in 0..hw {
                // The quirk: position p's logits are floats p * k4 .. of the [k4, HW] map.
                let logit = |f: usize| {
                    let (ch, q) = (f / hw, f % hw);
                    bias[ch] as f64
                        + (0..c)
                            .map(|ci| weight[ch * c + ci] as f64 * feats[ci * hw + q] as f64)
                            .sum::<f64>()
                };
                for i in 0..kk {
                    let z: Vec<f64> = (0..kk)
                        .map(|j| logit(p * k4 + i * kk + j) * scale as f64)
                        .collect();
                    let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = z.iter().map(|x| (x - m).exp()).collect();
                    let sum: f64 = e.iter().sum();
                    let mut a: Vec<f64> = e.iter().map(|x| x / sum).collect();
                    if let Some(eps) = sink {
                        let s2: f64 = a.iter().map(|x| x + eps as f64).sum();
                        a.iter_mut().for_each(|x| *x = (*x + eps as f64) / s2);
                    }
                    for cc in 0..c {
                        let want: f64 = (0..kk)
                            .map(|j| a[j] * v[(p * kk + j) * c + cc] as f64)
                            .sum();
                        let got = first[(p * kk + i) * c + cc] as f64;
                        // Logits of ~c terms, a softmax of kk, a sum of kk terms each
                        // below 1 in size: a few hundred f32 roundings at most.
                        assert!(
                            (got - want).abs() <= 2e-5 * (1.0 + want.abs()),
                            "k{k} position {p} row {i} channel {cc}: {got} vs {want}"
                        );
                    }
                }
            }
            let same =
                |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            for isa in Isa::available() {
                assert!(same(&first, &run(isa, 0, hw)), "{isa:?}: other bits");
            }
            // Two ranges of positions (as the banded plan takes them): the same bits.
            let split = hw / 3;
            let mut parts = run(Isa::detected(), 0, split);
            parts.extend(run(Isa::detected(), split, hw - split));
            assert!(
                same(&first, &parts),
                "k{k}: a range of positions gives other bits"
            );
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| run(Isa::detected(), 0, hw));
                assert!(
                    same(&first, &got),
                    "k{k}: {threads} threads give other bits"
                );
            }
        }
    }
}
