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

/// V = B^T d B for one 4x4 tile, B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]].
#[inline(always)]
fn transform_input(d: &[f32; 16]) -> [f32; 16] {
    let mut t = [0f32; 16];
    for j in 0..4 {
        let (d0, d1, d2, d3) = (d[j], d[4 + j], d[8 + j], d[12 + j]);
        t[j] = d0 - d2;
        t[4 + j] = d1 + d2;
        t[8 + j] = d2 - d1;
        t[12 + j] = d1 - d3;
    }
    let mut v = [0f32; 16];
    for i in 0..4 {
        let (t0, t1, t2, t3) = (t[i * 4], t[i * 4 + 1], t[i * 4 + 2], t[i * 4 + 3]);
        v[i * 4] = t0 - t2;
        v[i * 4 + 1] = t1 + t2;
        v[i * 4 + 2] = t2 - t1;
        v[i * 4 + 3] = t1 - t3;
    }
    v
}

/// Y = A^T m A for one 4x4 product tile, A^T = [[1,1,1,0],[0,1,-1,-1]].
#[inline(always)]
fn transform_output(m: &[f32; 16]) -> [f32; 4] {
    let mut r = [0f32; 8];
    for j in 0..4 {
        let (m0, m1, m2, m3) = (m[j], m[4 + j], m[8 + j], m[12 + j]);
        r[j] = m0 + m1 + m2;
        r[4 + j] = m1 - m2 - m3;
    }
    let mut y = [0f32; 4];
    for i in 0..2 {
        let (r0, r1, r2, r3) = (r[i * 4], r[i * 4 + 1], r[i * 4 + 2], r[i * 4 + 3]);
        y[i * 2] = r0 + r1 + r2;
        y[i * 2 + 1] = r1 - r2 - r3;
    }
    y
}

/// Runs the convolution into `out` ([N, O, H, W], write-only).
pub(crate) fn winograd_3x3(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    let (c, o) = (g.c, g.o);
    let (h, wd) = (g.i[1], g.i[2]);
    let (ty, tx) = (h.div_ceil(2), wd.div_ceil(2));
    let per_img = ty * tx;
    let total = g.n * per_img;
    // U[k][o][c] for the 16 positions k of the 4x4 transformed kernel.
    let mut u = vec![0f32; 16 * o * c];
    for oc in 0..o {
        for ic in 0..c {
            let t = transform_kernel(&w[(oc * c + ic) * 9..(oc * c + ic + 1) * 9]);
            for (k, &v) in t.iter().enumerate() {
                u[(k * o + oc) * c + ic] = v;
            }
        }
    }
    let optr = SendPtr(out.as_mut_ptr());
    let blocks = total.div_ceil(TILE_BLOCK);
    (0..blocks).into_par_iter().for_each_init(
        || {
            (
                vec![0f32; 16 * c * TILE_BLOCK],
                vec![0f32; 16 * o * TILE_BLOCK],
            )
        },
        |(v, m), b| {
            let t0 = b * TILE_BLOCK;
            let tb = TILE_BLOCK.min(total - t0);
            // Input transform: v[k][ic][t].
            for ic in 0..c {
                for t in 0..tb {
                    let tile = t0 + t;
                    let (img, r) = (tile / per_img, tile % per_img);
                    let (y0, x0) = (2 * (r / tx) as isize - 1, 2 * (r % tx) as isize - 1);
                    let plane = &x[(img * c + ic) * h * wd..(img * c + ic + 1) * h * wd];
                    let mut d = [0f32; 16];
                    for dy in 0..4 {
                        let yy = y0 + dy as isize;
                        if yy < 0 || yy >= h as isize {
                            continue;
                        }
                        let row = &plane[yy as usize * wd..(yy as usize + 1) * wd];
                        for dx in 0..4 {
                            let xx = x0 + dx as isize;
                            if xx >= 0 && xx < wd as isize {
                                d[dy * 4 + dx] = row[xx as usize];
                            }
                        }
                    }
                    let tv = transform_input(&d);
                    for (k, &val) in tv.iter().enumerate() {
                        v[(k * c + ic) * tb + t] = val;
                    }
                }
            }
            // 16 GEMMs: m[k] (O x tb) = U[k] (O x C) * v[k] (C x tb).
            for k in 0..16 {
                // SAFETY: u[k] is O x C row-major, v[k] is C x tb row-major (inside the
                // 16*C*TILE_BLOCK buffer), m[k] is O x tb row-major; no aliasing.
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
            // Output transform, bias, store the 2x2 block (clipped at odd edges).
            for oc in 0..o {
                let bv = bias.map_or(0.0, |b| b[oc]);
                for t in 0..tb {
                    let mut mm = [0f32; 16];
                    for (k, slot) in mm.iter_mut().enumerate() {
                        *slot = m[(k * o + oc) * tb + t];
                    }
                    let y = transform_output(&mm);
                    let tile = t0 + t;
                    let (img, r) = (tile / per_img, tile % per_img);
                    let (oy, ox) = (2 * (r / tx), 2 * (r % tx));
                    let base = (img * o + oc) * h * wd;
                    for dy in 0..2 {
                        if oy + dy >= h {
                            continue;
                        }
                        for dx in 0..2 {
                            if ox + dx < wd {
                                // SAFETY: each (img, oc, pixel) belongs to exactly one tile,
                                // and tiles are split into disjoint blocks.
                                unsafe {
                                    *optr.get().add(base + (oy + dy) * wd + ox + dx) =
                                        y[dy * 2 + dx] + bv;
                                }
                            }
                        }
                    }
                }
            }
        },
    );
}
