//! `--weights X.pth` end to end and `great-infer convert`, on checkpoints in the official
//! layout: every key of a model's official list under `module.`, synth-v1 values (seed 0),
//! `norm3` and `downsample.1` on one storage, written in torch.save's zip format by the small
//! pickle writer below (the reader itself is tested against torch-made files in
//! crates/great-weights/tests/pth.rs; no torch here).

mod common;

use common::*;
use std::path::{Path, PathBuf};

fn run_pair(weights: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let (l, r) = pair("crop27x61");
    let mut args: Vec<std::ffi::OsString> = vec![
        "--weights".into(),
        weights.into(),
        "--iters".into(),
        "1".into(),
    ];
    args.extend(extra.iter().map(Into::into));
    args.extend([l.into(), r.into(), "-o".into(), out.into()]);
    run(args)
}

fn convert(input: &Path, output: &Path, extra: &[&str]) -> std::process::Output {
    let mut args: Vec<std::ffi::OsString> = vec!["convert".into(), input.into(), output.into()];
    args.extend(extra.iter().map(Into::into));
    run(args)
}

/// For each model: the .pth run, the run on `great-infer convert`'s safetensors of it, and
/// (GREAT-IGEV) the `synth:0` run give the same bytes; a model this build does not run fails
/// the same way from both files.
#[test]
fn pth_and_converted_safetensors_give_identical_output() {
    let dir = scratch("pth_e2e");
    for model in ["great_igev", "great_raft", "great_selective"] {
        let pth = dir.join(format!("{model}.pth"));
        std::fs::write(&pth, official_pth(&key_list(model))).unwrap();
        let st = dir.join(format!("{model}.safetensors"));
        let err = assert_ok(&convert(&pth, &st, &[]));
        assert!(err.contains("wrote"), "{err}");

        let out_pth = dir.join(format!("{model}_pth.pfm"));
        let out_st = dir.join(format!("{model}_st.pfm"));
        let a = run_pair(&pth, &out_pth, &["--strict"]);
        let b = run_pair(&st, &out_st, &["--strict"]);
        if b.status.success() {
            let ea = assert_ok(&a);
            assert!(!ea.contains("warning"), "{model}: {ea}");
            let (x, y) = (
                std::fs::read(&out_pth).unwrap(),
                std::fs::read(&out_st).unwrap(),
            );
            assert_eq!(x, y, "{model}: .pth and converted safetensors differ");
            eprintln!("{model}: .pth == safetensors, {} bytes", x.len());
        } else {
            let msg = stderr(&b).replace(st.to_str().unwrap(), "W");
            let err = assert_fails(&a, &[]).replace(pth.to_str().unwrap(), "W");
            assert_eq!(err, msg, "{model}: the two files fail differently");
            assert!(
                err.contains(&model.replace('_', "-")),
                "{model}: not detected: {err}"
            );
            eprintln!("{model}: not run by this build, same error from both files");
        }
        if model == "great_igev" {
            // norm3 shares downsample.1's values in the file; the model reads downsample.1,
            // so the synth:0 weights (whose twins differ) give the same disparity.
            let out_synth = dir.join("synth.pfm");
            let (l, r) = pair("crop27x61");
            assert_ok(&run([
                "--weights".as_ref(),
                "synth:0".as_ref(),
                "--iters".as_ref(),
                "1".as_ref(),
                l.as_os_str(),
                r.as_os_str(),
                "-o".as_ref(),
                out_synth.as_os_str(),
            ]));
            assert_eq!(
                std::fs::read(&out_pth).unwrap(),
                std::fs::read(&out_synth).unwrap(),
                ".pth and synth:0 differ"
            );
        }
        // keep the scratch folder small: the files are tens of MB
        for f in [&pth, &st] {
            let _ = std::fs::remove_file(f);
        }
    }
}

#[test]
fn batch_reads_a_pth() {
    let dir = scratch("pth_batch");
    let pth = dir.join("w.pth");
    std::fs::write(&pth, official_pth(&key_list("great_igev"))).unwrap();
    let (l, r) = pair("crop27x61");
    let ld = subdir(&dir, "left");
    let rd = subdir(&dir, "right");
    std::fs::copy(&l, ld.join("a.png")).unwrap();
    std::fs::copy(&r, rd.join("a.png")).unwrap();
    let out = dir.join("out");
    assert_ok(&run([
        "batch".as_ref(),
        "--weights".as_ref(),
        pth.as_os_str(),
        "--iters".as_ref(),
        "1".as_ref(),
        ld.as_os_str(),
        rd.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ]));
    let single = dir.join("single.pfm");
    assert_ok(&run_pair(&pth, &single, &[]));
    assert_eq!(
        std::fs::read(out.join("a.pfm")).unwrap(),
        std::fs::read(&single).unwrap()
    );
}

fn pth_fixture(name: &str) -> PathBuf {
    great_tensor::testing::testdata(&format!("pth/{name}"))
}

#[test]
fn refused_checkpoints_fail_cleanly_and_write_nothing() {
    let dir = scratch("pth_refused");
    let out_dir = subdir(&dir, "out");
    for (name, words) in [
        ("os_system.pth", &["posix.system", "refused", "no code"][..]),
        (
            "whole_module.pth",
            &["torch.nn.modules.linear.Linear", "state_dict()"],
        ),
        ("legacy.pth", &["legacy", "torch >= 1.6"]),
        ("truncated.pth", &["truncated.pth", "not a readable zip"]),
        ("missing_storage.pth", &["a.bias", "not in the archive"]),
        ("short_storage.pth", &["20 bytes", "24 bytes"]),
    ] {
        let p = pth_fixture(name);
        let out = out_dir.join("disp.pfm");
        assert_fails(&run_pair(&p, &out, &[]), words);
        assert_fails(&convert(&p, &out_dir.join("w.safetensors"), &[]), words);
        assert_empty(&out_dir);
    }
    assert!(!Path::new("/tmp/great_pth_pwned").exists());
}

#[test]
fn convert_writes_what_the_python_exporter_writes() {
    let dir = scratch("pth_convert");
    let st = dir.join("w.safetensors");
    let err = assert_ok(&convert(
        &pth_fixture("wrap_model.pth"),
        &st,
        &["--strip-module"],
    ));
    assert!(err.contains("checkpoint['model']"), "{err}");
    assert!(err.contains("`module.` prefix removed"), "{err}");
    let bytes = std::fs::read(&st).unwrap();
    let f = great_weights::WeightFile::from_bytes(&bytes, "w").unwrap();
    let keys: Vec<&str> = f.tensors.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(keys, ["layer1.0.conv1.bias", "layer1.0.conv1.weight"]);
    // the source checkpoint is an input: convert refuses to overwrite it
    let src = dir.join("in.pth");
    std::fs::copy(pth_fixture("dtypes.pth"), &src).unwrap();
    let before = std::fs::read(&src).unwrap();
    assert_fails(&convert(&src, &src, &[]), &["refusing to write"]);
    assert_eq!(std::fs::read(&src).unwrap(), before);
    // dtypes are kept: float16 stays float16
    let st2 = dir.join("d.safetensors");
    let err = assert_ok(&convert(&src, &st2, &[]));
    assert!(err.contains("float16") && err.contains("bfloat16"), "{err}");
}
