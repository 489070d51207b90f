//! The one error type of this crate. Every variant names where the weights came from
//! (`source`: a file path, or a description such as `synth-v1 seed 0`) and, where one is
//! involved, the key.

use std::path::PathBuf;

use crate::report::LoadReport;

/// Everything that can go wrong between a weights file and a built model.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    // ---- opening and parsing files ----
    /// The file does not exist.
    #[error("weights file `{}` does not exist", path.display())]
    NotFound { path: PathBuf },

    /// The file exists but could not be read.
    #[error("cannot read weights file `{}`: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The bytes are not a valid safetensors file (truncated, corrupt, or another format).
    #[error("weights file `{source_name}` ({size} bytes) is not a valid safetensors file: {detail}{hint}")]
    Corrupt {
        source_name: String,
        size: usize,
        detail: String,
        /// An extra sentence when the bytes look like a known other format.
        hint: String,
    },

    /// A PyTorch `.pth` checkpoint that cannot be read (or is refused: a pickle that would
    /// run code).
    #[error("weights file `{source_name}` ({size} bytes): {error}")]
    Pth {
        source_name: String,
        size: usize,
        #[source]
        error: Box<crate::pth::PthError>,
    },

    /// A tensor of a dtype this importer does not convert.
    #[error("weights file `{source_name}`: tensor `{key}` has dtype {dtype}, expected F32, F16, BF16 or F64 (I64 only for num_batches_tracked)")]
    UnsupportedDtype {
        source_name: String,
        key: String,
        dtype: String,
    },

    /// A tensor holds NaN or infinite values.
    #[error("weights file `{source_name}`: tensor `{key}` holds {count} non-finite value(s) of {len} (first: {value} at flat index {index}); a NaN or Inf weight would silently give a wrong disparity")]
    NonFinite {
        source_name: String,
        key: String,
        count: usize,
        len: usize,
        index: usize,
        value: f32,
    },

    // ---- lookups ----
    /// The model asked for a key that is not there.
    #[error("weights `{source_name}`: missing tensor `{key}` (expected shape {expected:?}){}", suggestion_text(.suggestion))]
    Missing {
        source_name: String,
        key: String,
        expected: Vec<usize>,
        suggestion: Option<String>,
    },

    /// The key is there with another shape.
    #[error("weights `{source_name}`: tensor `{key}` has shape {found:?}, the model expects {expected:?}")]
    ShapeMismatch {
        source_name: String,
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    /// A whole load did not fit the model; the report lists every problem.
    #[error("{0}")]
    Load(Box<LoadReport>),

    // ---- key lists, folding, writing ----
    /// A line of a `key<TAB>[shape]<TAB>dtype` list could not be parsed.
    #[error("key list line {line}: {reason}: `{text}`")]
    KeyList {
        line: usize,
        text: String,
        reason: String,
    },

    /// BatchNorm folding was given parameters that do not fit the convolution.
    #[error(
        "fold_batchnorm: {what} has {found} values, the convolution has {expected} output channels"
    )]
    FoldShape {
        what: &'static str,
        expected: usize,
        found: usize,
    },

    /// BatchNorm folding was given a weight without the output-channel axis.
    #[error("fold_batchnorm: convolution weight of shape {shape:?} has no axis {axis}")]
    FoldRank { shape: Vec<usize>, axis: usize },

    /// Writing a safetensors file failed.
    #[error("cannot write weights file `{}`: {detail}", path.display())]
    Write { path: PathBuf, detail: String },

    /// A tensor could not be built (a length that does not match its shape).
    #[error("weights `{source_name}`: tensor `{key}`: {source}")]
    Tensor {
        source_name: String,
        key: String,
        #[source]
        source: great_tensor::TensorError,
    },
}

fn suggestion_text(s: &Option<String>) -> String {
    match s {
        Some(k) => format!("; did you mean `{k}`?"),
        None => String::new(),
    }
}
