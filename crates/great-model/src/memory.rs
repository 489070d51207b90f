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
    /// The RAFT family's feature network before its context network, both images at a
    /// time: the feature maps (1/4 resolution) are then what waits while the context
    /// runs in bands, instead of the context's outputs while the feature network holds
    /// its full-resolution maps.
    pub features_first: bool,
    /// The GRU loop's lookups computed from the features (and the volume) at every
    /// iteration, only the correlation columns each block of pixels reads, instead of
    /// stored all-pairs pyramids (great_volume's lean samplers: the same bits).
    pub lean_lookups: bool,
    /// Freed large buffers kept for reuse (three at most), and the GRU loop's mid-size
    /// ones (256 MiB at most): at full resolution they are gigabytes of resident memory
    /// no tensor uses.
    pub keep_spare_buffers: bool,
    /// The finest GRU level's update every iteration (motion encoder, ConvGRU, head):
    /// whole, or in `ceil(rows / n)` bands of its `rows` for `Rows(n)` (`crate::update`).
    pub gru_bands: Banding,
    /// The cost-volume stage: whole, or in slabs of about this many rows at 1/4
    /// resolution: the IGEV family's volume up to the hourglass's first stage
    /// (`crate::slabs`; GREAT's fuse_stem .. conv1 in fewer rows above max_disp 192),
    /// GREAT's matching attention blocks (this many) and context outlook attention (a
    /// quarter).
    pub cost_volume: Banding,
    /// InstanceNorm trunks (the RAFT family's feature network, RVC's context network):
    /// whole maps, or the stage at the 7x7 conv's resolution streamed in bands of about
    /// this many rows, each norm's statistics from a pass over the bands
    /// (`crate::encoder`'s stream: one full-resolution map held instead of three).
    pub instance_trunk: Banding,
}

impl Default for MemoryPlan {
    fn default() -> Self {
        Self {
            context_trunk: Banding::Whole,
            context_first: false,
            features_first: false,
            lean_lookups: false,
            keep_spare_buffers: true,
            gru_bands: Banding::Whole,
            cost_volume: Banding::Whole,
            instance_trunk: Banding::Whole,
        }
    }
}

impl MemoryPlan {
    /// Rows of the context trunk's 1/4-resolution output per band in the lean plan: at most
    /// 128, i.e. 512 image rows and a halo of 64 image rows on each inner side, recomputed;
    /// fewer on wide images, where a band's map is held to 256 MiB (`crate::encoder`: 56
    /// rows at Middlebury-F's 2976 columns).
    pub const LEAN_BAND_ROWS: usize = 128;

    /// Rows of the 1/4-resolution cost volume per slab in the lean plan: 64, with halos of
    /// 4 (IGEV) or 8 rows (GREAT) recomputed at each inner edge.
    pub const LEAN_VOLUME_ROWS: usize = 64;

    /// Rows per band of a streamed InstanceNorm trunk at its stem's resolution in the lean
    /// plan: at most 256, fewer on wide images (a band's 64-channel map held to 128 MiB:
    /// 176 rows at Middlebury-F), with about 8 rows of halo recomputed at each inner edge.
    pub const LEAN_INSTANCE_ROWS: usize = 256;

    /// Rows per band of the finest GRU level in the lean plan of the IGEV family: 6 bands
    /// at Middlebury-F's 504 rows (1/4 resolution), where its GRU loop is the peak (the
    /// GRU stage of IGEV-Stereo held 3284 MiB with 3 bands there, 3075 with 6).
    pub const LEAN_GRU_ROWS_VOLUME: usize = 96;

    /// The same for the RAFT family, whose peak is its feature network: 3 bands at
    /// Middlebury-F (6 bands made its 32 iterations 27% slower than whole maps there,
    /// docs/performance.md).
    pub const LEAN_GRU_ROWS_RAFT: usize = 192;

    /// The lean plan for `kind`: [`MemoryPlan::lean`] with the network's GRU bands (or its
    /// GRU whole).
    pub fn lean_for(kind: ModelKind) -> Self {
        Self {
            gru_bands: kind.network().lean_gru,
            ..Self::lean()
        }
    }

    /// The lean plan (the IGEV family's GRU bands; [`MemoryPlan::lean_for`] takes each
    /// network's own).
    pub fn lean() -> Self {
        Self {
            context_trunk: Banding::Rows(Self::LEAN_BAND_ROWS),
            context_first: true,
            features_first: true,
            lean_lookups: true,
            keep_spare_buffers: false,
            gru_bands: Banding::Rows(Self::LEAN_GRU_ROWS_VOLUME),
            cost_volume: Banding::Rows(Self::LEAN_VOLUME_ROWS),
            instance_trunk: Banding::Rows(Self::LEAN_INSTANCE_ROWS),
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
    // Whole maps: least squares (relative error) of each network's peak RSS (VmHWM, 1
    // iteration: the GRU loop does not raise the peak; 2 threads; synth-v1 weights; AMD
    // EPYC Zen 3) at 128x256, 192x448, 256x512, 384x1248 and 992x1472 (max_disp 192), the
    // geometry-volume networks also at 384x1248 with max_disp 768: within 12% at every
    // point. The lean plan (the sizes it is for: its bands are capped by bytes, so its peak
    // follows a line of its own there) through its peaks at 992x1472 and 2016x2976
    // (Middlebury-F, padded), max_disp 192, and at 2016x2976 with max_disp 768 for the
    // volume networks; on a pair smaller than that the estimate is the lesser of the two
    // lines (a band is then the whole map). tools/bench_memory.py --fit; the points and
    // errors in docs/performance.md ("Memory plan").
    /// great-igev, whole maps: refitted with Middlebury-F among the points (128x256,
    /// 192x448, 256x512, 384x1248 also at max_disp 768, 992x1472, 1988x2964; AMD EPYC Zen 5,
    /// within 11.5% at every point): the first fit, to 1.5 MP, was 15% high at 5.9 MP.
    /// F(6x6)'s transformed kernels and block scratch: +55 MiB over the fit's fixed part
    /// (257e6 B; 1 iteration at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md); an
    /// AVX2 or portable run (F(4x4)) holds that much less.
    pub const GREAT_IGEV: MemoryModel = MemoryModel {
        fixed: 315e6,
        per_pixel: 1007.1,
        per_pixel_disparity: 1.144,
    };

    /// great-igev, the lean plan.
    pub const GREAT_IGEV_LEAN: MemoryModel = MemoryModel {
        fixed: 468e6,
        per_pixel: 292.6,
        per_pixel_disparity: 0.619,
    };

    /// great-raft, whole maps.
    /// F(6x6)'s transformed GRU kernels and block scratch (the RAFT family's ConvGRUs, from
    /// issue 28's eighth round): +46 MiB over the fit's fixed part (232e6 B; 1 iteration
    /// at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md); an AVX2 or portable run
    /// (F(4x4)) holds that much less.
    pub const GREAT_RAFT: MemoryModel = MemoryModel {
        fixed: 280e6,
        per_pixel: 1104.2,
        per_pixel_disparity: 0.000,
    };

    /// great-raft, the lean plan.
    /// The same +46 MiB of F(6x6) GRU kernels and scratch over the fit's 639e6 B.
    pub const GREAT_RAFT_LEAN: MemoryModel = MemoryModel {
        fixed: 687e6,
        per_pixel: 349.9,
        per_pixel_disparity: 0.000,
    };

    /// great-selective, whole maps.
    /// F(6x6)'s transformed kernels and block scratch: +87 MiB over the fit's fixed part
    /// (277e6 B; 1 iteration at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md).
    pub const GREAT_SELECTIVE: MemoryModel = MemoryModel {
        fixed: 368e6,
        per_pixel: 1165.1,
        per_pixel_disparity: 0.960,
    };

    /// great-selective, the lean plan.
    pub const GREAT_SELECTIVE_LEAN: MemoryModel = MemoryModel {
        fixed: 480e6,
        per_pixel: 345.9,
        per_pixel_disparity: 0.503,
    };

    /// igev-stereo, whole maps: refitted with Middlebury-F among the points (128x256 to
    /// 1988x2964 and 384x1248 at max_disp 768, AMD EPYC Zen 5, within 11.2% at every
    /// point): the first fit was 16% high at 1.46 MP and 14% at 5.9 MP.
    /// F(6x6)'s transformed kernels and block scratch: +57 MiB over the fit's fixed part
    /// (227e6 B; 1 iteration at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md).
    pub const IGEV_STEREO: MemoryModel = MemoryModel {
        fixed: 287e6,
        per_pixel: 807.3,
        per_pixel_disparity: 1.422,
    };

    /// igev-stereo, the lean plan.
    pub const IGEV_STEREO_LEAN: MemoryModel = MemoryModel {
        fixed: 376e6,
        per_pixel: 301.5,
        per_pixel_disparity: 0.560,
    };

    /// raft-stereo, whole maps.
    /// F(6x6)'s transformed GRU kernels and block scratch (the RAFT family's ConvGRUs, from
    /// issue 28's eighth round): +45 MiB over the fit's fixed part (221e6 B; 1 iteration
    /// at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md); an AVX2 or portable run
    /// (F(4x4)) holds that much less.
    pub const RAFT_STEREO: MemoryModel = MemoryModel {
        fixed: 268e6,
        per_pixel: 1131.0,
        per_pixel_disparity: 0.000,
    };

    /// raft-stereo, the lean plan.
    /// The same +45 MiB of F(6x6) GRU kernels and scratch over the fit's 646e6 B.
    pub const RAFT_STEREO_LEAN: MemoryModel = MemoryModel {
        fixed: 693e6,
        per_pixel: 350.8,
        per_pixel_disparity: 0.000,
    };

    /// raft-stereo-rvc, the lean plan (its InstanceNorm context network streams like the
    /// feature network: one more full-resolution map at a time than RAFT-Stereo's banded
    /// BatchNorm one). Whole maps: [`MemoryModel::RAFT_STEREO`].
    /// The same +45 MiB of F(6x6) GRU kernels and scratch over the fit's 517e6 B.
    pub const RAFT_STEREO_RVC_LEAN: MemoryModel = MemoryModel {
        fixed: 564e6,
        per_pixel: 421.1,
        per_pixel_disparity: 0.000,
    };

    /// raft-stereo-realtime, whole maps: refitted with Middlebury-F among the points
    /// (128x256 to 1988x2964, AMD EPYC Zen 5, within 10.3% at every point): the first fit,
    /// to 1.5 MP, was 32% high at 5.9 MP.
    /// F(6x6)'s transformed GRU kernels and block scratch (the RAFT family's ConvGRUs, from
    /// issue 28's eighth round): +37 MiB over the fit's fixed part (172e6 B; 1 iteration
    /// at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md); an AVX2 or portable run
    /// (F(4x4)) holds that much less.
    pub const RAFT_STEREO_REALTIME: MemoryModel = MemoryModel {
        fixed: 211e6,
        per_pixel: 292.4,
        per_pixel_disparity: 0.000,
    };

    /// raft-stereo-realtime, the lean plan.
    /// The same +37 MiB of F(6x6) GRU kernels and scratch over the fit's 228e6 B.
    pub const RAFT_STEREO_REALTIME_LEAN: MemoryModel = MemoryModel {
        fixed: 267e6,
        per_pixel: 177.5,
        per_pixel_disparity: 0.000,
    };

    /// selective-igev, whole maps.
    /// F(6x6)'s transformed kernels and block scratch: +88 MiB over the fit's fixed part
    /// (240e6 B; 1 iteration at 128x256, AMD EPYC Zen 5, AVX-512; docs/performance.md).
    pub const SELECTIVE_IGEV: MemoryModel = MemoryModel {
        fixed: 332e6,
        per_pixel: 1055.0,
        per_pixel_disparity: 1.188,
    };

    /// selective-igev, the lean plan.
    pub const SELECTIVE_IGEV_LEAN: MemoryModel = MemoryModel {
        fixed: 475e6,
        per_pixel: 343.0,
        per_pixel_disparity: 0.504,
    };
}

/// Estimated peak resident memory in bytes of one pair of `h x w` images through `kind`
/// with maximum disparity `max_disp`, any number of iterations (the GRU loop does not grow
/// the peak), whole maps on two threads.
pub fn estimate_peak_bytes(kind: ModelKind, h: usize, w: usize, max_disp: usize) -> u64 {
    estimate_peak_bytes_for(kind, (h, w), max_disp, &MemoryPlan::default(), FIT_THREADS)
}

/// Scratch each worker thread keeps beyond the two of the fits (the Winograd blocks, the
/// im2col tiles, the GRU's q-pass products): measured at 384x1248, 1 iteration, 2 and 8
/// threads (AMD EPYC Zen 3): IGEV-Stereo 819 -> 931 MiB, RAFT-Stereo 784 -> 862 MiB, i.e.
/// 13-19 MiB a thread.
const PER_THREAD: f64 = 16.0 * 1024.0 * 1024.0;
/// The thread count of the fits.
const FIT_THREADS: usize = 2;

/// [`estimate_peak_bytes`] of a run under `plan` on `threads` worker threads.
pub fn estimate_peak_bytes_for(
    kind: ModelKind,
    (h, w): (usize, usize),
    max_disp: usize,
    plan: &MemoryPlan,
    threads: usize,
) -> u64 {
    let (ph, pw) = InputPadder::new(h, w, 32).padded();
    let p = (ph * pw) as f64;
    let network = kind.network();
    let threads = threads as f64 - FIT_THREADS as f64;
    let line = |m: &MemoryModel| {
        (m.fixed
            + PER_THREAD * threads
            + m.per_pixel * p
            + m.per_pixel_disparity * p * max_disp as f64)
            .max(m.fixed)
    };
    let whole = line(&network.memory);
    if !plan.is_lean() {
        return whole as u64;
    }
    // The lean plan's bands are capped by bytes, so its peak is a line of its own at the
    // sizes it is for (>= 1.5 MP); on small pairs a band is the whole map and the lean
    // plan holds what whole maps hold.
    whole.min(line(&network.lean_memory)) as u64
}

/// Which plans a run may use (`--memory-plan`, `memory_plan=`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlanChoice {
    /// Whole maps where their estimate fits, else the lean plan.
    #[default]
    Auto,
    Whole,
    Lean,
}

impl PlanChoice {
    /// `auto`, `whole` or `lean`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "auto" => Some(Self::Auto),
            "whole" => Some(Self::Whole),
            "lean" => Some(Self::Lean),
            _ => None,
        }
    }

    /// The plans allowed for `kind`, the fastest first.
    pub fn plans(self, kind: ModelKind) -> Vec<MemoryPlan> {
        let lean = MemoryPlan::lean_for(kind);
        match self {
            Self::Whole => vec![MemoryPlan::default()],
            Self::Lean => vec![lean],
            Self::Auto => vec![MemoryPlan::default(), lean],
        }
    }
}

/// The first plan `choice` allows whose estimated peak for an `h x w` pair at `max_disp`
/// on `threads` worker threads `fits`, with that estimate; `Err` with the leanest allowed plan and its estimate when
/// none fits (the caller refuses the pair before any work).
pub fn choose_plan(
    kind: ModelKind,
    size: (usize, usize),
    max_disp: usize,
    choice: PlanChoice,
    threads: usize,
    fits: impl Fn(u64) -> bool,
) -> std::result::Result<(MemoryPlan, u64), (MemoryPlan, u64)> {
    let mut last = None;
    for plan in choice.plans(kind) {
        let need = estimate_peak_bytes_for(kind, size, max_disp, &plan, threads);
        if fits(need) {
            return Ok((plan, need));
        }
        last = Some((plan, need));
    }
    Err(last.unwrap_or_else(|| {
        let plan = MemoryPlan::lean_for(kind);
        (
            plan,
            estimate_peak_bytes_for(kind, size, max_disp, &plan, threads),
        )
    }))
}
