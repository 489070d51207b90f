//! End to end against the authors' GREAT-IGEV outputs (128x256 Middlebury pair, synth-v1
//! seed 0) under the acceptance rule of the reference README.
mod common;

use great_model::Trace;
use great_tensor::testing::{load_golden, testdata};

fn run(iters: usize) {
    let dir = testdata("official/e2e");
    let golden = load_golden(&dir.join("great_igev.safetensors"));
    let stats = common::read_json(&dir.join("error_stats.json"));
    let left = common::load_rgb(&dir.join("left.png"));
    let right = common::load_rgb(&dir.join("right.png"));
    let model = common::synth_igev(0);
    let out = model
        .infer(&left, &right, iters, &mut Trace::off())
        .unwrap();
    let truth = &golden[&format!("disp_it{iters}_f64")];
    assert_eq!(out.disparity.len(), truth.len());
    let ours = common::err_stats(out.disparity.data(), truth.data());
    let case = format!("great_igev_it{iters}");
    common::accept(&case, ours, common::torch_f32_error(&stats, &case));
    let init = &golden[&format!("init_it{iters}_f64")];
    let (_, _, init_max) = common::err_stats(out.init_disp.data(), init.data());
    // init_disp comes before any GRU iteration; it gets the rule's bound on the max.
    let t_init = common::torch_init_error(&stats, &case);
    eprintln!("init max {init_max:.3e} (torch f32 {t_init:.3e})");
    assert!(
        init_max <= (8.0 * t_init).max(1e-3),
        "init_disp max error {init_max}"
    );
}

#[test]
fn official_e2e_4_iterations() {
    run(4);
}

#[test]
fn official_e2e_32_iterations() {
    run(32);
}
