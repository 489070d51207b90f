//! Every intermediate of the authors' GREAT-IGEV (64x128, synth-v1 seed 0, 1 iteration,
//! float64) against ours in float32, block by block.
mod common;

use great_model::Trace;
use great_tensor::testing::{load_golden, testdata};

#[test]
fn official_intermediates_match() {
    let dir = testdata("official/intermediates");
    let golden = load_golden(&dir.join("great_igev_intermediates_f64.safetensors"));
    let left = common::load_rgb(&dir.join("left.png"));
    let right = common::load_rgb(&dir.join("right.png"));
    let model = common::synth_igev(0);
    let mut trace = Trace::on();
    model.forward_padded(&left, &right, 1, &mut trace).unwrap();
    let ours = trace.into_map();
    let mut names: Vec<&String> = golden.keys().collect();
    names.sort();
    let mut failures = Vec::new();
    for name in names {
        let g = &golden[name];
        let Some(o) = ours.get(name.as_str()) else {
            failures.push(format!("{name}: not produced"));
            continue;
        };
        if o.len() != g.len() {
            failures.push(format!("{name}: {:?} vs golden {:?}", o.shape(), g.shape()));
            continue;
        }
        let scale = g.data().iter().fold(0f64, |m, v| m.max(v.abs() as f64));
        let (mean, _p99, max) = common::err_stats(o.data(), g.data());
        let rel = max / scale.max(1e-6);
        eprintln!(
            "{name:55} scale {scale:10.3e} max {max:10.3e} mean {mean:10.3e} rel {rel:10.3e}"
        );
        // f32 rounding through up to ~150 layers: relative error of the largest element
        // stays around 1e-5..1e-4 for a faithful port; a wrong op gives O(1).
        if !(rel <= INTERMEDIATE_REL) {
            failures.push(format!("{name}: relative max error {rel:.3e}"));
        }
    }
    assert!(
        failures.is_empty(),
        "intermediates departing from the official ones:\n{}",
        failures.join("\n")
    );
}

const INTERMEDIATE_REL: f64 = 1e-3;
