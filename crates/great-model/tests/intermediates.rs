//! Block-by-block comparison with float64 intermediates: the authors' own (official 64x128
//! pair) and our reference's at 27x61 (padded to 32x64: one-pixel windows at 1/4, more
//! disparities than columns). Each intermediate is held to the rule the reference README
//! applies to the final disparity's max: at most 8x the error torch-f32 itself makes at that
//! point (testdata/igev/intermediates_torch_f32_error.json, tools/gen_intermediate_tolerances.py),
//! with a floor of 1e-6 of the tensor's largest value (8 ulps) where torch happens to be
//! nearly exact. Errors grow sharply after the cost-volume lookup (its samples move with the
//! disparity), which a single blanket bound could not follow.
mod common;

use great_model::{StereoModel, Trace};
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

fn check(case: &str, dir: &Path, golden: &str, index_file: &str, left: &str, right: &str) {
    let golden = load_golden(&dir.join(golden));
    let t = common::read_json(&testdata("igev/intermediates_torch_f32_error.json"));
    let l = common::load_rgb(&dir.join(left));
    let r = common::load_rgb(&dir.join(right));
    let (h, w) = (l.shape()[2], l.shape()[3]);
    let padder = great_model::InputPadder::new(h, w, 32);
    let (lp, rp) = (padder.pad(&l).unwrap(), padder.pad(&r).unwrap());
    let mut trace = Trace::on();
    common::synth_igev(0)
        .forward_padded(&lp, &rp, 1, &mut trace)
        .unwrap();
    let ours: HashMap<String, _> = trace.into_map().into_iter().collect();
    let mut failures = Vec::new();
    let names = index(&dir.join(index_file));
    assert!(
        names.len() > 100,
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
    check(
        "official_64x128",
        &testdata("official/intermediates"),
        "great_igev_intermediates_f64.safetensors",
        "INDEX.txt",
        "left.png",
        "right.png",
    );
}

#[test]
fn crop27x61_intermediates() {
    check(
        "crop27x61",
        &testdata("igev"),
        "crop27x61_intermediates_f32.safetensors",
        "crop27x61_INDEX.txt",
        "crop27x61_left.png",
        "crop27x61_right.png",
    );
}
