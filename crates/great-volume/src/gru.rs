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

/// In place on `zr`: `z = sigmoid(z_pre + cz)`, `r = sigmoid(r_pre + cr)` (without `+ cz`,
/// `+ cr` when `ctx` is `None`); returns `r * h`, the hidden-state half of convq's input.
///
/// # Shapes
/// zr `[N, 2c, H, W]`, ctx = (cz, cr) and h `[N, c, H, W]` -> `[N, c, H, W]`
pub fn gru_gates(zr: &mut Tensor, ctx: Option<(&Tensor, &Tensor)>, h: &Tensor) -> Result<Tensor> {
    let (_, block) = match ctx {
        Some((cz, cr)) => check("gru_gates", zr, &[cz, cr, h])?,
        None => check("gru_gates", zr, &[h])?,
    };
    let mut rh = Tensor::for_overwrite(h.shape());
    // Pieces of every image in parallel (one chunk per image would run a batch of one
    // on a single thread).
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
                let at = b * block + p * PIECE;
                let span = at..at + z.len();
                let h = &h.data()[span.clone()];
                let (cz, cr) = match ctx {
                    Some((cz, cr)) => (Some(&cz.data()[span.clone()]), Some(&cr.data()[span])),
                    None => (None, None),
                };
                vmath::sigmoid_add_(z, cz);
                vmath::sigmoid_add_(r, cr);
                for i in 0..rh.len() {
                    rh[i] = r[i] * h[i];
                }
            });
    }
    Ok(rh)
}

/// ConvGRU output, written over the convq output: `q = tanh(q + cq)` (`tanh(q)` without
/// context), then `q = (1 - z) * h + z * q` (evaluated in that order, as the reference
/// does), z the first half of `zr`. `q` becomes the new hidden state (no copy of `h`).
pub fn gru_combine(q: &mut Tensor, zr: &Tensor, h: &Tensor, cq: Option<&Tensor>) -> Result<()> {
    let (_, block) = match cq {
        Some(cq) => check("gru_combine", zr, &[h, &*q, cq])?,
        None => check("gru_combine", zr, &[h, &*q])?,
    };
    for (b, (q, g)) in q
        .data_mut()
        .chunks_mut(block)
        .zip(zr.data().chunks(2 * block))
        .enumerate()
    {
        let z = &g[..block];
        q.par_chunks_mut(PIECE)
            .zip(z.par_chunks(PIECE))
            .enumerate()
            .for_each(|(p, (q, z))| {
                let at = b * block + p * PIECE;
                let span = at..at + q.len();
                let h = &h.data()[span.clone()];
                let c = cq.map(|cq| &cq.data()[span]);
                // tanh in pieces that stay in L1 between the two loops.
                let mut qq = [0f32; 512];
                for s in (0..q.len()).step_by(qq.len()) {
                    let e = (s + qq.len()).min(q.len());
                    let qq = &mut qq[..e - s];
                    vmath::tanh_add(qq, &q[s..e], c.map(|c| &c[s..e]));
                    let (out, h, z) = (&mut q[s..e], &h[s..e], &z[s..e]);
                    for i in 0..qq.len() {
                        out[i] = (1.0 - z[i]) * h[i] + z[i] * qq[i];
                    }
                }
            });
    }
    Ok(())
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
                s[i] = s[i] * a[i] + l[i] * (1.0 - a[i]);
            }
        });
    Ok(())
}
