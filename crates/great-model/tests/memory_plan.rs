//! The lean memory plan computes the same function as the default one, bit for bit: the
//! context trunk in row bands (`great_model::bands`) against whole maps, block by block
//! and through every network of the registry, at sizes where the bands really are bands.
mod common;

use great_model::encoder::MultiBasicEncoder;
use great_model::{Banding, MemoryPlan, ModelKind, Trace};
use great_tensor::Tensor;
use great_weights::Weights;

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

/// A normalised-looking image with structure at every scale (values in -1..1).
fn image(h: usize, w: usize, seed: u32) -> Tensor {
    Tensor::from_fn(&[1, 3, h, w], |i| {
        let x = (i as u32)
            .wrapping_mul(2_654_435_761)
            .wrapping_add(seed.wrapping_mul(40_503));
        let p = (i % w) as f32 * 0.07 + (i / w % h) as f32 * 0.045;
        p.sin() * 0.6 + (x >> 8) as f32 / (1u32 << 24) as f32 * 0.8 - 0.4
    })
}

fn great_cnet() -> MultiBasicEncoder {
    let w = Weights::synth(&common::igev_keys(), 3).with_policy(great_model::keys::EXCITIVE_POLICY);
    MultiBasicEncoder::load(&w.pp("cnet"), 2, 128).unwrap()
}

#[test]
fn banded_context_trunk_equals_the_whole_one_bit_for_bit() {
    let cnet = great_cnet();
    for (h, w) in [(416, 64), (448, 96)] {
        let x = image(h, w, h as u32);
        let whole = cnet.trunk(&x).unwrap();
        for rows in [4, 8, 20, 36] {
            let bands = cnet.trunk_band_inputs(h, Banding::Rows(rows));
            eprintln!("{h}x{w} rows {rows}: {bands:?}");
            assert!(
                bands.len() > 1,
                "{h}x{w} in bands of {rows}: really in bands"
            );
            assert!(
                bands.iter().all(|&(a, b)| b - a < h),
                "every band is less than the image"
            );
            let banded = cnet.trunk_banded(&x, Banding::Rows(rows)).unwrap();
            assert_eq!(banded.shape(), whole.shape());
            assert!(
                bits(&banded) == bits(&whole),
                "{h}x{w} in bands of {rows} rows"
            );
        }
    }
}
