//! The benchmarks whose folder structure `--dataset` understands, and their splits.

use crate::DataError;
use std::fmt;

/// A stereo benchmark, as its authors distribute it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dataset {
    /// `<split>/image_2/*_10.png` + `image_3`; ground truth `training/disp_occ_0`, `disp_noc_0`.
    Kitti2015,
    /// `<split>/colored_0/*_10.png` + `colored_1`; ground truth `training/disp_occ`, `disp_noc`.
    Kitti2012,
    /// MiddEval3: `<split>/<scene>/im0.png` + `im1.png`, `disp0GT.pfm`, `mask0nocc.png`.
    Middlebury,
    /// ETH3D two-view: `two_view_<split>/<scene>/im0.png` + `im1.png`; ground truth in
    /// `two_view_training_gt/<scene>/`.
    Eth3d,
    /// FlyingThings3D test split: `frames_<pass>/TEST/*/*/left/*.png`; ground truth
    /// `disparity/TEST/*/*/left/*.pfm`.
    Sceneflow,
}

impl Dataset {
    pub const ALL: [Dataset; 5] = [
        Dataset::Kitti2015,
        Dataset::Kitti2012,
        Dataset::Middlebury,
        Dataset::Eth3d,
        Dataset::Sceneflow,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Dataset::Kitti2015 => "kitti2015",
            Dataset::Kitti2012 => "kitti2012",
            Dataset::Middlebury => "middlebury",
            Dataset::Eth3d => "eth3d",
            Dataset::Sceneflow => "sceneflow",
        }
    }

    pub fn from_name(s: &str) -> Result<Self, DataError> {
        let t = s.to_ascii_lowercase().replace(['-', '_'], "");
        Self::ALL
            .into_iter()
            .find(|d| d.name() == t)
            .ok_or_else(|| DataError::UnknownDataset(s.to_string()))
    }

    /// The splits, the first one being the default.
    pub fn splits(self) -> &'static [&'static str] {
        match self {
            Dataset::Kitti2015 | Dataset::Kitti2012 => &["training", "testing"],
            Dataset::Middlebury => &[
                "trainingH",
                "trainingF",
                "trainingQ",
                "testH",
                "testF",
                "testQ",
            ],
            Dataset::Eth3d => &["training", "test"],
            Dataset::Sceneflow => &["finalpass", "cleanpass"],
        }
    }

    /// `split`, or the default, checked against [`Self::splits`].
    pub fn split(self, split: Option<&str>) -> Result<&'static str, DataError> {
        let Some(s) = split else {
            return Ok(self.splits()[0]);
        };
        self.splits()
            .iter()
            .copied()
            .find(|k| k.eq_ignore_ascii_case(s))
            .ok_or_else(|| DataError::UnknownSplit {
                dataset: self.name(),
                split: s.to_string(),
                known: self.splits().join(", "),
            })
    }

    /// Ground-truth disparities at or above this are excluded from the scores, as the
    /// upstream evaluation scripts do for KITTI and SceneFlow (`disp_gt.abs() < 192`).
    pub fn max_gt_disparity(self) -> Option<f32> {
        match self {
            Dataset::Kitti2015 | Dataset::Kitti2012 | Dataset::Sceneflow => Some(192.0),
            Dataset::Middlebury | Dataset::Eth3d => None,
        }
    }
}

impl fmt::Display for Dataset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
