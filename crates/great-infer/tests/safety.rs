//! A user's files are never lost, and everything that can be checked is checked before the
//! compute: outputs that are inputs (also through symlinks, `..` and hard links), the same
//! output twice, clashing batch outputs, failed runs that must leave earlier files as they
//! were, interruptions while outputs are being written, non-finite weights, missing output
//! folders, typo-sized numbers, memory, and the messages of bad files and bad commands.
//!
//! Runs use the 27x61 crop (padded to 32x64) and one iteration, so each takes about a second.

mod common;
use common::*;
use std::path::{Path, PathBuf};

fn small_pair() -> (PathBuf, PathBuf) {
    pair("crop27x61")
}

/// `synth:0 --iters 1 LEFT RIGHT -o OUT` plus `extra`.
fn run_small(left: &Path, right: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args: Vec<std::ffi::OsString> = vec!["--weights".into(), "synth:0".into()];
    if !extra.contains(&"--iters") {
        args.extend(["--iters".into(), "1".into()]);
    }
    args.extend(extra.iter().map(Into::into));
    args.extend([left.into(), right.into(), "-o".into(), out.into()]);
    run(args)
}

fn batch_args(
    l: &Path,
    r: &Path,
    out: &Path,
    weights: &str,
    extra: &[&str],
) -> Vec<std::ffi::OsString> {
    let mut args: Vec<std::ffi::OsString> = ["batch", "--weights", weights, "--iters", "1"]
        .iter()
        .map(Into::into)
        .collect();
    args.extend(extra.iter().map(Into::into));
    args.extend([l.into(), r.into(), "-o".into(), out.into()]);
    args
}

/// Copies the small pair into `dir` as left.png / right.png and returns their paths.
fn own_pair(dir: &Path) -> (PathBuf, PathBuf) {
    let (l, r) = small_pair();
    let (dl, dr) = (dir.join("left.png"), dir.join("right.png"));
    std::fs::copy(l, &dl).unwrap();
    std::fs::copy(r, &dr).unwrap();
    (dl, dr)
}

/// Every file under `dir` with its bytes, to prove a failed run changed nothing.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let m = std::fs::symlink_metadata(&p).unwrap();
            if m.is_dir() {
                stack.push(p);
            } else if m.file_type().is_symlink() {
                v.push((
                    p.clone(),
                    std::fs::read_link(&p)
                        .unwrap()
                        .into_os_string()
                        .into_encoded_bytes(),
                ));
            } else {
                v.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    v.sort();
    v
}

#[track_caller]
fn assert_unchanged(before: &[(PathBuf, Vec<u8>)], dir: &Path) {
    let after = snapshot(dir);
    let names = |s: &[(PathBuf, Vec<u8>)]| s.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
    assert_eq!(names(before), names(&after), "files appeared or vanished");
    for ((p, a), (_, b)) in before.iter().zip(&after) {
        assert!(a == b, "{} changed", p.display());
    }
}

// ---------------------------------------------------------------------------------------
// 1. an output that is an input

#[test]
fn output_onto_the_left_image_is_refused() {
    let dir = scratch("out-is-left");
    let (l, r) = own_pair(&dir);
    std::fs::create_dir(dir.join("sub")).unwrap();
    std::os::unix::fs::symlink(&l, dir.join("link.png")).unwrap();
    std::fs::hard_link(&r, dir.join("hard.png")).unwrap();
    let before = snapshot(&dir);
    let cases: Vec<(PathBuf, &str)> = vec![
        (l.clone(), "left image"),
        (r.clone(), "right image"),
        (dir.join("sub/../left.png"), "left image"),
        (dir.join("link.png"), "left image"),
        (dir.join("hard.png"), "right image"),
    ];
    for (out, role) in cases {
        let err = assert_fails(&run_small(&l, &r, &out, &[]), &["refusing", role]);
        assert!(
            !err.contains("note: synth"),
            "checked after loading weights:\n{err}"
        );
        assert_unchanged(&before, &dir);
        // The preview is held to the same rule.
        let o = run_small(
            &l,
            &r,
            &dir.join("new.pfm"),
            &["--preview", out.to_str().unwrap()],
        );
        assert_fails(&o, &["refusing", "--preview", role]);
        assert_unchanged(&before, &dir);
    }
}

#[test]
fn output_onto_the_weights_file_is_refused() {
    let dir = scratch("out-is-weights");
    let (l, r) = own_pair(&dir);
    // A weights file whose name has an output extension, as a slip of the shell might give.
    let wpfm = dir.join("w.pfm");
    assert_ok(&run(["synth", "-o", wpfm.to_str().unwrap()]));
    let before = snapshot(&dir);
    let o = run([
        "--weights".as_ref(),
        wpfm.as_os_str(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        wpfm.as_os_str(),
    ]);
    assert_fails(&o, &["refusing", "weights file"]);
    assert_unchanged(&before, &dir);
}

#[test]
fn batch_into_the_left_folder_is_refused_up_front() {
    let dir = scratch("batch-into-left");
    let (ld, rd) = (subdir(&dir, "L"), subdir(&dir, "R"));
    let (l, r) = small_pair();
    for n in ["a.png", "b.png"] {
        std::fs::copy(&l, ld.join(n)).unwrap();
        std::fs::copy(&r, rd.join(n)).unwrap();
    }
    let before = snapshot(&dir);
    let o = run(batch_args(&ld, &rd, &ld, "synth:0", &["--format", "png"]));
    let err = assert_fails(&o, &["refusing", "left image", "a.png"]);
    assert!(!err.contains("note: synth"), "{err}");
    assert_unchanged(&before, &dir);
    // Into the right folder, spelt with `..`.
    let o = run(batch_args(
        &ld,
        &rd,
        &ld.join("../R"),
        "synth:0",
        &["--format", "png"],
    ));
    assert_fails(&o, &["refusing", "right image"]);
    assert_unchanged(&before, &dir);
}

// ---------------------------------------------------------------------------------------
// 2. a failed run leaves earlier files as they were

#[test]
fn a_failed_run_keeps_the_earlier_output() {
    let dir = scratch("keep-old");
    let (l, r) = small_pair();
    let out = dir.join("o.pfm");
    std::fs::write(&out, b"old\n").unwrap();
    let before = snapshot(&dir);
    // The preview folder is missing: refused before any work.
    let o = run_small(
        &l,
        &r,
        &out,
        &["--preview", dir.join("nodir/p.png").to_str().unwrap()],
    );
    assert_fails(&o, &["nodir", "does not exist"]);
    assert_unchanged(&before, &dir);
    // A failure in the middle (images of different sizes) also leaves it.
    let o = run_small(&l, &pair("crop64x128").1, &out, &[]);
    assert_fails(&o, &["equal sizes"]);
    assert_unchanged(&before, &dir);
    // A successful run replaces it, as asked.
    assert_ok(&run_small(&l, &r, &out, &[]));
    assert_ne!(std::fs::read(&out).unwrap(), b"old\n");
    assert_eq!(entries(&dir), ["o.pfm"]);
}

// ---------------------------------------------------------------------------------------
// 3. the same file twice

#[test]
fn output_and_preview_of_one_path_are_refused() {
    let dir = scratch("same-twice");
    let (l, r) = small_pair();
    let out = dir.join("o.png");
    std::fs::create_dir(dir.join("sub")).unwrap();
    for preview in [out.clone(), dir.join("sub/../o.png")] {
        let o = run_small(&l, &r, &out, &["--preview", preview.to_str().unwrap()]);
        assert_fails(&o, &["same file", "o.png"]);
    }
    assert_eq!(entries(&dir), ["sub"]);
}

// ---------------------------------------------------------------------------------------
// 4. two batch pairs, one output name

#[test]
fn batch_pairs_that_share_an_output_name_are_listed_up_front() {
    let dir = scratch("batch-clash");
    let (ld, rd) = (subdir(&dir, "L"), subdir(&dir, "R"));
    let (l, r) = small_pair();
    for n in ["a.png", "a.ppm", "b.png", "c.png", "c.tif"] {
        let (il, ir) = (
            great_io::read_image(&l).unwrap(),
            great_io::read_image(&r).unwrap(),
        );
        save_tensor_image(&il, &ld.join(n));
        save_tensor_image(&ir, &rd.join(n));
    }
    let out = dir.join("out");
    let o = run(batch_args(&ld, &rd, &out, "synth:0", &[]));
    let err = assert_fails(
        &o,
        &[
            "2 output file(s)",
            "a.pfm",
            "a.png, a.ppm",
            "c.pfm",
            "c.png, c.tif",
        ],
    );
    assert!(!err.contains("note: synth"), "{err}");
    assert!(!out.exists(), "no output folder for a refused batch");
}

/// Saves a `[1, 3, H, W]` 0..255 tensor as an 8-bit image in the format of `path`.
fn save_tensor_image(t: &great_tensor::Tensor, path: &Path) {
    let s = t.shape();
    let (h, w) = (s[2], s[3]);
    let d = t.data();
    let img = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let at = |c: usize| d[(c * h + y as usize) * w + x as usize] as u8;
        image::Rgb([at(0), at(1), at(2)])
    });
    img.save(path).unwrap();
}

// ---------------------------------------------------------------------------------------
// 5. interrupted while writing

/// The binary holds its staged temporaries (test hook) and gets SIGINT / SIGTERM there: it
/// dies of that signal, removes every temporary, and the earlier output is untouched.
#[test]
fn an_interrupt_while_writing_leaves_no_temporary() {
    for (sig, name) in [(2, "INT"), (15, "TERM")] {
        let dir = scratch(&format!("interrupt-{name}"));
        let (l, r) = small_pair();
        let out = dir.join("o.pfm");
        std::fs::write(&out, b"old\n").unwrap();
        let preview = dir.join("p.png");
        let mut child = std::process::Command::new(BIN)
            .args(["--weights", "synth:0", "--iters", "1", "--preview"])
            .arg(&preview)
            .arg(&l)
            .arg(&r)
            .arg("-o")
            .arg(&out)
            .env("GREAT_INFER_TEST_PAUSE_BEFORE_COMMIT_MS", "30000")
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Wait until both temporaries exist.
        let t0 = std::time::Instant::now();
        while entries(&dir).iter().filter(|n| n.starts_with('.')).count() < 2 {
            assert!(
                t0.elapsed().as_secs() < 120,
                "no temporaries appeared: {:?}",
                entries(&dir)
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let kill = std::process::Command::new("kill")
            .args([format!("-{sig}"), child.id().to_string()])
            .status()
            .unwrap();
        assert!(kill.success());
        let status = child.wait().unwrap();
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(status.signal(), Some(sig), "SIG{name}: {status:?}");
        assert_eq!(entries(&dir), ["o.pfm"], "SIG{name} left files behind");
        assert_eq!(std::fs::read(&out).unwrap(), b"old\n");
    }
}

// ---------------------------------------------------------------------------------------
// 6. non-finite weights

#[test]
fn nan_or_inf_in_a_weight_is_refused_by_key() {
    let dir = scratch("nan-weights");
    let (l, r) = small_pair();
    let keys = igev_key_list();
    for (bad, word) in [(f32::NAN, "NaN"), (f32::INFINITY, "inf")] {
        let mut tensors = Vec::new();
        let mut ints = Vec::new();
        for (k, shape, _) in &keys {
            if great_weights::synth::is_num_batches_tracked(k) {
                ints.push((k.clone(), shape.clone()));
                continue;
            }
            let mut v = great_weights::synth::synth_tensor(k, shape, 0);
            if k == "cnet.conv1.weight" {
                v[5] = bad;
            }
            tensors.push((k.clone(), great_tensor::Tensor::new(shape, v).unwrap()));
        }
        let w = dir.join("bad.safetensors");
        great_weights::write_safetensors(&w, &tensors, &ints).unwrap();
        let out = subdir(&dir, "out");
        let o = run([
            "--weights".as_ref(),
            w.as_os_str(),
            l.as_os_str(),
            r.as_os_str(),
            "-o".as_ref(),
            out.join("o.pfm").as_os_str(),
        ]);
        assert_fails(
            &o,
            &["cnet.conv1.weight", "non-finite", word, "bad.safetensors"],
        );
        assert_empty(&out);
    }
}

// ---------------------------------------------------------------------------------------
// 7. folders checked first

/// With weights that do not even exist, the error is about the output folder: it was
/// checked first.
#[test]
fn a_missing_output_folder_is_found_before_the_weights_are_read() {
    let dir = scratch("missing-out-dir");
    let (l, r) = small_pair();
    let o = run([
        "--weights".as_ref(),
        dir.join("absent.safetensors").as_os_str(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        dir.join("nodir/o.pfm").as_os_str(),
    ]);
    let err = assert_fails(&o, &["-o", "nodir", "does not exist"]);
    assert!(!err.contains("absent"), "{err}");
    // A folder given as the output file.
    let folder = subdir(&dir, "x.pfm");
    let o = run_small(&l, &r, &folder, &[]);
    assert_fails(&o, &["x.pfm", "is a folder"]);
    assert_eq!(entries(&dir), ["x.pfm"]);
    assert!(entries(&folder).is_empty());
}

#[test]
fn batch_checks_folders_before_the_weights_and_creates_the_output_late() {
    let dir = scratch("batch-folders");
    let ld = subdir(&dir, "L");
    let (l, _) = small_pair();
    std::fs::copy(&l, ld.join("a.png")).unwrap();
    let absent = dir.join("absent.safetensors");
    let out = dir.join("out");
    // Missing right folder: named, and the (absent) weights never looked at.
    let o = run(batch_args(
        &ld,
        &dir.join("R"),
        &out,
        absent.to_str().unwrap(),
        &[],
    ));
    let err = assert_fails(&o, &["right folder", "does not exist"]);
    assert!(!err.contains("absent"), "{err}");
    // Bad weights: the error, and no output folder created.
    let rd = subdir(&dir, "R");
    std::fs::copy(small_pair().1, rd.join("a.png")).unwrap();
    let o = run(batch_args(&ld, &rd, &out, absent.to_str().unwrap(), &[]));
    assert_fails(&o, &["absent.safetensors"]);
    assert!(
        !out.exists(),
        "output folder created for a run that wrote nothing"
    );
    // An output folder under a file cannot be created: said before the weights.
    let file = dir.join("plain-file");
    std::fs::write(&file, b"x").unwrap();
    let o = run(batch_args(
        &ld,
        &rd,
        &file.join("out"),
        absent.to_str().unwrap(),
        &[],
    ));
    let err = assert_fails(&o, &["not a folder"]);
    assert!(!err.contains("absent"), "{err}");
}

// ---------------------------------------------------------------------------------------
// 8. typo-sized numbers

#[test]
fn numbers_a_typo_made_are_bounded() {
    let dir = scratch("bounds");
    let (l, r) = small_pair();
    let out = dir.join("o.pfm");
    let t0 = std::time::Instant::now();
    let err = assert_fails(
        &run_small(&l, &r, &out, &["--max-disp", "3200000"]),
        &["--max-disp", "3200000", "64 px wide", "at most 192"],
    );
    assert!(t0.elapsed().as_secs() < 30, "took {:?}", t0.elapsed());
    assert!(!err.contains("note: synth"), "{err}");
    assert_fails(
        &run_small(&l, &r, &out, &["--threads", "100000"]),
        &["--threads", "100000", "cores"],
    );
    assert_fails(
        &run_small(&l, &r, &out, &["--iters", "100000"]),
        &["--iters", "100000"],
    );
    for bad in [["--iters", "-1"], ["--threads", "0"], ["--max-disp", "-32"]] {
        let err = assert_fails(&run_small(&l, &r, &out, &bad), &[bad[0], "at least 1"]);
        assert!(
            !err.contains("-- -") && !err.contains("tip:"),
            "clap's `-- -1` hint:\n{err}"
        );
    }
    assert!(entries(&dir).is_empty());
    // Many iterations run, with a warning.
    let err = assert_ok(&run_small(&l, &r, &out, &["--iters", "129"]));
    assert!(err.contains("warning") && err.contains("129"), "{err}");
    // The default maximum disparity runs at any width, even above the 64 px of this pair.
    assert_ok(&run_small(&l, &r, &out, &["--max-disp", "192"]));
}

// ---------------------------------------------------------------------------------------
// 9. memory

#[test]
fn a_pair_larger_than_the_memory_allowed_is_refused_with_the_estimate() {
    let dir = scratch("memory");
    let (l, r) = small_pair();
    let out = dir.join("o.pfm");
    let err = assert_fails(
        &run_small(&l, &r, &out, &["--max-memory", "64M"]),
        &["needs about", "MiB", "64 MiB", "--max-memory"],
    );
    assert!(err.contains("61x27"), "{err}");
    assert!(entries(&dir).is_empty());
    assert_ok(&run_small(&l, &r, &out, &["--max-memory", "unlimited"]));
    assert_fails(
        &run_small(&l, &r, &out, &["--max-memory", "lots"]),
        &["--max-memory", "6G"],
    );
}

/// (measured, estimated) MiB of `--timings`' "peak memory" line.
fn peak_and_estimate(stderr: &str) -> (f64, f64) {
    let line = stderr
        .lines()
        .find(|l| l.contains("peak memory"))
        .unwrap_or_else(|| panic!("no peak memory line:\n{stderr}"));
    let nums: Vec<f64> = line
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter_map(|t| t.parse().ok())
        .collect();
    (nums[0], nums[1])
}

/// The estimate against the measured peak (VmHWM) at a few sizes and maximum disparities,
/// within 20%.
#[test]
fn the_memory_estimate_is_within_20_percent_of_the_peak() {
    let dir = scratch("memory-estimate");
    // GREAT-IGEV at four sizes; the baselines (their own fits) at two.
    let cases = [
        ("great-igev", 64, 128, 192),
        ("great-igev", 128, 256, 192),
        ("great-igev", 192, 448, 192),
        ("great-igev", 128, 256, 256),
        ("igev-stereo", 128, 256, 192),
        ("igev-stereo", 192, 448, 256),
        ("selective-igev", 128, 256, 192),
        ("selective-igev", 192, 448, 256),
    ];
    for (model, h, w, max_disp) in cases {
        let (l, r) = (dir.join("l.png"), dir.join("r.png"));
        write_png(&l, w, h);
        write_png(&r, w, h);
        let md = max_disp.to_string();
        let err = assert_ok(&run_small(
            &l,
            &r,
            &dir.join("o.pfm"),
            &["--model", model, "--timings", "--max-disp", &md],
        ));
        let (peak, est) = peak_and_estimate(&err);
        let ratio = est / peak;
        assert!(
            (0.8..=1.2).contains(&ratio),
            "{model} {w}x{h} max_disp {max_disp}: estimated {est} MiB, measured {peak} MiB (ratio {ratio:.2})"
        );
    }
}

/// The same for the RAFT-Stereo baselines (their own fits), at sizes each accepts.
#[test]
fn the_baselines_memory_estimates_are_within_20_percent_of_the_peak() {
    let dir = scratch("memory-estimate-baselines");
    for (model, h, w) in [
        ("raft-stereo", 64, 128),
        ("raft-stereo", 160, 320),
        ("raft-stereo-realtime", 64, 128),
        ("raft-stereo-realtime", 160, 320),
    ] {
        let (l, r) = (dir.join("l.png"), dir.join("r.png"));
        write_png(&l, w, h);
        write_png(&r, w, h);
        let err = assert_ok(&run_small(
            &l,
            &r,
            &dir.join("o.pfm"),
            &["--timings", "--model", model],
        ));
        let (peak, est) = peak_and_estimate(&err);
        let ratio = est / peak;
        assert!(
            (0.8..=1.2).contains(&ratio),
            "{model} {w}x{h}: estimated {est} MiB, measured {peak} MiB (ratio {ratio:.2})"
        );
    }
}

// ---------------------------------------------------------------------------------------
// 10. messages

#[test]
fn broken_safetensors_files_are_described_in_words() {
    let dir = scratch("bad-safetensors");
    let (l, r) = small_pair();
    let header = |h: &str| {
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h.as_bytes());
        b
    };
    let mut offsets_wrong = header(r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#);
    offsets_wrong.extend_from_slice(&[0; 4]);
    let cases: Vec<(&str, Vec<u8>, &[&str])> = vec![
        (
            "json.safetensors",
            header("{\"a\": [1, 2"),
            &["invalid JSON", "line 1 column"],
        ),
        (
            "nodtype.safetensors",
            header(r#"{"a":{"shape":[1],"data_offsets":[0,4]}}"#),
            &["`a`", "dtype"],
        ),
        (
            "dtype.safetensors",
            header(r#"{"a":{"dtype":"F33","shape":[1],"data_offsets":[0,4]}}"#),
            &["unknown dtype", "F33"],
        ),
        (
            "utf8.safetensors",
            {
                let mut b = 4u64.to_le_bytes().to_vec();
                b.extend_from_slice(&[0xff, 0xfe, 0xfd, 0xfc]);
                b
            },
            &["UTF-8"],
        ),
        (
            "offsets.safetensors",
            offsets_wrong,
            &["byte range", "dtype and shape"],
        ),
    ];
    for (name, bytes, words) in cases {
        let w = dir.join(name);
        std::fs::write(&w, bytes).unwrap();
        let o = run([
            "--weights".as_ref(),
            w.as_os_str(),
            l.as_os_str(),
            r.as_os_str(),
            "-o".as_ref(),
            dir.join("o.pfm").as_os_str(),
        ]);
        let err = assert_fails(&o, words);
        assert!(err.contains(name), "{err}");
        for variant in [
            "InvalidHeader",
            "TensorInvalidInfo",
            "Deserialization",
            "InvalidOffset",
        ] {
            assert!(!err.contains(variant), "raw error name {variant}:\n{err}");
        }
    }
}

#[test]
fn a_mistyped_subcommand_is_named() {
    let dir = scratch("typo");
    let o = run(["bach", "L", "R", "-o", dir.join("out").to_str().unwrap()]);
    assert_fails(&o, &["unknown subcommand 'bach'", "did you mean 'batch'"]);
    let o = run(["snyth", "-o", "x.safetensors"]);
    assert_fails(&o, &["did you mean 'synth'"]);
    assert!(entries(&dir).is_empty());
}

/// A README.txt is skipped with a note (not a failed pair); with every image paired the
/// run succeeds.
#[test]
fn batch_skips_files_that_are_not_images() {
    let dir = scratch("batch-readme");
    let (ld, rd) = (subdir(&dir, "L"), subdir(&dir, "R"));
    let (l, r) = small_pair();
    std::fs::copy(&l, ld.join("a.png")).unwrap();
    std::fs::copy(&r, rd.join("a.png")).unwrap();
    std::fs::write(ld.join("README.txt"), b"notes").unwrap();
    std::fs::create_dir(rd.join("subfolder")).unwrap();
    let out = dir.join("out");
    let err = assert_ok(&run(batch_args(&ld, &rd, &out, "synth:0", &[])));
    assert!(
        err.contains("README.txt") && err.contains("not an image"),
        "{err}"
    );
    assert!(err.contains("1 of 1 pairs written"), "{err}");
    assert_eq!(entries(&out), ["a.pfm"]);
}
