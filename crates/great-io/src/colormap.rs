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

/// The colour maps a preview can use. Turbo and magma are given by anchor colours taken
/// every tenth (turbo) or eighth (magma) of the way along the published maps and joined
/// linearly in RGB: close to the originals, not their exact 256-entry tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorMap {
    /// Google's turbo: dark blue, cyan, green, yellow, red (the default).
    Turbo,
    /// The classic jet: blue, cyan, yellow, red (piecewise linear).
    Jet,
    /// matplotlib's magma: black, purple, orange, pale yellow (perceptually ordered).
    Magma,
    /// Black to white.
    Gray,
    /// Cubehelix (D. A. Green): black to white with brightness rising monotonically.
    Cubehelix,
}

const TURBO: [[u8; 3]; 11] = [
    [48, 18, 59],
    [69, 91, 205],
    [62, 156, 254],
    [24, 214, 203],
    [70, 247, 131],
    [164, 252, 60],
    [225, 221, 55],
    [254, 163, 49],
    [239, 90, 17],
    [194, 36, 3],
    [122, 4, 3],
];

const MAGMA: [[u8; 3]; 9] = [
    [0, 0, 4],
    [28, 16, 68],
    [79, 18, 123],
    [129, 37, 129],
    [181, 54, 122],
    [229, 80, 100],
    [251, 135, 97],
    [254, 194, 135],
    [252, 253, 191],
];

fn anchors(table: &[[u8; 3]], t: f32) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0) * (table.len() - 1) as f32;
    let i = (x.floor() as usize).min(table.len() - 2);
    let f = x - i as f32;
    let (a, b) = (table[i], table[i + 1]);
    std::array::from_fn(|k| (a[k] as f32 + f * (b[k] as f32 - a[k] as f32)).round() as u8)
}

impl ColorMap {
    pub const NAMES: [&'static str; 5] = ["turbo", "jet", "magma", "gray", "cubehelix"];

    pub fn from_name(name: &str) -> Option<Self> {
        match name.to_ascii_lowercase().as_str() {
            "turbo" => Some(ColorMap::Turbo),
            "jet" => Some(ColorMap::Jet),
            "magma" => Some(ColorMap::Magma),
            "gray" | "grey" => Some(ColorMap::Gray),
            "cubehelix" => Some(ColorMap::Cubehelix),
            _ => None,
        }
    }

    /// The colour of `t` in [0, 1] (clamped).
    pub fn color(self, t: f32) -> [u8; 3] {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        match self {
            ColorMap::Turbo => anchors(&TURBO, t),
            ColorMap::Magma => anchors(&MAGMA, t),
            ColorMap::Jet => {
                let c =
                    |x: f32| ((1.5 - (4.0 * t - x).abs()).clamp(0.0, 1.0) * 255.0).round() as u8;
                [c(3.0), c(2.0), c(1.0)]
            }
            ColorMap::Gray => {
                let g = (t * 255.0).round() as u8;
                [g, g, g]
            }
            ColorMap::Cubehelix => cubehelix(t),
        }
    }
}

/// The colour of pixels without a finite value (invalid disparities or depths): black.
pub const INVALID_RGB: [u8; 3] = [0, 0, 0];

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

/// Encodes a colour-mapped 8-bit RGB PNG preview of a map (disparity or depth; `path`
/// names the file in errors). `range` maps `lo..hi` onto the ramp (values outside are
/// clamped); `None` uses [`finite_range`]. Non-finite values are [`INVALID_RGB`].
pub fn encode_preview_png(
    path: &Path,
    disp: &Tensor,
    map: ColorMap,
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
                map.color(0.5)
            } else {
                map.color((d - lo) / span)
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
    map: ColorMap,
    range: Option<(f32, f32)>,
) -> Result<(), IoError> {
    let path = path.as_ref();
    write_atomic(path, &encode_preview_png(path, disp, map, range)?)
}
