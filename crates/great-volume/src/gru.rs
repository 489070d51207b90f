use great_tensor::{ops::sigmoid_f, Result, Tensor, TensorError};
use rayon::prelude::*;

fn same(op: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.shape() != b.shape() {
        return Err(TensorError::ShapeMismatch {
            op,
            expected: format!("{:?}", a.shape()),
            found: b.shape().to_vec(),
        });
    }
    Ok(())
}

/// ConvGRU gates in place: `z = sigmoid(z_pre + cz)`, `r = sigmoid(r_pre + cr)`.
/// `cz`/`cr` are the context biases (`context_zqr_convs` split in three).
pub fn gru_gates(z: &mut Tensor, cz: &Tensor, r: &mut Tensor, cr: &Tensor) -> Result<()> {
    same("gru_gates", z, cz)?;
    same("gru_gates", r, cr)?;
    for (g, c) in [(z, cz), (r, cr)] {
        g.data_mut()
            .par_chunks_mut(4096)
            .zip(c.data().par_chunks(4096))
            .for_each(|(g, c)| {
                g.iter_mut()
                    .zip(c)
                    .for_each(|(g, c)| *g = sigmoid_f(*g + c))
            });
    }
    Ok(())
}

/// ConvGRU output in place: `q = tanh(q_pre + cq)`, `h = (1 - z) * h + z * q`
/// (evaluated in that order, as the reference does).
pub fn gru_combine(h: &mut Tensor, z: &Tensor, q_pre: &Tensor, cq: &Tensor) -> Result<()> {
    same("gru_combine", h, z)?;
    same("gru_combine", h, q_pre)?;
    same("gru_combine", h, cq)?;
    h.data_mut()
        .par_chunks_mut(4096)
        .zip(z.data().par_chunks(4096))
        .zip(
            q_pre
                .data()
                .par_chunks(4096)
                .zip(cq.data().par_chunks(4096)),
        )
        .for_each(|((h, z), (q, c))| {
            for i in 0..h.len() {
                let qq = (q[i] + c[i]).tanh();
                h[i] = (1.0 - z[i]) * h[i] + z[i] * qq;
            }
        });
    Ok(())
}
