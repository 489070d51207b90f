//! Reading weights files (safetensors, or `.pth` through [`crate::pth`]) into f32 tensors,
//! and the `module.` prefix remap.

use std::collections::BTreeSet;
use std::path::Path;

use great_tensor::Tensor;
use safetensors::{Dtype, SafeTensors};

use crate::pth::{is_bare_pickle, is_legacy_torch, is_zip, read_pth, PthCheckpoint};
use crate::synth::is_num_batches_tracked;
use crate::WeightError;

/// The prefix `nn.DataParallel` puts on every key of the official checkpoints.
pub const MODULE_PREFIX: &str = "module.";

/// The contents of one weights file (safetensors or `.pth`), every float tensor converted to
/// f32.
///
/// Keys are exactly as stored (no remap); [`Weights::from_file`](crate::Weights::from_file)
/// applies [`strip_module_prefix`].
#[derive(Debug, Clone)]
pub struct WeightFile {
    /// Where the bytes came from, for error messages.
    pub source: String,
    /// Float tensors, sorted by key.
    pub tensors: Vec<(String, Tensor)>,
    /// Integer `num_batches_tracked` buffers: known keys, no values kept.
    pub int_keys: BTreeSet<String>,
    /// What the reader wants the user to know (a `.pth` wrapper unpacked, entries skipped).
    pub notes: Vec<String>,
}

impl WeightFile {
    /// Reads and parses `path`.
    pub fn open(path: &Path) -> Result<Self, WeightError> {
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => WeightError::NotFound {
                path: path.to_path_buf(),
            },
            _ => WeightError::Read {
                path: path.to_path_buf(),
                source: e,
            },
        })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parses weights `bytes`; `source` names them in errors (a path, usually). The format
    /// is taken from the content: a zip archive is read as a PyTorch `.pth` checkpoint
    /// ([`crate::read_pth`]; a legacy or bare-pickle torch file gets its own error),
    /// anything else as safetensors.
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self, WeightError> {
        if is_zip(bytes) || is_legacy_torch(bytes) || is_bare_pickle(bytes) {
            let ckpt = read_pth(bytes).map_err(|error| WeightError::Pth {
                source_name: source.to_string(),
                size: bytes.len(),
                error: Box::new(error),
            })?;
            return Self::from_pth(ckpt, source);
        }
        let st = SafeTensors::deserialize(bytes).map_err(|e| WeightError::Corrupt {
            source_name: source.to_string(),
            size: bytes.len(),
            detail: describe_parse_error(&e, bytes),
            hint: String::new(),
        })?;
        let mut out = Self::empty(source);
        for (key, view) in st.iter() {
            out.add(key, view.dtype(), view.shape(), view.data())?;
        }
        out.tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(out)
    }

    /// The tensors of a parsed `.pth` checkpoint, converted like a safetensors file's.
    pub fn from_pth(ckpt: PthCheckpoint, source: &str) -> Result<Self, WeightError> {
        let mut out = Self::empty(source);
        for t in &ckpt.tensors {
            out.add(&t.key, t.dtype.safetensors(), &t.shape, &t.data)?;
        }
        out.tensors.sort_by(|a, b| a.0.cmp(&b.0));
        if ckpt.container != "checkpoint" {
            out.notes
                .push(format!("state dict read from {}", ckpt.container));
        }
        if !ckpt.skipped.is_empty() {
            let shown: Vec<&str> = ckpt.skipped.iter().take(10).map(String::as_str).collect();
            out.notes.push(format!(
                "{} non-tensor entries of {} skipped: {}{}",
                ckpt.skipped.len(),
                ckpt.container,
                shown.join(", "),
                if ckpt.skipped.len() > 10 { ", ..." } else { "" }
            ));
        }
        Ok(out)
    }

    fn empty(source: &str) -> Self {
        Self {
            source: source.to_string(),
            tensors: Vec::new(),
            int_keys: BTreeSet::new(),
            notes: Vec::new(),
        }
    }

    /// Converts one tensor (little-endian `data` of `dtype`, already checked to hold
    /// `prod(shape)` elements) to f32, or records an integer `num_batches_tracked` key.
    fn add(
        &mut self,
        key: &str,
        dtype: Dtype,
        shape: &[usize],
        data: &[u8],
    ) -> Result<(), WeightError> {
        let source = self.source.as_str();
        let values = match dtype {
            Dtype::F32 => convert::<4>(data, f32::from_le_bytes),
            Dtype::F64 => convert::<8>(data, |b| f64::from_le_bytes(b) as f32),
            Dtype::F16 => convert::<2>(data, |b| f16_to_f32(u16::from_le_bytes(b))),
            Dtype::BF16 => convert::<2>(data, |b| bf16_to_f32(u16::from_le_bytes(b))),
            Dtype::I64 | Dtype::I32 if is_num_batches_tracked(key) => {
                self.int_keys.insert(key.to_string());
                return Ok(());
            }
            other => {
                return Err(WeightError::UnsupportedDtype {
                    source_name: source.to_string(),
                    key: key.to_string(),
                    dtype: format!("{other:?}"),
                })
            }
        };
        // A NaN or Inf weight gives a plausible-looking, wrong disparity (NaN turns into
        // 0 or vanishes in a max somewhere): refuse it here, by name.
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(WeightError::NonFinite {
                source_name: source.to_string(),
                key: key.to_string(),
                count: values.iter().filter(|v| !v.is_finite()).count(),
                len: values.len(),
                index,
                value: values[index],
            });
        }
        let t = Tensor::new(shape, values).map_err(|e| WeightError::Tensor {
            source_name: source.to_string(),
            key: key.to_string(),
            source: e,
        })?;
        self.tensors.push((key.to_string(), t));
        Ok(())
    }
}

/// Little-endian elements of `N` bytes, converted. safetensors has already checked that
/// the byte count is `prod(shape) * N`.
fn convert<const N: usize>(data: &[u8], f: impl Fn([u8; N]) -> f32) -> Vec<f32> {
    data.chunks_exact(N)
        .map(|c| {
            let mut b = [0u8; N];
            b.copy_from_slice(c);
            f(b)
        })
        .collect()
}

/// IEEE binary16 to f32, exact (subnormals, infinities and NaN included).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let man = u32::from(h & 0x3ff);
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // subnormal: m * 2^-24, exact in f32
            let v = m as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, 0) => sign | 0x7f80_0000,
        (0x1f, m) => sign | 0x7fc0_0000 | (m << 13),
        (e, m) => sign | ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// bfloat16 to f32: the top half of an f32, exact.
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

/// The safetensors parse error in words: what is wrong with the file, not the variant name.
fn describe_parse_error(e: &safetensors::SafeTensorError, bytes: &[u8]) -> String {
    use safetensors::SafeTensorError as E;
    let size = bytes.len();
    match e {
        E::HeaderTooSmall => "file is shorter than the 8-byte header length (truncated?)".into(),
        E::InvalidHeaderLength => {
            format!("the header length points past the end of the {size}-byte file (truncated?)")
        }
        E::MetadataIncompleteBuffer => {
            "the tensor data does not end where the offsets in the header say: the file is truncated or has bytes appended".into()
        }
        E::HeaderTooLarge => "the header length field is larger than 100 MB (not a safetensors file?)".into(),
        E::InvalidHeader => "the header is not valid UTF-8 text (not a safetensors file?)".into(),
        E::InvalidHeaderStart => "the header does not start with `{` (not a safetensors file?)".into(),
        E::InvalidHeaderDeserialization => {
            format!("the header is not a safetensors tensor table: {}", header_json_problem(bytes))
        }
        E::TensorInvalidInfo => "a tensor's byte range in the header does not match its dtype and shape".into(),
        E::InvalidOffset(key) => format!(
            "tensor `{key}`: its data offsets overlap another tensor, leave a gap or point outside the file"
        ),
        E::ValidationOverflow => {
            "a tensor's shape in the header is so large that its size overflows".into()
        }
        E::InvalidTensorView(dtype, shape, n) => format!(
            "a {dtype:?} tensor of shape {shape:?} cannot be built from {n} bytes"
        ),
        E::TensorNotFound(key) => format!("tensor `{key}` is listed but not found"),
        E::IoError(err) => format!("I/O error: {err}"),
        E::JsonError(err) => format!("the header is not valid JSON: {err}"),
    }
}

/// Why the header (whose length the 8-byte prefix gives) failed to deserialise: invalid
/// JSON (with serde's line and column) or JSON of the wrong shape.
fn header_json_problem(bytes: &[u8]) -> String {
    let header = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
        .and_then(|n| usize::try_from(n).ok())
        .and_then(|n| bytes.get(8..8usize.checked_add(n)?))
        .and_then(|h| std::str::from_utf8(h).ok());
    let Some(header) = header else {
        return "unreadable header".into();
    };
    match serde_json::from_str::<serde_json::Value>(header) {
        Err(e) => format!("invalid JSON ({e})"),
        Ok(serde_json::Value::Object(map)) => {
            for (k, v) in &map {
                if k == "__metadata__" {
                    let ok = v
                        .as_object()
                        .is_some_and(|m| m.values().all(|x| x.is_string()));
                    if !ok {
                        return "`__metadata__` must map names to strings".into();
                    }
                    continue;
                }
                let Some(t) = v.as_object() else {
                    return format!(
                        "entry `{k}` is not an object with dtype, shape and data_offsets"
                    );
                };
                for field in ["dtype", "shape", "data_offsets"] {
                    if !t.contains_key(field) {
                        return format!("tensor `{k}` has no `{field}`");
                    }
                }
                if !t["dtype"].is_string() {
                    return format!("tensor `{k}`: `dtype` is not a string");
                }
                let known = [
                    "BOOL", "U8", "I8", "F8_E5M2", "F8_E4M3", "I16", "U16", "F16", "BF16", "I32",
                    "U32", "F32", "F64", "I64", "U64",
                ];
                if let Some(d) = t["dtype"].as_str() {
                    if !known.contains(&d) {
                        return format!("tensor `{k}` has the unknown dtype {d:?}");
                    }
                }
                let non_negative_ints = |v: &serde_json::Value| {
                    v.as_array()
                        .is_some_and(|a| a.iter().all(|x| x.as_u64().is_some()))
                };
                if !non_negative_ints(&t["shape"]) {
                    return format!("tensor `{k}`: `shape` is not a list of non-negative integers");
                }
                if !non_negative_ints(&t["data_offsets"])
                    || t["data_offsets"].as_array().map(Vec::len) != Some(2)
                {
                    return format!(
                        "tensor `{k}`: `data_offsets` is not a pair of non-negative integers"
                    );
                }
            }
            "unexpected layout".into()
        }
        Ok(_) => "the header is JSON but not an object".into(),
    }
}

/// The explicit `module.` remap: when EVERY key starts with `module.` (a checkpoint saved
/// from `nn.DataParallel`), the prefix is removed from all of them and `true` is returned;
/// otherwise (no key, or only some keys, carry it) nothing changes and `false` is returned,
/// so a half-prefixed file shows up in the load report instead of being half-renamed.
pub fn strip_module_prefix<T>(
    entries: &mut [(String, T)],
    int_keys: &mut BTreeSet<String>,
) -> bool {
    let all = !(entries.is_empty() && int_keys.is_empty())
        && entries.iter().all(|(k, _)| k.starts_with(MODULE_PREFIX))
        && int_keys.iter().all(|k| k.starts_with(MODULE_PREFIX));
    if !all {
        return false;
    }
    for (k, _) in entries.iter_mut() {
        k.drain(..MODULE_PREFIX.len());
    }
    *int_keys = int_keys
        .iter()
        .map(|k| k[MODULE_PREFIX.len()..].to_string())
        .collect();
    true
}
