//! The official checkpoint format of the GREAT-Stereo networks: their key lists and the key
//! policy (which keys are one module registered twice, which are training-only).
//!
//! The lists live in this crate (`crates/great-model/keys/*.txt`, byte-identical copies of
//! the reference key lists; `tests/registry.rs` checks them against `testdata/keys`). Each
//! line is `key<TAB>[shape]<TAB>dtype`, keys without the `module.` prefix of DataParallel
//! checkpoints.

use great_weights::synth::parse_key_list;
use great_weights::KeyPolicy;

/// Every key of the official GREAT-IGEV state dict (1263).
pub const IGEV_KEYS: &str = include_str!("../keys/great_igev.txt");
/// Every key of the official GREAT-RAFT state dict (443).
pub const RAFT_KEYS: &str = include_str!("../keys/great_raft.txt");
/// Every key of the official GREAT-Selective state dict (1278).
pub const SELECTIVE_KEYS: &str = include_str!("../keys/great_selective.txt");

/// `(key, shape)` of a key list in the format above. The embedded lists are checked by the
/// tests, so a parse failure here is a broken build, reported as an empty list's error.
pub fn key_shapes(list: &str) -> crate::Result<Vec<(String, Vec<usize>)>> {
    Ok(parse_key_list(list)?
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect())
}

/// `X.norm3.S` <-> `X.downsample.1.S`: in every `ResidualBlock` with a downsample, the
/// official code registers its third norm twice (as `norm3` and inside the `downsample`
/// Sequential), so a checkpoint holds both keys with equal values. The model reads
/// `downsample.1`; either key satisfies it.
pub fn residual_norm3_alias(key: &str) -> Option<String> {
    let parts: Vec<&str> = key.split('.').collect();
    for i in 0..parts.len() {
        if parts[i] == "downsample" && parts.get(i + 1) == Some(&"1") && i + 2 < parts.len() {
            let mut out: Vec<&str> = parts[..i].to_vec();
            out.push("norm3");
            out.extend_from_slice(&parts[i + 2..]);
            return Some(out.join("."));
        }
        if parts[i] == "norm3" && i + 1 < parts.len() {
            let mut out: Vec<&str> = parts[..i].to_vec();
            out.extend(["downsample", "1"]);
            out.extend_from_slice(&parts[i + 1..]);
            return Some(out.join("."));
        }
    }
    None
}

/// A `norm3` twin (read through its `downsample.1` alias) or a BatchNorm step counter.
fn shared_optional(key: &str) -> bool {
    key.contains(".norm3.") || key.ends_with("num_batches_tracked")
}

/// GREAT-IGEV / GREAT-Selective keys the test-mode graph does not read: the training-only
/// upsampling heads `spx`, `spx_2`, `spx_4` (not `spx_gru` / `spx_2_gru`, which inference
/// uses), and the BatchNorm of the hourglass' `conv1_up` (a `BasicConv(bn=False)` whose
/// BatchNorm module exists but is never called).
pub fn excitive_optional_key(key: &str) -> bool {
    shared_optional(key)
        || ["spx.", "spx_2.", "spx_4."]
            .iter()
            .any(|p| key.starts_with(p))
        || key.contains("conv1_up.bn.")
}

/// GREAT-RAFT keys the test-mode graph does not read: only the `norm3` twins of its context
/// network (its feature network uses InstanceNorm, which has no keys).
pub fn raft_optional_key(key: &str) -> bool {
    shared_optional(key)
}

/// The key policy of GREAT-IGEV and GREAT-Selective checkpoints.
pub const EXCITIVE_POLICY: KeyPolicy = KeyPolicy {
    alias: residual_norm3_alias,
    optional: excitive_optional_key,
};

/// The key policy of GREAT-RAFT checkpoints.
pub const RAFT_POLICY: KeyPolicy = KeyPolicy {
    alias: residual_norm3_alias,
    optional: raft_optional_key,
};

/// Every key of the official RAFT-Stereo state dict (337; princeton-vl/RAFT-Stereo,
/// raftstereo-{sceneflow,middlebury,eth3d}.pth).
pub const RAFT_STEREO_KEYS: &str = include_str!("../keys/raft_stereo.txt");
/// RAFT-Stereo's realtime model (309; raftstereo-realtime.pth: shared backbone,
/// n_downsample 3, 2 GRU levels).
pub const RAFT_STEREO_REALTIME_KEYS: &str = include_str!("../keys/raft_stereo_realtime.txt");
/// RAFT-Stereo with an InstanceNorm context network (152; iraftstereo_rvc.pth).
pub const RAFT_STEREO_RVC_KEYS: &str = include_str!("../keys/raft_stereo_rvc.txt");
/// Every key of the official IGEV-Stereo state dict (770; gangweiX/IGEV).
pub const IGEV_STEREO_KEYS: &str = include_str!("../keys/igev_stereo.txt");
/// Every key of the official Selective-IGEV state dict (785; Windsrain/Selective-Stereo).
pub const SELECTIVE_IGEV_KEYS: &str = include_str!("../keys/selective_igev.txt");

/// The key policy of RAFT-Stereo checkpoints (raftstereo-*.pth, iraftstereo_rvc.pth): the
/// `norm3` twins of the context network; its feature network uses InstanceNorm (no keys).
pub const RAFT_STEREO_POLICY: KeyPolicy = RAFT_POLICY;

/// raftstereo-realtime.pth keys the test-mode graph does not read: upstream builds the
/// context network's `layer5` and `outputs32` heads and the update block's `gru32` whatever
/// n_gru_layers is, and with 2 levels never runs them; and the `norm3` twins.
pub fn raft_stereo_realtime_optional_key(key: &str) -> bool {
    shared_optional(key)
        || ["cnet.layer5.", "cnet.outputs32.", "update_block.gru32."]
            .iter()
            .any(|p| key.starts_with(p))
}

/// The key policy of raftstereo-realtime.pth.
pub const RAFT_STEREO_REALTIME_POLICY: KeyPolicy = KeyPolicy {
    alias: residual_norm3_alias,
    optional: raft_stereo_realtime_optional_key,
};

/// The key policy of IGEV-Stereo and Selective-IGEV checkpoints: GREAT-IGEV's, whose
/// training-only keys are theirs (`spx`, `spx_2`, `spx_4`; the BatchNorm of the hourglass'
/// `conv1_up`, here `cost_agg.conv1_up`, a `BasicConv(bn=False)`) and whose residual blocks
/// register `norm3` twice in the same way.
pub const IGEV_FAMILY_POLICY: KeyPolicy = EXCITIVE_POLICY;
