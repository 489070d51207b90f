//! The context network's trunk (`MultiBasicEncoder`: 7x7 conv and layer1..layer3,
//! BatchNorm folded; GREAT-IGEV's, synth weights) on one image, whole maps against the
//! lean plan's row bands: wall time (the least of the repetitions), the peak bytes held,
//! and the image rows the bands read per image row (the halo recompute at full
//! resolution).
//!
//!     cargo run --release -p great-model --example bench_trunk -- [H W [REPS [ROWS]]]

mod common;

use great_model::encoder::MultiBasicEncoder;
use great_model::Banding;
use great_tensor::Tensor;

#[global_allocator]
static ALLOC: great_host::HugePageHint = great_host::HugePageHint;

fn main() {
    let args = common::numeric_args();
    let (h, w) = (common::arg(&args, 0, 2016), common::arg(&args, 1, 2976));
    let reps = common::arg(&args, 2, 2);
    let rows = common::arg(&args, 3, great_model::MemoryPlan::LEAN_BAND_ROWS);
    let weights = common::synth_weights(great_model::keys::IGEV_KEYS)
        .with_policy(great_model::keys::EXCITIVE_POLICY);
    let cnet = MultiBasicEncoder::load(&weights.pp("cnet"), 2, 128).unwrap();
    let x = Tensor::from_fn(&[1, 3, h, w], |i| ((i * 7919) % 511) as f32 / 255.0 - 1.0);
    // As under a memory plan: no freed large buffers kept.
    great_tensor::limit_spare_buffers(Some(0));
    let mut reference: Option<Vec<u32>> = None;
    for banding in [Banding::Whole, Banding::Rows(rows)] {
        let bands = cnet.trunk_band_inputs(h, w, banding);
        let read: usize = bands.iter().map(|(a, b)| b - a).sum();
        let (best, peak) = common::best_and_peak(
            reps,
            || cnet.trunk_banded(&x, banding).unwrap(),
            |out| {
                let bits: Vec<u32> = out.data().iter().map(|v| v.to_bits()).collect();
                match &reference {
                    None => reference = Some(bits),
                    Some(r) => assert!(*r == bits, "{banding:?}: not the whole trunk's bits"),
                }
            },
        );
        println!(
            "{h}x{w} {banding:?}: {best:.3} s, peak held {:.0} MiB, {} bands reading {:.3} image rows per row",
            peak as f64 / 1048576.0,
            bands.len(),
            read as f64 / h as f64
        );
    }
}
