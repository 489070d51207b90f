//! `.pth` to safetensors without Python: the library half of `great-infer convert`.

use std::collections::BTreeSet;

use safetensors::tensor::TensorView;

use crate::file::{bf16_to_f32, f16_to_f32, MODULE_PREFIX};
use crate::pickle::StorageDtype;
use crate::pth::{read_pth, PthCheckpoint};
use crate::WeightError;

/// A converted checkpoint: the safetensors bytes and what went into them.
#[derive(Debug, Clone)]
pub struct Conversion {
    /// The safetensors file.
    pub bytes: Vec<u8>,
    /// Tensors written.
    pub tensors: usize,
    /// Elements of the floating-point tensors.
    pub float_values: usize,
    /// The dtypes written (torch names), sorted.
    pub dtypes: Vec<&'static str>,
    /// Whether the `module.` prefix was removed (asked for, and every key had it).
    pub prefix_stripped: bool,
    /// Where the state dict was found and what was skipped (see [`crate::Weights::notes`]).
    pub notes: Vec<String>,
}

/// Reads a torch.save checkpoint (`bytes`, named `source` in errors) with the restricted
/// reader and writes its state dict as safetensors: every tensor under its key (with the
/// `module.` prefix removed when `strip_module` and every key has it, kept otherwise, as
/// tools/export_checkpoint.py does), contiguous, with its own dtype, each shared storage
/// copied per key. A float tensor holding NaN or Inf is refused by name, as the loader
/// would. The metadata says `format: pt`, the converter and the source file name.
pub fn convert_pth_to_safetensors(
    bytes: &[u8],
    source: &str,
    strip_module: bool,
) -> Result<Conversion, WeightError> {
    let ckpt = read_pth(bytes).map_err(|error| WeightError::Pth {
        source_name: source.to_string(),
        size: bytes.len(),
        error: Box::new(error),
    })?;
    let PthCheckpoint {
        mut tensors,
        container,
        skipped,
    } = ckpt;
    let write_err = |detail: String| WeightError::Write {
        path: source.into(),
        detail,
    };
    let strip = strip_module && tensors.iter().all(|t| t.key.starts_with(MODULE_PREFIX));
    if strip {
        for t in &mut tensors {
            t.key.drain(..MODULE_PREFIX.len());
        }
    }
    let mut names = BTreeSet::new();
    let mut dtypes = BTreeSet::new();
    let mut float_values = 0;
    for t in &tensors {
        if !names.insert(t.key.as_str()) {
            return Err(write_err(format!("two tensors are named `{}`", t.key)));
        }
        dtypes.insert(t.dtype.name());
        if let Some((count, index, value)) = non_finite(t.dtype, &t.data) {
            return Err(WeightError::NonFinite {
                source_name: source.to_string(),
                key: t.key.clone(),
                count,
                len: t.data.len() / t.dtype.size(),
                index,
                value,
            });
        }
        if is_float(t.dtype) {
            float_values += t.data.len() / t.dtype.size();
        }
    }
    let views = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype.safetensors(), t.shape.clone(), &t.data)
                .map(|v| (t.key.as_str(), v))
                .map_err(|e| write_err(format!("tensor `{}`: {e:?}", t.key)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let name = std::path::Path::new(source)
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let meta = std::collections::HashMap::from([
        ("format".to_string(), "pt".to_string()),
        ("converter".to_string(), "great-infer convert".to_string()),
        ("source".to_string(), name),
    ]);
    let out =
        safetensors::serialize(views, &Some(meta)).map_err(|e| write_err(format!("{e:?}")))?;
    let mut notes = Vec::new();
    if container != "checkpoint" {
        notes.push(format!("state dict read from {container}"));
    }
    if !skipped.is_empty() {
        let shown: Vec<&str> = skipped.iter().take(10).map(String::as_str).collect();
        notes.push(format!(
            "{} non-tensor entries of {container} skipped: {}{}",
            skipped.len(),
            shown.join(", "),
            if skipped.len() > 10 { ", ..." } else { "" }
        ));
    }
    Ok(Conversion {
        bytes: out,
        tensors: tensors.len(),
        float_values,
        dtypes: dtypes.into_iter().collect(),
        prefix_stripped: strip,
        notes,
    })
}

fn is_float(d: StorageDtype) -> bool {
    matches!(
        d,
        StorageDtype::F32 | StorageDtype::F16 | StorageDtype::BF16 | StorageDtype::F64
    )
}

/// (count, first index, first value) of the non-finite elements of a float buffer.
fn non_finite(d: StorageDtype, data: &[u8]) -> Option<(usize, usize, f32)> {
    let value = |c: &[u8]| -> f32 {
        match d {
            StorageDtype::F32 => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            StorageDtype::F16 => f16_to_f32(u16::from_le_bytes([c[0], c[1]])),
            StorageDtype::BF16 => bf16_to_f32(u16::from_le_bytes([c[0], c[1]])),
            _ => {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            }
        }
    };
    if !is_float(d) {
        return None;
    }
    let mut first = None;
    let mut count = 0;
    for (i, c) in data.chunks_exact(d.size()).enumerate() {
        let v = value(c);
        if !v.is_finite() {
            count += 1;
            first.get_or_insert((i, v));
        }
    }
    first.map(|(i, v)| (count, i, v))
}
