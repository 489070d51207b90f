//! Every fast path against its plain reference on awkward shapes (odd sizes, channels
//! that are not multiples of 8, batch 2, stride 2 on odd input, padding, groups), with
//! fixed seeds. Where the fast path writes into a buffer we NaN-poison it first; every
//! output is also checked for NaN so an element nobody wrote cannot pass.

use great_kernels::{self as k, reference as r, Conv2dParams, Conv3dParams, Tensor};
use great_tensor::testing::{assert_close, nan_poisoned, Rng, FAST_VS_REFERENCE};

/// (n, c, h, w, o, kh, kw, stride, pad, dilation, groups, bias)
type Conv2dCase = (
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    (usize, usize),
    (usize, usize),
    usize,
    usize,
    bool,
);
/// (n, c, d, h, w, o, kernel, stride, pad)
type Conv3dCase = (
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    (usize, usize, usize),
    (usize, usize, usize),
    (usize, usize, usize),
);

/// Whether two tensors hold the same bits, element by element.
fn same_bits(a: &Tensor, b: &Tensor) -> bool {
    a.shape() == b.shape()
        && a.data()
            .iter()
            .zip(b.data())
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

fn no_nan(name: &str, t: &Tensor) {
    assert!(
        t.data().iter().all(|v| v.is_finite()),
        "{name}: non-finite output"
    );
}

fn check(name: &str, fast: &Tensor, reference: &Tensor) {
    no_nan(name, fast);
    assert_close(name, fast, reference, FAST_VS_REFERENCE);
}

#[test]
fn conv2d_fast_matches_reference() {
    let mut rng = Rng::new(11);
    // (n, c, h, w, o, kh, kw, stride, pad, dil, groups, bias)
    let cases: &[Conv2dCase] = &[
        (2, 5, 9, 11, 7, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 3, 13, 10, 9, 3, 3, (2, 2), (1, 1), 1, 1, false),
        (1, 3, 17, 15, 8, 7, 7, (2, 2), (3, 3), 1, 1, true),
        (2, 13, 7, 9, 11, 1, 1, (1, 1), (0, 0), 1, 1, true),
        (1, 12, 7, 9, 6, 1, 1, (2, 2), (0, 0), 1, 1, false),
        (1, 6, 8, 13, 5, 1, 5, (1, 1), (0, 2), 1, 1, true),
        (1, 6, 13, 8, 5, 5, 1, (1, 1), (2, 0), 1, 1, true),
        (2, 12, 9, 7, 20, 3, 3, (1, 1), (1, 1), 1, 4, true),
        (2, 17, 11, 13, 17, 3, 3, (1, 1), (1, 1), 1, 17, true),
        (1, 19, 12, 9, 19, 5, 5, (2, 2), (2, 2), 1, 19, false),
        (1, 10, 15, 14, 10, 7, 7, (1, 1), (3, 3), 1, 10, true),
        (1, 9, 13, 11, 9, 3, 3, (1, 1), (2, 2), 2, 9, true),
        (1, 7, 14, 13, 6, 3, 3, (1, 1), (2, 2), 2, 1, true),
        (1, 4, 5, 6, 3, 3, 3, (3, 2), (0, 1), 1, 1, true),
        // A patch matrix larger than one tile: several row blocks per plane.
        (1, 40, 33, 70, 9, 5, 5, (1, 1), (2, 2), 1, 1, true),
        // >= 64 output channels per group: the untransposed GEMM of the im2col path.
        (2, 5, 7, 9, 70, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 6, 9, 8, 130, 3, 3, (2, 1), (1, 0), 1, 2, true),
        // Winograd F(2x2, 3x3): odd sizes (clipped 2x2 blocks), N = 2, a 1x1 image, no
        // bias, and more tiles than one work block (20 x 35 = 700 > 256).
        (2, 24, 7, 9, 20, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 16, 1, 1, 16, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (3, 16, 5, 3, 17, 3, 3, (1, 1), (1, 1), 1, 1, false),
        (1, 33, 12, 17, 70, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 64, 40, 70, 64, 3, 3, (1, 1), (1, 1), 1, 1, true),
        // One or two output channels (the disparity / flow heads): the few-outputs path,
        // padded and unpadded, a 1-pixel-wide image; stride 2 and dilation 2 stay im2col.
        (2, 40, 9, 70, 1, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 17, 6, 33, 2, 5, 3, (1, 1), (2, 0), 1, 1, false),
        (1, 5, 4, 1, 2, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 6, 9, 12, 1, 3, 3, (2, 2), (1, 1), 1, 1, true),
        (1, 6, 9, 12, 2, 3, 3, (1, 1), (2, 2), 2, 1, true),
        // Output channels in 8s and rows of 16+ outputs, 3x3 and 5x5 with padding k/2: the
        // direct 2-D path at AVX-512. Stride 2 on even and odd widths (the last vector
        // moved back; the permuted loads' far half past the row), 3 input channels (the
        // stems), one output row, two images and three blocks of 8, 5x5 at strides 1 and 2
        // (both edges masked), a 3x3 stride-1 layer Winograd does not take (c < 16); a
        // 7x7 of the same kind stays im2col.
        (1, 3, 9, 64, 8, 3, 3, (2, 2), (1, 1), 1, 1, true),
        (2, 5, 7, 45, 24, 3, 3, (2, 2), (1, 1), 1, 1, false),
        (1, 3, 1, 33, 8, 3, 3, (2, 2), (1, 1), 1, 1, true),
        (1, 3, 11, 37, 16, 7, 7, (1, 1), (3, 3), 1, 1, true),
        (1, 9, 6, 21, 16, 5, 5, (1, 1), (2, 2), 1, 1, true),
        (1, 9, 1, 16, 8, 5, 5, (1, 1), (2, 2), 1, 1, false),
        (1, 4, 10, 35, 8, 5, 5, (2, 2), (2, 2), 1, 1, false),
        (2, 7, 5, 19, 8, 3, 3, (1, 1), (1, 1), 1, 1, true),
        (1, 20, 6, 66, 32, 3, 3, (2, 2), (1, 1), 1, 1, true),
    ];
    for (i, &(n, c, h, w, o, kh, kw, s, p, d, g, b)) in cases.iter().enumerate() {
        let x = rng.tensor(&[n, c, h, w]);
        let wt = rng.tensor(&[o, c / g, kh, kw]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let bias = b.then_some(&bias[..]);
        let prm = Conv2dParams::hw(s, p).dilation(d).groups(g);
        let slow = r::conv2d(&x, &wt, bias, &prm).unwrap();
        let mut fast = nan_poisoned(slow.shape());
        k::conv2d_into(&x, &wt, bias, &prm, &mut fast).unwrap();
        check(&format!("conv2d case {i} {prm:?}"), &fast, &slow);
        let expect = if g == c && g == o {
            k::ConvStrategy::Depthwise
        } else if (kh, kw, s, p, g) == (1, 1, (1, 1), (0, 0), 1) {
            k::ConvStrategy::Pointwise
        } else if o <= 2 && s == (1, 1) && d == 1 && g == 1 {
            k::ConvStrategy::FewOutputs
        } else if (kh, kw, s, p, d, g) == (3, 3, (1, 1), (1, 1), 1, 1) && c >= 16 && o >= 16 {
            k::ConvStrategy::Winograd3x3
        } else if k::Isa::current() >= k::Isa::Avx512
            && kh == kw
            && matches!(kh, 3 | 5)
            && p == (kh / 2, kh / 2)
            && s.0 == s.1
            && matches!(s.0, 1 | 2)
            && d == 1
            && g == 1
            && o % 8 == 0
            && (w + 2 * p.1 - kw) / s.1 + 1 >= 16
        {
            k::ConvStrategy::Direct2d
        } else {
            k::ConvStrategy::Im2colGemm
        };
        assert_eq!(
            k::conv2d_strategy(&x, &wt, &prm).unwrap(),
            expect,
            "case {i}"
        );
    }
}

#[test]
fn conv3d_fast_matches_reference() {
    let mut rng = Rng::new(12);
    // (n, c, d, h, w, o, k, stride, pad)
    let cases: &[Conv3dCase] = &[
        (2, 5, 6, 7, 9, 7, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (1, 3, 7, 9, 11, 6, (3, 3, 3), (2, 2, 2), (1, 1, 1)),
        (1, 6, 5, 8, 7, 5, (1, 3, 3), (1, 1, 1), (0, 1, 1)),
        (1, 4, 3, 9, 10, 3, (1, 5, 5), (1, 1, 1), (0, 2, 2)),
        (2, 9, 4, 5, 6, 11, (1, 1, 1), (1, 1, 1), (0, 0, 0)),
        (1, 5, 5, 5, 7, 4, (3, 3, 3), (1, 2, 1), (0, 1, 2)),
        (1, 20, 4, 30, 60, 3, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (1, 3, 3, 5, 6, 67, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        // Output channels in 8s and rows of 16+ columns: the direct path at AVX-512 (one
        // vector with both edges; a last vector moved back over the one before; one
        // output depth and row, all edges; two images, two and three blocks of 8).
        (1, 8, 4, 5, 16, 8, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (1, 8, 4, 5, 18, 8, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (2, 5, 3, 6, 37, 16, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (1, 3, 1, 1, 20, 8, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (1, 17, 5, 9, 50, 24, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        // One or two outputs at stride 1: the few-output path (the classifier's 8 -> 1;
        // depth edges, one depth, 1x3x3 and 5x3x3 kernels, unpadded depth).
        (1, 8, 6, 7, 40, 1, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (2, 3, 1, 5, 9, 2, (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        (1, 4, 7, 6, 11, 1, (5, 3, 3), (1, 1, 1), (2, 1, 0)),
        (1, 5, 4, 3, 8, 2, (3, 1, 3), (1, 1, 1), (0, 0, 1)),
        // 3x3x3 at stride 2, output channels in 8s, rows of 16+ outputs: the direct 2-D
        // kernel's rows over (channel, kernel depth, kernel row) at AVX-512 (odd sizes,
        // one output depth and row, two images, three blocks of 8).
        (1, 8, 6, 9, 40, 16, (3, 3, 3), (2, 2, 2), (1, 1, 1)),
        (2, 5, 5, 4, 33, 8, (3, 3, 3), (2, 2, 2), (1, 1, 1)),
        (1, 3, 1, 1, 35, 24, (3, 3, 3), (2, 2, 2), (1, 1, 1)),
    ];
    for (i, &(n, c, d, h, w, o, kk, s, p)) in cases.iter().enumerate() {
        let x = rng.tensor(&[n, c, d, h, w]);
        let wt = rng.tensor(&[o, c, kk.0, kk.1, kk.2]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let prm = Conv3dParams {
            stride: s,
            padding: p,
        };
        let direct = kk == (3, 3, 3)
            && s == (1, 1, 1)
            && p == (1, 1, 1)
            && o % 8 == 0
            && w >= 16
            && c <= 64
            && k::Isa::current() >= k::Isa::Avx512;
        assert_eq!(
            k::conv3d_strategy(&x, &wt, &prm).unwrap() == k::ConvStrategy::Direct3d,
            direct,
            "conv3d case {i}"
        );
        assert_eq!(
            k::conv3d_strategy(&x, &wt, &prm).unwrap() == k::ConvStrategy::FewOutputs,
            o <= 2 && s == (1, 1, 1),
            "conv3d case {i}"
        );
        let direct_s2 = kk == (3, 3, 3)
            && s == (2, 2, 2)
            && p == (1, 1, 1)
            && o % 8 == 0
            && (w - 1) / 2 + 1 >= 16
            && k::Isa::current() >= k::Isa::Avx512;
        assert_eq!(
            k::conv3d_strategy(&x, &wt, &prm).unwrap() == k::ConvStrategy::Direct2d,
            direct_s2,
            "conv3d case {i}"
        );
        for b in [Some(&bias[..]), None] {
            let slow = r::conv3d(&x, &wt, b, &prm).unwrap();
            let mut fast = nan_poisoned(slow.shape());
            k::conv3d_into(&x, &wt, b, &prm, &mut fast).unwrap();
            check(
                &format!("conv3d case {i} {prm:?} bias {}", b.is_some()),
                &fast,
                &slow,
            );
        }
    }
}

#[test]
fn conv_transpose_fast_matches_reference() {
    let mut rng = Rng::new(13);
    // 2-D: (n, c, h, w, o, k, s, p)
    for (i, &(n, c, h, w, o, kk, s, p)) in [
        (2, 5, 6, 7, 3, (4, 4), (2, 2), (1, 1)),
        (1, 9, 5, 9, 10, (4, 4), (2, 2), (1, 1)),
        (1, 4, 5, 4, 3, (3, 3), (2, 2), (1, 1)),
        (1, 3, 4, 5, 2, (3, 2), (1, 3), (0, 1)),
        (1, 3, 3, 4, 5, (2, 5), (3, 2), (2, 1)),
        // Kernel 4, stride 2, padding 1, outputs in 8s, rows of 16+ inputs: the direct
        // path at AVX-512 (a last vector moved back; one row; two images, two blocks).
        (1, 6, 3, 37, 8, (4, 4), (2, 2), (1, 1)),
        (2, 3, 1, 16, 16, (4, 4), (2, 2), (1, 1)),
        (1, 17, 4, 20, 16, (4, 4), (2, 2), (1, 1)),
    ]
    .iter()
    .enumerate()
    {
        let x = rng.tensor(&[n, c, h, w]);
        let wt = rng.tensor(&[c, o, kk.0, kk.1]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let direct = (kk, s, p) == ((4, 4), (2, 2), (1, 1))
            && o % 8 == 0
            && w >= 16
            && k::Isa::current() >= k::Isa::Avx512;
        assert_eq!(
            k::conv_transpose2d_is_direct(&x, &wt, s, p).unwrap(),
            direct,
            "conv_transpose2d case {i}"
        );
        for b in [Some(&bias[..]), None] {
            let slow = r::conv_transpose2d(&x, &wt, b, s, p).unwrap();
            let mut fast = nan_poisoned(slow.shape());
            k::conv_transpose2d_into(&x, &wt, b, s, p, &mut fast).unwrap();
            check(&format!("conv_transpose2d case {i}"), &fast, &slow);
        }
    }
    // 3-D: (n, c, d, h, w, o, k, s, p)
    for (i, &(n, c, d, h, w, o, kk, s, p)) in [
        (2, 5, 3, 4, 5, 3, (4, 4, 4), (2, 2, 2), (1, 1, 1)),
        (1, 12, 3, 5, 7, 9, (4, 4, 4), (2, 2, 2), (1, 1, 1)),
        (1, 3, 2, 3, 4, 2, (3, 4, 2), (2, 1, 3), (1, 0, 0)),
        // The direct path (the hourglasses' conv*_up): odd sizes, one depth and row, two
        // images and blocks.
        (1, 6, 3, 5, 21, 8, (4, 4, 4), (2, 2, 2), (1, 1, 1)),
        (2, 4, 1, 1, 16, 16, (4, 4, 4), (2, 2, 2), (1, 1, 1)),
    ]
    .iter()
    .enumerate()
    {
        let x = rng.tensor(&[n, c, d, h, w]);
        let wt = rng.tensor(&[c, o, kk.0, kk.1, kk.2]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let direct = (kk, s, p) == ((4, 4, 4), (2, 2, 2), (1, 1, 1))
            && o % 8 == 0
            && w >= 16
            && k::Isa::current() >= k::Isa::Avx512;
        assert_eq!(
            k::conv_transpose3d_is_direct(&x, &wt, s, p).unwrap(),
            direct,
            "conv_transpose3d case {i}"
        );
        for b in [Some(&bias[..]), None] {
            let slow = r::conv_transpose3d(&x, &wt, b, s, p).unwrap();
            let mut fast = nan_poisoned(slow.shape());
            k::conv_transpose3d_into(&x, &wt, b, s, p, &mut fast).unwrap();
            check(&format!("conv_transpose3d case {i}"), &fast, &slow);
        }
    }
}

#[test]
fn linear_and_matmul_fast_match_reference() {
    let mut rng = Rng::new(14);
    let x = rng.tensor(&[2, 7, 13]);
    let w = rng.tensor(&[9, 13]);
    let b: Vec<f32> = (0..9).map(|_| rng.uniform()).collect();
    check(
        "linear",
        &k::linear(&x, &w, Some(&b)).unwrap(),
        &r::linear(&x, &w, Some(&b)).unwrap(),
    );
    check(
        "linear no bias",
        &k::linear(&x, &w, None).unwrap(),
        &r::linear(&x, &w, None).unwrap(),
    );
    // (a shape, b shape, trans_b)
    let cases: &[(&[usize], &[usize], bool)] = &[
        (&[3, 7, 5], &[3, 5, 9], false),
        (&[3, 7, 5], &[3, 9, 5], true),
        (&[1, 7, 5], &[4, 5, 9], false),
        (&[4, 7, 5], &[1, 9, 5], true),
        (&[7, 5], &[5, 9], false),
        (&[7, 5], &[2, 9, 5], true),
        // Large enough that sgemm splits over rayon (columns, then rows).
        (&[70, 130], &[130, 300], false),
        (&[300, 130], &[70, 130], true),
    ];
    for (i, &(sa, sb, t)) in cases.iter().enumerate() {
        let a = rng.tensor(sa);
        let bb = rng.tensor(sb);
        check(
            &format!("matmul case {i}"),
            &k::matmul(&a, &bb, t).unwrap(),
            &r::matmul(&a, &bb, t).unwrap(),
        );
    }
}

#[test]
fn gemm_writes_every_element_of_a_poisoned_output() {
    let mut rng = Rng::new(15);
    for &(m, kk, n) in &[
        (1, 1, 1),
        (17, 3, 33),
        (130, 70, 300),
        (300, 70, 130),
        (5, 0, 4),
    ] {
        let a = rng.tensor(&[m, kk]);
        let b = rng.tensor(&[kk, n]);
        let mut c = nan_poisoned(&[m, n]);
        k::gemm(m, kk, n, 1.0, a.data(), b.data(), false, 0.0, c.data_mut());
        let expect = r::matmul(&a, &b, false).unwrap();
        check(&format!("gemm {m}x{kk}x{n}"), &c, &expect);
        // beta = 1 accumulates onto what is there.
        k::gemm(m, kk, n, 2.0, a.data(), b.data(), false, 1.0, c.data_mut());
        let triple = Tensor::from_fn(&[m, n], |i| 3.0 * expect.data()[i]);
        check(&format!("gemm beta 1 {m}x{kk}x{n}"), &c, &triple);
    }
}

#[test]
fn attention_fast_matches_reference() {
    let mut rng = Rng::new(16);
    // (b, lq, lk, d, dv, masks)
    for &(b, lq, lk, d, dv, masks) in &[
        (3, 5, 7, 4, 6, 0),
        (4, 9, 9, 8, 8, 2),
        (2, 70, 33, 13, 5, 1),
        (1, 130, 1, 3, 7, 0),
    ] {
        let q = rng.tensor(&[b, lq, d]);
        let kk = rng.tensor(&[b, lk, d]);
        let v = rng.tensor(&[b, lk, dv]);
        let mask = (masks > 0).then(|| {
            Tensor::from_fn(&[masks, lq, lk], |i| {
                if (i * 7) % 5 == 0 {
                    -100.0
                } else {
                    0.0
                }
            })
        });
        for sink in [None, Some(1e-6f32)] {
            let fast = k::attention(&q, &kk, &v, 0.35, mask.as_ref(), sink).unwrap();
            let slow = r::attention(&q, &kk, &v, 0.35, mask.as_ref(), sink).unwrap();
            check(
                &format!("attention b{b} lq{lq} lk{lk} masks{masks} sink {sink:?}"),
                &fast,
                &slow,
            );
        }
    }
}

/// Row attention read straight from NCHW maps equals the reference attention on the
/// rows permuted to [N * H, W, C] (keys and values split from one [N, 2C, H, W] map).
#[test]
fn row_attention_nchw_is_attention_over_rows() {
    use great_tensor::ops;
    let mut rng = Rng::new(23);
    // (n, c, h, w): rows shorter and longer than a query block and than a B panel (16 or
    // 32 queries), whole panels, odd channel counts and ones the A panels (6 or 8) divide.
    for &(n, c, h, w) in &[
        (1, 3, 2, 5),
        (2, 13, 3, 70),
        (2, 8, 1, 129),
        (1, 1, 4, 1),
        (1, 16, 2, 64),
        (1, 40, 2, 33),
    ] {
        let q = rng.tensor(&[n, c, h, w]);
        let kv = rng.tensor(&[n, 2 * c, h, w]);
        let rows = |t: &Tensor| {
            ops::permute(t, &[0, 2, 3, 1])
                .unwrap()
                .reshape(&[n * h, w, c])
                .unwrap()
        };
        let parts = ops::split(&kv, &[c, c], 1).unwrap();
        for sink in [None, Some(1e-6f32)] {
            let fast = k::row_attention_nchw(&q, &kv, 0.41, sink).unwrap();
            let want = r::attention(
                &rows(&q),
                &rows(&parts[0]),
                &rows(&parts[1]),
                0.41,
                None,
                sink,
            )
            .unwrap()
            .reshape(&[n, h, w, c])
            .unwrap();
            let want = ops::permute(&want, &[0, 3, 1, 2]).unwrap();
            check(
                &format!("row attention {n}x{c}x{h}x{w} sink {sink:?}"),
                &fast,
                &want,
            );
        }
    }
    let q = rng.tensor(&[1, 4, 2, 3]);
    assert!(k::row_attention_nchw(&q, &rng.tensor(&[1, 4, 2, 3]), 1.0, None).is_err());
    assert!(k::row_attention_nchw(&q, &rng.tensor(&[1, 8, 2, 4]), 1.0, None).is_err());
}

/// The lookup written into an NCHW map's channel range is grid_sample_1d permuted to
/// channels-first, bit for bit, at every kernel level; the channels outside the range are
/// left as they were.
#[test]
fn grid_sample_1d_to_nchw_is_the_permuted_lookup() {
    use great_tensor::ops;
    let mut rng = Rng::new(29);
    // (n, h, w, c, wi, k): blocks of pixels that do not divide the image (nor the vector
    // path's 16 pixels), taps off the ends, far outside (zero) and NaN.
    for (isa, &(n, h, w, c, wi, k)) in k::Isa::available().into_iter().flat_map(|isa| {
        [
            (1, 3, 50, 4, 9, 5),
            (2, 2, 70, 1, 17, 9),
            (1, 1, 3, 3, 2, 1),
            (1, 2, 37, 8, 48, 9),
        ]
        .iter()
        .map(move |case| (isa, case))
    }) {
        let p = n * h * w;
        let input = rng.tensor(&[p, c, wi]);
        let xs = Tensor::from_fn(&[p, k], |i| match i % 13 {
            0 => -1.0,
            1 => wi as f32,
            2 => f32::NAN,
            3 => f32::INFINITY,
            4 => -3.5,
            5 => wi as f32 + 1.5,
            6 => -0.25,
            _ => rng.uniform() * (wi as f32 + 2.0) - 1.5,
        });
        let ch0 = 2;
        let ct = ch0 + c * k + 3;
        let mut out = nan_poisoned(&[n, ct, h, w]);
        k::grid_sample_1d_to_nchw_at(isa, &input, &xs, &mut out, ch0).unwrap();
        let want = k::grid_sample_1d(&input, &xs)
            .unwrap()
            .reshape(&[n, h, w, c * k])
            .unwrap();
        let want = ops::permute(&want, &[0, 3, 1, 2]).unwrap();
        let got = ops::narrow(&out, 1, ch0, c * k).unwrap();
        for (i, (a, e)) in got.data().iter().zip(want.data()).enumerate() {
            assert!(
                a.to_bits() == e.to_bits(),
                "{} {n}x{h}x{w} c{c} k{k} [{i}]: {a} vs {e}",
                isa.name()
            );
        }
        let rest = ops::cat(
            &[
                &ops::narrow(&out, 1, 0, ch0).unwrap(),
                &ops::narrow(&out, 1, ch0 + c * k, 3).unwrap(),
            ],
            1,
        )
        .unwrap();
        assert!(
            rest.data().iter().all(|v| v.is_nan()),
            "wrote outside its channels"
        );
    }
    let input = rng.tensor(&[6, 2, 5]);
    let xs = rng.tensor(&[6, 3]);
    assert!(k::grid_sample_1d_to_nchw(&input, &xs, &mut Tensor::zeros(&[1, 6, 2, 3]), 1).is_err());
    assert!(k::grid_sample_1d_to_nchw(&input, &xs, &mut Tensor::zeros(&[1, 6, 2, 2]), 0).is_err());
}

/// A stereo lookup's taps (x = d + j - r: consecutive left indices, one fraction a pixel)
/// take the AVX-512 level's vector path: its masked loads (windows that start before or
/// end past the row), its whole loads (windows inside) and the prefetch of the pixels
/// ahead (pixels of 2+ rows) give the reference's bits; so do the other levels.
#[test]
fn grid_sample_1d_to_nchw_consecutive_taps_are_the_lookup() {
    use great_tensor::ops;
    let mut rng = Rng::new(41);
    // (pixels, c, wi, k): level-0 and level-1 geometry rows, a correlation row, the
    // widest tap count, a row narrower than a whole load.
    for (isa, &(p, c, wi, k)) in k::Isa::available().into_iter().flat_map(|isa| {
        [
            (150, 8, 48, 9),
            (97, 8, 24, 9),
            (70, 1, 312, 9),
            (80, 3, 40, 16),
            (40, 2, 12, 9),
        ]
        .iter()
        .map(move |case| (isa, case))
    }) {
        let input = rng.tensor(&[p, c, wi]);
        let r = (k / 2) as f32;
        // Disparities from well before the row to past its end; every 7th pixel on an
        // integer (fraction 0), every 11th a NaN disparity, every 13th far outside.
        let ds: Vec<f32> = (0..p)
            .map(|i| match (i % 7, i % 11, i % 13) {
                (_, 10, _) => f32::NAN,
                (_, _, 12) => [-100.0, 1e6, -2.5 - r, wi as f32 + 1.5 + r][i % 4],
                (0, _, _) => (rng.uniform() * (wi as f32 + 8.0) - 4.0).floor(),
                _ => rng.uniform() * (wi as f32 + 8.0) - 4.0,
            })
            .collect();
        // Every 17th pixel's middle tap far away (a `Zero` amid taps inside the row: not
        // a stereo window, so not the vector path's).
        let xs = Tensor::from_fn(&[p, k], |i| match (i / k % 17, i % k == k / 2) {
            (5, true) => 1e9,
            _ => ds[i / k] + (i % k) as f32 - r,
        });
        let mut out = nan_poisoned(&[1, c * k, 1, p]);
        k::grid_sample_1d_to_nchw_at(isa, &input, &xs, &mut out, 0).unwrap();
        let want = k::grid_sample_1d(&input, &xs).unwrap();
        let want = ops::permute(&want.reshape(&[1, 1, p, c * k]).unwrap(), &[0, 3, 1, 2]).unwrap();
        for (i, (a, e)) in out.data().iter().zip(want.data()).enumerate() {
            assert!(
                a.to_bits() == e.to_bits(),
                "{} p{p} c{c} w{wi} k{k} [{i}]: {a} vs {e}",
                isa.name()
            );
        }
    }
}

#[test]
fn grid_sample_1d_fast_is_the_reference_bit_for_bit() {
    let mut rng = Rng::new(17);
    let input = rng.tensor(&[2, 5, 11]);
    let xs = Tensor::from_fn(&[2, 40], |i| match i % 8 {
        0 => -1.0,
        1 => -0.5,
        2 => 10.0,
        3 => 10.25,
        4 => 11.0,
        5 => 0.0,
        _ => rng.uniform() * 14.0 - 2.0,
    });
    let fast = k::grid_sample_1d(&input, &xs).unwrap();
    let slow = r::grid_sample_1d(&input, &xs).unwrap();
    no_nan("grid_sample_1d", &fast);
    assert_eq!(fast.data(), slow.data());
}

/// Results must not depend on how many threads run them.
#[test]
fn results_do_not_depend_on_the_thread_count() {
    let mut rng = Rng::new(18);
    let x = rng.tensor(&[1, 24, 5, 20, 30]);
    let w = rng.tensor(&[10, 24, 3, 3, 3]);
    let x2 = rng.tensor(&[2, 16, 21, 23]);
    let w2 = rng.tensor(&[16, 16, 3, 3]);
    let wd = rng.tensor(&[16, 1, 5, 5]);
    let wt = rng.tensor(&[16, 8, 4, 4]);
    let a = rng.tensor(&[300, 200]);
    let b = rng.tensor(&[200, 250]);
    // The direct 2-D (3x3 stride 2, 5x5) and 3-D paths at AVX-512.
    let x3 = rng.tensor(&[2, 8, 9, 40]);
    let w3 = rng.tensor(&[16, 8, 3, 3]);
    let w5 = rng.tensor(&[8, 16, 5, 5]);
    let x4 = rng.tensor(&[1, 8, 4, 6, 20]);
    let w4 = rng.tensor(&[8, 8, 3, 3, 3]);
    // 3-D at stride 2 (the direct 2-D kernel's rows) and with one output (few outputs).
    let x5 = rng.tensor(&[1, 8, 6, 10, 40]);
    let w6 = rng.tensor(&[16, 8, 3, 3, 3]);
    let w7 = rng.tensor(&[1, 8, 3, 3, 3]);
    let w8 = rng.tensor(&[8, 16, 4, 4, 4]);
    if k::Isa::current() >= k::Isa::Avx512 {
        for (xx, ww, prm) in [
            (&x3, &w3, Conv2dParams::new(2, 1)),
            (&x2, &w5, Conv2dParams::new(1, 2)),
        ] {
            assert_eq!(
                k::conv2d_strategy(xx, ww, &prm).unwrap(),
                k::ConvStrategy::Direct2d
            );
        }
        assert_eq!(
            k::conv3d_strategy(&x4, &w4, &Conv3dParams::new(1, 1)).unwrap(),
            k::ConvStrategy::Direct3d
        );
        assert_eq!(
            k::conv3d_strategy(&x5, &w6, &Conv3dParams::new(2, 1)).unwrap(),
            k::ConvStrategy::Direct2d
        );
        assert!(k::conv_transpose3d_is_direct(&x5, &w8, (2, 2, 2), (1, 1, 1)).unwrap());
        assert!(k::conv_transpose2d_is_direct(&x2, &wt, (2, 2), (1, 1)).unwrap());
    }
    assert_eq!(
        k::conv3d_strategy(&x5, &w7, &Conv3dParams::new(1, 1)).unwrap(),
        k::ConvStrategy::FewOutputs
    );
    let run = || {
        vec![
            k::conv2d(&x3, &w3, None, &Conv2dParams::new(2, 1)).unwrap(),
            k::conv2d(&x2, &w5, None, &Conv2dParams::new(1, 2)).unwrap(),
            k::conv3d(&x4, &w4, None, &Conv3dParams::new(1, 1)).unwrap(),
            k::conv3d(&x5, &w6, None, &Conv3dParams::new(2, 1)).unwrap(),
            k::conv3d(&x5, &w7, None, &Conv3dParams::new(1, 1)).unwrap(),
            k::conv_transpose3d(&x5, &w8, None, (2, 2, 2), (1, 1, 1)).unwrap(),
            k::conv3d(&x, &w, None, &Conv3dParams::new(1, 1)).unwrap(),
            k::conv2d(&x2, &w2, None, &Conv2dParams::new(1, 1)).unwrap(),
            k::conv2d(&x2, &wd, None, &Conv2dParams::new(1, 2).groups(16)).unwrap(),
            k::conv_transpose2d(&x2, &wt, None, (2, 2), (1, 1)).unwrap(),
            k::matmul(&a, &b, false).unwrap(),
        ]
    };
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(run);
    let three = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap()
        .install(run);
    for (i, (p, q)) in one.iter().zip(&three).enumerate() {
        assert_eq!(
            p.data(),
            q.data(),
            "output {i} differs between 1 and 3 threads"
        );
    }
}

#[test]
fn prepared_conv2d_is_conv2d() {
    let mut rng = Rng::new(31);
    // Winograd-eligible, im2col, depthwise and pointwise layers: same bits as conv2d,
    // except a pointwise layer above the portable level (its weights are packed for the
    // micro-kernel, which sums in chunks of 64 channels; matrixmultiply does not), which
    // is held to the fast-path tolerance (and checked bit for bit at the portable level).
    for (c, o, k, s, p, g) in [
        (24, 20, 3, 1, 1, 1),
        (16, 16, 3, 2, 1, 1),
        (8, 8, 5, 1, 2, 8),
        (12, 18, 1, 1, 0, 1),
        (150, 18, 1, 1, 0, 1),
    ] {
        let x = rng.tensor(&[2, c, 9, 11]);
        let w = rng.tensor(&[o, c / g, k, k]);
        let b: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let prm = Conv2dParams::new(s, p).groups(g);
        let direct = k::conv2d(&x, &w, Some(&b), &prm).unwrap();
        let prepared = k::PreparedConv2d::new(w.clone(), Some(b.clone()), prm).unwrap();
        let via = prepared.forward(&x).unwrap();
        assert_eq!(direct.shape(), via.shape());
        let name = format!("c={c} o={o} k={k}");
        if k == 1 && k::Isa::current() > k::Isa::Portable {
            assert_close(&name, &via, &direct, FAST_VS_REFERENCE);
            let portable = k::PreparedConv2d::with_kernels(
                w.clone(),
                Some(b.clone()),
                prm,
                k::WinogradTile::F2,
                k::Isa::Portable,
            )
            .unwrap();
            assert!(
                same_bits(&direct, &portable.forward(&x).unwrap()),
                "{name} portable"
            );
        } else {
            assert!(same_bits(&direct, &via), "{name}");
        }
    }
    // Bad bias length and a channel mismatch are errors, not panics.
    let w = rng.tensor(&[4, 3, 3, 3]);
    assert!(
        k::PreparedConv2d::new(w.clone(), Some(vec![0.0; 3]), Conv2dParams::new(1, 1)).is_err()
    );
    let p = k::PreparedConv2d::new(w, None, Conv2dParams::new(1, 1)).unwrap();
    assert!(p.forward(&rng.tensor(&[1, 5, 8, 8])).is_err());
}

#[test]
fn forward_cat_reads_channel_blocks_in_place() {
    let mut rng = Rng::new(32);
    // Winograd (3x3 s1) and im2col (stride 2) layers over 3 blocks of 8 + 4 + 12 channels.
    for s in [1, 2] {
        let parts: Vec<_> = [8, 4, 12]
            .iter()
            .map(|&c| rng.tensor(&[2, c, 7, 10]))
            .collect();
        let refs: Vec<&great_tensor::Tensor> = parts.iter().collect();
        let w = rng.tensor(&[20, 24, 3, 3]);
        let b: Vec<f32> = (0..20).map(|_| rng.uniform()).collect();
        let conv = k::PreparedConv2d::new(w, Some(b), Conv2dParams::new(s, 1)).unwrap();
        let whole = conv
            .forward(&great_tensor::ops::cat(&refs, 1).unwrap())
            .unwrap();
        let split = conv.forward_cat(&refs).unwrap();
        assert_eq!(whole.shape(), split.shape());
        assert!(same_bits(&whole, &split), "stride {s}");
    }
    // Pointwise (1x1) layers sum one GEMM per block: the same products, grouped by block,
    // so they match the concatenated input to FAST_VS_REFERENCE (not bit for bit), and the
    // plain reference too.
    let parts: Vec<_> = [128, 127, 1, 128]
        .iter()
        .map(|&c| rng.tensor(&[1, c, 5, 9]))
        .collect();
    let refs: Vec<&great_tensor::Tensor> = parts.iter().collect();
    let w = rng.tensor(&[96, 384, 1, 1]);
    let b: Vec<f32> = (0..96).map(|_| rng.uniform()).collect();
    let cat = great_tensor::ops::cat(&refs, 1).unwrap();
    let conv = k::PreparedConv2d::new(w.clone(), Some(b.clone()), Conv2dParams::new(1, 0)).unwrap();
    let split = conv.forward_cat(&refs).unwrap();
    let oracle = k::reference::conv2d(&cat, &w, Some(&b), &Conv2dParams::new(1, 0)).unwrap();
    assert_close("pointwise forward_cat", &split, &oracle, FAST_VS_REFERENCE);
    assert_close(
        "pointwise forward_cat vs whole",
        &split,
        &conv.forward(&cat).unwrap(),
        FAST_VS_REFERENCE,
    );
    // Blocks of different sizes or a wrong channel total are errors.
    let w = rng.tensor(&[16, 20, 3, 3]);
    let conv = k::PreparedConv2d::new(w, None, Conv2dParams::new(1, 1)).unwrap();
    let (a, b) = (rng.tensor(&[1, 10, 6, 6]), rng.tensor(&[1, 10, 6, 7]));
    assert!(conv.forward_cat(&[&a, &b]).is_err());
    assert!(conv.forward_cat(&[&a]).is_err());
    assert!(conv.forward_cat(&[]).is_err());
}

/// The Winograd tiles against the plain reference: F(2x2, 3x3) under FAST_VS_REFERENCE,
/// F(4x4, 3x3) and F(6x6, 3x3) under their own bounds (docs/numerics.md), on sizes that
/// are not multiples of any tile (clipped tiles), a 1x1 image, N = 3, no bias, more tiles
/// than one work block of each size (F2: 256, F4: 112, F6: 104), and channel blocks read
/// in place; at every kernel level this CPU runs (portable, AVX2+FMA, AVX-512; F(6x6)
/// runs as F(4x4) below AVX-512, and the name says which ran).
#[test]
fn winograd_tiles_match_reference() {
    use great_tensor::testing::{WINOGRAD_F4, WINOGRAD_F6};
    let mut rng = Rng::new(41);
    // (n, c, h, w, o, bias)
    let cases = [
        (2, 24, 7, 9, 20, true),
        (1, 16, 1, 1, 16, true),
        (3, 16, 5, 3, 17, false),
        (1, 33, 13, 17, 70, true),
        (1, 20, 30, 201, 16, true),
        (1, 64, 40, 70, 64, false),
    ];
    for (i, &(n, c, h, w, o, b)) in cases.iter().enumerate() {
        let x = rng.tensor(&[n, c, h, w]);
        let wt = rng.tensor(&[o, c, 3, 3]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let bias = b.then(|| bias.clone());
        let prm = Conv2dParams::new(1, 1);
        let slow = r::conv2d(&x, &wt, bias.as_deref(), &prm).unwrap();
        for (tile, tol) in [
            (k::WinogradTile::F2, FAST_VS_REFERENCE),
            (k::WinogradTile::F4, WINOGRAD_F4),
            (k::WinogradTile::F6, WINOGRAD_F6),
        ] {
            for isa in k::Isa::available() {
                let conv =
                    k::PreparedConv2d::with_kernels(wt.clone(), bias.clone(), prm, tile, isa)
                        .unwrap();
                let name = format!(
                    "case {i} {tile:?} {} (running {:?})",
                    isa.name(),
                    conv.winograd_tile()
                );
                assert!(
                    conv.winograd_tile().is_some(),
                    "{name}: not on the Winograd path"
                );
                let fast = conv.forward(&x).unwrap();
                no_nan(&name, &fast);
                assert_close(&name, &fast, &slow, tol);
                // The same through channel blocks.
                let split = great_tensor::ops::split(&x, &[c / 2, c - c / 2], 1).unwrap();
                let refs: Vec<&Tensor> = split.iter().collect();
                let cat = conv.forward_cat(&refs).unwrap();
                assert!(same_bits(&cat, &fast), "{name}: forward_cat");
            }
        }
    }
}

/// The GRU pair's shared pass: zr has the bits of the stacked layer alone; q is conv_q of
/// [rh, x] within the tile's bound of the plain reference, and the same bits again when
/// its product buffer is reused (stale values from another size are overwritten), for
/// every tile at every kernel level, N = 2, clipped tiles and several work blocks.
#[test]
fn gru_convs_share_the_input_transform() {
    use great_tensor::testing::{WINOGRAD_F4, WINOGRAD_F6};
    let mut rng = Rng::new(44);
    let (n, ch, cx) = (2, 24, 40);
    let c = ch + cx;
    let wzr = rng.tensor(&[2 * ch, c, 3, 3]);
    let wq = rng.tensor(&[ch, c, 3, 3]);
    let bzr: Vec<f32> = (0..2 * ch).map(|_| rng.uniform()).collect();
    let bq: Vec<f32> = (0..ch).map(|_| rng.uniform()).collect();
    let prm = Conv2dParams::new(1, 1);
    for (h, w) in [(13, 29), (3, 70)] {
        let hid = rng.tensor(&[n, ch, h, w]);
        let x = rng.tensor(&[n, cx, h, w]);
        let rh = rng.tensor(&[n, ch, h, w]);
        let rhx = great_tensor::ops::cat(&[&rh, &x], 1).unwrap();
        let q_ref = r::conv2d(&rhx, &wq, Some(&bq), &prm).unwrap();
        for (tile, tol) in [
            (k::WinogradTile::F2, FAST_VS_REFERENCE),
            (k::WinogradTile::F4, WINOGRAD_F4),
            (k::WinogradTile::F6, WINOGRAD_F6),
        ] {
            for isa in k::Isa::available() {
                let name = format!("{h}x{w} {tile:?} {}", isa.name());
                let prep = |wt: &Tensor, b: &[f32]| {
                    k::PreparedConv2d::with_kernels(wt.clone(), Some(b.to_vec()), prm, tile, isa)
                        .unwrap()
                };
                let (zr, q) = (prep(&wzr, &bzr), prep(&wq, &bq));
                let pair = k::GruConvs::new(&zr, &q, ch).unwrap().expect(&name);
                let (zr_out, products) = pair.zr(&[&hid, &x]).unwrap();
                assert!(
                    same_bits(&zr_out, &zr.forward_cat(&[&hid, &x]).unwrap()),
                    "{name}: zr"
                );
                let q_out = pair.q(&rh, products).unwrap();
                no_nan(&name, &q_out);
                assert_close(&name, &q_out, &q_ref, tol);
                let (_, again) = pair.zr(&[&hid, &x]).unwrap();
                assert!(
                    same_bits(&pair.q(&rh, again).unwrap(), &q_out),
                    "{name}: reused"
                );
                // Wrong shapes are errors.
                assert!(pair.zr(&[&x, &hid]).is_err(), "{name}");
                let (_, p) = pair.zr(&[&hid, &x]).unwrap();
                assert!(pair.q(&x, p).is_err(), "{name}");
            }
        }
    }
}

/// The buffers threads keep between calls (the used-up GRU products, the Winograd blocks')
/// are there after a zr / q pair and gone after `release_thread_buffers`. In a pool of its
/// own, so other tests' convolutions cannot refill them in between.
#[test]
fn kept_thread_buffers_are_released() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let mut rng = Rng::new(45);
    let (ch, cx) = (16, 24);
    let prm = Conv2dParams::new(1, 1);
    let prep = |wt: Tensor| {
        k::PreparedConv2d::with_kernels(wt, None, prm, k::WinogradTile::F4, k::Isa::current())
            .unwrap()
    };
    let zr = prep(rng.tensor(&[2 * ch, ch + cx, 3, 3]));
    let q = prep(rng.tensor(&[ch, ch + cx, 3, 3]));
    let (hid, x) = (rng.tensor(&[1, ch, 20, 40]), rng.tensor(&[1, cx, 20, 40]));
    pool.install(|| {
        let pair = k::GruConvs::new(&zr, &q, ch).unwrap().expect("a GRU pair");
        let (_, products) = pair.zr(&[&hid, &x]).unwrap();
        pair.q(&hid, products).unwrap();
        assert!(k::thread_buffer_bytes() > 0, "kept after a zr / q pair");
        k::release_thread_buffers();
        assert_eq!(k::thread_buffer_bytes(), 0, "released");
        // And they grow back on the next call.
        let (_, products) = pair.zr(&[&hid, &x]).unwrap();
        pair.q(&hid, products).unwrap();
        assert!(k::thread_buffer_bytes() > 0, "grown again");
    });
}

/// C = packed A * `b` ([k, n]) with B and C inside wider, NaN-poisoned rows (strides
/// n + 3 and n + 5): C's rows and their stride.
fn strided_gemm(packed: &k::PackedMatrix, b: &Tensor) -> (Vec<f32>, usize) {
    let (kk, n, m) = (b.shape()[0], b.shape()[1], packed.rows());
    let (ldb, ldc) = (n + 3, n + 5);
    let mut bw = vec![f32::NAN; kk * ldb];
    for j in 0..kk {
        bw[j * ldb..j * ldb + n].copy_from_slice(&b.data()[j * n..(j + 1) * n]);
    }
    let mut cw = vec![f32::NAN; m * ldc];
    // SAFETY: bw is kk rows of ldb >= n, cw is m rows of ldc >= n; no overlap.
    unsafe { packed.gemm(n, bw.as_ptr(), ldb, cw.as_mut_ptr(), ldc) };
    (cw, ldc)
}

/// The pre-packed GEMM at every kernel level this CPU runs, against the plain matmul, on
/// shapes that leave partial micro-tiles in both directions (rows not a multiple of 6 or
/// 8, columns not a multiple of 16 or 32), strided B and C, into a NaN-poisoned C.
#[test]
fn packed_gemm_matches_reference_at_every_level() {
    let mut rng = Rng::new(16);
    for isa in k::Isa::available() {
        for &(m, kk, n) in &[
            (1, 1, 1),
            (8, 5, 32),
            (6, 7, 16),
            (17, 3, 33),
            (13, 70, 47),
            (130, 200, 113),
            (64, 384, 112),
        ] {
            let name = format!("packed gemm {} {m}x{kk}x{n}", isa.name());
            let a = rng.tensor(&[m, kk]);
            let b = rng.tensor(&[kk, n]);
            let expect = r::matmul(&a, &b, false).unwrap();
            let packed = k::PackedMatrix::new(isa, a.data(), m, kk);
            assert_eq!(packed.isa(), isa, "{name}: level");
            let (cw, ldc) = strided_gemm(&packed, &b);
            let c = Tensor::from_fn(&[m, n], |i| cw[i / n * ldc + i % n]);
            check(&name, &c, &expect);
            assert!(
                (0..m).all(|r| cw[r * ldc + n..(r + 1) * ldc].iter().all(|v| v.is_nan())),
                "{name}: wrote past a row's n columns"
            );
        }
    }
}

/// A last panel of at most half the panel width runs a narrower micro-kernel: its columns
/// must have the bits the full-width kernel gives them (the same B with more columns).
#[test]
fn narrow_last_panels_have_the_full_kernels_bits() {
    let mut rng = Rng::new(23);
    for isa in k::Isa::available() {
        for &(m, kk, n) in &[
            (8, 70, 14),
            (13, 384, 78),
            (6, 65, 40),
            (17, 3, 33),
            (9, 129, 8),
        ] {
            let a = rng.tensor(&[m, kk]);
            let b = rng.tensor(&[kk, n]);
            let wide = n + 32;
            let bw = Tensor::from_fn(&[kk, wide], |i| {
                let (j, c) = (i / wide, i % wide);
                if c < n {
                    b.data()[j * n + c]
                } else {
                    0.5
                }
            });
            let packed = k::PackedMatrix::new(isa, a.data(), m, kk);
            let (narrow, ld) = strided_gemm(&packed, &b);
            let (full, ldw) = strided_gemm(&packed, &bw);
            for r in 0..m {
                let got: Vec<u32> = narrow[r * ld..r * ld + n]
                    .iter()
                    .map(|v| v.to_bits())
                    .collect();
                let want: Vec<u32> = full[r * ldw..r * ldw + n]
                    .iter()
                    .map(|v| v.to_bits())
                    .collect();
                assert_eq!(got, want, "{} {m}x{kk}x{n}, row {r}", isa.name());
            }
        }
    }
}

/// The bf16 packed GEMM (where the CPU has AVX512_BF16; elsewhere the same request
/// must stay f32, which is checked instead): against the float64 product of the operands
/// rounded to bf16 (each bf16 x bf16 product is exact in f32, so what is left is the f32
/// summation: within 64 * 2^-24 of the sum of |products| for chunks of 64), on shapes with
/// odd k, partial tiles and strided B and C; and against the unrounded f32 product
/// within bf16's own rounding (2 * 2^-9 of the sum of |products|).
#[test]
fn bf16_packed_gemm_matches_rounded_operands() {
    use k::precision::{bf16_available, bf16_to_f32, f32_to_bf16};
    let mut rng = Rng::new(61);
    // The level in use (GREAT_KERNELS_ISA may cap it below AVX-512, where bf16 is not
    // available: with the detected level the test packed bf16 and then expected f32).
    let isa = k::Isa::current();
    for &(m, kk, n) in &[
        (1, 1, 1),
        (8, 5, 32),
        (17, 3, 33),
        (13, 71, 47),
        (130, 200, 113),
        (64, 385, 70),
    ] {
        let name = format!("bf16 packed gemm {m}x{kk}x{n}");
        let a = rng.tensor(&[m, kk]);
        let b = rng.tensor(&[kk, n]);
        let packed = k::PackedMatrix::new_in(isa, k::Precision::Bf16, a.data(), m, kk);
        if !bf16_available() {
            assert!(!packed.is_bf16(), "{name}: bf16 packed on a CPU without it");
            continue;
        }
        assert!(packed.is_bf16(), "{name}: not packed in bf16");
        let (cw, ldc) = strided_gemm(&packed, &b);
        let round = |v: f32| bf16_to_f32(f32_to_bf16(v)) as f64;
        for i in 0..m {
            for j in 0..n {
                let (mut exact, mut rounded, mut mag) = (0f64, 0f64, 0f64);
                for l in 0..kk {
                    let (x, y) = (a.data()[i * kk + l], b.data()[l * n + j]);
                    exact += x as f64 * y as f64;
                    rounded += round(x) * round(y);
                    mag += (x as f64 * y as f64).abs();
                }
                let got = cw[i * ldc + j] as f64;
                assert!(
                    (got - rounded).abs() <= 64.0 * f32::EPSILON as f64 / 2.0 * mag + 1e-30,
                    "{name} [{i},{j}]: {got} vs {rounded} (operands rounded)"
                );
                assert!(
                    (got - exact).abs() <= 2.0 * 2f64.powi(-9) * mag + 1e-30,
                    "{name} [{i},{j}]: {got} vs {exact}"
                );
            }
            assert!(
                cw[i * ldc + n..(i + 1) * ldc].iter().all(|v| v.is_nan()),
                "{name}: wrote past row {i}'s n columns"
            );
        }
    }
}

/// 1x1 convolutions of prepared layers at every kernel level this CPU runs (above the
/// portable level the weights are packed at load for the micro-kernel): output planes
/// that are not multiples of the 128-column work item or of a panel, output channels that
/// are not multiples of a row panel, N = 2, no bias, and channel blocks read in place
/// (bit for bit the same as the concatenated input). The output tensor is allocated by
/// the layer; a missed element would be 0 or stale, which the comparison catches.
#[test]
fn prepared_pointwise_matches_reference() {
    let mut rng = Rng::new(43);
    // (n, c, h, w, o, bias)
    let cases = [
        (1, 3, 1, 1, 1, true),
        (2, 20, 7, 9, 13, true),
        (1, 70, 11, 31, 64, false),
        (1, 130, 9, 40, 37, true),
    ];
    for (i, &(n, c, h, w, o, b)) in cases.iter().enumerate() {
        let x = rng.tensor(&[n, c, h, w]);
        let wt = rng.tensor(&[o, c, 1, 1]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform()).collect();
        let bias = b.then_some(bias);
        let prm = Conv2dParams::new(1, 0);
        let slow = r::conv2d(&x, &wt, bias.as_deref(), &prm).unwrap();
        for isa in k::Isa::available() {
            let conv = k::PreparedConv2d::with_kernels(
                wt.clone(),
                bias.clone(),
                prm,
                k::WinogradTile::F2,
                isa,
            )
            .unwrap();
            let name = format!("pointwise case {i} {}", isa.name());
            let fast = conv.forward(&x).unwrap();
            no_nan(&name, &fast);
            assert_close(&name, &fast, &slow, FAST_VS_REFERENCE);
            let split = great_tensor::ops::split(&x, &[c / 3, c - c / 3], 1).unwrap();
            let refs: Vec<&Tensor> = split.iter().collect();
            let cat = conv.forward_cat(&refs).unwrap();
            assert_close(
                &format!("{name} forward_cat"),
                &cat,
                &slow,
                FAST_VS_REFERENCE,
            );
            // The packed path reads the blocks into the same panels; matrixmultiply's
            // (portable) sums block by block, so only the packed one is bit-identical.
            if isa > k::Isa::Portable {
                assert!(same_bits(&cat, &fast), "{name}: forward_cat");
            }
        }
    }
}

/// The fused ReLU (forward_relu, forward_cat_relu) gives the bits of ReLU applied after
/// the convolution, on the Winograd (both tiles), packed 1x1 and im2col paths, with and
/// without a bias, at every kernel level this CPU runs.
#[test]
fn fused_relu_is_relu_after_the_convolution() {
    let mut rng = Rng::new(47);
    // (c, o, kernel, pad, tile)
    let cases = [
        (20, 24, 3, 1, k::WinogradTile::F2),
        (20, 24, 3, 1, k::WinogradTile::F4),
        (33, 17, 1, 0, k::WinogradTile::F2),
        (5, 7, 3, 1, k::WinogradTile::F2),
        (6, 9, 5, 2, k::WinogradTile::F2),
    ];
    for (i, &(c, o, kk, pad, tile)) in cases.iter().enumerate() {
        let x = rng.tensor(&[2, c, 9, 23]);
        let wt = rng.tensor(&[o, c, kk, kk]);
        let bias: Vec<f32> = (0..o).map(|_| rng.uniform() - 0.5).collect();
        for (isa, bias) in k::Isa::available()
            .into_iter()
            .flat_map(|isa| [(isa, Some(bias.clone())), (isa, None)])
        {
            let conv = k::PreparedConv2d::with_kernels(
                wt.clone(),
                bias.clone(),
                Conv2dParams::new(1, pad),
                tile,
                isa,
            )
            .unwrap();
            let name = format!("case {i} {} bias {}", isa.name(), bias.is_some());
            let want = great_tensor::ops::relu(&conv.forward(&x).unwrap());
            assert!(same_bits(&conv.forward_relu(&x).unwrap(), &want), "{name}");
            let split = great_tensor::ops::split(&x, &[c / 2, c - c / 2], 1).unwrap();
            let refs: Vec<&Tensor> = split.iter().collect();
            let want = great_tensor::ops::relu(&conv.forward_cat(&refs).unwrap());
            assert!(
                same_bits(&conv.forward_cat_relu(&refs).unwrap(), &want),
                "{name} cat"
            );
        }
    }
}

/// Outputs made by `Tensor::for_overwrite` are written whole. Inside a `BufferReuse`
/// scope a NaN-filled tensor of the output's size is freed just before each call, so the
/// call gets that buffer back as its output: the result must be the bits of the same
/// call on fresh zeros (outputs of 1 MiB and more, where buffers are kept). Covers the
/// Winograd F(2x2) / F(4x4) paths with and without fused ReLU, the packed 1x1 path,
/// forward_cat on both, im2col and GruConvs' two passes.
#[test]
fn reused_output_buffers_are_fully_overwritten() {
    let mut rng = Rng::new(77);
    // 16 outputs of 130 x 127: 264,160 floats, just over the kept size.
    let (h, w) = (130, 127);
    let x = rng.tensor(&[1, 24, h, w]);
    let y = rng.tensor(&[1, 8, h, w]);
    let hh = rng.tensor(&[1, 16, h, w]);
    let bias: Vec<f32> = (0..32).map(|_| rng.uniform()).collect();
    let mut prepared = |o: usize, c: usize, kk: usize, tile| {
        let wt = rng.tensor(&[o, c, kk, kk]);
        k::PreparedConv2d::with_winograd_tile(
            wt,
            Some(bias[..o].to_vec()),
            Conv2dParams::new(1, kk / 2),
            tile,
        )
        .unwrap()
    };
    let layers = [
        ("F2", prepared(16, 32, 3, k::WinogradTile::F2)),
        ("F4", prepared(16, 32, 3, k::WinogradTile::F4)),
        ("1x1", prepared(16, 32, 1, k::WinogradTile::F2)),
        ("5x5 im2col", prepared(16, 32, 5, k::WinogradTile::F2)),
    ];
    let xy = great_tensor::ops::cat(&[&x, &y], 1).unwrap();
    let poisoned = |shape: &[usize], f: &dyn Fn() -> Tensor| -> Tensor {
        let _reuse = great_tensor::BufferReuse::start();
        drop(Tensor::full(shape, f32::NAN));
        f()
    };
    for (name, layer) in &layers {
        let runs: [(&str, &dyn Fn() -> Tensor); 3] = [
            ("forward", &|| layer.forward(&xy).unwrap()),
            ("forward_relu", &|| layer.forward_relu(&xy).unwrap()),
            ("forward_cat", &|| layer.forward_cat(&[&x, &y]).unwrap()),
        ];
        for (how, f) in runs {
            let fresh = f();
            let again = poisoned(fresh.shape(), f);
            no_nan(&format!("{name} {how}"), &again);
            assert!(same_bits(&fresh, &again), "{name} {how}");
        }
    }
    // GruConvs: h of 16 channels, x of 24; zr 32 outputs, q 16 (both outputs kept sizes).
    let zr = prepared(32, 40, 3, k::WinogradTile::F4);
    let q = prepared(16, 40, 3, k::WinogradTile::F4);
    let gru = k::GruConvs::new(&zr, &q, 16)
        .unwrap()
        .expect("both on Winograd");
    let (zr_fresh, products) = gru.zr(&[&hh, &x]).unwrap();
    let q_fresh = gru.q(&hh, products).unwrap();
    let zr_again = poisoned(zr_fresh.shape(), &|| gru.zr(&[&hh, &x]).unwrap().0);
    no_nan("GruConvs zr", &zr_again);
    assert!(same_bits(&zr_fresh, &zr_again), "GruConvs zr");
    let q_again = poisoned(q_fresh.shape(), &|| {
        let (_, products) = gru.zr(&[&hh, &x]).unwrap();
        gru.q(&hh, products).unwrap()
    });
    no_nan("GruConvs q", &q_again);
    assert!(same_bits(&q_fresh, &q_again), "GruConvs q");
}

/// Rows `[r0, r1)` of `t` [N, C, H, W].
fn rows(t: &Tensor, (r0, r1): (usize, usize)) -> Tensor {
    great_tensor::ops::narrow(t, 2, r0, r1 - r0).unwrap()
}

/// A Winograd layer and a GRU pair on bands of rows (`forward_rows`, `zr_rows` /
/// `q_rows`) give the whole map's bits on the rows they return, at every kernel level and
/// both tiles: bands at the map's top and bottom, inner bands off the tile grid, parts of
/// different rows and a usable range narrower than the parts; the rows returned are those
/// whose input tiles the band holds (two images). Bands that hold no whole input tile are
/// errors.
#[test]
fn band_rows_are_the_whole_maps_rows() {
    let mut rng = Rng::new(91);
    let (ch, cx, h, w) = (16, 24, 37, 21);
    let prm = Conv2dParams::new(1, 1);
    // Two images: the products' layout holds each image's tile rows apart.
    let hid = rng.tensor(&[2, ch, h, w]);
    let x = rng.tensor(&[2, cx, h, w]);
    let rh = rng.tensor(&[2, ch, h, w]);
    for isa in k::Isa::available() {
        for tile in [k::WinogradTile::F2, k::WinogradTile::F4] {
            let m = if tile == k::WinogradTile::F2 { 2 } else { 4 };
            let name = format!("{} {tile:?}", isa.name());
            let prep = |wt: Tensor, b: Vec<f32>| {
                k::PreparedConv2d::with_kernels(wt, Some(b), prm, tile, isa).unwrap()
            };
            let mut layer = |o: usize| {
                let wt = rng.tensor(&[o, ch + cx, 3, 3]);
                prep(wt, (0..o).map(|_| rng.uniform()).collect())
            };
            let conv = layer(20);
            let whole = conv.forward_cat_relu(&[&hid, &x]).unwrap();
            let (zr, q) = (layer(2 * ch), layer(ch));
            let pair = k::GruConvs::new(&zr, &q, ch).unwrap().expect(&name);
            let (zr_whole, products) = pair.zr(&[&hid, &x]).unwrap();
            let q_whole = pair.q(&rh, products).unwrap();
            for band in [(0usize, h), (0, 14), (5, 30), (8, 29), (19, h), (3, 20)] {
                let expect_first = |lo: usize| if lo == 0 { 0 } else { (lo + 1).div_ceil(m) * m };
                // One part of the band's rows, one of more rows; usable narrower.
                let (xa, xb) = (band.0.saturating_sub(2), (band.1 + 3).min(h));
                let parts = [(&rows(&hid, band), band.0), (&rows(&x, (xa, xb)), xa)];
                let (out, r0) = conv.forward_rows(&parts, band, h, true).unwrap();
                assert_eq!(r0, expect_first(band.0), "{name} {band:?}: first row");
                let n = out.shape()[2];
                assert!(n > 0 && r0 + n <= band.1, "{name} {band:?}: {n} rows");
                if band.1 == h {
                    assert_eq!(r0 + n, h, "{name} {band:?}: to the bottom");
                }
                assert!(
                    same_bits(&out, &rows(&whole, (r0, r0 + n))),
                    "{name} {band:?}"
                );
                // The GRU pair: zr on the band, q on r * h of zr's rows.
                let (hb, xb) = (rows(&hid, band), rows(&x, band));
                let parts = [(&hb, band.0), (&xb, band.0)];
                let (zb, z0, products) = pair.zr_rows(&parts, band, h, None).unwrap();
                assert_eq!(z0, expect_first(band.0), "{name} {band:?}: zr's first row");
                let zn = zb.shape()[2];
                assert!(
                    same_bits(&zb, &rows(&zr_whole, (z0, z0 + zn))),
                    "{name} {band:?}: zr"
                );
                let rh_band = rows(&rh, (z0, z0 + zn));
                let (qb, q0) = pair.q_rows(&[(&rh_band, z0)], products).unwrap();
                let qn = qb.shape()[2];
                assert!(
                    q0 >= z0 && q0 + qn <= z0 + zn,
                    "{name} {band:?}: q inside zr"
                );
                assert!(
                    same_bits(&qb, &rows(&q_whole, (q0, q0 + qn))),
                    "{name} {band:?}: q"
                );
            }
            // No whole input tile in the band, rows past the map, a whole-map pass's
            // products for a band's q: errors.
            assert!(
                conv.forward_rows(
                    &[(&rows(&hid, (8, 12)), 8), (&rows(&x, (8, 12)), 8)],
                    (8, 12),
                    h,
                    false
                )
                .is_err(),
                "{name}"
            );
            assert!(
                conv.forward_rows(&[(&hid, 5), (&x, 0)], (0, h), h, false)
                    .is_err(),
                "{name}"
            );
            let (_, p) = pair.zr(&[&hid, &x]).unwrap();
            assert!(pair.q_rows(&[(&rh, 0)], p).is_err(), "{name}");
            let whole_parts = [(&hid, 0), (&x, 0)];
            let (_, _, p) = pair.zr_rows(&whole_parts, (0, h), h, None).unwrap();
            assert!(pair.q(&rh, p).is_err(), "{name}");
            // A stream of two bands: the second's zr pass takes the products of the
            // first's last tile row in front of its own, and its q pass runs on r * h in
            // two pieces (the rows the first kept, then its own): the whole map's bits.
            let split = 3 * m;
            let first = (0, split + 1);
            let (zr_a, za, pa) = pair.zr_rows(&whole_parts, first, h, None).unwrap();
            assert_eq!((za, zr_a.shape()[2]), (0, split), "{name}: first band's zr");
            let lead = pa.last_rows(1).unwrap();
            drop(pa);
            let usable = (split - 1, h);
            let (zr_b, zb0, pb) = pair.zr_rows(&whole_parts, usable, h, Some(&lead)).unwrap();
            assert_eq!(zb0, split, "{name}: second band's zr");
            assert!(
                same_bits(&zr_b, &rows(&zr_whole, (split, h))),
                "{name}: second zr"
            );
            let (top, rest) = (rows(&rh, (split - m - 1, split)), rows(&rh, (split, h)));
            let pieces = [(&top, split - m - 1), (&rest, split)];
            let (qb, q0) = pair.q_rows(&pieces, pb).unwrap();
            assert_eq!(
                (q0, qb.shape()[2]),
                (split - m, h - split + m),
                "{name}: q rows"
            );
            assert!(
                same_bits(&qb, &rows(&q_whole, (split - m, h))),
                "{name}: streamed q"
            );
            // Products of other tile rows in front: refused.
            let (_, _, pa) = pair
                .zr_rows(&whole_parts, (0, split + m + 1), h, None)
                .unwrap();
            let late = pa.last_rows(1).unwrap();
            assert!(
                pair.zr_rows(&whole_parts, usable, h, Some(&late)).is_err(),
                "{name}"
            );
        }
    }
}
