//! End to end on the goldens of our own torch reference (testdata/igev, written by
//! tools/gen_model_goldens.py): sizes that need padding, seed 7, 1 / 4 / 32 iterations,
//! each under the same acceptance rule as the official cases.
mod common;

use great_model::{StereoModel, Trace};
use great_tensor::testing::{load_golden, testdata};

fn case(pair: &str, seed: u64, iters: usize) {
    case_max_disp(pair, seed, iters, 192);
}

/// `max_disp` other than 192 is tagged `_md<max_disp>` in the golden names.
fn case_max_disp(pair: &str, seed: u64, iters: usize, max_disp: usize) {
    let dir = testdata("igev");
    let golden = load_golden(&dir.join(format!("{pair}.safetensors")));
    let stats = common::read_json(&dir.join("error_stats.json"));
    let left = common::load_rgb(&dir.join(format!("{pair}_left.png")));
    let right = common::load_rgb(&dir.join(format!("{pair}_right.png")));
    let model = common::synth_igev_max_disp(seed, max_disp);
    let out = model
        .infer(&left, &right, iters, &mut Trace::off())
        .unwrap();
    let md = if max_disp == 192 {
        String::new()
    } else {
        format!("_md{max_disp}")
    };
    let tag = format!("s{seed}_it{iters}{md}");
    let truth = &golden[&format!("disp_{tag}_f64")];
    assert_eq!(out.disparity.len(), truth.len(), "{pair}: output size");
    let name = format!("great_igev_{pair}_{tag}");
    common::accept(
        &name,
        common::err_stats(out.disparity.data(), truth.data()),
        common::torch_f32_error(&stats, &name),
    );
    let init = &golden[&format!("init_{tag}_f64")];
    assert_eq!(out.low_res.shape(), init.shape());
    let (_, _, init_max) = common::err_stats(out.low_res.data(), init.data());
    let t_init = common::torch_init_error(&stats, &name);
    assert!(
        init_max <= (8.0 * t_init).max(1e-3),
        "{name}: init_disp max error {init_max:.3e} (torch f32 {t_init:.3e})"
    );
}

#[test]
fn crop64x128_no_padding() {
    case("crop64x128", 0, 1);
    case("crop64x128", 0, 4);
    case("crop64x128", 7, 4);
}

#[test]
fn resize50x90_padded() {
    case("resize50x90", 0, 4);
    case("resize50x90", 7, 1);
    case("resize50x90", 7, 4);
}

#[test]
fn crop47x101_padded_odd() {
    case("crop47x101", 0, 1);
    case("crop47x101", 0, 4);
    case("crop47x101", 7, 4);
}

#[test]
fn crop47x101_32_iterations() {
    case("crop47x101", 0, 32);
}

#[test]
fn crop27x61_smallest_windows() {
    case("crop27x61", 0, 1);
}

#[test]
fn max_disp_384_and_768() {
    case_max_disp("crop64x128", 3, 4, 384);
    // Middlebury's setting: 192 disparities at 1/4 over a 16-column volume.
    case_max_disp("crop27x61", 5, 2, 768);
}
