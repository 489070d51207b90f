//! RAFT-Stereo with an InstanceNorm context network (iraftstereo_rvc.pth, the Robust Vision
//! Challenge model): the network of [`crate::raft_stereo`] with `context_norm` instance, so
//! its checkpoint has no norm keys in `cnet`. A checkpoint of it is accepted when RAFT-Stereo
//! is asked for (`--model raft-stereo`): it is one of RAFT-Stereo's released models.

use crate::keys::{RAFT_STEREO_POLICY, RAFT_STEREO_RVC_KEYS};
use crate::layers::Norm;
use crate::network::Network;
use crate::raft_stereo::RaftStereoConfig;

/// `--context_norm instance`.
pub const CONFIG: RaftStereoConfig = RaftStereoConfig {
    title: "RAFT-Stereo RVC",
    context_norm: Norm::Instance,
    ..RaftStereoConfig::RAFT_STEREO
};

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "raft-stereo-rvc",
    title: "RAFT-Stereo RVC",
    repo: "princeton-vl/RAFT-Stereo",
    official: "core/raft_stereo.py",
    checkpoints: &["iraftstereo_rvc.pth"],
    default_iters: 32,
    keys: RAFT_STEREO_RVC_KEYS,
    policy: RAFT_STEREO_POLICY,
    memory: crate::memory::MemoryModel::RAFT_STEREO,
    lean_memory: crate::memory::MemoryModel::RAFT_STEREO_RVC_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_RAFT),
    variant_of: Some("raft-stereo"),
    build: |w, cfg| CONFIG.build(w, cfg),
};
