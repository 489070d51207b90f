//! The lean memory plan computes the same function as the default one, bit for bit: the
//! context trunk and the finest GRU level's update in row bands (`great_model::bands`) and
//! the IGEV family's cost volume in slabs (`great_model::slabs`) against whole maps, block
//! by block and through every network of the registry, at sizes where the bands and slabs
//! really are several.
mod common;

use great_model::cost_volumes::{ExcitiveAttentionVolume, GeometryEncodingVolume};
use great_model::encoder::MultiBasicEncoder;
use great_model::features::CostVolume;
use great_model::keys::{EXCITIVE_POLICY, IGEV_FAMILY_POLICY, IGEV_KEYS, IGEV_STEREO_KEYS};
use great_model::update::{
    BasicMultiUpdateBlock, BasicRaftMultiUpdateBlock, BasicSelectiveMultiUpdateBlock, FineBand,
    Lookup,
};
use great_model::{Banding, MemoryPlan, ModelKind, Trace};
use great_tensor::{ops, Tensor};
use great_weights::synth::parse_key_list;
use great_weights::Weights;

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

/// A normalised-looking image with structure at every scale (values in -1..1).
fn image(h: usize, w: usize, seed: u32) -> Tensor {
    Tensor::from_fn(&[1, 3, h, w], |i| {
        let x = (i as u32)
            .wrapping_mul(2_654_435_761)
            .wrapping_add(seed.wrapping_mul(40_503));
        let p = (i % w) as f32 * 0.07 + (i / w % h) as f32 * 0.045;
        p.sin() * 0.6 + (x >> 8) as f32 / (1u32 << 24) as f32 * 0.8 - 0.4
    })
}

fn great_cnet() -> MultiBasicEncoder {
    let w = Weights::synth(&common::igev_keys(), 3).with_policy(great_model::keys::EXCITIVE_POLICY);
    MultiBasicEncoder::load(&w.pp("cnet"), 2, 128).unwrap()
}

#[test]
fn banded_context_trunk_equals_the_whole_one_bit_for_bit() {
    let cnet = great_cnet();
    for (h, w) in [(416, 64), (448, 96)] {
        let x = image(h, w, h as u32);
        let whole = cnet.trunk(&x).unwrap();
        for rows in [4, 8, 20, 36] {
            let bands = cnet.trunk_band_inputs(h, w, Banding::Rows(rows));
            assert!(
                bands.len() > 1,
                "{h}x{w} in bands of {rows}: really in bands"
            );
            assert!(
                bands.iter().all(|&(a, b)| b - a < h),
                "every band is less than the image"
            );
            let banded = cnet.trunk_banded(&x, Banding::Rows(rows)).unwrap();
            assert_eq!(banded.shape(), whole.shape());
            assert!(
                bits(&banded) == bits(&whole),
                "{h}x{w} in bands of {rows} rows"
            );
        }
    }
}

/// Every network of the registry on a tall pair (so that its context trunk really runs in
/// bands of 4 rows at 1/4 resolution), 2 iterations: the lean plan's disparity and
/// low-resolution output are the default plan's, bit for bit.
fn lean_equals_whole(model: &str, h: usize, w: usize) {
    let net = common::synth_model(model, 1, 64);
    let pattern = |seed: u32| {
        Tensor::from_fn(&[1, 3, h, w], move |i| {
            let (x, y) = ((i % w) as f32, (i / w % h) as f32);
            let c = (i / (w * h)) as f32;
            let n = (i as u32).wrapping_mul(2_246_822_519).wrapping_add(seed) >> 24;
            (127.0 + 90.0 * ((x + 3.0 * c) * 0.21 + y * 0.13).sin() + n as f32 * 0.1)
                .clamp(0.0, 255.0)
        })
    };
    let (left, right) = (pattern(1), pattern(2));
    let run = |plan: MemoryPlan| {
        let mut trace = Trace::off().with_plan(plan);
        net.infer(&left, &right, 2, &mut trace).unwrap()
    };
    let whole = run(MemoryPlan::default());
    let lean = run(MemoryPlan {
        context_trunk: Banding::Rows(4),
        cost_volume: Banding::Rows(8),
        gru_bands: Banding::Rows(8),
        ..MemoryPlan::lean()
    });
    assert!(
        bits(&lean.disparity) == bits(&whole.disparity),
        "{model}: disparity"
    );
    assert!(
        bits(&lean.low_res) == bits(&whole.low_res),
        "{model}: low-res output"
    );
}

#[test]
fn lean_plan_equals_whole_maps_for_every_network() {
    // 224 rows: the context trunk's 56 output rows run in 14 bands, the finest GRU level's
    // 56 rows (28 for RAFT-Stereo realtime at 1/8) in 7 (4): see
    // banded_gru_steps_equal_the_whole_ones_bit_for_bit for every update block's band
    // count there; the IGEV family's 56-row volume in 7 slabs.
    for kind in ModelKind::all() {
        let name = kind.name();
        let w = if name == "raft-stereo-realtime" {
            128
        } else {
            64
        };
        lean_equals_whole(name, 224, w);
    }
}

#[test]
fn feature_network_in_place_equals_the_whole_one_bit_for_bit() {
    use great_model::encoder::BasicEncoder;
    use great_model::layers::Norm;
    let keys = great_weights::synth::parse_key_list(great_model::keys::RAFT_STEREO_KEYS)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect::<Vec<_>>();
    let w = Weights::synth(&keys, 5);
    let fnet = BasicEncoder::load(&w.pp("fnet"), 256, Norm::Instance).unwrap();
    // layer1's two blocks and the second block of layer2 and layer3.
    assert_eq!(fnet.in_place_blocks(), 4);
    assert!(fnet.streams_in_bands());
    let x = image(96, 160, 7);
    let whole = fnet.forward(&x).unwrap();
    let lean = fnet.forward_planned(&x, &MemoryPlan::lean()).unwrap();
    assert!(bits(&lean) == bits(&whole));
    // The stem's resolution streamed in bands of 4 .. 64 rows (96 rows: 24 .. 2 bands, the
    // last one short for 20, 36 and 64), each norm's statistics from a pass over the
    // bands; two images at once are streamed one at a time.
    let two = ops::cat(&[&x, &image(96, 160, 8)], 0).unwrap();
    let whole_two = fnet.forward(&two).unwrap();
    for rows in [4, 8, 20, 36, 64] {
        let plan = MemoryPlan {
            instance_trunk: Banding::Rows(rows),
            ..MemoryPlan::lean()
        };
        let lean = fnet.forward_planned(&two, &plan).unwrap();
        assert!(bits(&lean) == bits(&whole_two), "bands of {rows} rows");
    }
}

/// A map with values in -1..1 that differ at every element.
fn noise(shape: &[usize], seed: u32) -> Tensor {
    Tensor::from_fn(shape, |i| {
        let x = (i as u32)
            .wrapping_mul(2_654_435_761)
            .wrapping_add(seed.wrapping_mul(97_531))
            .rotate_left(13)
            .wrapping_mul(40_503);
        (x >> 8) as f32 / (1u32 << 23) as f32 - 1.0
    })
}

fn synth_weights(keys: &str, seed: u64) -> Weights {
    let keys: Vec<(String, Vec<usize>)> = parse_key_list(keys)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect();
    Weights::synth(&keys, seed)
}

/// Hidden states and contexts of `levels` GRU levels (finest `h x w`, then halved), a
/// lookup of `cv` channels and a flow of `flow` channels (RAFT's y channel 0).
struct StepInputs {
    net: Vec<Tensor>,
    inp: Vec<Vec<Tensor>>,
    cv: Tensor,
    flow: Tensor,
}

fn step_inputs(levels: usize, h: usize, w: usize, cv: usize, flow: usize) -> StepInputs {
    let size = |l: usize| (h.div_ceil(1 << l), w.div_ceil(1 << l));
    let net = (0..levels)
        .map(|l| noise(&[1, 128, size(l).0, size(l).1], 10 + l as u32))
        .collect();
    let inp = (0..levels)
        .map(|l| {
            (0..3)
                .map(|k| {
                    let t = noise(&[1, 128, size(l).0, size(l).1], 20 + 3 * l as u32 + k);
                    t.map(|v| v * 0.5)
                })
                .collect()
        })
        .collect();
    let x = noise(&[1, 1, h, w], 40).map(|v| v * 4.0);
    let flow = if flow == 2 {
        great_tensor::ops::cat(&[&x, &Tensor::zeros(&[1, 1, h, w])], 1).unwrap()
    } else {
        x
    };
    StepInputs {
        net,
        inp,
        cv: noise(&[1, cv, h, w], 50),
        flow,
    }
}

/// The levels' context maps (the first of each level's inputs), as the Selective blocks'
/// contexts take them.
fn context_maps(x: &StepInputs) -> [Tensor; 3] {
    x.inp
        .iter()
        .map(|l| l[0].clone())
        .collect::<Vec<_>>()
        .try_into()
        .unwrap()
}

/// A spatial attention map per level: a sigmoid's, values in 0..1.
fn spatial_attention(x: &StepInputs, seed: u32) -> Vec<Tensor> {
    x.net
        .iter()
        .map(|n| {
            let (_, _, nh, nw) = n.dims4("attn").unwrap();
            noise(&[1, 1, nh, nw], seed + nh as u32).map(|v| 0.5 + 0.5 * v)
        })
        .collect()
}

/// A banded step's disparity update and hidden states are the whole step's, bit for bit.
fn assert_same_step(what: &str, banded: (&Tensor, &[Tensor]), whole: (&Tensor, &[Tensor])) {
    assert!(bits(banded.0) == bits(whole.0), "{what}: delta");
    for (l, (b, w)) in banded.1.iter().zip(whole.1).enumerate() {
        assert!(bits(b) == bits(w), "{what}: net[{l}]");
    }
    assert_eq!(banded.1.len(), whole.1.len(), "{what}: levels");
}

fn assert_real_bands(bands: &[FineBand], h: usize, what: &str) {
    assert!(bands.len() > 1, "{what}: {h} rows in {} bands", bands.len());
    assert_eq!(bands[0].out.0, 0, "{what}");
    assert_eq!(bands.last().unwrap().out.1, h, "{what}");
    for (a, b) in bands.iter().zip(&bands[1..]) {
        assert_eq!(a.out.1, b.out.0, "{what}: the outputs tile the map");
    }
    // Each part computes a row once: the bands' new hidden-state rows and motion feature
    // rows follow one another down the map, each band's starting where the last ended
    // (a streamed GRU's runs on to the tile's end, past its head's rows).
    let (mut h_end, mut f_end) = (0, 0);
    for b in bands {
        if b.new_h.0 < b.new_h.1 {
            assert!(
                b.new_h.0 == h_end || b.new_h.0 == h_end.max(b.head.0),
                "{what}: {b:?}"
            );
            h_end = b.new_h.1;
        }
        if b.features.0 < b.features.1 {
            assert_eq!(b.features.0, f_end.max(b.gru.0), "{what}: {b:?}");
            f_end = b.features.1;
        }
    }
    assert_eq!(
        h_end, h,
        "{what}: the new hidden state's rows reach the bottom"
    );
    for b in bands {
        let within = |(r0, r1): (usize, usize), (lo, hi): (usize, usize)| r0 <= lo && hi <= r1;
        assert!(within(b.head, b.out), "{what}: {b:?}");
        // The head's rows are the map's (written above), handed down, or this band's.
        assert!(
            b.new_h.0 == b.new_h.1 || (b.head.1 <= b.new_h.1 && b.new_h.0 < b.head.1),
            "{what}: {b:?}"
        );
        assert!(
            b.new_h.0 == b.new_h.1 || within(b.gru, b.new_h),
            "{what}: {b:?}"
        );
        assert!(within(b.gru, b.features), "{what}: {b:?}");
        assert!(
            b.features.0 == b.features.1 || within(b.motion, b.features),
            "{what}: {b:?}"
        );
        // (The motion encoder's and the GRU's halos may span a map this small.)
        assert!(
            b.head.1 - b.head.0 < h,
            "{what}: every head band is less than the map"
        );
    }
}

#[test]
fn banded_gru_steps_equal_the_whole_ones_bit_for_bit() {
    let lean = |rows| {
        Trace::off().with_plan(MemoryPlan {
            gru_bands: Banding::Rows(rows),
            ..MemoryPlan::default()
        })
    };
    // IGEV-Stereo / GREAT-IGEV: BasicMultiUpdateBlock, 162 lookup channels, 3 levels.
    let igev = BasicMultiUpdateBlock::load(
        &synth_weights(great_model::IGEV_KEYS, 5).pp("update_block"),
        128,
        162,
    )
    .unwrap();
    // GREAT-RAFT / RAFT-Stereo: BasicRaftMultiUpdateBlock, 36 lookup channels.
    let raft = BasicRaftMultiUpdateBlock::load(
        &synth_weights(great_model::RAFT_KEYS, 6).pp("update_block"),
        128,
        36,
        4,
    )
    .unwrap();
    // GREAT-Selective / Selective-IGEV: two GRU branches per level blended by attention.
    let selective = BasicSelectiveMultiUpdateBlock::load(
        &synth_weights(great_model::SELECTIVE_KEYS, 7).pp("update_block"),
        128,
        162,
    )
    .unwrap();
    // Heights of each residue mod the tile; bands of a few tile rows (some with no new
    // hidden-state rows of their own) up to several.
    for (h, w, rows) in [
        (56, 24, 8),
        (61, 20, 12),
        (96, 16, 40),
        (75, 12, 16),
        (90, 12, 20),
    ] {
        let x = step_inputs(3, h, w, 162, 1);
        let whole_net: [Tensor; 3] = x.net.clone().try_into().unwrap();
        let mut whole = whole_net.clone();
        let d_whole = igev
            .forward(
                &mut whole,
                &x.inp,
                &Lookup::Whole(x.cv.clone()),
                &x.flow,
                &mut Trace::off(),
                "",
            )
            .unwrap();
        assert_real_bands(&igev.fine_bands(h, Banding::Rows(rows)), h, "IGEV");
        // The banded step looks up its bands' rows alone (as the lean IGEV loop does).
        let band_rows = |r0: usize, r1: usize| Ok(ops::narrow(&x.cv, 2, r0, r1 - r0)?);
        let by_rows = Lookup::Rows {
            h,
            rows: &band_rows,
        };
        let mut banded = whole_net.clone();
        let d_banded = igev
            .forward(&mut banded, &x.inp, &by_rows, &x.flow, &mut lean(rows), "")
            .unwrap();
        assert_same_step(
            &format!("IGEV {h}x{w} / {rows}"),
            (&d_banded, &banded),
            (&d_whole, &whole),
        );

        let x = step_inputs(3, h, w, 36, 2);
        let mut whole = x.net.clone();
        let d_whole = raft
            .forward(
                &mut whole,
                &x.inp,
                &Lookup::Whole(x.cv.clone()),
                &x.flow,
                &mut Trace::off(),
                "",
            )
            .unwrap();
        assert_real_bands(&raft.fine_bands(h, Banding::Rows(rows)), h, "RAFT");
        let mut banded = x.net.clone();
        let d_banded = raft
            .forward(
                &mut banded,
                &x.inp,
                &Lookup::Whole(x.cv.clone()),
                &x.flow,
                &mut lean(rows),
                "",
            )
            .unwrap();
        assert_same_step(
            &format!("RAFT {h}x{w} / {rows}"),
            (&d_banded, &banded),
            (&d_whole, &whole),
        );
        let mask = raft.mask(&whole[0]).unwrap();
        let mask_banded = raft.mask_banded(&whole[0], Banding::Rows(rows)).unwrap();
        assert!(
            bits(&mask_banded) == bits(&mask),
            "RAFT {h}x{w} / {rows}: mask"
        );

        let x = step_inputs(3, h, w, 162, 1);
        let held = selective.contexts(context_maps(&x), false).unwrap();
        let attn = spatial_attention(&x, 60);
        let whole_net: [Tensor; 3] = x.net.clone().try_into().unwrap();
        let mut whole = whole_net.clone();
        let d_whole = selective
            .forward(
                &mut whole,
                &held,
                &attn,
                &Lookup::Whole(x.cv.clone()),
                &x.flow,
                &mut Trace::off(),
                "",
            )
            .unwrap();
        assert_real_bands(
            &selective.fine_bands(h, Banding::Rows(rows)),
            h,
            "Selective",
        );
        let band_rows = |r0: usize, r1: usize| Ok(ops::narrow(&x.cv, 2, r0, r1 - r0)?);
        let by_rows = Lookup::Rows {
            h,
            rows: &band_rows,
        };
        // The lean plan's: the 1x1 branches' biases computed per band (finest level) or
        // per step (coarser levels) from the context maps; and both ways on whole maps.
        let per_use = selective.contexts(context_maps(&x), true).unwrap();
        for (ctx, mut trace, what) in [
            (&held, lean(rows), "banded, held biases"),
            (&per_use, lean(rows), "banded, biases per band"),
            (&per_use, Trace::off(), "whole, biases per step"),
        ] {
            let mut banded = whole_net.clone();
            let d_banded = selective
                .forward(&mut banded, ctx, &attn, &by_rows, &x.flow, &mut trace, "")
                .unwrap();
            assert_same_step(
                &format!("Selective {h}x{w} / {rows} ({what})"),
                (&d_banded, &banded),
                (&d_whole, &whole),
            );
        }
    }
    // The networks' tall test pair: 56 rows at 1/4, 28 at 1/8 (RAFT-Stereo realtime).
    for h in [56, 28] {
        assert_real_bands(&igev.fine_bands(h, Banding::Rows(8)), h, "IGEV");
        assert_real_bands(&raft.fine_bands(h, Banding::Rows(8)), h, "RAFT");
        assert_real_bands(&selective.fine_bands(h, Banding::Rows(8)), h, "Selective");
    }
    // One band, or whole maps: no bands.
    assert!(igev.fine_bands(56, Banding::Rows(56)).is_empty());
    assert!(igev.fine_bands(56, Banding::Whole).is_empty());

    // The lean plan's GRU loop keeps its bands' freed buffers for the next bands
    // (great_tensor::BandReuse, buffers of 1 MiB and more): maps wide enough for that,
    // two banded steps in one scope (the second on reused buffers throughout, their
    // old values still in them) give the whole step's bits each time.
    let (h, w, rows) = (64, 192, 24);
    let x = step_inputs(3, h, w, 162, 1);
    let attn = spatial_attention(&x, 70);
    let whole_net: [Tensor; 3] = x.net.clone().try_into().unwrap();
    let mut whole = whole_net.clone();
    let held = selective.contexts(context_maps(&x), false).unwrap();
    let cv = Lookup::Whole(x.cv.clone());
    let d_whole = selective
        .forward(
            &mut whole,
            &held,
            &attn,
            &cv,
            &x.flow,
            &mut Trace::off(),
            "",
        )
        .unwrap();
    let per_use = selective.contexts(context_maps(&x), true).unwrap();
    let _pool = great_tensor::BandReuse::start(128 << 20);
    for pass in 0..2 {
        let mut banded = whole_net.clone();
        let d_banded = selective
            .forward(
                &mut banded,
                &per_use,
                &attn,
                &cv,
                &x.flow,
                &mut lean(rows),
                "",
            )
            .unwrap();
        assert_same_step(
            &format!("pooled pass {pass}"),
            (&d_banded, &banded),
            (&d_whole, &whole),
        );
    }
}

/// Features of the shapes the IGEV trunk hands a cost volume (values about -1..1, a
/// different pattern per map): the pair's 1/4 features `[2, 96, h, w]` and the left
/// features at 1/4 .. 1/32.
fn trunk_features(h: usize, w: usize) -> (Tensor, Vec<Tensor>) {
    let map = |shape: &[usize], seed: u32| {
        Tensor::from_fn(shape, |i| {
            let x = (i as u32)
                .wrapping_mul(2_654_435_761)
                .wrapping_add(seed.wrapping_mul(40_503));
            ((i % 7) as f32 * 0.3 + (i % 13) as f32 * 0.11).sin() * 0.5
                + (x >> 8) as f32 / (1u32 << 24) as f32
                - 0.5
        })
    };
    let pair = map(&[2, 96, h, w], 1);
    let left = great_tensor::ops::narrow(&pair, 0, 0, 1).unwrap();
    let coarser = [(64, 2), (192, 4), (160, 8)]
        .iter()
        .enumerate()
        .map(|(i, &(c, s))| map(&[1, c, h / s, w / s], 2 + i as u32));
    (pair, std::iter::once(left).chain(coarser).collect())
}

/// The volume `V` on whole maps and in slabs of several heights: the same match features
/// (GREAT's matching attention runs in bands under the same plan), volume and initial
/// disparity, bit for bit.
fn slabs_equal_whole<V: CostVolume>(weights: &Weights, what: &str) {
    // 72 rows at 1/4 (and 9 at 1/32, where the hourglass ends); 24 columns.
    let (h, w) = (72, 24);
    let (pair, left_feats) = trunk_features(h, w);
    for max_disp in [64, 96] {
        let volume = V::load(&weights.pp(""), max_disp).unwrap();
        let run = |plan: MemoryPlan| {
            let mut trace = Trace::off().with_plan(plan);
            volume
                .forward(pair.clone(), &left_feats, &mut trace)
                .unwrap()
        };
        let whole = run(MemoryPlan::default());
        for rows in [8, 16, 24, 40] {
            let slabbed = run(MemoryPlan {
                cost_volume: Banding::Rows(rows),
                ..MemoryPlan::default()
            });
            let case = format!("{what}, max_disp {max_disp}, slabs of {rows} of {h} rows");
            assert!(
                bits(&slabbed.match_left) == bits(&whole.match_left)
                    && bits(&slabbed.match_right) == bits(&whole.match_right),
                "{case}: match features"
            );
            assert_eq!(slabbed.volume.shape(), whole.volume.shape(), "{case}");
            assert!(
                bits(&slabbed.volume) == bits(&whole.volume),
                "{case}: volume"
            );
            assert!(
                bits(&slabbed.init_disp) == bits(&whole.init_disp),
                "{case}: initial disparity"
            );
        }
        assert!(
            whole.volume.data().iter().any(|&v| v != 0.0),
            "{what}: a volume with something in it"
        );
    }
}

fn synth(keys: &str, policy: great_weights::KeyPolicy) -> Weights {
    let keys: Vec<_> = parse_key_list(keys)
        .unwrap()
        .into_iter()
        .map(|(k, s, _)| (k, s))
        .collect();
    Weights::synth(&keys, 5).with_policy(policy)
}

#[test]
fn geometry_volume_in_slabs_equals_whole_maps_bit_for_bit() {
    let w = synth(IGEV_STEREO_KEYS, IGEV_FAMILY_POLICY);
    slabs_equal_whole::<GeometryEncodingVolume>(&w, "geometry encoding volume");
}

#[test]
fn excitive_attention_volume_in_slabs_equals_whole_maps_bit_for_bit() {
    let w = synth(IGEV_KEYS, EXCITIVE_POLICY);
    slabs_equal_whole::<ExcitiveAttentionVolume>(&w, "excitive attention volume");
}
