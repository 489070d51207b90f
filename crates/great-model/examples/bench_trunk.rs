//! The context network's trunk (`MultiBasicEncoder`: 7x7 conv and layer1..layer3,
//! BatchNorm folded; GREAT-IGEV's, synth weights) on one image, whole maps against the
//! lean plan's row bands: wall time (the least of the repetitions), the peak bytes held,
//! and the image rows the bands read per image row (the halo recompute at full
//! resolution).
//!
//!     cargo run --release -p great-model --example bench_trunk -- [H W [REPS [ROWS]]]

use great_model::encoder::MultiBasicEncoder;
use great_model::Banding;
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
        *args.first().unwrap_or(&2016),
        *args.get(1).unwrap_or(&2976),
    );
    let reps = *args.get(2).unwrap_or(&2);
    let rows = *args
        .get(3)
        .unwrap_or(&great_model::MemoryPlan::LEAN_BAND_ROWS);
    let keys = parse_key_list(great_model::keys::IGEV_KEYS)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect::<Vec<_>>();
    let weights = Weights::synth(&keys, 0).with_policy(great_model::keys::EXCITIVE_POLICY);
    let cnet = MultiBasicEncoder::load(&weights.pp("cnet"), 2, 128).unwrap();
    let x = Tensor::from_fn(&[1, 3, h, w], |i| ((i * 7919) % 511) as f32 / 255.0 - 1.0);
    // As under a memory plan: no freed large buffers kept.
    great_tensor::limit_spare_buffers(Some(0));
    let mut reference: Option<Vec<u32>> = None;
    for banding in [Banding::Whole, Banding::Rows(rows)] {
        let bands = cnet.trunk_band_inputs(h, w, banding);
        let read: usize = bands.iter().map(|(a, b)| b - a).sum();
        let mut best = f64::INFINITY;
        let mut peak = 0;
        for _ in 0..reps {
            great_host::stage_peak_heap();
            let held = great_host::stage_peak_heap().unwrap_or(0);
            let t = Instant::now();
            let out = cnet.trunk_banded(&x, banding).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            peak = peak.max(
                great_host::stage_peak_heap()
                    .unwrap_or(0)
                    .saturating_sub(held),
            );
            let bits: Vec<u32> = out.data().iter().map(|v| v.to_bits()).collect();
            match &reference {
                None => reference = Some(bits),
                Some(r) => assert!(*r == bits, "{banding:?}: not the whole trunk's bits"),
            }
        }
        println!(
            "{h}x{w} {banding:?}: {best:.3} s, peak held {:.0} MiB, {} bands reading {:.3} image rows per row",
            peak as f64 / 1048576.0,
            bands.len(),
            read as f64 / h as f64
        );
    }
}
