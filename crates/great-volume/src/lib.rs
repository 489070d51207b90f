//! great-volume: the stereo-specific parts of GREAT-Stereo between features and updates.
//!
//! * the concat volume and an exact factorisation of the first 3-D stem conv over it, so
//!   the 2C-channel volume itself is never built;
//! * IGEV-Stereo's group-wise correlation volume (`build_gwc_volume`);
//! * the all-pairs (local) correlation volume and the `CombinedVolumeSampler` that looks
//!   up 162 features per pixel from the global (excitive attention) and local pyramids
//!   (GREAT-IGEV, GREAT-Selective);
//! * RAFT-Stereo's scaled all-pairs correlation pyramid and its lookup at absolute
//!   coordinates (`CorrPyramid`, GREAT-RAFT);
//! * for both samplers, a lean way (`new_lean`) that stores no pyramid and computes each
//!   lookup's taps from the match features (a GEMM over just the columns a block of
//!   pixels reads), with the same output bits as the stored pyramids;
//! * the ConvGRU gate arithmetic of the update blocks (with or without context biases) and
//!   the Selective GRU's blend of its small and large branches.

mod concat;
mod gru;
mod gwc;
mod lean;
mod sampler;

pub use concat::{
    build_concat_volume, concat_volume_conv, put_depth_slice, put_depth_slice_rows,
    ConcatVolumeConv,
};
pub use gru::{
    gru_combine, gru_combine_band, gru_combine_rows, gru_gates, gru_gates_band, gru_gates_rows,
    gru_gates_stacked, selective_mix, selective_mix_band,
};
pub use gwc::build_gwc_volume;
pub use sampler::{local_correlation, CombinedVolumeSampler, CorrPyramid};
