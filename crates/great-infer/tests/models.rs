//! GREAT-RAFT and GREAT-Selective through the binary, as a user runs them: `--model` with
//! synth weights, a checkpoint file whose keys name the network, every output format, and
//! `batch`. The disparities are held to the acceptance rule against the float64 goldens of
//! testdata/raft and testdata/selective (tools/gen_model_goldens.py).

mod common;
use common::*;
use great_tensor::testing::{load_golden_f64, testdata};
use std::path::Path;

/// (model, testdata folder) of the two networks besides GREAT-IGEV.
const MODELS: [(&str, &str); 2] = [("great-raft", "raft"), ("great-selective", "selective")];

fn model_pair(dir: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    (
        testdata(&format!("{dir}/crop64x128_left.png")),
        testdata(&format!("{dir}/crop64x128_right.png")),
    )
}

/// Checks `out` (a PFM) against `disp_s7_it1_f64` of crop64x128 under the acceptance rule
/// with that case's torch-f32 error.
fn assert_matches_golden(out: &Path, model: &str, dir: &str) {
    let disp = great_io::read_pfm(out).unwrap();
    assert_eq!(
        disp.shape(),
        [64, 128],
        "{model}: output has the input size"
    );
    let (_, truth) = load_golden_f64(
        &testdata(&format!("{dir}/crop64x128.safetensors")),
        "disp_s7_it1_f64",
    );
    let case = format!("{}_crop64x128_s7_it1", model.replace('-', "_"));
    let t = torch_error_in(&testdata(&format!("{dir}/error_stats.json")), &case);
    assert_within_rule(model, disp.data(), &truth, t);
}

#[test]
fn model_flag_with_synth_weights_matches_the_golden() {
    for (model, dir) in MODELS {
        let scratch = scratch(&format!("model-{dir}"));
        let out = scratch.join("disp.pfm");
        let (l, r) = model_pair(dir);
        let err = assert_ok(&run([
            "--model".as_ref(),
            model.as_ref(),
            "--weights".as_ref(),
            "synth:7".as_ref(),
            "--iters".as_ref(),
            "1".as_ref(),
            "--timings".as_ref(),
            l.as_os_str(),
            r.as_os_str(),
            "-o".as_ref(),
            out.as_os_str(),
        ]));
        assert!(err.contains(&format!("loaded {model}")), "{model}:\n{err}");
        assert_matches_golden(&out, model, dir);
        assert_eq!(
            entries(&scratch),
            ["disp.pfm"],
            "{model}: no temporary left"
        );
    }
}

#[test]
fn checkpoint_file_is_detected_and_every_format_is_written() {
    for (model, dir) in MODELS {
        let scratch = scratch(&format!("detect-{dir}"));
        let w = scratch.join("w.safetensors");
        assert_ok(&run([
            "synth".as_ref(),
            "--model".as_ref(),
            model.as_ref(),
            "--seed".as_ref(),
            "7".as_ref(),
            "-o".as_ref(),
            w.as_os_str(),
        ]));
        let (l, r) = model_pair(dir);
        // No --model: the keys say which network this is.
        let outs = ["d.pfm", "d.png", "d.npy", "d.exr"].map(|n| scratch.join(n));
        for out in &outs {
            let err = assert_ok(&run([
                "--weights".as_ref(),
                w.as_os_str(),
                "--iters".as_ref(),
                "1".as_ref(),
                "--timings".as_ref(),
                l.as_os_str(),
                r.as_os_str(),
                "-o".as_ref(),
                out.as_os_str(),
            ]));
            assert!(err.contains(&format!("loaded {model}")), "{model}:\n{err}");
            assert!(out.exists(), "{model}: {} written", out.display());
        }
        assert_matches_golden(&outs[0], model, dir);
        assert_eq!(
            entries(&scratch),
            ["d.exr", "d.npy", "d.pfm", "d.png", "w.safetensors"]
        );
    }
}

#[test]
fn batch_runs_each_model() {
    for (model, dir) in MODELS {
        let scratch = scratch(&format!("batch-{dir}"));
        let (left, right, out) = (
            subdir(&scratch, "L"),
            subdir(&scratch, "R"),
            scratch.join("out"),
        );
        let (l, r) = model_pair(dir);
        std::fs::copy(&l, left.join("a.png")).unwrap();
        std::fs::copy(&r, right.join("a.png")).unwrap();
        assert_ok(&run([
            "batch".as_ref(),
            "--model".as_ref(),
            model.as_ref(),
            "--weights".as_ref(),
            "synth:7".as_ref(),
            "--iters".as_ref(),
            "1".as_ref(),
            left.as_os_str(),
            right.as_os_str(),
            "-o".as_ref(),
            out.as_os_str(),
        ]));
        assert_eq!(entries(&out), ["a.pfm"], "{model}");
        assert_matches_golden(&out.join("a.pfm"), model, dir);
    }
}
