//! Block-level goldens (testdata/blocks/blocks.safetensors, tools/goldens/blocks.py): every
//! GREAT-IGEV block on its own, built from synth-v1 weights (seed 0) under its full official
//! key prefix, run on the stored float32 input and compared with torch's float64 output.
//!
//! The inputs make details visible that move a whole network by only ~1e-7: attention
//! contexts peak every softmax, so the +1e-6 sink competition moves each attention output by
//! 10-150x its f32 rounding (the script records both per case); pixels with variance near the
//! LayerNorm eps exist; sizes are odd and non-square; the concat volume has D > W. The bound
//! is `great_tensor::testing::BLOCK`, relative to the output's largest |value|.
use great_kernels::WinogradTile;
use great_model::attention::{
    AttentionLayer, FeedForwardLayer, OutlookAttentionLayer, TransformerBlock,
    VolumeAttentionLayer, VolumeTransformerBlock, WindowAttentionLayer,
};
use great_model::encoder::ResidualBlock;
use great_model::layers::{Act, Conv2x, Conv3d, Norm};
use great_model::refiners::{
    AdaptiveGlobalRefiner, ExcitiveAttentionHourglassEncoder, GlobalAttentionFeatureRefiner,
};
use great_model::update::{BasicMotionEncoder, ConvGru, UpdateTiles};
use great_model::{Trace, IGEV_KEYS};
use great_tensor::testing::{
    assert_close, block_tolerance_winograd, load_golden, testdata, Tolerance, BLOCK,
};
use great_tensor::{ops, Tensor};
use great_weights::{synth::parse_key_list, Weights};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::sync::OnceLock;

const GCR: &str = "excitive_attention_volume.global_context_refiner";

struct Golden {
    tensors: HashMap<String, Tensor>,
    meta: BTreeMap<String, Value>,
}

/// The golden file: tensors, and the per-case JSON held in the safetensors metadata entry
/// `cases` (read from the header directly: 8-byte little-endian length, then JSON).
fn golden() -> &'static Golden {
    static G: OnceLock<Golden> = OnceLock::new();
    G.get_or_init(|| {
        let path = testdata("blocks/blocks.safetensors");
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: Value = serde_json::from_slice(&bytes[8..8 + n]).expect("header JSON");
        let cases = header["__metadata__"]["cases"]
            .as_str()
            .expect("metadata `cases`");
        let meta = serde_json::from_str(cases).expect("cases JSON");
        Golden {
            tensors: load_golden(&path),
            meta,
        }
    })
}

fn weights() -> &'static Weights {
    static W: OnceLock<Weights> = OnceLock::new();
    W.get_or_init(|| {
        let keys: Vec<(String, Vec<usize>)> = parse_key_list(IGEV_KEYS)
            .unwrap()
            .into_iter()
            .map(|(k, s, _)| (k, s))
            .collect();
        Weights::synth(&keys, 0).with_policy(great_model::keys::EXCITIVE_POLICY)
    })
}

/// One stored case.
struct Case {
    name: &'static str,
    meta: &'static Value,
    tolerance: Tolerance,
}

impl Case {
    fn new(name: &'static str, block: &str) -> Self {
        let meta = golden()
            .meta
            .get(name)
            .unwrap_or_else(|| panic!("{name}: not in the golden file"));
        assert_eq!(meta["block"], block, "{name}: block");
        Self {
            name,
            meta,
            tolerance: BLOCK,
        }
    }

    /// For blocks whose 3x3 convolutions the model runs on the Winograd tile `tile`
    /// (the update blocks' gates, motion encoders and heads: [`UpdateTiles`]), held to
    /// the bound of the tile the kernels run at this CPU's level.
    fn with_winograd(mut self, tile: WinogradTile) -> Self {
        let running = tile.running_at(great_kernels::Isa::current());
        self.tolerance = block_tolerance_winograd(running.m());
        self
    }

    fn prefix(&self) -> &str {
        self.meta["prefix"].as_str().unwrap()
    }

    fn input(&self, k: &str) -> &'static Tensor {
        let key = format!("{}.in.{k}", self.name);
        golden()
            .tensors
            .get(&key)
            .unwrap_or_else(|| panic!("{key}: missing"))
    }

    /// Integer parameter `k` from the metadata, checked against the stored `<case>.p`.
    fn p(&self, k: &str) -> usize {
        let params = self.meta["params"].as_object().unwrap();
        let i = params.keys().position(|n| n == k).expect("param");
        let v = params[k].as_u64().unwrap() as usize;
        let stored = &golden().tensors[&format!("{}.p", self.name)];
        assert_eq!(stored.data()[i] as usize, v, "{}: param {k}", self.name);
        v
    }

    /// Compares `outs` with `<case>.out` (one output) or `<case>.out.<i>`.
    fn check(&self, outs: &[Tensor]) {
        let names: Vec<&str> = self.meta["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(names.len(), outs.len(), "{}: outputs", self.name);
        // The bound is relative to the largest |value| over all outputs of the block.
        let scale = names
            .iter()
            .flat_map(|n| golden().tensors[*n].data().iter())
            .fold(0f32, |m, v| m.max(v.abs()));
        let tol = self.tolerance.scaled(scale);
        for (n, o) in names.iter().zip(outs) {
            let e = &golden().tensors[*n];
            let s = great_tensor::testing::diff_stats(o.data(), e.data(), tol);
            eprintln!(
                "{n}: max |d| {:.2e} = {:.2e} of scale {scale:.3}, mean {:.2e}, p99 {:.2e} (worst ratio {:.3}; torch f32 {:.2e}, sink effect {})",
                s.max,
                s.max / scale as f64,
                s.mean,
                s.p99,
                s.worst_ratio,
                self.meta["stats"]["f32_err"].as_f64().unwrap(),
                self.meta["stats"]["sink_effect"]
                    .as_f64()
                    .map_or("-".into(), |v| format!("{v:.2e}")),
            );
            assert_close(&format!("{}: {n}", self.name), o, e, tol);
        }
    }
}

/// The cases below, one test each; `every_case_is_tested` keeps the file and this list equal.
const CASES: &[&str] = &[
    "adaptive_global_refiner",
    "attention_row",
    "concat_stem",
    "conv2x",
    "conv2x_resize",
    "conv_gru",
    "feature_encoder_4",
    "feature_encoder_8",
    "feedforward",
    "hourglass",
    "motion_encoder",
    "outlook_k5",
    "outlook_k7",
    "residual_down",
    "residual_same",
    "transformer_block",
    "volume_attention",
    "volume_block",
    "window_s1",
    "window_s1_shift",
    "window_s2",
    "window_s2_shift",
];

#[test]
fn every_case_is_tested() {
    let g = golden();
    let listed: Vec<&str> = g.meta.keys().map(|s| s.as_str()).collect();
    assert_eq!(listed, CASES, "cases in the golden file vs tested here");
    // every tensor belongs to a case and is an input, an output or the params of it
    for k in g.tensors.keys() {
        let (case, rest) = k.split_once('.').unwrap();
        let m = &g.meta[case];
        let ok = match rest.split_once('.') {
            Some(("in", name)) => m["inputs"].get(name).is_some(),
            _ if rest == "p" => !m["params"].as_object().unwrap().is_empty(),
            _ => m["outputs"].as_array().unwrap().iter().any(|o| o == k),
        };
        assert!(ok, "{k}: not read by any block test");
    }
}

fn channels(t: &Tensor) -> usize {
    t.shape()[1]
}

/// The context refiner as the model builds it (its encoders own the outlook / window layers).
fn context_refiner() -> GlobalAttentionFeatureRefiner {
    GlobalAttentionFeatureRefiner::load(&weights().pp(GCR), 8).unwrap()
}

fn encoder_index(prefix: &str) -> usize {
    let enc = prefix
        .strip_prefix(GCR)
        .and_then(|s| s.strip_prefix(".feature_encoder_"))
        .unwrap_or_else(|| panic!("{prefix}: not a context encoder"));
    let level: usize = enc.split('.').next().unwrap().parse().unwrap();
    [4, 8, 16, 32].iter().position(|&l| l == level).unwrap()
}

#[test]
fn attention_row() {
    let c = Case::new("attention_row", "AttentionLayer");
    let x = c.input("x");
    let l = AttentionLayer::load(&weights().pp(c.prefix()), channels(x)).unwrap();
    c.check(&[l.forward(x, c.input("ctx")).unwrap()]);
}

#[test]
fn feedforward() {
    let c = Case::new("feedforward", "FeedForwardLayer");
    let x = c.input("x");
    let l = FeedForwardLayer::load(&weights().pp(c.prefix()), channels(x)).unwrap();
    c.check(&[l.forward(x).unwrap()]);
}

#[test]
fn transformer_block() {
    let c = Case::new("transformer_block", "TransformerBlock");
    let (x1, x2) = (c.input("x1"), c.input("x2"));
    let l = TransformerBlock::load(&weights().pp(c.prefix()), channels(x1)).unwrap();
    c.check(&[l.forward(&ops::cat(&[x1, x2], 0).unwrap()).unwrap()]);
}

/// Outlook attention taken from the encoder the model builds (so its sink flag is the
/// model's), checked against the case's kernel size.
fn outlook(name: &'static str, k: usize) {
    let c = Case::new(name, &format!("OutlookAttentionLayer k{k}"));
    assert_eq!(c.p("k"), k);
    c.p("pad");
    let prefix = c.prefix();
    let enc = prefix
        .strip_suffix(".outlook_self_attn")
        .expect("outlook prefix");
    let refiner = context_refiner();
    let l: &OutlookAttentionLayer = &refiner.encoders[encoder_index(enc)].outlook_self_attn;
    c.check(&[l.forward(c.input("x")).unwrap()]);
}

#[test]
fn outlook_k7() {
    outlook("outlook_k7", 7);
}

#[test]
fn outlook_k5() {
    outlook("outlook_k5", 5);
}

/// Window attention taken from the model's encoder (win_self_attn or swin_self_attn).
fn window(name: &'static str, shift: bool) {
    let block = if shift {
        "WindowAttentionLayer shifted"
    } else {
        "WindowAttentionLayer"
    };
    let c = Case::new(name, block);
    assert_eq!(c.p("shift") == 1, shift);
    let prefix = c.prefix();
    let refiner = context_refiner();
    let enc = &refiner.encoders[encoder_index(prefix)];
    let l: &WindowAttentionLayer = if prefix.ends_with(".swin_self_attn") {
        &enc.swin_self_attn
    } else {
        assert!(prefix.ends_with(".win_self_attn"), "{prefix}");
        &enc.win_self_attn
    };
    let out = l
        .forward(c.input("x"), c.input("ctx"), c.p("splits"), shift)
        .unwrap();
    c.check(&[out]);
}

#[test]
fn window_s2() {
    window("window_s2", false);
}

#[test]
fn window_s2_shift() {
    window("window_s2_shift", true);
}

#[test]
fn window_s1() {
    window("window_s1", false);
}

#[test]
fn window_s1_shift() {
    window("window_s1_shift", true);
}

#[test]
fn volume_attention() {
    let c = Case::new("volume_attention", "VolumeAttentionLayer");
    let (vol, feats) = (c.input("volume"), c.input("feats"));
    let (n, ch, d, h, w) = vol.dims5("volume").unwrap();
    let l = VolumeAttentionLayer::load(&weights().pp(c.prefix()), ch).unwrap();
    let v = ops::permute(vol, &[0, 3, 4, 2, 1])
        .unwrap()
        .reshape(&[n * h * w, d, ch])
        .unwrap();
    let f = ops::permute(feats, &[0, 2, 3, 1])
        .unwrap()
        .reshape(&[n * h * w, ch])
        .unwrap();
    let o = l
        .forward(&v, &f)
        .unwrap()
        .reshape(&[n, h, w, d, ch])
        .unwrap();
    c.check(&[ops::permute(&o, &[0, 4, 3, 1, 2]).unwrap()]);
}

#[test]
fn volume_block() {
    let c = Case::new("volume_block", "VolumeTransformerBlock");
    let vol = c.input("volume");
    let l = VolumeTransformerBlock::load(&weights().pp(c.prefix()), channels(vol)).unwrap();
    c.check(&[l.forward(vol, c.input("feats")).unwrap()]);
}

/// The op-by-op statement the fused block replaced (kept as the fallback for a block
/// without projection biases) against the same golden.
#[test]
fn volume_block_op_by_op() {
    let c = Case::new("volume_block", "VolumeTransformerBlock");
    let vol = c.input("volume");
    let l = VolumeTransformerBlock::load(&weights().pp(c.prefix()), channels(vol)).unwrap();
    c.check(&[l.forward_unfused(vol, c.input("feats")).unwrap()]);
}

#[test]
fn adaptive_global_refiner() {
    let c = Case::new("adaptive_global_refiner", "AdaptiveGlobalRefiner");
    let x = c.input("x");
    let l = AdaptiveGlobalRefiner::load(&weights().pp(c.prefix()), channels(x)).unwrap();
    c.check(&[l.forward(x).unwrap()]);
}

fn feature_encoder(name: &'static str) {
    let c = Case::new(name, "GlobalAttentionFeatureEncoder");
    let x = c.input("x");
    assert_eq!(channels(x), c.p("cin"));
    let refiner = context_refiner();
    let out = refiner.encoders[encoder_index(c.prefix())]
        .forward(x, &mut Trace::off(), name)
        .unwrap();
    assert_eq!(channels(&out), c.p("cv"));
    c.check(&[out]);
}

#[test]
fn feature_encoder_4() {
    feature_encoder("feature_encoder_4");
}

#[test]
fn feature_encoder_8() {
    feature_encoder("feature_encoder_8");
}

#[test]
fn hourglass() {
    let c = Case::new("hourglass", "ExcitiveAttentionHourglassEncoder");
    let vol = c.input("volume");
    let ctx: Vec<Tensor> = (0..4)
        .map(|i| c.input(&format!("ctx{i}")).clone())
        .collect();
    let l =
        ExcitiveAttentionHourglassEncoder::load(&weights().pp(c.prefix()), channels(vol)).unwrap();
    let (v, p) = l.forward(vol.clone(), &ctx, &mut Trace::off()).unwrap();
    c.check(&[v, p]);
}

fn residual(name: &'static str) {
    let c = Case::new(name, "ResidualBlock");
    let l = ResidualBlock::load(
        &weights().pp(c.prefix()),
        c.p("cin"),
        c.p("c"),
        c.p("stride"),
        Norm::Batch,
    )
    .unwrap();
    c.check(&[l.forward(c.input("x")).unwrap()]);
}

#[test]
fn residual_down() {
    residual("residual_down");
}

#[test]
fn residual_same() {
    residual("residual_same");
}

#[test]
fn conv_gru() {
    let c = Case::new("conv_gru", "ConvGRU").with_winograd(UpdateTiles::IGEV);
    let h = c.input("h");
    let (x0, x1) = (c.input("x0"), c.input("x1"));
    let l = ConvGru::load(
        &weights().pp(c.prefix()),
        channels(h),
        channels(x0) + channels(x1),
        UpdateTiles::IGEV,
    )
    .unwrap();
    let ctx = [
        c.input("cz").clone(),
        c.input("cr").clone(),
        c.input("cq").clone(),
    ];
    c.check(&[l.forward(h, Some(&ctx), &[x0, x1]).unwrap()]);
}

#[test]
fn motion_encoder() {
    let c = Case::new("motion_encoder", "BasicMotionEncoder").with_winograd(UpdateTiles::IGEV);
    let cv = c.input("cv");
    let l = BasicMotionEncoder::load(&weights().pp(c.prefix()), channels(cv), UpdateTiles::IGEV)
        .unwrap();
    c.check(&[l.forward(c.input("disp"), cv).unwrap()]);
}

fn conv2x(name: &'static str) {
    let c = Case::new(name, "Conv2x (deconv, concat)");
    let (x, rem) = (c.input("x"), c.input("rem"));
    let l = Conv2x::load(
        &weights().pp(c.prefix()),
        channels(x),
        channels(rem),
        Norm::Batch,
    )
    .unwrap();
    c.check(&[l.forward(x, rem).unwrap()]);
}

#[test]
fn conv2x_same_size() {
    conv2x("conv2x");
}

#[test]
fn conv2x_resize() {
    conv2x("conv2x_resize");
}

/// Our factorised concat-volume stem (never building the volume) against the official
/// BasicConv 3-D on the full concat volume, with more disparities than columns.
#[test]
fn concat_stem() {
    let c = Case::new("concat_stem", "BasicConv 3-D on build_concat_volume");
    let (l, r) = (c.input("left"), c.input("right"));
    let ch = channels(l);
    let vb = weights().pp(c.prefix());
    let conv = Conv3d::load(
        &vb.pp("conv"),
        2 * ch,
        ch,
        (1, 3, 3),
        (1, 1, 1),
        (0, 1, 1),
        false,
    )
    .unwrap()
    .fold_bn(&vb.pp("bn"))
    .unwrap();
    let d = c.p("d");
    assert!(d > l.shape()[3], "the case should have D > W");
    let mut out = great_volume::concat_volume_conv(l, r, conv.weight(), conv.bias(), d).unwrap();
    Act::Leaky.apply_(&mut out);
    c.check(&[out]);
}
