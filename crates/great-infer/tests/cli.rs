//! End-to-end tests of the `great-infer` binary: outputs against the torch goldens under
//! the acceptance rule, every output format, `module.`-prefixed checkpoints, and the
//! errors a user can run into (each must exit nonzero, say what is wrong with which file,
//! never panic, and leave no output or temporary file behind).
//!
//! Every run uses the 64x128 crop of testdata/igev (or smaller images) and one GRU
//! iteration unless a golden needs more, so the whole file runs in seconds.

mod common;
use common::*;
use std::path::Path;
use std::process::Command;

// ---------------------------------------------------------------------------------------
// 1. happy path

#[test]
fn pfm_matches_golden_with_preview_and_timings() {
    let dir = scratch("pfm");
    let out = dir.join("disp.pfm");
    let preview = dir.join("preview.png");
    let o = run_crop64(&out, &["--timings", "--preview", preview.to_str().unwrap()]);
    let err = assert_ok(&o);

    let disp = great_io::read_pfm(&out).unwrap();
    let (shape, truth) = golden("crop64x128", "disp_s0_it1_f64");
    assert_eq!(shape, [64, 128]);
    assert_eq!(disp.shape(), [64, 128], "output has the input size");
    assert_accepted(
        "disp.pfm",
        disp.data(),
        &truth,
        "great_igev_crop64x128_s0_it1",
    );

    let img = image::open(&preview).unwrap();
    assert_eq!((img.width(), img.height()), (128, 64), "preview size");
    assert_eq!(img.color(), image::ColorType::Rgb8);

    for stage in [
        "loaded great-igev",
        "features",
        "matching attention",
        "context attention",
        "cost volume stems",
        "excitive hourglass",
        "context network",
        "GRU iterations",
        "upsampling",
        "total",
        "peak memory",
    ] {
        assert!(err.contains(stage), "--timings lacks {stage:?}:\n{err}");
    }
    // The GRU loop is convolutions: its line reports their multiply-adds and rate, the
    // direct definition's count above the executed one (Winograd does fewer).
    let gru = err
        .lines()
        .find(|l| l.contains("GRU iterations"))
        .unwrap_or_default();
    let gmac: Vec<f64> = gru
        .split_whitespace()
        .zip(gru.split_whitespace().skip(1))
        .filter(|(_, unit)| unit.starts_with("GMAC") || unit.starts_with("direct)"))
        .filter_map(|(v, _)| v.trim_start_matches('(').parse().ok())
        .take(2)
        .collect();
    assert!(
        gmac.len() == 2 && gmac[0] > 0.0 && gmac[1] > gmac[0] && gru.contains("GFLOP/s"),
        "GRU line without its work: {gru:?}"
    );
    let mib = err
        .lines()
        .find(|l| l.contains("peak memory"))
        .and_then(|l| l.split_whitespace().nth(2))
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or_else(|| panic!("no peak memory figure:\n{err}"));
    assert!(mib > 1.0 && mib < 4096.0, "peak memory {mib} MiB");
    assert_eq!(
        entries(&dir),
        ["disp.pfm", "preview.png"],
        "no temporary left"
    );
}

#[test]
fn kitti_png_output() {
    let dir = scratch("kitti");
    let out = dir.join("disp.png");
    assert_ok(&run_crop64(&out, &[]));
    let g = match image::open(&out).unwrap() {
        image::DynamicImage::ImageLuma16(g) => g,
        other => panic!("expected 16-bit grayscale, got {:?}", other.color()),
    };
    assert_eq!(g.dimensions(), (128, 64));
    let (_, truth) = golden("crop64x128", "disp_s0_it1_f64");
    let lim = limits(torch_error("great_igev_crop64x128_s0_it1")).2;
    for (i, (&k, &t)) in g.as_raw().iter().zip(&truth).enumerate() {
        // round(d * 256) of a d within the acceptance rule's max of the truth.
        assert!(
            (k as f64 - t * 256.0).abs() <= 0.5 + 256.0 * lim,
            "pixel {i}: KITTI {k} for a true disparity {t}"
        );
    }
    assert_eq!(entries(&dir), ["disp.png"]);
}

#[test]
fn npy_output() {
    let dir = scratch("npy");
    let out = dir.join("disp.npy");
    assert_ok(&run_crop64(&out, &[]));
    let b = std::fs::read(&out).unwrap();
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00", "npy magic");
    let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
    let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
    assert!(header.contains("'descr': '<f4'"), "{header}");
    assert!(header.contains("'fortran_order': False"), "{header}");
    assert!(header.contains("'shape': (64, 128)"), "{header}");
    let vals: Vec<f32> = b[10 + hl..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(vals.len(), 64 * 128);
    let (_, truth) = golden("crop64x128", "disp_s0_it1_f64");
    assert_accepted("disp.npy", &vals, &truth, "great_igev_crop64x128_s0_it1");
    assert_eq!(entries(&dir), ["disp.npy"]);
}

#[test]
fn exr_output() {
    use exr::prelude::*;
    let dir = scratch("exr");
    let out = dir.join("disp.exr");
    assert_ok(&run_crop64(&out, &[]));
    let img = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(&out)
        .unwrap();
    let layer = &img.layer_data;
    assert_eq!(layer.size, Vec2(128, 64));
    assert_eq!(layer.channel_data.list.len(), 1, "one channel");
    let vals = match &layer.channel_data.list[0].sample_data {
        FlatSamples::F32(v) => v.clone(),
        other => panic!("expected f32 samples, got {other:?}"),
    };
    let (_, truth) = golden("crop64x128", "disp_s0_it1_f64");
    assert_accepted("disp.exr", &vals, &truth, "great_igev_crop64x128_s0_it1");
    assert_eq!(entries(&dir), ["disp.exr"]);
}

// ---------------------------------------------------------------------------------------
// 2. a DataParallel-style checkpoint file

#[test]
fn module_prefixed_checkpoint_seed7_it4() {
    let dir = scratch("module");
    let w = dir.join("W.safetensors");
    let o = run([
        "synth".as_ref(),
        "--prefix".as_ref(),
        "module.".as_ref(),
        "--seed".as_ref(),
        "7".as_ref(),
        "-o".as_ref(),
        w.as_os_str(),
    ]);
    assert_ok(&o);
    let st = std::fs::read(&w).unwrap();
    let hl = u64::from_le_bytes(st[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&st[8..8 + hl]).unwrap();
    assert!(
        header.contains("\"module.cnet.norm1.weight\""),
        "keys carry the prefix"
    );

    let out_dir = subdir(&dir, "out");
    let out = out_dir.join("disp.pfm");
    let (l, r) = pair("crop64x128");
    let o = run([
        "--weights".as_ref(),
        w.as_os_str(),
        "--iters".as_ref(),
        "4".as_ref(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ]);
    let err = assert_ok(&o);
    assert!(!err.contains("warning"), "a complete checkpoint:\n{err}");
    let disp = great_io::read_pfm(&out).unwrap();
    assert_eq!(disp.shape(), [64, 128]);
    let (_, truth) = golden("crop64x128", "disp_s7_it4_f64");
    assert_accepted(
        "module. checkpoint",
        disp.data(),
        &truth,
        "great_igev_crop64x128_s7_it4",
    );
}

// ---------------------------------------------------------------------------------------
// 3. errors: nonzero exit, a clear message, nothing written

/// Runs with `--weights weights --iters 1 left right -o out_dir/disp.pfm` and checks the
/// failure, that `out_dir` stays empty, and returns stderr.
#[track_caller]
fn assert_run_fails(
    weights: &str,
    left: &Path,
    right: &Path,
    out_dir: &Path,
    extra: &[&str],
    words: &[&str],
) -> String {
    let out = out_dir.join("disp.pfm");
    let mut args: Vec<std::ffi::OsString> = vec!["--weights".into(), weights.into()];
    args.extend(["--iters", "1"].iter().map(Into::into));
    args.extend(extra.iter().map(Into::into));
    args.extend([left.into(), right.into(), "-o".into(), out.into()]);
    let err = assert_fails(&run(args), words);
    assert_empty(out_dir);
    err
}

#[test]
fn left_and_right_of_different_sizes() {
    let dir = scratch("sizes");
    let (l, _) = pair("crop64x128");
    let (_, r) = pair("crop27x61");
    let err = assert_run_fails(
        "synth:0",
        &l,
        &r,
        &dir,
        &[],
        &[
            "crop64x128_left.png",
            "crop27x61_right.png",
            "128x64",
            "61x27",
            "size",
        ],
    );
    assert!(err.contains("equal sizes"), "{err}");
}

#[test]
fn missing_left_image() {
    let dir = scratch("missing-left");
    let out = subdir(&dir, "out");
    let (_, r) = pair("crop64x128");
    assert_run_fails(
        "synth:0",
        &dir.join("no_such_left.png"),
        &r,
        &out,
        &[],
        &["no_such_left.png", "no such file"],
    );
}

#[test]
fn text_file_named_png() {
    let dir = scratch("text-png");
    let out = subdir(&dir, "out");
    let fake = dir.join("notes.png");
    std::fs::write(&fake, "these are notes, not pixels\n").unwrap();
    let (l, _) = pair("crop64x128");
    assert_run_fails(
        "synth:0",
        &l,
        &fake,
        &out,
        &[],
        &["notes.png", "not an image"],
    );
}

#[test]
fn directory_given_as_image() {
    let dir = scratch("dir-image");
    let out = subdir(&dir, "out");
    let d = subdir(&dir, "folder.png");
    let (_, r) = pair("crop64x128");
    let err = assert_run_fails("synth:0", &d, &r, &out, &[], &["folder.png", "directory"]);
    // The OS message once, not once per level of the error chain.
    assert_eq!(
        err.to_lowercase().matches("is a directory").count(),
        1,
        "repeated cause:\n{err}"
    );
}

#[test]
fn missing_weights_file() {
    let dir = scratch("missing-weights");
    let w = dir.join("absent.safetensors");
    let (l, r) = pair("crop64x128");
    assert_run_fails(
        w.to_str().unwrap(),
        &l,
        &r,
        &dir,
        &[],
        &["absent.safetensors", "does not exist"],
    );
}

#[test]
fn truncated_weights_file() {
    let dir = scratch("truncated");
    let out = subdir(&dir, "out");
    let whole = dir.join("whole.safetensors");
    assert_ok(&run(["synth".as_ref(), "-o".as_ref(), whole.as_os_str()]));
    let full = std::fs::read(&whole).unwrap();
    std::fs::remove_file(&whole).unwrap();
    let w = dir.join("half.safetensors");
    std::fs::write(&w, &full[..full.len() / 2]).unwrap();
    let (l, r) = pair("crop64x128");
    assert_run_fails(
        w.to_str().unwrap(),
        &l,
        &r,
        &out,
        &[],
        &[
            "half.safetensors",
            "not a valid safetensors file",
            "truncated",
        ],
    );
}

#[test]
fn corrupt_weights_file() {
    let dir = scratch("corrupt");
    let out = subdir(&dir, "out");
    let mut rng = great_tensor::testing::Rng::new(42);
    let bytes: Vec<u8> = (0..65536).map(|_| rng.next_u64() as u8).collect();
    let w = dir.join("noise.safetensors");
    std::fs::write(&w, bytes).unwrap();
    let (l, r) = pair("crop64x128");
    assert_run_fails(
        w.to_str().unwrap(),
        &l,
        &r,
        &out,
        &[],
        &["noise.safetensors", "not a valid safetensors file"],
    );
}

#[test]
fn weights_of_another_model() {
    let dir = scratch("raft");
    let out = subdir(&dir, "out");
    let w = dir.join("raft.safetensors");
    assert_ok(&run([
        "synth".as_ref(),
        "--model".as_ref(),
        "great-raft".as_ref(),
        "-o".as_ref(),
        w.as_os_str(),
    ]));
    let (l, r) = pair("crop64x128");
    // Asking for IGEV explicitly names what the file holds instead (without --model, the
    // RAFT file runs as GREAT-RAFT: crates/great-model/tests/registry.rs).
    assert_run_fails(
        w.to_str().unwrap(),
        &l,
        &r,
        &out,
        &["--model", "great-igev"],
        &["raft.safetensors", "great-raft", "great-igev"],
    );
}

#[test]
fn weights_with_missing_keys_are_listed() {
    let dir = scratch("missing-keys");
    let out = subdir(&dir, "out");
    let keys = igev_key_list();
    // One required tensor from each of three parts of the network.
    let removed: Vec<String> = ["cnet.", "feature.", "update_block."]
        .iter()
        .map(|p| {
            keys.iter()
                .find(|(k, _, _)| k.starts_with(p) && k.ends_with(".weight") && !k.contains("norm"))
                .unwrap_or_else(|| panic!("no {p} weight in the key list"))
                .0
                .clone()
        })
        .collect();
    let kept: Vec<_> = keys
        .into_iter()
        .filter(|(k, _, _)| !removed.contains(k))
        .collect();
    let w = dir.join("partial.safetensors");
    great_weights::write_synth_file(&kept, 0, "", &w).unwrap();
    let (l, r) = pair("crop64x128");
    let mut words = vec!["partial.safetensors", "missing"];
    words.extend(removed.iter().map(String::as_str));
    assert_run_fails(w.to_str().unwrap(), &l, &r, &out, &[], &words);
}

#[test]
fn unknown_output_extension() {
    let dir = scratch("jpg");
    let (l, r) = pair("crop64x128");
    let o = run([
        "--weights".as_ref(),
        "synth:0".as_ref(),
        "--iters".as_ref(),
        "1".as_ref(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        dir.join("disp.jpg").as_os_str(),
    ]);
    assert_fails(&o, &["disp.jpg", "unsupported output extension", ".pfm"]);
    assert_empty(&dir);
}

#[test]
fn images_too_small_for_the_network() {
    let dir = scratch("small");
    let out = subdir(&dir, "out");
    let (l, r) = (dir.join("tiny_l.png"), dir.join("tiny_r.png"));
    write_png(&l, 12, 12);
    write_png(&r, 12, 12);
    assert_run_fails(
        "synth:0",
        &l,
        &r,
        &out,
        &[],
        &["tiny_l.png", "12x12", "too small", "16x16"],
    );
}

#[test]
fn zero_iterations() {
    let dir = scratch("iters0");
    let (l, r) = pair("crop64x128");
    let out = dir.join("disp.pfm");
    let o = run([
        "--weights".as_ref(),
        "synth:0".as_ref(),
        "--iters".as_ref(),
        "0".as_ref(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ]);
    assert_fails(&o, &["--iters", "at least 1"]);
    assert_empty(&dir);
}

#[test]
fn max_disp_not_a_multiple_of_32() {
    let dir = scratch("maxdisp");
    let (l, r) = pair("crop64x128");
    assert_run_fails(
        "synth:0",
        &l,
        &r,
        &dir,
        &["--max-disp", "100"],
        &["--max-disp", "multiple of 32", "100"],
    );
}

/// A preview into a missing folder fails the run before any work (the folder is named),
/// and no disparity is written.
#[test]
fn unwritable_preview_leaves_nothing() {
    let dir = scratch("preview-fail");
    let out = dir.join("disp.pfm");
    let preview = dir.join("no_such_folder").join("p.png");
    let o = run_crop64(&out, &["--preview", preview.to_str().unwrap()]);
    let err = assert_fails(&o, &["--preview", "no_such_folder", "does not exist"]);
    assert!(
        !err.contains("loaded"),
        "failed after loading the weights:\n{err}"
    );
    assert_eq!(
        err.matches("does not exist").count(),
        1,
        "repeated cause:\n{err}"
    );
    assert_empty(&dir);
}

// ---------------------------------------------------------------------------------------
// 4. unused keys: a warning, an error under --strict

#[test]
fn strict_fails_on_an_unused_key_and_plain_run_warns() {
    let dir = scratch("strict");
    let mut keys = igev_key_list();
    keys.push(("extra_head.weight".into(), vec![4, 3], "float32".into()));
    let w = dir.join("extra.safetensors");
    great_weights::write_synth_file(&keys, 0, "", &w).unwrap();
    let (l, r) = pair("crop64x128");

    let strict_out = subdir(&dir, "strict");
    assert_run_fails(
        w.to_str().unwrap(),
        &l,
        &r,
        &strict_out,
        &["--strict"],
        &["extra.safetensors", "extra_head.weight", "unused"],
    );

    let out_dir = subdir(&dir, "plain");
    let out = out_dir.join("disp.pfm");
    let o = run([
        "--weights".as_ref(),
        w.as_os_str(),
        "--iters".as_ref(),
        "1".as_ref(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ]);
    let err = assert_ok(&o);
    assert!(
        err.contains("warning") && err.contains("extra_head.weight"),
        "no warning about the unused key:\n{err}"
    );
    let disp = great_io::read_pfm(&out).unwrap();
    let (_, truth) = golden("crop64x128", "disp_s0_it1_f64");
    assert_accepted(
        "with an unused key",
        disp.data(),
        &truth,
        "great_igev_crop64x128_s0_it1",
    );
}

// ---------------------------------------------------------------------------------------
// 5. batch: one bad pair is reported and skipped

/// Three pairs a, b, c; `break_b` spoils b's right image. The two good ones are written,
/// b is named on stderr and written nowhere, and the run fails with "2 of 3".
fn batch_with_one_bad_pair(name: &str, break_b: impl FnOnce(&Path)) {
    let dir = scratch(name);
    let (ld, rd) = (subdir(&dir, "left"), subdir(&dir, "right"));
    let out = dir.join("out");
    let (l, r) = pair("crop64x128");
    for n in ["a.png", "b.png", "c.png"] {
        std::fs::copy(&l, ld.join(n)).unwrap();
        std::fs::copy(&r, rd.join(n)).unwrap();
    }
    break_b(&rd.join("b.png"));
    let o = run([
        "batch".as_ref(),
        "--weights".as_ref(),
        "synth:0".as_ref(),
        "--iters".as_ref(),
        "1".as_ref(),
        ld.as_os_str(),
        rd.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ]);
    let err = assert_fails(&o, &["b.png", "2 of 3"]);
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert!(
        errors
            .iter()
            .all(|l| !l.contains("a.png") && !l.contains("c.png")),
        "only b is reported:\n{err}"
    );
    assert_eq!(entries(&out), ["a.pfm", "c.pfm"], "b written nowhere");
    let (_, truth) = golden("crop64x128", "disp_s0_it1_f64");
    for n in ["a.pfm", "c.pfm"] {
        let disp = great_io::read_pfm(out.join(n)).unwrap();
        assert_eq!(disp.shape(), [64, 128]);
        assert_accepted(n, disp.data(), &truth, "great_igev_crop64x128_s0_it1");
    }
}

/// A left image without a right namesake is not a pair: the others are written, the name is
/// listed in the summary, and the exit code says that not everything ran.
#[test]
fn batch_with_a_missing_right_image() {
    let dir = scratch("batch-missing");
    let (ld, rd) = (subdir(&dir, "left"), subdir(&dir, "right"));
    let out = dir.join("out");
    let (l, r) = pair("crop27x61");
    for n in ["a.png", "b.png", "c.png"] {
        std::fs::copy(&l, ld.join(n)).unwrap();
        std::fs::copy(&r, rd.join(n)).unwrap();
    }
    std::fs::remove_file(rd.join("b.png")).unwrap();
    std::fs::copy(&r, rd.join("d.png")).unwrap();
    let o = run([
        "batch".as_ref(),
        "--weights".as_ref(),
        "synth:0".as_ref(),
        "--iters".as_ref(),
        "1".as_ref(),
        ld.as_os_str(),
        rd.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ]);
    let err = assert_fails(
        &o,
        &["2 of 2 pairs written", "b.png", "d.png", "no partner"],
    );
    let not_run = err.lines().filter(|l| l.contains("no namesake"));
    assert!(
        not_run
            .into_iter()
            .all(|l| !l.contains("a.png") && !l.contains("c.png")),
        "{err}"
    );
    assert_eq!(entries(&out), ["a.pfm", "c.pfm"]);
}

#[test]
fn batch_with_a_pair_of_different_sizes() {
    batch_with_one_bad_pair("batch-sizes", |b| {
        std::fs::copy(pair("crop27x61").1, b).unwrap();
    });
}

/// `synth --keys` fills any key list, with a prefix, bit-identically to synth-v1.
#[test]
fn synth_for_a_custom_key_list() {
    let dir = scratch("synth_keys");
    let list = dir.join("keys.txt");
    std::fs::write(&list, "a.conv.weight\t[4, 3, 3, 3]\tfloat32\nb.bn.running_var\t[4]\tfloat32\nb.bn.num_batches_tracked\t[]\tint64\n").unwrap();
    let out = dir.join("w.safetensors");
    assert_ok(&run([
        "synth".as_ref(),
        "--keys".as_ref(),
        list.as_os_str(),
        "--seed".as_ref(),
        "5".as_ref(),
        "--prefix".as_ref(),
        "module.".as_ref(),
        "-o".as_ref(),
        out.as_os_str(),
    ]));
    let w = great_weights::Weights::from_file(&out).unwrap();
    assert!(w.prefix_stripped());
    let t = w.get("a.conv.weight", &[4, 3, 3, 3]).unwrap();
    let expect = great_weights::synth::synth_tensor("a.conv.weight", &[4, 3, 3, 3], 5);
    assert!(t
        .data()
        .iter()
        .zip(&expect)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    let v = w.get("b.bn.running_var", &[4]).unwrap();
    assert!(v.data().iter().all(|x| (0.5..=1.5).contains(x)));
    // A malformed key list is an error naming the file.
    std::fs::write(&list, "no tabs here\n").unwrap();
    let o = run([
        "synth".as_ref(),
        "--keys".as_ref(),
        list.as_os_str(),
        "-o".as_ref(),
        dir.join("bad.safetensors").as_os_str(),
    ]);
    assert_fails(&o, &["keys.txt"]);
    assert!(!dir.join("bad.safetensors").exists());
}

/// Every kernel splits work over independent output blocks, so the disparity is the same
/// bits for any thread count.
#[test]
fn output_does_not_depend_on_the_thread_count() {
    let dir = scratch("threads");
    let (l, r) = pair("crop27x61");
    let mut outs = Vec::new();
    for t in ["1", "3"] {
        let out = dir.join(format!("t{t}.pfm"));
        assert_ok(&run([
            "--threads".as_ref(),
            t.as_ref(),
            "--weights".as_ref(),
            "synth:0".as_ref(),
            "--iters".as_ref(),
            "2".as_ref(),
            l.as_os_str(),
            r.as_os_str(),
            "-o".as_ref(),
            out.as_os_str(),
        ]));
        outs.push(std::fs::read(&out).unwrap());
    }
    assert_eq!(outs[0], outs[1], "1 and 3 threads differ");
}

/// `--precision bf16`: refused before any work (no output file) where the kernels cannot
/// run it (always checked, with the kernels capped at AVX2); where the CPU has
/// AVX512_BF16, a run that writes a finite disparity of the input's size, not f32's bits,
/// and says so under --timings.
#[test]
fn bf16_precision_is_refused_without_the_isa_and_runs_with_it() {
    let dir = scratch("bf16");
    let out = dir.join("disp.pfm");
    let (l, r) = pair("crop64x128");
    let o = Command::new(BIN)
        .env("GREAT_KERNELS_ISA", "avx2")
        .args([
            "--weights",
            "synth:0",
            "--iters",
            "1",
            "--precision",
            "bf16",
        ])
        .args([&l, &r])
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert_fails(&o, &["--precision bf16", "AVX512_BF16"]);
    assert!(!out.exists(), "a refused run wrote {}", out.display());

    let has_bf16 = std::is_x86_feature_detected!("avx512f")
        && std::is_x86_feature_detected!("avx512bw")
        && std::is_x86_feature_detected!("avx512bf16");
    if !has_bf16 {
        eprintln!("no AVX512_BF16 on this CPU: the bf16 run is not checked here");
        return;
    }
    let f32_out = dir.join("f32.pfm");
    assert_ok(&run_crop64(&f32_out, &[]));
    let err = assert_ok(&run_crop64(&out, &["--precision", "bf16", "--timings"]));
    assert!(
        err.contains("bf16 products"),
        "--timings does not say bf16:\n{err}"
    );
    let (a, b) = (
        great_io::read_pfm(&out).unwrap(),
        great_io::read_pfm(&f32_out).unwrap(),
    );
    assert_eq!(a.shape(), b.shape());
    assert!(a.data().iter().all(|v| v.is_finite()));
    // Accuracy is tests/bf16.rs' (great-model, against float64 under the rule): here, that
    // the flag reached the kernels (not f32's bits) and the output is whole.
    assert!(
        a.data()
            .iter()
            .zip(b.data())
            .any(|(x, y)| x.to_bits() != y.to_bits()),
        "--precision bf16 gave f32's bits"
    );
}
