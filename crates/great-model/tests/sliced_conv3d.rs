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

/// Two sliced convolutions chained through `stream` (cc_stem.1 feeding cc_stem.2 slice by
/// slice, the volume between them never built) give the two 3-D convolutions in a row,
/// for volumes of 1, 2 and 5 slices; nothing comes out of a stream that got no input.
#[test]
fn chained_depth_sliced_convs_are_two_conv3d() {
    let mut rng = Rng::new(43);
    let conv = |rng: &mut Rng, c: usize, o: usize| {
        let mut m = HashMap::new();
        m.insert("conv.weight".to_string(), rng.tensor(&[o, c, 3, 3, 3]));
        m.insert("conv.bias".to_string(), rng.tensor(&[o]));
        let wts = Weights::from_tensors(m);
        Conv3d::load(&wts.pp("conv"), c, o, (3, 3, 3), (1, 1, 1), (1, 1, 1), true).unwrap()
    };
    for (c, mid, o, d, h, w) in [
        (20, 18, 6, 5, 7, 9),
        (16, 17, 16, 1, 5, 6),
        (3, 4, 2, 2, 3, 3),
    ] {
        let (first, second) = (conv(&mut rng, c, mid), conv(&mut rng, mid, o));
        let x = rng.tensor(&[1, c, d, h, w]);
        let whole = second.forward(&first.forward(&x).unwrap()).unwrap();
        let (s1, s2) = (
            DepthSlicedConv3d::from_conv3d(&first).unwrap(),
            DepthSlicedConv3d::from_conv3d(&second).unwrap(),
        );
        let mut out = Tensor::full(&[1, o, d, h, w], f32::NAN);
        let mut stream = s2.stream();
        let mut seen = Vec::new();
        let mut put = |(i, y): (usize, Tensor), seen: &mut Vec<usize>| {
            seen.push(i);
            great_volume::put_depth_slice(&mut out, i, &y).unwrap();
        };
        s1.forward_slices(
            d,
            |i| Ok(great_tensor::ops::narrow(&x, 2, i, 1)?.squeeze(2)?),
            |_, y| {
                if let Some(done) = stream.push(&y)? {
                    put(done, &mut seen);
                }
                Ok(())
            },
        )
        .unwrap();
        put(stream.finish().unwrap().expect("a last slice"), &mut seen);
        assert_eq!(
            seen,
            (0..d).collect::<Vec<_>>(),
            "slices in order, once each"
        );
        assert_close(&format!("c{c} mid{mid} o{o} d{d}"), &out, &whole, DOT);
    }
    let idle = DepthSlicedConv3d::from_conv3d(&conv(&mut rng, 3, 4)).unwrap();
    assert!(idle.stream().finish().unwrap().is_none());
}

/// The slices are the sum tap1(x[d]) + tap0(x[d-1]) + tap2(x[d+1]) of three separate 2-D
/// convolutions, added in that order, to the bit (the stacked convolution that computes
/// the three taps at once changes which kernels share an input transform, not a sum).
#[test]
fn depth_sliced_conv3d_is_three_2d_convolutions_bitwise() {
    use great_kernels::{Conv2dParams, PreparedConv2d};
    let mut rng = Rng::new(43);
    for (c, o, d, h, w) in [(20, 18, 5, 7, 9), (3, 4, 1, 5, 6), (16, 16, 3, 10, 12)] {
        let x = rng.tensor(&[1, c, d, h, w]);
        let weight = rng.tensor(&[o, c, 3, 3, 3]);
        let bias = rng.tensor(&[o]);
        let mut m = HashMap::new();
        m.insert("conv.weight".to_string(), weight.clone());
        m.insert("conv.bias".to_string(), bias.clone());
        let wts = Weights::from_tensors(m);
        let conv =
            Conv3d::load(&wts.pp("conv"), c, o, (3, 3, 3), (1, 1, 1), (1, 1, 1), true).unwrap();
        let tap = |kd: usize| {
            let t: Vec<f32> = (0..o * c)
                .flat_map(|i| weight.data()[(i * 3 + kd) * 9..(i * 3 + kd + 1) * 9].to_vec())
                .collect();
            let b = (kd == 1).then(|| bias.data().to_vec());
            PreparedConv2d::new(
                Tensor::new(&[o, c, 3, 3], t).unwrap(),
                b,
                Conv2dParams::new(1, 1),
            )
            .unwrap()
        };
        let taps = [tap(0), tap(1), tap(2)];
        let slice = |i: usize| {
            great_tensor::ops::narrow(&x, 2, i, 1)
                .unwrap()
                .squeeze(2)
                .unwrap()
        };
        let sliced = DepthSlicedConv3d::from_conv3d(&conv).unwrap();
        let mut got = Vec::new();
        sliced
            .forward_slices(
                d,
                |i| Ok(slice(i)),
                |_, y| {
                    got.push(y);
                    Ok(())
                },
            )
            .unwrap();
        for (i, y) in got.iter().enumerate() {
            let mut want = taps[1].forward(&slice(i)).unwrap();
            if i > 0 {
                great_tensor::ops::add_(&mut want, &taps[0].forward(&slice(i - 1)).unwrap())
                    .unwrap();
            }
            if i + 1 < d {
                great_tensor::ops::add_(&mut want, &taps[2].forward(&slice(i + 1)).unwrap())
                    .unwrap();
            }
            let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(y), bits(&want), "c{c} o{o} slice {i}");
        }
    }
}
