//! Disparity writers: KITTI 16-bit PNG, single-channel EXR, NPY. (PFM is in `pfm.rs`.)
//! Each encodes into memory, then hands the bytes to the atomic writer.

use crate::atomic::write_atomic;
use crate::{map_dims, IoError};
use great_tensor::Tensor;
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use std::path::Path;

/// The KITTI disparity encoding of one value: `round(d * 256)` clamped to `[0, 65535]`,
/// with 0 meaning "no disparity". Negative and non-finite values (NaN, +-inf) are invalid
/// and become 0. Rounding is half away from zero (so 1/512 px becomes 1, anything below it 0).
pub fn kitti_u16(d: f32) -> u16 {
    if !d.is_finite() || d <= 0.0 {
        return 0;
    }
    // In f64 so that d * 256 is exact and the rounding is the only one.
    (d as f64 * 256.0).round().min(65535.0) as u16
}

/// Encodes an `h x w` map as a KITTI 16-bit grayscale PNG.
pub fn encode_kitti_png(h: usize, w: usize, data: &[f32]) -> Result<Vec<u8>, String> {
    encode_l16_png(h, w, data.iter().map(|&d| kitti_u16(d)))
}

/// A 16-bit grayscale PNG of `h * w` samples.
fn encode_l16_png(
    h: usize,
    w: usize,
    samples: impl Iterator<Item = u16>,
) -> Result<Vec<u8>, String> {
    let (w32, h32) = dims_u32(h, w)?;
    // PngEncoder takes 16-bit samples in native byte order and writes them big-endian.
    let raw: Vec<u8> = samples.flat_map(u16::to_ne_bytes).collect();
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(&raw, w32, h32, ExtendedColorType::L16)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Writes a disparity map as a KITTI 16-bit PNG, atomically.
pub fn write_kitti_png(path: impl AsRef<Path>, disp: &Tensor) -> Result<(), IoError> {
    let path = path.as_ref();
    let (h, w) = map_dims(path, disp)?;
    let bytes = encode_kitti_png(h, w, disp.data()).map_err(|msg| IoError::Encode {
        path: path.to_path_buf(),
        format: "PNG",
        msg,
    })?;
    write_atomic(path, &bytes)
}

/// Encodes an 8-bit grayscale image (`h * w` bytes) as PNG (masks, confidence maps).
pub fn encode_gray8_png(h: usize, w: usize, gray: &[u8]) -> Result<Vec<u8>, String> {
    let (w32, h32) = dims_u32(h, w)?;
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(gray, w32, h32, ExtendedColorType::L8)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Depth in metres as the uint16 millimetres of a depth PNG: `round(z * 1000)`, and 0
/// ("no depth") for non-finite or non-positive depths and for depths beyond 65.535 m, which
/// the format cannot hold (clamping would store a wrong depth).
pub fn depth_mm_u16(z: f32) -> u16 {
    if !z.is_finite() || z <= 0.0 {
        return 0;
    }
    let mm = (z as f64 * 1000.0).round();
    if mm > 65535.0 {
        0
    } else {
        mm as u16
    }
}

/// Encodes an `h x w` depth map (metres) as a 16-bit grayscale PNG of millimetres.
pub fn encode_depth_png(h: usize, w: usize, data: &[f32]) -> Result<Vec<u8>, String> {
    encode_l16_png(h, w, data.iter().map(|&z| depth_mm_u16(z)))
}

/// Encodes an 8-bit RGB image (interleaved, `h * w * 3` bytes) as PNG.
pub(crate) fn encode_rgb8_png(h: usize, w: usize, rgb: &[u8]) -> Result<Vec<u8>, String> {
    let (w32, h32) = dims_u32(h, w)?;
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(rgb, w32, h32, ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

fn dims_u32(h: usize, w: usize) -> Result<(u32, u32), String> {
    match (u32::try_from(w), u32::try_from(h)) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => Err(format!("{w}x{h} is too large for PNG")),
    }
}

/// Encodes an `h x w` map as a one-layer, one-channel ("Y") float32 OpenEXR file with
/// lossless ZIP compression.
pub fn encode_exr(h: usize, w: usize, data: &[f32]) -> Result<Vec<u8>, String> {
    use exr::prelude::*;
    let channel = AnyChannel::new("Y", FlatSamples::F32(data.to_vec()));
    let layer = Layer::new(
        (w, h),
        LayerAttributes::named("disparity"),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(vec![channel])),
    );
    let mut cursor = std::io::Cursor::new(Vec::new());
    Image::from_layer(layer)
        .write()
        .to_buffered(&mut cursor)
        .map_err(|e| e.to_string())?;
    Ok(cursor.into_inner())
}

/// Writes a disparity map as single-channel float32 EXR, atomically.
pub fn write_exr(path: impl AsRef<Path>, disp: &Tensor) -> Result<(), IoError> {
    let path = path.as_ref();
    let (h, w) = map_dims(path, disp)?;
    let bytes = encode_exr(h, w, disp.data()).map_err(|msg| IoError::Encode {
        path: path.to_path_buf(),
        format: "EXR",
        msg,
    })?;
    write_atomic(path, &bytes)
}

/// Encodes an `h x w` map as a NumPy `.npy` file, format version 1.0: the magic
/// `\x93NUMPY`, version bytes 1 0, a little-endian u16 header length, the header dict
/// `{'descr': '<f4', 'fortran_order': False, 'shape': (h, w), }` padded with spaces and
/// ended by `\n` so that the data starts at a multiple of 64 bytes (what numpy writes), then
/// the f32 values little-endian, row-major.
pub fn encode_npy(h: usize, w: usize, data: &[f32]) -> Vec<u8> {
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({h}, {w}), }}");
    // 10 bytes of magic + version + length, then the dict, padding and '\n'.
    let unpadded = 10 + dict.len() + 1;
    let total = unpadded.div_ceil(64) * 64;
    let header_len = total - 10;
    let mut out = Vec::with_capacity(total + 4 * data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(total - 1, b' ');
    out.push(b'\n');
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a disparity map as float32 `[H, W]` `.npy`, atomically.
pub fn write_npy(path: impl AsRef<Path>, disp: &Tensor) -> Result<(), IoError> {
    let path = path.as_ref();
    let (h, w) = map_dims(path, disp)?;
    write_atomic(path, &encode_npy(h, w, disp.data()))
}
