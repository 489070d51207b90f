//! ConvGRU gate arithmetic on the stacked output of the z and r convolutions
//! (`[N, 2c, H, W]`, z channels first), so neither the gates nor their inputs are copied
//! out into separate tensors.

use great_tensor::{ops::sigmoid_f, Result, Tensor, TensorError};
use rayon::prelude::*;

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

/// In place on `zr`: `z = sigmoid(z_pre + cz)`, `r = sigmoid(r_pre + cr)`; returns `r * h`,
/// the hidden-state half of convq's input.
///
/// # Shapes
/// zr `[N, 2c, H, W]`, cz, cr, h `[N, c, H, W]` -> `[N, c, H, W]`
pub fn gru_gates(zr: &mut Tensor, cz: &Tensor, cr: &Tensor, h: &Tensor) -> Result<Tensor> {
    let (_, block) = check("gru_gates", zr, &[cz, cr, h])?;
    let mut rh = Tensor::zeros(h.shape());
    zr.data_mut()
        .par_chunks_mut(2 * block)
        .zip(rh.data_mut().par_chunks_mut(block))
        .enumerate()
        .for_each(|(b, (g, rh))| {
            let (z, r) = g.split_at_mut(block);
            let span = b * block..(b + 1) * block;
            for (z, c) in z.iter_mut().zip(&cz.data()[span.clone()]) {
                *z = sigmoid_f(*z + c);
            }
            let (cr, h) = (&cr.data()[span.clone()], &h.data()[span]);
            for i in 0..block {
                r[i] = sigmoid_f(r[i] + cr[i]);
                rh[i] = r[i] * h[i];
            }
        });
    Ok(rh)
}

/// ConvGRU output in place: `q = tanh(q_pre + cq)`, `h = (1 - z) * h + z * q`
/// (evaluated in that order, as the reference does), z the first half of `zr`.
pub fn gru_combine(h: &mut Tensor, zr: &Tensor, q_pre: &Tensor, cq: &Tensor) -> Result<()> {
    let (_, block) = check("gru_combine", zr, &[h, q_pre, cq])?;
    h.data_mut()
        .par_chunks_mut(block)
        .zip(zr.data().par_chunks(2 * block))
        .enumerate()
        .for_each(|(b, (h, g))| {
            let z = &g[..block];
            let span = b * block..(b + 1) * block;
            let (q, c) = (&q_pre.data()[span.clone()], &cq.data()[span]);
            for i in 0..block {
                let qq = (q[i] + c[i]).tanh();
                h[i] = (1.0 - z[i]) * h[i] + z[i] * qq;
            }
        });
    Ok(())
}
