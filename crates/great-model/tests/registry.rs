//! The registry: key lists, detection from the keys (with and without `module.`), the key
//! policy of each network, and every way a checkpoint can fail to fit: a specific, typed
//! error naming the file and the keys.
use great_model::keys::{self, key_shapes};
use great_model::{load_model, LoadOptions, ModelError, ModelKind, RunConfig, NETWORKS};
use great_tensor::testing::testdata;
use great_tensor::Tensor;
use great_weights::synth::{parse_key_list, synth_tensor};
use great_weights::{write_synth_file, WeightError, Weights};
use std::collections::HashMap;
use std::path::PathBuf;

fn kind(name: &str) -> ModelKind {
    ModelKind::from_name(name).unwrap()
}

/// A file under the system temp dir, removed on drop.
struct TempFile(PathBuf);
impl TempFile {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("great-model-{}-{name}", std::process::id()));
        let _ = std::fs::remove_file(&p);
        Self(p)
    }
}
impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// synth-v1 tensors of `model`'s float keys (step counters left out), as in memory.
fn synth_map(model: &str, seed: u64) -> HashMap<String, Tensor> {
    key_shapes(kind(model).key_list())
        .unwrap()
        .into_iter()
        .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
        .map(|(k, s)| {
            let v = synth_tensor(&k, &s, seed);
            let t = Tensor::new(&s, v).unwrap();
            (k, t)
        })
        .collect()
}

fn opts(model: Option<&str>, strict: bool) -> LoadOptions {
    LoadOptions {
        model: model.map(kind),
        config: RunConfig::default(),
        strict,
    }
}

#[test]
fn registry_lists_the_three_networks() {
    assert_eq!(
        ModelKind::names(),
        [
            "great-igev",
            "great-raft",
            "great-selective",
            "raft-stereo",
            "raft-stereo-realtime",
            "raft-stereo-rvc",
            "igev-stereo",
            "selective-igev"
        ]
    );
    for n in NETWORKS {
        let k = kind(n.name);
        assert_eq!(k.name(), n.name);
        assert_eq!(k.to_string(), n.name);
        if n.repo == "JarvisLee0423/GREAT-Stereo" {
            assert!(n.official.starts_with("models/great_stereo/great_"));
        } else {
            assert!(n.official.ends_with(".py"), "{}", n.name);
        }
    }
    for name in ["raft-stereo", "raft-stereo-realtime", "raft-stereo-rvc"] {
        let n = kind(name).network();
        assert_eq!(
            (n.repo, n.official),
            ("princeton-vl/RAFT-Stereo", "core/raft_stereo.py")
        );
    }
    assert_eq!(kind("raft-stereo").network().default_iters, 32);
    assert_eq!(kind("raft-stereo-realtime").network().default_iters, 7);
    assert_eq!(
        kind("raft-stereo-realtime").network().checkpoints,
        ["raftstereo-realtime.pth"]
    );
    assert_eq!(
        kind("raft-stereo-rvc").network().variant_of,
        Some("raft-stereo")
    );
    assert_eq!(ModelKind::from_name("GREAT_RAFT"), Some(kind("great-raft")));
    assert_eq!(ModelKind::from_name("raft"), None);
    assert_eq!(ModelKind::default(), kind("great-igev"));
}

/// The lists the crate embeds are the reference's (mirrored in testdata/keys), with the
/// reference README's key and learnable-parameter counts.
#[test]
fn embedded_key_lists_are_the_official_ones() {
    for (name, file, keys, params) in [
        ("great-igev", "great_igev.txt", 1263, 14_436_744u64),
        ("great-raft", "great_raft.txt", 443, 12_397_970),
        ("great-selective", "great_selective.txt", 1278, 14_979_562),
        ("raft-stereo", "raft_stereo.txt", 337, 11_116_176),
        (
            "raft-stereo-realtime",
            "raft_stereo_realtime.txt",
            309,
            9_865_568,
        ),
        ("raft-stereo-rvc", "raft_stereo_rvc.txt", 152, 11_108_688),
        ("igev-stereo", "igev_stereo.txt", 770, 12_598_114),
        ("selective-igev", "selective_igev.txt", 785, 13_140_932),
    ] {
        let text = kind(name).key_list();
        let mirror = std::fs::read_to_string(testdata("keys").join(file)).unwrap();
        assert_eq!(
            text, mirror,
            "{name}: crate key list differs from testdata/keys/{file}"
        );
        let list = parse_key_list(text).unwrap();
        assert_eq!(list.len(), keys, "{name}: keys");
        let learnable: u64 = list
            .iter()
            .filter(|(k, _, _)| {
                // buffers, and the norm3 twins (one module registered twice: counted once)
                !k.ends_with("running_mean")
                    && !k.ends_with("running_var")
                    && !k.ends_with("num_batches_tracked")
                    && !k.contains(".norm3.")
            })
            .map(|(_, s, _)| s.iter().product::<usize>() as u64)
            .sum();
        assert_eq!(learnable, params, "{name}: learnable parameters");
        assert_eq!(
            kind(name).parameter_count(),
            params,
            "{name}: parameter_count"
        );
    }
}

#[test]
fn each_key_list_is_detected_as_its_network() {
    for n in NETWORKS {
        let list = parse_key_list(n.keys).unwrap();
        let detected = ModelKind::detect(list.iter().map(|(k, _, _)| k.as_str()));
        assert_eq!(detected, Some(kind(n.name)), "{}", n.name);
    }
    // Unrelated keys match nothing.
    assert_eq!(ModelKind::detect(["encoder.weight", "decoder.bias"]), None);
    assert_eq!(ModelKind::detect(std::iter::empty()), None);
}

#[test]
fn norm3_alias_both_ways() {
    assert_eq!(
        keys::residual_norm3_alias("cnet.layer2.0.norm3.running_var").as_deref(),
        Some("cnet.layer2.0.downsample.1.running_var")
    );
    assert_eq!(
        keys::residual_norm3_alias("cnet.layer2.0.downsample.1.bias").as_deref(),
        Some("cnet.layer2.0.norm3.bias")
    );
    assert_eq!(
        keys::residual_norm3_alias("fnet.layer2.0.downsample.0.weight"),
        None
    );
}

/// A `module.`-prefixed synth file of each official list loads as its network without
/// `--model`, every key accounted for: the training-only keys are accepted (not unused),
/// the `norm3` twins read through `downsample.1`, strict mode passes.
#[test]
fn module_prefixed_checkpoints_load_with_nothing_unused() {
    for (name, training_only, twins) in [
        // spx.0 (2), spx_2 (conv1, conv2), spx_4 (0.conv, 1), conv1_up.bn (4 floats)
        ("great-igev", 10, 16),
        ("great-raft", 0, 16),
        ("great-selective", 10, 16),
        ("raft-stereo", 0, 16),
        // never run with 2 GRU levels: cnet.layer5 (block 0: 3 convs, norm1, norm2, norm3 and
        // its downsample.1 twin: 6 + 4 * 4 = 22 float keys; block 1: 2 convs, 2 norms: 12),
        // cnet.outputs32 (2 convs: 4 keys), update_block.gru32 (3 convs: 6); so only the
        // downsample blocks of layer2..layer4 have twins that are read (3 x 4)
        ("raft-stereo-realtime", 22 + 12 + 4 + 6, 12),
        // no norm keys in cnet, so no norm3 twins either
        ("raft-stereo-rvc", 0, 0),
        // the same heads, cost_agg.conv1_up.bn; the same context network's twins
        ("igev-stereo", 10, 16),
        ("selective-igev", 10, 16),
    ] {
        let f = TempFile::new(&format!("{name}.safetensors"));
        let list = parse_key_list(kind(name).key_list()).unwrap();
        write_synth_file(&list, 0, "module.", &f.0).unwrap();
        let w = Weights::from_file(&f.0).unwrap();
        assert!(w.prefix_stripped());
        let loaded = load_model(w, &opts(None, true)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(loaded.kind, kind(name));
        let rep = &loaded.report;
        assert!(rep.is_ok() && rep.unused.is_empty(), "{name}: {rep}");
        assert!(rep.prefix_stripped);
        assert_eq!(rep.optional_unused.len(), training_only, "{name}: {rep}");
        assert!(
            rep.optional_unused
                .iter()
                .all(|k| (kind(name).policy().optional)(k)),
            "{name}"
        );
        assert!(!rep.applied.iter().any(|k| k.contains(".norm3.")), "{name}");
        // synth-v1 hashes each key, so the norm3 / downsample.1 twins differ (a real
        // checkpoint has them equal): warned about, downsample.1 is what was read.
        assert_eq!(rep.alias_warnings.len(), twins, "{name}: {rep}");
        assert!(
            rep.alias_warnings
                .iter()
                .all(|w| w.contains("downsample.1")),
            "{name}"
        );
        let float_keys = list
            .iter()
            .filter(|(k, _, _)| !k.ends_with("num_batches_tracked"))
            .count();
        assert_eq!(
            rep.applied.len() + rep.optional_unused.len() + twins,
            float_keys,
            "{name}: every float key applied, training-only or an alias"
        );
    }
}

#[test]
fn another_networks_checkpoint_given_with_model_names_both() {
    for (file_model, asked) in [
        ("great-igev", "great-raft"),
        ("great-raft", "great-igev"),
        ("great-igev", "great-selective"),
        ("great-selective", "great-igev"),
        ("great-raft", "raft-stereo"),
        ("raft-stereo", "great-raft"),
        ("raft-stereo-realtime", "raft-stereo"),
        ("raft-stereo", "raft-stereo-realtime"),
        // the variant relation goes one way: an RVC checkpoint is a RAFT-Stereo one, not
        // the other way round
        ("raft-stereo", "raft-stereo-rvc"),
        ("raft-stereo-rvc", "raft-stereo-realtime"),
        ("igev-stereo", "great-igev"),
        ("great-igev", "igev-stereo"),
        ("selective-igev", "igev-stereo"),
        ("selective-igev", "great-selective"),
    ] {
        let w = Weights::from_tensors(synth_map(file_model, 0));
        match load_model(w, &opts(Some(asked), false)) {
            Err(ModelError::WrongModel {
                requested,
                detected,
                ..
            }) => assert_eq!((requested, detected), (asked, file_model)),
            other => panic!("{file_model} as {asked}: {:?}", other.map(|l| l.kind)),
        }
    }
}

#[test]
fn raft_checkpoint_with_a_missing_key_names_it() {
    let mut map = synth_map("great-raft", 1);
    // in key-list order (update_block comes before fnet)
    let gone = [
        "update_block.mask.2.bias",
        "fnet.layer2.0.downsample.0.weight",
    ];
    for k in gone {
        assert!(map.remove(k).is_some(), "{k}");
    }
    // Still recognised as GREAT-RAFT, so the error can say what is missing.
    let err = load_model(Weights::from_tensors(map), &opts(None, false)).unwrap_err();
    let msg = err.to_string();
    match &err {
        ModelError::Incomplete { model, report, .. } => {
            assert_eq!(*model, "great-raft");
            let missing: Vec<&str> = report.missing.iter().map(|(k, _)| k.as_str()).collect();
            assert_eq!(missing, gone, "{msg}");
        }
        other => panic!("expected Incomplete, got {other}"),
    }
    assert!(
        msg.contains("not a complete great-raft checkpoint"),
        "{msg}"
    );
    for k in gone {
        assert!(msg.contains(k), "{msg}");
    }
}

#[test]
fn mis_shaped_key_names_both_shapes() {
    for (model, key, bad) in [
        (
            "great-raft",
            "update_block.encoder.convf1.weight",
            vec![64, 1, 7, 7],
        ),
        (
            "great-selective",
            "update_block.gru04.small_gru.convz.weight",
            vec![128, 512, 3, 3],
        ),
        ("great-selective", "cam.fc.0.weight", vec![16, 128, 1, 1]),
    ] {
        let mut map = synth_map(model, 2);
        let good = map[key].shape().to_vec();
        map.insert(key.into(), Tensor::zeros(&bad));
        let err = load_model(Weights::from_tensors(map), &opts(Some(model), false)).unwrap_err();
        match &err {
            ModelError::Incomplete { report, .. } => {
                assert_eq!(
                    report.mismatched,
                    vec![(key.to_string(), good, bad)],
                    "{err}"
                )
            }
            other => panic!("{model}: expected Incomplete, got {other}"),
        }
    }
}

#[test]
fn unused_key_is_reported_and_fails_under_strict() {
    for model in ["great-raft", "great-selective"] {
        let mut map = synth_map(model, 3);
        map.insert("extra_head.weight".into(), Tensor::zeros(&[4, 3]));
        let loaded = load_model(Weights::from_tensors(map.clone()), &opts(None, false)).unwrap();
        assert_eq!(loaded.kind, kind(model));
        assert_eq!(loaded.report.unused, vec!["extra_head.weight".to_string()]);
        match load_model(Weights::from_tensors(map), &opts(None, true)) {
            Err(ModelError::Weights(WeightError::Load(rep))) => {
                assert_eq!(rep.unused, vec!["extra_head.weight".to_string()])
            }
            other => panic!("{model}: strict accepted an unused key: {:?}", other.err()),
        }
    }
}

#[test]
fn unrelated_checkpoint_is_no_model() {
    let mut map = HashMap::new();
    map.insert("encoder.weight".to_string(), Tensor::zeros(&[2]));
    match load_model(Weights::from_tensors(map), &opts(None, false)) {
        Err(e @ ModelError::UnknownModel { .. }) => {
            let m = e.to_string();
            assert!(m.contains("match no network"), "{m}");
            assert!(m.contains("closest is"), "{m}");
            assert!(m.contains("unexpected: encoder.weight"), "{m}");
        }
        other => panic!("expected UnknownModel, got {:?}", other.map(|l| l.kind)),
    }
}

#[test]
fn bad_max_disp_is_refused_by_the_excitive_networks() {
    for model in ["great-igev", "great-selective"] {
        let o = LoadOptions {
            model: Some(kind(model)),
            config: RunConfig { max_disp: 100 },
            strict: false,
        };
        match great_model::load_synth(0, &o) {
            Err(ModelError::Input(m)) => assert!(m.contains("multiple of 32"), "{m}"),
            other => panic!("{model}: {:?}", other.map(|l| l.kind)),
        }
    }
}

/// docs/reference.md, edge cases: at a padded width of 32 the official GREAT-RAFT fails
/// building its fifth pyramid level; ours refuses the pair with a specific error first.
#[test]
fn raft_refuses_images_32_pixels_wide() {
    let net = great_model::load_synth(0, &opts(Some("great-raft"), false))
        .unwrap()
        .model;
    let img = Tensor::from_fn(&[1, 3, 40, 32], |i| (i % 251) as f32);
    match net.infer(&img, &img, 1, &mut great_model::Trace::off()) {
        Err(ModelError::Input(m)) => assert!(m.contains("wider than 32"), "{m}"),
        other => panic!(
            "expected an input error, got {:?}",
            other.map(|o| o.disparity)
        ),
    }
}

/// The load report's line on detection names the network, the counts and the runner-up; a
/// damaged checkpoint's differences name its missing and extra keys.
#[test]
fn detection_says_which_network_and_why() {
    use great_model::registry::Detection;
    for n in NETWORKS {
        let list = parse_key_list(n.keys).unwrap();
        let d = Detection::of(list.iter().map(|(k, _, _)| k.as_str())).unwrap();
        assert_eq!(d.kind, kind(n.name));
        assert_eq!((d.common, d.expected), (list.len(), list.len()));
        assert_eq!((d.missing_count, d.unexpected_count), (0, 0));
        let why = d.explain();
        let counts = format!("{} of its {} official keys present", list.len(), list.len());
        assert!(why.contains(&counts), "{why}");
        assert!(why.starts_with(n.name) && why.contains(n.title), "{why}");
        let (other, score) = d.runner_up.unwrap();
        assert!(other != kind(n.name) && score < 1.0, "{why}");
    }
    let list = parse_key_list(NETWORKS[0].keys).unwrap();
    let mut keys: Vec<&str> = list.iter().skip(3).map(|(k, _, _)| k.as_str()).collect();
    keys.push("extra.weight");
    let d = Detection::of(keys).unwrap();
    assert_eq!((d.missing_count, d.unexpected_count), (3, 1));
    let diff = d.differences();
    assert!(diff.contains(list[0].0.as_str()), "{diff}");
    assert!(diff.contains("unexpected: extra.weight"), "{diff}");
}

/// iraftstereo_rvc.pth is one of RAFT-Stereo's released checkpoints: asked for as
/// `raft-stereo` (or told from its keys, or asked for by its own name) it loads as the RVC
/// network (InstanceNorm context network; RAFT-Stereo's BatchNorm build would miss every
/// cnet norm key), with nothing unused under strict, and gives the RVC network's output.
#[test]
fn rvc_checkpoint_loads_when_raft_stereo_is_asked_for() {
    let f = TempFile::new("rvc.safetensors");
    let list = parse_key_list(kind("raft-stereo-rvc").key_list()).unwrap();
    write_synth_file(&list, 0, "module.", &f.0).unwrap();
    let img = Tensor::from_fn(&[1, 3, 32, 64], |i| ((i * 37) % 251) as f32);
    let mut outs = Vec::new();
    for asked in [Some("raft-stereo"), None, Some("raft-stereo-rvc")] {
        let w = Weights::from_file(&f.0).unwrap();
        let loaded = load_model(w, &opts(asked, true)).unwrap_or_else(|e| panic!("{asked:?}: {e}"));
        assert_eq!(loaded.kind, kind("raft-stereo-rvc"), "{asked:?}");
        assert!(loaded.report.unused.is_empty(), "{asked:?}");
        let out = loaded
            .model
            .infer(&img, &img, 1, &mut great_model::Trace::off())
            .unwrap();
        outs.push(out.disparity.data().to_vec());
    }
    assert!(outs.iter().all(|o| o == &outs[0]));
    let direct = great_model::load_synth(0, &opts(Some("raft-stereo-rvc"), true))
        .unwrap()
        .model
        .infer(&img, &img, 1, &mut great_model::Trace::off())
        .unwrap();
    assert_eq!(direct.disparity.data(), &outs[0][..]);
}

/// At 1/8 resolution the realtime model's pyramid needs a padded width of 128 (96 -> 12
/// columns: 6, 3, 1 and then none); RAFT-Stereo at 1/4 needs 64, as GREAT-RAFT. Each refuses
/// narrower pairs by name, before any compute, and runs the narrowest accepted one.
#[test]
fn raft_stereo_refuses_narrow_images() {
    for (model, title, narrowest_bad, widest_refused) in [
        ("raft-stereo", "RAFT-Stereo", 32, 32),
        ("raft-stereo-rvc", "RAFT-Stereo RVC", 32, 32),
        ("raft-stereo-realtime", "RAFT-Stereo realtime", 96, 96),
    ] {
        let net = great_model::load_synth(0, &opts(Some(model), false))
            .unwrap()
            .model;
        let bad = Tensor::from_fn(&[1, 3, 40, narrowest_bad], |i| (i % 251) as f32);
        match net.infer(&bad, &bad, 1, &mut great_model::Trace::off()) {
            Err(ModelError::Input(m)) => assert!(
                m.starts_with(title) && m.contains(&format!("wider than {widest_refused}")),
                "{m}"
            ),
            other => panic!(
                "{model}: expected an input error, got {:?}",
                other.map(|o| o.disparity)
            ),
        }
        let good = Tensor::from_fn(&[1, 3, 20, widest_refused + 1], |i| (i % 251) as f32);
        let out = net
            .infer(&good, &good, 1, &mut great_model::Trace::off())
            .unwrap();
        assert_eq!(out.disparity.shape(), &[1, 1, 20, widest_refused + 1]);
        assert!(
            out.disparity.data().iter().all(|v| v.is_finite()),
            "{model}"
        );
    }
}

/// Every network reports its stages and each GRU iteration to a progress callback, and a
/// set cancellation token stops it at the first iteration with `Cancelled`.
#[test]
fn progress_and_cancellation_in_every_loop() {
    use great_model::{Progress, Trace};
    use std::sync::atomic::AtomicBool;
    use std::sync::{Arc, Mutex};
    // One of each GRU loop: the IGEV family's and the RAFT family's.
    for model in ["great-igev", "raft-stereo"] {
        let net = great_model::load_synth(0, &opts(Some(model), false))
            .unwrap()
            .model;
        let img = Tensor::from_fn(&[1, 3, 32, 64], |i| ((i * 37) % 251) as f32);
        let events = Arc::new(Mutex::new(Vec::new()));
        let sink = events.clone();
        let mut trace = Trace::off().with_progress(move |p| sink.lock().unwrap().push(p));
        net.infer(&img, &img, 3, &mut trace).unwrap();
        let ev = events.lock().unwrap().clone();
        let iterations: Vec<(usize, usize)> = ev
            .iter()
            .filter_map(|p| match p {
                Progress::Iteration { done, of } => Some((*done, *of)),
                Progress::Stage(_) => None,
            })
            .collect();
        assert_eq!(iterations, [(0, 3), (1, 3), (2, 3)], "{model}: {ev:?}");
        assert!(
            ev.contains(&Progress::Stage("GRU iterations")),
            "{model}: {ev:?}"
        );
        let flag = Arc::new(AtomicBool::new(true));
        let mut trace = Trace::off().with_cancel(flag);
        match net.infer(&img, &img, 3, &mut trace) {
            Err(ModelError::Cancelled) => {}
            other => panic!("{model}: expected Cancelled, got {:?}", other.err()),
        }
    }
}
