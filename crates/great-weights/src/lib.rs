//! great-weights: everything between a checkpoint file and the tensors a model is built from.
//!
//! It reads safetensors files (F32, F16, BF16, F64 converted to f32; the integer
//! `num_batches_tracked` buffers kept as known keys), strips the `module.` prefix that every
//! official (DataParallel) GREAT-Stereo checkpoint carries with one explicit all-or-none
//! remap, and hands tensors to the model builder through [`Weights`] / [`WeightPath`], a
//! candle-`VarBuilder`-like lookup by full key with a shape check. Every lookup is recorded,
//! so that after the model is built [`Weights::report`] (or, up front,
//! [`Weights::missing_keys_for`] against the model's key list) gives a [`LoadReport`] of
//! applied, missing, mismatched and unused keys with "did you mean" suggestions. This crate
//! knows no network: which keys are twins of one module and which are training-only is a
//! [`KeyPolicy`] that the model crate installs ([`Weights::with_policy`]). It also folds eval-mode BatchNorm into convolutions ([`fold_batchnorm`]),
//! implements the synth-v1 synthetic weights ([`synth`]) bit-identically to
//! `tools/synth_v1.py`, and writes safetensors files ([`write_safetensors`],
//! [`write_synth_file`]).
//!
//! PyTorch `.pth` checkpoints (the zip format of `torch.save`, torch >= 1.6) are read
//! directly and safely ([`read_pth`], and [`WeightFile::from_bytes`] / [`Weights::from_file`],
//! which tell the formats apart by content): a restricted unpickler that understands only
//! what state dicts are made of and refuses any other Python name or opcode by name, so no
//! code from a checkpoint ever runs. [`convert_pth_to_safetensors`] writes such a checkpoint
//! as safetensors (`great-infer convert`); `tools/export_checkpoint.py` does the same with
//! torch, for users who prefer it.

mod convert;
mod error;
mod file;
mod fold;
mod pickle;
mod pth;
mod report;
pub mod synth;
mod weights;
mod write;

pub use convert::{convert_pth_to_safetensors, Conversion};
pub use error::WeightError;
pub use file::{bf16_to_f32, f16_to_f32, strip_module_prefix, WeightFile, MODULE_PREFIX};
pub use fold::{fold_batchnorm, fold_batchnorm_transposed};
pub use pickle::{StorageDtype, StorageRef, TensorRef, ALLOWED_GLOBALS};
pub use pth::{
    is_bare_pickle, is_legacy_torch, is_zip, pth_archive_bytes, read_pth, PthCheckpoint, PthError,
    PthTensor, MAX_EXPANSION, WRAPPERS,
};
pub use report::{closest_key, LoadReport};
pub use weights::{BatchNormParams, KeyPolicy, WeightPath, Weights};
pub use write::{
    safetensors_bytes, synth_file_bytes, write_raw, write_safetensors, write_synth_file,
};

/// Re-exported so callers of [`write_raw`] need no direct safetensors dependency.
pub use safetensors::Dtype;
