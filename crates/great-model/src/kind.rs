//! Which GREAT-Stereo network a checkpoint holds, told from its keys.

use std::fmt;

/// The three networks of the GREAT-Stereo family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    GreatIgev,
    GreatRaft,
    GreatSelective,
}

/// The official key lists (key, shape, dtype per line), facts about the checkpoint format.
pub const IGEV_KEYS: &str = include_str!("../../../testdata/keys/great_igev.txt");
pub const RAFT_KEYS: &str = include_str!("../../../testdata/keys/great_raft.txt");
pub const SELECTIVE_KEYS: &str = include_str!("../../../testdata/keys/great_selective.txt");

impl ModelKind {
    pub const ALL: [ModelKind; 3] = [
        ModelKind::GreatIgev,
        ModelKind::GreatRaft,
        ModelKind::GreatSelective,
    ];

    /// The command-line name (`great-igev`, ...).
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::GreatIgev => "great-igev",
            ModelKind::GreatRaft => "great-raft",
            ModelKind::GreatSelective => "great-selective",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s.to_ascii_lowercase().replace('_', "-"))
    }

    pub fn key_list(self) -> &'static str {
        match self {
            ModelKind::GreatIgev => IGEV_KEYS,
            ModelKind::GreatRaft => RAFT_KEYS,
            ModelKind::GreatSelective => SELECTIVE_KEYS,
        }
    }

    /// Guesses the network from a checkpoint's keys (without `module.`): RAFT has a
    /// feature network `fnet`, Selective has small/large GRU pairs, IGEV has neither but
    /// has the excitive attention volume.
    pub fn detect<'a>(keys: impl IntoIterator<Item = &'a str>) -> Option<Self> {
        let (mut fnet, mut selective, mut eav) = (false, false, false);
        for k in keys {
            fnet |= k.starts_with("fnet.");
            selective |= k.starts_with("update_block.gru04.large_gru.");
            eav |= k.starts_with("excitive_attention_volume.");
        }
        match (fnet, selective, eav) {
            (true, _, _) => Some(ModelKind::GreatRaft),
            (false, true, _) => Some(ModelKind::GreatSelective),
            (false, false, true) => Some(ModelKind::GreatIgev),
            _ => None,
        }
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
