//! Bad shapes and parameters come back as `TensorError`, never as a panic, from both the
//! fast paths and the reference.

use great_kernels::{self as k, reference as r, Conv2dParams, Conv3dParams, Tensor, TensorError};

/// (name, input, weight, bias, params) of one bad call.
type Case<P> = (&'static str, Tensor, Tensor, Option<Vec<f32>>, P);

fn z(shape: &[usize]) -> Tensor {
    Tensor::zeros(shape)
}

fn is_err<T: std::fmt::Debug>(name: &str, a: Result<T, TensorError>, b: Result<T, TensorError>) {
    let ea = a.expect_err(name);
    let eb = b.expect_err(name);
    assert_eq!(ea, eb, "{name}: fast and reference disagree on the error");
    assert!(!ea.to_string().is_empty());
}

#[test]
fn conv2d_rejects_bad_shapes() {
    let p = Conv2dParams::new(1, 1);
    let cases: Vec<Case<Conv2dParams>> = vec![
        ("rank-3 input", z(&[3, 8, 8]), z(&[4, 3, 3, 3]), None, p),
        (
            "rank-5 weight",
            z(&[1, 3, 8, 8]),
            z(&[4, 3, 3, 3, 1]),
            None,
            p,
        ),
        (
            "channel mismatch",
            z(&[1, 3, 8, 8]),
            z(&[4, 2, 3, 3]),
            None,
            p,
        ),
        (
            "bias length",
            z(&[1, 3, 8, 8]),
            z(&[4, 3, 3, 3]),
            Some(vec![0.0; 3]),
            p,
        ),
        (
            "kernel bigger than padded input",
            z(&[1, 3, 4, 4]),
            z(&[4, 3, 7, 7]),
            None,
            p,
        ),
        (
            "dilated kernel too big",
            z(&[1, 3, 5, 5]),
            z(&[4, 3, 3, 3]),
            None,
            Conv2dParams::new(1, 0).dilation(3),
        ),
        (
            "groups do not divide",
            z(&[1, 6, 8, 8]),
            z(&[4, 3, 3, 3]),
            None,
            p.groups(4),
        ),
        (
            "zero groups",
            z(&[1, 6, 8, 8]),
            z(&[4, 3, 3, 3]),
            None,
            p.groups(0),
        ),
        (
            "weight channels for groups",
            z(&[1, 6, 8, 8]),
            z(&[6, 6, 3, 3]),
            None,
            p.groups(2),
        ),
        (
            "stride 0",
            z(&[1, 3, 8, 8]),
            z(&[4, 3, 3, 3]),
            None,
            Conv2dParams::new(0, 1),
        ),
        ("zero channels", z(&[1, 0, 8, 8]), z(&[4, 0, 3, 3]), None, p),
    ];
    for (name, x, w, b, prm) in cases {
        is_err(
            name,
            k::conv2d(&x, &w, b.as_deref(), &prm),
            r::conv2d(&x, &w, b.as_deref(), &prm),
        );
    }
    let mut wrong = z(&[1, 4, 7, 8]);
    let e = k::conv2d_into(&z(&[1, 3, 8, 8]), &z(&[4, 3, 3, 3]), None, &p, &mut wrong);
    assert!(matches!(e, Err(TensorError::ShapeMismatch { .. })));
}

#[test]
fn conv3d_rejects_bad_shapes() {
    let p = Conv3dParams::new(1, 1);
    let cases: Vec<Case<Conv3dParams>> = vec![
        (
            "rank-4 input",
            z(&[1, 3, 8, 8]),
            z(&[4, 3, 3, 3, 3]),
            None,
            p,
        ),
        (
            "rank-4 weight",
            z(&[1, 3, 4, 8, 8]),
            z(&[4, 3, 3, 3]),
            None,
            p,
        ),
        (
            "channel mismatch",
            z(&[1, 3, 4, 8, 8]),
            z(&[4, 5, 3, 3, 3]),
            None,
            p,
        ),
        (
            "bias length",
            z(&[1, 3, 4, 8, 8]),
            z(&[4, 3, 3, 3, 3]),
            Some(vec![0.0; 5]),
            p,
        ),
        (
            "kernel deeper than padded input",
            z(&[1, 3, 1, 8, 8]),
            z(&[4, 3, 5, 3, 3]),
            None,
            p,
        ),
        (
            "stride 0",
            z(&[1, 3, 4, 8, 8]),
            z(&[4, 3, 3, 3, 3]),
            None,
            Conv3dParams::new(0, 1),
        ),
    ];
    for (name, x, w, b, prm) in cases {
        is_err(
            name,
            k::conv3d(&x, &w, b.as_deref(), &prm),
            r::conv3d(&x, &w, b.as_deref(), &prm),
        );
    }
}

#[test]
fn transposed_convs_reject_bad_shapes() {
    let x = z(&[1, 4, 5, 5]);
    is_err(
        "2d channel mismatch",
        k::conv_transpose2d(&x, &z(&[3, 2, 4, 4]), None, (2, 2), (1, 1)),
        r::conv_transpose2d(&x, &z(&[3, 2, 4, 4]), None, (2, 2), (1, 1)),
    );
    is_err(
        "2d rank",
        k::conv_transpose2d(&z(&[4, 5, 5]), &z(&[4, 2, 4, 4]), None, (2, 2), (1, 1)),
        r::conv_transpose2d(&z(&[4, 5, 5]), &z(&[4, 2, 4, 4]), None, (2, 2), (1, 1)),
    );
    is_err(
        "2d bias",
        k::conv_transpose2d(&x, &z(&[4, 2, 4, 4]), Some(&[0.0; 3]), (2, 2), (1, 1)),
        r::conv_transpose2d(&x, &z(&[4, 2, 4, 4]), Some(&[0.0; 3]), (2, 2), (1, 1)),
    );
    is_err(
        "2d padding eats the output",
        k::conv_transpose2d(&z(&[1, 4, 1, 1]), &z(&[4, 2, 2, 2]), None, (2, 2), (1, 1)),
        r::conv_transpose2d(&z(&[1, 4, 1, 1]), &z(&[4, 2, 2, 2]), None, (2, 2), (1, 1)),
    );
    is_err(
        "2d stride 0",
        k::conv_transpose2d(&x, &z(&[4, 2, 4, 4]), None, (0, 2), (1, 1)),
        r::conv_transpose2d(&x, &z(&[4, 2, 4, 4]), None, (0, 2), (1, 1)),
    );
    let x3 = z(&[1, 4, 3, 5, 5]);
    is_err(
        "3d channel mismatch",
        k::conv_transpose3d(&x3, &z(&[2, 2, 4, 4, 4]), None, (2, 2, 2), (1, 1, 1)),
        r::conv_transpose3d(&x3, &z(&[2, 2, 4, 4, 4]), None, (2, 2, 2), (1, 1, 1)),
    );
    is_err(
        "3d rank",
        k::conv_transpose3d(&x, &z(&[4, 2, 4, 4, 4]), None, (2, 2, 2), (1, 1, 1)),
        r::conv_transpose3d(&x, &z(&[4, 2, 4, 4, 4]), None, (2, 2, 2), (1, 1, 1)),
    );
}

#[test]
fn linear_matmul_attention_sampling_reject_bad_shapes() {
    is_err(
        "linear in",
        k::linear(&z(&[2, 5]), &z(&[3, 4]), None),
        r::linear(&z(&[2, 5]), &z(&[3, 4]), None),
    );
    is_err(
        "linear w rank",
        k::linear(&z(&[2, 4]), &z(&[4]), None),
        r::linear(&z(&[2, 4]), &z(&[4]), None),
    );
    is_err(
        "linear bias",
        k::linear(&z(&[2, 4]), &z(&[3, 4]), Some(&[0.0; 2])),
        r::linear(&z(&[2, 4]), &z(&[3, 4]), Some(&[0.0; 2])),
    );
    is_err(
        "linear scalar",
        k::linear(&Tensor::scalar(1.0), &z(&[3, 1]), None),
        r::linear(&Tensor::scalar(1.0), &z(&[3, 1]), None),
    );
    let mm: Vec<(&str, Tensor, Tensor, bool)> = vec![
        ("inner", z(&[2, 3, 4]), z(&[2, 5, 6]), false),
        ("inner trans", z(&[2, 3, 4]), z(&[2, 6, 5]), true),
        ("batch", z(&[2, 3, 4]), z(&[3, 4, 6]), false),
        ("rank 4", z(&[1, 2, 3, 4]), z(&[2, 4, 6]), false),
        ("rank 1", z(&[4]), z(&[4, 6]), false),
    ];
    for (name, a, b, t) in mm {
        is_err(name, k::matmul(&a, &b, t), r::matmul(&a, &b, t));
    }
    let (q, kk, v) = (z(&[4, 5, 8]), z(&[4, 7, 8]), z(&[4, 7, 6]));
    let at: Vec<(&str, Tensor, Tensor, Tensor, Option<Tensor>)> = vec![
        ("q rank", z(&[5, 8]), kk.clone(), v.clone(), None),
        ("k dim", q.clone(), z(&[4, 7, 9]), v.clone(), None),
        ("k batch", q.clone(), z(&[3, 7, 8]), v.clone(), None),
        ("v len", q.clone(), kk.clone(), z(&[4, 6, 6]), None),
        (
            "mask shape",
            q.clone(),
            kk.clone(),
            v.clone(),
            Some(z(&[2, 5, 6])),
        ),
        (
            "mask batches",
            q.clone(),
            kk.clone(),
            v.clone(),
            Some(z(&[3, 5, 7])),
        ),
        ("no keys", q.clone(), z(&[4, 0, 8]), z(&[4, 0, 6]), None),
    ];
    for (name, q, kk, v, m) in at {
        is_err(
            name,
            k::attention(&q, &kk, &v, 1.0, m.as_ref(), None),
            r::attention(&q, &kk, &v, 1.0, m.as_ref(), None),
        );
    }
    is_err(
        "sample rank",
        k::grid_sample_1d(&z(&[2, 3, 1, 5]), &z(&[2, 4])),
        r::grid_sample_1d(&z(&[2, 3, 1, 5]), &z(&[2, 4])),
    );
    is_err(
        "sample batch",
        k::grid_sample_1d(&z(&[2, 3, 5]), &z(&[3, 4])),
        r::grid_sample_1d(&z(&[2, 3, 5]), &z(&[3, 4])),
    );
    is_err(
        "sample xs rank",
        k::grid_sample_1d(&z(&[2, 3, 5]), &z(&[2, 4, 1])),
        r::grid_sample_1d(&z(&[2, 3, 5]), &z(&[2, 4, 1])),
    );
}

/// Coordinates far outside the row (or huge) give zero, not an index overflow.
#[test]
fn grid_sample_1d_survives_extreme_coordinates() {
    let input = Tensor::from_fn(&[1, 2, 4], |i| i as f32 + 1.0);
    let xs = Tensor::new(&[1, 4], vec![-1e30, 1e30, f32::INFINITY, f32::NEG_INFINITY]).unwrap();
    for out in [
        k::grid_sample_1d(&input, &xs).unwrap(),
        r::grid_sample_1d(&input, &xs).unwrap(),
    ] {
        assert!(out.data().iter().all(|&v| v == 0.0), "{:?}", out.data());
    }
}
