//! Shapes that come from user input must come back as `Err`, never as a panic.
//! The `regression_*` tests pin bugs found while writing the golden tests.

use great_tensor::ops::{self, Pool2d};
use great_tensor::{Tensor, TensorError};

fn t(shape: &[usize]) -> Tensor {
    Tensor::from_fn(shape, |i| i as f32)
}

#[test]
fn wrong_rank_is_an_error() {
    let x3 = t(&[2, 3, 4]);
    assert!(matches!(
        ops::avg_pool2d(&x3, Pool2d::square(3, 2, 1)),
        Err(TensorError::Rank { expected: 4, .. })
    ));
    assert!(matches!(
        ops::adaptive_avg_pool1(&x3),
        Err(TensorError::Rank { .. })
    ));
    assert!(matches!(
        ops::adaptive_max_pool1(&x3),
        Err(TensorError::Rank { .. })
    ));
    assert!(matches!(
        ops::unfold(&x3, 3, 1, 1),
        Err(TensorError::Rank { .. })
    ));
    assert!(matches!(
        ops::fold(&t(&[1, 9, 4, 1]), 2, 2, 3, 1, 1),
        Err(TensorError::Rank { expected: 3, .. })
    ));
    let x1 = t(&[5]);
    assert!(ops::pad_zeros2d(&x1, 1, 1, 1, 1).is_err());
    assert!(ops::pad_replicate2d(&x1, 1, 1, 1, 1).is_err());
    assert!(ops::crop2d(&x1, 0, 0, 1, 1).is_err());
    assert!(ops::interpolate_bilinear_ac(&t(&[4, 4]), 8, 8).is_err());
    assert!(ops::interpolate_nearest(&t(&[4, 4]), 8, 8).is_err());
    assert!(ops::instance_norm(&t(&[4, 4]), 1e-5).is_err());
    assert!(x3.dims4("test").is_err());
    assert!(t(&[1, 2, 3, 4]).dims5("test").is_err());
}

#[test]
fn bad_axes_are_errors() {
    let x = t(&[2, 3, 4, 5]);
    assert!(matches!(
        ops::softmax(&x, 4),
        Err(TensorError::Axis { axis: 4, .. })
    ));
    assert!(ops::sink_softmax(&x, 7, 1e-6).is_err());
    assert!(ops::mean_axis(&x, 4).is_err());
    assert!(ops::sum_axis(&x, 4).is_err());
    assert!(ops::max_axis(&x, 4).is_err());
    assert!(ops::layer_norm_axis(&x, 4, &[1.0; 5], &[0.0; 5], 1e-5).is_err());
    assert!(ops::narrow(&x, 4, 0, 1).is_err());
    assert!(ops::roll(&x, &[1], &[4]).is_err());
    assert!(
        ops::roll(&x, &[1, 2], &[0]).is_err(),
        "shifts and axes differ in length"
    );
    assert!(ops::permute(&x, &[0, 1, 2]).is_err(), "too few axes");
    assert!(ops::permute(&x, &[0, 1, 1, 2]).is_err(), "repeated axis");
    assert!(
        ops::permute(&x, &[0, 1, 2, 4]).is_err(),
        "axis out of range"
    );
    assert!(x.clone().squeeze(0).is_err(), "axis of size 2");
    assert!(x.clone().unsqueeze(5).is_err());
}

#[test]
fn mismatched_cat_is_an_error() {
    let a = t(&[1, 2, 3, 4]);
    assert!(matches!(
        ops::cat(&[&a, &t(&[1, 2, 5, 4])], 1),
        Err(TensorError::ShapeMismatch { .. })
    ));
    assert!(ops::cat(&[&a, &t(&[1, 2, 3])], 1).is_err(), "rank differs");
    assert!(ops::cat(&[&a, &a], 4).is_err(), "axis out of range");
    assert!(ops::cat(&[], 0).is_err(), "nothing to concatenate");
    assert_eq!(
        ops::cat(&[&a, &t(&[1, 5, 3, 4])], 1).unwrap().shape(),
        &[1, 7, 3, 4]
    );
}

#[test]
fn bad_split_sizes_are_errors() {
    let x = t(&[2, 6, 3]);
    assert!(ops::split(&x, &[1, 2], 1).is_err(), "sum too small");
    assert!(ops::split(&x, &[4, 4], 1).is_err(), "sum too large");
    assert!(
        ops::split(&x, &[usize::MAX, 7], 1).is_err(),
        "sum overflows"
    );
    assert!(ops::split(&x, &[6], 3).is_err(), "axis out of range");
    assert!(
        ops::chunk(&x, 4, 1).is_err(),
        "6 does not split into 4 equal chunks"
    );
    assert!(ops::chunk(&x, 0, 1).is_err());
    assert!(ops::narrow(&x, 1, 5, 2).is_err());
    assert!(
        ops::narrow(&x, 1, usize::MAX, 2).is_err(),
        "start + len overflows"
    );
    assert!(ops::crop2d(&t(&[1, 1, 4, 4]), 2, 0, 3, 4).is_err());
}

#[test]
fn bad_parameters_are_errors() {
    let x = t(&[1, 2, 5, 5]);
    // Broadcasting: 3 against 4 in the last axis.
    assert!(ops::add(&x, &t(&[1, 2, 5, 4])).is_err());
    assert!(ops::mul(&x, &t(&[3, 1, 1])).is_err());
    let mut y = x.clone();
    assert!(
        ops::add_(&mut y, &t(&[2, 2, 5, 5])).is_err(),
        "b must broadcast into a"
    );
    assert!(ops::mul_(&mut y, &t(&[4])).is_err());
    assert!(ops::add_relu_(&mut y, &t(&[2, 2, 5, 5])).is_err());
    // Pooling: stride 0, kernel larger than the padded input, padding over half the kernel.
    let pool = |k, s, p| Pool2d::square(k, s, p);
    assert!(ops::avg_pool2d(&x, pool(3, 0, 1)).is_err());
    assert!(ops::avg_pool2d(&x, pool(9, 1, 1)).is_err());
    assert!(ops::avg_pool2d(&x, pool(3, 1, 2)).is_err());
    assert!(ops::avg_pool2d(&x, pool(0, 1, 0)).is_err());
    // unfold / fold: kernel larger than the input, wrong column count.
    assert!(ops::unfold(&x, 7, 0, 1).is_err());
    assert!(ops::unfold(&x, 3, 1, 0).is_err());
    assert!(
        ops::fold(&t(&[1, 18, 24]), 5, 5, 3, 1, 1).is_err(),
        "L must be 25"
    );
    assert!(ops::fold(&t(&[1, 17, 25]), 5, 5, 3, 1, 1).is_err(), "C*k*k");
    // Norm parameters of the wrong length.
    assert!(ops::batch_norm(&x, &[0.0; 3], &[1.0; 2], &[1.0; 2], &[0.0; 2], 1e-5).is_err());
    assert!(ops::layer_norm_axis(&x, 1, &[1.0; 3], &[0.0; 2], 1e-5).is_err());
    // Resizing to or from nothing; odd embedding widths.
    assert!(ops::interpolate_bilinear_ac(&x, 0, 4).is_err());
    assert!(ops::interpolate_nearest(&t(&[1, 1, 0, 3]), 2, 2).is_err());
    assert!(ops::sine_position_embedding(7, 4, 4).is_err());
    assert!(ops::sine_position_embedding(0, 4, 4).is_err());
    // Construction and reshape.
    assert!(Tensor::new(&[2, 3], vec![0.0; 5]).is_err());
    assert!(x.clone().reshape(&[3, 9]).is_err());
}

/// softmax over an axis followed by an empty one used to call `par_chunks_mut(0)`, which
/// panics; it is now a no-op, as in torch.
#[test]
fn regression_softmax_with_empty_trailing_axis() {
    let x = Tensor::zeros(&[2, 3, 0]);
    assert_eq!(ops::softmax(&x, 1).unwrap().shape(), &[2, 3, 0]);
    assert_eq!(ops::sink_softmax(&x, 0, 1e-6).unwrap().shape(), &[2, 3, 0]);
}

/// pad_zeros2d of an empty plane counted planes as len / (h * w) = 0 and then failed to
/// build its own output; padding [1, 2, 0, 3] by 1 gives zeros of [1, 2, 2, 5].
#[test]
fn regression_pad_zeros_of_empty_plane() {
    let y = ops::pad_zeros2d(&Tensor::zeros(&[1, 2, 0, 3]), 1, 1, 1, 1).unwrap();
    assert_eq!(y.shape(), &[1, 2, 2, 5]);
    assert!(y.data().iter().all(|&v| v == 0.0));
}

/// adaptive_max_pool1 folded with `f32::max`, which drops NaN; torch propagates it.
#[test]
fn regression_adaptive_max_propagates_nan() {
    let mut x = Tensor::from_fn(&[1, 2, 2, 2], |i| i as f32);
    x.data_mut()[1] = f32::NAN;
    let y = ops::adaptive_max_pool1(&x).unwrap();
    assert!(y.data()[0].is_nan());
    assert_eq!(y.data()[1], 7.0);
    let z = ops::max_axis(&x, 3).unwrap();
    assert!(z.data()[0].is_nan());
}

/// The batched-transpose fast path of `permute` (NCHW <-> NHWC and other block swaps)
/// gives exactly what the general ndarray path gives.
#[test]
fn permute_block_swaps_match_the_general_path() {
    use great_tensor::ops::permute;
    use great_tensor::Tensor;
    let cases: &[(&[usize], &[usize])] = &[
        (&[2, 5, 7, 3], &[0, 2, 3, 1]),
        (&[2, 7, 3, 5], &[0, 3, 1, 2]),
        (&[33, 70], &[1, 0]),
        (&[3, 40, 65], &[0, 2, 1]),
        (&[2, 3, 4, 5, 6], &[0, 1, 4, 2, 3]),
        (&[2, 3, 4, 5, 6], &[3, 4, 0, 1, 2]),
        (&[1, 162, 1, 1], &[0, 2, 3, 1]),
    ];
    for (shape, axes) in cases {
        let x = Tensor::from_fn(shape, |i| i as f32 * 0.5 - 3.0);
        let fast = permute(&x, axes).unwrap();
        let general = Tensor::from_array(x.view().permuted_axes(axes.to_vec()));
        assert_eq!(fast.shape(), general.shape(), "{shape:?} {axes:?}");
        assert_eq!(fast.data(), general.data(), "{shape:?} {axes:?}");
    }
}
