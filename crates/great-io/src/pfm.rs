//! PFM: the float map format of the Middlebury stereo benchmark.
//!
//! Layout written: the ASCII header `Pf\n{w} {h}\n-1\n` (one channel; a negative scale means
//! little-endian), then `w * h` f32 little-endian values, rows from the *bottom* of the image
//! to the top. Non-finite values are written as they are (Middlebury marks unknown
//! disparities with +inf).

use crate::atomic::write_atomic;
use crate::IoError;
use great_tensor::Tensor;
use std::path::Path;

/// Encodes an `h x w` row-major (top row first) map as PFM bytes.
pub fn encode_pfm(h: usize, w: usize, data: &[f32]) -> Vec<u8> {
    debug_assert_eq!(data.len(), h * w);
    let header = format!("Pf\n{w} {h}\n-1\n");
    let mut out = Vec::with_capacity(header.len() + 4 * data.len());
    out.extend_from_slice(header.as_bytes());
    for row in data.chunks_exact(w.max(1)).rev() {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Writes a disparity map (`[H, W]`, `[1, H, W]` or `[1, 1, H, W]`) as PFM, atomically.
pub fn write_pfm(path: impl AsRef<Path>, disp: &Tensor) -> Result<(), IoError> {
    let path = path.as_ref();
    let (h, w) = crate::map_dims(path, disp)?;
    write_atomic(path, &encode_pfm(h, w, disp.data()))
}

/// Reads a PFM file: `Pf` gives `[H, W]`, `PF` (colour) gives `[3, H, W]`. Both byte orders
/// are accepted (scale < 0: little-endian, > 0: big-endian); rows are flipped back so that
/// row 0 is the top of the image.
pub fn read_pfm(path: impl AsRef<Path>) -> Result<Tensor, IoError> {
    let path = path.as_ref();
    let bytes = crate::read_file(path)?;
    decode_pfm(&bytes).map_err(|msg| IoError::Malformed {
        path: path.to_path_buf(),
        format: "PFM",
        msg,
    })
}

/// Parses PFM bytes; the error is a description without the path.
pub fn decode_pfm(bytes: &[u8]) -> Result<Tensor, String> {
    // Header: four whitespace-separated tokens, then exactly one whitespace byte.
    let mut pos = 0;
    let mut tokens = Vec::with_capacity(4);
    for _ in 0..4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos || pos - start > 32 {
            return Err("truncated or invalid header".into());
        }
        tokens.push(std::str::from_utf8(&bytes[start..pos]).map_err(|_| "non-ASCII header")?);
    }
    if pos >= bytes.len() {
        return Err("no data after header".into());
    }
    pos += 1; // the single whitespace byte that ends the header
    let channels = match tokens[0] {
        "Pf" => 1,
        "PF" => 3,
        t => return Err(format!("magic {t:?} is neither Pf nor PF")),
    };
    let parse = |t: &str, what: &str| {
        t.parse::<usize>()
            .map_err(|_| format!("{what} {t:?} is not a number"))
    };
    let w = parse(tokens[1], "width")?;
    let h = parse(tokens[2], "height")?;
    let scale: f64 = tokens[3]
        .parse()
        .map_err(|_| format!("scale {:?} is not a number", tokens[3]))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(format!("scale {scale} gives no byte order"));
    }
    let little = scale < 0.0;
    let n = w
        .checked_mul(h)
        .and_then(|v| v.checked_mul(channels))
        .ok_or("image size overflows")?;
    let data = &bytes[pos..];
    if Some(data.len()) != n.checked_mul(4) {
        return Err(format!(
            "{w}x{h}x{channels} needs {} data bytes, found {}",
            n.saturating_mul(4),
            data.len()
        ));
    }
    let vals: Vec<f32> = data
        .chunks_exact(4)
        .map(|b| {
            let b = [b[0], b[1], b[2], b[3]];
            if little {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            }
        })
        .collect();
    // File rows run bottom to top, interleaved channels; output planar, top row first.
    let mut out = vec![0.0f32; n];
    for y in 0..h {
        let src_row = h - 1 - y;
        for x in 0..w {
            for c in 0..channels {
                out[(c * h + y) * w + x] = vals[(src_row * w + x) * channels + c];
            }
        }
    }
    let shape: Vec<usize> = if channels == 1 {
        vec![h, w]
    } else {
        vec![3, h, w]
    };
    Tensor::new(&shape, out).map_err(|e| e.to_string())
}
