//! From 1/4 resolution to full: IGEV's and Selective's context upsampling (`spx_2_gru`,
//! `spx_gru`, `context_upsample`) and RAFT's convex upsampling (`upsample_flow`).

use crate::layers::{Conv2x, ConvTranspose, Norm};
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

/// `context_upsample`: each full-resolution pixel is a convex combination (weights `[N,
/// 9, 4h, 4w]`) of the 3x3 neighbourhood of its 1/4-resolution parent.
///
/// # Shapes
/// disp_low `[N, 1, h, w]`, weights `[N, 9, 4h, 4w]` -> `[N, 1, 4h, 4w]`
pub fn context_upsample(disp_low: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let (n, _, h, w) = disp_low.dims4("context_upsample")?;
    let unf = ops::unfold(disp_low, 3, 1, 1)?.reshape(&[n, 9, h, w])?;
    let up = ops::interpolate_nearest(&unf, 4 * h, 4 * w)?;
    let prod = ops::mul(&up, weights)?;
    Ok(ops::sum_axis(&prod, 1)?)
}

/// The test-mode `upsample_disp` of GREAT-IGEV and GREAT-Selective: `spx_2_gru` (a `Conv2x`
/// with BatchNorm) joins the mask features with the left image's 1/2 stem, `spx_gru` (a
/// transposed conv) predicts 9 weights per full-resolution pixel, softmax over them, then
/// [`context_upsample`] of 4 * disp.
pub struct ContextUpsampler {
    spx_2_gru: Conv2x,
    spx_gru: ConvTranspose,
}

impl ContextUpsampler {
    /// From the model root (keys `spx_2_gru.*`, `spx_gru.0.*`).
    pub fn load(root: &WeightPath<'_>) -> Result<Self> {
        Ok(Self {
            spx_2_gru: Conv2x::load(&root.pp("spx_2_gru"), 32, 32, Norm::Batch)?,
            spx_gru: ConvTranspose::load(&root.pp("spx_gru").pp(0), 64, 9, false, true)?,
        })
    }

    /// # Shapes
    /// disp `[1, 1, h, w]`, mask_feat_4 `[1, 32, h, w]`, stem_2x `[1, 32, 2h, 2w]` ->
    /// `[1, 1, 4h, 4w]`
    pub fn forward(&self, disp: &Tensor, mask_feat_4: &Tensor, stem_2x: &Tensor) -> Result<Tensor> {
        let xspx = self.spx_2_gru.forward(mask_feat_4, stem_2x)?;
        let spx = ops::softmax(&self.spx_gru.forward(&xspx)?, 1)?;
        let d4 = ops::mul_scalar(disp, 4.0);
        context_upsample(&d4, &spx)
    }
}

/// RAFT's `upsample_flow`: each `factor x factor` block of output pixels is a convex
/// combination of the 3x3 neighbourhood of its low-resolution parent, with weights
/// `softmax_k(mask[k, i, j])` (mask channel `k * factor^2 + i * factor + j`), applied to
/// `factor * flow`.
///
/// # Shapes
/// flow `[N, D, h, w]`, mask `[N, 9 * factor^2, h, w]` -> `[N, D, factor*h, factor*w]`
pub fn convex_upsample(flow: &Tensor, mask: &Tensor, factor: usize) -> Result<Tensor> {
    let (n, d, h, w) = flow.dims4("convex_upsample")?;
    let ff = factor * factor;
    mask.expect_shape("convex_upsample", &[n, 9 * ff, h, w])?;
    if factor == 0 {
        return Err(ModelError::Input("convex_upsample: factor 0".into()));
    }
    let hw = h * w;
    // softmax over the 9 taps, per (i, j, pixel): [N, 9, ff, hw] along axis 1.
    let m = ops::softmax(&mask.clone().reshape(&[n, 9, ff, hw])?, 1)?;
    let scaled = ops::mul_scalar(flow, factor as f32);
    let unf = ops::unfold(&scaled, 3, 1, 1)?.reshape(&[n, d, 9, hw])?;
    let (oh, ow) = (factor * h, factor * w);
    let mut out = Tensor::zeros(&[n, d, oh, ow]);
    let (md, ud) = (m.data(), unf.data());
    let o = out.data_mut();
    for b in 0..n {
        for c in 0..d {
            for ij in 0..ff {
                let (i, j) = (ij / factor, ij % factor);
                for p in 0..hw {
                    let (y, x) = (p / w, p % w);
                    // sum over k in order, as torch.sum(mask * up_flow, dim=2)
                    let mut s = 0f32;
                    for k in 0..9 {
                        s += md[((b * 9 + k) * ff + ij) * hw + p]
                            * ud[((b * d + c) * 9 + k) * hw + p];
                    }
                    o[((b * d + c) * oh + y * factor + i) * ow + x * factor + j] = s;
                }
            }
        }
    }
    Ok(out)
}
