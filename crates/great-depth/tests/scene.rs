//! A synthetic scene with closed-form answers: a fronto-parallel background plane at 10 m and
//! a box at 2.5 m in front of it, seen by a rectified pair with fx = 100 px, B = 0.5 m.
//! Background disparity 5 px, box 20 px.

use great_depth::*;
use great_tensor::Tensor;
use std::path::Path;

const W: usize = 64;
const H: usize = 24;
const FX: f64 = 100.0;
const B: f64 = 0.5;
const D_BACK: f32 = 5.0;
const D_BOX: f32 = 20.0;
/// The box in the left image: columns X0..X1, rows Y0..Y1.
const X0: usize = 30;
const X1: usize = 50;
const Y0: usize = 6;
const Y1: usize = 18;

fn calib() -> Calibration {
    Calibration {
        fx: FX,
        fy: FX,
        cx: 31.5,
        cy: 11.5,
        baseline: B,
        doffs: 0.0,
        size: None,
    }
}

fn in_box(u: usize, v: usize) -> bool {
    (X0..X1).contains(&u) && (Y0..Y1).contains(&v)
}

/// The exact left-view disparity.
fn left_disp() -> Tensor {
    Tensor::from_fn(
        &[H, W],
        |i| if in_box(i % W, i / W) { D_BOX } else { D_BACK },
    )
}

/// The exact right-view disparity: the box appears D_BOX px further left.
fn right_disp() -> Tensor {
    Tensor::from_fn(&[H, W], |i| {
        let (u, v) = (i % W, i / W);
        let box_r =
            (X0 - D_BOX as usize..X1 - D_BOX as usize).contains(&u) && (Y0..Y1).contains(&v);
        if box_r {
            D_BOX
        } else {
            D_BACK
        }
    })
}

fn left_image() -> Tensor {
    Tensor::from_fn(&[1, 3, H, W], |i| ((i * 37) % 256) as f32)
}

#[test]
fn depth_is_fx_b_over_d() {
    let z = depth_map(&left_disp(), &calib()).unwrap();
    for v in 0..H {
        for u in 0..W {
            let want = if in_box(u, v) { 2.5 } else { 10.0 };
            assert_eq!(z.data()[v * W + u], want, "({u}, {v})");
        }
    }
    // d + doffs <= 0 has no depth.
    let d = Tensor::new(&[1, 4], vec![0.0, -1.0, f32::NAN, 2.0]).unwrap();
    let c = Calibration {
        doffs: 0.5,
        ..calib()
    };
    let z = depth_map(&d, &c).unwrap();
    assert_eq!(z.data()[0], (FX * B / 0.5) as f32, "doffs moves the zero");
    assert!(z.data()[1].is_infinite() && z.data()[2].is_infinite());
    assert_eq!(z.data()[3], (FX * B / 2.5) as f32);
}

/// A strict reader of the PLY this crate writes: exact header, exact byte count.
fn read_ply(bytes: &[u8]) -> Vec<([f32; 3], [u8; 3])> {
    let end = b"end_header\n";
    let at = bytes
        .windows(end.len())
        .position(|w| w == end)
        .expect("end_header")
        + end.len();
    let header = std::str::from_utf8(&bytes[..at]).unwrap();
    let lines: Vec<&str> = header.lines().collect();
    assert_eq!(lines[0], "ply");
    assert_eq!(lines[1], "format binary_little_endian 1.0");
    let rest: Vec<&str> = lines
        .iter()
        .copied()
        .filter(|l| !l.starts_with("comment"))
        .collect();
    let n: usize = rest[2]
        .strip_prefix("element vertex ")
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(
        &rest[3..],
        [
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "end_header"
        ]
    );
    let body = &bytes[at..];
    assert_eq!(body.len(), 15 * n, "vertex data");
    body.chunks_exact(15)
        .map(|c| {
            let f =
                |k: usize| f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]]);
            ([f(0), f(1), f(2)], [c[12], c[13], c[14]])
        })
        .collect()
}

#[test]
fn point_cloud_matches_the_closed_form() {
    let img = left_image();
    let pts = point_cloud(&left_disp(), &img, &calib(), None).unwrap();
    assert_eq!(pts.len(), W * H);
    let ply = read_ply(&encode_ply(&pts));
    assert_eq!(ply.len(), W * H);
    for (i, (xyz, rgb)) in ply.iter().enumerate() {
        let (u, v) = (i % W, i / W);
        let z = if in_box(u, v) { 2.5 } else { 10.0 };
        let want = [
            ((u as f64 - 31.5) * z / FX) as f32,
            ((v as f64 - 11.5) * z / FX) as f32,
            z as f32,
        ];
        assert_eq!(*xyz, want, "pixel ({u}, {v})");
        let c = |k: usize| img.data()[k * H * W + i] as u8;
        assert_eq!(*rgb, [c(0), c(1), c(2)]);
    }
    // The box's corner pixel (30, 6): x = -1.5 * 2.5 / 100, y = -5.5 * 2.5 / 100.
    let corner = ply[Y0 * W + X0].0;
    assert_eq!(corner, [-0.0375, -0.1375, 2.5]);
    // --max-depth 5 keeps the box only.
    let near = point_cloud(&left_disp(), &img, &calib(), Some(5.0)).unwrap();
    assert_eq!(near.len(), (X1 - X0) * (Y1 - Y0));
    assert!(near.iter().all(|p| p.z == 2.5));
    // Invalid disparities are skipped.
    let mut d = left_disp();
    d.data_mut()[0] = f32::NAN;
    d.data_mut()[1] = -3.0;
    assert_eq!(
        point_cloud(&d, &img, &calib(), None).unwrap().len(),
        W * H - 2
    );
    assert!(point_cloud(&d, &Tensor::zeros(&[1, 3, H, W + 1]), &calib(), None).is_err());
}

/// Fed the exact maps, the check marks the band the box hides from the right camera (15 px
/// left of the box, its rows) and the 5 px the right camera does not see at the left edge,
/// nothing else.
#[test]
fn lr_check_marks_the_occluded_band_and_nothing_else() {
    let c = lr_check(&left_disp(), &right_disp(), 1.0).unwrap();
    let band = (D_BOX - D_BACK) as usize;
    for v in 0..H {
        for u in 0..W {
            let i = v * W + u;
            let occluded = (Y0..Y1).contains(&v) && (X0 - band..X0).contains(&u);
            let out_of_view = u < D_BACK as usize;
            assert_eq!(
                c.valid[i],
                !(occluded || out_of_view),
                "({u}, {v}) diff {}",
                c.difference[i]
            );
            if occluded {
                assert_eq!(c.difference[i], D_BOX - D_BACK);
            } else if out_of_view {
                assert!(c.difference[i].is_infinite() && c.confidence[i] == 0.0);
            } else {
                assert_eq!((c.difference[i], c.confidence[i]), (0.0, 1.0));
            }
        }
    }
    let invalid = c.valid.iter().filter(|v| !**v).count();
    assert_eq!(invalid, (Y1 - Y0) * band + H * D_BACK as usize);
    // A disagreement within the threshold passes with lower confidence.
    let mut r = right_disp();
    r.data_mut()[3 * W + 20] += 0.5; // the right pixel that left (25, 3) looks up
    let c = lr_check(&left_disp(), &r, 1.0).unwrap();
    assert!(c.valid[3 * W + 25]);
    assert!((c.confidence[3 * W + 25] - (-0.5f32).exp()).abs() < 1e-6);
    assert!(lr_check(&left_disp(), &Tensor::zeros(&[H, W - 1]), 1.0).is_err());
}

#[test]
fn flipping_twice_is_the_identity_and_swaps_columns() {
    let t = Tensor::from_fn(&[1, 3, 2, 5], |i| i as f32);
    let f = flip_horizontal(&t);
    assert_eq!(&f.data()[..5], &[4.0, 3.0, 2.0, 1.0, 0.0]);
    assert_eq!(flip_horizontal(&f), t);
}

#[test]
fn calibration_files() {
    let p = Path::new("calib.txt");
    let mb = "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\ncam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\ndoffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\n";
    let c = Calibration::parse(mb, p).unwrap();
    assert_eq!(
        (c.fx, c.fy, c.cx, c.cy, c.doffs),
        (3997.684, 3997.684, 1176.728, 1011.728, 131.111)
    );
    assert!((c.baseline - 0.193001).abs() < 1e-12, "mm -> m");
    assert_eq!(c.size, Some((2964, 1988)));
    assert!(c.check_size(p, 2964, 1988).is_ok());
    let e = c.check_size(p, 1482, 994).unwrap_err().to_string();
    assert!(e.contains("2964x1988") && e.contains("1482x994"), "{e}");
    // Middlebury: depth = f B / (d + doffs).
    assert!((c.depth(100.0).unwrap() - 3997.684 * 0.193001 / 231.111).abs() < 1e-9);

    let kitti = "calib_time: 09-Jan-2012 13:57:47\nP_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\nP_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03\n";
    let c = Calibration::parse(kitti, p).unwrap();
    assert_eq!(
        (c.fx, c.cx, c.cy, c.doffs),
        (721.5377, 609.5593, 172.854, 0.0)
    );
    assert!((c.baseline - (44.85728 + 339.5242) / 721.5377).abs() < 1e-12);
    assert!(
        (c.baseline - 0.5327).abs() < 1e-3,
        "the KITTI baseline is about 0.54 m"
    );

    let c =
        Calibration::parse("# fx cx cy baseline\n718.856 607.1928 185.2157 0.5371\n", p).unwrap();
    assert_eq!(
        (c.fx, c.fy, c.cx, c.cy, c.baseline, c.doffs),
        (718.856, 718.856, 607.1928, 185.2157, 0.5371, 0.0)
    );

    let bad: [(&str, &[&str]); 8] = [
        (
            "cam0=[1 0 2; 0 1 3]\nbaseline=10\n",
            &["Middlebury", "cam0 has 6 numbers"],
        ),
        (
            "cam0=[1 0 2; 0 1 3; 0 0 1]\n",
            &["Middlebury", "no `baseline=`"],
        ),
        (
            "cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=ten\n",
            &["baseline", "\"ten\" is not a number"],
        ),
        (
            "cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=-10\n",
            &["baseline must be a positive number"],
        ),
        (
            "P_rect_02: 1 2 3\nP_rect_03: 1 2 3 4 5 6 7 8 9 10 11 12\n",
            &["KITTI", "P_rect_02 has 3 numbers"],
        ),
        (
            "P_rect_02: 1 0 0 0 0 1 0 0 0 0 1 0\n",
            &["KITTI", "no `P_rect_03:`"],
        ),
        ("718 607 185\n", &["plain", "expected 4 numbers"]),
        (
            "hello world\nsecond line\n",
            &["not a calibration file we know"],
        ),
    ];
    for (text, words) in bad {
        let e = Calibration::parse(text, p).unwrap_err().to_string();
        assert!(e.contains("calib.txt"), "{e}");
        for w in words {
            assert!(e.contains(w), "{text:?}: {e}");
        }
    }
    let e = Calibration::from_file(Path::new("/no/such/calib.txt"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/no/such/calib.txt"), "{e}");
}
