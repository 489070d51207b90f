//! End to end against the authors' outputs of all three networks (128x256 Middlebury pair,
//! synth-v1 seed 0, 4 and 32 iterations) and of the baselines (testdata/official/baselines:
//! the same pair; RAFT-Stereo, IGEV-Stereo and Selective-IGEV 4 and 32, realtime 4 and 7,
//! RVC 4 iterations) under the acceptance rule of the reference README.
mod common;

use great_model::Trace;
use great_tensor::testing::{load_golden, testdata};

fn run(model: &str, iters: usize) {
    run_in("official/e2e", model, iters)
}

/// A baseline's case: its goldens hold the disparity alone (no low-resolution output).
fn baseline(model: &str, iters: usize) {
    run_in("official/baselines", model, iters)
}

fn run_in(folder: &str, model: &str, iters: usize) {
    let dir = testdata(folder);
    let file = model.replace('-', "_");
    let golden = load_golden(&dir.join(format!("{file}.safetensors")));
    let stats = common::read_json(&dir.join("error_stats.json"));
    let left = common::load_rgb(&dir.join("left.png"));
    let right = common::load_rgb(&dir.join("right.png"));
    let net = common::synth_model(model, 0, 192);
    let out = net.infer(&left, &right, iters, &mut Trace::off()).unwrap();
    let truth = &golden[&format!("disp_it{iters}_f64")];
    assert_eq!(out.disparity.len(), truth.len());
    let ours = common::err_stats(out.disparity.data(), truth.data());
    let case = format!("{file}_it{iters}");
    common::accept(&case, ours, common::torch_f32_error(&stats, &case));
    // IGEV / Selective: init_disp (before any GRU iteration); RAFT: the final low-resolution
    // x-flow. Either gets the rule's bound on the max.
    let init_key = format!("init_it{iters}_f64");
    let Some(init) = golden.get(&init_key) else {
        // RAFT-Stereo's baseline goldens store the disparity alone.
        assert!(folder.ends_with("baselines"), "{case}: {init_key} missing");
        return;
    };
    assert_eq!(out.low_res.shape(), init.shape());
    let (_, _, init_max) = common::err_stats(out.low_res.data(), init.data());
    let t_init = common::torch_init_error(&stats, &case);
    eprintln!("{case}: low-res output max {init_max:.3e} (torch f32 {t_init:.3e})");
    assert!(
        init_max <= (8.0 * t_init).max(1e-3),
        "{case}: low-res output max error {init_max}"
    );
}

#[test]
fn great_igev_4_iterations() {
    run("great-igev", 4);
}

#[test]
fn great_igev_32_iterations() {
    run("great-igev", 32);
}

#[test]
fn great_raft_4_iterations() {
    run("great-raft", 4);
}

#[test]
fn great_raft_32_iterations() {
    run("great-raft", 32);
}

#[test]
fn great_selective_4_iterations() {
    run("great-selective", 4);
}

#[test]
fn great_selective_32_iterations() {
    run("great-selective", 32);
}

#[test]
fn raft_stereo_4_iterations() {
    baseline("raft-stereo", 4);
}

#[test]
fn raft_stereo_32_iterations() {
    baseline("raft-stereo", 32);
}

#[test]
fn raft_stereo_realtime_4_iterations() {
    baseline("raft-stereo-realtime", 4);
}

#[test]
fn raft_stereo_realtime_7_iterations() {
    baseline("raft-stereo-realtime", 7);
}

#[test]
fn raft_stereo_rvc_4_iterations() {
    baseline("raft-stereo-rvc", 4);
}

#[test]
fn igev_stereo_4_iterations() {
    run_in("official/baselines", "igev-stereo", 4);
}

#[test]
fn igev_stereo_32_iterations() {
    run_in("official/baselines", "igev-stereo", 32);
}

#[test]
fn selective_igev_4_iterations() {
    run_in("official/baselines", "selective-igev", 4);
}

#[test]
fn selective_igev_32_iterations() {
    run_in("official/baselines", "selective-igev", 32);
}
