//! Disparity error metrics, as the stereo benchmarks and the upstream evaluation scripts
//! define them (docs/evaluation.md writes each one out):
//!
//! - EPE: mean of |d_pred - d_gt| over the valid pixels;
//! - D1 (KITTI): percent of valid pixels with error > 3 px **and** > 5% of d_gt;
//! - bad-t for t in 0.5, 1, 2, 3, 4: percent of valid pixels with error > t px.
//!
//! Errors are taken in f64. A non-finite prediction is an infinite error: it counts as bad
//! at every threshold and makes EPE infinite, so a broken map cannot score well.

use crate::{DataError, GroundTruth, NocSource};
use great_tensor::Tensor;
use std::path::Path;

/// The bad-pixel thresholds reported, in px.
pub const BAD_THRESHOLDS: [f64; 5] = [0.5, 1.0, 2.0, 3.0, 4.0];

/// Sums over a set of pixels, so that scores can be pooled over many pairs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Counts {
    pub pixels: u64,
    pub error_sum: f64,
    pub d1: u64,
    pub bad: [u64; 5],
}

impl Counts {
    /// Adds one pixel with prediction `pred` and valid ground truth `gt`.
    pub fn add(&mut self, pred: f32, gt: f32) {
        let err = if pred.is_finite() {
            (pred as f64 - gt as f64).abs()
        } else {
            f64::INFINITY
        };
        self.pixels += 1;
        self.error_sum += err;
        if err > 3.0 && err > 0.05 * (gt as f64).abs() {
            self.d1 += 1;
        }
        for (b, t) in self.bad.iter_mut().zip(BAD_THRESHOLDS) {
            if err > t {
                *b += 1;
            }
        }
    }

    pub fn merge(&mut self, o: &Counts) {
        self.pixels += o.pixels;
        self.error_sum += o.error_sum;
        self.d1 += o.d1;
        for (a, b) in self.bad.iter_mut().zip(o.bad) {
            *a += b;
        }
    }

    /// The scores of these pixels; `None` when there are none.
    pub fn scores(&self) -> Option<Scores> {
        if self.pixels == 0 {
            return None;
        }
        let n = self.pixels as f64;
        Some(Scores {
            pixels: self.pixels,
            epe: self.error_sum / n,
            d1: 100.0 * self.d1 as f64 / n,
            bad: self.bad.map(|b| 100.0 * b as f64 / n),
        })
    }
}

/// EPE in px, D1 and bad-t in percent of the valid pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    pub pixels: u64,
    pub epe: f64,
    pub d1: f64,
    /// For [`BAD_THRESHOLDS`].
    pub bad: [f64; 5],
}

impl Scores {
    /// The mean of several pairs' scores, each pair weighing the same (how the upstream
    /// scripts average EPE, and Middlebury / ETH3D bad-x); `pixels` is the total.
    pub fn mean(all: &[Scores]) -> Option<Scores> {
        if all.is_empty() {
            return None;
        }
        let n = all.len() as f64;
        let mut bad = [0.0; 5];
        for s in all {
            for (b, v) in bad.iter_mut().zip(s.bad) {
                *b += v / n;
            }
        }
        Some(Scores {
            pixels: all.iter().map(|s| s.pixels).sum(),
            epe: all.iter().map(|s| s.epe).sum::<f64>() / n,
            d1: all.iter().map(|s| s.d1).sum::<f64>() / n,
            bad,
        })
    }
}

/// One pair scored: over all valid pixels, and over the non-occluded ones where the data
/// set says which they are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairCounts {
    pub all: Counts,
    pub noc: Option<Counts>,
}

/// Which ground-truth pixels count.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Validity {
    /// A ground-truth value of 0 is "no data" (KITTI PNG).
    pub zero_is_invalid: bool,
    /// Ground-truth values with |d| >= this are left out (192 for KITTI and SceneFlow in the
    /// upstream scripts).
    pub max_gt: Option<f32>,
}

impl Validity {
    fn ok(&self, d: f32) -> bool {
        d.is_finite()
            && !(self.zero_is_invalid && d == 0.0)
            && self.max_gt.is_none_or(|m| d.abs() < m)
    }
}

/// Scores `pred` against `gt` (`[H, W]` each), optionally also over `noc` (true =
/// non-occluded).
pub fn score(pred: &Tensor, gt: &Tensor, valid: Validity, noc: Option<&[bool]>) -> PairCounts {
    let mut all = Counts::default();
    let mut nocc = noc.map(|_| Counts::default());
    for (i, (&p, &g)) in pred.data().iter().zip(gt.data()).enumerate() {
        if !valid.ok(g) {
            continue;
        }
        all.add(p, g);
        if let (Some(c), Some(mask)) = (nocc.as_mut(), noc) {
            if mask[i] {
                c.add(p, g);
            }
        }
    }
    PairCounts { all, noc: nocc }
}

fn is_png(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"))
}

fn dims(t: &Tensor) -> (usize, usize) {
    let s = t.shape();
    (s[0], s[1])
}

fn same_size(
    pred_path: &Path,
    pred: &Tensor,
    gt_path: &Path,
    gt: (usize, usize),
) -> Result<(), DataError> {
    let (ph, pw) = dims(pred);
    if (ph, pw) != gt {
        return Err(DataError::SizeMismatch {
            pred: pred_path.to_path_buf(),
            gt: gt_path.to_path_buf(),
            pw,
            ph,
            gw: gt.1,
            gh: gt.0,
        });
    }
    Ok(())
}

/// Reads a prediction (any disparity format great-infer writes) and a pair's ground truth
/// from their files and scores them. KITTI PNG ground truth: 0 = invalid; PFM: inf / NaN
/// invalid; a KITTI `disp_noc` map is non-occluded where it is valid; a mask is
/// non-occluded where it is 255.
pub fn score_files(
    pred_path: &Path,
    gt: &GroundTruth,
    max_gt: Option<f32>,
) -> Result<PairCounts, DataError> {
    let pred = great_io::read_disparity(pred_path)?;
    score_prediction(&pred, pred_path, gt, max_gt)
}

/// [`score_files`] of a prediction already in memory (`[H, W]`; `pred_name` names it in
/// errors): `great-infer eval --model` scores the networks' outputs without writing them.
pub fn score_prediction(
    pred: &Tensor,
    pred_name: &Path,
    gt: &GroundTruth,
    max_gt: Option<f32>,
) -> Result<PairCounts, DataError> {
    let pred_path = pred_name;
    let truth = great_io::read_disparity(&gt.disparity)?;
    same_size(pred_path, pred, &gt.disparity, dims(&truth))?;
    let valid = Validity {
        zero_is_invalid: is_png(&gt.disparity),
        max_gt,
    };
    let noc = match &gt.noc {
        None => None,
        Some(NocSource::Disparity(p)) => {
            let d = great_io::read_disparity(p)?;
            same_size(pred_path, pred, p, dims(&d))?;
            let v = Validity {
                zero_is_invalid: is_png(p),
                max_gt: None,
            };
            Some(d.data().iter().map(|&x| v.ok(x)).collect::<Vec<bool>>())
        }
        Some(NocSource::Mask(p)) => {
            let (h, w, m) = great_io::read_mask(p)?;
            same_size(pred_path, pred, p, (h, w))?;
            Some(m.iter().map(|&x| x == 255).collect())
        }
    };
    Ok(score(pred, &truth, valid, noc.as_deref()))
}
