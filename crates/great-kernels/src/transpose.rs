//! Fast transposed convolutions by phase decomposition.
//!
//! Along an axis with stride s, the outputs o = q*s + r of one residue r receive only the
//! taps k = phi + t*s with phi = (r + p) mod s, from inputs i = q + delta - t with
//! delta = (r + p - phi) / s. So each of the s^3 residue classes is an ordinary
//! (gathering) convolution of the input with a sub-kernel of ceil((k - phi)/s) taps per
//! axis, done here as patch matrix + GEMM per tile. Each output element belongs to exactly
//! one class and one GEMM dot product, so there is no scatter-add, no race and no
//! dependence on the thread count (the reference scatters instead). At the AVX-512 level
//! the k4 s2 p1 layers with outputs in 8s are direct sums instead (`crate::direct_transpose`).

use crate::gemm::{sgemm_serial, SendPtr};
use crate::geom::TransGeom;
use rayon::prelude::*;

/// Target size of one tile's patch matrix (floats).
const TILE_FLOATS: usize = 1 << 19;

/// One residue class along one axis.
#[derive(Debug, Clone, Copy)]
struct Phase {
    r: usize,
    phi: usize,
    delta: usize,
    taps: usize,
    /// Number of outputs q*s + r inside the output.
    q: usize,
}

fn phases(k: usize, s: usize, p: usize, out: usize) -> Vec<Phase> {
    (0..s.min(out))
        .map(|r| {
            let phi = (r + p) % s;
            Phase {
                r,
                phi,
                delta: (r + p - phi) / s,
                taps: if phi < k { (k - phi).div_ceil(s) } else { 0 },
                q: (out - r).div_ceil(s),
            }
        })
        .collect()
}

pub(crate) fn conv_transpose_forward(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &TransGeom,
    out: &mut [f32],
) {
    if crate::direct_transpose::applies(g) {
        return crate::direct_transpose::direct_transpose(x, w, bias, g, out);
    }
    let [id, ih, iw] = g.i;
    let [kd, kh, kw] = g.k;
    let [od, oh, ow] = g.out;
    let plane = od * oh * ow;
    let ph: Vec<Vec<Phase>> = (0..3)
        .map(|a| phases(g.k[a], g.stride[a], g.pad[a], g.out[a]))
        .collect();
    // Work items: (n, phase d, phase h, phase w, qd, block of qh rows).
    struct Item {
        n: usize,
        pd: Phase,
        pp: Phase,
        pw: Phase,
        qd: usize,
        qh0: usize,
        rows: usize,
    }
    let mut items = Vec::new();
    for n in 0..g.n {
        for &pd in &ph[0] {
            for &pp in &ph[1] {
                for &pw in &ph[2] {
                    let kdim = g.c * pd.taps * pp.taps * pw.taps;
                    let rows = (TILE_FLOATS / (kdim * pw.q).max(1)).clamp(1, pp.q);
                    for qd in 0..pd.q {
                        for qh0 in (0..pp.q).step_by(rows) {
                            items.push(Item {
                                n,
                                pd,
                                pp,
                                pw,
                                qd,
                                qh0,
                                rows: rows.min(pp.q - qh0),
                            });
                        }
                    }
                }
            }
        }
    }
    let optr = SendPtr(out.as_mut_ptr());
    items.par_iter().for_each_init(
        || (Vec::<f32>::new(), Vec::<f32>::new(), Vec::<f32>::new()),
        |(wbuf, pbuf, cbuf), it| {
            let (td, th, tw) = (it.pd.taps, it.pp.taps, it.pw.taps);
            let kdim = g.c * td * th * tw;
            let cols = it.rows * it.pw.q;
            cbuf.clear();
            cbuf.resize(g.o * cols, 0.0);
            if kdim > 0 {
                // Sub-kernel A [O, kdim]: A[o, ((c*td + a)*th + b)*tw + e] = w[c, o, phi + a*s, ..].
                wbuf.clear();
                wbuf.resize(g.o * kdim, 0.0);
                for o in 0..g.o {
                    let mut col = 0;
                    for c in 0..g.c {
                        for a in 0..td {
                            for b in 0..th {
                                for e in 0..tw {
                                    let (ka, kb, ke) = (
                                        it.pd.phi + a * g.stride[0],
                                        it.pp.phi + b * g.stride[1],
                                        it.pw.phi + e * g.stride[2],
                                    );
                                    wbuf[o * kdim + col] =
                                        w[(((c * g.o + o) * kd + ka) * kh + kb) * kw + ke];
                                    col += 1;
                                }
                            }
                        }
                    }
                }
                // Patch matrix B [kdim, cols]: input (qd + delta - a, qh + delta - b, qw + delta - e).
                pbuf.clear();
                pbuf.resize(kdim * cols, 0.0);
                let mut r = 0;
                for c in 0..g.c {
                    let xc = &x[(it.n * g.c + c) * id * ih * iw..][..id * ih * iw];
                    for a in 0..td {
                        let zi = (it.qd + it.pd.delta) as isize - a as isize;
                        for b in 0..th {
                            for e in 0..tw {
                                let dst = &mut pbuf[r * cols..(r + 1) * cols];
                                r += 1;
                                if zi < 0 || zi >= id as isize {
                                    continue;
                                }
                                for yy in 0..it.rows {
                                    let yi = (it.qh0 + yy + it.pp.delta) as isize - b as isize;
                                    if yi < 0 || yi >= ih as isize {
                                        continue;
                                    }
                                    let xr = &xc[(zi as usize * ih + yi as usize) * iw..][..iw];
                                    let d = &mut dst[yy * it.pw.q..(yy + 1) * it.pw.q];
                                    let off = it.pw.delta as isize - e as isize;
                                    // The columns whose input lies in the row, as one copy
                                    // (a test per element was 2-4% of IGEV-Stereo's stages
                                    // before the GRU); the rest stay zero.
                                    let (lo, hi) = crate::conv::valid_range(off, 1, iw, it.pw.q);
                                    if lo < hi {
                                        let s = (lo as isize + off) as usize;
                                        d[lo..hi].copy_from_slice(&xr[s..s + hi - lo]);
                                    }
                                }
                            }
                        }
                    }
                }
                // SAFETY: A [O, kdim], B [kdim, cols] and C [O, cols] are row-major buffers
                // of exactly those sizes.
                unsafe {
                    sgemm_serial(
                        g.o,
                        kdim,
                        cols,
                        1.0,
                        wbuf.as_ptr(),
                        kdim as isize,
                        1,
                        pbuf.as_ptr(),
                        cols as isize,
                        1,
                        0.0,
                        cbuf.as_mut_ptr(),
                        cols as isize,
                        1,
                    );
                }
            }
            // Scatter the class's outputs to their strided places (each written once).
            let zo = it.qd * g.stride[0] + it.pd.r;
            for o in 0..g.o {
                let bv = bias.map_or(0.0, |b| b[o]);
                for yy in 0..it.rows {
                    let yo = (it.qh0 + yy) * g.stride[1] + it.pp.r;
                    let base = (it.n * g.o + o) * plane + (zo * oh + yo) * ow;
                    for qw in 0..it.pw.q {
                        let xo = qw * g.stride[2] + it.pw.r;
                        // SAFETY: (n, o, zo, yo, xo) is inside the output and belongs to
                        // this item alone.
                        unsafe {
                            *optr.get().add(base + xo) = cbuf[o * cols + yy * it.pw.q + qw] + bv;
                        }
                    }
                }
            }
        },
    );
}
