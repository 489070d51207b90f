//! End to end against the authors' GREAT-IGEV outputs (128x256 Middlebury pair, synth-v1
//! seed 0) under the acceptance rule of the reference README.
mod common;

use great_model::Trace;
use great_tensor::testing::{load_golden, testdata};

fn torch_f32_error(stats: &str, case: &str) -> (f64, f64, f64) {
    // error_stats.json is small and flat: pull the three numbers of `case` by name.
    let start = stats
        .find(&format!("\"{case}\""))
        .unwrap_or_else(|| panic!("{case} not in error_stats.json"));
    let block = &stats[start..];
    let block = &block[..block.find('}').unwrap()];
    let num = |k: &str| -> f64 {
        let i = block.find(&format!("\"{k}\"")).unwrap() + k.len() + 3;
        let rest = block[i..].trim_start_matches([':', ' ']);
        rest[..rest.find([',', '\n']).unwrap_or(rest.len())]
            .trim()
            .parse()
            .unwrap()
    };
    (num("disp_meanabs"), num("disp_p99abs"), num("disp_maxabs"))
}

fn run(iters: usize) {
    let dir = testdata("official/e2e");
    let golden = load_golden(&dir.join("great_igev.safetensors"));
    let stats = std::fs::read_to_string(dir.join("error_stats.json")).unwrap();
    let left = common::load_rgb(&dir.join("left.png"));
    let right = common::load_rgb(&dir.join("right.png"));
    let model = common::synth_igev(0);
    let out = model
        .infer(&left, &right, iters, &mut Trace::off())
        .unwrap();
    let truth = &golden[&format!("disp_it{iters}_f64")];
    assert_eq!(out.disparity.len(), truth.len());
    let ours = common::err_stats(out.disparity.data(), truth.data());
    common::accept(
        &format!("great_igev it{iters}"),
        ours,
        torch_f32_error(&stats, &format!("great_igev_it{iters}")),
    );
    let init = &golden[&format!("init_it{iters}_f64")];
    let (_, _, init_max) = common::err_stats(out.init_disp.data(), init.data());
    // init_disp comes before any GRU iteration: same bound as torch-f32's own init error x8.
    eprintln!("init max {init_max:.3e}");
    assert!(
        init_max <= 8.0 * 1.0833208636036318e-3,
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
