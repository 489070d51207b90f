//! PyTorch `.pth` checkpoints (the zip format of `torch.save`, torch >= 1.6), read without
//! Python and without running any of the file's code.
//!
//! The archive is `<name>/data.pkl` (the pickled object) plus one stored entry
//! `<name>/data/<key>` per storage, little-endian unless `<name>/byteorder` says `big`. The
//! pickle goes through the restricted machine of [`crate::pickle`]; the state dict is found
//! the way `tools/export_checkpoint.py` finds it (the object itself when every value is a
//! tensor, else the first of [`WRAPPERS`] that holds a dict, else the tensor entries of the
//! top dict), and every tensor is gathered from its storage with its storage offset and
//! strides into a contiguous little-endian buffer of its own, so two keys that share a
//! storage (the `norm3` / `downsample.1` pair) come out as two equal tensors.
//!
//! Every size the file states is checked before it is used: a storage entry must hold exactly
//! the bytes its persistent id declares, a view must lie inside its storage and hold no more
//! elements than it, and all tensors together may not exceed [`MAX_EXPANSION`] times the
//! file's size, so no file can make the reader allocate more than its own size justifies.

use std::collections::HashMap;
use std::io::{Cursor, Read};

use zip::result::ZipError;
use zip::{CompressionMethod, ZipArchive};

use crate::pickle::{unpickle, StorageDtype, TensorRef, Unpickled, Value};

/// Names under which a training script may have wrapped the state dict, in the order tried
/// (the same list as tools/export_checkpoint.py).
pub const WRAPPERS: &[&str] = &["state_dict", "model", "model_state_dict", "net", "module"];

/// All tensors of a checkpoint together may hold at most this many times the file's bytes
/// (storages shared by two keys are copied for each).
pub const MAX_EXPANSION: usize = 4;

/// How deep wrappers may nest (`{"model": {"state_dict": ...}}`).
const MAX_WRAPPER_DEPTH: usize = 8;

/// The first bytes of every zip archive (a local file header).
const ZIP_MAGIC: &[u8] = b"PK\x03\x04";

/// `torch.save(..., _use_new_zipfile_serialization=False)` (and every torch < 1.6) starts
/// with a protocol-2 pickle of this LONG magic number.
const LEGACY_MAGIC: &[u8] = &[
    0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19,
];

/// What is wrong with a `.pth` file, in words. [`crate::WeightError::Pth`] adds the file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PthError {
    /// The pre-1.6 format (a bare pickle stream followed by raw storages).
    #[error("this is a PyTorch checkpoint in the legacy (pre-1.6, non-zip) format, which great-infer does not read; re-save it with torch >= 1.6: `torch.save(torch.load('old.pth', weights_only=True), 'new.pth')`")]
    Legacy,

    /// A bare pickle, not a torch.save archive.
    #[error("this is a bare Python pickle, not a torch.save checkpoint (a zip archive); re-save the state dict with `torch.save(state_dict, 'model.pth')` (torch >= 1.6)")]
    BarePickle,

    /// The zip structure is unreadable.
    #[error("not a readable zip archive (truncated or corrupt?): {detail}")]
    Zip { detail: String },

    /// The archive has no `<name>/data.pkl`.
    #[error(
        "the zip archive holds no `<name>/data.pkl`, so it is not a torch.save checkpoint{hint}"
    )]
    NoPickle { hint: String },

    /// More than one `<name>/data.pkl`.
    #[error("the zip archive holds {count} `data.pkl` records (`{first}`, `{second}`); a torch.save checkpoint has one")]
    ManyPickles {
        count: usize,
        first: String,
        second: String,
    },

    /// One entry of the archive cannot be used.
    #[error("zip entry `{entry}`: {detail}")]
    Entry { entry: String, detail: String },

    /// The byteorder record is neither `little` nor `big`.
    #[error(
        "zip entry `{entry}` says the byte order is {found:?}, expected \"little\" or \"big\""
    )]
    ByteOrder { entry: String, found: String },

    /// The pickle is malformed (not a refusal: it does not parse).
    #[error("data.pkl is not a valid pickle at byte {offset}: {detail}")]
    Pickle { offset: usize, detail: String },

    /// The pickle imports a name outside the allow-list.
    #[error("data.pkl refers to `{name}` (at byte {offset}): refused, it is not part of a state dict. great-infer runs no code from a checkpoint and reads only dicts of tensors (collections.OrderedDict, torch._utils._rebuild_tensor_v2 / _rebuild_parameter, the torch.*Storage types). If you trust the file, convert it with `python tools/export_checkpoint.py --trust`, or save `model.state_dict()` rather than the whole object")]
    RefusedGlobal { offset: usize, name: String },

    /// The pickle uses an opcode outside the supported subset.
    #[error("data.pkl uses the pickle opcode {opcode} at byte {offset}: refused, only the opcodes torch.save writes for a state dict are read (no code is run)")]
    RefusedOpcode { offset: usize, opcode: &'static str },

    /// The pickled object holds no state dict.
    #[error("no state dict found: {detail}")]
    NotStateDict { detail: String },

    /// A key of the state dict is not a string.
    #[error("{container} has a key that is a {kind}, not a string")]
    KeyType {
        container: String,
        kind: &'static str,
    },

    /// A tensor's storage entry is absent.
    #[error(
        "tensor `{key}`: its storage `{entry}` is not in the archive (truncated or edited file?)"
    )]
    MissingStorage { key: String, entry: String },

    /// A storage entry's length disagrees with its declaration.
    #[error("storage `{entry}` holds {found} bytes, but is declared as {numel} {dtype} values ({expected} bytes)")]
    StorageSize {
        entry: String,
        found: u64,
        numel: u64,
        dtype: &'static str,
        expected: String,
    },

    /// The same storage is declared twice with different types or sizes.
    #[error("storage `{entry}` is declared as {first} and as {second}")]
    StorageConflict {
        entry: String,
        first: String,
        second: String,
    },

    /// A tensor view reaches outside its storage (or is larger than it).
    #[error(
        "tensor `{key}` (shape {shape:?}, stride {stride:?}, storage offset {offset}) {detail}"
    )]
    View {
        key: String,
        shape: Vec<u64>,
        stride: Vec<u64>,
        offset: u64,
        detail: String,
    },

    /// All tensors together are far larger than the file.
    #[error("the tensors add up to more than {limit} bytes, {MAX_EXPANSION}x the file's size: a state dict's tensors cannot overlap that much (reached at `{key}`)")]
    TooLarge { key: String, limit: usize },
}

/// One tensor of a checkpoint: contiguous, row-major, little-endian.
#[derive(Debug, Clone, PartialEq)]
pub struct PthTensor {
    pub key: String,
    pub dtype: StorageDtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

/// The state dict of a `.pth` file, in the file's key order.
#[derive(Debug, Clone, PartialEq)]
pub struct PthCheckpoint {
    pub tensors: Vec<PthTensor>,
    /// Where the state dict was found: `checkpoint`, `checkpoint['state_dict']`, ...
    pub container: String,
    /// Entries of that container that are not tensors (skipped, as the Python exporter does).
    pub skipped: Vec<String>,
}

/// Whether `bytes` start like a zip archive (what a torch >= 1.6 checkpoint is).
pub fn is_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(ZIP_MAGIC) || bytes.starts_with(b"PK\x05\x06")
}

/// Whether `bytes` are a torch checkpoint in the legacy (pre-1.6) format.
pub fn is_legacy_torch(bytes: &[u8]) -> bool {
    bytes.starts_with(LEGACY_MAGIC)
}

/// Whether `bytes` start with a pickle protocol header (PROTO 2..5).
pub fn is_bare_pickle(bytes: &[u8]) -> bool {
    matches!(bytes, [0x80, 2..=5, ..])
}

/// Reads a torch.save zip checkpoint from memory.
pub fn read_pth(bytes: &[u8]) -> Result<PthCheckpoint, PthError> {
    if is_legacy_torch(bytes) {
        return Err(PthError::Legacy);
    }
    if !is_zip(bytes) && is_bare_pickle(bytes) {
        return Err(PthError::BarePickle);
    }
    check_zip_directory(bytes)?;
    let mut zip = ZipArchive::new(Cursor::new(bytes)).map_err(|e| PthError::Zip {
        detail: zip_words(&e),
    })?;
    let names: Vec<String> = zip.file_names().map(str::to_string).collect();
    let prefix = archive_prefix(&names)?;
    let little = match read_entry(&mut zip, &format!("{prefix}byteorder"), 16, bytes.len())? {
        None => true,
        Some(b) => match b.as_slice() {
            b"little" => true,
            b"big" => false,
            other => {
                return Err(PthError::ByteOrder {
                    entry: format!("{prefix}byteorder"),
                    found: String::from_utf8_lossy(other).into_owned(),
                })
            }
        },
    };
    let pkl_name = format!("{prefix}data.pkl");
    let pkl = read_entry(&mut zip, &pkl_name, bytes.len(), bytes.len())?.ok_or_else(|| {
        PthError::NoPickle {
            hint: String::new(),
        }
    })?;
    let u = unpickle(&pkl)?;
    drop(pkl);
    let (found, container, skipped) = find_state_dict(&u)?;

    let limit = bytes.len().saturating_mul(MAX_EXPANSION);
    let mut total = 0usize;
    let mut declared: HashMap<String, (StorageDtype, u64)> = HashMap::new();
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut tensors = Vec::with_capacity(found.len());
    for (key, t) in found {
        let entry = format!("{prefix}data/{}", t.storage.key);
        let decl = (t.storage.dtype, t.storage.numel);
        match declared.get(&entry) {
            Some(&first) if first != decl => {
                return Err(PthError::StorageConflict {
                    entry,
                    first: describe_decl(first),
                    second: describe_decl(decl),
                })
            }
            Some(_) => {}
            None => {
                declared.insert(entry.clone(), decl);
            }
        }
        if !storages.contains_key(&entry) {
            let elem = t.storage.dtype.size() as u64;
            let expected = t.storage.numel.checked_mul(elem);
            let data =
                read_entry(&mut zip, &entry, bytes.len(), bytes.len())?.ok_or_else(|| {
                    PthError::MissingStorage {
                        key: key.clone(),
                        entry: entry.clone(),
                    }
                })?;
            if Some(data.len() as u64) != expected {
                return Err(PthError::StorageSize {
                    entry,
                    found: data.len() as u64,
                    numel: t.storage.numel,
                    dtype: t.storage.dtype.name(),
                    expected: expected.map_or("more than 2^64".into(), |e| e.to_string()),
                });
            }
            storages.insert(entry.clone(), data);
        }
        let storage = &storages[&entry];
        let data = gather(&key, &t, storage, limit, &mut total, little)?;
        let shape = t.shape.iter().map(|&d| d as usize).collect();
        tensors.push(PthTensor {
            key,
            dtype: t.storage.dtype,
            shape,
            data,
        });
    }
    Ok(PthCheckpoint {
        tensors,
        container,
        skipped,
    })
}

/// The zip directory, checked before the zip reader sees it. The reader sizes its entry table
/// from the entry count of an end-of-directory record and, when the directory behind a
/// record does not parse, searches the rest of the file backwards for another record and
/// tries again, so any `PK\x05\x06` in the data (a float, a spliced file) can become a count
/// of up to 65535 entries (~16 MiB of table for a 4 KB file; found by great-fuzz). Here the
/// record must close the file (torch writes no comment), name one disk, agree with itself
/// (`n` entries take at least `46 n` bytes before the record), and the `n` directory entries
/// must parse exactly as the reader parses them (signature, lengths within the directory, no
/// extra fields, no 4 GiB markers, not encrypted), ending where the record says. Then the
/// reader's first attempt succeeds and it never searches. Files of 4 GiB or more (zip64,
/// which torch writes only there or past 65535 entries) are left to the reader, whose
/// zip64 counts are bounded by the file's size.
fn check_zip_directory(bytes: &[u8]) -> Result<(), PthError> {
    let fail = |detail: String| Err(PthError::Zip { detail });
    let len = bytes.len();
    if len as u64 >= 1 << 32 {
        return Ok(());
    }
    if len < 22 {
        return fail("the file is shorter than a zip end-of-directory record (truncated?)".into());
    }
    let e = &bytes[len - 22..];
    if &e[..4] != b"PK\x05\x06" {
        return fail("the file does not end with a zip end-of-directory record (truncated, or bytes appended?)".into());
    }
    let u16_in = |b: &[u8], i: usize| u64::from(u16::from_le_bytes([b[i], b[i + 1]]));
    let u32_in =
        |b: &[u8], i: usize| u64::from(u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]));
    let (disk, cd_disk, here, total) = (u16_in(e, 4), u16_in(e, 6), u16_in(e, 8), u16_in(e, 10));
    let (cd_size, cd_offset, comment) = (u32_in(e, 12), u32_in(e, 16), u16_in(e, 20));
    if here == 0xffff || total == 0xffff || cd_size == 0xffff_ffff || cd_offset == 0xffff_ffff {
        return fail(
            "zip64 end-of-directory values in a file under 4 GiB (not written by torch.save)"
                .into(),
        );
    }
    if disk != 0 || cd_disk != 0 || here != total || comment != 0 {
        return fail(format!(
            "the end-of-directory record is not that of a one-disk archive without comment (disks {disk}/{cd_disk}, entries {here}/{total}, comment {comment} bytes)"
        ));
    }
    let record_at = (len - 22) as u64;
    if cd_offset + cd_size > record_at || total * 46 > cd_size {
        return fail(format!(
            "the end-of-directory record is inconsistent ({total} entries in a {cd_size}-byte directory at byte {cd_offset} of {len})"
        ));
    }
    let end = (cd_offset + cd_size) as usize;
    let mut at = cd_offset as usize;
    for i in 0..total {
        let h = match bytes.get(at..at + 46) {
            Some(h) if at + 46 <= end && &h[..4] == b"PK\x01\x02" => h,
            _ => {
                return fail(format!(
                    "zip directory entry {i} (byte {at}) is not a directory header"
                ))
            }
        };
        let (flags, method) = (u16_in(h, 8), u16_in(h, 10));
        let (csize, usize_, offset) = (u32_in(h, 20), u32_in(h, 24), u32_in(h, 42));
        let (name, extra, comment) = (
            u16_in(h, 28) as usize,
            u16_in(h, 30),
            u16_in(h, 32) as usize,
        );
        if flags & 1 != 0 || method == 99 {
            return fail(format!("zip directory entry {i} is encrypted"));
        }
        if extra != 0 {
            return fail(format!(
                "zip directory entry {i} has extra fields (torch.save writes none)"
            ));
        }
        if csize == 0xffff_ffff || usize_ == 0xffff_ffff || offset == 0xffff_ffff {
            return fail(format!(
                "zip directory entry {i} has zip64 sizes in a file under 4 GiB"
            ));
        }
        at += 46 + name + comment;
        if at > end {
            return fail(format!("zip directory entry {i} runs past the directory"));
        }
    }
    if at != end {
        return fail(format!(
            "the zip directory holds {} bytes after its {total} entries",
            end - at
        ));
    }
    Ok(())
}

fn describe_decl((dtype, numel): (StorageDtype, u64)) -> String {
    format!("{numel} {} values", dtype.name())
}

/// The zip error in words.
fn zip_words(e: &ZipError) -> String {
    match e {
        ZipError::Io(io) => format!("read error: {io}"),
        ZipError::InvalidArchive(m) => m.to_string(),
        ZipError::UnsupportedArchive(m) => format!("unsupported: {m}"),
        ZipError::FileNotFound => "entry not found".into(),
        ZipError::InvalidPassword => "encrypted".into(),
        ZipError::CompressionMethodNotSupported(m) => format!("compression method {m}"),
        other => other.to_string(),
    }
}

/// `<name>/` of the single `<name>/data.pkl` record (torch writes exactly one top folder).
fn archive_prefix(names: &[String]) -> Result<String, PthError> {
    let pkls: Vec<&String> = names
        .iter()
        .filter(|n| {
            n.strip_suffix("data.pkl")
                .is_some_and(|p| p.ends_with('/') && p.matches('/').count() == 1)
        })
        .collect();
    match pkls[..] {
        [one] => Ok(one[..one.len() - "data.pkl".len()].to_string()),
        [] => {
            let torchscript = names
                .iter()
                .any(|n| n.ends_with("/constants.pkl") || n.contains("/code/"));
            let hint = if torchscript {
                " (it looks like a TorchScript archive from torch.jit.save: save the model's state_dict() with torch.save instead)".to_string()
            } else if names.is_empty() {
                " (the archive is empty)".to_string()
            } else {
                let shown: Vec<&str> = names.iter().take(5).map(String::as_str).collect();
                format!(" (its entries: {})", shown.join(", "))
            };
            Err(PthError::NoPickle { hint })
        }
        [a, b, ..] => Err(PthError::ManyPickles {
            count: pkls.len(),
            first: a.clone(),
            second: b.clone(),
        }),
    }
}

/// The bytes of entry `name` (`None` when absent), checked: stored (torch never compresses),
/// not encrypted, its stated size at most `max` and within the file, CRC verified by the
/// zip reader.
fn read_entry(
    zip: &mut ZipArchive<Cursor<&[u8]>>,
    name: &str,
    max: usize,
    file_len: usize,
) -> Result<Option<Vec<u8>>, PthError> {
    let bad = |detail: String| PthError::Entry {
        entry: name.to_string(),
        detail,
    };
    let Some(index) = zip.index_for_name(name) else {
        return Ok(None);
    };
    let mut f = match zip.by_index(index) {
        Ok(f) => f,
        Err(ZipError::UnsupportedArchive(m)) if m == ZipError::PASSWORD_REQUIRED => {
            return Err(bad("is encrypted".into()))
        }
        Err(ZipError::CompressionMethodNotSupported(m)) => return Err(bad(compressed(m))),
        Err(e) => return Err(bad(zip_words(&e))),
    };
    if f.compression() != CompressionMethod::Stored {
        #[allow(deprecated)]
        let m = f.compression().to_u16();
        return Err(bad(compressed(m)));
    }
    let size = f.size();
    if size > max as u64 || size > file_len as u64 {
        return Err(bad(format!(
            "claims {size} bytes, more than the {file_len}-byte file can hold"
        )));
    }
    let mut buf = Vec::with_capacity(size as usize);
    f.read_to_end(&mut buf).map_err(|e| {
        bad(format!(
            "cannot be read (truncated, or its checksum does not match?): {e}"
        ))
    })?;
    if buf.len() as u64 != size {
        return Err(bad(format!(
            "holds {} bytes, its header says {size} (truncated?)",
            buf.len()
        )));
    }
    Ok(Some(buf))
}

fn compressed(method: u16) -> String {
    let name = match method {
        8 => "deflate".to_string(),
        12 => "bzip2".to_string(),
        14 => "lzma".to_string(),
        93 => "zstd".to_string(),
        m => format!("method {m}"),
    };
    format!("is compressed ({name}); torch.save writes uncompressed entries, so the file was re-packed by another tool: re-save it with torch.save (great-infer reads only uncompressed entries)")
}

type Found = (Vec<(String, TensorRef)>, String, Vec<String>);

/// The state dict inside the unpickled object, found like tools/export_checkpoint.py does.
fn find_state_dict(u: &Unpickled) -> Result<Found, PthError> {
    let mut id = u.root;
    let mut container = "checkpoint".to_string();
    for _ in 0..=MAX_WRAPPER_DEPTH {
        let Value::Dict(d) = u.get(id) else {
            return Err(PthError::NotStateDict {
                detail: format!(
                    "{container} is a {}, not a dict of tensors",
                    u.get(id).kind()
                ),
            });
        };
        let all_tensors = !d.entries.is_empty()
            && d.entries
                .iter()
                .all(|&(_, v)| matches!(u.get(v), Value::Tensor(_)));
        if !all_tensors {
            if let Some((name, inner)) = WRAPPERS.iter().find_map(|w| {
                let v = u.dict_get(id, w)?;
                matches!(u.get(v), Value::Dict(_)).then_some((*w, v))
            }) {
                id = inner;
                container = format!("{container}['{name}']");
                continue;
            }
        }
        let mut tensors = Vec::new();
        let mut skipped = Vec::new();
        for &(k, v) in &d.entries {
            let key = match u.get(k) {
                Value::Str(s) => s.clone(),
                other => {
                    if matches!(u.get(v), Value::Tensor(_)) {
                        return Err(PthError::KeyType {
                            container,
                            kind: other.kind(),
                        });
                    }
                    skipped.push(format!("<{}>", other.kind()));
                    continue;
                }
            };
            match u.get(v) {
                Value::Tensor(t) => tensors.push((key, (**t).clone())),
                _ => skipped.push(key),
            }
        }
        if tensors.is_empty() {
            let shown: Vec<&str> = skipped.iter().take(10).map(String::as_str).collect();
            return Err(PthError::NotStateDict {
                detail: if shown.is_empty() {
                    format!("{container} is an empty dict")
                } else {
                    format!(
                        "{container} holds no tensors (its keys: {}{})",
                        shown.join(", "),
                        if skipped.len() > 10 { ", ..." } else { "" }
                    )
                },
            });
        }
        return Ok((tensors, container, skipped));
    }
    Err(PthError::NotStateDict {
        detail: format!("wrappers nest more than {MAX_WRAPPER_DEPTH} deep ({container})"),
    })
}

/// Copies the view `t` out of `storage` into a contiguous little-endian buffer.
fn gather(
    key: &str,
    t: &TensorRef,
    storage: &[u8],
    limit: usize,
    total: &mut usize,
    little: bool,
) -> Result<Vec<u8>, PthError> {
    let view_err = |detail: String| PthError::View {
        key: key.to_string(),
        shape: t.shape.clone(),
        stride: t.stride.clone(),
        offset: t.offset,
        detail,
    };
    let elem = t.storage.dtype.size();
    let storage_numel = (storage.len() / elem) as u64;
    let numel = t
        .shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| view_err("has more elements than 2^64".into()))?;
    if numel == 0 {
        return Ok(Vec::new());
    }
    if numel > storage_numel {
        return Err(view_err(format!(
            "has {numel} elements, more than its storage's {storage_numel}"
        )));
    }
    // The last element the view touches.
    let last = t
        .shape
        .iter()
        .zip(&t.stride)
        .try_fold(t.offset, |acc, (&d, &s)| {
            acc.checked_add((d - 1).checked_mul(s)?)
        })
        .ok_or_else(|| view_err("reaches past 2^64 elements".into()))?;
    if last >= storage_numel {
        return Err(view_err(format!(
            "reaches element {last} of a storage of {storage_numel} elements"
        )));
    }
    // numel <= storage_numel and both fit in memory already: no overflow below.
    let nbytes = numel as usize * elem;
    *total = total.saturating_add(nbytes);
    if *total > limit {
        return Err(PthError::TooLarge {
            key: key.to_string(),
            limit,
        });
    }
    let offset = t.offset as usize;
    let mut out = Vec::with_capacity(nbytes);
    if is_row_major(&t.shape, &t.stride) {
        out.extend_from_slice(&storage[offset * elem..offset * elem + nbytes]);
    } else {
        // Odometer over the multi-index; every index was bounded by `last` above.
        let rank = t.shape.len();
        let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
        let stride: Vec<usize> = t.stride.iter().map(|&s| s as usize).collect();
        let mut idx = vec![0usize; rank];
        let mut pos = offset;
        for _ in 0..numel {
            out.extend_from_slice(&storage[pos * elem..(pos + 1) * elem]);
            for ax in (0..rank).rev() {
                idx[ax] += 1;
                pos += stride[ax];
                if idx[ax] < shape[ax] {
                    break;
                }
                pos -= stride[ax] * shape[ax];
                idx[ax] = 0;
            }
        }
    }
    if !little && elem > 1 {
        for c in out.chunks_exact_mut(elem) {
            c.reverse();
        }
    }
    Ok(out)
}

/// Whether the strides are those of a contiguous row-major tensor (axes of size 1 may have
/// any stride).
fn is_row_major(shape: &[u64], stride: &[u64]) -> bool {
    let mut expected = 1u64;
    for (&d, &s) in shape.iter().zip(stride).rev() {
        if d != 1 && s != expected {
            return false;
        }
        expected = expected.saturating_mul(d);
    }
    true
}

/// A zip archive in torch.save's layout: `<name>/data.pkl` = `pickle`, `<name>/byteorder` =
/// `little`, `<name>/data/<key>` per storage, all stored. For tests and fuzzing: it lets a
/// hand-written pickle be read exactly as a checkpoint would.
pub fn pth_archive_bytes(name: &str, pickle: &[u8], storages: &[(&str, &[u8])]) -> Vec<u8> {
    use std::io::Write;
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(CompressionMethod::Stored)
        .last_modified_time(zip::DateTime::default());
    let mut put = |entry: String, data: &[u8]| -> zip::result::ZipResult<()> {
        w.start_file(entry, opts)?;
        w.write_all(data)?;
        Ok(())
    };
    let result = (|| {
        put(format!("{name}/data.pkl"), pickle)?;
        put(format!("{name}/byteorder"), b"little")?;
        for (key, data) in storages {
            put(format!("{name}/data/{key}"), data)?;
        }
        Ok::<_, zip::result::ZipError>(())
    })();
    // Writing to memory cannot fail; an error here would be a bug of this function.
    result.expect("in-memory zip write");
    w.finish().expect("in-memory zip write").into_inner()
}
