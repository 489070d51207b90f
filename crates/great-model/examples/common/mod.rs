//! What the examples share: numeric arguments, synth-v1 weights of a key list, and the
//! best time and peak held bytes of repeated runs.

use great_weights::synth::parse_key_list;
use great_weights::Weights;
use std::time::Instant;

/// The command line's numeric arguments, in order (others are skipped).
pub fn numeric_args() -> Vec<usize> {
    std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect()
}

/// Argument `i`, or `default`.
pub fn arg(args: &[usize], i: usize, default: usize) -> usize {
    *args.get(i).unwrap_or(&default)
}

/// synth-v1 weights (seed 0) of an official key list.
pub fn synth_weights(key_list: &str) -> Weights {
    let keys = parse_key_list(key_list)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect::<Vec<_>>();
    Weights::synth(&keys, 0)
}

/// The least wall time of `reps` runs of `f` and the most bytes held during one above
/// what was held before it; `f`'s output goes to `each` before it is dropped.
pub fn best_and_peak<T>(
    reps: usize,
    mut f: impl FnMut() -> T,
    mut each: impl FnMut(T),
) -> (f64, u64) {
    let (mut best, mut peak) = (f64::INFINITY, 0);
    for _ in 0..reps {
        great_host::stage_peak_heap();
        let held = great_host::stage_peak_heap().unwrap_or(0);
        let t = Instant::now();
        let out = f();
        best = best.min(t.elapsed().as_secs_f64());
        peak = peak.max(
            great_host::stage_peak_heap()
                .unwrap_or(0)
                .saturating_sub(held),
        );
        each(out);
    }
    (best, peak)
}
