//! BatchNorm (eval mode) folded into the convolution before it, once, at load time.

use great_tensor::Tensor;

use crate::WeightError;

/// Folds BatchNorm into a conv weight `[O, ...]` (output channel on axis 0):
/// `w' = w * s`, `b' = (b - mean) * s + beta` with `s = gamma / sqrt(var + eps)` per output
/// channel. `s` and `b'` are computed in f64 and rounded once.
pub fn fold_batchnorm(
    conv_w: &Tensor,
    conv_b: Option<&[f32]>,
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f32,
) -> Result<(Tensor, Vec<f32>), WeightError> {
    fold(conv_w, 0, conv_b, gamma, beta, mean, var, eps)
}

/// [`fold_batchnorm`] for ConvTranspose weights `[C_in, O, ...]` (output channel on axis 1,
/// groups = 1).
pub fn fold_batchnorm_transposed(
    conv_w: &Tensor,
    conv_b: Option<&[f32]>,
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f32,
) -> Result<(Tensor, Vec<f32>), WeightError> {
    fold(conv_w, 1, conv_b, gamma, beta, mean, var, eps)
}

#[allow(clippy::too_many_arguments)]
fn fold(
    conv_w: &Tensor,
    axis: usize,
    conv_b: Option<&[f32]>,
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f32,
) -> Result<(Tensor, Vec<f32>), WeightError> {
    let shape = conv_w.shape();
    let Some(&o) = shape.get(axis) else {
        return Err(WeightError::FoldRank {
            shape: shape.to_vec(),
            axis,
        });
    };
    let check = |what: &'static str, n: usize| {
        if n == o {
            Ok(())
        } else {
            Err(WeightError::FoldShape {
                what,
                expected: o,
                found: n,
            })
        }
    };
    check("gamma", gamma.len())?;
    check("beta", beta.len())?;
    check("running_mean", mean.len())?;
    check("running_var", var.len())?;
    if let Some(b) = conv_b {
        check("conv bias", b.len())?;
    }
    // eps as written in the model (1e-5), not its f32 neighbour: the shortest decimal
    // that round-trips through f32 is what the Python source said.
    let eps64: f64 = eps.to_string().parse().unwrap_or(f64::from(eps));
    let scale: Vec<f64> = (0..o)
        .map(|c| f64::from(gamma[c]) / (f64::from(var[c]) + eps64).sqrt())
        .collect();
    let bias: Vec<f32> = (0..o)
        .map(|c| {
            let b = conv_b.map_or(0.0, |b| f64::from(b[c]));
            ((b - f64::from(mean[c])) * scale[c] + f64::from(beta[c])) as f32
        })
        .collect();
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    let mut w = conv_w.clone();
    let data = w.data_mut();
    for a in 0..outer {
        for (c, s) in scale.iter().enumerate() {
            let start = (a * o + c) * inner;
            for v in &mut data[start..start + inner] {
                *v = (f64::from(*v) * s) as f32;
            }
        }
    }
    Ok((w, bias))
}
