//! Images in: any PNG / JPEG / TIFF / PNM as a [1, 3, H, W] tensor of 0..255 values.

use crate::IoError;
use great_tensor::Tensor;
use image::{DynamicImage, ImageError, ImageReader};
use std::io::Cursor;
use std::path::Path;

/// Reads an image as `[1, 3, H, W]` f32 with values in 0..=255, the input the networks take.
///
/// The result equals what the upstream loaders (`np.array(Image.open(f)).astype(np.uint8)`,
/// then grayscale tiled to 3 channels and `[..., :3]`) feed the model, for the images stereo
/// data sets actually ship:
/// - 8-bit RGB: as is. 8-bit RGBA: alpha dropped.
/// - 8-bit grayscale (with or without alpha): the gray value replicated to R, G and B.
/// - 16-bit images: each sample becomes `value >> 8` (its high byte, truncating). This is
///   exactly what Pillow (checked with 13.0) does when it opens a 16-bit RGB/RGBA PNG: it
///   unpacks to 8 bits keeping the most significant byte. For 16-bit *grayscale* Pillow keeps
///   16 bits (mode `I;16`) and the upstream `astype(np.uint8)` then wraps modulo 256 (keeps
///   the low byte), which turns a smooth image into noise; we deliberately use the high byte
///   there too, so all 16-bit images follow one rule.
/// - Anything else the decoder yields (float TIFF, ...) goes through the `image` crate's own
///   8-bit RGB conversion. Palette images are expanded to their colours.
///
/// The file's format is taken from its content, not its extension. EXIF orientation is not
/// applied, as Pillow does not apply it either.
///
/// # Shapes
/// `[1, 3, H, W]`, channel order R, G, B.
pub fn read_image(path: impl AsRef<Path>) -> Result<Tensor, IoError> {
    let path = path.as_ref();
    let bytes = crate::read_file(path)?;
    decode_image(&bytes, path)
}

/// How many decoded bytes one byte of an image file may become. No codec we read gets near
/// it on real data (deflate peaks at 1032:1, baseline JPEG at a few hundred, LZW TIFF below
/// 4096), so a file whose header claims more pixels than its size can carry is refused up
/// front instead of allocating for them.
pub const MAX_DECODE_RATIO: u64 = 4096;

/// [`read_image`] on bytes already in memory; `path` names them in errors. The decoders
/// may allocate at most [`MAX_DECODE_RATIO`] times the file's size (plus 1 MiB), so a tiny
/// file with a huge header is an error, not an allocation.
pub fn decode_image(bytes: &[u8], path: &Path) -> Result<Tensor, IoError> {
    let mut reader = ImageReader::new(Cursor::new(bytes))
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
    if reader.format() == Some(image::ImageFormat::Tiff) {
        crate::tiffcheck::check(bytes).map_err(|msg| IoError::Decode {
            path: path.to_path_buf(),
            msg,
        })?;
    }
    let mut limits = image::Limits::default();
    let budget = (bytes.len() as u64)
        .saturating_mul(MAX_DECODE_RATIO)
        .saturating_add(1 << 20);
    limits.max_alloc = Some(limits.max_alloc.map_or(budget, |m| m.min(budget)));
    reader.limits(limits);
    let img = reader.decode().map_err(|e| decode_error(path, e))?;
    image_to_tensor(path, &img)
}

fn decode_error(path: &Path, e: ImageError) -> IoError {
    let path = path.to_path_buf();
    match e {
        // Formats recognised by their magic bytes but not compiled in (GIF, WebP, ...).
        ImageError::Unsupported(u) => IoError::Unsupported {
            path,
            msg: u.to_string(),
        },
        ImageError::Limits(l) => IoError::Unsupported {
            path,
            msg: l.to_string(),
        },
        // Truncated data surfaces as an I/O error of the in-memory reader.
        other => IoError::Decode {
            path,
            msg: other.to_string(),
        },
    }
}

/// Converts a decoded image with the rules of [`read_image`].
pub fn image_to_tensor(path: &Path, img: &DynamicImage) -> Result<Tensor, IoError> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(IoError::Unsupported {
            path: path.to_path_buf(),
            msg: format!("image is {w}x{h}"),
        });
    }
    let high_byte = |v: u16| (v >> 8) as f32;
    let data = match img {
        DynamicImage::ImageLuma8(b) => planar(w, h, 1, b.as_raw(), |v| v as f32),
        DynamicImage::ImageLumaA8(b) => planar(w, h, 2, b.as_raw(), |v| v as f32),
        DynamicImage::ImageRgb8(b) => planar(w, h, 3, b.as_raw(), |v| v as f32),
        DynamicImage::ImageRgba8(b) => planar(w, h, 4, b.as_raw(), |v| v as f32),
        DynamicImage::ImageLuma16(b) => planar(w, h, 1, b.as_raw(), high_byte),
        DynamicImage::ImageLumaA16(b) => planar(w, h, 2, b.as_raw(), high_byte),
        DynamicImage::ImageRgb16(b) => planar(w, h, 3, b.as_raw(), high_byte),
        DynamicImage::ImageRgba16(b) => planar(w, h, 4, b.as_raw(), high_byte),
        other => planar(w, h, 3, other.to_rgb8().as_raw(), |v| v as f32),
    };
    Tensor::new(&[1, 3, h, w], data).map_err(|e| IoError::Unsupported {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

/// Interleaved samples with `nch` channels per pixel -> planar R, G, B. One or two channels
/// are gray (+ alpha): the gray plane is copied three times; three or four are RGB (+ alpha).
fn planar<T: Copy>(w: usize, h: usize, nch: usize, src: &[T], f: impl Fn(T) -> f32) -> Vec<f32> {
    let hw = w * h;
    let mut out = vec![0.0f32; 3 * hw];
    for (i, px) in src.chunks_exact(nch).take(hw).enumerate() {
        if nch < 3 {
            let g = f(px[0]);
            out[i] = g;
            out[hw + i] = g;
            out[2 * hw + i] = g;
        } else {
            out[i] = f(px[0]);
            out[hw + i] = f(px[1]);
            out[2 * hw + i] = f(px[2]);
        }
    }
    out
}
