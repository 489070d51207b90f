//! Writing safetensors files: f32 tensors plus int64-zero buffers, via a temporary name.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use great_tensor::Tensor;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

use crate::synth::{is_num_batches_tracked, synth_tensor};
use crate::WeightError;

/// Writes `tensors` as F32 and `int64_zeros` (e.g. `num_batches_tracked`) as I64 zeros to
/// `path`. The bytes go to a temporary file beside `path` that is renamed at the end, so a
/// failed write leaves no partial file under `path`. Duplicate names are an error.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    int64_zeros: &[(String, Vec<usize>)],
) -> Result<(), WeightError> {
    let bytes = safetensors_bytes(tensors, int64_zeros).map_err(|detail| WeightError::Write {
        path: path.to_path_buf(),
        detail,
    })?;
    write_bytes(path, &bytes)
}

/// The safetensors file of [`write_safetensors`], in memory (for callers that write it
/// themselves); the error is a description.
pub fn safetensors_bytes(
    tensors: &[(String, Tensor)],
    int64_zeros: &[(String, Vec<usize>)],
) -> Result<Vec<u8>, String> {
    let fail = |detail: String| detail;
    let mut names = BTreeSet::new();
    let mut buffers: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in tensors {
        if !names.insert(name.as_str()) {
            return Err(fail(format!("duplicate tensor name `{name}`")));
        }
        let bytes = t.data().iter().flat_map(|v| v.to_le_bytes()).collect();
        buffers.push((name.clone(), Dtype::F32, t.shape().to_vec(), bytes));
    }
    for (name, shape) in int64_zeros {
        if !names.insert(name.as_str()) {
            return Err(fail(format!("duplicate tensor name `{name}`")));
        }
        let n: usize = shape.iter().product();
        buffers.push((name.clone(), Dtype::I64, shape.clone(), vec![0u8; n * 8]));
    }
    raw_bytes(&buffers)
}

/// Writes raw little-endian buffers of any dtype (used for F16/BF16 test files too).
pub fn write_raw(
    path: &Path,
    buffers: &[(String, Dtype, Vec<usize>, Vec<u8>)],
) -> Result<(), WeightError> {
    let bytes = raw_bytes(buffers).map_err(|detail| WeightError::Write {
        path: path.to_path_buf(),
        detail,
    })?;
    write_bytes(path, &bytes)
}

fn raw_bytes(buffers: &[(String, Dtype, Vec<usize>, Vec<u8>)]) -> Result<Vec<u8>, String> {
    let fail = |detail: String| detail;
    let views = buffers
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.as_str(), v))
                .map_err(|e| fail(format!("tensor `{name}`: {e:?}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, &None).map_err(|e| fail(format!("{e:?}")))
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), WeightError> {
    let fail = |detail: String| WeightError::Write {
        path: path.to_path_buf(),
        detail,
    };
    let tmp = temp_name(path);
    let result = std::fs::write(&tmp, bytes).and_then(|_| std::fs::rename(&tmp, path));
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(fail(e.to_string()));
    }
    Ok(())
}

fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "weights".into());
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// The CLI hook: synth-v1 weights (seed `seed`) for a parsed key list, every key written
/// as `prefix + key` (e.g. `module.` to mimic an official checkpoint), the values always
/// computed from the bare key. `num_batches_tracked` keys are written as I64 zeros.
pub fn write_synth_file(
    keys: &[(String, Vec<usize>, String)],
    seed: u64,
    prefix: &str,
    path: &Path,
) -> Result<(), WeightError> {
    let (tensors, ints) = synth_tensors(keys, seed, prefix);
    write_safetensors(path, &tensors, &ints)
}

/// The file [`write_synth_file`] writes, in memory.
pub fn synth_file_bytes(
    keys: &[(String, Vec<usize>, String)],
    seed: u64,
    prefix: &str,
) -> Result<Vec<u8>, WeightError> {
    let (tensors, ints) = synth_tensors(keys, seed, prefix);
    safetensors_bytes(&tensors, &ints).map_err(|detail| WeightError::Write {
        path: PathBuf::from("<memory>"),
        detail,
    })
}

type SynthTensors = (Vec<(String, Tensor)>, Vec<(String, Vec<usize>)>);

fn synth_tensors(keys: &[(String, Vec<usize>, String)], seed: u64, prefix: &str) -> SynthTensors {
    let mut tensors = Vec::with_capacity(keys.len());
    let mut ints = Vec::new();
    for (key, shape, _dtype) in keys {
        let name = format!("{prefix}{key}");
        if is_num_batches_tracked(key) {
            ints.push((name, shape.clone()));
        } else {
            let v = synth_tensor(key, shape, seed);
            tensors.push((name, Tensor::from_fn(shape, |i| v[i])));
        }
    }
    (tensors, ints)
}
