//! An 8-bit colour preview of a disparity map, for looking at results, not for evaluation.

use crate::atomic::write_atomic;
use crate::write::encode_rgb8_png;
use crate::{map_dims, IoError};
use great_tensor::Tensor;
use std::path::Path;

/// The colour of `t` in [0, 1] on a cubehelix ramp (D. A. Green's formula, 2011): a helix
/// around the gray diagonal of the RGB cube whose perceived brightness rises monotonically
/// from black to white, so near (large disparity) always reads brighter than far, also in
/// grayscale print. Parameters: start 0.5, -1.5 rotations, hue 1.2, gamma 1.
pub fn cubehelix(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) as f64;
    let (start, rotations, hue) = (0.5f64, -1.5f64, 1.2f64);
    let phi = 2.0 * std::f64::consts::PI * (start / 3.0 + rotations * t);
    let amp = hue * t * (1.0 - t) / 2.0;
    let (s, c) = phi.sin_cos();
    let r = t + amp * (-0.14861 * c + 1.78277 * s);
    let g = t + amp * (-0.29227 * c - 0.90649 * s);
    let b = t + amp * (1.97294 * c);
    let q = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [q(r), q(g), q(b)]
}

/// Writes a colour-mapped 8-bit RGB PNG preview of a disparity map, atomically.
///
/// `range` maps `lo..hi` onto the ramp; `None` uses the smallest and largest finite
/// positive values. Non-finite and non-positive values (invalid disparities) are black.
pub fn write_colormap_png(
    path: impl AsRef<Path>,
    disp: &Tensor,
    range: Option<(f32, f32)>,
) -> Result<(), IoError> {
    let path = path.as_ref();
    let (h, w) = map_dims(path, disp)?;
    let valid = |d: f32| d.is_finite() && d > 0.0;
    let (lo, hi) = range.unwrap_or_else(|| {
        disp.data()
            .iter()
            .copied()
            .filter(|&d| valid(d))
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), d| {
                (lo.min(d), hi.max(d))
            })
    });
    // A constant map (or none valid) has no spread; show it mid-ramp rather than divide by 0.
    let span = hi - lo;
    let rgb: Vec<u8> = disp
        .data()
        .iter()
        .flat_map(|&d| {
            if !valid(d) {
                [0, 0, 0]
            } else if !(span.is_finite() && span > 0.0) {
                cubehelix(0.5)
            } else {
                cubehelix((d - lo) / span)
            }
        })
        .collect();
    let bytes = encode_rgb8_png(h, w, &rgb).map_err(|msg| IoError::Encode {
        path: path.to_path_buf(),
        format: "PNG",
        msg,
    })?;
    write_atomic(path, &bytes)
}
