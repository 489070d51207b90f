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

/// The colour of pixels without a finite value: magenta, which the cubehelix ramp never
/// reaches (its saturated middle stays far from (255, 0, 255)), so it cannot be mistaken
/// for a disparity.
pub const INVALID_RGB: [u8; 3] = [255, 0, 255];

/// The value range a preview maps onto the ramp when none is given: the smallest and
/// largest finite values present, so a map that is mostly negative (synth-v1 weights) or
/// far from the usual 0..192 is still shown in full. `None` when no value is finite.
pub fn finite_range(disp: &Tensor) -> Option<(f32, f32)> {
    let (lo, hi) = disp
        .data()
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), d| {
            (lo.min(d), hi.max(d))
        });
    (lo <= hi).then_some((lo, hi))
}

/// Encodes a colour-mapped 8-bit RGB PNG preview of a disparity map (`path` names the file
/// in errors). `range` maps `lo..hi` onto the ramp (values outside are clamped); `None`
/// uses [`finite_range`]. Non-finite values are drawn in [`INVALID_RGB`].
pub fn encode_preview_png(
    path: &Path,
    disp: &Tensor,
    range: Option<(f32, f32)>,
) -> Result<Vec<u8>, IoError> {
    let (h, w) = map_dims(path, disp)?;
    let (lo, hi) = range.or_else(|| finite_range(disp)).unwrap_or((0.0, 0.0));
    // A constant map has no spread; show it mid-ramp rather than divide by 0.
    let span = hi - lo;
    let rgb: Vec<u8> = disp
        .data()
        .iter()
        .flat_map(|&d| {
            if !d.is_finite() {
                INVALID_RGB
            } else if !(span.is_finite() && span > 0.0) {
                cubehelix(0.5)
            } else {
                cubehelix((d - lo) / span)
            }
        })
        .collect();
    encode_rgb8_png(h, w, &rgb).map_err(|msg| IoError::Encode {
        path: path.to_path_buf(),
        format: "PNG",
        msg,
    })
}

/// Writes the preview of [`encode_preview_png`], atomically.
pub fn write_colormap_png(
    path: impl AsRef<Path>,
    disp: &Tensor,
    range: Option<(f32, f32)>,
) -> Result<(), IoError> {
    let path = path.as_ref();
    write_atomic(path, &encode_preview_png(path, disp, range)?)
}
