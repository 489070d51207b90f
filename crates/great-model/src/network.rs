//! What a network is, apart from which networks there are: the [`StereoModel`] trait every
//! loaded network implements, the run configuration, the [`Network`] descriptor each model
//! file defines, and the input checks all networks share. The model files and the
//! [`crate::registry`] both import this module; the registry only lists networks.

use crate::padder::InputPadder;
use crate::trace::Trace;
use crate::{ModelError, Result};
use great_tensor::Tensor;
use great_weights::{KeyPolicy, Weights};

/// Smallest image side accepted. Inputs are padded to a multiple of 32 (the 1/32 level of
/// the feature pyramid must exist); below 16 pixels more than half of the padded image
/// would be replicated border, and the result would say little about the input.
pub const MIN_INPUT_SIDE: usize = 16;

/// Inputs are padded to a multiple of this (`InputPadder(divis_by=32)`).
pub const PAD_MULTIPLE: usize = 32;

/// Options of a run that are not in the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunConfig {
    /// Maximum disparity at full resolution (GREAT-IGEV / -Selective: the excitive volume
    /// has max_disp / 4 levels; GREAT-RAFT has no disparity range and ignores it).
    pub max_disp: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { max_disp: 192 }
    }
}

/// Output of one forward, in the official test mode.
#[derive(Debug, Clone)]
pub struct StereoOutput {
    /// Disparity `[1, 1, H, W]` (after [`StereoModel::infer`]: at the input size, padding
    /// cropped; after [`StereoModel::forward_padded`]: at the padded size).
    pub disparity: Tensor,
    /// The official forward's first test-mode output, at 1/4 of the padded size
    /// `[1, 1, H/4, W/4]`: GREAT-IGEV's / -Selective's initial disparity (before any GRU
    /// iteration), GREAT-RAFT's final low-resolution x-flow (minus the disparity).
    pub low_res: Tensor,
}

/// A loaded GREAT-Stereo network.
pub trait StereoModel: Send + Sync {
    /// The network on inputs already padded to multiples of [`PAD_MULTIPLE`], values
    /// 0..255 `[1, 3, H, W]`, `iters` >= 1 GRU iterations. The images are consumed: each
    /// is normalised in place and dropped once the network is past it (at Middlebury-F
    /// a padded copy of each is 72 MB the later stages need not hold).
    fn forward_padded(
        &self,
        left: Tensor,
        right: Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput>;

    /// Full inference on one pair of images `[1, 3, H, W]` with values 0..255: checks the
    /// pair, pads to a multiple of 32 (replicate, centred), runs `iters` GRU iterations and
    /// crops back.
    fn infer(
        &self,
        left: &Tensor,
        right: &Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        let padder = check_pair(left, right, iters)?;
        let (l, r) = (padder.pad(left)?, padder.pad(right)?);
        run_padded(self, &padder, (l, r), iters, trace)
    }

    /// [`StereoModel::infer`] on images the caller no longer needs: each is dropped once
    /// its padded copy is made, so that the run does not hold both (at Middlebury-F the
    /// two images are 135 MiB of f32).
    fn infer_owned(
        &self,
        left: Tensor,
        right: Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        let padder = check_pair(&left, &right, iters)?;
        let l = padder.pad(&left)?;
        drop(left);
        let r = padder.pad(&right)?;
        drop(right);
        run_padded(self, &padder, (l, r), iters, trace)
    }
}

/// The network on a padded pair, its outputs cropped back by `padder`.
fn run_padded<M: StereoModel + ?Sized>(
    model: &M,
    padder: &InputPadder,
    (left, right): (Tensor, Tensor),
    iters: usize,
    trace: &mut Trace,
) -> Result<StereoOutput> {
    let _spare = SpareBuffers::for_plan(&trace.plan());
    let out = model.forward_padded(left, right, iters, trace)?;
    Ok(StereoOutput {
        disparity: padder.unpad(&out.disparity)?,
        low_res: out.low_res,
    })
}

/// The freed-buffer pool as a run's plan wants it, restored when the run ends.
struct SpareBuffers(Option<Option<usize>>);

impl SpareBuffers {
    fn for_plan(plan: &crate::memory::MemoryPlan) -> Self {
        Self((!plan.keep_spare_buffers).then(|| great_tensor::limit_spare_buffers(Some(0))))
    }
}

impl Drop for SpareBuffers {
    fn drop(&mut self) {
        if let Some(previous) = self.0 {
            great_tensor::limit_spare_buffers(previous);
        }
    }
}

/// Checks a stereo pair and an iteration count the way every network needs them; returns
/// the padder for the pair's size.
pub fn check_pair(left: &Tensor, right: &Tensor, iters: usize) -> Result<InputPadder> {
    let (n, c, h, w) = left.dims4("infer")?;
    if left.shape() != right.shape() {
        return Err(ModelError::Input(format!(
            "left is {}x{} but right is {}x{}: a stereo pair must have equal sizes",
            w,
            h,
            right.shape().get(3).copied().unwrap_or(0),
            right.shape().get(2).copied().unwrap_or(0)
        )));
    }
    if n != 1 || c != 3 {
        return Err(ModelError::Input(format!(
            "expected one RGB image [1, 3, H, W], got {:?}",
            left.shape()
        )));
    }
    check_iters(iters)?;
    if h < MIN_INPUT_SIDE || w < MIN_INPUT_SIDE {
        return Err(ModelError::Input(format!(
            "images of {w}x{h} are too small: at least {MIN_INPUT_SIDE}x{MIN_INPUT_SIDE} pixels are needed"
        )));
    }
    Ok(InputPadder::new(h, w, PAD_MULTIPLE))
}

/// Iteration counts below 1 are refused (the output is the last iteration's upsampling).
pub fn check_iters(iters: usize) -> Result<()> {
    if iters == 0 {
        return Err(ModelError::Input("iterations must be at least 1".into()));
    }
    Ok(())
}

/// Checks padded inputs for [`StereoModel::forward_padded`].
pub fn check_padded(left: &Tensor, right: &Tensor, iters: usize) -> Result<()> {
    let (n, c, h, w) = left.dims4("forward_padded")?;
    if left.shape() != right.shape() || n != 1 || c != 3 {
        return Err(ModelError::Input(format!(
            "forward_padded needs two [1, 3, H, W] images of one size, got {:?} and {:?}",
            left.shape(),
            right.shape()
        )));
    }
    if h == 0 || w == 0 || h % PAD_MULTIPLE != 0 || w % PAD_MULTIPLE != 0 {
        return Err(ModelError::Input(format!(
            "forward_padded needs sizes that are positive multiples of {PAD_MULTIPLE}, got {w}x{h}"
        )));
    }
    check_iters(iters)
}

/// `2 * (x / 255) - 1`, the input normalisation of every GREAT network, in the image's own
/// storage.
pub fn normalize_image(mut x: Tensor) -> Tensor {
    x.map_inplace(|v| 2.0 * (v / 255.0) - 1.0);
    x
}

/// One network of the registry.
pub struct Network {
    /// Command-line name (`great-igev`).
    pub name: &'static str,
    /// The name the paper and the upstream README use (`GREAT-IGEV`, `RAFT-Stereo`).
    pub title: &'static str,
    /// The upstream repository (`owner/name`).
    pub repo: &'static str,
    /// The official model file it mirrors, in `repo`.
    pub official: &'static str,
    /// The released checkpoints this entry reads, as upstream names them (empty: the
    /// upstream README links them without fixed file names).
    pub checkpoints: &'static [&'static str],
    /// Iterations of the upstream evaluation script (`--valid_iters`).
    pub default_iters: usize,
    /// Every key of the official state dict (`key<TAB>[shape]<TAB>dtype` per line).
    pub keys: &'static str,
    /// Its aliases and training-only keys.
    pub policy: KeyPolicy,
    /// Its peak-memory estimate (see [`crate::estimate_peak_bytes`]).
    pub memory: crate::memory::MemoryModel,
    /// Its peak-memory estimate under the lean plan ([`crate::MemoryPlan::lean`]).
    pub lean_memory: crate::memory::MemoryModel,
    /// The finest GRU level under the lean plan ([`crate::MemoryPlan::lean_for`]): in
    /// bands of this many rows, or whole where the GRU loop is not the lean plan's peak.
    pub lean_gru: crate::bands::Banding,
    /// `Some(other)`: a checkpoint of this entry is accepted when the network `other` is
    /// requested (RAFT-Stereo's RVC model is one of RAFT-Stereo's released checkpoints, told
    /// apart from the others by its keys).
    pub variant_of: Option<&'static str>,
    /// Builds the network from weights read under `policy`.
    pub build: fn(&Weights, &RunConfig) -> Result<Box<dyn StereoModel>>,
}
