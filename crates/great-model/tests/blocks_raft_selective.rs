//! Block-level goldens of the GREAT-RAFT and GREAT-Selective blocks that GREAT-IGEV does
//! not have (testdata/blocks/blocks_raft.safetensors, blocks_selective.safetensors, written by
//! tools/goldens/blocks_raft_selective.py): each block built from synth-v1 weights (seed 0)
//! of its network's key list under its full official key prefix, run on the stored float32
//! inputs and compared with torch's float64 output under `great_tensor::testing::BLOCK`
//! (`BLOCK_WINOGRAD_F4` for the update blocks' parts, whose 3x3 convolutions run on
//! Winograd F(4x4)), relative to the largest |value| of the block's outputs.
//!
//! The inputs make details visible: lookup coordinates that are fractional, integer,
//! negative and beyond the row (zero padding); peaked cross-attention contexts (the +1e-6
//! sink moves outputs far above f32 rounding); SelectiveGRU attention spanning (0, 1) so both
//! branches count; per-pixel scales spanning decades where an InstanceNorm is involved.
use great_kernels::WinogradTile;
use great_model::context::SelectiveContext;
use great_model::cost_volumes::MatchingAttention;
use great_model::encoder::{BasicEncoder, ResidualBlock};
use great_model::keys::{self, key_shapes};
use great_model::layers::Norm;
use great_model::refiners::{AdaptiveGlobalRefiner, ChannelAttention, SpatialAttention};
use great_model::update::{
    BasicMotionEncoder, BasicRaftMultiUpdateBlock, BasicSelectiveMultiUpdateBlock, ConvGru, Lookup,
    SelectiveGru, UpdateTiles,
};
use great_model::upsample::convex_upsample;
use great_model::Trace;
use great_tensor::testing::{
    assert_close, block_tolerance_winograd, load_golden, testdata, Tolerance, BLOCK,
};
use great_tensor::{ops, Tensor};
use great_volume::CorrPyramid;
use great_weights::Weights;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::sync::OnceLock;

struct Golden {
    tensors: HashMap<String, Tensor>,
    meta: BTreeMap<String, Value>,
    weights: Weights,
}

fn read(file: &str, keys: &str, policy: great_weights::KeyPolicy) -> Golden {
    let path = testdata("blocks").join(file);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).expect("header JSON");
    let cases = header["__metadata__"]["cases"]
        .as_str()
        .expect("metadata `cases`");
    Golden {
        tensors: load_golden(&path),
        meta: serde_json::from_str(cases).expect("cases JSON"),
        weights: Weights::synth(&key_shapes(keys).unwrap(), 0).with_policy(policy),
    }
}

fn raft() -> &'static Golden {
    static G: OnceLock<Golden> = OnceLock::new();
    G.get_or_init(|| {
        read(
            "blocks_raft.safetensors",
            keys::RAFT_KEYS,
            keys::RAFT_POLICY,
        )
    })
}

fn selective() -> &'static Golden {
    static G: OnceLock<Golden> = OnceLock::new();
    G.get_or_init(|| {
        read(
            "blocks_selective.safetensors",
            keys::SELECTIVE_KEYS,
            keys::EXCITIVE_POLICY,
        )
    })
}

/// One stored case of one file.
struct Case {
    g: &'static Golden,
    name: &'static str,
    meta: &'static Value,
    tolerance: Tolerance,
}

impl Case {
    fn new(g: &'static Golden, name: &'static str, block: &str) -> Self {
        let meta = g
            .meta
            .get(name)
            .unwrap_or_else(|| panic!("{name}: not in the golden file"));
        assert_eq!(meta["block"], block, "{name}: block");
        Self {
            g,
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

    fn vb(&self) -> great_weights::WeightPath<'static> {
        self.g.weights.pp(self.meta["prefix"].as_str().unwrap())
    }

    fn input(&self, k: &str) -> &'static Tensor {
        let key = format!("{}.in.{k}", self.name);
        self.g
            .tensors
            .get(&key)
            .unwrap_or_else(|| panic!("{key}: missing"))
    }

    /// Integer parameter `k` from the metadata, checked against the stored `<case>.p`.
    fn p(&self, k: &str) -> usize {
        let params = self.meta["params"].as_object().unwrap();
        let i = params.keys().position(|n| n == k).expect("param");
        let v = params[k].as_u64().unwrap() as usize;
        let stored = &self.g.tensors[&format!("{}.p", self.name)];
        assert_eq!(stored.data()[i] as usize, v, "{}: param {k}", self.name);
        v
    }

    /// Compares `outs` with `<case>.out` (one output) or `<case>.out.<i>` (same number of
    /// elements; layouts that differ only by unit axes are compared as they are stored).
    fn check(&self, outs: &[Tensor]) {
        let names: Vec<&str> = self.meta["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(names.len(), outs.len(), "{}: outputs", self.name);
        let scale = names
            .iter()
            .flat_map(|n| self.g.tensors[*n].data().iter())
            .fold(0f32, |m, v| m.max(v.abs()));
        let tol = self.tolerance.scaled(scale);
        for (n, o) in names.iter().zip(outs) {
            let e = &self.g.tensors[*n];
            assert_eq!(
                o.len(),
                e.len(),
                "{n}: {:?} vs golden {:?}",
                o.shape(),
                e.shape()
            );
            let o = o.clone().reshape(e.shape()).unwrap();
            let s = great_tensor::testing::diff_stats(o.data(), e.data(), tol);
            eprintln!(
                "{n}: max |d| {:.2e} = {:.2e} of scale {scale:.3} (worst ratio {:.3}; torch f32 {:.2e}, sink effect {})",
                s.max,
                s.max / scale as f64,
                s.worst_ratio,
                self.meta["stats"]["f32_err"].as_f64().unwrap(),
                self.meta["stats"]["sink_effect"]
                    .as_f64()
                    .map_or("-".into(), |v| format!("{v:.2e}")),
            );
            assert_close(&format!("{}: {n}", self.name), &o, e, tol);
        }
    }
}

fn channels(t: &Tensor) -> usize {
    t.shape()[1]
}

const RAFT_CASES: &[&str] = &[
    "conv_gru16",
    "corr_lookup",
    "fnet",
    "global_spatial_refiner",
    "matching_block",
    "matching_refiner",
    "motion_encoder",
    "residual_instance_down",
    "update_block",
    "upsample_flow",
];

const SELECTIVE_CASES: &[&str] = &[
    "cam",
    "context_attention",
    "motion_encoder",
    "sam",
    "selective_conv_gru_large",
    "selective_conv_gru_small",
    "selective_gru08",
    "selective_gru16",
    "update_block",
];

/// The lists above are the files' cases, and every stored tensor belongs to one of them.
#[test]
fn every_case_is_tested() {
    for (g, list) in [(raft(), RAFT_CASES), (selective(), SELECTIVE_CASES)] {
        let listed: Vec<&str> = g.meta.keys().map(|s| s.as_str()).collect();
        assert_eq!(listed, list, "cases in the golden file vs tested here");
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
}

// ---------------------------------------------------------------- GREAT-RAFT

#[test]
fn raft_corr_pyramid_and_lookup() {
    let c = Case::new(
        raft(),
        "corr_lookup",
        "CostVolumeSampler (RAFT corr pyramid + lookup)",
    );
    let (levels, radius) = (c.p("num_levels"), c.p("radius"));
    let pyr = CorrPyramid::new(c.input("left"), c.input("right"), levels, radius).unwrap();
    assert_eq!(
        pyr.levels().len(),
        levels + 1,
        "num_levels + 1 levels built"
    );
    let x = ops::narrow(c.input("coords1"), 1, 0, 1).unwrap();
    let mut outs = vec![pyr.lookup(&x).unwrap()];
    outs.extend(pyr.levels()[..levels].iter().cloned());
    c.check(&outs);
}

#[test]
fn raft_fnet_instance_norm() {
    // layer1 (full resolution) runs Winograd F(4x4).
    let c =
        Case::new(raft(), "fnet", "BasicEncoder (instance norm)").with_winograd(WinogradTile::F4);
    let l = BasicEncoder::load(&c.vb(), 96, Norm::Instance).unwrap();
    c.check(&[
        l.forward(c.input("left")).unwrap(),
        l.forward(c.input("right")).unwrap(),
    ]);
}

#[test]
fn raft_residual_block_instance_norm() {
    let c = Case::new(
        raft(),
        "residual_instance_down",
        "ResidualBlock (instance, stride 2)",
    );
    let l =
        ResidualBlock::load(&c.vb(), c.p("cin"), c.p("c"), c.p("stride"), Norm::Instance).unwrap();
    c.check(&[l.forward(c.input("x")).unwrap()]);
}

#[test]
fn raft_global_spatial_refiner() {
    let c = Case::new(raft(), "global_spatial_refiner", "AdaptiveGlobalRefiner");
    let l = AdaptiveGlobalRefiner::load(&c.vb(), 96).unwrap();
    c.check(&[l.forward(c.input("x")).unwrap()]);
}

#[test]
fn raft_matching_block() {
    let c = Case::new(raft(), "matching_block", "TransformerBlock");
    let l = great_model::attention::TransformerBlock::load(&c.vb(), 96).unwrap();
    let pair = ops::cat(&[c.input("x1"), c.input("x2")], 0).unwrap();
    c.check(&[l.forward(&pair).unwrap()]);
}

#[test]
fn raft_matching_refiner_four_blocks() {
    let c = Case::new(
        raft(),
        "matching_refiner",
        "TransformerFeatureRefiner (4 blocks)",
    );
    // MatchingAttention loads from the module holding global_matching_refiner: the root.
    let l = MatchingAttention::load(&raft().weights.pp(""), 96).unwrap();
    let pair = ops::cat(&[c.input("x1"), c.input("x2")], 0).unwrap();
    c.check(&[l.refine(&pair).unwrap()]);
}

#[test]
fn raft_motion_encoder() {
    let c =
        Case::new(raft(), "motion_encoder", "RAFTMotionEncoder").with_winograd(UpdateTiles::RAFT);
    let cv = c.input("cv");
    let l = BasicMotionEncoder::load_raft(&c.vb(), channels(cv)).unwrap();
    c.check(&[l.forward(c.input("flow"), cv).unwrap()]);
}

#[test]
fn raft_conv_gru_with_context() {
    let c = Case::new(raft(), "conv_gru16", "ConvGRU (one input)")
        .with_winograd(UpdateTiles::RAFT_GRUS);
    let (h, x0) = (c.input("h"), c.input("x0"));
    let l = ConvGru::load(&c.vb(), channels(h), channels(x0), UpdateTiles::RAFT_GRUS).unwrap();
    let ctx = [
        c.input("cz").clone(),
        c.input("cr").clone(),
        c.input("cq").clone(),
    ];
    c.check(&[l.forward(h, Some(&ctx), &[x0]).unwrap()]);
}

#[test]
fn raft_update_block() {
    // The GRUs' tile is the larger of the two the block runs (its bound the wider).
    let c = Case::new(raft(), "update_block", "BasicRAFTMultiUpdateBlock")
        .with_winograd(UpdateTiles::RAFT_GRUS);
    let cv = c.input("cv");
    let l = BasicRaftMultiUpdateBlock::load(&c.vb(), 128, channels(cv), 4).unwrap();
    let mut net = [
        c.input("net0").clone(),
        c.input("net1").clone(),
        c.input("net2").clone(),
    ];
    let inp: Vec<Vec<Tensor>> = (0..3)
        .map(|i| {
            ["cz", "cr", "cq"]
                .iter()
                .map(|k| c.input(&format!("{k}{i}")).clone())
                .collect()
        })
        .collect();
    let delta_x = l
        .forward(
            &mut net,
            &inp,
            &Lookup::Whole(cv.clone()),
            c.input("flow"),
            &mut Trace::off(),
            "t",
        )
        .unwrap();
    let delta_y = l.delta_y(&net[0]).unwrap();
    let delta = ops::cat(&[&delta_x, &delta_y], 1).unwrap();
    let mask = l.mask(&net[0]).unwrap();
    let [n0, n1, n2] = net;
    c.check(&[n0, n1, n2, mask, delta]);
}

#[test]
fn raft_convex_upsampling() {
    let c = Case::new(
        raft(),
        "upsample_flow",
        "convex upsampling (RAFT, factor 4)",
    );
    let out = convex_upsample(c.input("flow"), c.input("mask"), c.p("factor")).unwrap();
    c.check(&[out]);
}

// ---------------------------------------------------------------- GREAT-Selective

#[test]
fn selective_channel_attention() {
    let c = Case::new(selective(), "cam", "ChannelAttentionEnhancement");
    let l = ChannelAttention::enhancement(&c.vb(), 128).unwrap();
    c.check(&[l.forward(c.input("x")).unwrap()]);
}

#[test]
fn selective_spatial_attention() {
    let c = Case::new(selective(), "sam", "SpatialAttentionExtractor");
    let l = SpatialAttention::load(&c.vb().pp("samconv")).unwrap();
    c.check(&[l.forward(c.input("x")).unwrap()]);
}

#[test]
fn selective_context_attention() {
    let c = Case::new(
        selective(),
        "context_attention",
        "cam(x) * x, then sam (top level)",
    );
    let l = SelectiveContext::load(&c.vb(), 128).unwrap();
    let (inp, attn) = l.attend(c.input("x")).unwrap();
    c.check(&[inp, attn]);
}

fn selective_conv_gru(name: &'static str, block: &str, k: usize) {
    let c = Case::new(selective(), name, block);
    // Only the 3x3 gates run on Winograd; the 1x1 branch is held to BLOCK.
    let c = if k == 3 {
        c.with_winograd(UpdateTiles::IGEV)
    } else {
        c
    };
    let (h, x) = (c.input("h"), c.input("x"));
    let l = ConvGru::load_k(&c.vb(), channels(h), channels(x), k, UpdateTiles::IGEV).unwrap();
    c.check(&[l.forward(h, None, &[x]).unwrap()]);
}

#[test]
fn selective_conv_gru_small_1x1() {
    selective_conv_gru("selective_conv_gru_small", "SelectiveConvGRU (1x1)", 1);
}

#[test]
fn selective_conv_gru_large_3x3() {
    selective_conv_gru("selective_conv_gru_large", "SelectiveConvGRU (3x3)", 3);
}

/// A SelectiveGRU whose first input (x0) is the context map, as in the model.
fn selective_gru(c: &Case, h: &Tensor, xs: &[&Tensor]) -> SelectiveGru {
    let cin = xs.iter().map(|x| channels(x)).sum();
    SelectiveGru::load(
        &c.vb(),
        channels(h),
        cin,
        channels(xs[0]),
        UpdateTiles::IGEV,
    )
    .unwrap()
}

#[test]
fn selective_gru08_three_inputs() {
    let c = Case::new(
        selective(),
        "selective_gru08",
        "SelectiveGRU (three inputs)",
    )
    .with_winograd(UpdateTiles::IGEV);
    let h = c.input("h");
    let xs = [c.input("x0"), c.input("x1"), c.input("x2")];
    let l = selective_gru(&c, h, &xs);
    // Both ways of holding the 1x1 branch's biases (the lean plan computes them per use).
    for per_use in [false, true] {
        let ctx = l.context(xs[0].clone(), per_use).unwrap();
        c.check(&[l.forward(c.input("attn"), h, &ctx, &xs[1..]).unwrap()]);
    }
}

#[test]
fn selective_gru16_two_inputs() {
    let c = Case::new(selective(), "selective_gru16", "SelectiveGRU (two inputs)")
        .with_winograd(UpdateTiles::IGEV);
    let h = c.input("h");
    let xs = [c.input("x0"), c.input("x1")];
    let l = selective_gru(&c, h, &xs);
    // Both ways of holding the 1x1 branch's biases (the lean plan computes them per use).
    for per_use in [false, true] {
        let ctx = l.context(xs[0].clone(), per_use).unwrap();
        c.check(&[l.forward(c.input("attn"), h, &ctx, &xs[1..]).unwrap()]);
    }
}

#[test]
fn selective_motion_encoder() {
    let c = Case::new(
        selective(),
        "motion_encoder",
        "BasicMotionEncoder (SelectiveMotionEncoder)",
    )
    .with_winograd(UpdateTiles::IGEV);
    let cv = c.input("cv");
    let l = BasicMotionEncoder::load(&c.vb(), channels(cv), UpdateTiles::IGEV).unwrap();
    c.check(&[l.forward(c.input("disp"), cv).unwrap()]);
}

#[test]
fn selective_update_block() {
    let c = Case::new(
        selective(),
        "update_block",
        "BasicSelectiveMultiUpdateBlock",
    )
    .with_winograd(UpdateTiles::IGEV);
    let cv = c.input("cv");
    let l = BasicSelectiveMultiUpdateBlock::load(&c.vb(), 128, channels(cv)).unwrap();
    let get = |k: &str| -> [Tensor; 3] { [0, 1, 2].map(|i| c.input(&format!("{k}{i}")).clone()) };
    let mut net = get("net");
    let (inp, attn) = (get("inp"), get("attn"));
    let delta = l
        .forward(
            &mut net,
            &l.contexts(inp, false).unwrap(),
            &attn,
            &Lookup::Whole(cv.clone()),
            c.input("disp"),
            &mut Trace::off(),
            "t",
        )
        .unwrap();
    let mask = l.mask_features(&net[0]).unwrap();
    let [n0, n1, n2] = net;
    c.check(&[n0, n1, n2, mask, delta]);
}
