//! Reading safetensors files into f32 tensors, and the `module.` prefix remap.

use std::collections::BTreeSet;
use std::path::Path;

use great_tensor::Tensor;
use safetensors::{Dtype, SafeTensors};

use crate::synth::is_num_batches_tracked;
use crate::WeightError;

/// The prefix `nn.DataParallel` puts on every key of the official checkpoints.
pub const MODULE_PREFIX: &str = "module.";

/// The contents of one safetensors file, every float tensor converted to f32.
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

    /// Parses safetensors `bytes`; `source` names them in errors (a path, usually).
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self, WeightError> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| WeightError::Corrupt {
            source_name: source.to_string(),
            size: bytes.len(),
            detail: describe_parse_error(&e, bytes.len()),
            hint: format_hint(bytes),
        })?;
        let mut tensors = Vec::with_capacity(st.len());
        let mut int_keys = BTreeSet::new();
        for (key, view) in st.iter() {
            let shape = view.shape().to_vec();
            let data = view.data();
            let values = match view.dtype() {
                Dtype::F32 => convert::<4>(data, f32::from_le_bytes),
                Dtype::F64 => convert::<8>(data, |b| f64::from_le_bytes(b) as f32),
                Dtype::F16 => convert::<2>(data, |b| f16_to_f32(u16::from_le_bytes(b))),
                Dtype::BF16 => convert::<2>(data, |b| bf16_to_f32(u16::from_le_bytes(b))),
                Dtype::I64 | Dtype::I32 if is_num_batches_tracked(key) => {
                    int_keys.insert(key.to_string());
                    continue;
                }
                other => {
                    return Err(WeightError::UnsupportedDtype {
                        source_name: source.to_string(),
                        key: key.to_string(),
                        dtype: format!("{other:?}"),
                    })
                }
            };
            let t = Tensor::new(&shape, values).map_err(|e| WeightError::Tensor {
                source_name: source.to_string(),
                key: key.to_string(),
                source: e,
            })?;
            tensors.push((key.to_string(), t));
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self {
            source: source.to_string(),
            tensors,
            int_keys,
        })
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

fn describe_parse_error(e: &safetensors::SafeTensorError, size: usize) -> String {
    use safetensors::SafeTensorError as E;
    match e {
        E::HeaderTooSmall => "file is shorter than the 8-byte header length (truncated?)".into(),
        E::InvalidHeaderLength => {
            format!("the header length points past the end of the {size}-byte file (truncated?)")
        }
        E::MetadataIncompleteBuffer => {
            "the tensor data ends before the offsets in the header say (truncated?)".into()
        }
        E::HeaderTooLarge => "header length is implausibly large (not a safetensors file?)".into(),
        other => format!("{other:?}"),
    }
}

fn format_hint(bytes: &[u8]) -> String {
    if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(&[0x80, 0x02]) {
        "; this looks like a PyTorch .pth checkpoint: convert it once with tools/export_checkpoint.py".into()
    } else {
        String::new()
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
