//! One entry point for every network: the registry turns "these checkpoint keys" into "a
//! loaded network that infers on a pair" (timm's registry, candle-transformers' one file per
//! model). The binary asks [`load_model`] for the model in a checkpoint and calls
//! [`StereoModel::infer`]; it knows no network by type.
//!
//! A network is one file that defines a [`Network`] (see [`crate::network`]: name, official
//! module, key list, key policy, constructor) and one line in [`NETWORKS`].

use crate::keys::key_shapes;
use crate::network::{Network, RunConfig, StereoModel};
use crate::{
    great_igev, great_raft, great_selective, igev_stereo, raft_stereo, raft_stereo_realtime,
    raft_stereo_rvc, selective_igev, ModelError, Result,
};
use great_weights::{KeyPolicy, LoadReport, Weights};
use std::fmt;

/// Every network great-infer runs. A new network is a file defining its [`Network`] and
/// one line here.
pub static NETWORKS: &[Network] = &[
    great_igev::NETWORK,
    great_raft::NETWORK,
    great_selective::NETWORK,
    raft_stereo::NETWORK,
    raft_stereo_realtime::NETWORK,
    raft_stereo_rvc::NETWORK,
    igev_stereo::NETWORK,
    selective_igev::NETWORK,
];

/// A network of the registry, by reference (cheap to copy, compared by name).
#[derive(Clone, Copy)]
pub struct ModelKind(&'static Network);

impl PartialEq for ModelKind {
    fn eq(&self, other: &Self) -> bool {
        self.0.name == other.0.name
    }
}

impl Eq for ModelKind {}

impl fmt::Debug for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ModelKind({})", self.0.name)
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.0.name)
    }
}

impl Default for ModelKind {
    /// The first network of the registry (GREAT-IGEV).
    fn default() -> Self {
        ModelKind(&NETWORKS[0])
    }
}

/// Below this share of common keys (Jaccard index of key sets) a checkpoint is not taken
/// for a network at all.
const DETECT_MIN_OVERLAP: f64 = 0.5;

impl ModelKind {
    /// Every network, in registry order.
    pub fn all() -> impl Iterator<Item = ModelKind> {
        NETWORKS.iter().map(ModelKind)
    }

    /// Every command-line name, in registry order.
    pub fn names() -> Vec<&'static str> {
        NETWORKS.iter().map(|n| n.name).collect()
    }

    /// The command-line name (`great-igev`, ...).
    pub fn name(self) -> &'static str {
        self.0.name
    }

    /// By command-line name; case and `_` / `-` do not matter.
    pub fn from_name(s: &str) -> Option<Self> {
        let s = s.to_ascii_lowercase().replace('_', "-");
        Self::all().find(|k| k.name() == s)
    }

    /// The registry entry.
    pub fn network(self) -> &'static Network {
        self.0
    }

    /// The official key list (`key<TAB>[shape]<TAB>dtype` per line).
    pub fn key_list(self) -> &'static str {
        self.0.keys
    }

    /// The key policy of this network's checkpoints.
    pub fn policy(self) -> KeyPolicy {
        self.0.policy
    }

    /// The network whose official key set is closest to `keys` (without `module.`), by the
    /// Jaccard index of the two sets; `None` when none shares at least half. A checkpoint
    /// with a few keys missing or renamed is still recognised, so its load can name them.
    pub fn detect<'a>(keys: impl IntoIterator<Item = &'a str>) -> Option<Self> {
        Detection::of(keys)
            .filter(|d| d.score >= DETECT_MIN_OVERLAP)
            .map(|d| d.kind)
    }

    /// The official key names of this network.
    fn key_names(self) -> std::collections::BTreeSet<&'static str> {
        self.key_list()
            .lines()
            .filter_map(|l| l.split('\t').next())
            .filter(|k| !k.is_empty())
            .collect()
    }

    /// Learnable parameters of the official state dict, as the papers count them (torch's
    /// `model.parameters()`): BatchNorm statistics and step counters left out, and each
    /// `norm3` twin counted once (it is the `downsample.1` module registered twice).
    /// Training-only heads count: they are parameters of the checkpoint.
    pub fn parameter_count(self) -> u64 {
        self.key_list()
            .lines()
            .filter_map(|l| {
                let mut f = l.split('\t');
                Some((f.next()?, f.next()?))
            })
            .filter(|(k, _)| {
                !(k.ends_with("running_mean")
                    || k.ends_with("running_var")
                    || k.ends_with("num_batches_tracked")
                    || k.contains(".norm3."))
            })
            .map(|(_, shape)| {
                shape
                    .trim_matches(|c| c == '[' || c == ']')
                    .split(',')
                    .filter_map(|d| d.trim().parse::<u64>().ok())
                    .product::<u64>()
            })
            .sum()
    }

    /// synth-v1 weights (seed `seed`) for this network's key list, under its key policy.
    pub fn synth_weights(self, seed: u64) -> Result<Weights> {
        Ok(Weights::synth(&key_shapes(self.key_list())?, seed).with_policy(self.policy()))
    }
}

/// How a checkpoint's keys compare with the closest network's official list: why
/// [`ModelKind::detect`] chose it (or, below the threshold, what is missing).
#[derive(Debug, Clone)]
pub struct Detection {
    pub kind: ModelKind,
    /// Jaccard index of the two key sets (1 = the same keys).
    pub score: f64,
    /// Keys of the network's list found in the checkpoint, and the list's length.
    pub common: usize,
    pub expected: usize,
    /// Up to [`Detection::SHOWN`] keys of the list absent from the checkpoint (sorted) and
    /// their total count.
    pub missing: Vec<String>,
    pub missing_count: usize,
    /// Up to [`Detection::SHOWN`] checkpoint keys not in the list, and their total count.
    pub unexpected: Vec<String>,
    pub unexpected_count: usize,
    /// The second closest network and its score.
    pub runner_up: Option<(ModelKind, f64)>,
}

impl Detection {
    /// Keys named per list in the messages.
    pub const SHOWN: usize = 5;

    /// The closest network to `keys` (keys without `module.`), whatever its score; `None`
    /// only when the registry is empty.
    pub fn of<'a>(keys: impl IntoIterator<Item = &'a str>) -> Option<Self> {
        let file: std::collections::BTreeSet<&str> = keys.into_iter().collect();
        let mut ranked: Vec<(f64, ModelKind, std::collections::BTreeSet<&'static str>)> =
            ModelKind::all()
                .map(|kind| {
                    let own = kind.key_names();
                    let common = own.intersection(&file).count();
                    let union = own.len() + file.len() - common;
                    let score = if union == 0 {
                        0.0
                    } else {
                        common as f64 / union as f64
                    };
                    (score, kind, own)
                })
                .collect();
        // Highest score first; on a tie the earlier registry entry (stable sort).
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut it = ranked.into_iter();
        let (score, kind, own) = it.next()?;
        let runner_up = it.next().map(|(s, k, _)| (k, s));
        let missing: Vec<&str> = own.difference(&file).copied().collect();
        let unexpected: Vec<&str> = file.difference(&own).copied().collect();
        let shown = |v: &[&str]| v.iter().take(Self::SHOWN).map(|k| k.to_string()).collect();
        Some(Self {
            kind,
            score,
            common: own.len() - missing.len(),
            expected: own.len(),
            missing: shown(&missing),
            missing_count: missing.len(),
            unexpected: shown(&unexpected),
            unexpected_count: unexpected.len(),
            runner_up,
        })
    }

    /// One line for the load report: which network, and why.
    pub fn explain(&self) -> String {
        let mut s = format!(
            "{} ({}): {} of its {} official keys present, {} other keys (key-set overlap {:.2}",
            self.kind,
            self.kind.network().title,
            self.common,
            self.expected,
            self.unexpected_count,
            self.score
        );
        if let Some((k, r)) = self.runner_up {
            s.push_str(&format!("; next closest {k} {r:.2}"));
        }
        s.push(')');
        s
    }

    /// The missing and unexpected keys, a few of each, for an error message.
    pub fn differences(&self) -> String {
        let list = |v: &[String], n: usize| {
            if n == 0 {
                "none".to_string()
            } else if n > v.len() {
                format!("{}, ... ({n} in all)", v.join(", "))
            } else {
                v.join(", ")
            }
        };
        format!(
            "missing: {}; unexpected: {}",
            list(&self.missing, self.missing_count),
            list(&self.unexpected, self.unexpected_count)
        )
    }
}

/// How to load a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoadOptions {
    /// The network asked for; `None`: told from the keys.
    pub model: Option<ModelKind>,
    pub config: RunConfig,
    /// Fail on checkpoint keys the network does not use (otherwise they are listed in the
    /// report's `unused` and the caller warns).
    pub strict: bool,
}

/// A network built from a checkpoint, with the report of the load.
pub struct LoadedModel {
    pub kind: ModelKind,
    pub model: Box<dyn StereoModel>,
    /// Applied, unused and training-only keys, alias warnings.
    pub report: LoadReport,
    /// Why the keys were taken for this network ([`Detection::explain`]); `None` for
    /// synth-v1 weights, which are made for the network asked for.
    pub detection: Option<String>,
}

impl fmt::Debug for LoadedModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LoadedModel")
            .field("kind", &self.kind)
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

/// The model in this checkpoint: tells the network from the keys (or checks the one asked
/// for against them; a checkpoint of a variant of the network asked for, see
/// [`Network::variant_of`], loads as that variant), checks the whole key list up front so every missing or mis-shaped
/// key is named at once, builds the network (BatchNorm folded; the weights are dropped
/// after), and checks the load report (unused keys fail under `strict`).
pub fn load_model(mut weights: Weights, opts: &LoadOptions) -> Result<LoadedModel> {
    let source = weights.source().to_string();
    let found = Detection::of(weights.keys());
    let detected = found
        .as_ref()
        .filter(|d| d.score >= DETECT_MIN_OVERLAP)
        .map(|d| d.kind);
    let kind = match (opts.model, detected) {
        // A variant's checkpoint when its network is asked for: the variant it is.
        (Some(r), Some(d)) if d.network().variant_of == Some(r.name()) => d,
        (Some(r), Some(d)) if r != d => {
            return Err(ModelError::WrongModel {
                source_name: source,
                requested: r.name(),
                detected: d.name(),
            })
        }
        (Some(r), _) => r,
        (None, Some(d)) => d,
        (None, None) => {
            let (closest, differences) = match &found {
                Some(d) => (
                    format!(
                        "the closest is {} with {} of its {} keys",
                        d.kind, d.common, d.expected
                    ),
                    d.differences(),
                ),
                None => ("no network is registered".into(), String::new()),
            };
            return Err(ModelError::UnknownModel {
                source_name: source,
                closest,
                differences,
                known: ModelKind::names().join(", "),
            });
        }
    };
    let detection = found.filter(|d| d.kind == kind).map(|d| d.explain());
    weights.set_policy(kind.policy());
    let expected = key_shapes(kind.key_list())?;
    let pre = weights.missing_keys_for(&expected);
    if !pre.is_ok() {
        return Err(ModelError::Incomplete {
            source_name: source,
            model: kind.name(),
            report: Box::new(pre),
        });
    }
    let model = (kind.network().build)(&weights, &opts.config)?;
    let report = weights.report();
    report.check(opts.strict)?;
    Ok(LoadedModel {
        kind,
        model,
        report,
        detection,
    })
}

/// [`load_model`] of synth-v1 weights: `opts.model` (or the first network) filled with
/// seed `seed`.
pub fn load_synth(seed: u64, opts: &LoadOptions) -> Result<LoadedModel> {
    let kind = opts.model.unwrap_or_default();
    let mut loaded = load_model(
        kind.synth_weights(seed)?,
        &LoadOptions {
            model: Some(kind),
            ..*opts
        },
    )?;
    loaded.detection = None;
    Ok(loaded)
}
