//! synth-v1: deterministic synthetic weights that any language reproduces bit for bit.
//!
//! The rule is in `../shared/reference/README.md` ("Synthetic weights: rule synth-v1"); the
//! Python twin is `tools/synth_v1.py`, and `testdata/synth/synth_v1_vectors.safetensors` (made
//! by `tools/gen_synth_vectors.py` from that twin) pins both to the same bits.
//!
//! For key `K` (without any `module.` prefix), shape `S` and global seed `G`, element `i` of
//! the row-major tensor is the splitmix64 finaliser of `fnv1a64(K) ^ G + (i + 1) * golden`,
//! mapped to `[-1, 1)` with 24 bits, then `offset + amp * u` in f64, rounded once to f32.

use crate::WeightError;

const FNV_OFFSET: u64 = 0xCBF2_9CE4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01B3;
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// 64-bit FNV-1a of the UTF-8 bytes of `s`.
pub fn fnv1a64(s: &str) -> u64 {
    s.bytes().fold(FNV_OFFSET, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(FNV_PRIME)
    })
}

/// The splitmix64 finaliser (wrapping arithmetic).
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// True for the integer buffers synth-v1 fills with zeros (and the importer never requires).
pub fn is_num_batches_tracked(key: &str) -> bool {
    key.ends_with("num_batches_tracked")
}

/// `(offset, amp)` of synth-v1 for a float key, in the order the rule lists the cases.
pub fn offset_amp(key: &str, shape: &[usize]) -> (f64, f64) {
    if key.ends_with("running_var") {
        (1.0, 0.5)
    } else if key.ends_with("running_mean") {
        (0.0, 0.1)
    } else if shape.len() >= 2 {
        let fan: usize = shape[1..].iter().product();
        (0.0, (3.0 / fan as f64).sqrt())
    } else if key.ends_with(".weight") {
        (1.0, 0.2)
    } else {
        (0.0, 0.1)
    }
}

/// The synth-v1 values of `key` (row-major, `prod(shape)` of them). `num_batches_tracked`
/// keys are int64 zeros in the rule; here they come back as f32 zeros.
pub fn synth_tensor(key: &str, shape: &[usize], seed: u64) -> Vec<f32> {
    let n: usize = shape.iter().product();
    if is_num_batches_tracked(key) {
        return vec![0.0; n];
    }
    let s0 = fnv1a64(key) ^ seed;
    let (offset, amp) = offset_amp(key, shape);
    (0..n)
        .map(|i| {
            let x = s0.wrapping_add((i as u64).wrapping_add(1).wrapping_mul(GOLDEN));
            let top = (mix(x) >> 40) as f64; // 24 bits, exact in f64
            let u = 2.0 * top / 16_777_216.0 - 1.0; // 2^24
            (offset + amp * u) as f32
        })
        .collect()
}

/// Parses a `key<TAB>[shape]<TAB>dtype` list (testdata/keys/*.txt): one entry per non-empty
/// line, in file order. `[]` is a scalar.
pub fn parse_key_list(text: &str) -> Result<Vec<(String, Vec<usize>, String)>, WeightError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        let err = |reason: &str| WeightError::KeyList {
            line: n + 1,
            text: line.to_string(),
            reason: reason.to_string(),
        };
        let fields: Vec<&str> = line.split('\t').collect();
        let [key, shape, dtype] = fields[..] else {
            return Err(err("expected 3 tab-separated fields"));
        };
        if key.is_empty() {
            return Err(err("empty key"));
        }
        let inner = shape
            .trim()
            .strip_prefix('[')
            .and_then(|s| s.strip_suffix(']'))
            .ok_or_else(|| err("shape must be written [d0, d1, ...]"))?;
        let dims = inner
            .split(',')
            .map(str::trim)
            .filter(|d| !d.is_empty())
            .map(|d| {
                d.parse::<usize>()
                    .map_err(|_| err("shape has a non-integer size"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        out.push((key.to_string(), dims, dtype.trim().to_string()));
    }
    Ok(out)
}
