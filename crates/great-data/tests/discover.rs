//! Pair discovery in miniature trees of every benchmark layout, globs, folders, output
//! layouts, clashes and shards. Files are empty: discovery looks at names only.

use great_data::*;
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("great-data-discover")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn touch(root: &Path, rel: &str) -> PathBuf {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(&p, b"").unwrap();
    p
}

fn names(d: &Discovery) -> Vec<String> {
    d.pairs
        .iter()
        .map(|p| p.rel.display().to_string())
        .collect()
}

#[test]
fn kitti2015_training_and_testing() {
    let r = scratch("kitti2015");
    for n in ["000000", "000001"] {
        touch(&r, &format!("training/image_2/{n}_10.png"));
        touch(&r, &format!("training/image_2/{n}_11.png")); // the second frame: not a pair
        touch(&r, &format!("training/image_3/{n}_10.png"));
        touch(&r, &format!("training/disp_occ_0/{n}_10.png"));
        touch(&r, &format!("training/disp_noc_0/{n}_10.png"));
        touch(&r, &format!("testing/image_2/{n}_10.png"));
        touch(&r, &format!("testing/image_3/{n}_10.png"));
    }
    let d = from_dataset(Dataset::Kitti2015, &r, None).unwrap();
    assert_eq!(
        names(&d),
        [
            "training/image_2/000000_10.png",
            "training/image_2/000001_10.png"
        ]
    );
    let p = &d.pairs[1];
    assert_eq!(p.right, r.join("training/image_3/000001_10.png"));
    assert_eq!(p.scene, "000001_10");
    let gt = p.gt.as_ref().unwrap();
    assert_eq!(gt.disparity, r.join("training/disp_occ_0/000001_10.png"));
    assert_eq!(
        gt.noc,
        Some(NocSource::Disparity(
            r.join("training/disp_noc_0/000001_10.png")
        ))
    );
    let t = from_dataset(Dataset::Kitti2015, &r, Some("testing")).unwrap();
    assert_eq!(t.pairs.len(), 2);
    assert!(t.pairs.iter().all(|p| p.gt.is_none()));
    // The KITTI layout: disp_0/<name>.png.
    let o = Layout::Kitti.outputs(p, Path::new("out"), "png");
    assert_eq!(o.disparity, Path::new("out/disp_0/000001_10.png"));
    assert_eq!(o.time, None);
    // A missing right image is an error naming it.
    std::fs::remove_file(r.join("training/image_3/000000_10.png")).unwrap();
    let e = from_dataset(Dataset::Kitti2015, &r, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("image_3/000000_10.png"), "{e}");
}

#[test]
fn kitti2012_folders() {
    let r = scratch("kitti2012");
    touch(&r, "training/colored_0/000007_10.png");
    touch(&r, "training/colored_1/000007_10.png");
    let d = from_dataset(Dataset::Kitti2012, &r, Some("TRAINING")).unwrap();
    let gt = d.pairs[0].gt.as_ref().unwrap();
    assert_eq!(gt.disparity, r.join("training/disp_occ/000007_10.png"));
    assert_eq!(
        gt.noc,
        Some(NocSource::Disparity(
            r.join("training/disp_noc/000007_10.png")
        ))
    );
}

#[test]
fn middlebury_official_and_great_layouts() {
    let r = scratch("middlebury");
    for s in ["Adirondack", "Jadeplant"] {
        touch(&r, &format!("MiddEval3/trainingH/{s}/im0.png"));
        touch(&r, &format!("MiddEval3/trainingH/{s}/im1.png"));
        touch(&r, &format!("MiddEval3/trainingH/{s}/disp0GT.pfm"));
        touch(&r, &format!("MiddEval3/trainingH/{s}/mask0nocc.png"));
    }
    let d = from_dataset(Dataset::Middlebury, &r, None).unwrap();
    assert_eq!(d.pairs.len(), 2);
    let p = &d.pairs[0];
    assert_eq!(p.scene, "Adirondack");
    let gt = p.gt.as_ref().unwrap();
    assert_eq!(
        gt.disparity,
        r.join("MiddEval3/trainingH/Adirondack/disp0GT.pfm")
    );
    assert_eq!(
        gt.noc,
        Some(NocSource::Mask(
            r.join("MiddEval3/trainingH/Adirondack/mask0nocc.png")
        ))
    );
    // The root may also be the MiddEval3 folder itself.
    assert_eq!(
        from_dataset(Dataset::Middlebury, &r.join("MiddEval3"), None)
            .unwrap()
            .pairs
            .len(),
        2
    );
    // Submission layout.
    let o = Layout::from_name("middlebury", "GREAT")
        .unwrap()
        .outputs(p, Path::new("sub"), "pfm");
    assert_eq!(o.disparity, Path::new("sub/Adirondack/disp0GREAT.pfm"));
    assert_eq!(
        o.time,
        Some(TimeFile::Seconds(PathBuf::from(
            "sub/Adirondack/timeGREAT.txt"
        )))
    );
    assert_eq!(
        TimeFile::Seconds(PathBuf::new()).content(1.23456),
        "1.235\n"
    );
    // GREAT-Stereo's own arrangement: ground truth under training/gt/gt0/.
    let g = scratch("middlebury-great");
    touch(&g, "MiddEval3/training/trainingF/Piano/im0.png");
    touch(&g, "MiddEval3/training/trainingF/Piano/im1.png");
    touch(&g, "MiddEval3/training/gt/gt0/trainingF/Piano/disp0GT.pfm");
    let d = from_dataset(Dataset::Middlebury, &g, Some("trainingF")).unwrap();
    assert_eq!(
        d.pairs[0].gt.as_ref().unwrap().disparity,
        g.join("MiddEval3/training/gt/gt0/trainingF/Piano/disp0GT.pfm")
    );
    let e = from_dataset(Dataset::Middlebury, &g, Some("trainingX"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("trainingX") && e.contains("trainingH"), "{e}");
}

#[test]
fn eth3d_two_view() {
    let r = scratch("eth3d");
    touch(&r, "two_view_training/delivery_area_1l/im0.png");
    touch(&r, "two_view_training/delivery_area_1l/im1.png");
    let d = from_dataset(Dataset::Eth3d, &r, None).unwrap();
    let p = &d.pairs[0];
    let gt = p.gt.as_ref().unwrap();
    assert_eq!(
        gt.disparity,
        r.join("two_view_training_gt/delivery_area_1l/disp0GT.pfm")
    );
    let o = Layout::Eth3d.outputs(p, Path::new("sub"), "pfm");
    assert_eq!(o.disparity, Path::new("sub/delivery_area_1l.pfm"));
    assert_eq!(
        o.time,
        Some(TimeFile::Runtime(PathBuf::from("sub/delivery_area_1l.txt")))
    );
    assert_eq!(o.time.unwrap().content(0.5), "runtime 0.500\n");
    assert!(
        from_dataset(Dataset::Eth3d, &r, Some("test")).is_err(),
        "no test folder"
    );
}

#[test]
fn sceneflow_test_split() {
    let r = scratch("sceneflow");
    for seq in ["A/0000", "B/0001"] {
        touch(&r, &format!("frames_finalpass/TEST/{seq}/left/0006.png"));
        touch(&r, &format!("frames_finalpass/TEST/{seq}/right/0006.png"));
    }
    let d = from_dataset(Dataset::Sceneflow, &r, None).unwrap();
    assert_eq!(d.pairs.len(), 2);
    assert_eq!(
        d.pairs[1].gt.as_ref().unwrap().disparity,
        r.join("disparity/TEST/B/0001/left/0006.pfm")
    );
    assert_eq!(d.pairs[1].scene, "B_0001_0006");
    // The plain layout mirrors the tree below the root.
    let o = Layout::Plain.outputs(&d.pairs[1], Path::new("out"), "npy");
    assert_eq!(
        o.disparity,
        Path::new("out/frames_finalpass/TEST/B/0001/left/0006.npy")
    );
    assert!(from_dataset(Dataset::Sceneflow, &r, Some("cleanpass")).is_err());
}

#[test]
fn missing_and_unknown_roots_and_names() {
    let e = from_dataset(Dataset::Kitti2015, Path::new("/no/such/root"), None).unwrap_err();
    assert!(e.to_string().contains("/no/such/root"), "{e}");
    let e = Dataset::from_name("kitty").unwrap_err().to_string();
    assert!(e.contains("kitty") && e.contains("kitti2015"), "{e}");
    assert_eq!(
        Dataset::from_name("KITTI_2015").unwrap(),
        Dataset::Kitti2015
    );
    let empty = scratch("empty-kitti");
    std::fs::create_dir_all(empty.join("training/image_2")).unwrap();
    let e = from_dataset(Dataset::Kitti2015, &empty, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no kitti2015 training pairs"), "{e}");
}

#[test]
fn globs_pair_in_sorted_order() {
    let r = scratch("globs");
    for s in ["b", "a", "c"] {
        touch(&r, &format!("scenes/{s}/im0.png"));
        touch(&r, &format!("scenes/{s}/im1.png"));
    }
    let l = format!("{}/scenes/*/im0.png", r.display());
    let rr = format!("{}/scenes/*/im1.png", r.display());
    let d = from_globs(&l, &rr).unwrap();
    assert_eq!(names(&d), ["a/im0.png", "b/im0.png", "c/im0.png"]);
    assert_eq!(d.pairs[2].right, r.join("scenes/c/im1.png"));
    // Mirrored below the common folder: a/im0.pfm, ...
    let outs: Vec<PairOutputs> = d
        .pairs
        .iter()
        .map(|p| Layout::Plain.outputs(p, Path::new("o"), "pfm"))
        .collect();
    assert_eq!(outs[0].disparity, Path::new("o/a/im0.pfm"));
    check_unique(&d.pairs, &outs).unwrap();
    // The ETH3D layout keys by scene: unique here too; the KITTI one by file stem: all im0.
    let kitti: Vec<PairOutputs> = d
        .pairs
        .iter()
        .map(|p| Layout::Kitti.outputs(p, Path::new("o"), "png"))
        .collect();
    let e = check_unique(&d.pairs, &kitti).unwrap_err().to_string();
    assert!(
        e.contains("disp_0/im0.png") && e.contains("a/im0.png, b/im0.png, c/im0.png"),
        "{e}"
    );
    // Count mismatch and empty globs, before any work.
    touch(&r, "scenes/d/im0.png");
    let e = from_globs(&l, &rr).unwrap_err().to_string();
    assert!(e.contains("4 files") && e.contains("right glob 3"), "{e}");
    let e = from_globs(&format!("{}/none/*.png", r.display()), &rr)
        .unwrap_err()
        .to_string();
    assert!(e.contains("matches no file") && e.contains("none"), "{e}");
    let e = from_globs("[", &rr).unwrap_err().to_string();
    assert!(e.contains("bad glob"), "{e}");
}

#[test]
fn folders_pair_by_name_and_report_the_rest() {
    let r = scratch("folders");
    touch(&r, "L/a.png");
    touch(&r, "L/b.png");
    touch(&r, "L/notes.txt");
    touch(&r, "R/a.png");
    touch(&r, "R/c.png");
    let d = from_folders(&r.join("L"), &r.join("R")).unwrap();
    assert_eq!(names(&d), ["a.png"]);
    assert_eq!(d.left_only, ["b.png"]);
    assert_eq!(d.right_only, ["c.png"]);
    assert_eq!(d.not_images, [r.join("L/notes.txt")]);
    let e = from_folders(&r.join("L"), &r.join("nope"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("right folder") && e.contains("nope"), "{e}");
}

/// Every pair lands in exactly one shard, and the shards are even.
#[test]
fn shards_cover_every_pair_exactly_once() {
    let items: Vec<usize> = (0..23).collect();
    for n in [1, 2, 3, 5, 23, 40] {
        let mut seen = vec![0; items.len()];
        for i in 0..n {
            let s = shard(&items, &format!("{i}/{n}")).unwrap();
            assert!(s.len() <= items.len().div_ceil(n));
            for k in s {
                seen[k] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 1), "n = {n}: {seen:?}");
    }
    for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
        let e = shard(&items, bad).unwrap_err().to_string();
        assert!(e.contains(bad), "{e}");
    }
}

#[test]
fn layouts_fix_their_formats() {
    assert_eq!(Layout::Plain.format(None).unwrap(), "pfm");
    assert_eq!(Layout::Plain.format(Some("NPY")).unwrap(), "npy");
    assert_eq!(Layout::Kitti.format(None).unwrap(), "png");
    let e = Layout::Kitti.format(Some("pfm")).unwrap_err().to_string();
    assert!(e.contains("kitti") && e.contains(".png"), "{e}");
    assert!(Layout::from_name("middlebury", "my method").is_err());
    assert!(Layout::from_name("flat", "x").is_err());
}
