//! Disparity maps and masks in, for evaluation: the formats great-infer writes (PFM, KITTI
//! PNG, NPY, EXR) and the ground truth benchmarks ship (PFM, KITTI 16-bit PNG, 8-bit masks).

use crate::{read_file, IoError};
use great_tensor::Tensor;
use image::{DynamicImage, ImageReader};
use std::io::Cursor;
use std::path::Path;

/// Reads a disparity map as `[H, W]` f32, by extension: `.pfm` (one channel), `.png`
/// (16-bit grayscale, value / 256: the KITTI encoding; 0 stays 0.0 and the caller decides
/// whether it means "invalid"), `.npy` (2-D `<f4` or `<f8`, C order) or `.exr` (the first
/// channel of the first layer).
pub fn read_disparity(path: impl AsRef<Path>) -> Result<Tensor, IoError> {
    let path = path.as_ref();
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let malformed = |format: &'static str| {
        move |msg: String| IoError::Malformed {
            path: path.to_path_buf(),
            format,
            msg,
        }
    };
    match ext.as_str() {
        "pfm" => {
            let t = crate::read_pfm(path)?;
            if t.shape().len() != 2 {
                return Err(IoError::Unsupported {
                    path: path.to_path_buf(),
                    msg: format!(
                        "a colour PFM ({:?}); a disparity map has one channel",
                        t.shape()
                    ),
                });
            }
            Ok(t)
        }
        "png" => read_kitti_png(path),
        "npy" => decode_npy(&read_file(path)?).map_err(malformed("NPY")),
        "exr" => read_exr(path),
        _ => Err(IoError::UnsupportedExtension {
            path: path.to_path_buf(),
            ext,
        }),
    }
}

fn decode_png(path: &Path) -> Result<DynamicImage, IoError> {
    let bytes = read_file(path)?;
    let reader = ImageReader::new(Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|source| IoError::Read {
            path: path.to_path_buf(),
            source,
        })?;
    if reader.format().is_none() {
        return Err(IoError::NotAnImage {
            path: path.to_path_buf(),
        });
    }
    reader.decode().map_err(|e| IoError::Decode {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

/// A KITTI disparity PNG (16-bit grayscale, `d * 256`) as `[H, W]` disparities.
pub fn read_kitti_png(path: impl AsRef<Path>) -> Result<Tensor, IoError> {
    let path = path.as_ref();
    let img = decode_png(path)?;
    let DynamicImage::ImageLuma16(g) = img else {
        return Err(IoError::Unsupported {
            path: path.to_path_buf(),
            msg: format!(
                "a {:?} image; a KITTI disparity PNG is 16-bit grayscale (disparity * 256)",
                img.color()
            ),
        });
    };
    let (w, h) = (g.width() as usize, g.height() as usize);
    let data = g.as_raw().iter().map(|&v| v as f32 / 256.0).collect();
    Tensor::new(&[h, w], data).map_err(|e| IoError::Unsupported {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

/// An 8-bit mask (Middlebury / ETH3D `mask0nocc.png`: 255 = non-occluded) as `(h, w, values)`.
pub fn read_mask(path: impl AsRef<Path>) -> Result<(usize, usize, Vec<u8>), IoError> {
    let path = path.as_ref();
    let img = decode_png(path)?;
    let g = match img {
        DynamicImage::ImageLuma8(g) => g,
        other => {
            return Err(IoError::Unsupported {
                path: path.to_path_buf(),
                msg: format!("a {:?} image; a mask is 8-bit grayscale", other.color()),
            })
        }
    };
    Ok((g.height() as usize, g.width() as usize, g.into_raw()))
}

fn read_exr(path: &Path) -> Result<Tensor, IoError> {
    use exr::prelude::*;
    let fail = |msg: String| IoError::Malformed {
        path: path.to_path_buf(),
        format: "EXR",
        msg,
    };
    let bytes = read_file(path)?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| fail(e.to_string()))?;
    let layer = &image.layer_data;
    let (w, h) = (layer.size.width(), layer.size.height());
    let channel = layer
        .channel_data
        .list
        .first()
        .ok_or_else(|| fail("no channel".into()))?;
    let data: Vec<f32> = channel.sample_data.values_as_f32().collect();
    Tensor::new(&[h, w], data).map_err(|e| fail(e.to_string()))
}

/// Parses an `.npy` file holding a 2-D little-endian float32 or float64 array in C order.
pub fn decode_npy(bytes: &[u8]) -> Result<Tensor, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not an .npy file (no \\x93NUMPY magic)".into());
    }
    let (major, header_start) = (bytes[6], 8usize);
    let (len, start) = match major {
        1 => (
            u16::from_le_bytes([bytes[8], bytes[9]]) as usize,
            header_start + 2,
        ),
        2 | 3 => {
            let b = bytes.get(8..12).ok_or("truncated header length")?;
            (
                u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize,
                header_start + 4,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = bytes
        .get(start..start.checked_add(len).ok_or("header length overflows")?)
        .ok_or("the header is longer than the file")?;
    let header = std::str::from_utf8(header).map_err(|_| "the header is not text")?;
    let field = |name: &str| -> Option<&str> {
        let at = header.find(&format!("'{name}'"))? + name.len() + 2;
        let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or("no 'descr' in the header")?;
    let width = if descr.starts_with("'<f4'") {
        4
    } else if descr.starts_with("'<f8'") {
        8
    } else {
        return Err(format!(
            "dtype {} (expected '<f4' or '<f8')",
            descr.split(',').next().unwrap_or(descr)
        ));
    };
    if field("fortran_order").is_some_and(|v| v.starts_with("True")) {
        return Err("Fortran-ordered arrays are not supported".into());
    }
    let shape = field("shape").ok_or("no 'shape' in the header")?;
    let inner = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or("malformed shape")?;
    let dims: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad dimension {s:?}"))
        })
        .collect::<Result<_, _>>()?;
    let (h, w) = match dims[..] {
        [h, w] => (h, w),
        [1, h, w] | [1, 1, h, w] => (h, w),
        _ => return Err(format!("shape {dims:?}; a disparity map is 2-D")),
    };
    let n = h.checked_mul(w).ok_or("shape overflows")?;
    let data = &bytes[start + len..];
    if data.len() != n * width {
        return Err(format!(
            "{} data bytes for a {h}x{w} array of {width}-byte floats ({} expected)",
            data.len(),
            n * width
        ));
    }
    let values = if width == 4 {
        data.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        data.chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            })
            .collect()
    };
    Tensor::new(&[h, w], values).map_err(|e| e.to_string())
}
