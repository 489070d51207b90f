//! GREAT-IGEV (`GREATStereo` of models/great_stereo/great_igev_stereo.py) in test mode:
//! IGEV-Stereo ([`crate::igev_stereo`]) with GREAT's Spatial and Matching Attention on its
//! 1/4 features and the excitive (Volume Attention) hourglass in place of IGEV's geometry
//! encoding volume: the same network skeleton on another [`crate::features::CostVolume`].

use crate::cost_volumes::ExcitiveAttentionVolume;
use crate::igev_stereo::IgevStereo;
use crate::keys::{EXCITIVE_POLICY, IGEV_KEYS};
use crate::network::Network;

pub use crate::igev_stereo::IgevConfig;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-igev",
    title: "GREAT-IGEV",
    repo: "JarvisLee0423/GREAT-Stereo",
    official: "models/great_stereo/great_igev_stereo.py",
    checkpoints: &[],
    default_iters: 32,
    keys: IGEV_KEYS,
    memory: crate::memory::MemoryModel::GREAT_IGEV,
    lean_memory: crate::memory::MemoryModel::GREAT_IGEV_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_VOLUME),
    variant_of: None,
    policy: EXCITIVE_POLICY,
    build: |w, cfg| Ok(Box::new(GreatIgev::load(w, IgevConfig::from_run(cfg))?)),
};

/// GREAT-IGEV with its weights loaded (BatchNorm folded): IGEV-Stereo on the excitive
/// attention volume.
pub type GreatIgev = IgevStereo<ExcitiveAttentionVolume>;
