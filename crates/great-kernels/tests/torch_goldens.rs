//! Every kernel, fast path and reference alike, against torch's float64 result on the
//! same float32 inputs (testdata/ops/kernels.safetensors, written by
//! tools/goldens/kernels.py). Integer parameters are read from the golden file, so the
//! script and this test cannot disagree about what a case means.

use great_kernels::{self as k, reference as r, Conv2dParams, Conv3dParams, Tensor};
use great_tensor::testing::{assert_close, load_golden, testdata, Tolerance, DOT, ELEMENTWISE};
use std::collections::HashMap;

struct Golden(HashMap<String, Tensor>);

impl Golden {
    fn load() -> Self {
        Golden(load_golden(&testdata("ops/kernels.safetensors")))
    }
    fn t(&self, case: &str, name: &str) -> &Tensor {
        self.0.get(&format!("{case}.{name}")).unwrap_or_else(|| {
            panic!("golden {case}.{name} missing: rerun tools/goldens/kernels.py")
        })
    }
    fn opt(&self, case: &str, name: &str) -> Option<&[f32]> {
        self.0.get(&format!("{case}.{name}")).map(|t| t.data())
    }
    fn params(&self, case: &str) -> Vec<usize> {
        self.t(case, "params")
            .data()
            .iter()
            .map(|&v| v as usize)
            .collect()
    }
    /// Every case name with this op prefix, so a case added to the script is tested too.
    fn cases(&self, op: &str) -> Vec<String> {
        let mut v: Vec<String> = self
            .0
            .keys()
            .filter(|k| k.starts_with(&format!("{op}.")) && k.ends_with(".out"))
            .map(|k| k.trim_end_matches(".out").to_string())
            .collect();
        v.sort();
        v
    }
}

fn both(case: &str, fast: Tensor, slow: Tensor, expect: &Tensor, tol: Tolerance) {
    assert_close(&format!("{case} (fast)"), &fast, expect, tol);
    assert_close(&format!("{case} (reference)"), &slow, expect, tol);
}

fn require(cases: &[String], names: &[&str]) {
    for n in names {
        assert!(cases.iter().any(|c| c == n), "golden case {n} missing");
    }
}

#[test]
fn conv2d_matches_torch() {
    let g = Golden::load();
    let cases = g.cases("conv2d");
    require(
        &cases,
        &[
            "conv2d.3x3_s1_p1",
            "conv2d.3x3_s2_p1_odd",
            "conv2d.7x7_s1_p3_3to8",
            "conv2d.1x1",
            "conv2d.1x5_p02",
            "conv2d.5x1_p20",
            "conv2d.groups4",
            "conv2d.depthwise3",
            "conv2d.depthwise5",
            "conv2d.depthwise7",
            "conv2d.dilation2",
            "conv2d.3x3_nobias",
        ],
    );
    for case in &cases {
        let p = g.params(case);
        let prm = Conv2dParams::hw((p[0], p[1]), (p[2], p[3]))
            .dilation(p[4])
            .groups(p[5]);
        let (x, w, b) = (g.t(case, "x"), g.t(case, "w"), g.opt(case, "b"));
        both(
            case,
            k::conv2d(x, w, b, &prm).unwrap(),
            r::conv2d(x, w, b, &prm).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
}

#[test]
fn conv3d_matches_torch() {
    let g = Golden::load();
    let cases = g.cases("conv3d");
    require(
        &cases,
        &[
            "conv3d.3x3x3_s1_p1",
            "conv3d.3x3x3_s2_p1_odd",
            "conv3d.1x3x3_p011",
            "conv3d.1x5x5_p022",
            "conv3d.1x1x1",
            "conv3d.3x3x3_nobias",
        ],
    );
    for case in &cases {
        let p = g.params(case);
        let prm = Conv3dParams {
            stride: (p[0], p[1], p[2]),
            padding: (p[3], p[4], p[5]),
        };
        let (x, w, b) = (g.t(case, "x"), g.t(case, "w"), g.opt(case, "b"));
        both(
            case,
            k::conv3d(x, w, b, &prm).unwrap(),
            r::conv3d(x, w, b, &prm).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
}

#[test]
fn conv_transpose_matches_torch() {
    let g = Golden::load();
    let c2 = g.cases("conv_transpose2d");
    require(
        &c2,
        &[
            "conv_transpose2d.k4_s2_p1",
            "conv_transpose2d.k4_s2_p1_nobias",
        ],
    );
    for case in &c2 {
        let p = g.params(case);
        let (x, w, b) = (g.t(case, "x"), g.t(case, "w"), g.opt(case, "b"));
        let (s, pd) = ((p[0], p[1]), (p[2], p[3]));
        both(
            case,
            k::conv_transpose2d(x, w, b, s, pd).unwrap(),
            r::conv_transpose2d(x, w, b, s, pd).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
    let c3 = g.cases("conv_transpose3d");
    require(
        &c3,
        &[
            "conv_transpose3d.k4_s2_p1",
            "conv_transpose3d.k4_s2_p1_nobias",
        ],
    );
    for case in &c3 {
        let p = g.params(case);
        let (x, w, b) = (g.t(case, "x"), g.t(case, "w"), g.opt(case, "b"));
        let (s, pd) = ((p[0], p[1], p[2]), (p[3], p[4], p[5]));
        both(
            case,
            k::conv_transpose3d(x, w, b, s, pd).unwrap(),
            r::conv_transpose3d(x, w, b, s, pd).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
}

#[test]
fn linear_and_matmul_match_torch() {
    let g = Golden::load();
    let cl = g.cases("linear");
    require(&cl, &["linear.bias", "linear.nobias"]);
    for case in &cl {
        let (x, w, b) = (g.t(case, "x"), g.t(case, "w"), g.opt(case, "b"));
        both(
            case,
            k::linear(x, w, b).unwrap(),
            r::linear(x, w, b).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
    let cm = g.cases("matmul");
    require(
        &cm,
        &["matmul.plain", "matmul.trans_b", "matmul.trans_b_broadcast"],
    );
    for case in &cm {
        let t = g.params(case)[0] == 1;
        let (a, b) = (g.t(case, "a"), g.t(case, "bm"));
        both(
            case,
            k::matmul(a, b, t).unwrap(),
            r::matmul(a, b, t).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
}

#[test]
fn attention_matches_torch() {
    let g = Golden::load();
    let cases = g.cases("attention");
    require(
        &cases,
        &[
            "attention.plain",
            "attention.sink",
            "attention.mask",
            "attention.mask_sink",
        ],
    );
    for case in &cases {
        let p = g.params(case);
        let (q, kk, v) = (g.t(case, "q"), g.t(case, "k"), g.t(case, "v"));
        let mask = (p[0] == 1).then(|| g.t(case, "mask"));
        let sink = (p[1] == 1).then_some(1e-6f32);
        let scale = (q.shape()[2] as f32).powf(-0.5);
        both(
            case,
            k::attention(q, kk, v, scale, mask, sink).unwrap(),
            r::attention(q, kk, v, scale, mask, sink).unwrap(),
            g.t(case, "out"),
            DOT,
        );
    }
}

#[test]
fn grid_sample_1d_matches_torch_grid_sample() {
    let g = Golden::load();
    let case = "grid_sample_1d.edges";
    let (inp, xs) = (g.t(case, "input"), g.t(case, "xs"));
    both(
        case,
        k::grid_sample_1d(inp, xs).unwrap(),
        r::grid_sample_1d(inp, xs).unwrap(),
        g.t(case, "out"),
        ELEMENTWISE,
    );
    // The documented edge values, exactly: x = -0.5 gives half of input[0]; x = -1 and
    // x = W give zero; x = W - 1 gives the last element.
    let out = k::grid_sample_1d(inp, xs).unwrap();
    let (c, w, kn) = (inp.shape()[1], inp.shape()[2], xs.shape()[1]);
    for ch in 0..c {
        let row = &inp.data()[ch * w..(ch + 1) * w];
        let o = &out.data()[ch * kn..(ch + 1) * kn];
        assert_eq!(xs.data()[0], -1.0);
        assert_eq!(o[0], 0.0);
        assert_eq!(xs.data()[1], -0.5);
        assert_eq!(o[1], 0.5 * row[0]);
        assert_eq!(xs.data()[6], (w - 1) as f32);
        assert_eq!(o[6], row[w - 1]);
        assert_eq!(xs.data()[8], w as f32);
        assert_eq!(o[8], 0.0);
    }
}

/// A case the script adds under a new op name would otherwise go unchecked.
#[test]
fn every_golden_belongs_to_a_tested_op() {
    let g = Golden::load();
    let known = [
        "conv2d",
        "conv3d",
        "conv_transpose2d",
        "conv_transpose3d",
        "linear",
        "matmul",
        "attention",
        "grid_sample_1d",
    ];
    for key in g.0.keys() {
        let op = key.split('.').next().unwrap_or("");
        assert!(known.contains(&op), "golden {key} is not read by any test");
    }
}
