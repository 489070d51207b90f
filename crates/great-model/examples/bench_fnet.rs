//! RAFT-Stereo's feature network (`BasicEncoder`, InstanceNorm, synth weights) on one
//! image, whole maps against the lean plan's streamed stem resolution: wall time (the
//! least of the repetitions) and the peak bytes held.
//!
//!     cargo run --release -p great-model --example bench_fnet -- [H W [REPS]]

use great_model::encoder::BasicEncoder;
use great_model::layers::Norm;
use great_model::MemoryPlan;
use great_tensor::Tensor;
use great_weights::synth::parse_key_list;
use great_weights::Weights;
use std::time::Instant;

#[global_allocator]
static ALLOC: great_host::HugePageHint = great_host::HugePageHint;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (h, w) = (
        *args.first().unwrap_or(&1024),
        *args.get(1).unwrap_or(&1472),
    );
    let reps = *args.get(2).unwrap_or(&2);
    let keys = parse_key_list(great_model::keys::RAFT_STEREO_KEYS)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect::<Vec<_>>();
    let weights = Weights::synth(&keys, 0);
    let fnet = BasicEncoder::load(&weights.pp("fnet"), 256, Norm::Instance).unwrap();
    let x = Tensor::from_fn(&[1, 3, h, w], |i| ((i * 7919) % 511) as f32 / 255.0 - 1.0);
    for (name, plan) in [
        ("whole", MemoryPlan::default()),
        ("lean", MemoryPlan::lean()),
    ] {
        let mut best = f64::INFINITY;
        let mut peak = 0;
        for _ in 0..reps {
            great_host::stage_peak_heap();
            let held = great_host::stage_peak_heap().unwrap_or(0);
            let t = Instant::now();
            let out = fnet.forward_planned(&x, &plan).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            drop(out);
            peak = peak.max(
                great_host::stage_peak_heap()
                    .unwrap_or(0)
                    .saturating_sub(held),
            );
        }
        println!(
            "{h}x{w} {name}: {best:.3} s, peak held {:.0} MiB",
            peak as f64 / 1048576.0
        );
    }
}
