//! [`Weights`]: tensors by full key, looked up shape-checked, with a record of every lookup.

use rayon::prelude::*;
use std::collections::{BTreeSet, HashMap};
use std::fmt::Display;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

use great_tensor::Tensor;

use crate::file::{strip_module_prefix, WeightFile};
use crate::report::{closest_key, LoadReport};
use crate::synth::{is_num_batches_tracked, synth_tensor};
use crate::WeightError;

/// How many failed `get`s compute a "did you mean" (each scans every key).
const GET_SUGGESTIONS: usize = 16;

/// What `get` has seen so far.
#[derive(Debug, Default)]
struct Log {
    used: BTreeSet<String>,
    /// Twins of used keys (the same module registered twice): neither applied nor unused.
    aliased: BTreeSet<String>,
    missing: Vec<(String, Vec<usize>)>,
    mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    alias_warnings: Vec<String>,
    suggestions_made: usize,
}

/// Tensors by full key (after the `module.` remap), with a record of which keys the model
/// used and which lookups failed, so that [`Weights::report`] can list every problem at once.
///
/// Lookups take `&self`; the record sits behind a mutex, so a `Weights` can be shared by
/// threads that build parts of a model in parallel.
#[derive(Debug)]
pub struct Weights {
    source: String,
    tensors: HashMap<String, Tensor>,
    int_keys: BTreeSet<String>,
    prefix_stripped: bool,
    policy: KeyPolicy,
    notes: Vec<String>,
    log: Mutex<Log>,
}

/// How a family of checkpoints names its tensors beyond "one key, one tensor". This crate
/// knows no network: the model crate that does supplies the policy
/// ([`Weights::with_policy`]); the default, [`KeyPolicy::EXACT`], has neither aliases nor
/// optional keys.
#[derive(Debug, Clone, Copy)]
pub struct KeyPolicy {
    /// The other key of a module registered twice upstream (both keys present with equal
    /// values in a real checkpoint): a lookup of a key that is absent falls back to it, and
    /// the twin of a used key is neither applied nor unused.
    pub alias: fn(&str) -> Option<String>,
    /// Keys a checkpoint may carry that the model never reads (training-only modules):
    /// accepted when present, never required, never reported as unused.
    pub optional: fn(&str) -> bool,
}

impl KeyPolicy {
    /// No aliases, no optional keys (`num_batches_tracked` buffers are always optional).
    pub const EXACT: KeyPolicy = KeyPolicy {
        alias: |_| None,
        optional: |_| false,
    };
}

impl Default for KeyPolicy {
    fn default() -> Self {
        Self::EXACT
    }
}

impl Weights {
    fn build(
        source: String,
        tensors: HashMap<String, Tensor>,
        int_keys: BTreeSet<String>,
        prefix_stripped: bool,
    ) -> Self {
        Self {
            source,
            tensors,
            int_keys,
            prefix_stripped,
            policy: KeyPolicy::EXACT,
            notes: Vec::new(),
            log: Mutex::new(Log::default()),
        }
    }

    /// These weights read under `policy` (aliases and optional keys of one model family).
    pub fn with_policy(mut self, policy: KeyPolicy) -> Self {
        self.policy = policy;
        self
    }

    /// Replaces the key policy (see [`Weights::with_policy`]).
    pub fn set_policy(&mut self, policy: KeyPolicy) {
        self.policy = policy;
    }

    /// The key policy in force.
    pub fn policy(&self) -> KeyPolicy {
        self.policy
    }

    /// Reads a weights file (safetensors, or a PyTorch `.pth` zip checkpoint, told apart by
    /// content) and strips the `module.` prefix when every key has it.
    pub fn from_file(path: &Path) -> Result<Self, WeightError> {
        Ok(Self::from_weight_file(WeightFile::open(path)?))
    }

    /// Parses safetensors or `.pth` bytes (`source` names them in errors); strips `module.` like
    /// [`Weights::from_file`].
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self, WeightError> {
        Ok(Self::from_weight_file(WeightFile::from_bytes(
            bytes, source,
        )?))
    }

    /// Takes a parsed file, applying the `module.` remap.
    pub fn from_weight_file(file: WeightFile) -> Self {
        let WeightFile {
            source,
            mut tensors,
            mut int_keys,
            notes,
        } = file;
        let stripped = strip_module_prefix(&mut tensors, &mut int_keys);
        let mut w = Self::build(source, tensors.into_iter().collect(), int_keys, stripped);
        w.notes = notes;
        w
    }

    /// Tensors given in memory, keys taken as they are (no remap).
    pub fn from_tensors(map: HashMap<String, Tensor>) -> Self {
        Self::build("in-memory tensors".into(), map, BTreeSet::new(), false)
    }

    /// synth-v1 weights (seed `seed`) for a key list whose keys carry no `module.` prefix;
    /// `num_batches_tracked` keys become known integer keys, like in a file.
    pub fn synth(keys: &[(String, Vec<usize>)], seed: u64) -> Self {
        // Key by key on all threads: each tensor depends on its key alone, and this was
        // the serial part of a synth load (~0.1 s for GREAT-IGEV).
        let int_keys: BTreeSet<String> = keys
            .iter()
            .filter(|(key, _)| is_num_batches_tracked(key))
            .map(|(key, _)| key.clone())
            .collect();
        let tensors: HashMap<String, Tensor> = keys
            .par_iter()
            .filter(|(key, _)| !is_num_batches_tracked(key))
            .map(|(key, shape)| {
                let v = synth_tensor(key, shape, seed);
                let t = Tensor::new(shape, v).expect("synth_tensor returns prod(shape) values");
                (key.clone(), t)
            })
            .collect();
        Self::build(format!("synth-v1 seed {seed}"), tensors, int_keys, false)
    }

    /// Where these weights came from (a path, or a description).
    pub fn source(&self) -> &str {
        &self.source
    }

    /// What the file reader reported besides the tensors (a `.pth` wrapper unpacked,
    /// non-tensor entries skipped): worth a line on stderr, never an error.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// Whether the `module.` prefix was stripped from every key.
    pub fn prefix_stripped(&self) -> bool {
        self.prefix_stripped
    }

    /// A view under `prefix` (like candle's `vb.pp`): `w.pp("cnet").pp("layer1").pp(0)`.
    pub fn pp(&self, prefix: &str) -> WeightPath<'_> {
        WeightPath {
            weights: self,
            prefix: prefix.to_string(),
        }
    }

    fn log(&self) -> MutexGuard<'_, Log> {
        // A panic elsewhere while holding the lock leaves the log usable.
        self.log.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The key that holds `key`'s values: itself, or its alias under the policy.
    fn resolve(&self, key: &str) -> Option<(String, &Tensor)> {
        if let Some(t) = self.tensors.get(key) {
            return Some((key.to_string(), t));
        }
        let twin = (self.policy.alias)(key)?;
        let t = self.tensors.get(&twin)?;
        Some((twin, t))
    }

    /// The tensor stored under the full key `key`, checked against `shape`. A key absent
    /// from the file is also looked up under its alias (see [`KeyPolicy`]). Every
    /// success marks the key used; every failure is returned AND recorded for
    /// [`Weights::report`].
    pub fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor, WeightError> {
        let Some((actual, t)) = self.resolve(key) else {
            if self.int_keys.contains(key) {
                return Err(WeightError::UnsupportedDtype {
                    source_name: self.source.clone(),
                    key: key.to_string(),
                    dtype: "I64 (an integer buffer)".into(),
                });
            }
            let mut log = self.log();
            let suggestion = if log.suggestions_made < GET_SUGGESTIONS {
                log.suggestions_made += 1;
                closest_key(
                    key,
                    self.tensors
                        .keys()
                        .filter(|k| !log.used.contains(*k))
                        .map(String::as_str),
                )
                .map(str::to_string)
            } else {
                None
            };
            log.missing.push((key.to_string(), shape.to_vec()));
            return Err(WeightError::Missing {
                source_name: self.source.clone(),
                key: key.to_string(),
                expected: shape.to_vec(),
                suggestion,
            });
        };
        if t.shape() != shape {
            self.log()
                .mismatched
                .push((actual.clone(), shape.to_vec(), t.shape().to_vec()));
            return Err(WeightError::ShapeMismatch {
                source_name: self.source.clone(),
                key: actual,
                expected: shape.to_vec(),
                found: t.shape().to_vec(),
            });
        }
        let mut log = self.log();
        if let Some(twin) = (self.policy.alias)(&actual) {
            if let Some(other) = self.tensors.get(&twin) {
                if log.aliased.insert(twin.clone()) && other != t {
                    log.alias_warnings.push(format!(
                        "`{actual}` and its alias `{twin}` differ; used `{actual}`"
                    ));
                }
            }
        }
        log.used.insert(actual);
        Ok(t.clone())
    }

    /// A 1-D tensor's values (biases, norm parameters), checked to have `len` of them.
    pub fn get_vec(&self, key: &str, len: usize) -> Result<Vec<f32>, WeightError> {
        Ok(self.get(key, &[len])?.into_data())
    }

    /// Like [`Weights::get`] for a tensor the model may do without: `Ok(None)` (and nothing
    /// recorded) when neither the key nor its alias is present; a wrong shape is still an
    /// error.
    pub fn get_opt(&self, key: &str, shape: &[usize]) -> Result<Option<Tensor>, WeightError> {
        if self.resolve(key).is_none() {
            return Ok(None);
        }
        self.get(key, shape).map(Some)
    }

    /// Whether `key` (or its alias) holds a float tensor, or is a known integer buffer.
    pub fn contains(&self, key: &str) -> bool {
        self.resolve(key).is_some() || self.int_keys.contains(key)
    }

    /// The shape stored under `key`, if any (no alias lookup, nothing recorded).
    pub fn shape_of(&self, key: &str) -> Option<&[usize]> {
        self.tensors.get(key).map(Tensor::shape)
    }

    /// Every key: float tensors and integer buffers, sorted.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        let mut all: Vec<&str> = self
            .tensors
            .keys()
            .chain(self.int_keys.iter())
            .map(String::as_str)
            .collect();
        all.sort_unstable();
        all.into_iter()
    }

    /// Number of float tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty() && self.int_keys.is_empty()
    }

    /// The load report after the model was built from these weights: every key applied,
    /// every failed lookup, and every float key nobody asked for (`unused`) unless the
    /// policy marks it optional (listed as `optional_unused`). `num_batches_tracked`
    /// buffers are never required and never unused.
    pub fn report(&self) -> LoadReport {
        let optional = self.policy.optional;
        let log = self.log();
        let mismatched_keys: BTreeSet<&str> =
            log.mismatched.iter().map(|(k, _, _)| k.as_str()).collect();
        let mut unused = Vec::new();
        let mut optional_unused = Vec::new();
        let mut sorted: Vec<&String> = self.tensors.keys().collect();
        sorted.sort_unstable();
        for k in sorted {
            if log.used.contains(k)
                || log.aliased.contains(k)
                || mismatched_keys.contains(k.as_str())
            {
                continue;
            }
            if optional(k) {
                optional_unused.push(k.clone());
            } else {
                unused.push(k.clone());
            }
        }
        let mut missing: Vec<(String, Vec<usize>)> = Vec::new();
        for m in &log.missing {
            if !missing.contains(m) {
                missing.push(m.clone());
            }
        }
        let mut mismatched = Vec::new();
        for m in &log.mismatched {
            if !mismatched.contains(m) {
                mismatched.push(m.clone());
            }
        }
        LoadReport::new(
            self.source.clone(),
            log.used.iter().cloned().collect(),
            missing,
            mismatched,
            unused,
            optional_unused,
            log.alias_warnings.clone(),
            self.prefix_stripped,
        )
    }

    /// Compares the file against the model's complete expected key list without building
    /// anything, so an error can name every missing key at once. An expected key the
    /// policy marks optional (and every `num_batches_tracked` buffer) is accepted when
    /// present and not required when absent; a file key that is not expected is
    /// `optional_unused` when the policy marks it optional, else `unused`.
    pub fn missing_keys_for(&self, expected: &[(String, Vec<usize>)]) -> LoadReport {
        let optional = self.policy.optional;
        let mut applied = BTreeSet::new();
        let mut covered: BTreeSet<String> = BTreeSet::new();
        let mut missing = Vec::new();
        let mut mismatched = Vec::new();
        let mut alias_warnings = Vec::new();
        let mut optional_unused: Vec<String> = Vec::new();
        for (key, shape) in expected {
            let opt = optional(key) || is_num_batches_tracked(key);
            match self.resolve(key) {
                None => {
                    if !opt && !self.int_keys.contains(key) {
                        missing.push((key.clone(), shape.clone()));
                    }
                }
                Some((actual, t)) => {
                    covered.insert(actual.clone());
                    if t.shape() != shape.as_slice() {
                        mismatched.push((actual, shape.clone(), t.shape().to_vec()));
                        continue;
                    }
                    // An optional key whose non-optional twin is present is that twin's
                    // alias: neither applied nor accepted as training-only (as in `report`).
                    let mut alias_of_read = false;
                    if let Some(twin) = (self.policy.alias)(&actual) {
                        if let Some(other) = self.tensors.get(&twin) {
                            covered.insert(twin.clone());
                            alias_of_read = opt && !optional(&twin);
                            // Named from the key the model reads (the non-optional one),
                            // as `get` would.
                            let (used, other_key) = if alias_of_read {
                                (&twin, &actual)
                            } else {
                                (&actual, &twin)
                            };
                            let w = format!(
                                "`{used}` and its alias `{other_key}` differ; used `{used}`"
                            );
                            if other != t && !alias_warnings.contains(&w) {
                                alias_warnings.push(w);
                            }
                        }
                    }
                    if alias_of_read {
                        continue;
                    }
                    if opt {
                        if !optional_unused.contains(&actual) {
                            optional_unused.push(actual);
                        }
                    } else {
                        applied.insert(actual);
                    }
                }
            }
        }
        let mut unused = Vec::new();
        let mut sorted: Vec<&String> = self.tensors.keys().collect();
        sorted.sort_unstable();
        for k in sorted {
            if applied.contains(k) || covered.contains(k) || optional_unused.contains(k) {
                continue;
            }
            if optional(k) {
                optional_unused.push(k.clone());
            } else {
                unused.push(k.clone());
            }
        }
        optional_unused.sort_unstable();
        LoadReport::new(
            self.source.clone(),
            applied.into_iter().collect(),
            missing,
            mismatched,
            unused,
            optional_unused,
            alias_warnings,
            self.prefix_stripped,
        )
    }
}

/// A path of key segments inside a [`Weights`], like candle's `VarBuilder` after `pp`.
#[derive(Debug, Clone)]
pub struct WeightPath<'a> {
    weights: &'a Weights,
    prefix: String,
}

/// The 1-D parameters of one BatchNorm module.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchNormParams {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub running_mean: Vec<f32>,
    pub running_var: Vec<f32>,
}

impl BatchNormParams {
    /// Folds this BatchNorm (eval mode) into the preceding conv; see
    /// [`fold_batchnorm`](crate::fold_batchnorm).
    pub fn fold_into(
        &self,
        conv_w: &Tensor,
        conv_b: Option<&[f32]>,
        eps: f32,
    ) -> Result<(Tensor, Vec<f32>), WeightError> {
        crate::fold_batchnorm(
            conv_w,
            conv_b,
            &self.weight,
            &self.bias,
            &self.running_mean,
            &self.running_var,
            eps,
        )
    }
}

impl<'a> WeightPath<'a> {
    /// One level deeper: `prefix.s`.
    pub fn pp(&self, s: impl Display) -> WeightPath<'a> {
        WeightPath {
            weights: self.weights,
            prefix: self.key(&s.to_string()),
        }
    }

    /// The full key of `name` under this path.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else if name.is_empty() {
            self.prefix.clone()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// [`Weights::get`] of `prefix.name`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor, WeightError> {
        self.weights.get(&self.key(name), shape)
    }

    /// [`Weights::get_vec`] of `prefix.name`.
    pub fn get_vec(&self, name: &str, len: usize) -> Result<Vec<f32>, WeightError> {
        self.weights.get_vec(&self.key(name), len)
    }

    /// [`Weights::get_opt`] of `prefix.name`.
    pub fn get_opt(&self, name: &str, shape: &[usize]) -> Result<Option<Tensor>, WeightError> {
        self.weights.get_opt(&self.key(name), shape)
    }

    /// The four tensors of a BatchNorm with `channels` channels under this path.
    pub fn batchnorm(&self, channels: usize) -> Result<BatchNormParams, WeightError> {
        Ok(BatchNormParams {
            weight: self.get_vec("weight", channels)?,
            bias: self.get_vec("bias", channels)?,
            running_mean: self.get_vec("running_mean", channels)?,
            running_var: self.get_vec("running_var", channels)?,
        })
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// [`Weights::contains`] of `prefix.name`.
    pub fn contains(&self, name: &str) -> bool {
        self.weights.contains(&self.key(name))
    }

    /// The weights this path reads from.
    pub fn weights(&self) -> &'a Weights {
        self.weights
    }
}
