//! great-io: the files at both ends of a great-infer run.
//!
//! In: stereo images (PNG, JPEG, TIFF, PNM) become the `[1, 3, H, W]` tensor of 0..255
//! values the networks expect, with grayscale, alpha and 16-bit images reduced to 8-bit RGB
//! by one documented rule ([`read_image`]). Out: a disparity map `[H, W]` is written in the
//! format its extension names ([`write_disparity`]): `.pfm` (Middlebury), `.png` (KITTI
//! 16-bit), `.exr` (float32) or `.npy` (NumPy), plus an optional colour preview
//! ([`write_colormap_png`]). Every writer encodes in memory, writes a temporary file beside
//! the target and renames it into place, so a failed run never leaves a partial or stray
//! file. Every error is an [`IoError`] that names the file; nothing here panics on user input.

mod atomic;
mod colormap;
mod error;
mod pfm;
mod read;
mod read_disp;
mod tiffcheck;
mod write;

pub use atomic::{probe_writable, remove_pending_files, StagedOutputs};
pub use colormap::{
    cubehelix, encode_preview_png, finite_range, write_colormap_png, ColorMap, INVALID_RGB,
};
pub use error::IoError;
pub use pfm::{decode_pfm, encode_pfm, read_pfm, write_pfm};
pub use read::{decode_image, image_to_tensor, read_image, MAX_DECODE_RATIO};
pub use read_disp::{decode_npy, read_disparity, read_kitti_png, read_mask};
pub use write::{
    depth_mm_u16, encode_depth_png, encode_exr, encode_gray8_png, encode_kitti_png, encode_npy,
    kitti_u16, write_exr, write_kitti_png, write_npy,
};

use great_tensor::Tensor;
use std::path::Path;

/// The output formats, chosen by file extension (case-insensitive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DisparityFormat {
    /// `.pfm`: float32, Middlebury layout.
    Pfm,
    /// `.png`: KITTI uint16, `round(d * 256)`, 0 = invalid.
    KittiPng,
    /// `.exr`: single-channel float32 OpenEXR.
    Exr,
    /// `.npy`: float32 `[H, W]` NumPy array.
    Npy,
}

impl DisparityFormat {
    /// The format an output path's extension selects.
    pub fn from_path(path: &Path) -> Result<Self, IoError> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "pfm" => Ok(Self::Pfm),
            "png" => Ok(Self::KittiPng),
            "exr" => Ok(Self::Exr),
            "npy" => Ok(Self::Npy),
            _ => Err(IoError::UnsupportedExtension {
                path: path.to_path_buf(),
                ext,
            }),
        }
    }
}

/// Encodes a disparity map (`[H, W]`, `[1, H, W]` or `[1, 1, H, W]`) in the format its
/// extension selects; `path` is only read for the extension and to name errors.
pub fn encode_disparity(path: &Path, disp: &Tensor) -> Result<Vec<u8>, IoError> {
    let format = DisparityFormat::from_path(path)?;
    let (h, w) = map_dims(path, disp)?;
    let data = disp.data();
    let encode_err = |format: &'static str| {
        move |msg| IoError::Encode {
            path: path.to_path_buf(),
            format,
            msg,
        }
    };
    match format {
        DisparityFormat::Pfm => Ok(encode_pfm(h, w, data)),
        DisparityFormat::KittiPng => encode_kitti_png(h, w, data).map_err(encode_err("PNG")),
        DisparityFormat::Exr => encode_exr(h, w, data).map_err(encode_err("EXR")),
        DisparityFormat::Npy => Ok(encode_npy(h, w, data)),
    }
}

/// Encodes a depth map (metres) by extension: `.pfm`, `.exr`, `.npy` as float32 (invalid
/// depths as they are, +inf), `.png` as uint16 millimetres with 0 = invalid
/// ([`depth_mm_u16`]).
pub fn encode_depth(path: &Path, depth: &Tensor) -> Result<Vec<u8>, IoError> {
    match DisparityFormat::from_path(path)? {
        DisparityFormat::KittiPng => {
            let (h, w) = map_dims(path, depth)?;
            encode_depth_png(h, w, depth.data()).map_err(|msg| IoError::Encode {
                path: path.to_path_buf(),
                format: "PNG",
                msg,
            })
        }
        _ => encode_disparity(path, depth),
    }
}

/// Writes a disparity map in the format its extension selects, atomically. The extension
/// is checked before anything is encoded.
pub fn write_disparity(path: impl AsRef<Path>, disp: &Tensor) -> Result<(), IoError> {
    let path = path.as_ref();
    atomic::write_atomic(path, &encode_disparity(path, disp)?)
}

/// The bytes of an input file; a missing file is `NotFound`, anything else `Read`.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, IoError> {
    std::fs::read(path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            IoError::NotFound {
                path: path.to_path_buf(),
            }
        } else {
            IoError::Read {
                path: path.to_path_buf(),
                source,
            }
        }
    })
}

/// (H, W) of a single map: leading axes of size 1 are allowed (the model's `[1, 1, H, W]`),
/// anything with more than one map, or an empty one, is an error.
pub(crate) fn map_dims(path: &Path, t: &Tensor) -> Result<(usize, usize), IoError> {
    let s = t.shape();
    let err = |msg: &str| IoError::Shape {
        path: path.to_path_buf(),
        shape: s.to_vec(),
        msg: msg.into(),
    };
    if s.len() < 2 {
        return Err(err("need [H, W], [1, H, W] or [1, 1, H, W]"));
    }
    if s[..s.len() - 2].iter().any(|&d| d != 1) {
        return Err(err("more than one map; leading axes must have size 1"));
    }
    let (h, w) = (s[s.len() - 2], s[s.len() - 1]);
    if h == 0 || w == 0 {
        return Err(err("empty map"));
    }
    Ok((h, w))
}
