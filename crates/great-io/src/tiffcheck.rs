//! A structural check of TIFF files before the decoder sees them.
//!
//! The `tiff` decoder reads tag values with buffers sized from the tag's declared count,
//! bounded only by its own default limits (up to 256 MiB) and before the limits of
//! [`crate::decode_image`] reach it, so a 300-byte file whose tag claims 2^24 values makes it
//! allocate 128 MiB (found by great-fuzz). A real TIFF's tag data lies inside the file, so
//! every tag of every directory in the chain is checked here to declare no more bytes than
//! the file holds: count x type size, both read from the entry, at most the file's length.

/// Bytes per value of a TIFF field type (unknown types count as 1).
fn type_size(t: u16) -> u64 {
    match t {
        3 | 8 => 2,
        4 | 9 | 11 | 13 => 4,
        5 | 10 | 12 | 16 | 17 | 18 => 8,
        _ => 1,
    }
}

/// `Err(description)` when a tag declares more data than the file can hold. Files that are
/// not TIFF, or whose structure is broken in other ways, pass: the decoder reports those.
pub(crate) fn check(bytes: &[u8]) -> Result<(), String> {
    let little = match bytes.get(..2) {
        Some(b"II") => true,
        Some(b"MM") => false,
        _ => return Ok(()),
    };
    let rd = |at: u64, n: usize| -> Option<u64> {
        let at = usize::try_from(at).ok()?;
        let b = bytes.get(at..at.checked_add(n)?)?;
        let mut v = 0u64;
        for i in 0..n {
            let byte = if little { b[n - 1 - i] } else { b[i] };
            v = (v << 8) | u64::from(byte);
        }
        Some(v)
    };
    let big = match rd(2, 2) {
        Some(42) => false,
        Some(43) => true,
        _ => return Ok(()),
    };
    let len = bytes.len() as u64;
    let mut ifd = if big { rd(8, 8) } else { rd(4, 4) };
    // Directories in the chain (a loop or a very long chain is the decoder's to refuse).
    for _ in 0..64 {
        let Some(at) = ifd.filter(|&a| a != 0) else {
            return Ok(());
        };
        let (count_w, entry_w, head_w) = if big { (8, 20, 8) } else { (2, 12, 2) };
        let Some(n) = rd(at, count_w) else {
            return Ok(());
        };
        for e in 0..n {
            let base = at + head_w + e * entry_w;
            let (Some(tag), Some(ty)) = (rd(base, 2), rd(base + 2, 2)) else {
                return Ok(());
            };
            let count = if big {
                rd(base + 4, 8)
            } else {
                rd(base + 4, 4)
            };
            let Some(count) = count else {
                return Ok(());
            };
            let bytes_needed = count.saturating_mul(type_size(ty as u16));
            if bytes_needed > len {
                return Err(format!(
                    "TIFF tag {tag} declares {count} values ({bytes_needed} bytes), more than the {len}-byte file holds"
                ));
            }
        }
        ifd = rd(at + head_w + n * entry_w, if big { 8 } else { 4 });
    }
    Ok(())
}
