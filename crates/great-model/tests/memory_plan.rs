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

/// Every network of the registry on a tall pair (so that its context trunk really runs in
/// bands of 4 rows at 1/4 resolution), 2 iterations: the lean plan's disparity and
/// low-resolution output are the default plan's, bit for bit.
fn lean_equals_whole(model: &str, h: usize, w: usize) {
    let net = common::synth_model(model, 1, 64);
    let pattern = |seed: u32| {
        Tensor::from_fn(&[1, 3, h, w], move |i| {
            let (x, y) = ((i % w) as f32, (i / w % h) as f32);
            let c = (i / (w * h)) as f32;
            let n = (i as u32).wrapping_mul(2_246_822_519).wrapping_add(seed) >> 24;
            (127.0 + 90.0 * ((x + 3.0 * c) * 0.21 + y * 0.13).sin() + n as f32 * 0.1)
                .clamp(0.0, 255.0)
        })
    };
    let (left, right) = (pattern(1), pattern(2));
    let run = |plan: MemoryPlan| {
        let mut trace = Trace::off().with_plan(plan);
        net.infer(&left, &right, 2, &mut trace).unwrap()
    };
    let whole = run(MemoryPlan::default());
    let lean = run(MemoryPlan {
        context_trunk: Banding::Rows(4),
        ..MemoryPlan::lean()
    });
    assert!(
        bits(&lean.disparity) == bits(&whole.disparity),
        "{model}: disparity"
    );
    assert!(
        bits(&lean.low_res) == bits(&whole.low_res),
        "{model}: low-res output"
    );
}

#[test]
fn lean_plan_equals_whole_maps_for_every_network() {
    // 224 rows: the context trunk's 56 output rows run in 14 bands.
    for kind in ModelKind::all() {
        let name = kind.name();
        let w = if name == "raft-stereo-realtime" {
            128
        } else {
            64
        };
        lean_equals_whole(name, 224, w);
    }
}

#[test]
fn feature_network_in_place_equals_the_whole_one_bit_for_bit() {
    use great_model::encoder::BasicEncoder;
    use great_model::layers::Norm;
    let keys = great_weights::synth::parse_key_list(great_model::keys::RAFT_STEREO_KEYS)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect::<Vec<_>>();
    let w = Weights::synth(&keys, 5);
    let fnet = BasicEncoder::load(&w.pp("fnet"), 256, Norm::Instance).unwrap();
    // layer1's two blocks and the second block of layer2 and layer3.
    assert_eq!(fnet.in_place_blocks(), 4);
    let x = image(96, 160, 7);
    let whole = fnet.forward(&x).unwrap();
    let lean = fnet.forward_planned(&x, &MemoryPlan::lean()).unwrap();
    assert!(bits(&lean) == bits(&whole));
}
