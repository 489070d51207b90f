//! The metrics on hand-made maps whose scores are worked out by hand in the comments.

use great_data::metrics::{score, score_files, Counts, Scores, Validity};
use great_data::{GroundTruth, NocSource};
use great_tensor::Tensor;
use std::path::PathBuf;

fn map(w: usize, v: &[f32]) -> Tensor {
    Tensor::new(&[v.len() / w, w], v.to_vec()).unwrap()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * b.abs().max(1.0)
}

#[track_caller]
fn assert_scores(s: &Scores, pixels: u64, epe: f64, d1: f64, bad: [f64; 5]) {
    assert_eq!(s.pixels, pixels, "{s:?}");
    assert!(close(s.epe, epe), "epe {} vs {epe}", s.epe);
    assert!(close(s.d1, d1), "d1 {} vs {d1}", s.d1);
    for (k, (a, b)) in s.bad.iter().zip(bad).enumerate() {
        assert!(close(*a, b), "bad[{k}] {a} vs {b}");
    }
}

/// gt = 10, 20, 100, 50 (one row), errors 0.25, 1.5, 4.0 (4% of 100: not D1), 3.5 (7% of 50:
/// D1). EPE = (0.25 + 1.5 + 4 + 3.5) / 4 = 2.3125; D1 = 1/4; > 0.5: 3/4; > 1: 3/4; > 2: 2/4;
/// > 3: 2/4; > 4: 0/4 (4.0 is not > 4).
#[test]
fn epe_d1_and_bad_pixels_by_hand() {
    let gt = map(4, &[10.0, 20.0, 100.0, 50.0]);
    let pred = map(4, &[10.25, 18.5, 104.0, 53.5]);
    let c = score(&pred, &gt, Validity::default(), None);
    assert_scores(
        &c.all.scores().unwrap(),
        4,
        2.3125,
        25.0,
        [75.0, 75.0, 50.0, 50.0, 0.0],
    );
    assert!(c.noc.is_none());
}

/// Invalid ground truth is left out: inf, NaN (PFM), 0 when zero_is_invalid (KITTI PNG), and
/// |gt| >= max_gt. Only the pixel with gt 5 (error 1) and gt 0 (error 2, PFM) remain.
#[test]
fn invalid_ground_truth_is_left_out() {
    let gt = map(5, &[5.0, f32::INFINITY, f32::NAN, 0.0, 200.0]);
    let pred = map(5, &[6.0, 1.0, 1.0, 2.0, 1.0]);
    let pfm = score(
        &pred,
        &gt,
        Validity {
            zero_is_invalid: false,
            max_gt: Some(192.0),
        },
        None,
    );
    // errors 1 and 2: EPE 1.5, > 0.5: 2/2, > 1: 1/2 (1.0 is not > 1), > 2: 0.
    assert_scores(
        &pfm.all.scores().unwrap(),
        2,
        1.5,
        0.0,
        [100.0, 50.0, 0.0, 0.0, 0.0],
    );
    let png = score(
        &pred,
        &gt,
        Validity {
            zero_is_invalid: true,
            max_gt: None,
        },
        None,
    );
    // pixels 5 (err 1) and 200 (err 199: D1, bad everywhere): EPE 100.
    assert_scores(
        &png.all.scores().unwrap(),
        2,
        100.0,
        50.0,
        [100.0, 50.0, 50.0, 50.0, 50.0],
    );
}

/// The non-occluded region is a subset; a non-finite prediction is an infinite error.
#[test]
fn non_occluded_region_and_non_finite_predictions() {
    let gt = map(3, &[10.0, 10.0, 10.0]);
    let pred = map(3, &[10.0, f32::NAN, 13.0]);
    let noc = [true, false, true];
    let c = score(&pred, &gt, Validity::default(), Some(&noc));
    let all = c.all.scores().unwrap();
    assert_eq!(all.pixels, 3);
    assert!(all.epe.is_infinite());
    // errors 0, inf, 3: > 2 px: 2 of 3; > 4 px: only the NaN.
    assert!(close(all.bad[2], 200.0 / 3.0), "{all:?}");
    assert!(close(all.bad[4], 100.0 / 3.0), "{all:?}");
    // noc: errors 0 and 3: EPE 1.5; 3 > 3 is false, so bad-3 0 and D1 0; bad-2 50.
    assert_scores(
        &c.noc.unwrap().scores().unwrap(),
        2,
        1.5,
        0.0,
        [50.0, 50.0, 50.0, 0.0, 0.0],
    );
}

/// Mean over pairs weighs each pair the same; pooling weighs each pixel the same.
#[test]
fn mean_and_pooled_differ_as_defined() {
    // Pair A: 1 pixel, error 4. Pair B: 3 pixels, error 0.
    let mut a = Counts::default();
    a.add(14.0, 10.0);
    let mut b = Counts::default();
    for _ in 0..3 {
        b.add(10.0, 10.0);
    }
    let mean = Scores::mean(&[a.scores().unwrap(), b.scores().unwrap()]).unwrap();
    assert!(close(mean.epe, 2.0) && close(mean.bad[3], 50.0), "{mean:?}");
    let mut pooled = a;
    pooled.merge(&b);
    let p = pooled.scores().unwrap();
    assert!(close(p.epe, 1.0) && close(p.bad[3], 25.0), "{p:?}");
    assert_eq!(Counts::default().scores(), None);
}

fn scratch(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("great-data")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn kitti_png(path: &std::path::Path, w: u32, v: &[u16]) {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        w,
        v.len() as u32 / w,
        v.to_vec(),
    )
    .unwrap();
    img.save(path).unwrap();
}

/// From files: a KITTI PNG ground truth (0 invalid) with a disp_noc PNG, a PFM prediction.
#[test]
fn score_files_reads_kitti_png_and_disp_noc() {
    let d = scratch("files");
    // gt 1, 2, invalid, 4 px (x256); noc: only the first two.
    kitti_png(&d.join("occ.png"), 4, &[256, 512, 0, 1024]);
    kitti_png(&d.join("noc.png"), 4, &[256, 512, 0, 0]);
    let pred = map(4, &[1.0, 3.0, 9.0, 4.5]);
    great_io::write_pfm(d.join("pred.pfm"), &pred).unwrap();
    let gt = GroundTruth {
        disparity: d.join("occ.png"),
        noc: Some(NocSource::Disparity(d.join("noc.png"))),
    };
    let c = score_files(&d.join("pred.pfm"), &gt, None).unwrap();
    // all: errors 0, 1, 0.5 -> EPE 0.5; > 0.5: 1/3 (0.5 is not > 0.5).
    assert_scores(
        &c.all.scores().unwrap(),
        3,
        0.5,
        0.0,
        [100.0 / 3.0, 0.0, 0.0, 0.0, 0.0],
    );
    // noc: errors 0, 1 -> EPE 0.5; > 0.5: 1/2.
    assert_scores(
        &c.noc.unwrap().scores().unwrap(),
        2,
        0.5,
        0.0,
        [50.0, 0.0, 0.0, 0.0, 0.0],
    );
    // A prediction of another size is an error naming both files.
    great_io::write_pfm(d.join("small.pfm"), &map(2, &[1.0, 2.0])).unwrap();
    let e = score_files(&d.join("small.pfm"), &gt, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("small.pfm") && e.contains("occ.png") && e.contains("2x1") && e.contains("4x1"),
        "{e}"
    );
    // A missing ground truth names the file.
    let missing = GroundTruth {
        disparity: d.join("none.pfm"),
        noc: None,
    };
    let e = score_files(&d.join("pred.pfm"), &missing, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.pfm"), "{e}");
}
