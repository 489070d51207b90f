//! The sine positional embedding of GMFlow / UniMatch (`PositionalEmbeddingCosine2D`,
//! normalize=True): temperature 10000, scale 2*pi, eps 1e-6, output cat(pos_y, pos_x).

use crate::{Result, Tensor, TensorError};

/// Embedding of shape [1, channels, h, w] (channels = 2 * num_pos_feats, even).
/// Computed in f32 like the reference, which builds it in float32 whatever the model dtype.
pub fn sine_position_embedding(channels: usize, h: usize, w: usize) -> Result<Tensor> {
    if channels == 0 || channels % 2 == 1 {
        return Err(TensorError::Invalid {
            op: "sine_position_embedding",
            msg: format!("channels must be even and positive, found {channels}"),
        });
    }
    let npf = channels / 2;
    let scale = (2.0 * std::f64::consts::PI) as f32;
    let eps = 1e-6f32;
    let dim_t: Vec<f32> = (0..npf)
        .map(|i| 10000f32.powf(2.0 * (i / 2) as f32 / npf as f32))
        .collect();
    let embed = |idx: usize, n: usize| (idx as f32 + 1.0) / (n as f32 + eps) * scale;
    let mut out = Tensor::zeros(&[1, channels, h, w]);
    let d = out.data_mut();
    for (i, &t) in dim_t.iter().enumerate() {
        let f = |v: f32| {
            if i % 2 == 0 {
                (v / t).sin()
            } else {
                (v / t).cos()
            }
        };
        for y in 0..h {
            let vy = f(embed(y, h));
            for x in 0..w {
                d[(i * h + y) * w + x] = vy;
                d[((npf + i) * h + y) * w + x] = f(embed(x, w));
            }
        }
    }
    Ok(out)
}
