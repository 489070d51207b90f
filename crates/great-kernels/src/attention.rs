//! Fast attention core: per (batch, block of queries), scores by GEMM, softmax in place,
//! output by GEMM. Rows never depend on the block they are in, so the result does not
//! depend on the thread count; memory is one block of scores (about 1 MiB) per worker.
//!
//! The operands may be strided ([`Strided`]): the same core runs on [B, L, D] tensors and
//! on the rows of NCHW feature maps (GREAT's row attention), where a row's features are
//! a channel apart, so no permuted copies are made.

use crate::gemm::{sgemm_serial, SendPtr};
use crate::geom::AttnGeom;
use crate::isa::Isa;
use crate::packed::PackedMatrix;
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

/// GREAT's row attention (see `crate::row_attention_nchw`: q [N, C, H, W], kv [N, 2C, H,
/// W] keys then values, out [N, C, H, W]) on the packed micro-kernel, one image row per
/// work item: S^T = K Q^T (keys x queries, in the B-panel layout of the next GEMM), the
/// softmax down each query's column, then O^T = V^T S^T written straight into the
/// output's planes. Every operand is packed from the maps' rows in runs (no strided
/// GEMM); through matrixmultiply the same attention ran at 100-150 GFLOP/s (AMD EPYC
/// Zen 5). Each output is one fixed sequence of operations per row: the bits do not
/// depend on the thread count. Returns false (nothing written) at the portable level,
/// which has no panels.
pub(crate) fn row_attention_packed(
    q: &[f32],
    kv: &[f32],
    (n, c, h, w): (usize, usize, usize, usize),
    scale: f32,
    sink_eps: Option<f32>,
    out: &mut [f32],
) -> bool {
    let isa = Isa::current();
    let Some((mr, nr)) = PackedMatrix::panels_at(isa) else {
        return false;
    };
    let hw = h * w;
    assert!(q.len() >= n * c * hw && kv.len() >= n * 2 * c * hw && out.len() >= n * c * hw);
    let optr = SendPtr(out.as_mut_ptr());
    let panels = w.div_ceil(nr);
    (0..n * h)
        .into_par_iter()
        .for_each_init(<(Vec<f32>, Vec<f32>)>::default, |(st, b1), b| {
            let (img, y) = (b / h, b % h);
            let q_row = |ch: usize| &q[((img * c + ch) * h + y) * w..][..w];
            let kv_row = |ch: usize| &kv[((img * 2 * c + ch) * h + y) * w..][..w];
            // A of S^T = K Q^T: the keys (w x c) in panels of mr keys, each column (a
            // channel) a run of one key row.
            let mut a1 = vec![0f32; PackedMatrix::packed_len(isa, w, c)];
            for ch in 0..c {
                let row = kv_row(ch);
                for (p, keys) in row.chunks(mr).enumerate() {
                    a1[(p * c + ch) * mr..][..keys.len()].copy_from_slice(keys);
                }
            }
            let a1 = PackedMatrix::from_packed_f32(isa, w, c, a1);
            // B: the queries transposed (c x w) in panels of nr queries (the last
            // panel's unused lanes may hold anything: they reach no stored column).
            b1.resize(panels * c * nr, 0.0);
            for ch in 0..c {
                for (p, qs) in q_row(ch).chunks(nr).enumerate() {
                    b1[(p * c + ch) * nr..][..qs.len()].copy_from_slice(qs);
                }
            }
            // S^T panel by panel of nr queries ([key][query] within a panel), which is
            // the B layout of O^T = V^T S^T. The last panel's unused columns stay zero.
            st.clear();
            st.resize(panels * w * nr, 0.0);
            for p in 0..panels {
                let cols = nr.min(w - p * nr);
                // SAFETY: b1's panel p is c x nr; st's panel p is w x nr (ldc nr); a1 is
                // w x c packed; all inside their buffers.
                unsafe {
                    a1.gemm_panels(
                        cols,
                        b1.as_ptr().add(p * c * nr),
                        st.as_mut_ptr().add(p * w * nr),
                        nr,
                    )
                };
                crate::vmath::softmax_columns_(
                    &mut st[p * w * nr..(p + 1) * w * nr],
                    nr,
                    scale,
                    sink_eps,
                );
            }
            // A of O^T: the values transposed (c x w) in panels of mr channels.
            let mut a2 = vec![0f32; PackedMatrix::packed_len(isa, c, w)];
            for ch in 0..c {
                let (p, r) = (ch / mr, ch % mr);
                for (l, &v) in kv_row(c + ch).iter().enumerate() {
                    a2[(p * w + l) * mr + r] = v;
                }
            }
            let a2 = PackedMatrix::from_packed_f32(isa, c, w, a2);
            // SAFETY: st holds `panels` panels of w x nr; the output rows (img, ch, y)
            // for every ch, hw apart, are this item's alone.
            unsafe { a2.gemm_panels(w, st.as_ptr(), optr.get().add(img * c * hw + y * w), hw) };
        });
    true
}
