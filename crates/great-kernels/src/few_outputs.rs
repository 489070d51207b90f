//! Convolutions with one or two output channels (the disparity / flow heads' last 3x3
//! conv, 256 -> 1 or 2, every GRU iteration; the IGEV family's 3-D classifier, 8 -> 1
//! over the whole cost volume): im2col built a [C * taps, pixels] patch matrix for a GEMM
//! with one row. Here each output row accumulates every tap of every channel as a
//! shifted, scaled input row, reading the input in place. A 3-D convolution is, for each
//! output depth, a 2-D one whose channels are (channel, kernel depth) pairs of input
//! depth planes.
//!
//! Every output is the sum over its in-range taps in (channel, kernel depth, kernel row,
//! kernel column) order from +0, then the bias: one fixed order whatever the thread
//! count, no FMA, so every kernel level gives the same bits.

use crate::conv::valid_range;
use crate::gemm::SendPtr;
use crate::geom::ConvGeom;
use crate::isa::Isa;
use rayon::prelude::*;

/// Up to this many output channels take this path.
pub(crate) const MAX_OUTPUTS: usize = 2;

/// Whether [`few_outputs`] computes this convolution.
pub(crate) fn applies(g: &ConvGeom) -> bool {
    (1..=MAX_OUTPUTS).contains(&g.o) && g.groups == 1 && g.stride == [1, 1, 1] && g.dil == [1, 1, 1]
}

pub(crate) fn few_outputs(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    few_outputs_at(Isa::current(), x, w, bias, g, out)
}

pub(crate) fn few_outputs_at(
    isa: Isa,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    debug_assert!(applies(g));
    let [od, oh, ow] = g.out;
    crate::counters::gemm(g.o, g.c * g.k[0] * g.k[1] * g.k[2], g.n * od * oh * ow);
    let band = crate::conv::rows_per_item(oh, g.n * od, BAND_ROWS);
    let bands = oh.div_ceil(band);
    let dst = SendPtr(out.as_mut_ptr());
    (0..g.n * od * bands).into_par_iter().for_each(|item| {
        let (nz, b) = (item / bands, item % bands);
        let r = Rows {
            x,
            w,
            bias,
            g,
            n: nz / od,
            z: nz % od,
            y0: b * band,
            y1: ((b + 1) * band).min(oh),
        };
        // SAFETY: the level is one the CPU has; rows y0 .. y1 of image n of every output
        // channel belong to this item alone, inside `out` ([N, O, OH, OW]).
        unsafe {
            match (isa.min(Isa::detected()), g.o) {
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx512, 1) => x86::avx512_1(&r, dst),
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx512, _) => x86::avx512_2(&r, dst),
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx2Fma, 1) => x86::avx2_1(&r, dst),
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx2Fma, _) => x86::avx2_2(&r, dst),
                (_, 1) => row_body::<1>(&r, dst),
                _ => row_body::<2>(&r, dst),
            }
        }
    });
}

/// Output rows per work item: each input row is read once per band instead of once per
/// kernel row (256 -> 1 at 96x312: 3 reads of a 31 MB input per call, memory-bound).
const BAND_ROWS: usize = 8;

/// A band of output rows: image n, output depth z, rows y0 .. y1.
pub(crate) struct Rows<'a> {
    x: &'a [f32],
    w: &'a [f32],
    bias: Option<&'a [f32]>,
    g: &'a ConvGeom,
    n: usize,
    z: usize,
    y0: usize,
    y1: usize,
}

/// `O` is a constant so the loop over output channels unrolls (with a runtime count the
/// 256 -> 1 head conv took 12% longer).
///
/// # Safety
/// `dst` is the [N, O, OD, OH, OW] output with O == `O`; rows (n, ., z, y0 .. y1) are
/// the caller's alone.
#[inline(always)]
unsafe fn row_body<const O: usize>(r: &Rows<'_>, dst: SendPtr<f32>) {
    let g = r.g;
    let ([id, ih, iw], [kd, kh, kw], [od, oh, ow]) = (g.i, g.k, g.out);
    let (pd, ph, pw) = (g.pad[0], g.pad[1], g.pad[2]);
    let (c, plane) = (g.c, ih * iw);
    let xs = &r.x[r.n * c * id * plane..(r.n + 1) * c * id * plane];
    // The input planes (channel ci, depth z + a - pd) this output depth reads, as
    // (plane index among the image's C x ID, weight plane index ci * kd + a), in order.
    let planes: Vec<(usize, usize)> = (0..c)
        .flat_map(|ci| (0..kd).map(move |a| (ci, a)))
        .filter_map(|(ci, a)| {
            let zi = (r.z + a).checked_sub(pd).filter(|&zi| zi < id)?;
            Some((ci * id + zi, ci * kd + a))
        })
        .collect();
    let wplanes = c * kd;
    // The band's accumulators ([row][oc][ow]) stay in L1 while each input row of a channel
    // streams through once, in address order, into every output row it reaches (reading
    // a 32-output block's taps from all 256 channel planes at once was bound by memory
    // latency). Input rows ascend, so each output still takes its taps in (channel,
    // kernel row, kernel column) order.
    let (y0, y1) = (r.y0, r.y1);
    let mut acc = vec![0.0f32; (y1 - y0) * O * ow];
    // Input rows y + b - ph of the band's outputs, b in 0..kh, inside the image.
    let yi_lo = y0.saturating_sub(ph).min(ih);
    let yi_hi = (y1 + kh - 1).saturating_sub(ph).min(ih);
    let taps3 = if kw == 3 {
        Taps3::new(pw, iw, ow)
    } else {
        None
    };
    for (k, &(pi, wi)) in planes.iter().enumerate() {
        let xc = &xs[pi * plane..(pi + 1) * plane];
        // The next channel's rows are asked for while this one's are added: each
        // channel's are a short run a plane away, whose first loads had waited on memory
        // (the 256 -> 1 head conv at 96x312: 15-23% less time at every level, AMD EPYC
        // Zen 5; asking two or three channels ahead was no better).
        if let Some(&(next, _)) = planes.get(k + 1) {
            let next = &xs[next * plane + yi_lo * iw..next * plane + yi_hi * iw];
            crate::isa::prefetch_run(next.as_ptr(), next.len());
        }
        for yi in yi_lo..yi_hi {
            let row = &xc[yi * iw..(yi + 1) * iw];
            // Outputs y with b = yi + ph - y in 0..kh.
            let ya = (yi + ph + 1).saturating_sub(kh).max(y0);
            let yb = (yi + ph + 1).min(y1);
            for y in ya..yb {
                let b = yi + ph - y;
                let accs = &mut acc[(y - y0) * O * ow..(y - y0 + 1) * O * ow];
                if let Some(t3) = &taps3 {
                    t3.add(accs, ow, row, r.w, ((wi * kh + b) * 3, wplanes * kh * 3));
                    continue;
                }
                for e in 0..kw {
                    let off = e as isize - pw as isize;
                    let (lo, hi) = valid_range(off, 1, iw, ow);
                    if lo >= hi {
                        continue;
                    }
                    let start = (lo as isize + off) as usize;
                    let src = &row[start..start + (hi - lo)];
                    for (oc, a) in accs.chunks_exact_mut(ow).enumerate() {
                        let wv = r.w[((oc * wplanes + wi) * kh + b) * kw + e];
                        for (s, &v) in a[lo..hi].iter_mut().zip(src) {
                            *s += v * wv;
                        }
                    }
                }
            }
        }
    }
    for y in y0..y1 {
        let accs = &acc[(y - y0) * O * ow..(y - y0 + 1) * O * ow];
        for (oc, a) in accs.chunks_exact(ow).enumerate() {
            let bv = r.bias.map_or(0.0, |b| b[oc]);
            // SAFETY: (n, oc, y, 0 .. ow) is inside the output and this band's.
            let o = unsafe {
                std::slice::from_raw_parts_mut(
                    dst.get().add((((r.n * O + oc) * od + r.z) * oh + y) * ow),
                    ow,
                )
            };
            o.iter_mut().zip(a).for_each(|(o, &v)| *o = v + bv);
        }
    }
}

/// A 3-wide kernel row's taps over an output row: where all three are in range (outputs
/// xl .. xh), one pass adds them in order, in registers (a third of the loads and stores
/// of three passes); the edges take theirs one by one, in the same order. The spans
/// depend only on the geometry, so they are worked out once per band.
struct Taps3 {
    offs: [isize; 3],
    ranges: [(usize, usize); 3],
    xl: usize,
    xh: usize,
}

impl Taps3 {
    /// For input rows of width `iw`, padding `pw`, `ow` outputs; None when no output has
    /// all three taps in range (the general loop then runs).
    fn new(pw: usize, iw: usize, ow: usize) -> Option<Self> {
        let offs = [-(pw as isize), 1 - pw as isize, 2 - pw as isize];
        let ranges = offs.map(|off| valid_range(off, 1, iw, ow));
        let xl = ranges.iter().map(|r| r.0).max().unwrap_or(0);
        let xh = ranges.iter().map(|r| r.1).min().unwrap_or(0);
        (xl < xh).then_some(Self {
            offs,
            ranges,
            xl,
            xh,
        })
    }

    /// Adds input row `row`'s taps into `accs` (`ow` accumulators per output channel);
    /// `w_at` = (offset of output channel 0's three weights, stride between channels).
    #[inline(always)]
    fn add(&self, accs: &mut [f32], ow: usize, row: &[f32], w: &[f32], w_at: (usize, usize)) {
        let (offs, xl, xh) = (self.offs, self.xl, self.xh);
        let n = xh - xl;
        for (oc, a) in accs.chunks_exact_mut(ow).enumerate() {
            let wt = &w[w_at.0 + oc * w_at.1..][..3];
            for x in (0..xl).chain(xh..ow) {
                for (e, (&(lo, hi), off)) in self.ranges.iter().zip(offs).enumerate() {
                    if lo <= x && x < hi {
                        a[x] += row[(x as isize + off) as usize] * wt[e];
                    }
                }
            }
            let src = |e: usize| &row[(xl as isize + offs[e]) as usize..][..n];
            let (s0, s1, s2) = (src(0), src(1), src(2));
            let (w0, w1, w2) = (wt[0], wt[1], wt[2]);
            for (i, v) in a[xl..xh].iter_mut().enumerate() {
                *v = ((*v + s0[i] * w0) + s1[i] * w1) + s2[i] * w2;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{row_body, Rows};
    use crate::gemm::SendPtr;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2_1(r: &Rows<'_>, dst: SendPtr<f32>) {
        row_body::<1>(r, dst)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2_2(r: &Rows<'_>, dst: SendPtr<f32>) {
        row_body::<2>(r, dst)
    }
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512_1(r: &Rows<'_>, dst: SendPtr<f32>) {
        row_body::<1>(r, dst)
    }
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512_2(r: &Rows<'_>, dst: SendPtr<f32>) {
        row_body::<2>(r, dst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::conv2d_geom;
    use crate::Conv2dParams;
    use great_tensor::testing::Rng;

    /// Each output against its sum in float64 (taps in range only), at every level; the
    /// levels give the same bits (same order, no FMA), border and interior alike, and so
    /// does a run on one thread (bands of other sizes).
    #[test]
    fn few_outputs_match_float64_at_every_level() {
        let mut rng = Rng::new(37);
        // (n, c, h, w, o, kh, kw, ph, pw, bias)
        for &(n, c, h, w, o, kh, kw, ph, pw, bias) in &[
            (1, 37, 5, 80, 1, 3, 3, 1, 1, true),
            (2, 16, 4, 45, 2, 3, 3, 1, 1, false),
            (1, 3, 6, 100, 2, 5, 3, 2, 0, true),
            (1, 5, 3, 7, 1, 3, 3, 1, 1, true),
            (1, 4, 2, 40, 1, 1, 1, 0, 0, false),
            // Tall enough for bands of several rows (and their edges) on any thread count.
            (1, 6, 37, 20, 2, 5, 3, 2, 1, true),
            (2, 8, 24, 33, 1, 3, 3, 1, 1, false),
        ] {
            let x = rng.tensor(&[n, c, h, w]);
            let wt = rng.tensor(&[o, c, kh, kw]);
            let b: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
            let b = bias.then_some(&b[..]);
            let p = Conv2dParams::hw((1, 1), (ph, pw));
            let g = conv2d_geom(&x, &wt, b, &p).unwrap();
            assert!(applies(&g));
            let (oh, ow) = (g.out[1], g.out[2]);
            let mut first: Option<Vec<f32>> = None;
            for isa in Isa::available() {
                let mut got = vec![f32::NAN; n * o * oh * ow];
                few_outputs_at(isa, x.data(), wt.data(), b, &g, &mut got);
                for (i, &v) in got.iter().enumerate() {
                    let (xo, y, oc, nn) = (
                        i % ow,
                        (i / ow) % oh,
                        (i / (ow * oh)) % o,
                        i / (ow * oh * o),
                    );
                    let (mut want, mut mag) = (b.map_or(0.0, |b| b[oc] as f64), 0.0f64);
                    for ci in 0..c {
                        for bb in 0..kh {
                            for e in 0..kw {
                                let (yi, xi) = (
                                    (y + bb) as isize - ph as isize,
                                    (xo + e) as isize - pw as isize,
                                );
                                if yi < 0 || xi < 0 || yi >= h as isize || xi >= w as isize {
                                    continue;
                                }
                                let t = x.data()
                                    [((nn * c + ci) * h + yi as usize) * w + xi as usize]
                                    as f64
                                    * wt.data()[((oc * c + ci) * kh + bb) * kw + e] as f64;
                                want += t;
                                mag += t.abs();
                            }
                        }
                    }
                    // One rounding per term of the sequential sum, relative to the terms' size.
                    let tol = (c * kh * kw + 1) as f64 * f32::EPSILON as f64 * (mag + 1.0);
                    assert!(
                        (v as f64 - want).abs() <= tol,
                        "{isa:?} case c{c} o{o} [{i}]: {v} vs {want}"
                    );
                }
                match &first {
                    None => first = Some(got),
                    Some(f) => assert!(
                        f.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{isa:?}: bits differ from the portable level"
                    ),
                }
            }
            let mut one = vec![f32::NAN; n * o * oh * ow];
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap();
            pool.install(|| few_outputs_at(Isa::detected(), x.data(), wt.data(), b, &g, &mut one));
            let first = first.unwrap();
            assert!(
                first
                    .iter()
                    .zip(&one)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "case c{c} h{h}: one thread gives other bits"
            );
        }
    }

    /// 3-D convolutions (each output depth a 2-D one over (channel, kernel depth) planes)
    /// against their float64 sums, at every level and on one thread: the same bits.
    #[test]
    fn few_outputs_3d_match_float64() {
        let mut rng = Rng::new(41);
        // (n, c, d, h, w, o, (kd, kh, kw), (pd, ph, pw))
        for &(n, c, d, h, w, o, k, p) in &[
            (1, 8, 6, 9, 40, 1, (3, 3, 3), (1, 1, 1)),
            (2, 3, 1, 5, 9, 2, (3, 3, 3), (1, 1, 1)),
            (1, 4, 7, 6, 11, 1, (5, 3, 3), (2, 1, 0)),
            (1, 5, 4, 3, 8, 2, (3, 1, 3), (0, 0, 1)),
        ] {
            let x = rng.tensor(&[n, c, d, h, w]);
            let wt = rng.tensor(&[o, c, k.0, k.1, k.2]);
            let b: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
            let prm = crate::Conv3dParams {
                stride: (1, 1, 1),
                padding: p,
            };
            let g = crate::geom::conv3d_geom(&x, &wt, Some(&b), &prm).unwrap();
            assert!(applies(&g));
            let [od, oh, ow] = g.out;
            let run = |isa: Isa| {
                let mut got = vec![f32::NAN; n * o * od * oh * ow];
                few_outputs_at(isa, x.data(), wt.data(), Some(&b), &g, &mut got);
                got
            };
            let first = run(Isa::Portable);
            for (i, &v) in first.iter().enumerate() {
                let xo = i % ow;
                let y = (i / ow) % oh;
                let z = (i / (ow * oh)) % od;
                let oc = (i / (ow * oh * od)) % o;
                let nn = i / (ow * oh * od * o);
                let (mut want, mut mag) = (b[oc] as f64, 0.0f64);
                for ci in 0..c {
                    for a in 0..k.0 {
                        for bb in 0..k.1 {
                            for e in 0..k.2 {
                                let zi = (z + a) as isize - p.0 as isize;
                                let yi = (y + bb) as isize - p.1 as isize;
                                let xi = (xo + e) as isize - p.2 as isize;
                                if zi < 0 || yi < 0 || xi < 0 {
                                    continue;
                                }
                                let (zi, yi, xi) = (zi as usize, yi as usize, xi as usize);
                                if zi >= d || yi >= h || xi >= w {
                                    continue;
                                }
                                let t = x.data()[(((nn * c + ci) * d + zi) * h + yi) * w + xi]
                                    as f64
                                    * wt.data()[(((oc * c + ci) * k.0 + a) * k.1 + bb) * k.2 + e]
                                        as f64;
                                want += t;
                                mag += t.abs();
                            }
                        }
                    }
                }
                let tol = (c * k.0 * k.1 * k.2 + 1) as f64 * f32::EPSILON as f64 * (mag + 1.0);
                assert!(
                    (v as f64 - want).abs() <= tol,
                    "3-D c{c} d{d} o{o} [{i}]: {v} vs {want}"
                );
            }
            for isa in Isa::available() {
                let got = run(isa);
                assert!(
                    first
                        .iter()
                        .zip(&got)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{isa:?}: bits differ from the portable level"
                );
            }
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap();
            let one = pool.install(|| run(Isa::detected()));
            assert!(
                first
                    .iter()
                    .zip(&one)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "3-D c{c} d{d}: one thread gives other bits"
            );
        }
    }
}
