//! From disparity to 3-D end to end (issue 11): --calib with --depth / --ply / previews,
//! --lr-check with its mask and confidence, in single runs and batches. synth-v1 weights
//! give no meaningful geometry, so these tests check the files, their shapes, that they
//! agree with the disparity written beside them, and the exit codes; the geometry itself is
//! tested on exact maps in crates/great-depth/tests/scene.rs.

mod common;
use common::*;
use std::path::{Path, PathBuf};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn run_small(out_dir: &Path, extra: &[&str]) -> std::process::Output {
    let (l, r) = pair("crop27x61");
    let mut a: Vec<String> = ["--weights", "synth:0", "--iters", "1"]
        .map(String::from)
        .to_vec();
    a.extend(extra.iter().map(|x| x.to_string()));
    a.extend([
        s(&l).into(),
        s(&r).into(),
        "-o".into(),
        s(&out_dir.join("d.pfm")).into(),
    ]);
    run(a)
}

const FX: f64 = 50.0;
const B: f64 = 0.2;

fn plain_calib(dir: &Path) -> PathBuf {
    let p = dir.join("calib.txt");
    std::fs::write(&p, format!("{FX} 30 13 {B}\n")).unwrap();
    p
}

/// The vertex count of a PLY after checking its header word for word and its length.
fn ply_vertices(bytes: &[u8]) -> usize {
    let text = String::from_utf8_lossy(bytes);
    let end = text.find("end_header\n").expect("end_header") + "end_header\n".len();
    let header: Vec<&str> = text[..end]
        .lines()
        .filter(|l| !l.starts_with("comment"))
        .collect();
    assert_eq!(header[..2], ["ply", "format binary_little_endian 1.0"]);
    let n: usize = header[2]
        .strip_prefix("element vertex ")
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(
        header[3..6],
        ["property float x", "property float y", "property float z"]
    );
    assert_eq!(bytes.len() - end, 15 * n);
    n
}

fn gray8(path: &Path) -> image::GrayImage {
    match image::open(path).unwrap() {
        image::DynamicImage::ImageLuma8(g) => g,
        other => panic!("{} is {:?}, not 8-bit gray", path.display(), other.color()),
    }
}

#[test]
fn every_product_of_a_single_run() {
    let dir = scratch("depth-all");
    let calib = plain_calib(&dir);
    let p = |n: &str| dir.join(n);
    let o = run_small(
        &dir,
        &[
            "--calib",
            s(&calib),
            "--depth",
            s(&p("z.pfm")),
            "--depth-preview",
            s(&p("zp.png")),
            "--ply",
            s(&p("c.ply")),
            "--max-depth",
            "30",
            "--lr-check",
            "--confidence",
            s(&p("conf.png")),
            "--lr-mask",
            s(&p("mask.png")),
            "--preview",
            s(&p("prev.png")),
            "--color",
            "magma",
            "--range",
            "-20:20",
        ],
    );
    assert_ok(&o);
    assert_eq!(
        entries(&dir),
        [
            "c.ply",
            "calib.txt",
            "conf.png",
            "d.pfm",
            "mask.png",
            "prev.png",
            "z.pfm",
            "zp.png"
        ]
    );
    let d = great_io::read_pfm(p("d.pfm")).unwrap();
    let z = great_io::read_pfm(p("z.pfm")).unwrap();
    assert_eq!(
        (d.shape(), z.shape()),
        ([27, 61].as_slice(), [27, 61].as_slice())
    );
    let mask = gray8(&p("mask.png"));
    let conf = gray8(&p("conf.png"));
    assert_eq!(mask.dimensions(), (61, 27));
    let mut near = 0;
    for (i, (&di, &zi)) in d.data().iter().zip(z.data()).enumerate() {
        let m = mask.as_raw()[i];
        // Rejected pixels are invalid (inf) in the disparity; kept ones finite.
        assert_eq!(
            m == 255,
            di.is_finite(),
            "pixel {i}: mask {m}, disparity {di}"
        );
        assert!(m == 0 || m == 255);
        if m == 255 {
            assert!(
                conf.as_raw()[i] >= 94,
                "kept pixel with confidence {}",
                conf.as_raw()[i]
            );
        }
        if di.is_finite() && di > 0.0 {
            let want = (FX * B / di as f64) as f32;
            assert_eq!(zi, want, "pixel {i}: depth of d = {di}");
            if (want as f64) <= 30.0 {
                near += 1;
            }
        } else {
            assert!(
                zi.is_infinite(),
                "pixel {i}: d = {di} has no depth, got {zi}"
            );
        }
    }
    assert_eq!(
        ply_vertices(&std::fs::read(p("c.ply")).unwrap()),
        near,
        "points within --max-depth"
    );
    let prev = image::open(p("prev.png")).unwrap().to_rgb8();
    assert_eq!(prev.dimensions(), (61, 27));
    // Rejected pixels are black in the preview.
    let i = mask
        .as_raw()
        .iter()
        .position(|&m| m == 0)
        .expect("some pixel rejected");
    assert_eq!(prev.as_raw()[3 * i..3 * i + 3], [0, 0, 0]);
}

#[test]
fn depth_as_png_is_millimetres() {
    let dir = scratch("depth-png");
    let calib = plain_calib(&dir);
    assert_ok(&run_small(
        &dir,
        &["--calib", s(&calib), "--depth", s(&dir.join("z.png"))],
    ));
    let d = great_io::read_pfm(dir.join("d.pfm")).unwrap();
    let z = match image::open(dir.join("z.png")).unwrap() {
        image::DynamicImage::ImageLuma16(g) => g,
        other => panic!("{:?}", other.color()),
    };
    for (&di, &mm) in d.data().iter().zip(z.as_raw()) {
        assert_eq!(
            mm,
            great_io::depth_mm_u16(if di > 0.0 {
                (FX * B / di as f64) as f32
            } else {
                f32::INFINITY
            })
        );
    }
}

#[test]
fn geometry_flags_are_checked_before_any_work() {
    let dir = scratch("depth-errors");
    let calib = plain_calib(&dir);
    let out = subdir(&dir, "out");
    let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        (
            vec!["--depth".into(), s(&out.join("z.pfm")).into()],
            vec!["need the cameras", "--calib"],
        ),
        (
            vec!["--ply".into(), s(&out.join("c.ply")).into()],
            vec!["--calib"],
        ),
        (
            vec![
                "--calib".into(),
                s(&calib).into(),
                "--depth".into(),
                s(&out.join("z.txt")).into(),
            ],
            vec!["--depth", "z.txt"],
        ),
        (
            vec![
                "--calib".into(),
                s(&calib).into(),
                "--ply".into(),
                s(&out.join("c.obj")).into(),
            ],
            vec!["--ply", "*.ply"],
        ),
        (
            vec!["--confidence".into(), s(&out.join("c.png")).into()],
            vec!["--lr-check"],
        ),
        (
            vec!["--lr-check".into(), "0".into()],
            vec!["--lr-check", "positive"],
        ),
        (
            vec![
                "--color".into(),
                "viridis".into(),
                "--preview".into(),
                s(&out.join("p.png")).into(),
            ],
            vec!["viridis"],
        ),
        (
            vec![
                "--range".into(),
                "5:1".into(),
                "--preview".into(),
                s(&out.join("p.png")).into(),
            ],
            vec!["--range", "LO < HI"],
        ),
        (
            vec![
                "--calib".into(),
                s(&dir.join("none.txt")).into(),
                "--depth".into(),
                s(&out.join("z.pfm")).into(),
            ],
            vec!["none.txt"],
        ),
        (
            vec![
                "--calib".into(),
                "auto".into(),
                "--depth".into(),
                s(&out.join("z.pfm")).into(),
            ],
            vec!["--calib auto", "--dataset"],
        ),
    ];
    for (extra, words) in cases {
        let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
        let err = assert_fails(&run_small(&out, &extra), &words);
        assert!(
            !err.contains("note: synth"),
            "{extra:?} was checked after loading:\n{err}"
        );
        assert!(
            entries(&out).is_empty(),
            "{extra:?} wrote {:?}",
            entries(&out)
        );
    }
    // A bad calibration file, and one for another image size: named, nothing written.
    let bad = dir.join("bad.txt");
    std::fs::write(&bad, "cam0=[1 0 2; 0 1 3; 0 0 1]\n").unwrap();
    assert_fails(
        &run_small(
            &out,
            &["--calib", s(&bad), "--depth", s(&out.join("z.pfm"))],
        ),
        &["bad.txt", "Middlebury", "baseline"],
    );
    let other = dir.join("calib_other.txt");
    std::fs::write(
        &other,
        "cam0=[50 0 30; 0 50 13; 0 0 1]\ndoffs=0\nbaseline=200\nwidth=122\nheight=54\n",
    )
    .unwrap();
    assert_fails(
        &run_small(
            &out,
            &["--calib", s(&other), "--depth", s(&out.join("z.pfm"))],
        ),
        &["122x54", "61x27"],
    );
    assert!(entries(&out).is_empty());
}

/// A batch with one calibration for all pairs writes every product beside each disparity;
/// `--calib auto` reads each Middlebury scene's own calib.txt; submission layouts refuse
/// extra files.
#[test]
fn batch_products_and_per_scene_calibration() {
    let dir = scratch("depth-batch");
    let (l, r) = pair("crop27x61");
    for n in ["a", "b"] {
        std::fs::create_dir_all(dir.join("L")).unwrap();
        std::fs::create_dir_all(dir.join("R")).unwrap();
        std::fs::copy(&l, dir.join(format!("L/{n}.png"))).unwrap();
        std::fs::copy(&r, dir.join(format!("R/{n}.png"))).unwrap();
    }
    let calib = plain_calib(&dir);
    let out = dir.join("out");
    let products = || {
        synth_batch(&[
            s(&dir.join("L")),
            s(&dir.join("R")),
            "-o",
            s(&out),
            "--calib",
            s(&calib),
            "--save-depth",
            "npy",
            "--save-ply",
            "--save-preview",
            "--lr-check",
            "2",
            "--save-lr-mask",
        ])
    };
    let o = products();
    assert_ok(&o);
    assert_eq!(
        entries(&out),
        [
            "a.pfm",
            "a.ply",
            "a_depth.npy",
            "a_lrmask.png",
            "a_preview.png",
            "b.pfm",
            "b.ply",
            "b_depth.npy",
            "b_lrmask.png",
            "b_preview.png"
        ]
    );
    let z = great_io::decode_npy(&std::fs::read(out.join("a_depth.npy")).unwrap()).unwrap();
    assert_eq!(z.shape(), [27, 61]);
    // Resume sees every product: nothing to redo.
    let o = products();
    assert!(assert_ok(&o).contains("2 pair(s) already have their output"));

    let root = dir.join("MiddEval3");
    for (scene, f) in [("Adirondack", 50.0), ("Jadeplant", 80.0)] {
        let sd = root.join("trainingH").join(scene);
        std::fs::create_dir_all(&sd).unwrap();
        std::fs::copy(&l, sd.join("im0.png")).unwrap();
        std::fs::copy(&r, sd.join("im1.png")).unwrap();
        std::fs::write(sd.join("calib.txt"), format!("cam0=[{f} 0 30; 0 {f} 13; 0 0 1]\ncam1=[{f} 0 31; 0 {f} 13; 0 0 1]\ndoffs=1\nbaseline=200\nwidth=61\nheight=27\n")).unwrap();
    }
    let mb = dir.join("mb");
    assert_ok(&synth_batch(&[
        "--dataset",
        "middlebury",
        s(&root),
        "-o",
        s(&mb),
        "--calib",
        "auto",
        "--save-depth",
        "pfm",
    ]));
    for (scene, f) in [("Adirondack", 50.0f64), ("Jadeplant", 80.0)] {
        let d = great_io::read_pfm(mb.join(format!("trainingH/{scene}/im0.pfm"))).unwrap();
        let z = great_io::read_pfm(mb.join(format!("trainingH/{scene}/im0_depth.pfm"))).unwrap();
        // depth = f * 0.2 m / (d + doffs 1), per scene.
        for (&di, &zi) in d.data().iter().zip(z.data()) {
            if di + 1.0 > 0.0 {
                assert_eq!(zi, (f * 0.2 / (di as f64 + 1.0)) as f32, "{scene}");
            }
        }
    }
    let o = run([
        "batch",
        "-w",
        "synth:0",
        s(&dir.join("L")),
        s(&dir.join("R")),
        "-o",
        s(&dir.join("x")),
        "--calib",
        "auto",
        "--save-depth",
        "pfm",
    ]);
    assert_fails(&o, &["--calib auto", "--dataset"]);
    let o = run([
        "batch",
        "-w",
        "synth:0",
        "--dataset",
        "middlebury",
        s(&root),
        "--layout",
        "middlebury",
        "-o",
        s(&dir.join("x")),
        "--save-preview",
    ]);
    assert_fails(&o, &["plain layout", "middlebury"]);
    let o = run([
        "batch",
        "-w",
        "synth:0",
        s(&dir.join("L")),
        s(&dir.join("R")),
        "-o",
        s(&dir.join("x")),
        "--save-ply",
    ]);
    assert_fails(&o, &["--calib"]);
    assert!(!dir.join("x").exists());
}
