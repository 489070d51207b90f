//! ConvGRU gate arithmetic on the stacked output of the z and r convolutions
//! (`[N, 2c, H, W]`, z channels first), so neither the gates nor their inputs are copied
//! out into separate tensors. The context biases cz, cr, cq of IGEV's and RAFT's `ConvGRU`
//! are optional: Selective's `SelectiveConvGRU` has none. [`selective_mix`] is the blend of
//! its two branches.

use great_kernels::vmath;
use great_tensor::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// Elements per parallel piece of the gate loops (results do not depend on it: every
/// element is computed on its own).
const PIECE: usize = 1 << 15;

fn check(op: &'static str, zr: &Tensor, others: &[&Tensor]) -> Result<(usize, usize)> {
    let (n, c2, h, w) = zr.dims4(op)?;
    if c2 % 2 != 0 {
        return Err(TensorError::ShapeMismatch {
            op,
            expected: "stacked gates [N, 2c, H, W]".into(),
            found: zr.shape().to_vec(),
        });
    }
    let c = c2 / 2;
    for t in others {
        t.expect_shape(op, &[n, c, h, w])?;
    }
    Ok((n, c * h * w))
}

/// Checks context maps `[N, c, H, W]` that hold the gates' rows `row0 .. row0 + h` (h the
/// gates' height); returns (c, H).
fn check_rows(
    op: &'static str,
    zr: &Tensor,
    row0: usize,
    ctx: &[&Tensor],
) -> Result<(usize, usize)> {
    let (n, c2, h, w) = zr.dims4(op)?;
    let c = c2 / 2;
    let mut full_h = h;
    for t in ctx {
        let (tn, tc, th, tw) = t.dims4(op)?;
        if (tn, tc, tw) != (n, c, w) || row0 + h > th {
            return Err(TensorError::ShapeMismatch {
                op,
                expected: format!("[{n}, {c}, >= {}, {w}]", row0 + h),
                found: t.shape().to_vec(),
            });
        }
        full_h = th;
    }
    Ok((c, full_h))
}

/// Calls `f(s, n, plane, inplane)` for the runs of the flat range `at .. at + len` of a
/// block of planes `hw` long that lie in one plane: `s` the run's offset from `at`, `n`
/// its length, `inplane` its first element's offset in its plane.
fn runs(hw: usize, at: usize, len: usize, mut f: impl FnMut(usize, usize, usize, usize)) {
    let mut i = at;
    while i < at + len {
        let plane = i / hw;
        let end = ((plane + 1) * hw).min(at + len);
        f(i - at, end - i, plane, i - plane * hw);
        i = end;
    }
}

/// Where an op on a band of rows finds its rows in a map `[N, c, rows, W]` that holds
/// them from its row `off` on.
#[derive(Debug, Clone, Copy)]
struct RowView {
    rows: usize,
    off: usize,
}

impl RowView {
    /// The index of image `b`'s element `inplane` of plane `plane` (of the op's rows).
    fn at(&self, b: usize, c: usize, w: usize, plane: usize, inplane: usize) -> usize {
        ((b * c + plane) * self.rows + self.off) * w + inplane
    }
}

/// A map of `t`'s rows read by an op on those rows.
fn own_rows(t: &Tensor) -> RowView {
    RowView {
        rows: t.shape()[2],
        off: 0,
    }
}

/// Checks a map `t` `[N, c, rows, W]` holding rows from `t_row0` that an op on rows
/// `row0 .. row0 + h` of the same maps reads, and where it finds them.
fn view_of(
    op: &'static str,
    t: &Tensor,
    t_row0: usize,
    (n, c, w): (usize, usize, usize),
    (row0, h): (usize, usize),
) -> Result<RowView> {
    let (tn, tc, rows, tw) = t.dims4(op)?;
    if (tn, tc, tw) != (n, c, w) || t_row0 > row0 || row0 + h > t_row0 + rows {
        return Err(TensorError::ShapeMismatch {
            op,
            expected: format!(
                "[{n}, {c}, rows {row0}..{} from row {t_row0}, {w}]",
                row0 + h
            ),
            found: t.shape().to_vec(),
        });
    }
    Ok(RowView {
        rows,
        off: row0 - t_row0,
    })
}

/// In place on `zr`: `z = sigmoid(z_pre + cz)`, `r = sigmoid(r_pre + cr)` (without `+ cz`,
/// `+ cr` when `ctx` is `None`); returns `r * h`, the hidden-state half of convq's input.
///
/// # Shapes
/// zr `[N, 2c, H, W]`, ctx = (cz, cr) and h `[N, c, H, W]` -> `[N, c, H, W]`
pub fn gru_gates(zr: &mut Tensor, ctx: Option<(&Tensor, &Tensor)>, h: &Tensor) -> Result<Tensor> {
    match ctx {
        Some((cz, cr)) => check("gru_gates", zr, &[cz, cr, h])?,
        None => check("gru_gates", zr, &[h])?,
    };
    gru_gates_rows(zr, ctx, 0, h)
}

/// [`gru_gates`] on a band of rows: `zr` and `h` are rows `row0 .. row0 + H` of maps whose
/// context biases `ctx` are given whole (`[N, c, H', W]`, H' >= row0 + H), read in place.
/// Every element is computed as in [`gru_gates`] on the whole maps (the same bits).
pub fn gru_gates_rows(
    zr: &mut Tensor,
    ctx: Option<(&Tensor, &Tensor)>,
    row0: usize,
    h: &Tensor,
) -> Result<Tensor> {
    let op = "gru_gates";
    check(op, zr, &[h])?;
    let bias = split_bias(op, zr, ctx, row0)?;
    gates(zr, bias, h, own_rows(zr))
}

/// [`gru_gates_rows`] with `h` a map that holds the gates' rows from its row `h_row0`
/// (`zr` holds rows `row0 ..`): the rows of a band's hidden state that a 3x3 zr pass
/// computed on (fewer than it read), without a copy. The same bits.
pub fn gru_gates_band(
    zr: &mut Tensor,
    ctx: Option<(&Tensor, &Tensor)>,
    row0: usize,
    (h, h_row0): (&Tensor, usize),
) -> Result<Tensor> {
    let op = "gru_gates";
    let (n, c2, rows, w) = zr.dims4(op)?;
    let view = view_of(op, h, h_row0, (n, c2 / 2, w), (row0, rows))?;
    let bias = split_bias(op, zr, ctx, row0)?;
    gates(zr, bias, h, view)
}

/// [`gru_gates`] with the context biases stacked as the gates are: `czr` = [cz, cr] on
/// channels, of `zr`'s shape (a 1x1 branch's biases computed for these rows alone, with
/// no copy out of the stacked convolution output). The same bits as [`gru_gates`] on cz
/// and cr apart: every element is `sigmoid(pre + bias)` on its own.
///
/// # Shapes
/// zr and czr `[N, 2c, H, W]`, h `[N, c, H, W]` -> `[N, c, H, W]`
pub fn gru_gates_stacked(zr: &mut Tensor, czr: &Tensor, h: &Tensor) -> Result<Tensor> {
    let op = "gru_gates";
    let (_, block) = check(op, zr, &[h])?;
    czr.expect_shape(op, zr.shape())?;
    let (c2, full_h) = (zr.shape()[1], zr.shape()[2]);
    // Image b's r plane p is its stacked plane c + p: the z planes' index, c planes on.
    let bias = GateBias {
        cz: czr.data(),
        cr: &czr.data()[block..],
        planes: c2,
        full_h,
        row0: 0,
    };
    gates(zr, Some(bias), h, own_rows(zr))
}

/// The gates' biases from whole context maps cz and cr (checked against `zr`, rows from
/// `row0`), or none.
fn split_bias<'a>(
    op: &'static str,
    zr: &Tensor,
    ctx: Option<(&'a Tensor, &'a Tensor)>,
    row0: usize,
) -> Result<Option<GateBias<'a>>> {
    let Some((cz, cr)) = ctx else {
        return Ok(None);
    };
    let (c, full_h) = check_rows(op, zr, row0, &[cz, cr])?;
    Ok(Some(GateBias {
        cz: cz.data(),
        cr: cr.data(),
        planes: c,
        full_h,
        row0,
    }))
}

/// The z and r biases of [`gates`]: per image `planes` planes of `full_h` rows, the gates'
/// rows from `row0`; image b's z plane p at plane `b * planes + p` of `cz`, its r plane at
/// the same index of `cr`.
struct GateBias<'a> {
    cz: &'a [f32],
    cr: &'a [f32],
    planes: usize,
    full_h: usize,
    row0: usize,
}

/// In place on the checked `zr`: the gates with `bias` (or none), returning `r * h`, `h`'s
/// rows read through `view` (its own rows, or a wider map's: see [`gru_gates_band`]).
fn gates(zr: &mut Tensor, bias: Option<GateBias<'_>>, h: &Tensor, view: RowView) -> Result<Tensor> {
    let (n, c2, hb, w) = zr.dims4("gru_gates")?;
    let c = c2 / 2;
    let block = c * hb * w;
    let mut rh = Tensor::for_overwrite(&[n, c, hb, w]);
    // Pieces of every image in parallel (one chunk per image would run a batch of one
    // on a single thread), run by run of one plane: h's and the context's rows lie
    // apart per plane.
    for (b, (g, rh)) in zr
        .data_mut()
        .chunks_mut(2 * block)
        .zip(rh.data_mut().chunks_mut(block))
        .enumerate()
    {
        let (z, r) = g.split_at_mut(block);
        z.par_chunks_mut(PIECE)
            .zip(r.par_chunks_mut(PIECE))
            .zip(rh.par_chunks_mut(PIECE))
            .enumerate()
            .for_each(|(p, ((z, r), rh))| {
                runs(hb * w, p * PIECE, z.len(), |s, n, plane, inplane| {
                    let (z, r, rh) = (&mut z[s..s + n], &mut r[s..s + n], &mut rh[s..s + n]);
                    let i = view.at(b, c, w, plane, inplane);
                    let hv = &h.data()[i..i + n];
                    match &bias {
                        Some(cb) => {
                            let rows = RowView {
                                rows: cb.full_h,
                                off: cb.row0,
                            };
                            let ci = rows.at(b, cb.planes, w, plane, inplane);
                            vmath::sigmoid_add_(z, Some(&cb.cz[ci..ci + n]));
                            vmath::sigmoid_add_(r, Some(&cb.cr[ci..ci + n]));
                        }
                        None => {
                            vmath::sigmoid_add_(z, None);
                            vmath::sigmoid_add_(r, None);
                        }
                    }
                    for k in 0..n {
                        rh[k] = r[k] * hv[k];
                    }
                });
            });
    }
    Ok(rh)
}

/// ConvGRU output, written over the convq output: `q = tanh(q + cq)` (`tanh(q)` without
/// context), then `q = (1 - z) * h + z * q` (evaluated in that order, as the reference
/// does), z the first half of `zr`. `q` becomes the new hidden state (no copy of `h`).
pub fn gru_combine(q: &mut Tensor, zr: &Tensor, h: &Tensor, cq: Option<&Tensor>) -> Result<()> {
    match cq {
        Some(cq) => check("gru_combine", zr, &[h, &*q, cq])?,
        None => check("gru_combine", zr, &[h, &*q])?,
    };
    gru_combine_rows(q, zr, h, cq, 0)
}

/// [`gru_combine`] on a band of rows `row0 ..` of maps whose context bias `cq` is given
/// whole, read in place (as [`gru_gates_rows`]; the same bits as on the whole maps).
pub fn gru_combine_rows(
    q: &mut Tensor,
    zr: &Tensor,
    h: &Tensor,
    cq: Option<&Tensor>,
    row0: usize,
) -> Result<()> {
    let rows = (row0, row0 + q.dims4("gru_combine")?.2);
    gru_combine_band(q, row0, rows, (zr, row0), (h, row0), cq)
}

/// [`gru_combine_rows`] on q's rows `rows` (map rows; q holds rows `row0 ..`) with `zr`
/// and `h` maps that hold them from their rows `zr.1` and `h.1` (a band's zr pass and
/// hidden state cover more rows than its q pass; or, for q's first rows, the rows the
/// band above's pass kept), read in place; `cq` whole. The same bits.
pub fn gru_combine_band(
    q: &mut Tensor,
    row0: usize,
    rows: (usize, usize),
    (zr, zr_row0): (&Tensor, usize),
    (h, h_row0): (&Tensor, usize),
    cq: Option<&Tensor>,
) -> Result<()> {
    let op = "gru_combine";
    let (n, c, qh, w) = q.dims4(op)?;
    let (a, b) = rows;
    if a < row0 || b > row0 + qh || a > b {
        return Err(TensorError::ShapeMismatch {
            op,
            expected: format!("rows {a}..{b} inside {row0}..{}", row0 + qh),
            found: q.shape().to_vec(),
        });
    }
    let zv = view_of(op, zr, zr_row0, (n, 2 * c, w), (a, b - a))?;
    let hv = view_of(op, h, h_row0, (n, c, w), (a, b - a))?;
    let cv = match cq {
        Some(cq) => Some(view_of(op, cq, 0, (n, c, w), (a, b - a))?),
        None => None,
    };
    let (len, skip) = ((b - a) * w, (a - row0) * w);
    if len == 0 {
        return Ok(());
    }
    q.data_mut()
        .par_chunks_mut(qh * w)
        .enumerate()
        .for_each(|(plane, qp)| {
            let (img, p) = (plane / c, plane % c);
            let q = &mut qp[skip..skip + len];
            let zi = zv.at(img, 2 * c, w, p, 0);
            let hi = hv.at(img, c, w, p, 0);
            let (z, hh) = (&zr.data()[zi..zi + len], &h.data()[hi..hi + len]);
            let cq = match (cq, cv) {
                (Some(t), Some(v)) => {
                    let i = v.at(img, c, w, p, 0);
                    Some(&t.data()[i..i + len])
                }
                _ => None,
            };
            // tanh in pieces that stay in L1 between the two loops.
            let mut qq = [0f32; 512];
            for s in (0..len).step_by(qq.len()) {
                let e = (s + qq.len()).min(len);
                let qq = &mut qq[..e - s];
                vmath::tanh_add(qq, &q[s..e], cq.map(|c| &c[s..e]));
                let (out, hh, z) = (&mut q[s..e], &hh[s..e], &z[s..e]);
                for i in 0..qq.len() {
                    out[i] = (1.0 - z[i]) * hh[i] + z[i] * qq[i];
                }
            }
        });
    Ok(())
}

/// [`selective_mix`] into `large` (rows `row0 ..` of the maps): `small * attn + large *
/// (1 - attn)`, `small` a map that holds those rows from its row `small.1` (a band's 1x1
/// branch, computed on all the rows the 3x3 branch read), `attn` `[N, 1, H, W]` whole.
/// The same bits as [`selective_mix`].
pub fn selective_mix_band(
    (small, small_row0): (&Tensor, usize),
    large: &mut Tensor,
    row0: usize,
    attn: &Tensor,
) -> Result<()> {
    let op = "selective_mix";
    let (n, c, lh, w) = large.dims4(op)?;
    let sv = view_of(op, small, small_row0, (n, c, w), (row0, lh))?;
    let av = view_of(op, attn, 0, (n, 1, w), (row0, lh))?;
    let hw = lh * w;
    if hw == 0 {
        return Ok(());
    }
    large
        .data_mut()
        .par_chunks_mut(hw)
        .enumerate()
        .for_each(|(plane, l)| {
            let (b, p) = (plane / c.max(1), plane % c.max(1));
            let si = sv.at(b, c, w, p, 0);
            let ai = av.at(b, 1, w, 0, 0);
            let (s, a) = (&small.data()[si..si + hw], &attn.data()[ai..ai + hw]);
            for i in 0..hw {
                l[i] = blend(s[i], l[i], a[i]);
            }
        });
    Ok(())
}

/// One pixel's blend of the two branches, `small * attn + large * (1 - attn)`.
#[inline(always)]
fn blend(small: f32, large: f32, attn: f32) -> f32 {
    small * attn + large * (1.0 - attn)
}

/// `SelectiveGRU`'s blend, in place on `small`: `small * attn + large * (1 - attn)`, with
/// one attention value per pixel shared by all channels.
///
/// # Shapes
/// small, large `[N, C, H, W]`, attn `[N, 1, H, W]`
pub fn selective_mix(small: &mut Tensor, large: &Tensor, attn: &Tensor) -> Result<()> {
    let (n, c, h, w) = small.dims4("selective_mix")?;
    large.expect_shape("selective_mix", &[n, c, h, w])?;
    attn.expect_shape("selective_mix", &[n, 1, h, w])?;
    let hw = h * w;
    if hw == 0 {
        return Ok(());
    }
    small
        .data_mut()
        .par_chunks_mut(hw)
        .zip(large.data().par_chunks(hw))
        .enumerate()
        .for_each(|(plane, (s, l))| {
            let a = &attn.data()[(plane / c.max(1)) * hw..][..hw];
            for i in 0..hw {
                s[i] = blend(s[i], l[i], a[i]);
            }
        });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(shape: &[usize], seed: usize) -> Tensor {
        Tensor::from_fn(shape, |i| {
            ((i * 7919 + seed * 104_729) % 2003) as f32 / 1000.0 - 1.0
        })
    }

    fn rows(t: &Tensor, r0: usize, n: usize) -> Tensor {
        great_tensor::ops::narrow(t, 2, r0, n).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.data().iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn gates_and_combine_on_a_band_of_rows_are_the_whole_maps_rows() {
        // Planes of 11 x 13 = 143 elements: the parallel pieces cross plane boundaries.
        let (n, c, h, w) = (2, 3, 11, 13);
        let zr = map(&[n, 2 * c, h, w], 1);
        let (cz, cr, cq) = (
            map(&[n, c, h, w], 2),
            map(&[n, c, h, w], 3),
            map(&[n, c, h, w], 4),
        );
        let hid = map(&[n, c, h, w], 5);
        let qpre = map(&[n, c, h, w], 6);
        let mut zr_whole = zr.clone();
        let rh_whole = gru_gates(&mut zr_whole, Some((&cz, &cr)), &hid).unwrap();
        let mut q_whole = qpre.clone();
        gru_combine(&mut q_whole, &zr_whole, &hid, Some(&cq)).unwrap();
        for (r0, len) in [(0, 11), (3, 5), (6, 5), (10, 1)] {
            let mut zr_band = rows(&zr, r0, len);
            let h_band = rows(&hid, r0, len);
            let rh = gru_gates_rows(&mut zr_band, Some((&cz, &cr)), r0, &h_band).unwrap();
            assert!(
                bits(&rh) == bits(&rows(&rh_whole, r0, len)),
                "r * h at {r0}"
            );
            assert!(
                bits(&zr_band) == bits(&rows(&zr_whole, r0, len)),
                "gates at {r0}"
            );
            let mut q = rows(&qpre, r0, len);
            gru_combine_rows(&mut q, &zr_band, &h_band, Some(&cq), r0).unwrap();
            assert!(bits(&q) == bits(&rows(&q_whole, r0, len)), "new h at {r0}");
        }
        // Context maps without the band's rows are refused.
        let mut zr_band = rows(&zr, 8, 3);
        let h_band = rows(&hid, 8, 3);
        assert!(gru_gates_rows(&mut zr_band, Some((&cz, &cr)), 9, &h_band).is_err());
    }

    /// The band forms read h, zr and the 1x1 branch from maps of more rows, at an
    /// offset, and give the whole maps' bits; maps without the rows are refused.
    #[test]
    fn band_forms_read_wider_maps_in_place() {
        let (n, c, h, w) = (2, 3, 23, 13);
        let zr = map(&[n, 2 * c, h, w], 11);
        let (cz, cr, cq) = (
            map(&[n, c, h, w], 12),
            map(&[n, c, h, w], 13),
            map(&[n, c, h, w], 14),
        );
        let hid = map(&[n, c, h, w], 15);
        let qpre = map(&[n, c, h, w], 16);
        let (small, attn) = (map(&[n, c, h, w], 17), map(&[n, 1, h, w], 18));
        let mut zr_whole = zr.clone();
        let rh_whole = gru_gates(&mut zr_whole, Some((&cz, &cr)), &hid).unwrap();
        let mut q_whole = qpre.clone();
        gru_combine(&mut q_whole, &zr_whole, &hid, Some(&cq)).unwrap();
        let mut mixed = small.clone();
        selective_mix(&mut mixed, &q_whole, &attn).unwrap();
        // zr on rows 6..17 from h's rows 4..20; q on 9..15.
        let (h0, z0, q0) = (4, 6, 9);
        let h_band = rows(&hid, h0, 16);
        let mut zr_band = rows(&zr, z0, 11);
        let rh = gru_gates_band(&mut zr_band, Some((&cz, &cr)), z0, (&h_band, h0)).unwrap();
        assert!(bits(&rh) == bits(&rows(&rh_whole, z0, 11)), "r * h");
        assert!(bits(&zr_band) == bits(&rows(&zr_whole, z0, 11)), "gates");
        let mut q = rows(&qpre, q0, 6);
        // In two calls, as a band whose first rows' z the band above kept.
        let (zr_top, zr_rest) = (rows(&zr_band, 3, 2), rows(&zr_band, 5, 6));
        gru_combine_band(&mut q, q0, (9, 11), (&zr_top, 9), (&h_band, h0), Some(&cq)).unwrap();
        gru_combine_band(
            &mut q,
            q0,
            (11, 15),
            (&zr_rest, 11),
            (&h_band, h0),
            Some(&cq),
        )
        .unwrap();
        assert!(bits(&q) == bits(&rows(&q_whole, q0, 6)), "new h");
        let small_band = rows(&small, z0, 11);
        selective_mix_band((&small_band, z0), &mut q, q0, &attn).unwrap();
        assert!(bits(&q) == bits(&rows(&mixed, q0, 6)), "blend");
        // Without the rows: refused.
        let mut zr_low = rows(&zr, 2, 11);
        assert!(gru_gates_band(&mut zr_low, None, 2, (&h_band, h0)).is_err());
        let mut q_low = rows(&qpre, 5, 6);
        assert!(
            gru_combine_band(&mut q_low, 5, (5, 11), (&zr_band, z0), (&h_band, h0), None).is_err()
        );
        assert!(selective_mix_band((&small_band, z0), &mut q_low, 5, &attn).is_err());
    }

    #[test]
    fn stacked_biases_give_the_split_biases_bits() {
        // A plane of 40000 elements: more than one parallel piece per plane.
        let (n, c, h, w) = (2, 3, 200, 200);
        let zr = map(&[n, 2 * c, h, w], 7);
        let czr = map(&[n, 2 * c, h, w], 8);
        let hid = map(&[n, c, h, w], 9);
        let cz = great_tensor::ops::narrow(&czr, 1, 0, c).unwrap();
        let cr = great_tensor::ops::narrow(&czr, 1, c, c).unwrap();
        let mut split = zr.clone();
        let rh_split = gru_gates(&mut split, Some((&cz, &cr)), &hid).unwrap();
        let mut stacked = zr.clone();
        let rh_stacked = gru_gates_stacked(&mut stacked, &czr, &hid).unwrap();
        assert!(bits(&rh_split) == bits(&rh_stacked), "r * h");
        assert!(bits(&split) == bits(&stacked), "gates");
        // Biases of another shape are refused.
        let short = map(&[n, 2 * c, h - 1, w], 8);
        assert!(gru_gates_stacked(&mut zr.clone(), &short, &hid).is_err());
    }
}
