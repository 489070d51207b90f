//! End to end on the goldens of our own torch reference (testdata/igev, testdata/raft,
//! testdata/selective, testdata/raft_stereo{,_realtime,_rvc}, testdata/igev_stereo,
//! testdata/selective_igev, written by
//! tools/gen_model_goldens.py): sizes that need padding,
//! several seeds, 1 / 2 / 4 / 32 iterations, other max_disp, each case under the same
//! acceptance rule as the official ones.
mod common;

use great_model::Trace;
use great_tensor::testing::{load_golden, testdata};

/// One case: `pair` of `testdata/<dir>`, synth-v1 `seed`, `iters` iterations. A `max_disp`
/// other than 192 is tagged `_md<max_disp>` in the golden names.
fn case(model: &str, pair: &str, seed: u64, iters: usize, max_disp: usize) {
    let dir = testdata(match model {
        "great-igev" => "igev",
        "great-raft" => "raft",
        "great-selective" => "selective",
        "raft-stereo" => "raft_stereo",
        "raft-stereo-realtime" => "raft_stereo_realtime",
        "raft-stereo-rvc" => "raft_stereo_rvc",
        "igev-stereo" => "igev_stereo",
        "selective-igev" => "selective_igev",
        other => panic!("{other}: no goldens"),
    });
    let golden = load_golden(&dir.join(format!("{pair}.safetensors")));
    let stats = common::read_json(&dir.join("error_stats.json"));
    let left = common::load_rgb(&dir.join(format!("{pair}_left.png")));
    let right = common::load_rgb(&dir.join(format!("{pair}_right.png")));
    let net = common::synth_model(model, seed, max_disp);
    let out = net.infer(&left, &right, iters, &mut Trace::off()).unwrap();
    let md = if max_disp == 192 {
        String::new()
    } else {
        format!("_md{max_disp}")
    };
    let tag = format!("s{seed}_it{iters}{md}");
    let truth = &golden[&format!("disp_{tag}_f64")];
    assert_eq!(out.disparity.len(), truth.len(), "{pair}: output size");
    let name = format!("{}_{pair}_{tag}", model.replace('-', "_"));
    common::accept(
        &name,
        common::err_stats(out.disparity.data(), truth.data()),
        common::torch_f32_error(&stats, &name),
    );
    // IGEV / Selective: init_disp; RAFT, RAFT-Stereo: the final low-resolution x-flow.
    let init = &golden[&format!("init_{tag}_f64")];
    assert_eq!(out.low_res.shape(), init.shape());
    let (_, _, init_max) = common::err_stats(out.low_res.data(), init.data());
    let t_init = common::torch_init_error(&stats, &name);
    assert!(
        init_max <= (8.0 * t_init).max(1e-3),
        "{name}: low-res output max error {init_max:.3e} (torch f32 {t_init:.3e})"
    );
}

// ---- GREAT-IGEV ----

#[test]
fn igev_crop64x128_no_padding() {
    case("great-igev", "crop64x128", 0, 1, 192);
    case("great-igev", "crop64x128", 0, 4, 192);
    case("great-igev", "crop64x128", 7, 4, 192);
}

#[test]
fn igev_resize50x90_padded() {
    case("great-igev", "resize50x90", 0, 4, 192);
    case("great-igev", "resize50x90", 7, 1, 192);
    case("great-igev", "resize50x90", 7, 4, 192);
}

#[test]
fn igev_crop47x101_padded_odd() {
    case("great-igev", "crop47x101", 0, 1, 192);
    case("great-igev", "crop47x101", 0, 4, 192);
    case("great-igev", "crop47x101", 7, 4, 192);
}

#[test]
fn igev_crop47x101_32_iterations() {
    case("great-igev", "crop47x101", 0, 32, 192);
}

#[test]
fn igev_crop27x61_smallest_windows() {
    case("great-igev", "crop27x61", 0, 1, 192);
}

#[test]
fn igev_max_disp_384_and_768() {
    case("great-igev", "crop64x128", 3, 4, 384);
    // Middlebury's setting: 192 disparities at 1/4 over a 16-column volume.
    case("great-igev", "crop27x61", 5, 2, 768);
}

// ---- GREAT-RAFT ----

#[test]
fn raft_crop64x128_no_padding() {
    case("great-raft", "crop64x128", 0, 4, 192);
    case("great-raft", "crop64x128", 7, 1, 192);
    case("great-raft", "crop64x128", 7, 2, 192);
}

#[test]
fn raft_resize50x90_padded_odd_pyramid() {
    // 1/4 width 24: pyramid widths 24, 12, 6, 3
    case("great-raft", "resize50x90", 0, 2, 192);
    case("great-raft", "resize50x90", 3, 4, 192);
}

#[test]
fn raft_crop47x101_padded_odd() {
    case("great-raft", "crop47x101", 0, 1, 192);
    case("great-raft", "crop47x101", 0, 4, 192);
    case("great-raft", "crop47x101", 7, 2, 192);
}

#[test]
fn raft_32_iterations() {
    case("great-raft", "crop47x101", 0, 32, 192);
    case("great-raft", "crop27x61", 3, 32, 192);
}

#[test]
fn raft_crop27x61_narrowest_pyramid() {
    // 1/4 width 16: pyramid widths 16, 8, 4, 2
    case("great-raft", "crop27x61", 0, 1, 192);
    case("great-raft", "crop27x61", 3, 4, 192);
}

// ---- GREAT-Selective ----

#[test]
fn selective_crop64x128_no_padding() {
    case("great-selective", "crop64x128", 0, 4, 192);
    case("great-selective", "crop64x128", 7, 1, 192);
    case("great-selective", "crop64x128", 7, 2, 192);
}

#[test]
fn selective_resize50x90_padded() {
    case("great-selective", "resize50x90", 0, 2, 192);
    case("great-selective", "resize50x90", 3, 4, 192);
}

#[test]
fn selective_crop47x101_padded_odd() {
    case("great-selective", "crop47x101", 0, 1, 192);
    case("great-selective", "crop47x101", 0, 4, 192);
    case("great-selective", "crop47x101", 7, 2, 192);
}

#[test]
fn selective_32_iterations() {
    case("great-selective", "crop47x101", 0, 32, 192);
    case("great-selective", "crop27x61", 3, 32, 192);
}

#[test]
fn selective_crop27x61_smallest_windows() {
    case("great-selective", "crop27x61", 0, 1, 192);
    case("great-selective", "crop27x61", 3, 4, 192);
}

#[test]
fn selective_max_disp_768() {
    case("great-selective", "crop27x61", 5, 2, 768);
}

// ---- RAFT-Stereo ----

#[test]
fn raft_stereo_crop64x128_no_padding() {
    case("raft-stereo", "crop64x128", 0, 4, 192);
    case("raft-stereo", "crop64x128", 7, 1, 192);
    case("raft-stereo", "crop64x128", 7, 2, 192);
}

#[test]
fn raft_stereo_resize50x90_padded_odd_pyramid() {
    // 1/4 width 24: pyramid widths 24, 12, 6, 3
    case("raft-stereo", "resize50x90", 0, 2, 192);
    case("raft-stereo", "resize50x90", 3, 4, 192);
}

#[test]
fn raft_stereo_crop47x101_padded_odd() {
    case("raft-stereo", "crop47x101", 0, 1, 192);
    case("raft-stereo", "crop47x101", 0, 4, 192);
    case("raft-stereo", "crop47x101", 7, 2, 192);
}

#[test]
fn raft_stereo_32_iterations() {
    case("raft-stereo", "crop47x101", 0, 32, 192);
}

#[test]
fn raft_stereo_crop27x61_narrowest_pyramid() {
    // 1/4 width 16: pyramid widths 16, 8, 4, 2
    case("raft-stereo", "crop27x61", 0, 1, 192);
    case("raft-stereo", "crop27x61", 3, 4, 192);
}

// ---- RAFT-Stereo realtime (1/8 resolution: padded widths of 128 and more) ----

#[test]
fn raft_stereo_realtime_crop64x128_no_padding() {
    case("raft-stereo-realtime", "crop64x128", 0, 7, 192);
    case("raft-stereo-realtime", "crop64x128", 7, 1, 192);
    case("raft-stereo-realtime", "crop64x128", 7, 2, 192);
}

#[test]
fn raft_stereo_realtime_crop47x101_padded() {
    case("raft-stereo-realtime", "crop47x101", 0, 4, 192);
    case("raft-stereo-realtime", "crop47x101", 3, 7, 192);
}

#[test]
fn raft_stereo_realtime_32_iterations() {
    case("raft-stereo-realtime", "crop47x101", 3, 32, 192);
}

#[test]
fn raft_stereo_realtime_crop37x133_odd_pyramid() {
    // 1/8 width 20: pyramid widths 20, 10, 5, 2
    case("raft-stereo-realtime", "crop37x133", 0, 7, 192);
    case("raft-stereo-realtime", "crop37x133", 5, 3, 192);
}

// ---- RAFT-Stereo RVC (InstanceNorm context network) ----

#[test]
fn raft_stereo_rvc_crop64x128_no_padding() {
    case("raft-stereo-rvc", "crop64x128", 0, 4, 192);
    case("raft-stereo-rvc", "crop64x128", 7, 2, 192);
}

#[test]
fn raft_stereo_rvc_padded() {
    case("raft-stereo-rvc", "resize50x90", 0, 2, 192);
    case("raft-stereo-rvc", "crop47x101", 0, 1, 192);
    case("raft-stereo-rvc", "crop27x61", 3, 4, 192);
}

#[test]
fn raft_stereo_rvc_32_iterations() {
    case("raft-stereo-rvc", "crop47x101", 0, 32, 192);
}

// ---- IGEV-Stereo and Selective-IGEV (the same cases for both) ----

fn baseline_no_padding_second_seed(model: &str) {
    case(model, "crop64x128", 7, 4, 192);
}

fn baseline_padded(model: &str) {
    case(model, "resize50x90", 0, 2, 192);
    case(model, "resize50x90", 3, 4, 192);
    case(model, "crop47x101", 0, 1, 192);
    case(model, "crop47x101", 0, 4, 192);
    case(model, "crop47x101", 7, 2, 192);
    // 1/4 size 8x16: the hourglass' 1/32 level is 1x2, and D = 48 > 16 columns.
    case(model, "crop27x61", 0, 1, 192);
    case(model, "crop27x61", 3, 4, 192);
}

fn baseline_32_iterations(model: &str) {
    case(model, "crop47x101", 0, 32, 192);
}

fn baseline_other_max_disp(model: &str) {
    // D = 24 (halved to 12, 6, 3) and D = 64 over a 32-column volume.
    case(model, "crop64x128", 3, 4, 96);
    case(model, "crop47x101", 5, 2, 256);
}

#[test]
fn igev_stereo_no_padding_second_seed() {
    baseline_no_padding_second_seed("igev-stereo");
}

#[test]
fn igev_stereo_padded() {
    baseline_padded("igev-stereo");
}

#[test]
fn igev_stereo_32_iterations() {
    baseline_32_iterations("igev-stereo");
}

#[test]
fn igev_stereo_max_disp_96_and_256() {
    baseline_other_max_disp("igev-stereo");
}

#[test]
fn selective_igev_no_padding_second_seed() {
    baseline_no_padding_second_seed("selective-igev");
}

#[test]
fn selective_igev_padded() {
    baseline_padded("selective-igev");
}

#[test]
fn selective_igev_32_iterations() {
    baseline_32_iterations("selective-igev");
}

#[test]
fn selective_igev_max_disp_96_and_256() {
    baseline_other_max_disp("selective-igev");
}

/// Every case of the error_stats.json files is run by a test above (the baselines' through
/// the `baseline_*` helpers, called for both networks).
#[test]
fn every_golden_case_is_tested() {
    let src = include_str!("own_goldens.rs");
    for (model, dir) in [
        ("great_igev", "igev"),
        ("great_raft", "raft"),
        ("great_selective", "selective"),
        ("raft_stereo", "raft_stereo"),
        ("raft_stereo_realtime", "raft_stereo_realtime"),
        ("raft_stereo_rvc", "raft_stereo_rvc"),
        ("igev_stereo", "igev_stereo"),
        ("selective_igev", "selective_igev"),
    ] {
        let stats = common::read_json(&testdata(dir).join("error_stats.json"));
        for name in stats.as_object().unwrap().keys() {
            let rest = name.strip_prefix(&format!("{model}_")).unwrap();
            // <pair>_s<seed>_it<n>[_md<m>]
            let (pair, tag) = rest.split_once("_s").unwrap();
            let seed = tag.split('_').next().unwrap();
            let iters = tag.split("_it").nth(1).unwrap().split('_').next().unwrap();
            let md = tag.split("_md").nth(1).unwrap_or("192");
            let call = format!(
                "case(\"{}\", \"{pair}\", {seed}, {iters}, {md})",
                model.replace('_', "-")
            );
            let baseline = format!("case(model, \"{pair}\", {seed}, {iters}, {md})");
            let is_baseline = matches!(model, "igev_stereo" | "selective_igev");
            assert!(
                src.contains(&call) || (is_baseline && src.contains(&baseline)),
                "{name}: no test runs {call}"
            );
        }
    }
}
