//! The depth-sliced 3x3x3 convolution (cc_stem.1) against the plain 3-D convolution.

use great_model::layers::{Conv3d, DepthSlicedConv3d};
use great_tensor::testing::{assert_close, Rng, DOT};
use great_tensor::Tensor;
use great_weights::Weights;
use std::collections::HashMap;

#[test]
fn depth_sliced_conv3d_is_conv3d() {
    let mut rng = Rng::new(41);
    // Winograd-sized (>= 16 channels) and small layers; D = 1 and odd H/W included.
    for (c, o, d, h, w) in [(20, 18, 5, 7, 9), (3, 4, 1, 5, 6), (16, 16, 2, 3, 3)] {
        let x = rng.tensor(&[1, c, d, h, w]);
        let mut m = HashMap::new();
        m.insert("conv.weight".to_string(), rng.tensor(&[o, c, 3, 3, 3]));
        m.insert("conv.bias".to_string(), rng.tensor(&[o]));
        let wts = Weights::from_tensors(m);
        let conv =
            Conv3d::load(&wts.pp("conv"), c, o, (3, 3, 3), (1, 1, 1), (1, 1, 1), true).unwrap();
        let whole = conv.forward(&x).unwrap();
        let sliced = DepthSlicedConv3d::from_conv3d(&conv).unwrap();
        let mut out = Tensor::full(&[1, o, d, h, w], f32::NAN);
        let slice = |i: usize| {
            great_tensor::ops::narrow(&x, 2, i, 1)
                .unwrap()
                .squeeze(2)
                .unwrap()
        };
        sliced
            .forward_slices(
                d,
                |i| Ok(slice(i)),
                |i, y| Ok(great_volume::put_depth_slice(&mut out, i, &y)?),
            )
            .unwrap();
        assert_close(&format!("c{c} o{o} d{d}"), &out, &whole, DOT);
    }
    // Only 3x3x3 stride-1 padding-1 convolutions can be sliced.
    let mut m = HashMap::new();
    m.insert("conv.weight".to_string(), rng.tensor(&[4, 3, 3, 3, 3]));
    let wts = Weights::from_tensors(m);
    let strided = Conv3d::load(
        &wts.pp("conv"),
        3,
        4,
        (3, 3, 3),
        (2, 2, 2),
        (1, 1, 1),
        false,
    )
    .unwrap();
    assert!(DepthSlicedConv3d::from_conv3d(&strided).is_err());
}
