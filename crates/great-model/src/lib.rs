//! great-model: the GREAT-Stereo networks built from great-infer's kernels, with layers
//! and blocks named like the PyTorch modules of the authors' code, so a model file reads
//! like the Python it mirrors and every weight is looked up by its checkpoint key.
//!
//! The graph runs in test mode only (no training branches). BatchNorm is folded into the
//! preceding convolution at load time. Where the official code computes something that
//! can be computed more cheaply with the same result, the rewrite is documented in
//! docs/architecture.md (e.g. the concat-volume stem conv).

pub mod attention;
pub mod encoder;
mod error;
pub mod igev;
mod kind;
pub mod layers;
mod memory;
pub mod mobilenet;
pub mod padder;
pub mod refiners;
pub mod trace;
pub mod update;

pub use error::{ModelError, Result};
pub use igev::{igev_optional_key, GreatIgev, IgevConfig, IgevOutput, MIN_INPUT_SIDE};
pub use kind::{ModelKind, IGEV_KEYS, RAFT_KEYS, SELECTIVE_KEYS};
pub use memory::estimate_peak_bytes;
pub use padder::InputPadder;
pub use trace::Trace;
