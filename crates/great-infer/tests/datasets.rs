//! Whole data sets (issue 9): upstream-style globs and flag spellings, benchmark folder
//! structures and submission layouts, resume, shards, and `eval` with hand-checkable
//! ground truth. Miniature trees of the 27x61 pair are built in scratch folders; every
//! run is one GRU iteration.

mod common;
use common::*;
use std::path::{Path, PathBuf};

fn small_pair() -> (PathBuf, PathBuf) {
    pair("crop27x61")
}

fn copy_pair_to(root: &Path, left_rel: &str, right_rel: &str) {
    let (l, r) = small_pair();
    for (src, rel) in [(l, left_rel), (r, right_rel)] {
        let dst = root.join(rel);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(src, dst).unwrap();
    }
}

fn args(list: &[&str]) -> Vec<std::ffi::OsString> {
    list.iter().map(Into::into).collect()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn files_under(dir: &Path) -> Vec<String> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                v.push(p.strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    v.sort();
    v
}

/// Upstream's demo spellings: -l/-r globs, --output_directory, --valid_iters, --max_disp,
/// --save_numpy, --restore_ckpt. Then a second run resumes (skips everything without
/// reading the weights) and --overwrite recomputes.
#[test]
fn globs_with_upstream_flags_resume_and_overwrite() {
    let dir = scratch("ds-globs");
    for scene in ["s1", "s2"] {
        copy_pair_to(
            &dir,
            &format!("in/{scene}/im0.png"),
            &format!("in/{scene}/im1.png"),
        );
    }
    let out = dir.join("out");
    let l = format!("{}/in/*/im0.png", dir.display());
    let r = format!("{}/in/*/im1.png", dir.display());
    let cmd = |extra: &[&str], weights: &str| {
        let mut a = args(&[
            "batch",
            "--restore_ckpt",
            weights,
            "--valid_iters",
            "1",
            "--max_disp",
            "192",
            "-l",
            &l,
            "-r",
            &r,
            "--output_directory",
            s(&out),
            "--save_numpy",
        ]);
        a.extend(args(extra));
        run(a)
    };
    let err = assert_ok(&cmd(&[], "synth:0"));
    assert!(err.contains("2 of 2 pairs written"), "{err}");
    assert_eq!(files_under(&out), ["s1/im0.npy", "s2/im0.npy"]);
    let npy = great_io::decode_npy(&std::fs::read(out.join("s1/im0.npy")).unwrap()).unwrap();
    assert_eq!(npy.shape(), [27, 61]);
    let before = std::fs::read(out.join("s2/im0.npy")).unwrap();
    // Resume: nothing to do, so even absent weights are never opened.
    let err = assert_ok(&cmd(&[], s(&dir.join("absent.safetensors"))));
    assert!(
        err.contains("2 pair(s) already have their output") && err.contains("0 of 0"),
        "{err}"
    );
    // --overwrite recomputes (same weights: same bytes).
    std::fs::write(out.join("s1/im0.npy"), b"stale").unwrap();
    let err = assert_ok(&cmd(&["--overwrite"], "synth:0"));
    assert!(err.contains("2 of 2 pairs written"), "{err}");
    assert_eq!(std::fs::read(out.join("s2/im0.npy")).unwrap(), before);
    assert_ne!(std::fs::read(out.join("s1/im0.npy")).unwrap(), b"stale");
}

#[test]
fn glob_problems_are_found_before_the_weights() {
    let dir = scratch("ds-glob-errors");
    copy_pair_to(&dir, "in/a/im0.png", "in/a/im1.png");
    copy_pair_to(&dir, "in/b/im0.png", "x/b/im1.png");
    let absent = dir.join("absent.safetensors");
    let l = format!("{}/in/*/im0.png", dir.display());
    let o = run(args(&[
        "batch",
        "-w",
        s(&absent),
        "-l",
        &l,
        "-r",
        &format!("{}/in/*/im1.png", dir.display()),
        "-o",
        s(&dir.join("out")),
    ]));
    let err = assert_fails(&o, &["left glob matches 2", "right glob 1"]);
    assert!(!err.contains("absent"), "{err}");
    let o = run(args(&[
        "batch",
        "-w",
        s(&absent),
        "-l",
        &l,
        "-r",
        &format!("{}/none/*.png", dir.display()),
        "-o",
        s(&dir.join("out")),
    ]));
    assert_fails(&o, &["right glob", "matches no file"]);
    // Two input modes at once.
    let o = run(args(&[
        "batch",
        "-w",
        "synth:0",
        "-l",
        &l,
        "-r",
        &l,
        s(&dir),
        s(&dir),
        "-o",
        s(&dir.join("out")),
    ]));
    assert_fails(&o, &["one way"]);
    assert!(!dir.join("out").exists());
}

/// A 16-bit KITTI PNG of `h x w` from a function of the pixel index.
fn kitti_png(path: &Path, w: u32, h: u32, f: impl Fn(usize) -> u16) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let v: Vec<u16> = (0..(w * h) as usize).map(f).collect();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, v)
        .unwrap()
        .save(path)
        .unwrap();
}

/// KITTI 2015 tree -> KITTI submission layout -> eval against ground truth made from the
/// predictions themselves plus exactly 1 px (so EPE = 1, bad-0.5 = 100%, bad-1 = 0), with a
/// disp_noc that keeps the top half of the rows.
#[test]
fn kitti_dataset_layout_and_eval() {
    let dir = scratch("ds-kitti");
    let root = dir.join("KITTI2015");
    for n in ["000000", "000001"] {
        copy_pair_to(
            &root,
            &format!("training/image_2/{n}_10.png"),
            &format!("training/image_3/{n}_10.png"),
        );
    }
    let sub = dir.join("submission");
    let o = synth_batch(&[
        "--dataset",
        "kitti2015",
        s(&root),
        "--layout",
        "kitti",
        "-o",
        s(&sub),
    ]);
    assert_ok(&o);
    assert_eq!(
        files_under(&sub),
        ["disp_0/000000_10.png", "disp_0/000001_10.png"]
    );
    // A layout that fixes its format refuses another.
    let o = run(args(&[
        "batch",
        "-w",
        "synth:0",
        "--dataset",
        "kitti2015",
        s(&root),
        "--layout",
        "kitti",
        "--format",
        "pfm",
        "-o",
        s(&dir.join("x")),
    ]));
    assert_fails(&o, &["kitti layout", ".png"]);
    for n in ["000000", "000001"] {
        let name = format!("{n}_10.png");
        let pred = great_io::read_kitti_png(sub.join("disp_0").join(&name)).unwrap();
        let p: Vec<u16> = pred
            .data()
            .iter()
            .map(|&d| (d * 256.0).round() as u16)
            .collect();
        kitti_png(&root.join("training/disp_occ_0").join(&name), 61, 27, |i| {
            p[i] + 256
        });
        kitti_png(&root.join("training/disp_noc_0").join(&name), 61, 27, |i| {
            if i < 61 * 13 {
                p[i] + 256
            } else {
                0
            }
        });
    }
    let o = run(args(&[
        "eval",
        "--dataset",
        "kitti2015",
        s(&root),
        s(&sub),
        "--layout",
        "kitti",
        "--json",
    ]));
    assert_ok(&o);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let pairs = v["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 2);
    for p in pairs {
        let all = &p["all"];
        assert_eq!(all["pixels"], 27 * 61);
        assert!((all["epe"].as_f64().unwrap() - 1.0).abs() < 1e-9, "{p}");
        assert_eq!(all["bad0.5"], 100.0);
        assert_eq!(all["bad1"], 0.0);
        assert_eq!(all["d1"], 0.0);
        assert_eq!(p["noc"]["pixels"], 13 * 61);
    }
    assert_eq!(v["pooled"]["all"]["pixels"], 2 * 27 * 61);
    assert!((v["mean"]["noc"]["epe"].as_f64().unwrap() - 1.0).abs() < 1e-9);
    assert_eq!(v["failed"].as_array().unwrap().len(), 0);
    // One prediction missing: that pair is reported, the other still scored, exit nonzero.
    std::fs::remove_file(sub.join("disp_0/000001_10.png")).unwrap();
    let o = run(args(&[
        "eval",
        "--dataset",
        "kitti2015",
        s(&root),
        s(&sub),
        "--layout",
        "kitti",
        "--csv",
    ]));
    assert_fails(
        &o,
        &[
            "000001_10",
            "no prediction",
            "1 of 2 pairs could not be scored",
        ],
    );
    let csv = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        csv.starts_with("pair,region,pixels,epe,d1,bad0.5,bad1,bad2,bad3,bad4\n"),
        "{csv}"
    );
    assert!(
        csv.contains("000000_10.png,all,1647,1,0,100,0,0,0,0"),
        "{csv}"
    );
    assert!(!csv.contains("000001"), "{csv}");
}

/// Middlebury tree -> Middlebury submission layout (disparity + time file) -> eval with a
/// PFM ground truth of prediction + 0.25 px, inf in one row, and a mask that marks one
/// column occluded (128).
#[test]
fn middlebury_dataset_layout_and_eval() {
    let dir = scratch("ds-middlebury");
    let root = dir.join("MiddEval3");
    for scene in ["Adirondack", "Motorcycle"] {
        copy_pair_to(
            &root,
            &format!("trainingH/{scene}/im0.png"),
            &format!("trainingH/{scene}/im1.png"),
        );
    }
    let sub = dir.join("sub");
    assert_ok(&synth_batch(&[
        "--dataset",
        "middlebury",
        s(&root),
        "--layout",
        "middlebury",
        "--method",
        "Ours",
        "-o",
        s(&sub),
    ]));
    assert_eq!(
        files_under(&sub),
        [
            "Adirondack/disp0Ours.pfm",
            "Adirondack/timeOurs.txt",
            "Motorcycle/disp0Ours.pfm",
            "Motorcycle/timeOurs.txt"
        ]
    );
    let t: f64 = std::fs::read_to_string(sub.join("Adirondack/timeOurs.txt"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(t > 0.0 && t < 600.0);
    for scene in ["Adirondack", "Motorcycle"] {
        let pred = great_io::read_pfm(sub.join(scene).join("disp0Ours.pfm")).unwrap();
        let gt: Vec<f32> = pred
            .data()
            .iter()
            .enumerate()
            .map(|(i, &d)| if i / 61 == 0 { f32::INFINITY } else { d + 0.25 })
            .collect();
        let gt = great_tensor::Tensor::new(&[27, 61], gt).unwrap();
        great_io::write_pfm(root.join("trainingH").join(scene).join("disp0GT.pfm"), &gt).unwrap();
        let mask =
            image::GrayImage::from_fn(61, 27, |x, _| image::Luma([if x == 0 { 128 } else { 255 }]));
        mask.save(root.join("trainingH").join(scene).join("mask0nocc.png"))
            .unwrap();
    }
    let o = run(args(&[
        "eval",
        "--dataset",
        "middlebury",
        s(&root),
        s(&sub),
        "--layout",
        "middlebury",
        "--method",
        "Ours",
    ]));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert_ok(&o);
    // all: 26 rows x 61 = 1586 valid pixels; noc: 26 x 60 = 1560; every error 0.25.
    let row = |name: &str, region: &str| {
        out.lines()
            .find(|l| l.starts_with(name) && l.split_whitespace().nth(1) == Some(region))
            .unwrap_or_else(|| panic!("no {name} {region} row:\n{out}"))
            .split_whitespace()
            .skip(2)
            .map(|v| v.parse::<f64>().unwrap())
            .collect::<Vec<f64>>()
    };
    for name in ["trainingH/Adirondack/im0.png", "mean", "pooled"] {
        let all = row(name, "all");
        let noc = row(name, "noc");
        // The mean and pooled rows count the pixels of both pairs.
        let px = if name.starts_with("training") {
            1.0
        } else {
            2.0
        };
        assert_eq!(all[0], 1586.0 * px, "{out}");
        assert_eq!(noc[0], 1560.0 * px, "{out}");
        assert!((all[1] - 0.25).abs() < 1e-4, "{out}");
        assert_eq!(&all[2..], &[0.0; 6], "{out}");
    }
    // A ground truth of another size is reported for that pair.
    let small = great_tensor::Tensor::new(&[2, 2], vec![1.0; 4]).unwrap();
    great_io::write_pfm(root.join("trainingH/Motorcycle/disp0GT.pfm"), &small).unwrap();
    let o = run(args(&[
        "eval",
        "--dataset",
        "middlebury",
        s(&root),
        s(&sub),
        "--layout",
        "middlebury",
        "--method",
        "Ours",
    ]));
    assert_fails(&o, &["Motorcycle", "61x27", "2x2"]);
}

#[test]
fn eth3d_layout_writes_runtime_files() {
    let dir = scratch("ds-eth3d");
    let root = dir.join("ETH3D");
    copy_pair_to(
        &root,
        "two_view_test/lakeside_1l/im0.png",
        "two_view_test/lakeside_1l/im1.png",
    );
    let sub = dir.join("sub");
    assert_ok(&synth_batch(&[
        "--dataset",
        "eth3d",
        s(&root),
        "--split",
        "test",
        "--layout",
        "eth3d",
        "-o",
        s(&sub),
    ]));
    assert_eq!(files_under(&sub), ["lakeside_1l.pfm", "lakeside_1l.txt"]);
    let t = std::fs::read_to_string(sub.join("lakeside_1l.txt")).unwrap();
    assert!(
        t.starts_with("runtime ") && t.trim_end()["runtime ".len()..].parse::<f64>().is_ok(),
        "{t:?}"
    );
    // The test split has no ground truth to score.
    let o = run(args(&[
        "eval",
        "--dataset",
        "eth3d",
        s(&root),
        s(&sub),
        "--split",
        "test",
        "--layout",
        "eth3d",
    ]));
    assert_fails(&o, &["test split", "no ground truth"]);
    // A root that does not exist.
    let o = run(args(&[
        "batch",
        "-w",
        "synth:0",
        "--dataset",
        "eth3d",
        s(&dir.join("nowhere")),
        "-o",
        s(&sub),
    ]));
    assert_fails(&o, &["data set root", "nowhere", "does not exist"]);
    let o = run(args(&[
        "batch",
        "-w",
        "synth:0",
        "--dataset",
        "kitty",
        s(&root),
        "-o",
        s(&sub),
    ]));
    assert_fails(&o, &["unknown data set", "kitty"]);
}

/// Two shards into one folder write every pair exactly once between them.
#[test]
fn shards_split_a_batch_exactly() {
    let dir = scratch("ds-shards");
    for n in ["a", "b", "c"] {
        copy_pair_to(&dir, &format!("L/{n}.png"), &format!("R/{n}.png"));
    }
    let out = dir.join("out");
    let mut seen = Vec::new();
    for i in 0..2 {
        let spec = format!("{i}/2");
        let err = assert_ok(&synth_batch(&[
            "--shard",
            &spec,
            s(&dir.join("L")),
            s(&dir.join("R")),
            "-o",
            s(&out),
        ]));
        let written: Vec<String> = files_under(&out)
            .into_iter()
            .filter(|f| !seen.contains(f))
            .collect();
        assert!(
            err.contains(&format!(
                "{} of {} pairs written",
                written.len(),
                written.len()
            )),
            "{err}"
        );
        seen.extend(written);
    }
    seen.sort();
    assert_eq!(seen, ["a.pfm", "b.pfm", "c.pfm"]);
    let o = run(args(&[
        "batch",
        "-w",
        "synth:0",
        "--shard",
        "2/2",
        s(&dir.join("L")),
        s(&dir.join("R")),
        "-o",
        s(&out),
    ]));
    assert_fails(&o, &["--shard", "2/2"]);
}

/// `eval PRED GT` for one map, with a mask, a missing file and a size mismatch.
#[test]
fn eval_of_one_map() {
    let dir = scratch("ds-eval-one");
    let t = |v: Vec<f32>| great_tensor::Tensor::new(&[1, 4], v).unwrap();
    great_io::write_pfm(dir.join("pred.pfm"), &t(vec![1.0, 2.0, 3.0, 10.0])).unwrap();
    great_io::write_pfm(dir.join("gt.pfm"), &t(vec![1.0, 2.5, f32::INFINITY, 5.0])).unwrap();
    image::GrayImage::from_raw(4, 1, vec![255, 128, 255, 255])
        .unwrap()
        .save(dir.join("mask.png"))
        .unwrap();
    let o = run(args(&[
        "eval",
        s(&dir.join("pred.pfm")),
        s(&dir.join("gt.pfm")),
        "--mask",
        s(&dir.join("mask.png")),
        "--json",
    ]));
    assert_ok(&o);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // all: errors 0, 0.5, 5 -> EPE 5.5 / 3; D1: 5 > 3 and > 0.25 -> 1 of 3.
    let all = &v["pairs"][0]["all"];
    assert_eq!(all["pixels"], 3);
    assert!((all["epe"].as_f64().unwrap() - 5.5 / 3.0).abs() < 1e-12);
    assert!((all["d1"].as_f64().unwrap() - 100.0 / 3.0).abs() < 1e-9);
    // noc (mask 255 and valid): errors 0 and 5.
    assert_eq!(v["pairs"][0]["noc"]["pixels"], 2);
    assert_eq!(v["pairs"][0]["noc"]["epe"], 2.5);
    let o = run(args(&[
        "eval",
        s(&dir.join("pred.pfm")),
        s(&dir.join("absent.pfm")),
    ]));
    assert_fails(&o, &["absent.pfm"]);
    great_io::write_pfm(
        dir.join("wide.pfm"),
        &great_tensor::Tensor::new(&[1, 5], vec![0.0; 5]).unwrap(),
    )
    .unwrap();
    let o = run(args(&[
        "eval",
        s(&dir.join("wide.pfm")),
        s(&dir.join("gt.pfm")),
    ]));
    assert_fails(&o, &["wide.pfm", "5x1", "4x1"]);
    let o = run(args(&["eval", s(&dir.join("pred.pfm"))]));
    assert_fails(&o, &["PRED GT"]);
}

/// `eval --model a,b --dataset`: one row per network, and each row's scores are those of
/// `batch` + `eval PRED_DIR` with the same network (the same outputs, scored in memory).
#[test]
fn eval_runs_several_networks_over_a_dataset() {
    let dir = scratch("ds-eval-models");
    let root = dir.join("KITTI2015");
    for n in ["000000", "000001"] {
        copy_pair_to(
            &root,
            &format!("training/image_2/{n}_10.png"),
            &format!("training/image_3/{n}_10.png"),
        );
        // Ground truth 1.5 px everywhere but the first row (0 = invalid).
        kitti_png(
            &root.join(format!("training/disp_occ_0/{n}_10.png")),
            61,
            27,
            |i| if i < 61 { 0 } else { 384 },
        );
        kitti_png(
            &root.join(format!("training/disp_noc_0/{n}_10.png")),
            61,
            27,
            |i| if (61..61 * 13).contains(&i) { 384 } else { 0 },
        );
    }
    let models = "great-raft,great-igev";
    let o = run(args(&[
        "eval",
        "--dataset",
        "kitti2015",
        s(&root),
        "--model",
        models,
        "-w",
        "synth:0",
        "--iters",
        "1",
        "--json",
    ]));
    assert_ok(&o);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let nets = v["networks"].as_array().unwrap();
    assert_eq!(nets.len(), 2);
    for (net, model) in nets.iter().zip(["great-raft", "great-igev"]) {
        assert_eq!(net["network"], model);
        assert_eq!(net["scored"], 2, "{net}");
        assert!(net["seconds_per_pair"].as_f64().unwrap() > 0.0, "{net}");
        assert!(net["peak_mib"].as_f64().unwrap() > 1.0, "{net}");
        // The same network through batch and eval of its files.
        let sub = dir.join(format!("sub-{model}"));
        assert_ok(&synth_batch(&[
            "--model",
            model,
            "--dataset",
            "kitti2015",
            s(&root),
            "-o",
            s(&sub),
        ]));
        let o = run(args(&[
            "eval",
            "--dataset",
            "kitti2015",
            s(&root),
            s(&sub),
            "--json",
        ]));
        assert_ok(&o);
        let files: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        // Both pairs' pixels (the mean counts every pixel scored).
        for (region, pixels) in [("all", 2 * 26 * 61), ("noc", 2 * 12 * 61)] {
            let (a, b) = (&net["mean"][region], &files["mean"][region]);
            assert_eq!(a["pixels"], pixels, "{net}");
            for k in ["epe", "d1", "bad1", "bad3"] {
                let (x, y) = (a[k].as_f64().unwrap(), b[k].as_f64().unwrap());
                // The PFM files hold the same float32 values: equal up to the mean's rounding.
                assert!(
                    (x - y).abs() <= 1e-9 * y.abs().max(1.0),
                    "{model} {region} {k}: {x} vs {y}"
                );
            }
        }
    }
    // The table has a row per network.
    let o = run(args(&[
        "eval",
        "--dataset",
        "kitti2015",
        s(&root),
        "--model",
        models,
        "-w",
        "synth:0",
        "--iters",
        "1",
    ]));
    assert_ok(&o);
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    for model in ["great-raft", "great-igev"] {
        let row = out
            .lines()
            .find(|l| l.starts_with(&format!("{model}  all")));
        assert!(row.is_some_and(|l| l.contains(" 2/2 ")), "{out}");
    }
    // Weights that do not pair up with the networks, or a missing file: refused up front.
    let o = run(args(&[
        "eval",
        "--dataset",
        "kitti2015",
        s(&root),
        "--model",
        models,
        "-w",
        "a.pth",
    ]));
    assert_fails(&o, &["--model names 2 networks but --weights gives 1"]);
    let missing = dir.join("nope.safetensors");
    let o = run(args(&[
        "eval",
        "--dataset",
        "kitti2015",
        s(&root),
        "--model",
        "great-raft",
        "-w",
        s(&missing),
    ]));
    assert_fails(&o, &["weights file", "does not exist"]);
}
