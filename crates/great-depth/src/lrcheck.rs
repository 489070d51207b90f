//! Left-right consistency: a pixel's disparity is trusted when the right view, looked up
//! where that disparity points, gives back the same disparity.

use crate::DepthError;
use great_tensor::Tensor;

/// A tensor mirrored along its last axis (columns): `[.., W]`.
pub fn flip_horizontal(t: &Tensor) -> Tensor {
    let w = t.shape().last().copied().unwrap_or(1).max(1);
    let mut out = t.clone();
    for row in out.data_mut().chunks_exact_mut(w) {
        row.reverse();
    }
    out
}

/// The result of [`lr_check`], per left-view pixel (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct LrCheck {
    /// `|d_L(u, v) - d_R(round(u - d_L), v)|`; +inf where `u - d_L` falls outside the right
    /// image (the point is out of the right camera's view) or `d_L` is not finite.
    pub difference: Vec<f32>,
    /// `difference <= threshold`.
    pub valid: Vec<bool>,
    /// `exp(-difference / threshold)`: 1 where the views agree exactly, 1/e at the
    /// threshold, 0 out of view.
    pub confidence: Vec<f32>,
}

/// Compares the left view's disparity `[H, W]` with the right view's `[H, W]` (disparity of
/// each right pixel, positive, its match in the left image being at `u_R + d_R`).
pub fn lr_check(left: &Tensor, right: &Tensor, threshold: f32) -> Result<LrCheck, DepthError> {
    let [h, w] = *left.shape() else {
        return Err(DepthError::Shape {
            what: "left disparity",
            expected: vec![0, 0],
            found: left.shape().to_vec(),
        });
    };
    if right.shape() != [h, w] {
        return Err(DepthError::Shape {
            what: "right disparity",
            expected: vec![h, w],
            found: right.shape().to_vec(),
        });
    }
    let (l, r) = (left.data(), right.data());
    let mut difference = Vec::with_capacity(h * w);
    for v in 0..h {
        for u in 0..w {
            let d = l[v * w + u];
            let ur = (u as f32 - d).round();
            let diff = if d.is_finite() && ur >= 0.0 && (ur as usize) < w {
                (d - r[v * w + ur as usize]).abs()
            } else {
                f32::INFINITY
            };
            // A NaN right disparity is no agreement either.
            difference.push(if diff.is_nan() { f32::INFINITY } else { diff });
        }
    }
    let valid = difference.iter().map(|&x| x <= threshold).collect();
    // A zero threshold accepts exact agreement only.
    let t = threshold.max(f32::MIN_POSITIVE);
    let confidence = difference
        .iter()
        .map(|&x| if x.is_finite() { (-x / t).exp() } else { 0.0 })
        .collect();
    Ok(LrCheck {
        difference,
        valid,
        confidence,
    })
}
