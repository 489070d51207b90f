//! Winograd F(2x2, 3x3) for 3x3, stride-1, padding-1, single-group 2-D convolutions
//! (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016).
//!
//! Each 2x2 block of outputs is computed from the 4x4 input tile around it with 16
//! element-wise products per (input, output) channel pair instead of 36: the kernel is
//! transformed to U = G g G^T (once per call, in f64), the input tile to V = B^T d B, the
//! 16 products become 16 GEMMs over channels, and Y = A^T M A gives the outputs. GREAT's
//! 3x3 convolutions (the ConvGRUs, the heads, the context network) are 2.25x cheaper this
//! way. The transforms only add and halve, so the result stays within a few ulps of the
//! direct sum (checked against the reference and the torch goldens).
//!
//! Work is split into blocks of [`TILE_BLOCK`] tiles; each output element is produced in
//! one block by a fixed sequence of operations, so results do not depend on the thread
//! count.

use crate::gemm::{sgemm_serial, SendPtr};
use crate::geom::ConvGeom;
use rayon::prelude::*;

/// Output tiles (2x2 each) per work block: the block's transformed input is
/// 16 * C * TILE_BLOCK floats (6 MiB at C = 384).
const TILE_BLOCK: usize = 256;

/// Whether the Winograd path computes this convolution (and is worth it: with few
/// channels the transforms cost more than the saved multiplies).
pub(crate) fn applies(g: &ConvGeom) -> bool {
    g.i[0] == 1
        && g.k == [1, 3, 3]
        && g.stride == [1, 1, 1]
        && g.pad == [0, 1, 1]
        && g.dil == [1, 1, 1]
        && g.groups == 1
        && g.c >= 16
        && g.o >= 16
}

/// U = G g G^T for one 3x3 kernel, G = [[1,0,0],[1/2,1/2,1/2],[1/2,-1/2,1/2],[0,0,1]].
fn transform_kernel(g: &[f32]) -> [f32; 16] {
    let g: Vec<f64> = g.iter().map(|&v| v as f64).collect();
    let mut s = [[0f64; 3]; 4];
    for j in 0..3 {
        let (a, b, c) = (g[j], g[3 + j], g[6 + j]);
        s[0][j] = a;
        s[1][j] = 0.5 * (a + b + c);
        s[2][j] = 0.5 * (a - b + c);
        s[3][j] = c;
    }
    let mut u = [0f32; 16];
    for i in 0..4 {
        let [a, b, c] = s[i];
        u[i * 4] = a as f32;
        u[i * 4 + 1] = (0.5 * (a + b + c)) as f32;
        u[i * 4 + 2] = (0.5 * (a - b + c)) as f32;
        u[i * 4 + 3] = c as f32;
    }
    u
}

/// An input given as channel blocks (conceptually concatenated along channels), so a
/// caller can feed `cat([h, x])` without building it. Each part is [N, C_i, H, W].
pub(crate) struct Parts<'a> {
    parts: Vec<(&'a [f32], usize)>,
    /// For each input channel: (part, channel within the part).
    map: Vec<(usize, usize)>,
}

impl<'a> Parts<'a> {
    pub(crate) fn new(parts: Vec<(&'a [f32], usize)>) -> Self {
        let map = parts
            .iter()
            .enumerate()
            .flat_map(|(p, &(_, ch))| (0..ch).map(move |c| (p, c)))
            .collect();
        Self { parts, map }
    }

    fn plane(&self, img: usize, ic: usize, hw: usize) -> &'a [f32] {
        let (p, c) = self.map[ic];
        let (data, ch) = self.parts[p];
        &data[(img * ch + c) * hw..(img * ch + c + 1) * hw]
    }
}

/// The transformed kernels U[k][o][c] (16 positions k of the 4x4 tile) of weights
/// [O, C, 3, 3]; computed once per layer by [`crate::PreparedConv2d`].
pub(crate) fn transform_weights(w: &[f32], o: usize, c: usize) -> Vec<f32> {
    let mut u = vec![0f32; 16 * o * c];
    for oc in 0..o {
        for ic in 0..c {
            let t = transform_kernel(&w[(oc * c + ic) * 9..(oc * c + ic + 1) * 9]);
            for (k, &v) in t.iter().enumerate() {
                u[(k * o + oc) * c + ic] = v;
            }
        }
    }
    u
}

/// Runs the convolution into `out` ([N, O, H, W], write-only), with the transformed
/// kernels `u` of [`transform_weights`].
///
/// Work blocks are whole rows of 2x2 output tiles of one image (about [`TILE_BLOCK`]
/// tiles), so the transforms run along image rows: the vertical half of each transform
/// on contiguous rows, the horizontal half with stride 2, both vectorisable.
pub(crate) fn winograd_3x3(
    x: &Parts<'_>,
    u: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    let (c, o) = (g.c, g.o);
    let (h, wd) = (g.i[1], g.i[2]);
    let (ty, tx) = (h.div_ceil(2), wd.div_ceil(2));
    let rows_per_block = (TILE_BLOCK / tx).clamp(1, ty);
    let blocks_per_img = ty.div_ceil(rows_per_block);
    let cap = rows_per_block * tx;
    // Padded row length: one zero column left, and enough right for the last tile.
    let pw = 2 * tx + 2;
    let optr = SendPtr(out.as_mut_ptr());
    (0..g.n * blocks_per_img).into_par_iter().for_each_init(
        || {
            (
                vec![0f32; 16 * c * cap],
                vec![0f32; 16 * o * cap],
                vec![0f32; 4 * pw],
                vec![0f32; 12 * tx],
            )
        },
        |(v, m, rows, outrows), blk| {
            let img = blk / blocks_per_img;
            let r0 = (blk % blocks_per_img) * rows_per_block;
            let nr = rows_per_block.min(ty - r0);
            let tb = nr * tx;
            // Input transform: v[k][ic][t], t = (tile row - r0) * tx + tile column.
            for ic in 0..c {
                let plane = x.plane(img, ic, h * wd);
                for tr in 0..nr {
                    let y0 = 2 * (r0 + tr) as isize - 1;
                    // Vertical B^T over the 4 input rows (zero outside the image):
                    // B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]].
                    let row = |dy: usize| -> Option<&[f32]> {
                        let yy = y0 + dy as isize;
                        (yy >= 0 && yy < h as isize)
                            .then(|| &plane[yy as usize * wd..(yy as usize + 1) * wd])
                    };
                    let (a0, a1, a2, a3) = (row(0), row(1), row(2), row(3));
                    let (t0, rest) = rows.split_at_mut(pw);
                    let (t1, rest) = rest.split_at_mut(pw);
                    let (t2, t3) = rest.split_at_mut(pw);
                    for buf in [&mut *t0, &mut *t1, &mut *t2, &mut *t3] {
                        buf[0] = 0.0;
                        buf[wd + 1..].iter_mut().for_each(|v| *v = 0.0);
                    }
                    let get = |a: Option<&[f32]>, i: usize| a.map_or(0.0, |r| r[i]);
                    for i in 0..wd {
                        let (d0, d1, d2, d3) = (get(a0, i), get(a1, i), get(a2, i), get(a3, i));
                        t0[i + 1] = d0 - d2;
                        t1[i + 1] = d1 + d2;
                        t2[i + 1] = d2 - d1;
                        t3[i + 1] = d1 - d3;
                    }
                    // Horizontal B over each tile's 4 columns (2*tc .. 2*tc + 3, padded).
                    for (i, ti) in [&*t0, &*t1, &*t2, &*t3].into_iter().enumerate() {
                        let at = |k: usize| (k * c + ic) * tb + tr * tx;
                        let (s0, s1, s2, s3) =
                            (at(i * 4), at(i * 4 + 1), at(i * 4 + 2), at(i * 4 + 3));
                        assert!(s3 + tx <= v.len() && 2 * tx + 1 < ti.len());
                        let vp = v.as_mut_ptr();
                        for tc in 0..tx {
                            // SAFETY: 2*tc + 3 <= 2*tx + 1 < ti.len() = 2*tx + 2, and
                            // s_k + tc < s3 + tx <= v.len() (asserted above); the four
                            // destinations are distinct rows of v.
                            unsafe {
                                let e0 = *ti.get_unchecked(2 * tc);
                                let e1 = *ti.get_unchecked(2 * tc + 1);
                                let e2 = *ti.get_unchecked(2 * tc + 2);
                                let e3 = *ti.get_unchecked(2 * tc + 3);
                                *vp.add(s0 + tc) = e0 - e2;
                                *vp.add(s1 + tc) = e1 + e2;
                                *vp.add(s2 + tc) = e2 - e1;
                                *vp.add(s3 + tc) = e1 - e3;
                            }
                        }
                    }
                }
            }
            // 16 GEMMs: m[k] (O x tb) = U[k] (O x C) * v[k] (C x tb).
            for k in 0..16 {
                // SAFETY: u[k] is O x C row-major, v[k] is C x tb row-major (inside the
                // 16*C*cap buffer), m[k] is O x tb row-major; no aliasing.
                unsafe {
                    sgemm_serial(
                        o,
                        c,
                        tb,
                        1.0,
                        u.as_ptr().add(k * o * c),
                        c as isize,
                        1,
                        v.as_ptr().add(k * c * tb),
                        tb as isize,
                        1,
                        0.0,
                        m.as_mut_ptr().add(k * o * tb),
                        tb as isize,
                        1,
                    );
                }
            }
            // Output transform A^T m A (A^T = [[1,1,1,0],[0,1,-1,-1]]), bias, then the two
            // output rows of each tile row are stored. First r = A^T m along whole tile rows
            // (contiguous), then Y = r A with stride 2.
            for oc in 0..o {
                let bv = bias.map_or(0.0, |b| b[oc]);
                for tr in 0..nr {
                    let ms: [&[f32]; 16] = std::array::from_fn(|k| {
                        let at = (k * o + oc) * tb + tr * tx;
                        &m[at..at + tx]
                    });
                    let (rs, ys) = outrows.split_at_mut(8 * tx);
                    for j in 0..4 {
                        let (top, rest) = rs[j * tx..].split_at_mut(tx);
                        let bot = &mut rest[3 * tx..4 * tx];
                        for (tc, (t, b)) in top.iter_mut().zip(bot.iter_mut()).enumerate() {
                            let (m0, m1, m2, m3) =
                                (ms[j][tc], ms[4 + j][tc], ms[8 + j][tc], ms[12 + j][tc]);
                            *t = m0 + m1 + m2;
                            *b = m1 - m2 - m3;
                        }
                    }
                    let (y_top, y_bot) = ys.split_at_mut(2 * tx);
                    for (half, yrow) in [y_top, y_bot].into_iter().enumerate() {
                        let r = |q: usize| &rs[(half * 4 + q) * tx..(half * 4 + q + 1) * tx];
                        let (ra, rb, rc, rd) = (r(0), r(1), r(2), r(3));
                        for (tc, pair) in yrow.chunks_exact_mut(2).enumerate() {
                            pair[0] = ra[tc] + rb[tc] + rc[tc] + bv;
                            pair[1] = rb[tc] - rc[tc] - rd[tc] + bv;
                        }
                    }
                    let (y_top, y_bot) = (&ys[..2 * tx], &ys[2 * tx..4 * tx]);
                    let oy = 2 * (r0 + tr);
                    let base = (img * o + oc) * h * wd;
                    for (dy, src) in [y_top, y_bot].into_iter().enumerate() {
                        if oy + dy < h {
                            // SAFETY: output rows of (img, oc) in this block's tile rows are
                            // written by this block only.
                            unsafe {
                                let dst = std::slice::from_raw_parts_mut(
                                    optr.get().add(base + (oy + dy) * wd),
                                    wd,
                                );
                                dst.copy_from_slice(&src[..wd]);
                            }
                        }
                    }
                }
            }
        },
    );
}
