//! The paper's baselines (RAFT-Stereo and its realtime and RVC checkpoints, IGEV-Stereo,
//! Selective-IGEV) through the binary, as a user runs them (issue 25): an official-layout
//! `.pth` (every key under `module.`, `norm3` sharing its twin's storage) and its
//! `great-infer convert` copy recognised
//! without --model and held to the authors' float64 golden under the acceptance rule, the
//! network's own default iterations, `--valid-iters`, RVC under `--model raft-stereo`,
//! batch, depth / PLY / left-right check, and the memory guard.

mod common;
use common::*;
use great_tensor::testing::{load_golden_f64, testdata};
use std::path::Path;

/// (registry name, key list / golden file stem, iteration count of a golden case).
const CASES: [(&str, &str, usize); 5] = [
    ("raft-stereo", "raft_stereo", 4),
    ("raft-stereo-realtime", "raft_stereo_realtime", 4),
    ("raft-stereo-rvc", "raft_stereo_rvc", 4),
    ("igev-stereo", "igev_stereo", 4),
    ("selective-igev", "selective_igev", 4),
];

fn official_pair() -> (std::path::PathBuf, std::path::PathBuf) {
    (
        testdata("official/baselines/left.png"),
        testdata("official/baselines/right.png"),
    )
}

/// `out` (a PFM of the 128x256 pair) against `disp_it{iters}_f64` of the authors' golden,
/// under the acceptance rule with that case's torch-f32 error.
fn assert_matches_authors(out: &Path, stem: &str, iters: usize) {
    let disp = great_io::read_pfm(out).unwrap();
    assert_eq!(
        disp.shape(),
        [128, 256],
        "{stem}: output has the input size"
    );
    let (_, truth) = load_golden_f64(
        &testdata(&format!("official/baselines/{stem}.safetensors")),
        &format!("disp_it{iters}_f64"),
    );
    let case = format!("{stem}_it{iters}");
    let t = torch_error_in(&testdata("official/baselines/error_stats.json"), &case);
    assert_within_rule(&case, disp.data(), &truth, t);
}

fn run_official(weights: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let (l, r) = official_pair();
    let mut a: Vec<std::ffi::OsString> = vec!["--weights".into(), weights.into()];
    a.extend(extra.iter().map(Into::into));
    a.extend([l.into(), r.into(), "-o".into(), out.into()]);
    run(a)
}

/// Each baseline's official-layout .pth, without --model: the keys say which network (and
/// the note says so), `--valid-iters` (upstream's spelling) sets the iterations, and the
/// disparity is the authors' within the rule. RVC also loads under `--model raft-stereo`
/// with the same bytes.
#[test]
fn official_pth_is_recognised_and_matches_the_authors() {
    let dir = scratch("baselines-pth");
    for (model, stem, iters) in CASES {
        let pth = dir.join(format!("{stem}.pth"));
        std::fs::write(&pth, official_pth(&key_list(stem))).unwrap();
        let out = dir.join(format!("{stem}.pfm"));
        let err = assert_ok(&run_official(
            &pth,
            &out,
            &["--strict", "--valid-iters", &iters.to_string()],
        ));
        assert!(
            err.contains(&format!("the checkpoint's keys are those of {model} (")),
            "{model}:\n{err}"
        );
        assert_matches_authors(&out, stem, iters);
        // `great-infer convert`'s safetensors of the same file: the same bytes.
        let st = dir.join(format!("{stem}.safetensors"));
        assert_ok(&run(["convert".as_ref(), pth.as_os_str(), st.as_os_str()]));
        let out_st = dir.join(format!("{stem}_st.pfm"));
        assert_ok(&run_official(
            &st,
            &out_st,
            &["--iters", &iters.to_string()],
        ));
        assert_eq!(
            std::fs::read(&out).unwrap(),
            std::fs::read(&out_st).unwrap(),
            "{model}: .pth and converted safetensors"
        );
        if model == "raft-stereo-rvc" {
            let again = dir.join("rvc_as_raft_stereo.pfm");
            assert_ok(&run_official(
                &pth,
                &again,
                &["--model", "raft-stereo", "--iters", &iters.to_string()],
            ));
            assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&again).unwrap());
        }
    }
}

/// Without --iters each network runs its upstream evaluation count: 7 for the realtime
/// model (its golden's second case), 32 for the others (byte-identical to --iters 32).
#[test]
fn default_iterations_are_each_networks_own() {
    let dir = scratch("baselines-iters");
    let out = dir.join("rt.pfm");
    assert_ok(&run_official(
        "synth:0".as_ref(),
        &out,
        &["--model", "raft-stereo-realtime"],
    ));
    assert_matches_authors(&out, "raft_stereo_realtime", 7);
    let explicit = dir.join("rt7.pfm");
    assert_ok(&run_official(
        "synth:0".as_ref(),
        &explicit,
        &["--model", "raft-stereo-realtime", "--iters", "7"],
    ));
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(&explicit).unwrap()
    );
    let (l, r) = pair("crop27x61");
    let run_it = |extra: &[&str], out: &Path| {
        let mut a: Vec<std::ffi::OsString> = ["--weights", "synth:0", "--model", "raft-stereo"]
            .iter()
            .map(Into::into)
            .collect();
        a.extend(extra.iter().map(Into::into));
        a.extend([l.clone().into(), r.clone().into(), "-o".into(), out.into()]);
        assert_ok(&run(a));
        std::fs::read(out).unwrap()
    };
    assert_eq!(
        run_it(&[], &dir.join("d.pfm")),
        run_it(&["--iters", "32"], &dir.join("d32.pfm"))
    );
}

/// What works for the GREAT networks works for these: a batch gives the single run's
/// bytes; depth, PLY, the left-right check and its confidence are written; a pair over
/// the memory budget is refused with the network's name before any output is written.
#[test]
fn batch_products_and_memory_guard() {
    for (model, stem, _) in CASES {
        let dir = scratch(&format!("baselines-products-{stem}"));
        let (l, r) = pair("crop64x128");
        let single = dir.join("single.pfm");
        let common_args = ["--weights", "synth:0", "--model", model, "--iters", "1"];
        let mut a: Vec<std::ffi::OsString> = common_args.iter().map(Into::into).collect();
        let calib = dir.join("calib.txt");
        std::fs::write(&calib, "50 60 30 0.2\n").unwrap();
        for (flag, name) in [
            ("--depth", "z.pfm"),
            ("--ply", "c.ply"),
            ("--confidence", "conf.png"),
        ] {
            a.extend([flag.into(), dir.join(name).into()]);
        }
        // --lr-check takes an optional threshold: a flag must follow it, not a path.
        a.extend(["--lr-check".into(), "--calib".into(), calib.clone().into()]);
        a.extend([
            l.clone().into(),
            r.clone().into(),
            "-o".into(),
            single.clone().into(),
        ]);
        assert_ok(&run(a));
        for f in ["single.pfm", "z.pfm", "c.ply", "conf.png"] {
            assert!(dir.join(f).is_file(), "{model}: {f} written");
        }

        let (left_dir, right_dir) = (dir.join("L"), dir.join("R"));
        for (d, src) in [(&left_dir, &l), (&right_dir, &r)] {
            std::fs::create_dir_all(d).unwrap();
            std::fs::copy(src, d.join("a.png")).unwrap();
        }
        let out = dir.join("out");
        let mut b: Vec<std::ffi::OsString> = vec!["batch".into()];
        b.extend(common_args.iter().map(Into::into));
        b.extend([
            left_dir.into(),
            right_dir.into(),
            "-o".into(),
            out.clone().into(),
        ]);
        assert_ok(&run(b));
        // The single run's disparity is the left view's, whatever else it wrote.
        let plain = dir.join("plain.pfm");
        let mut c: Vec<std::ffi::OsString> = common_args.iter().map(Into::into).collect();
        c.extend([
            l.clone().into(),
            r.clone().into(),
            "-o".into(),
            plain.clone().into(),
        ]);
        assert_ok(&run(c));
        assert_eq!(
            std::fs::read(out.join("a.pfm")).unwrap(),
            std::fs::read(&plain).unwrap(),
            "{model}: batch output"
        );

        let refused = dir.join("refused.pfm");
        let mut m: Vec<std::ffi::OsString> = common_args.iter().map(Into::into).collect();
        m.extend(["--max-memory".into(), "1M".into()]);
        m.extend([
            l.clone().into(),
            r.clone().into(),
            "-o".into(),
            refused.clone().into(),
        ]);
        assert_fails(&run(m), &[model, "needs about", "--max-memory"]);
        assert!(!refused.exists(), "{model}: nothing written when refused");
    }
}
