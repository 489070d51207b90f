//! Reference README fact 13: the forward is bit-reproducible at any thread count. Each
//! network runs the same padded pair (27x61 -> 32x64, 2 iterations; RAFT-Stereo realtime,
//! which needs a padded width of 128, 27x101 -> 32x128) in rayon pools of 1, 2 and 3
//! threads; disparity and low-resolution output must be bit-identical. The lean memory plan
//! too, on a taller pair (its GRU bands run on several threads each).
mod common;

use great_model::{Banding, MemoryPlan, Trace};
use great_tensor::testing::testdata;
use great_tensor::Tensor;

fn crop(t: &Tensor, h: usize, w: usize) -> Tensor {
    great_tensor::ops::crop2d(t, 0, 0, h, w).unwrap()
}

fn run_threads(model: &str) {
    run_threads_on(model, 27, 61)
}

fn run_threads_on(model: &str, h: usize, w: usize) {
    run_threads_plan(model, h, w, MemoryPlan::default())
}

fn run_threads_plan(model: &str, h: usize, w: usize, plan: MemoryPlan) {
    let dir = testdata("official/e2e");
    let left = crop(&common::load_rgb(&dir.join("left.png")), h, w);
    let right = crop(&common::load_rgb(&dir.join("right.png")), h, w);
    let net = common::synth_model(model, 0, 192);
    let outs: Vec<(Vec<u32>, Vec<u32>)> = common::bits_at_1_2_3_threads(|| {
        let out = net
            .infer(&left, &right, 2, &mut Trace::off().with_plan(plan))
            .unwrap();
        vec![out.disparity, out.low_res]
    })
    .into_iter()
    .map(|mut o| {
        let low = o.pop().unwrap();
        (o.pop().unwrap(), low)
    })
    .collect();
    assert_eq!(outs[0].0.len(), h * w, "{model}: output size");
    for (i, o) in outs.iter().enumerate().skip(1) {
        assert!(
            o.0 == outs[0].0,
            "{model}: disparity differs between 1 and {} threads",
            i + 1
        );
        assert!(
            o.1 == outs[0].1,
            "{model}: low-res output differs between 1 and {} threads",
            i + 1
        );
    }
}

#[test]
fn great_igev_is_bit_identical_for_1_2_3_threads() {
    run_threads("great-igev");
}

#[test]
fn great_raft_is_bit_identical_for_1_2_3_threads() {
    run_threads("great-raft");
}

#[test]
fn great_selective_is_bit_identical_for_1_2_3_threads() {
    run_threads("great-selective");
}

#[test]
fn raft_stereo_is_bit_identical_for_1_2_3_threads() {
    run_threads("raft-stereo");
}

#[test]
fn raft_stereo_realtime_is_bit_identical_for_1_2_3_threads() {
    run_threads_on("raft-stereo-realtime", 27, 101);
}

#[test]
fn igev_stereo_is_bit_identical_for_1_2_3_threads() {
    run_threads("igev-stereo");
}

#[test]
fn selective_igev_is_bit_identical_for_1_2_3_threads() {
    run_threads("selective-igev");
}

/// 120x61 -> 128x64: 32 rows at 1/4 resolution, the finest GRU level in 4 bands of 8.
fn run_threads_lean(model: &str) {
    let plan = MemoryPlan {
        context_trunk: Banding::Rows(8),
        gru_bands: Banding::Rows(8),
        ..MemoryPlan::lean()
    };
    run_threads_plan(model, 120, 61, plan)
}

#[test]
fn igev_stereo_lean_plan_is_bit_identical_for_1_2_3_threads() {
    run_threads_lean("igev-stereo");
}

#[test]
fn raft_stereo_lean_plan_is_bit_identical_for_1_2_3_threads() {
    run_threads_lean("raft-stereo");
}

#[test]
fn great_selective_lean_plan_is_bit_identical_for_1_2_3_threads() {
    run_threads_lean("great-selective");
}
