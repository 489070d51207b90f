//! great-data: everything about stereo data sets that is not the network.
//!
//! Where the pairs of a run come from ([`discover`]: two folders paired by file name, two
//! sorted globs paired in order as the upstream demo scripts take them, or a benchmark's own
//! folder structure for KITTI 2012/2015, Middlebury (MiddEval3), ETH3D two-view and the
//! SceneFlow test split, with each pair's ground truth), where each result goes
//! ([`Layout`]: a mirror of the input tree, or a benchmark's submission layout), how a run is
//! split across machines ([`shard`]), and how a result is scored against ground truth
//! ([`metrics`]: EPE, D1, bad-x over all and non-occluded pixels, with the definitions of
//! the upstream evaluation scripts written out in docs/evaluation.md).

mod dataset;
mod discover;
mod error;
mod layout;
pub mod metrics;

pub use dataset::Dataset;
pub use discover::{
    from_dataset, from_folders, from_globs, shard, Discovery, GroundTruth, NocSource, Pair,
    IMAGE_EXTENSIONS,
};
pub use error::DataError;
pub use layout::{check_unique, Layout, PairOutputs, TimeFile};
