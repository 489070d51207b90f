//! Every op of great-tensor against torch goldens (tools/goldens/tensor_ops.py).
//!
//! The golden file stores float32 inputs, float64 results computed by torch from exactly
//! those inputs, and the integer parameters of each case. Each op is compared with the
//! tolerance of `great_tensor::testing` that covers its f32 rounding; layout ops, max and
//! nearest resizing move values without arithmetic and must be bit-exact.
//! `every_golden_tensor_is_checked` runs all checks on one file and fails if a tensor in it
//! was never read, so a case added to the script cannot go silently untested.

use great_tensor::ops::{self, Pool2d};
use great_tensor::testing::{
    assert_close, diff_stats, load_golden, testdata, Tolerance, ELEMENTWISE, PROBABILITY, REDUCTION,
};
use great_tensor::Tensor;
use std::cell::RefCell;
use std::collections::{HashMap, HashSet};

type Copying = fn(&Tensor) -> Tensor;
type InPlace = fn(&mut Tensor);
type Check = fn(&Goldens);

struct Goldens {
    map: HashMap<String, Tensor>,
    used: RefCell<HashSet<String>>,
}

impl Goldens {
    fn load() -> Self {
        Self {
            map: load_golden(&testdata("ops/tensor_ops.safetensors")),
            used: RefCell::new(HashSet::new()),
        }
    }

    fn has(&self, name: &str) -> bool {
        self.map.contains_key(name)
    }

    fn t(&self, name: &str) -> &Tensor {
        self.used.borrow_mut().insert(name.to_string());
        self.map.get(name).unwrap_or_else(|| {
            panic!("golden tensor {name} missing; rerun tools/goldens/tensor_ops.py")
        })
    }

    fn ints(&self, name: &str) -> Vec<i64> {
        self.t(name).data().iter().map(|&v| v as i64).collect()
    }

    fn usizes(&self, name: &str) -> Vec<usize> {
        self.ints(name).into_iter().map(|v| v as usize).collect()
    }

    /// Compares `actual` with golden `name` within `tol`. With GOLDEN_VERBOSE set, prints
    /// how much of the tolerance each case uses (worst ratio 1.0 = at the bound).
    fn close(&self, name: &str, actual: &Tensor, tol: Tolerance) {
        let e = self.t(name);
        if std::env::var_os("GOLDEN_VERBOSE").is_some() && actual.shape() == e.shape() {
            let s = diff_stats(actual.data(), e.data(), tol);
            eprintln!(
                "{name:32} max |d| {:.2e}  worst ratio {:.3}",
                s.max, s.worst_ratio
            );
        }
        assert_close(name, actual, e, tol);
    }

    /// Bit-exact comparison (values only moved, never computed).
    fn exact(&self, name: &str, actual: &Tensor) {
        let e = self.t(name);
        assert_eq!(actual.shape(), e.shape(), "{name}: shape");
        for (i, (a, b)) in actual.data().iter().zip(e.data()).enumerate() {
            assert!(
                a.to_bits() == b.to_bits(),
                "{name}: element {i}: {a} != {b}"
            );
        }
    }

    fn unused(&self) -> Vec<String> {
        let used = self.used.borrow();
        let mut v: Vec<String> = self
            .map
            .keys()
            .filter(|k| !used.contains(*k))
            .cloned()
            .collect();
        v.sort();
        v
    }
}

fn check_activations(g: &Goldens) {
    let x = g.t("act.x");
    g.close("relu.out", &ops::relu(x), ELEMENTWISE);
    g.close("relu6.out", &ops::relu6(x), ELEMENTWISE);
    g.close(
        "leaky_relu.out",
        &ops::leaky_relu(x, ops::LEAKY_SLOPE),
        ELEMENTWISE,
    );
    g.close("silu.out", &ops::silu(x), ELEMENTWISE);
    g.close("sigmoid.out", &ops::sigmoid(x), ELEMENTWISE);
    g.close("tanh.out", &ops::tanh(x), ELEMENTWISE);
    // The in-place forms must agree with the copying ones bit for bit.
    let pairs: [(Copying, InPlace); 5] = [
        (ops::relu, ops::relu_),
        (ops::relu6, ops::relu6_),
        (ops::sigmoid, ops::sigmoid_),
        (ops::silu, ops::silu_),
        (ops::tanh, ops::tanh_),
    ];
    for (f, f_) in pairs {
        let mut y = x.clone();
        f_(&mut y);
        assert_eq!(y, f(x));
    }
    let mut y = x.clone();
    ops::leaky_relu_(&mut y, ops::LEAKY_SLOPE);
    assert_eq!(y, ops::leaky_relu(x, ops::LEAKY_SLOPE));
}

fn check_binary(g: &Goldens) {
    for tag in ["same", "chan", "trail", "scalar", "both"] {
        let a = g.t(&format!("binary.{tag}.a"));
        let b = g.t(&format!("binary.{tag}.b"));
        let p = format!("binary.{tag}");
        g.close(&format!("{p}.add"), &ops::add(a, b).unwrap(), ELEMENTWISE);
        g.close(&format!("{p}.sub"), &ops::sub(a, b).unwrap(), ELEMENTWISE);
        g.close(&format!("{p}.mul"), &ops::mul(a, b).unwrap(), ELEMENTWISE);
        g.close(&format!("{p}.div"), &ops::div(a, b).unwrap(), ELEMENTWISE);
        // In place: `b` broadcasts into `a` whenever the result has `a`'s shape.
        if ops::broadcast_shape("test", a.shape(), b.shape()).unwrap() == a.shape() {
            let mut s = a.clone();
            ops::add_(&mut s, b).unwrap();
            g.close(&format!("{p}.add"), &s, ELEMENTWISE);
            // The fused residual end: the bits of add_ then relu_.
            let mut r = a.clone();
            ops::add_relu_(&mut r, b).unwrap();
            ops::relu_(&mut s);
            assert!(
                r.data()
                    .iter()
                    .zip(s.data())
                    .all(|(x, y)| x.to_bits() == y.to_bits()),
                "{p}: add_relu_ differs from add_ then relu_"
            );
            let mut m = a.clone();
            ops::mul_(&mut m, b).unwrap();
            g.close(&format!("{p}.mul"), &m, ELEMENTWISE);
        }
    }
}

fn check_layout(g: &Goldens) {
    for tag in ["a", "b"] {
        let x = g.t(&format!("permute.{tag}.x"));
        let axes = g.usizes(&format!("permute.{tag}.p"));
        g.exact(
            &format!("permute.{tag}.out"),
            &ops::permute(x, &axes).unwrap(),
        );
    }
    for axis in 0..4 {
        let parts: Vec<&Tensor> = (0..3).map(|i| g.t(&format!("cat.ax{axis}.x{i}"))).collect();
        let a = g.usizes(&format!("cat.ax{axis}.p"))[0];
        g.exact(&format!("cat.ax{axis}.out"), &ops::cat(&parts, a).unwrap());
    }
    let x = g.t("narrow.x");
    for tag in ["c", "w", "n"] {
        let p = g.usizes(&format!("narrow.{tag}.p"));
        g.exact(
            &format!("narrow.{tag}.out"),
            &ops::narrow(x, p[0], p[1], p[2]).unwrap(),
        );
    }
    let x = g.t("split.x");
    let sizes = g.usizes("split.sizes");
    let parts = ops::split(x, &sizes, 1).unwrap();
    assert_eq!(parts.len(), 3);
    for (i, t) in parts.iter().enumerate() {
        g.exact(&format!("split.out{i}"), t);
    }
    let parts = ops::chunk(x, 3, 1).unwrap();
    assert_eq!(parts.len(), 3);
    for (i, t) in parts.iter().enumerate() {
        g.exact(&format!("chunk.out{i}"), t);
    }
    for (xname, tag) in [
        ("roll.x", "neg"),
        ("roll.x", "big"),
        ("roll.x", "full"),
        ("roll.x", "chan"),
        ("roll.swin.x", "swin"),
    ] {
        let x = g.t(xname);
        let shifts: Vec<isize> = g
            .ints(&format!("roll.{tag}.shifts"))
            .into_iter()
            .map(|v| v as isize)
            .collect();
        let dims = g.usizes(&format!("roll.{tag}.dims"));
        g.exact(
            &format!("roll.{tag}.out"),
            &ops::roll(x, &shifts, &dims).unwrap(),
        );
    }
    let x = g.t("pad.x");
    for tag in ["a", "b", "c"] {
        let p = g.usizes(&format!("pad.{tag}.p"));
        let r = ops::pad_replicate2d(x, p[0], p[1], p[2], p[3]).unwrap();
        g.exact(&format!("pad.{tag}.replicate"), &r);
        let z = ops::pad_zeros2d(x, p[0], p[1], p[2], p[3]).unwrap();
        g.exact(&format!("pad.{tag}.zeros"), &z);
        // Cropping the padding off again gives the input back (InputPadder.unpad).
        let h = x.shape()[2];
        let w = x.shape()[3];
        assert_eq!(&ops::crop2d(&r, p[2], p[0], h, w).unwrap(), x);
        assert_eq!(&ops::crop2d(&z, p[2], p[0], h, w).unwrap(), x);
    }
    let p = g.usizes("crop.p");
    g.exact("crop.out", &ops::crop2d(x, p[0], p[1], p[2], p[3]).unwrap());
}

fn check_reductions(g: &Goldens) {
    let x = g.t("softmax.x");
    for axis in 0..4 {
        let a = g.usizes(&format!("softmax.ax{axis}.p"))[0];
        g.close(
            &format!("softmax.ax{axis}.out"),
            &ops::softmax(x, a).unwrap(),
            PROBABILITY,
        );
        g.close(
            &format!("sink_softmax.ax{axis}.out"),
            &ops::sink_softmax(x, a, 1e-6).unwrap(),
            PROBABILITY,
        );
    }
    let x = g.t("softmax.row312.x");
    g.close(
        "softmax.row312.out",
        &ops::softmax(x, 1).unwrap(),
        PROBABILITY,
    );
    g.close(
        "sink_softmax.row312.out",
        &ops::sink_softmax(x, 1, 1e-6).unwrap(),
        PROBABILITY,
    );
    let x = g.t("sink_softmax.vol.x");
    g.close(
        "sink_softmax.vol.out",
        &ops::sink_softmax(x, 1, 1e-6).unwrap(),
        PROBABILITY,
    );

    let x = g.t("reduce.x");
    for axis in 0..4 {
        let a = g.usizes(&format!("reduce.ax{axis}.p"))[0];
        g.close(
            &format!("mean.ax{axis}.out"),
            &ops::mean_axis(x, a).unwrap(),
            REDUCTION,
        );
        g.close(
            &format!("sum.ax{axis}.out"),
            &ops::sum_axis(x, a).unwrap(),
            REDUCTION,
        );
        g.exact(&format!("max.ax{axis}.out"), &ops::max_axis(x, a).unwrap());
    }
    let x = g.t("reduce.long.x");
    g.close("mean.long.out", &ops::mean_axis(x, 2).unwrap(), REDUCTION);
    g.close("sum.long.out", &ops::sum_axis(x, 2).unwrap(), REDUCTION);
}

fn check_norms(g: &Goldens) {
    let x = g.t("batch_norm.x");
    let v = |n: &str| g.t(&format!("batch_norm.{n}")).data().to_vec();
    let y = ops::batch_norm(x, &v("mean"), &v("var"), &v("weight"), &v("bias"), 1e-5).unwrap();
    g.close("batch_norm.out", &y, ELEMENTWISE);
    for tag in ["4d", "5d", "offset", "big", "small_var"] {
        let x = g.t(&format!("instance_norm.{tag}.x"));
        let y = ops::instance_norm(x, 1e-5).unwrap();
        g.close(&format!("instance_norm.{tag}.out"), &y, REDUCTION);
        let mut z = x.clone();
        ops::instance_norm_(&mut z, 1e-5).unwrap();
        assert_eq!(z, y, "instance_norm_ must equal instance_norm");
    }
    for tag in ["chan", "last", "c128", "tiny_chan", "tiny_last"] {
        let x = g.t(&format!("layer_norm.{tag}.x"));
        let w = g.t(&format!("layer_norm.{tag}.weight")).data().to_vec();
        let b = g.t(&format!("layer_norm.{tag}.bias")).data().to_vec();
        let p = g.usizes(&format!("layer_norm.{tag}.p"));
        let eps = p[1] as f32 * 1e-6;
        let y = ops::layer_norm_axis(x, p[0], &w, &b, eps).unwrap();
        g.close(&format!("layer_norm.{tag}.out"), &y, REDUCTION);
    }
}

fn check_pooling(g: &Goldens) {
    for tag in [
        "pool2x_odd",
        "pool2x_even",
        "pool4x_odd",
        "pool4x_even",
        "row_odd",
        "row_even",
        "exclude_pad",
        "k1",
    ] {
        let x = g.t(&format!("avg_pool.{tag}.x"));
        let p = g.usizes(&format!("avg_pool.{tag}.p"));
        let pool = Pool2d {
            kernel: (p[0], p[1]),
            stride: (p[2], p[3]),
            padding: (p[4], p[5]),
            count_include_pad: p[6] == 1,
        };
        g.close(
            &format!("avg_pool.{tag}.out"),
            &ops::avg_pool2d(x, pool).unwrap(),
            ELEMENTWISE,
        );
    }
    assert_eq!(Pool2d::square(3, 2, 1), {
        Pool2d {
            kernel: (3, 3),
            stride: (2, 2),
            padding: (1, 1),
            count_include_pad: true,
        }
    });
    for tag in ["small", "big"] {
        let x = g.t(&format!("adaptive.{tag}.x"));
        let avg = ops::adaptive_avg_pool1(x).unwrap();
        g.close(&format!("adaptive.{tag}.avg"), &avg, REDUCTION);
        g.exact(
            &format!("adaptive.{tag}.max"),
            &ops::adaptive_max_pool1(x).unwrap(),
        );
    }
}

fn check_resize(g: &Goldens) {
    for tag in ["up2", "up_frac", "down", "to1"] {
        let x = g.t(&format!("nearest.{tag}.x"));
        let p = g.usizes(&format!("nearest.{tag}.p"));
        g.exact(
            &format!("nearest.{tag}.out"),
            &ops::interpolate_nearest(x, p[0], p[1]).unwrap(),
        );
    }
    for tag in ["up4", "up_frac", "gru", "down", "to1", "from1", "gru_full"] {
        let x = g.t(&format!("bilinear.{tag}.x"));
        let p = g.usizes(&format!("bilinear.{tag}.p"));
        g.close(
            &format!("bilinear.{tag}.out"),
            &ops::interpolate_bilinear_ac(x, p[0], p[1]).unwrap(),
            ELEMENTWISE,
        );
    }
}

fn check_resize_antialiased(g: &Goldens) {
    for tag in ["half", "frac", "up", "row"] {
        let x = g.t(&format!("resize_aa.{tag}.x"));
        let p = g.usizes(&format!("resize_aa.{tag}.p"));
        g.close(
            &format!("resize_aa.{tag}.out"),
            &ops::resize_antialiased(x, p[0], p[1]).unwrap(),
            ELEMENTWISE,
        );
    }
}

fn check_unfold_fold(g: &Goldens) {
    for tag in ["k3", "k5", "k7", "k1"] {
        let x = g.t(&format!("unfold.{tag}.x"));
        let p = g.usizes(&format!("unfold.{tag}.p"));
        g.exact(
            &format!("unfold.{tag}.out"),
            &ops::unfold(x, p[0], p[1], p[2]).unwrap(),
        );
        let cols = g.t(&format!("fold.{tag}.x"));
        let p = g.usizes(&format!("fold.{tag}.p"));
        let y = ops::fold(cols, p[0], p[1], p[2], p[3], p[4]).unwrap();
        g.close(&format!("fold.{tag}.out"), &y, ELEMENTWISE);
    }
}

fn check_position(g: &Goldens) {
    for tag in ["a", "b", "c", "d"] {
        let p = g.usizes(&format!("position.{tag}.p"));
        let y = ops::sine_position_embedding(p[0], p[1], p[2]).unwrap();
        // Against the float64 truth, and against the float32 embedding the official module
        // actually adds (it is built in float32 even when the model runs in float64).
        g.close(&format!("position.{tag}.out"), &y, ELEMENTWISE);
        g.close(&format!("position.{tag}.f32"), &y, ELEMENTWISE);
    }
}

const ALL: [(&str, Check); 10] = [
    ("activations", check_activations),
    ("binary", check_binary),
    ("layout", check_layout),
    ("reductions", check_reductions),
    ("norms", check_norms),
    ("pooling", check_pooling),
    ("resize", check_resize),
    ("resize_antialiased", check_resize_antialiased),
    ("unfold_fold", check_unfold_fold),
    ("position", check_position),
];

#[test]
fn activations() {
    check_activations(&Goldens::load());
}
#[test]
fn binary_broadcasting() {
    check_binary(&Goldens::load());
}
#[test]
fn layout() {
    check_layout(&Goldens::load());
}
#[test]
fn reductions() {
    check_reductions(&Goldens::load());
}
#[test]
fn norms() {
    check_norms(&Goldens::load());
}
#[test]
fn pooling() {
    check_pooling(&Goldens::load());
}
#[test]
fn resize() {
    check_resize(&Goldens::load());
}
#[test]
fn resize_antialiased() {
    check_resize_antialiased(&Goldens::load());
}
#[test]
fn unfold_fold() {
    check_unfold_fold(&Goldens::load());
}
#[test]
fn position_embedding() {
    check_position(&Goldens::load());
}

#[test]
fn every_golden_tensor_is_checked() {
    let g = Goldens::load();
    assert!(g.has("act.x"), "golden file looks empty");
    for (_, f) in ALL {
        f(&g);
    }
    let unused = g.unused();
    assert!(
        unused.is_empty(),
        "golden tensors never checked: {unused:?}"
    );
}

/// The goldens and tolerances are sharp enough to reject the plausible wrong versions of an
/// op: plain softmax for sink softmax, a swapped LayerNorm eps, a missing InstanceNorm or
/// BatchNorm eps, count_include_pad ignored, nearest for bilinear.
#[test]
fn goldens_reject_near_misses() {
    let g = Goldens::load();
    let rejects = |name: &str, wrong: &Tensor, tol: Tolerance| {
        let s = diff_stats(wrong.data(), g.t(name).data(), tol);
        assert!(
            s.worst_ratio > 1.0,
            "{name}: a wrong op passes (ratio {})",
            s.worst_ratio
        );
    };
    let x = g.t("sink_softmax.vol.x");
    rejects(
        "sink_softmax.vol.out",
        &ops::softmax(x, 1).unwrap(),
        PROBABILITY,
    );
    let x = g.t("softmax.row312.x");
    rejects(
        "sink_softmax.row312.out",
        &ops::softmax(x, 1).unwrap(),
        PROBABILITY,
    );

    for (tag, wrong_eps) in [("tiny_chan", 1e-5), ("tiny_last", 1e-6)] {
        let x = g.t(&format!("layer_norm.{tag}.x"));
        let w = g.t(&format!("layer_norm.{tag}.weight")).data().to_vec();
        let b = g.t(&format!("layer_norm.{tag}.bias")).data().to_vec();
        let axis = g.usizes(&format!("layer_norm.{tag}.p"))[0];
        let y = ops::layer_norm_axis(x, axis, &w, &b, wrong_eps).unwrap();
        rejects(&format!("layer_norm.{tag}.out"), &y, REDUCTION);
    }
    let x = g.t("instance_norm.small_var.x");
    let y = ops::instance_norm(x, 0.0).unwrap();
    rejects("instance_norm.small_var.out", &y, REDUCTION);
    let v = |n: &str| g.t(&format!("batch_norm.{n}")).data().to_vec();
    let y = ops::batch_norm(
        g.t("batch_norm.x"),
        &v("mean"),
        &v("var"),
        &v("weight"),
        &v("bias"),
        0.0,
    )
    .unwrap();
    rejects("batch_norm.out", &y, ELEMENTWISE);

    let x = g.t("avg_pool.exclude_pad.x");
    let y = ops::avg_pool2d(x, Pool2d::square(3, 2, 1)).unwrap();
    rejects("avg_pool.exclude_pad.out", &y, ELEMENTWISE);
    let x = g.t("bilinear.up_frac.x");
    let y = ops::interpolate_nearest(x, 11, 17).unwrap();
    rejects("bilinear.up_frac.out", &y, ELEMENTWISE);
    // Shrinking without antialiasing (plain bilinear reads 2 of every 2.6 source pixels).
    let x = g.t("resize_aa.frac.x");
    let y = ops::interpolate_bilinear_ac(x, 5, 8).unwrap();
    rejects("resize_aa.frac.out", &y, ELEMENTWISE);
}

/// torch's activations keep NaN (and map +-inf as the formula says); a port that turns NaN
/// into 0 (`f32::max(NaN, 0.0)` does) hides a broken weight or input behind a plausible
/// output. Checked for the copying and the in-place form of each.
#[test]
fn activations_propagate_nan_like_torch() {
    let x = Tensor::new(&[4], vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.5]).unwrap();
    type Case = (&'static str, Copying, InPlace, [f32; 3]);
    let cases: [Case; 5] = [
        ("relu", ops::relu, ops::relu_, [f32::INFINITY, 0.0, 0.0]),
        ("relu6", ops::relu6, ops::relu6_, [6.0, 0.0, 0.0]),
        (
            "sigmoid",
            ops::sigmoid,
            ops::sigmoid_,
            [1.0, 0.0, 0.377_540_67],
        ),
        ("tanh", ops::tanh, ops::tanh_, [1.0, -1.0, -0.462_117_16]),
        (
            "silu",
            ops::silu,
            ops::silu_,
            [f32::INFINITY, f32::NAN, -0.188_770_33],
        ),
    ];
    for (name, f, f_, rest) in cases {
        let mut y = x.clone();
        f_(&mut y);
        for out in [f(&x), y] {
            let d = out.data();
            assert!(d[0].is_nan(), "{name}(NaN) = {}", d[0]);
            for (i, want) in rest.iter().enumerate() {
                let got = d[i + 1];
                let same =
                    got == *want || (want.is_nan() && got.is_nan()) || (got - want).abs() <= 1e-6;
                assert!(
                    same,
                    "{name}({}) = {got}, torch gives {want}",
                    x.data()[i + 1]
                );
            }
        }
    }
    let mut y = x.clone();
    ops::leaky_relu_(&mut y, ops::LEAKY_SLOPE);
    for out in [ops::leaky_relu(&x, ops::LEAKY_SLOPE), y] {
        let d = out.data();
        assert!(d[0].is_nan(), "leaky_relu(NaN) = {}", d[0]);
        assert_eq!(&d[1..], &[f32::INFINITY, f32::NEG_INFINITY, -0.005]);
    }
}

/// LayerNorm over a strided axis (NCHW channels, column blocks side by side) gives the bits
/// of the same rows normalised as contiguous slices, including a partial column block.
#[test]
fn strided_layer_norm_is_the_contiguous_one() {
    let mut rng = great_tensor::testing::Rng::new(17);
    for (shape, axis) in [([2, 7, 3, 300], 1), ([1, 96, 1, 257], 1), ([3, 4, 5, 6], 2)] {
        let x = rng.tensor(&shape);
        let size = shape[axis];
        let w: Vec<f32> = (0..size).map(|_| rng.uniform()).collect();
        let b: Vec<f32> = (0..size).map(|_| rng.uniform()).collect();
        let strided = ops::layer_norm_axis(&x, axis, &w, &b, 1e-5).unwrap();
        // Move the axis last, normalise contiguous rows, move it back.
        let mut to_last: Vec<usize> = (0..4).filter(|&a| a != axis).collect();
        to_last.push(axis);
        let mut back = vec![0; 4];
        for (i, &a) in to_last.iter().enumerate() {
            back[a] = i;
        }
        let rows = ops::layer_norm_axis(&ops::permute(&x, &to_last).unwrap(), 3, &w, &b, 1e-5);
        let expected = ops::permute(&rows.unwrap(), &back).unwrap();
        assert_eq!(strided.shape(), expected.shape());
        for (i, (a, e)) in strided.data().iter().zip(expected.data()).enumerate() {
            assert_eq!(
                a.to_bits(),
                e.to_bits(),
                "{shape:?} axis {axis}: element {i}"
            );
        }
    }
}

/// Bilinear (align_corners) resizing gives the bits of the per-output blend
/// hy * (hx * a + lx * b) + ly * (hx * c + lx * d), up and down.
#[test]
fn bilinear_is_the_per_output_blend() {
    let mut rng = great_tensor::testing::Rng::new(19);
    for (h, w, oh, ow) in [(5, 7, 11, 13), (12, 40, 5, 9), (1, 6, 3, 6), (4, 1, 4, 3)] {
        let x = rng.tensor(&[2, 3, h, w]);
        let y = ops::interpolate_bilinear_ac(&x, oh, ow).unwrap();
        let taps = |n: usize, m: usize, o: usize| {
            let src = if m > 1 {
                (n - 1) as f64 / (m - 1) as f64 * o as f64
            } else {
                0.0
            };
            let i0 = (src.floor() as usize).min(n - 1);
            (
                i0,
                if i0 < n - 1 { i0 + 1 } else { i0 },
                (src - i0 as f64) as f32,
            )
        };
        for p in 0..6 {
            let s = &x.data()[p * h * w..(p + 1) * h * w];
            for oy in 0..oh {
                let (y0, y1, ly) = taps(h, oh, oy);
                for ox in 0..ow {
                    let (x0, x1, lx) = taps(w, ow, ox);
                    let (hy, hx) = (1.0 - ly, 1.0 - lx);
                    let want = hy * (hx * s[y0 * w + x0] + lx * s[y0 * w + x1])
                        + ly * (hx * s[y1 * w + x0] + lx * s[y1 * w + x1]);
                    let got = y.data()[(p * oh + oy) * ow + ox];
                    assert_eq!(
                        got.to_bits(),
                        want.to_bits(),
                        "{h}x{w} -> {oh}x{ow} at {p},{oy},{ox}"
                    );
                }
            }
        }
    }
}

/// avg_pool2d gives the bits of a loop per output summing its window row by row, left to
/// right, over kernels, strides, paddings and both count_include_pad settings.
#[test]
fn avg_pool_is_the_per_output_window_sum() {
    let mut rng = great_tensor::testing::Rng::new(41);
    for (h, w, k, s, pad, incl) in [
        (9, 13, 3, 2, 1, true),
        (8, 12, 3, 2, 1, false),
        (7, 10, 2, 1, 1, true),
        (6, 5, 3, 1, 0, true),
        (5, 9, 4, 3, 2, false),
        (4, 2, 3, 2, 1, true),
        (3, 1, 2, 2, 1, false),
        // Long rows: most windows inside, read through the column phases (odd and even
        // widths, strides 2 and 3).
        (6, 41, 3, 2, 1, true),
        (7, 40, 3, 2, 1, false),
        (5, 37, 4, 3, 2, true),
        (4, 33, 3, 2, 0, true),
        // A zero-width map (kernel 2, padding 1 give one output column of padding only).
        (3, 0, 2, 2, 1, true),
    ] {
        let x = rng.tensor(&[1, 2, h, w]);
        let p = Pool2d {
            kernel: (k, k),
            stride: (s, s),
            padding: (pad, pad),
            count_include_pad: incl,
        };
        let y = ops::avg_pool2d(&x, p).unwrap();
        let (oh, ow) = (y.shape()[2], y.shape()[3]);
        for pl in 0..2 {
            let src = &x.data()[pl * h * w..(pl + 1) * h * w];
            for oy in 0..oh {
                for ox in 0..ow {
                    let (y0, x0) = (
                        (oy * s) as isize - pad as isize,
                        (ox * s) as isize - pad as isize,
                    );
                    let y1 = (y0 + k as isize).min((h + pad) as isize);
                    let x1 = (x0 + k as isize).min((w + pad) as isize);
                    let (cy0, cy1) = (y0.max(0) as usize, (y1 as usize).min(h));
                    let (cx0, cx1) = (x0.max(0) as usize, (x1 as usize).min(w));
                    let mut sum = 0.0f32;
                    for yy in cy0..cy1 {
                        for xx in cx0..cx1 {
                            sum += src[yy * w + xx];
                        }
                    }
                    let div = if incl {
                        (y1 - y0) * (x1 - x0)
                    } else {
                        ((cy1 - cy0) * (cx1 - cx0)) as isize
                    };
                    let want = sum / div as f32;
                    let got = y.data()[(pl * oh + oy) * ow + ox];
                    assert_eq!(
                        got.to_bits(),
                        want.to_bits(),
                        "{h}x{w} k{k} s{s} p{pad} at {pl},{oy},{ox}"
                    );
                }
            }
        }
    }
}

/// The fused InstanceNorm passes give the bits of the separate steps: the norm then an
/// activation (`instance_norm_map_`), and a residual block's norm, ReLU, skip sum and ReLU
/// (`instance_norm_zip_`), on the golden inputs (NaN planes included, where the order of
/// the steps would show) and on a batch of 5-D planes; a skip of another shape is refused.
#[test]
fn fused_instance_norms_are_the_separate_steps() {
    let g = Goldens::load();
    let mut rng = great_tensor::testing::Rng::new(43);
    let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let mut inputs: Vec<Tensor> = ["4d", "5d", "offset", "big", "small_var"]
        .iter()
        .map(|tag| g.t(&format!("instance_norm.{tag}.x")).clone())
        .collect();
    let mut with_nan = rng.tensor(&[2, 3, 5, 7]);
    with_nan.data_mut()[40] = f32::NAN;
    inputs.push(with_nan);
    inputs.push(rng.tensor(&[1, 4, 3, 5, 6]));
    for (i, x) in inputs.iter().enumerate() {
        let mut want = ops::instance_norm(x, 1e-5).unwrap();
        ops::relu_(&mut want);
        let mut got = x.clone();
        ops::instance_norm_map_(&mut got, 1e-5, ops::relu_f).unwrap();
        assert_eq!(bits(&got), bits(&want), "input {i}: norm then relu");

        let skip = rng.tensor(x.shape());
        ops::add_relu_(&mut want, &skip).unwrap();
        let mut got = x.clone();
        ops::instance_norm_zip_(&mut got, 1e-5, &skip, |v, s| {
            ops::relu_f(ops::relu_f(v) + s)
        })
        .unwrap();
        assert_eq!(bits(&got), bits(&want), "input {i}: norm, relu, skip, relu");
    }
    let mut x = rng.tensor(&[1, 2, 3, 4]);
    let err = ops::instance_norm_zip_(&mut x, 1e-5, &rng.tensor(&[1, 2, 4, 3]), |v, _| v);
    assert!(err.is_err(), "a skip of another shape");
}

/// cat, narrow and clone of tensors large enough for the parallel copy put every element
/// where the index arithmetic says (the small cases above take the serial copy).
#[test]
fn large_copies_are_exact() {
    let a = Tensor::from_fn(&[2, 3, 200, 230], |i| i as f32);
    let b = Tensor::from_fn(&[2, 1, 200, 230], |i| -(i as f32));
    let c = ops::cat(&[&a, &b], 1).unwrap();
    let plane = 200 * 230;
    for (i, &v) in c.data().iter().enumerate() {
        let (n, ch, p) = (i / (4 * plane), (i / plane) % 4, i % plane);
        let want = if ch < 3 {
            ((n * 3 + ch) * plane + p) as f32
        } else {
            -((n * plane + p) as f32)
        };
        assert_eq!(v, want, "cat element {i}");
    }
    let m = ops::narrow(&c, 1, 1, 3).unwrap();
    let s = ops::split(&c, &[1, 3], 1).unwrap();
    assert!(m == s[1]);
    for (i, &v) in m.data().iter().enumerate() {
        let (n, ch, p) = (i / (3 * plane), (i / plane) % 3, i % plane);
        assert_eq!(
            v.to_bits(),
            c.data()[(n * 4 + ch + 1) * plane + p].to_bits(),
            "narrow {i}"
        );
    }
    let d = c.clone();
    assert!(d == c && d.shape() == c.shape());
}
