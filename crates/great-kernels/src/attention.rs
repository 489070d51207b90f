//! Fast attention core: per (batch, block of queries), scores by GEMM, softmax in place,
//! output by GEMM. Rows never depend on the block they are in, so the result does not
//! depend on the thread count; memory is one block of scores (about 1 MiB) per worker.
//!
//! The operands may be strided ([`Strided`]): the same core runs on [B, L, D] tensors and
//! on the rows of NCHW feature maps (GREAT's row attention), where a row's features are
//! a channel apart, so no permuted copies are made.

use crate::gemm::{sgemm_serial, SendPtr};
use crate::geom::AttnGeom;
use crate::vmath;
use rayon::prelude::*;

/// Score floats per work item (1 MiB): the queries of an item are as many as fit, at
/// least 64 and at most 512. matrixmultiply packs the keys (and values) once per call,
/// so each item packs them once for its queries: a whole 312-pixel row per item instead
/// of 64 queries made GREAT's row attention 11-18% faster (C = 128 and 256 at 96 x 312,
/// AMD EPYC Zen 5); each query's row of scores is computed the same way in any block,
/// so the same bits.
const SCORE_FLOATS: usize = 1 << 18;

/// Where element (b, i, l) of an operand lies: with b = outer * `per_outer` + inner, at
/// outer * `outer` + inner * `inner` + i * `row` + l * `col`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Strided {
    pub per_outer: usize,
    pub outer: usize,
    pub inner: usize,
    pub row: usize,
    pub col: usize,
}

impl Strided {
    /// A contiguous [B, L, D] operand.
    pub fn contiguous(l: usize, d: usize) -> Self {
        Self {
            per_outer: 1,
            outer: l * d,
            inner: 0,
            row: d,
            col: 1,
        }
    }

    /// Rows of an NCHW map [N, C, H, W] as a [N * H, W, channels] operand, starting at
    /// channel `c0`: batch b = n * H + y, element (b, x, ch) at ((n * C + c0 + ch) * H + y) * W + x.
    pub fn nchw_rows(c: usize, h: usize, w: usize, c0: usize) -> (Self, usize) {
        (
            Self {
                per_outer: h,
                outer: c * h * w,
                inner: w,
                row: 1,
                col: h * w,
            },
            c0 * h * w,
        )
    }

    fn base(&self, b: usize) -> usize {
        (b / self.per_outer) * self.outer + (b % self.per_outer) * self.inner
    }
}

/// One operand: its data, the offset of its first element and its layout.
#[derive(Clone, Copy)]
pub(crate) struct Operand<'a> {
    pub data: &'a [f32],
    pub start: usize,
    pub at: Strided,
}

impl<'a> Operand<'a> {
    pub fn contiguous(data: &'a [f32], l: usize, d: usize) -> Self {
        Self {
            data,
            start: 0,
            at: Strided::contiguous(l, d),
        }
    }

    /// Channels c0.. of the rows of an NCHW map with `c` channels (see [`Strided::nchw_rows`]).
    pub fn nchw_rows(data: &'a [f32], c: usize, h: usize, w: usize, c0: usize) -> Self {
        let (at, start) = Strided::nchw_rows(c, h, w, c0);
        Self { data, start, at }
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn attention_forward(
    q: Operand<'_>,
    k: Operand<'_>,
    v: Operand<'_>,
    scale: f32,
    mask: Option<&[f32]>,
    sink_eps: Option<f32>,
    g: &AttnGeom,
    out: &mut [f32],
    out_at: Strided,
) {
    let qb = (SCORE_FLOATS / g.lk.max(1)).clamp(64, 512);
    let blocks = g.lq.div_ceil(qb);
    let optr = SendPtr(out.as_mut_ptr());
    (0..g.b * blocks)
        .into_par_iter()
        .for_each_init(Vec::<f32>::new, |s, t| {
            let (b, blk) = (t / blocks, t % blocks);
            let q0 = blk * qb;
            let nq = qb.min(g.lq - q0);
            s.clear();
            s.resize(nq * g.lk, 0.0);
            let (qa, ka, va, oa) = (q.at, k.at, v.at, out_at);
            // SAFETY: the geometry check put queries q0..q0+nq of batch b ([nq, d]), keys
            // ([lk, d], read transposed) and values ([lk, dv]) of batch b inside their
            // buffers at these strides; s is [nq, lk]; the output block [nq, dv] of batch
            // b belongs to this item alone.
            unsafe {
                sgemm_serial(
                    nq,
                    g.d,
                    g.lk,
                    scale,
                    q.data.as_ptr().add(q.start + qa.base(b) + q0 * qa.row),
                    qa.row as isize,
                    qa.col as isize,
                    k.data.as_ptr().add(k.start + ka.base(b)),
                    ka.col as isize,
                    ka.row as isize,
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
                vmath::softmax_(row, sink_eps);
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
                    v.data.as_ptr().add(v.start + va.base(b)),
                    va.row as isize,
                    va.col as isize,
                    0.0,
                    optr.get().add(oa.base(b) + q0 * oa.row),
                    oa.row as isize,
                    oa.col as isize,
                );
            }
        });
}
