//! Fast forward convolutions (2-D as depth-1 3-D), chosen per call by [`ConvStrategy`].
//!
//! The im2col path never builds the patch matrix of a whole image or volume: it works on
//! output tiles of one (batch, group, output depth plane, block of output rows), sized so
//! the patch matrix of a tile stays around [`TILE_FLOATS`] floats. Tiles are independent
//! and run in parallel; each output element is one dot product computed inside one tile's
//! GEMM, so the result is the same for any thread count.

use crate::gemm::{sgemm, sgemm_serial, SendPtr};
use crate::geom::ConvGeom;
use crate::packed::{line_offset, PackedMatrix, LINE};
use rayon::prelude::*;

/// How a convolution is computed (named so a profile reads).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvStrategy {
    /// 1x1(x1) kernel, stride 1, no padding, one group: out[n] = W [O, C] * x[n] [C, P].
    Pointwise,
    /// groups == C == O on a 2-D input: a direct loop per channel plane (im2col would
    /// spend more time copying than the 1-row GEMMs spend computing).
    Depthwise,
    /// One or two output channels, stride 1, 2-D: each output row accumulates shifted,
    /// scaled input rows (im2col's patch matrix would be nine times the input for a
    /// one-row GEMM).
    FewOutputs,
    /// 3x3x3 stride-1 3-D with few channels at AVX-512: direct sums (`crate::direct3d`).
    Direct3d,
    /// Square 3x3 / 5x5 2-D with padding k/2, stride 1 or 2, output channels in 8s,
    /// at AVX-512, where Winograd does not take it: direct sums (`crate::direct2d`).
    Direct2d,
    /// Patch matrix per output tile, then GEMM with the weights of the group.
    Im2colGemm,
    /// 3x3, stride 1, padding 1, one group, >= 16 channels each way: Winograd F(4x4, 3x3)
    /// (or F(2x2, 3x3) with GREAT_KERNELS_WINOGRAD=2).
    Winograd3x3,
}

/// Target size of one tile's patch matrix (floats): 2 MiB, about one core's L2.
const TILE_FLOATS: usize = 1 << 19;
/// Groups with fewer output channels than this use the transposed GEMM.
const TRANSPOSE_BELOW: usize = 64;

pub(crate) fn strategy(g: &ConvGeom) -> ConvStrategy {
    if g.k == [1, 1, 1] && g.stride == [1, 1, 1] && g.pad == [0, 0, 0] && g.groups == 1 {
        ConvStrategy::Pointwise
    } else if g.groups == g.c && g.groups == g.o && g.k[0] == 1 && g.i[0] == 1 {
        ConvStrategy::Depthwise
    } else if crate::few_outputs::applies(g) {
        ConvStrategy::FewOutputs
    } else if crate::winograd::applies(g) && winograd_enabled() {
        ConvStrategy::Winograd3x3
    } else if crate::direct3d::applies(g) {
        ConvStrategy::Direct3d
    } else if crate::direct2d::applies(g) {
        ConvStrategy::Direct2d
    } else {
        ConvStrategy::Im2colGemm
    }
}

/// Runs the convolution into `out` ([N, O, OD, OH, OW], write-only: any prior content,
/// NaN included, is overwritten).
pub(crate) fn conv_forward(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    match strategy(g) {
        ConvStrategy::Pointwise => pointwise(x, w, bias, g, out),
        ConvStrategy::Depthwise => crate::depthwise::depthwise(x, w, bias, g, out),
        ConvStrategy::FewOutputs => crate::few_outputs::few_outputs(x, w, bias, g, out),
        ConvStrategy::Im2colGemm => im2col_gemm(x, w, bias, g, out),
        ConvStrategy::Direct3d => crate::direct3d::direct3d(x, w, bias, g, out),
        ConvStrategy::Direct2d => crate::direct2d::direct2d(x, w, bias, g, out),
        ConvStrategy::Winograd3x3 => {
            let u = crate::winograd::transform_weights(w, g.o, g.c);
            let parts = crate::winograd::Parts::new(vec![(x, g.c)]);
            crate::winograd::winograd_3x3(&parts, &u, bias, g, out)
        }
    }
}

/// [`conv_forward`] with the Winograd kernels already transformed (when the strategy is
/// Winograd3x3 and `winograd_u` is given), then ReLU when `relu`: fused into the Winograd
/// store, a separate pass otherwise (the same bits either way).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_forward_prepared(
    x: &[f32],
    w: &[f32],
    winograd_u: Option<&crate::winograd::WinogradWeights>,
    bias: Option<&[f32]>,
    relu: bool,
    g: &ConvGeom,
    out: &mut [f32],
) {
    match (strategy(g), winograd_u) {
        (ConvStrategy::Winograd3x3, Some(u)) => {
            let parts = crate::winograd::Parts::new(vec![(x, g.c)]);
            crate::winograd::winograd_3x3_act(&parts, u, bias, relu, g, out)
        }
        _ => {
            conv_forward(x, w, bias, g, out);
            if relu {
                relu_(out);
            }
        }
    }
}

/// ReLU in place, in parallel (`great_tensor::ops::relu_f`, NaN kept).
pub(crate) fn relu_(out: &mut [f32]) {
    out.par_chunks_mut(1 << 14).for_each(|c| {
        c.iter_mut()
            .for_each(|v| *v = great_tensor::ops::relu_f(*v))
    });
}

/// `GREAT_KERNELS_WINOGRAD=0` turns the Winograd path off (to compare, or to test the
/// im2col path on shapes Winograd would take); `=2` and `=4` choose its tile
/// (`crate::winograd::tile`).
pub(crate) fn winograd_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("GREAT_KERNELS_WINOGRAD").map_or(true, |v| v != "0"))
}

fn add_bias(out: &mut [f32], bias: Option<&[f32]>, o: usize, plane: usize) {
    if let Some(b) = bias {
        out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
            let bv = b[i % o];
            for v in p {
                *v += bv;
            }
        });
    }
}

fn pointwise(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &ConvGeom, out: &mut [f32]) {
    let p = g.out_plane();
    for n in 0..g.n {
        let xs = &x[n * g.c * p..(n + 1) * g.c * p];
        let os = &mut out[n * g.o * p..(n + 1) * g.o * p];
        // SAFETY: w is [O, C], xs is [C, P], os is [O, P], all row-major and in bounds.
        unsafe {
            sgemm(
                g.o,
                g.c,
                p,
                1.0,
                w.as_ptr(),
                g.c as isize,
                1,
                xs.as_ptr(),
                p as isize,
                1,
                0.0,
                os.as_mut_ptr(),
                p as isize,
                1,
            );
        }
    }
    add_bias(out, bias, g.o, p);
}

/// [`pointwise`] of the channel concatenation of `parts` (each `(data [N, C_i, P], C_i)`)
/// without building it: `out[n] = sum_i W[:, c_i block] * x_i[n]`, one GEMM per part
/// accumulating into the output (beta = 1 after the first). Each output element is the
/// same set of products, summed part by part; the order does not depend on the thread
/// count (each part's GEMM sums over its k in fixed blocks).
pub(crate) fn pointwise_parts(
    parts: &[(&[f32], usize)],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    let p = g.out_plane();
    for n in 0..g.n {
        let os = &mut out[n * g.o * p..(n + 1) * g.o * p];
        let mut c0 = 0;
        for (i, &(x, ci)) in parts.iter().enumerate() {
            let xs = &x[n * ci * p..(n + 1) * ci * p];
            // SAFETY: W[:, c0..c0 + ci] is [O, ci] with row stride C; xs is [ci, P]; os is
            // [O, P]; all in bounds (the caller checked the channel sum is C).
            unsafe {
                sgemm(
                    g.o,
                    ci,
                    p,
                    1.0,
                    w.as_ptr().add(c0),
                    g.c as isize,
                    1,
                    xs.as_ptr(),
                    p as isize,
                    1,
                    if i == 0 { 0.0 } else { 1.0 },
                    os.as_mut_ptr(),
                    p as isize,
                    1,
                );
            }
            c0 += ci;
        }
    }
    add_bias(out, bias, g.o, p);
}

/// Columns of the output plane per work item of [`pointwise_packed`]: the item's B (C x
/// these, in panels) stays in L2 (256 KiB at C = 512) while every row panel of the
/// weights passes over it.
const POINTWISE_COLS: usize = 128;

thread_local! {
    /// Each worker's B panels for [`pointwise_packed`], grown on demand; every value a
    /// call reads is written by it first (stale lanes of a partial last panel only reach
    /// columns that are not stored).
    static POINTWISE_PANELS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`pointwise_parts`] with the weights packed once at load for the kernel level's
/// micro-kernel ([`PackedMatrix`] at a level above portable): work items of
/// [`POINTWISE_COLS`] columns of one image, each copying its columns of every input
/// channel into panels and running the packed GEMM into the output. Each output element
/// is one fixed sequence of chunked sums over all C channels, whatever the split; with
/// `relu`, ReLU follows the bias (the bits of a separate pass).
pub(crate) fn pointwise_packed(
    parts: &[(&[f32], usize)],
    a: &PackedMatrix,
    bias: Option<&[f32]>,
    relu: bool,
    g: &ConvGeom,
    out: &mut [f32],
) {
    let p = g.out_plane();
    let (o, c) = (g.o, g.c);
    let pn = a
        .panel_width()
        .expect("pointwise_packed: a level with a micro-kernel");
    debug_assert!(a.rows() == o && a.depth() == c);
    debug_assert_eq!(parts.iter().map(|x| x.1).sum::<usize>(), c);
    if p == 0 || o == 0 {
        return;
    }
    let per_img = p.div_ceil(POINTWISE_COLS);
    let dst = crate::gemm::SendPtr(out.as_mut_ptr());
    (0..g.n * per_img).into_par_iter().for_each(|item| {
        let (img, col0) = (item / per_img, (item % per_img) * POINTWISE_COLS);
        let cols = POINTWISE_COLS.min(p - col0);
        let panels = cols.div_ceil(pn);
        POINTWISE_PANELS.with(|cell| {
            let mut buf = cell.borrow_mut();
            // Used from its first cache line on (line_offset).
            if buf.len() < panels * pn * c + LINE {
                buf.resize(panels * pn * c + LINE, 0.0);
            }
            let at0 = line_offset(&buf);
            let buf = &mut buf[at0..];
            // Panel q holds, for each channel k, columns col0 + q*pn .. + pn.
            let mut k = 0;
            for &(x, ci) in parts {
                let xs = &x[img * ci * p..(img + 1) * ci * p];
                for r in 0..ci {
                    let row = &xs[r * p + col0..r * p + col0 + cols];
                    for q in 0..panels {
                        let w = pn.min(cols - q * pn);
                        let at = (q * c + k + r) * pn;
                        buf[at..at + w].copy_from_slice(&row[q * pn..q * pn + w]);
                    }
                }
                k += ci;
            }
            // SAFETY: buf holds `panels` panels of C x pn; the item's output columns
            // col0 .. col0 + cols of every row of image img are written by it alone.
            unsafe {
                let c0 = dst.get().add(img * o * p + col0);
                a.gemm_panels(cols, buf.as_ptr(), c0, p);
                // The bias while the item's outputs are still in cache (a separate pass
                // over the whole output cost as much again in memory traffic).
                // Without a bias nothing is added (x + 0 would turn -0 into +0).
                let relu_f = great_tensor::ops::relu_f;
                for oc in 0..o {
                    let row = std::slice::from_raw_parts_mut(c0.add(oc * p), cols);
                    match (bias, relu) {
                        (Some(b), true) => row.iter_mut().for_each(|v| *v = relu_f(*v + b[oc])),
                        (Some(b), false) => row.iter_mut().for_each(|v| *v += b[oc]),
                        (None, true) => row.iter_mut().for_each(|v| *v = relu_f(*v)),
                        (None, false) => break,
                    }
                }
            }
        });
    });
}

/// The valid output range [lo, hi) along one axis for tap offset `off` (= tap*dil - pad):
/// those `o` with 0 <= o*s + off < len.
#[inline]
pub(crate) fn valid_range(off: isize, s: usize, len: usize, nout: usize) -> (usize, usize) {
    let s = s as isize;
    let lo = if off < 0 { (-off + s - 1) / s } else { 0 };
    let hi = if (len as isize) - off <= 0 {
        0
    } else {
        ((len as isize - off - 1) / s + 1).min(nout as isize)
    };
    let lo = lo.min(nout as isize) as usize;
    (lo, (hi.max(lo as isize)) as usize)
}

/// Fills the patch matrix [K, rows * OW] of output rows [y0, y0 + rows) of plane `z` for
/// the channels `c0..c0 + cg` of batch `n`. Row r = ((ci * kd + a) * kh + b) * kw + e.
#[allow(clippy::too_many_arguments)]
fn fill_patches(
    x: &[f32],
    g: &ConvGeom,
    n: usize,
    c0: usize,
    z: usize,
    y0: usize,
    rows: usize,
    buf: &mut [f32],
) {
    let [id, ih, iw] = g.i;
    let [kd, kh, kw] = g.k;
    let ow = g.out[2];
    let cols = rows * ow;
    let sw = g.stride[2];
    let mut r = 0;
    for ci in 0..g.cg() {
        let xc = &x[(n * g.c + c0 + ci) * id * ih * iw..][..id * ih * iw];
        for a in 0..kd {
            let zi = (z * g.stride[0] + a * g.dil[0]) as isize - g.pad[0] as isize;
            for b in 0..kh {
                for e in 0..kw {
                    let dst = &mut buf[r * cols..(r + 1) * cols];
                    r += 1;
                    if zi < 0 || zi >= id as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    let xz = &xc[zi as usize * ih * iw..][..ih * iw];
                    let off = (e * g.dil[2]) as isize - g.pad[2] as isize;
                    let (lo, hi) = valid_range(off, sw, iw, ow);
                    for yy in 0..rows {
                        let d = &mut dst[yy * ow..(yy + 1) * ow];
                        let yi =
                            ((y0 + yy) * g.stride[1] + b * g.dil[1]) as isize - g.pad[1] as isize;
                        if yi < 0 || yi >= ih as isize || lo >= hi {
                            d.fill(0.0);
                            continue;
                        }
                        let xr = &xz[yi as usize * iw..][..iw];
                        d[..lo].fill(0.0);
                        d[hi..].fill(0.0);
                        if sw == 1 {
                            let s = (lo as isize + off) as usize;
                            d[lo..hi].copy_from_slice(&xr[s..s + hi - lo]);
                        } else if sw == 2 {
                            // The indexed loop below stayed scalar: 4% of a RAFT-Stereo
                            // pass through its encoders.
                            let s = (lo as isize * 2 + off) as usize;
                            great_tensor::ops::every_second(&mut d[lo..hi], &xr[s..], |v, x| {
                                *v = x
                            });
                        } else {
                            for (ox, v) in d[lo..hi].iter_mut().enumerate() {
                                *v = xr[(((ox + lo) * sw) as isize + off) as usize];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Output rows per parallel work item for `planes` planes of `rows` rows: at most
/// `max_rows`, but few enough for at least 4 items per thread over all planes where the
/// rows allow, and at least 1.
pub(crate) fn rows_per_item(rows: usize, planes: usize, max_rows: usize) -> usize {
    let min_items = (4 * rayon::current_num_threads()).div_ceil(planes.max(1));
    max_rows.min(rows.div_ceil(min_items)).clamp(1, rows.max(1))
}

fn im2col_gemm(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &ConvGeom, out: &mut [f32]) {
    let [od, oh, ow] = g.out;
    let kdim = g.cg() * g.ksize();
    // Rows per tile: a patch matrix of about TILE_FLOATS, split finer where that leaves
    // too few tiles (a 1 -> 64 7x7 layer at 96x312 made 3 tiles for 2 threads). Each
    // output's sum over k is the same however the rows are split.
    let rows = rows_per_item(oh, g.n * g.groups * od, TILE_FLOATS / (kdim * ow).max(1));
    let row_blocks = oh.div_ceil(rows);
    let tiles = g.n * g.groups * od * row_blocks;
    let (og, plane) = (g.og(), g.out_plane());
    let optr = SendPtr(out.as_mut_ptr());
    (0..tiles).into_par_iter().for_each_init(
        || vec![0.0f32; kdim * rows * ow],
        |buf, t| {
            let rb = t % row_blocks;
            let z = (t / row_blocks) % od;
            let grp = (t / (row_blocks * od)) % g.groups;
            let n = t / (row_blocks * od * g.groups);
            let y0 = rb * rows;
            let nr = rows.min(oh - y0);
            let cols = nr * ow;
            fill_patches(x, g, n, grp * g.cg(), z, y0, nr, &mut buf[..kdim * cols]);
            let o0 = n * g.o + grp * og;
            let c_off = o0 * plane + z * oh * ow + y0 * ow;
            // SAFETY: the weights of the group are [og, kdim] row-major; the patch matrix
            // is [kdim, cols]; C is og rows of `cols` contiguous outputs, `plane` apart,
            // and tiles cover disjoint (n, o, z, y) ranges.
            unsafe {
                let c = optr.get().add(c_off);
                let wg = w.as_ptr().add(grp * og * kdim);
                if og < TRANSPOSE_BELOW {
                    // Few output channels: compute C^T = P^T W^T so the long pixel axis
                    // runs along matrixmultiply's M (measured ~15% faster at O = 48, ~20%
                    // at O = 8 on AVX-512).
                    sgemm_serial(
                        cols,
                        kdim,
                        og,
                        1.0,
                        buf.as_ptr(),
                        1,
                        cols as isize,
                        wg,
                        1,
                        kdim as isize,
                        0.0,
                        c,
                        1,
                        plane as isize,
                    );
                } else {
                    sgemm_serial(
                        og,
                        kdim,
                        cols,
                        1.0,
                        wg,
                        kdim as isize,
                        1,
                        buf.as_ptr(),
                        cols as isize,
                        1,
                        0.0,
                        c,
                        plane as isize,
                        1,
                    );
                }
                if let Some(bs) = bias {
                    for oi in 0..og {
                        let bv = bs[grp * og + oi];
                        let row = std::slice::from_raw_parts_mut(c.add(oi * plane), cols);
                        for v in row {
                            *v += bv;
                        }
                    }
                }
            }
        },
    );
}
