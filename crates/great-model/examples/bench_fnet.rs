//! RAFT-Stereo's feature network (`BasicEncoder`, InstanceNorm, synth weights) on one
//! image, whole maps against the lean plan's streamed stem resolution: wall time (the
//! least of the repetitions) and the peak bytes held.
//!
//!     cargo run --release -p great-model --example bench_fnet -- [H W [REPS]] [whole|lean]
//!
//! A plan's name runs that plan alone (for a profiler); the lean plan runs as the CLI
//! runs it (no spare buffers kept, freed blocks back to the kernel at once).

mod common;

use great_model::encoder::BasicEncoder;
use great_model::layers::Norm;
use great_model::MemoryPlan;
use great_tensor::Tensor;

#[global_allocator]
static ALLOC: great_host::HugePageHint = great_host::HugePageHint;

fn main() {
    let args = common::numeric_args();
    let (h, w) = (common::arg(&args, 0, 1024), common::arg(&args, 1, 1472));
    let reps = common::arg(&args, 2, 2);
    let weights = common::synth_weights(great_model::keys::RAFT_STEREO_KEYS);
    let fnet = BasicEncoder::load(&weights.pp("fnet"), 256, Norm::Instance).unwrap();
    let x = Tensor::from_fn(&[1, 3, h, w], |i| ((i * 7919) % 511) as f32 / 255.0 - 1.0);
    let only: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a == "whole" || a == "lean")
        .collect();
    for (name, plan) in [
        ("whole", MemoryPlan::default()),
        ("lean", MemoryPlan::lean()),
    ] {
        if !only.is_empty() && !only.iter().any(|o| o == name) {
            continue;
        }
        if name == "lean" {
            great_host::return_freed_blocks();
            great_tensor::limit_spare_buffers(Some(0));
        }
        let (best, peak) =
            common::best_and_peak(reps, || fnet.forward_planned(&x, &plan).unwrap(), drop);
        println!(
            "{h}x{w} {name}: {best:.3} s, peak held {:.0} MiB",
            peak as f64 / 1048576.0
        );
    }
}
