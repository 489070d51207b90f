//! [`LoadReport`]: what a load applied, missed, mismatched and left unused.

use std::fmt;

use crate::WeightError;

/// How many entries of each list `Display` prints before "... and N more".
const SHOW: usize = 8;

/// The outcome of fitting a weights file to a model.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoadReport {
    /// Where the weights came from.
    pub source: String,
    /// Keys whose values went into the model, sorted.
    pub applied: Vec<String>,
    /// Keys the model needs that are absent, with the expected shape.
    pub missing: Vec<(String, Vec<usize>)>,
    /// `(key, expected, found)` for keys present with another shape.
    pub mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// Float keys in the file that nothing asked for (a warning; an error under strict).
    pub unused: Vec<String>,
    /// Unused keys the caller marked optional (training-only modules): accepted silently.
    pub optional_unused: Vec<String>,
    /// Aliased twins (see `KeyPolicy::alias`) whose values differ.
    pub alias_warnings: Vec<String>,
    /// Whether the `module.` prefix was stripped from every key.
    pub prefix_stripped: bool,
    /// A "did you mean" for each of the first missing keys: `(missing, closest unused)`.
    pub suggestions: Vec<(String, String)>,
}

impl LoadReport {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        source: String,
        applied: Vec<String>,
        missing: Vec<(String, Vec<usize>)>,
        mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
        unused: Vec<String>,
        optional_unused: Vec<String>,
        alias_warnings: Vec<String>,
        prefix_stripped: bool,
    ) -> Self {
        let candidates: Vec<&str> = unused
            .iter()
            .chain(optional_unused.iter())
            .map(String::as_str)
            .collect();
        let suggestions = missing
            .iter()
            .take(SHOW * 2)
            .filter_map(|(k, _)| {
                closest_key(k, candidates.iter().copied()).map(|c| (k.clone(), c.to_string()))
            })
            .collect();
        Self {
            source,
            applied,
            missing,
            mismatched,
            unused,
            optional_unused,
            alias_warnings,
            prefix_stripped,
            suggestions,
        }
    }

    /// No missing and no mismatched keys.
    pub fn is_ok(&self) -> bool {
        self.missing.is_empty() && self.mismatched.is_empty()
    }

    /// Fails on missing or mismatched keys, and on unused keys when `strict`; the error
    /// carries this whole report.
    pub fn check(&self, strict: bool) -> Result<(), WeightError> {
        if self.is_ok() && (!strict || self.unused.is_empty()) {
            Ok(())
        } else {
            Err(WeightError::Load(Box::new(self.clone())))
        }
    }

    /// The "did you mean" for a missing key, if one was found.
    pub fn suggestion(&self, key: &str) -> Option<&str> {
        self.suggestions
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, s)| s.as_str())
    }
}

fn more(f: &mut fmt::Formatter<'_>, total: usize) -> fmt::Result {
    if total > SHOW {
        writeln!(f, "    ... and {} more", total - SHOW)?;
    }
    Ok(())
}

impl fmt::Display for LoadReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "weights `{}`: {} applied, {} missing, {} mismatched, {} unused, {} training-only accepted{}",
            self.source,
            self.applied.len(),
            self.missing.len(),
            self.mismatched.len(),
            self.unused.len(),
            self.optional_unused.len(),
            if self.prefix_stripped {
                "; `module.` prefix stripped"
            } else {
                ""
            }
        )?;
        if !self.missing.is_empty() {
            writeln!(f, "  missing:")?;
            for (k, shape) in self.missing.iter().take(SHOW) {
                match self.suggestion(k) {
                    Some(s) => writeln!(f, "    `{k}` {shape:?}: did you mean `{s}`?")?,
                    None => writeln!(f, "    `{k}` {shape:?}")?,
                }
            }
            more(f, self.missing.len())?;
        }
        if !self.mismatched.is_empty() {
            writeln!(f, "  shape mismatch:")?;
            for (k, expected, found) in self.mismatched.iter().take(SHOW) {
                writeln!(
                    f,
                    "    `{k}`: model expects {expected:?}, file has {found:?}"
                )?;
            }
            more(f, self.mismatched.len())?;
        }
        if !self.unused.is_empty() {
            writeln!(f, "  unused (warning; an error under --strict):")?;
            for k in self.unused.iter().take(SHOW) {
                writeln!(f, "    `{k}`")?;
            }
            more(f, self.unused.len())?;
        }
        for w in self.alias_warnings.iter().take(SHOW) {
            writeln!(f, "  warning: {w}")?;
        }
        more(f, self.alias_warnings.len())?;
        Ok(())
    }
}

/// Levenshtein distance over bytes, two rows.
fn edit_distance(a: &[u8], b: &[u8]) -> usize {
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, &ca) in a.iter().enumerate() {
        cur[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// Number of trailing dot-separated segments two keys share.
fn shared_suffix(a: &str, b: &str) -> usize {
    a.rsplit('.')
        .zip(b.rsplit('.'))
        .take_while(|(x, y)| x == y)
        .count()
}

/// The candidate closest to `key`. A candidate that ends with `.key`, or that `key` ends
/// with after a dot (a prefix problem), comes first; then the smallest edit distance, ties
/// broken by more shared trailing segments. Apart from prefix problems the distance must be
/// at most a third of the key's length, so unrelated keys are not offered.
pub fn closest_key<'c>(key: &str, candidates: impl Iterator<Item = &'c str>) -> Option<&'c str> {
    let limit = (key.len() / 3).max(2);
    candidates
        .filter_map(|c| {
            let d = edit_distance(key.as_bytes(), c.as_bytes());
            let prefix_problem = c.ends_with(&format!(".{key}")) || key.ends_with(&format!(".{c}"));
            (d <= limit || prefix_problem)
                .then(|| (!prefix_problem, d, usize::MAX - shared_suffix(key, c), c))
        })
        .min()
        .map(|(_, _, _, c)| c)
}
