//! Fast attention core: per (batch, block of queries), scores by GEMM, softmax in place,
//! output by GEMM. Rows never depend on the block they are in, so the result does not
//! depend on the thread count; memory is one [QB, Lk] score block per worker.

use crate::gemm::{sgemm_serial, SendPtr};
use crate::geom::AttnGeom;
use rayon::prelude::*;

/// Queries per work item.
const QB: usize = 64;

/// Softmax of one row in place, then the optional sink competition (+ eps, renormalise).
/// The same operation order as the reference.
#[inline]
pub(crate) fn softmax_row(s: &mut [f32], sink_eps: Option<f32>) {
    let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for v in s.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in s.iter_mut() {
        *v /= sum;
    }
    if let Some(eps) = sink_eps {
        let mut sum2 = 0.0f32;
        for v in s.iter_mut() {
            *v += eps;
            sum2 += *v;
        }
        for v in s.iter_mut() {
            *v /= sum2;
        }
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn attention_forward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    scale: f32,
    mask: Option<&[f32]>,
    sink_eps: Option<f32>,
    g: &AttnGeom,
    out: &mut [f32],
) {
    let blocks = g.lq.div_ceil(QB);
    let optr = SendPtr(out.as_mut_ptr());
    (0..g.b * blocks)
        .into_par_iter()
        .for_each_init(Vec::<f32>::new, |s, t| {
            let (b, blk) = (t / blocks, t % blocks);
            let q0 = blk * QB;
            let nq = QB.min(g.lq - q0);
            s.clear();
            s.resize(nq * g.lk, 0.0);
            // SAFETY: q rows [q0, q0+nq) of batch b are [nq, d]; k of batch b is [lk, d],
            // read transposed; s is [nq, lk]; the output block [nq, dv] belongs to this item.
            unsafe {
                sgemm_serial(
                    nq,
                    g.d,
                    g.lk,
                    scale,
                    q.as_ptr().add((b * g.lq + q0) * g.d),
                    g.d as isize,
                    1,
                    k.as_ptr().add(b * g.lk * g.d),
                    1,
                    g.d as isize,
                    0.0,
                    s.as_mut_ptr(),
                    g.lk as isize,
                    1,
                );
            }
            for (i, row) in s.chunks_exact_mut(g.lk).enumerate() {
                if let Some(m) = mask {
                    let mrow = &m[((b % g.masks) * g.lq + q0 + i) * g.lk..][..g.lk];
                    for (x, &mv) in row.iter_mut().zip(mrow) {
                        *x += mv;
                    }
                }
                softmax_row(row, sink_eps);
            }
            unsafe {
                sgemm_serial(
                    nq,
                    g.lk,
                    g.dv,
                    1.0,
                    s.as_ptr(),
                    g.lk as isize,
                    1,
                    v.as_ptr().add(b * g.lk * g.dv),
                    g.dv as isize,
                    1,
                    0.0,
                    optr.get().add((b * g.lq + q0) * g.dv),
                    g.dv as isize,
                    1,
                );
            }
        });
}
