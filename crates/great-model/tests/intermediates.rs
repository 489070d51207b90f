//! Block-by-block comparison with float64 intermediates: the authors' own (official 64x128
//! pair, GREAT-IGEV, 1 iteration) and our reference's at 27x61 (padded to 32x64: one-pixel
//! windows at 1/4, more disparities than columns) for GREAT-IGEV (1 iteration), GREAT-RAFT
//! and GREAT-Selective (2 iterations each, every tap of both), and IGEV-Stereo and
//! Selective-IGEV (1 iteration: match features, group-wise correlation volume, init
//! probability, context attention, the first iteration's taps). Each intermediate is held to
//! the rule the reference README applies to the final disparity's max: at most 8x the error
//! torch-f32 itself makes at that point (testdata/igev/intermediates_torch_f32_error.json,
//! testdata/{raft,selective,igev_stereo,selective_igev}/crop27x61_intermediates_torch_f32_error.json),
//! with a floor of 1e-6 of the tensor's largest value (8 ulps) where torch happens to be
//! nearly exact. Errors grow sharply after the cost-volume lookup (its samples move with the
//! disparity), which a single blanket bound could not follow.
mod common;

use great_model::Trace;
use great_tensor::testing::{load_golden, testdata};
use std::collections::HashMap;
use std::path::Path;

/// name -> (stored name, shape) from an INDEX.txt, resolving `same-as` lines.
fn index(path: &Path) -> Vec<(String, String)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            let stored = f
                .get(2)
                .and_then(|s| s.strip_prefix("same-as "))
                .unwrap_or(f[0]);
            (f[0].to_string(), stored.to_string())
        })
        .collect()
}

/// One intermediates file: `model` run for `iters` iterations on `left` / `right` of `dir`.
struct Spec<'a> {
    case: &'a str,
    model: &'a str,
    iters: usize,
    dir: &'a Path,
    golden: &'a str,
    index: &'a str,
    errors: &'a Path,
    left: &'a str,
    right: &'a str,
    /// The fewest intermediates the index must list (so a truncated file cannot pass).
    at_least: usize,
}

fn check(spec: Spec<'_>) {
    let Spec {
        case,
        model,
        iters,
        dir,
        golden,
        index: index_file,
        errors,
        left,
        right,
        at_least,
    } = spec;
    let golden = load_golden(&dir.join(golden));
    let t = common::read_json(errors);
    let l = common::load_rgb(&dir.join(left));
    let r = common::load_rgb(&dir.join(right));
    let (h, w) = (l.shape()[2], l.shape()[3]);
    let padder = great_model::InputPadder::new(h, w, 32);
    let (lp, rp) = (padder.pad(&l).unwrap(), padder.pad(&r).unwrap());
    let mut trace = Trace::on();
    common::synth_model(model, 0, 192)
        .forward_padded(lp, rp, iters, &mut trace)
        .unwrap();
    let ours: HashMap<String, _> = trace.into_map().into_iter().collect();
    let mut failures = Vec::new();
    let names = index(&dir.join(index_file));
    assert!(
        names.len() >= at_least,
        "{case}: index lists {} intermediates",
        names.len()
    );
    for (name, stored) in &names {
        let g = &golden[stored];
        let Some(o) = ours.get(name) else {
            failures.push(format!("{name}: not produced"));
            continue;
        };
        if o.len() != g.len() {
            failures.push(format!("{name}: {:?} vs golden {:?}", o.shape(), g.shape()));
            continue;
        }
        let (_, _, max) = common::err_stats(o.data(), g.data());
        let tc = &t[case][name];
        let (t_max, scale) = (tc["max"].as_f64().unwrap(), tc["scale"].as_f64().unwrap());
        let limit = (8.0 * t_max).max(1e-6 * scale);
        if max > limit {
            failures.push(format!("{name}: max error {max:.3e} > limit {limit:.3e} (torch f32 {t_max:.3e}, scale {scale:.3e})"));
        }
    }
    assert!(
        failures.is_empty(),
        "{case}: intermediates departing from float64:\n{}",
        failures.join("\n")
    );
}

#[test]
fn official_64x128_intermediates() {
    check(Spec {
        case: "official_64x128",
        model: "great-igev",
        iters: 1,
        dir: &testdata("official/intermediates"),
        golden: "great_igev_intermediates_f64.safetensors",
        index: "INDEX.txt",
        errors: &testdata("igev/intermediates_torch_f32_error.json"),
        left: "left.png",
        right: "right.png",
        at_least: 100,
    });
}

#[test]
fn igev_crop27x61_intermediates() {
    check(Spec {
        case: "crop27x61",
        model: "great-igev",
        iters: 1,
        dir: &testdata("igev"),
        golden: "crop27x61_intermediates_f32.safetensors",
        index: "crop27x61_INDEX.txt",
        errors: &testdata("igev/intermediates_torch_f32_error.json"),
        left: "crop27x61_left.png",
        right: "crop27x61_right.png",
        at_least: 100,
    });
}

#[test]
fn raft_crop27x61_intermediates_2_iterations() {
    check(Spec {
        case: "crop27x61",
        model: "great-raft",
        iters: 2,
        dir: &testdata("raft"),
        golden: "crop27x61_intermediates_f32.safetensors",
        index: "crop27x61_INDEX.txt",
        errors: &testdata("raft/crop27x61_intermediates_torch_f32_error.json"),
        left: "crop27x61_left.png",
        right: "crop27x61_right.png",
        at_least: 48,
    });
}

#[test]
fn selective_crop27x61_intermediates_2_iterations() {
    check(Spec {
        case: "crop27x61",
        model: "great-selective",
        iters: 2,
        dir: &testdata("selective"),
        golden: "crop27x61_intermediates_f32.safetensors",
        index: "crop27x61_INDEX.txt",
        errors: &testdata("selective/crop27x61_intermediates_torch_f32_error.json"),
        left: "crop27x61_left.png",
        right: "crop27x61_right.png",
        at_least: 55,
    });
}

#[test]
fn igev_stereo_crop27x61_intermediates() {
    check(Spec {
        case: "crop27x61",
        model: "igev-stereo",
        iters: 1,
        dir: &testdata("igev_stereo"),
        golden: "crop27x61_intermediates_f32.safetensors",
        index: "crop27x61_INDEX.txt",
        errors: &testdata("igev_stereo/crop27x61_intermediates_torch_f32_error.json"),
        left: "crop27x61_left.png",
        right: "crop27x61_right.png",
        at_least: 14,
    });
}

#[test]
fn selective_igev_crop27x61_intermediates() {
    check(Spec {
        case: "crop27x61",
        model: "selective-igev",
        iters: 1,
        dir: &testdata("selective_igev"),
        golden: "crop27x61_intermediates_f32.safetensors",
        index: "crop27x61_INDEX.txt",
        errors: &testdata("selective_igev/crop27x61_intermediates_torch_f32_error.json"),
        left: "crop27x61_left.png",
        right: "crop27x61_right.png",
        at_least: 23,
    });
}
