//! An estimate of a run's peak memory, made before the compute so that a pair too large
//! for the machine is refused with a number instead of being killed halfway.
//!
//! The estimate is a fit of measured peak resident memory (`VmHWM`) to the sizes that
//! drive it: the fixed part (weights, prepared kernels, the program), a part proportional
//! to the padded pixel count (feature maps, the full-resolution context network), and a
//! part proportional to pixels times disparity levels (the cost volumes). The coefficients
//! and the measurements behind them are in docs/performance.md ("Memory estimate").

use crate::bands::Banding;
use crate::{InputPadder, ModelKind};

/// How a run trades time for memory. The default computes every stage on whole maps;
/// the lean plan ([`MemoryPlan::lean`]) is for a pair whose whole-map peak would not fit,
/// and computes the same bits (tests/memory_plan.rs) in less memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryPlan {
    /// The context network's trunk (7x7 conv, layer1..layer3): whole, or in bands of
    /// this many rows of its 1/4-resolution output (`crate::bands`).
    pub context_trunk: Banding,
    /// The context network before the cost volume, and the IGEV trunk one image at a
    /// time: the context's outputs are then what waits while the volume is built, not
    /// the volumes (several times larger) while the context network runs.
    pub context_first: bool,
    /// Freed large buffers kept for reuse (three at most), and the GRU loop's mid-size
    /// ones (256 MiB at most): at full resolution they are gigabytes of resident memory
    /// no tensor uses.
    pub keep_spare_buffers: bool,
    /// The finest GRU level's update every iteration (motion encoder, ConvGRU, head):
    /// whole, or in `ceil(rows / n)` bands of its `rows` for `Rows(n)` (`crate::update`).
    pub gru_bands: Banding,
}

impl Default for MemoryPlan {
    fn default() -> Self {
        Self {
            context_trunk: Banding::Whole,
            context_first: false,
            keep_spare_buffers: true,
            gru_bands: Banding::Whole,
        }
    }
}

impl MemoryPlan {
    /// Rows of the context trunk's 1/4-resolution output per band in the lean plan: 128,
    /// i.e. 512 image rows and a halo of 64 image rows on each inner side, recomputed
    /// (the trunk's work grows by 1.19x at Middlebury-F's 2016 padded rows; its band's
    /// maps, 0.5 GB each at 2976 columns, stay below the GRU loop's peak).
    pub const LEAN_BAND_ROWS: usize = 128;

    /// The lean plan.
    pub fn lean() -> Self {
        Self {
            context_trunk: Banding::Rows(Self::LEAN_BAND_ROWS),
            context_first: true,
            keep_spare_buffers: false,
            // 3 bands at Middlebury-F's 504 rows (1/4 resolution): 0.40x the whole step's
            // transient for 1.10x the fine level's conv work (docs/performance.md).
            gru_bands: Banding::Rows(192),
        }
    }

    pub fn is_lean(&self) -> bool {
        *self != Self::default()
    }
}

/// Per-network coefficients of `bytes = fixed + per_pixel * P + per_pixel_disparity * P * D`
/// with P the padded pixel count and D = max_disp (each registry entry holds its own).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryModel {
    pub fixed: f64,
    pub per_pixel: f64,
    pub per_pixel_disparity: f64,
}

impl MemoryModel {
    /// Least-squares fit (relative error) of 9 GREAT-IGEV runs from 64x128 to 768x1024 and
    /// max_disp 192..768 on the 2-core Xeon: every run within 8% of its VmHWM; the fixed part
    /// then grew by 54 MB with the update block on Winograd F(4x4) (36 instead of 16
    /// transformed kernels per layer, larger per-thread tiles), re-measured at three sizes.
    /// Also used for
    /// GREAT-Selective (the same volumes; at 384x1248 it gives 871 MiB against a measured
    /// 886-898 MiB).
    pub const IGEV_FIT: MemoryModel = MemoryModel {
        fixed: 238e6,
        per_pixel: 676.0,
        per_pixel_disparity: 4.40,
    };

    /// IGEV-Stereo: fit (relative least squares) to its peaks (`--timings`, 1 iteration, 2
    /// threads, AMD EPYC Zen 3) at 128x256, 256x512, 384x1248, 544x960 (max_disp 192) and
    /// 384x1248 at max_disp 384: 232 / 399 / 911 / 973 / 933 MiB, each estimate within 4%.
    /// Its group-wise volume has 8 channels (GREAT's concat stems 96), so the disparity
    /// term is small and the full-resolution context network sets the peak.
    pub const IGEV_STEREO_FIT: MemoryModel = MemoryModel {
        fixed: 195e6,
        per_pixel: 1565.0,
        per_pixel_disparity: 0.178,
    };

    /// Selective-IGEV, fit the same way: 268 / 427 / 861 / 916 / 937 MiB, each estimate
    /// within 5%.
    pub const SELECTIVE_IGEV_FIT: MemoryModel = MemoryModel {
        fixed: 242e6,
        per_pixel: 1250.0,
        per_pixel_disparity: 0.770,
    };

    /// GREAT-RAFT: no disparity range, so no per-disparity term; the peak is in the
    /// full-resolution feature and context networks. Fit to its peak (`--timings`, 1
    /// iteration, 2 threads) at 192x624 (321 MiB), 384x1248 (790), 512x1536 (1205) and
    /// 768x1024 (1205): each estimate within +1% of the measurement. The correlation
    /// pyramid (P * W / 16 floats per level) stays below the full-resolution maps at these
    /// sizes, as the equal peaks of 512x1536 and 768x1024 show. The fixed part was then
    /// raised by 54 MB, as GREAT-IGEV's, for the update block on Winograd F(4x4): 851 MiB
    /// estimated against 854 measured at 384x1248 (make bench, 32 iterations).
    pub const RAFT_FIT: MemoryModel = MemoryModel {
        fixed: 226e6,
        per_pixel: 1390.0,
        per_pixel_disparity: 0.0,
    };
}

impl MemoryModel {
    /// RAFT-Stereo (and its RVC model: 862.5 against 860.2 MiB at 384x1248): least squares
    /// (relative error) of its peak (`--timings`, 1 iteration, 2 threads, AMD EPYC) at 64x128
    /// (217.2 MiB), 128x256 (241.9), 192x624 (371.3), 384x1248 (860.2), 512x1536 (1292.2) and
    /// 768x1024 (1288.2): each estimate within -2% .. +2%; 32 iterations peak alike
    /// (860.0-860.6 at 384x1248). The peak is in the full-resolution feature network, as
    /// GREAT-RAFT's.
    pub const RAFT_STEREO_FIT: MemoryModel = MemoryModel {
        fixed: 212e6,
        per_pixel: 1446.0,
        per_pixel_disparity: 0.0,
    };

    /// RAFT-Stereo realtime (a 1/2-resolution trunk, the loop at 1/8): the same fit of
    /// 167.2 / 167.9 / 200.0 / 343.3 / 519.7 / 524.6 MiB at the six sizes: estimates within
    /// -5% .. +7% (the fixed part dominates below 128x256); 7 iterations peak alike.
    pub const RAFT_STEREO_REALTIME_FIT: MemoryModel = MemoryModel {
        fixed: 162e6,
        per_pixel: 462.0,
        per_pixel_disparity: 0.0,
    };
}

fn memory_model(kind: ModelKind) -> MemoryModel {
    kind.network().memory
}

/// Estimated peak resident memory in bytes of one pair of `h x w` images through `kind`
/// with maximum disparity `max_disp`, any number of iterations (the GRU loop does not grow
/// the peak).
pub fn estimate_peak_bytes(kind: ModelKind, h: usize, w: usize, max_disp: usize) -> u64 {
    let (ph, pw) = InputPadder::new(h, w, 32).padded();
    let p = (ph * pw) as f64;
    let m = memory_model(kind);
    (m.fixed + m.per_pixel * p + m.per_pixel_disparity * p * max_disp as f64) as u64
}

/// [`estimate_peak_bytes`] of a run under `plan`.
pub fn estimate_peak_bytes_for(
    kind: ModelKind,
    h: usize,
    w: usize,
    max_disp: usize,
    plan: &MemoryPlan,
) -> u64 {
    let (ph, pw) = InputPadder::new(h, w, 32).padded();
    let p = (ph * pw) as f64;
    let network = kind.network();
    let m = if plan.is_lean() {
        network.lean_memory
    } else {
        network.memory
    };
    (m.fixed + m.per_pixel * p + m.per_pixel_disparity * p * max_disp as f64) as u64
}
