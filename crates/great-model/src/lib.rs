//! great-model: the GREAT-Stereo networks built from great-infer's kernels, with layers
//! and blocks named like the PyTorch modules of the authors' code, so a model file reads
//! like the Python it mirrors and every weight is looked up by its checkpoint key.
//!
//! One file per network, named after the official module ([`great_igev`], [`great_raft`],
//! [`great_selective`]; the baselines RAFT-Stereo [`raft_stereo`], [`raft_stereo_realtime`],
//! [`raft_stereo_rvc`], [`igev_stereo`], [`selective_igev`]); the blocks they share in files of their own (layers, attention,
//! refiners, encoders, cost volumes, context, update blocks, upsampling); and one entry
//! point, the [`registry`], which only lists networks: [`load_model`] turns a checkpoint into "the model in this
//! checkpoint" (detection from the keys, key checks, training-only keys, the load report),
//! and [`StereoModel::infer`] runs it on a pair. What a network is (the trait, the run
//! configuration, the descriptor each model file defines) lives in [`network`]. The official key lists and the key policy
//! of the checkpoints live in [`keys`].
//!
//! The graph runs in test mode only (no training branches). BatchNorm is folded into the
//! preceding convolution at load time. Where the official code computes something that
//! can be computed more cheaply with the same result, the rewrite is documented in
//! docs/architecture.md (e.g. the concat-volume stem conv).

pub mod attention;
pub mod bands;
pub mod context;
pub mod cost_volumes;
pub mod encoder;
mod error;
pub mod features;
pub mod great_igev;
pub mod great_raft;
pub mod great_selective;
pub mod igev_stereo;
pub mod keys;
pub mod layers;
pub mod memory;
pub mod mobilenet;
pub mod network;
pub mod padder;
pub mod raft_loop;
pub mod raft_stereo;
pub mod raft_stereo_realtime;
pub mod raft_stereo_rvc;
pub mod refiners;
pub mod registry;
pub mod selective_igev;
pub mod slabs;
pub mod trace;
pub mod update;
pub mod upsample;

pub use bands::Banding;
pub use error::{ModelError, Result};
pub use great_igev::{GreatIgev, IgevConfig};
pub use great_kernels::precision::{self, bf16_available, Precision, PrecisionError};
pub use great_raft::{GreatRaft, RaftConfig};
pub use great_selective::GreatSelective;
pub use igev_stereo::IgevStereo;
pub use keys::{IGEV_KEYS, RAFT_KEYS, SELECTIVE_KEYS};
pub use memory::{
    choose_plan, estimate_peak_bytes, estimate_peak_bytes_for, MemoryPlan, PlanChoice,
};
pub use network::{Network, RunConfig, StereoModel, StereoOutput, MIN_INPUT_SIDE};
pub use padder::InputPadder;
pub use raft_stereo::{RaftStereo, RaftStereoConfig};
pub use registry::{load_model, load_synth, LoadOptions, LoadedModel, ModelKind, NETWORKS};
pub use selective_igev::SelectiveIgev;
pub use trace::{MemoryProbe, Progress, Trace};
