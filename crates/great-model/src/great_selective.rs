//! GREAT-Selective (`GREATStereo` of models/great_stereo/great_selective_stereo.py) in test
//! mode: Selective-IGEV ([`crate::selective_igev`]) on GREAT-IGEV's excitive attention
//! volume: GREAT-IGEV's features, excitive attention volume and combined lookup, with
//! Selective-Stereo's update block.

use crate::cost_volumes::ExcitiveAttentionVolume;
use crate::great_igev::IgevConfig;
use crate::keys::{EXCITIVE_POLICY, SELECTIVE_KEYS};
use crate::network::Network;
use crate::selective_igev::SelectiveIgev;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-selective",
    title: "GREAT-Selective",
    repo: "JarvisLee0423/GREAT-Stereo",
    official: "models/great_stereo/great_selective_stereo.py",
    checkpoints: &[],
    default_iters: 32,
    keys: SELECTIVE_KEYS,
    memory: crate::memory::MemoryModel::GREAT_SELECTIVE,
    lean_memory: crate::memory::MemoryModel::GREAT_SELECTIVE_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_VOLUME),
    variant_of: None,
    policy: EXCITIVE_POLICY,
    build: |w, cfg| {
        Ok(Box::new(GreatSelective::load(
            w,
            IgevConfig::from_run(cfg),
        )?))
    },
};

/// GREAT-Selective with its weights loaded (BatchNorm folded): Selective-IGEV on the
/// excitive attention volume. Its hyper-parameters are GREAT-IGEV's
/// (great_selective_evaluator.sh).
pub type GreatSelective = SelectiveIgev<ExcitiveAttentionVolume>;
