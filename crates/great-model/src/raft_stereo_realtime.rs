//! RAFT-Stereo's realtime model (raftstereo-realtime.pth, the upstream README's fastest): the
//! network of [`crate::raft_stereo`] with the shared backbone (the matching features are
//! `conv2` of the context network's trunk output of both images), n_downsample 3 (1/8
//! resolution, convex upsampling by 8), two GRU levels (`gru08`, `gru16`; the checkpoint's
//! `gru32`, `outputs32` and `layer5` are built upstream but never run) and slow_fast_gru,
//! 7 iterations (`--valid_iters 7` in the README's command).

use crate::keys::{RAFT_STEREO_REALTIME_KEYS, RAFT_STEREO_REALTIME_POLICY};
use crate::network::Network;
use crate::raft_stereo::RaftStereoConfig;

/// `--shared_backbone --n_downsample 3 --n_gru_layers 2 --slow_fast_gru`.
pub const CONFIG: RaftStereoConfig = RaftStereoConfig {
    title: "RAFT-Stereo realtime",
    n_downsample: 3,
    n_gru_layers: 2,
    shared_backbone: true,
    slow_fast_gru: true,
    ..RaftStereoConfig::RAFT_STEREO
};

/// The registry entry. Its smallest padded width is 128: the correlation pyramid halves the
/// 1/8 width four times (see [`crate::raft_loop::RaftLoop::min_padded_width`]).
pub const NETWORK: Network = Network {
    name: "raft-stereo-realtime",
    title: "RAFT-Stereo realtime",
    repo: "princeton-vl/RAFT-Stereo",
    official: "core/raft_stereo.py",
    checkpoints: &["raftstereo-realtime.pth"],
    default_iters: 7,
    keys: RAFT_STEREO_REALTIME_KEYS,
    policy: RAFT_STEREO_REALTIME_POLICY,
    memory: crate::memory::MemoryModel::RAFT_STEREO_REALTIME,
    lean_memory: crate::memory::MemoryModel::RAFT_STEREO_REALTIME_LEAN,
    // Its GRU loop at 1/8 resolution holds less than its feature network and upsampling
    // (Middlebury-F, 32 iterations, Zen 5: peak 1231 MiB either way), and in bands it ran
    // 19-20 s against 17 whole (the lookups of every band's halo, smaller GEMMs).
    lean_gru: crate::bands::Banding::Whole,
    variant_of: None,
    build: |w, cfg| CONFIG.build(w, cfg),
};
