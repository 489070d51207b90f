//! The importer against the official key lists: a `module.`-prefixed synth-v1 file of the
//! whole GREAT-IGEV list, and every way such a file can fail to fit.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use great_tensor::Tensor;
use great_weights::synth::{parse_key_list, synth_tensor};
use great_weights::{
    fold_batchnorm, fold_batchnorm_transposed, write_raw, write_safetensors, write_synth_file,
    Dtype, KeyPolicy, WeightError, WeightFile, Weights,
};

/// A policy of the shape GREAT-IGEV's (the real one lives in great-model): `X.norm3.S` and
/// `X.downsample.1.S` are twins, of which the model reads `downsample.1` (so `norm3` is
/// optional); `spx`, `spx_2`, `spx_4` are training-only. It exercises the mechanism on a
/// realistic key list.
fn alias_of(key: &str) -> Option<String> {
    if let Some((a, b)) = key.split_once(".downsample.1.") {
        return Some(format!("{a}.norm3.{b}"));
    }
    let (a, b) = key.split_once(".norm3.")?;
    Some(format!("{a}.downsample.1.{b}"))
}

fn is_training_only(key: &str) -> bool {
    ["spx.", "spx_2.", "spx_4."]
        .iter()
        .any(|p| key.starts_with(p))
}

fn optional(key: &str) -> bool {
    is_training_only(key) || key.contains(".norm3.")
}

const POLICY: KeyPolicy = KeyPolicy {
    alias: alias_of,
    optional,
};

fn with_policy(w: Weights) -> Weights {
    w.with_policy(POLICY)
}

type KeyList = Vec<(String, Vec<usize>, String)>;

fn igev_keys() -> KeyList {
    parse_key_list(include_str!("../../../testdata/keys/great_igev.txt")).unwrap()
}

fn shapes(keys: &KeyList) -> Vec<(String, Vec<usize>)> {
    keys.iter()
        .map(|(k, s, _)| (k.clone(), s.clone()))
        .collect()
}

/// A file under the system temp dir, removed on drop.
struct TempFile(PathBuf);
impl TempFile {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("great-weights-{}-{name}", std::process::id()));
        let _ = std::fs::remove_file(&p);
        Self(p)
    }
    fn path(&self) -> &Path {
        &self.0
    }
}
impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// What a model would read: every float key that is not training-only, not a `norm3`
/// twin (the model reads `downsample.1`) and not a step counter.
fn model_reads(keys: &KeyList) -> Vec<(String, Vec<usize>)> {
    keys.iter()
        .filter(|(k, _, _)| {
            !is_training_only(k) && !k.contains(".norm3.") && !k.ends_with("num_batches_tracked")
        })
        .map(|(k, s, _)| (k.clone(), s.clone()))
        .collect()
}

/// Builds "the model": every key read through nested `pp` paths, stopping at nothing.
fn build(w: &Weights, reads: &[(String, Vec<usize>)]) -> usize {
    let mut failed = 0;
    for (key, shape) in reads {
        let mut parts: Vec<&str> = key.split('.').collect();
        let last = parts.pop().unwrap();
        let mut p = w.pp(parts[0]);
        for s in &parts[1..] {
            p = p.pp(s);
        }
        assert_eq!(p.key(last), *key);
        if p.get(last, shape).is_err() {
            failed += 1;
        }
    }
    failed
}

#[test]
fn whole_igev_list_with_module_prefix_loads() {
    let keys = igev_keys();
    let f = TempFile::new("igev_module.safetensors");
    write_synth_file(&keys, 0, "module.", f.path()).unwrap();
    let raw = WeightFile::open(f.path()).unwrap();
    assert!(raw.tensors.iter().all(|(k, _)| k.starts_with("module.")));
    assert_eq!(raw.tensors.len() + raw.int_keys.len(), 1263);

    let w = with_policy(Weights::from_file(f.path()).unwrap());
    assert!(w.prefix_stripped());
    assert_eq!(w.keys().count(), 1263);
    // values are synth-v1 of the bare key
    let k = "cnet.conv1.weight";
    let shape = w.shape_of(k).unwrap().to_vec();
    assert_eq!(w.get(k, &shape).unwrap().data(), synth_tensor(k, &shape, 0));

    let up_front = w.missing_keys_for(&shapes(&keys));
    assert!(up_front.is_ok(), "{up_front}");
    assert!(up_front.prefix_stripped);
    assert!(up_front.unused.is_empty(), "{up_front}");
    assert!(up_front.check(true).is_ok());
    // training-only keys (spx, spx_2, spx_4) are accepted, not applied
    assert_eq!(up_front.optional_unused.len(), 6, "{up_front}");
    // 112 step counters, 6 training-only tensors and 16 `norm3` twins of what is read
    assert_eq!(up_front.applied.len() + 6 + 16, 1263 - 112);
    assert_eq!(up_front.applied.len(), model_reads(&keys).len());

    let reads = model_reads(&keys);
    assert_eq!(build(&w, &reads), 0);
    let report = w.report();
    assert!(report.is_ok(), "{report}");
    assert!(report.unused.is_empty(), "{report}");
    // synth-v1 hashes each key, so the norm3 / downsample.1 twins differ (a real checkpoint
    // has them equal): warned about, not an error; downsample.1 is what was read.
    assert_eq!(report.alias_warnings.len(), 16, "{report}");
    assert!(report.alias_warnings[0].contains("used `cnet.layer2.0.downsample.1."));
    assert_eq!(report.applied.len(), reads.len());
    // spx, spx_2, spx_4 are accepted without being read
    assert!(report.optional_unused.iter().any(|k| k.starts_with("spx.")));
    assert!(report
        .optional_unused
        .iter()
        .any(|k| k.starts_with("spx_4.")));
    assert!(!report
        .optional_unused
        .iter()
        .any(|k| k.starts_with("spx_gru.")));
    report.check(true).unwrap();
    let text = report.to_string();
    assert!(text.contains("`module.` prefix stripped"), "{text}");
    assert!(text.contains("0 missing"), "{text}");
}

fn igev_map(seed: u64) -> (HashMap<String, Tensor>, KeyList) {
    let keys = igev_keys();
    let map = keys
        .iter()
        .filter(|(k, _, _)| !k.ends_with("num_batches_tracked"))
        .map(|(k, s, _)| {
            let v = synth_tensor(k, s, seed);
            (k.clone(), Tensor::new(s, v).unwrap())
        })
        .collect();
    (map, keys)
}

#[test]
fn removed_and_renamed_keys_are_missing_with_did_you_mean() {
    let (mut map, keys) = igev_map(1);
    let gone = "cnet.layer1.0.conv1.weight";
    let t = map.remove(gone).unwrap();
    map.insert("cnet.layer1.0.conv_1.weight".into(), t);
    // a plain removal: missing, and no unused key is close enough to suggest
    let removed = "update_block.encoder.convd1.weight";
    assert!(map.remove(removed).is_some());
    let w = with_policy(Weights::from_tensors(map));

    let rep = w.missing_keys_for(&shapes(&keys));
    assert!(!rep.is_ok());
    let names: Vec<&str> = rep.missing.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(names, vec![gone, removed], "{rep}");
    assert_eq!(rep.suggestion(removed), None);
    assert_eq!(rep.suggestion(gone), Some("cnet.layer1.0.conv_1.weight"));
    assert_eq!(rep.unused, vec!["cnet.layer1.0.conv_1.weight".to_string()]);
    let text = rep.to_string();
    assert!(
        text.contains("did you mean `cnet.layer1.0.conv_1.weight`?"),
        "{text}"
    );
    let err = rep.check(false).unwrap_err();
    assert!(err.to_string().contains(gone), "{err}");

    // the same through `get`: an Err naming key, shape and suggestion, and recorded
    let reads = model_reads(&keys);
    let failed = build(&w, &reads);
    assert_eq!(failed, rep.missing.len());
    match w.get(gone, &[64, 64, 3, 3]) {
        Err(WeightError::Missing {
            key, suggestion, ..
        }) => {
            assert_eq!(key, gone);
            assert_eq!(suggestion.as_deref(), Some("cnet.layer1.0.conv_1.weight"));
        }
        other => panic!("expected Missing, got {other:?}"),
    }
    let after = w.report();
    assert!(after.missing.iter().any(|(k, _)| k == gone), "{after}");
    assert_eq!(after.suggestion(gone), Some("cnet.layer1.0.conv_1.weight"));
}

#[test]
fn wrong_shape_is_mismatched_with_both_shapes() {
    let (mut map, keys) = igev_map(2);
    let key = "cnet.conv1.weight";
    let good = map[key].shape().to_vec();
    let mut bad = good.clone();
    bad[0] += 1;
    map.insert(key.into(), Tensor::zeros(&bad));
    let w = with_policy(Weights::from_tensors(map));
    let rep = w.missing_keys_for(&shapes(&keys));
    assert_eq!(
        rep.mismatched,
        vec![(key.to_string(), good.clone(), bad.clone())]
    );
    let text = rep.to_string();
    assert!(
        text.contains(&format!("model expects {good:?}, file has {bad:?}")),
        "{text}"
    );
    match w.get(key, &good) {
        Err(WeightError::ShapeMismatch {
            key: k,
            expected,
            found,
            ..
        }) => {
            assert_eq!((k.as_str(), expected, found), (key, good.clone(), bad));
        }
        other => panic!("expected ShapeMismatch, got {other:?}"),
    }
    let after = w.report();
    assert_eq!(after.mismatched.len(), 1);
    assert!(!after.unused.contains(&key.to_string()));
    assert!(after.check(false).is_err());
}

#[test]
fn extra_key_is_unused_a_warning_and_an_error_under_strict() {
    let (mut map, keys) = igev_map(3);
    map.insert("decoder.extra.weight".into(), Tensor::zeros(&[3]));
    let w = with_policy(Weights::from_tensors(map));
    let rep = w.missing_keys_for(&shapes(&keys));
    assert!(rep.is_ok());
    assert_eq!(rep.unused, vec!["decoder.extra.weight".to_string()]);
    rep.check(false).unwrap();
    let err = rep.check(true).unwrap_err();
    assert!(err.to_string().contains("decoder.extra.weight"), "{err}");
    // and after a build
    build(&w, &model_reads(&keys));
    let after = w.report();
    assert_eq!(after.unused, vec!["decoder.extra.weight".to_string()]);
    assert!(after.check(false).is_ok() && after.check(true).is_err());
}

#[test]
fn norm3_and_downsample_1_are_aliases() {
    let (full, keys) = igev_map(4);
    let reads = model_reads(&keys);
    let twins: Vec<String> = full
        .keys()
        .filter(|k| k.contains(".norm3."))
        .cloned()
        .collect();
    assert_eq!(twins.len(), 16); // 4 float tensors x 4 blocks (+ 4 num_batches_tracked)
    assert_eq!(
        alias_of("cnet.layer2.0.norm3.running_var").as_deref(),
        Some("cnet.layer2.0.downsample.1.running_var")
    );
    assert_eq!(
        alias_of("cnet.layer2.0.downsample.1.bias").as_deref(),
        Some("cnet.layer2.0.norm3.bias")
    );
    assert_eq!(alias_of("cnet.layer2.0.downsample.0.weight"), None);

    // synth gives the twins different values; make them equal, as in a real checkpoint
    let mut equal = full.clone();
    for n in &twins {
        let d = alias_of(n).unwrap();
        equal.insert(n.clone(), equal[&d].clone());
    }

    // only norm3 present: downsample.1 reads resolve to it
    let mut only_norm3 = equal.clone();
    for n in &twins {
        only_norm3.remove(&alias_of(n).unwrap());
    }
    let w = with_policy(Weights::from_tensors(only_norm3));
    assert!(w.contains("cnet.layer2.0.downsample.1.weight"));
    assert_eq!(build(&w, &reads), 0);
    let rep = w.report();
    assert!(rep.is_ok() && rep.unused.is_empty(), "{rep}");
    assert!(w.missing_keys_for(&shapes(&keys)).is_ok());

    // only downsample.1 present: the full list (which names norm3 too) is still satisfied
    let mut only_ds = equal.clone();
    for n in &twins {
        only_ds.remove(n);
    }
    let w = with_policy(Weights::from_tensors(only_ds));
    let rep = w.missing_keys_for(&shapes(&keys));
    assert!(rep.is_ok(), "{rep}");

    // both present and equal: no warning, twins neither applied nor unused
    let w = with_policy(Weights::from_tensors(equal));
    assert_eq!(build(&w, &reads), 0);
    let rep = w.report();
    assert!(
        rep.alias_warnings.is_empty() && rep.unused.is_empty(),
        "{rep}"
    );
    assert!(!rep.applied.iter().any(|k| k.contains(".norm3.")));

    // both present and different: a warning in the report, still ok
    let w = with_policy(Weights::from_tensors(full));
    assert_eq!(build(&w, &reads), 0);
    let rep = w.report();
    assert!(rep.is_ok() && rep.unused.is_empty(), "{rep}");
    assert_eq!(rep.alias_warnings.len(), 16, "{rep}");
    assert!(rep
        .to_string()
        .contains("warning: `cnet.layer2.0.downsample.1."));
    let up_front = w.missing_keys_for(&shapes(&keys));
    assert_eq!(up_front.alias_warnings.len(), 16, "{up_front}");
}

#[test]
fn mixed_prefix_is_not_stripped() {
    let f = TempFile::new("mixed.safetensors");
    let t = vec![
        ("module.a.weight".to_string(), Tensor::zeros(&[2])),
        ("b.weight".to_string(), Tensor::zeros(&[2])),
    ];
    write_safetensors(f.path(), &t, &[]).unwrap();
    let w = Weights::from_file(f.path()).unwrap();
    assert!(!w.prefix_stripped());
    assert!(w.contains("module.a.weight") && w.contains("b.weight"));
    // the half-prefixed key shows up as a suggestion
    assert!(w.get("a.weight", &[2]).is_err());
    let rep = w.report();
    assert_eq!(rep.suggestion("a.weight"), Some("module.a.weight"));

    // all prefixed, num_batches_tracked included: all stripped
    let f2 = TempFile::new("allprefixed.safetensors");
    write_safetensors(
        f2.path(),
        &[("module.a.weight".to_string(), Tensor::zeros(&[2]))],
        &[("module.a.num_batches_tracked".to_string(), vec![])],
    )
    .unwrap();
    let w = Weights::from_file(f2.path()).unwrap();
    assert!(w.prefix_stripped());
    assert_eq!(
        w.keys().collect::<Vec<_>>(),
        vec!["a.num_batches_tracked", "a.weight"]
    );
}

#[test]
fn f16_bf16_f64_are_converted_to_f32() {
    let f = TempFile::new("halfs.safetensors");
    // binary16: 1, -2, 0.5, 65504 (max), 2^-24 (smallest subnormal), -0, -65504, 2^-14 (min
    // normal). Infinity converts too (checked below) but a file holding one is refused.
    let f16_bits: [u16; 8] = [
        0x3C00, 0xC000, 0x3800, 0x7BFF, 0x0001, 0x8000, 0xFBFF, 0x0400,
    ];
    let f16_vals = [
        1.0,
        -2.0,
        0.5,
        65504.0,
        2f32.powi(-24),
        -0.0,
        -65504.0,
        2f32.powi(-14),
    ];
    // bfloat16: 1, -3.5, 1/128 + ..., the top halves of f32 bit patterns
    let bf_src = [1.0f32, -3.5, 3.140625, 1.0e-20, -65536.0, 0.0];
    let bf_bits: Vec<u16> = bf_src.iter().map(|v| (v.to_bits() >> 16) as u16).collect();
    let f64_src = [0.1f64, -1.0e10, 1.5];
    let le16 = |v: &[u16]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    write_raw(
        f.path(),
        &[
            ("h".into(), Dtype::F16, vec![2, 4], le16(&f16_bits)),
            ("b".into(), Dtype::BF16, vec![6], le16(&bf_bits)),
            (
                "d".into(),
                Dtype::F64,
                vec![3],
                f64_src.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
        ],
    )
    .unwrap();
    let w = Weights::from_file(f.path()).unwrap();
    let h = w.get("h", &[2, 4]).unwrap();
    for (a, b) in h.data().iter().zip(f16_vals) {
        assert_eq!(a.to_bits(), b.to_bits(), "{a} vs {b}");
    }
    let b = w.get("b", &[6]).unwrap();
    for (a, s) in b.data().iter().zip(bf_src) {
        assert_eq!(a.to_bits(), s.to_bits() & 0xFFFF_0000);
    }
    assert_eq!(b.data()[..3], [1.0, -3.5, 3.140625]);
    let d = w.get("d", &[3]).unwrap();
    assert_eq!(d.data(), &[0.1f32, -1.0e10, 1.5]);
    // every f16 bit pattern with exponent < 31 converts exactly (checked against the
    // formula (-1)^s * 2^(e-15) * (1 + m/1024), or the subnormal form)
    for bits in 0u16..0x7C00 {
        let e = i32::from(bits >> 10);
        let m = f64::from(bits & 0x3FF);
        let want = if e == 0 {
            m * 2f64.powi(-24)
        } else {
            (1.0 + m / 1024.0) * 2f64.powi(e - 15)
        };
        assert_eq!(
            f64::from(great_weights::f16_to_f32(bits)),
            want,
            "{bits:#x}"
        );
        assert_eq!(
            f64::from(great_weights::f16_to_f32(bits | 0x8000)),
            -want,
            "{bits:#x}"
        );
    }
    assert!(great_weights::f16_to_f32(0x7E00).is_nan());
    assert_eq!(great_weights::f16_to_f32(0x7C00), f32::INFINITY);
    assert_eq!(great_weights::f16_to_f32(0xFC00), f32::NEG_INFINITY);
}

#[test]
fn file_errors_name_the_file_and_the_key() {
    // missing file
    let nowhere = std::env::temp_dir().join("great-weights-no-such-file.safetensors");
    let err = Weights::from_file(&nowhere).unwrap_err();
    assert!(matches!(err, WeightError::NotFound { .. }), "{err:?}");
    assert!(
        err.to_string().contains("great-weights-no-such-file"),
        "{err}"
    );

    // truncated copy of a valid file, at several lengths
    let good = TempFile::new("good.safetensors");
    write_safetensors(
        good.path(),
        &[("a.weight".to_string(), Tensor::zeros(&[16, 16]))],
        &[],
    )
    .unwrap();
    let bytes = std::fs::read(good.path()).unwrap();
    let cut = TempFile::new("truncated.safetensors");
    for len in [0, 5, 8, 20, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(cut.path(), &bytes[..len]).unwrap();
        let err = Weights::from_file(cut.path()).unwrap_err();
        assert!(
            matches!(err, WeightError::Corrupt { .. }),
            "len {len}: {err:?}"
        );
        let msg = err.to_string();
        assert!(msg.contains("truncated.safetensors"), "{msg}");
        assert!(msg.contains(&format!("({len} bytes)")), "{msg}");
    }

    // random bytes (fixed xorshift seed)
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    let junk: Vec<u8> = (0..4096)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    let err = Weights::from_bytes(&junk, "junk.bin").unwrap_err();
    assert!(matches!(err, WeightError::Corrupt { .. }), "{err:?}");
    assert!(err.to_string().contains("junk.bin"));
    // a plausible header length over garbage JSON
    let mut fake = 16u64.to_le_bytes().to_vec();
    fake.extend_from_slice(b"{not json at all");
    assert!(matches!(
        Weights::from_bytes(&fake, "fake").unwrap_err(),
        WeightError::Corrupt { .. }
    ));

    // a zip is read as a .pth checkpoint (tests/pth.rs): a broken one says so
    let mut zip = b"PK\x03\x04".to_vec();
    zip.extend_from_slice(&[0; 60]);
    let err = Weights::from_bytes(&zip, "model.pth").unwrap_err();
    assert!(matches!(err, WeightError::Pth { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains("model.pth") && msg.contains("not a readable zip archive"),
        "{msg}"
    );

    // unsupported dtype names the key; I64 is accepted only for num_batches_tracked
    let f = TempFile::new("dtypes.safetensors");
    write_raw(
        f.path(),
        &[("a.index".into(), Dtype::I64, vec![2], vec![0; 16])],
    )
    .unwrap();
    let err = Weights::from_file(f.path()).unwrap_err();
    match &err {
        WeightError::UnsupportedDtype {
            source_name,
            key,
            dtype,
        } => {
            assert!(source_name.contains("dtypes.safetensors"));
            assert_eq!(key, "a.index");
            assert_eq!(dtype, "I64");
        }
        other => panic!("expected UnsupportedDtype, got {other:?}"),
    }
    write_raw(
        f.path(),
        &[("a.mask".into(), Dtype::U8, vec![3], vec![1; 3])],
    )
    .unwrap();
    assert!(matches!(
        Weights::from_file(f.path()).unwrap_err(),
        WeightError::UnsupportedDtype { .. }
    ));
}

#[test]
fn write_is_atomic_and_rejects_duplicates() {
    let f = TempFile::new("dup.safetensors");
    let t = vec![
        ("a".to_string(), Tensor::zeros(&[1])),
        ("a".to_string(), Tensor::zeros(&[1])),
    ];
    assert!(write_safetensors(f.path(), &t, &[]).is_err());
    assert!(!f.path().exists());
    // a directory that does not exist: error naming the path, nothing left behind
    let bad = std::env::temp_dir().join("great-weights-no-dir/x.safetensors");
    let err = write_safetensors(&bad, &t[..1], &[]).unwrap_err();
    assert!(err.to_string().contains("great-weights-no-dir"), "{err}");
}

/// Folding checked against conv-then-BatchNorm on a 1x1 convolution, computed in f64.
#[test]
fn fold_batchnorm_matches_conv_then_bn() {
    let (o, c) = (3usize, 2usize);
    let w = Tensor::new(&[o, c, 1, 1], vec![0.5, -1.0, 2.0, 0.25, -0.75, 1.5]).unwrap();
    let b = [0.1f32, -0.2, 0.3];
    let (g, beta, mean, var) = (
        [1.2f32, 0.8, -0.5],
        [0.0f32, 0.1, -0.3],
        [0.2f32, -0.1, 0.05],
        [0.9f32, 1.1, 0.3],
    );
    let eps = 1e-5f32;
    let (wf, bf) = fold_batchnorm(&w, Some(&b), &g, &beta, &mean, &var, eps).unwrap();
    let x = [0.7f64, -1.3];
    for oc in 0..o {
        let conv: f64 = (0..c)
            .map(|ic| f64::from(w.data()[oc * c + ic]) * x[ic])
            .sum::<f64>()
            + f64::from(b[oc]);
        let want = (conv - f64::from(mean[oc])) / (f64::from(var[oc]) + 1e-5).sqrt()
            * f64::from(g[oc])
            + f64::from(beta[oc]);
        let got: f64 = (0..c)
            .map(|ic| f64::from(wf.data()[oc * c + ic]) * x[ic])
            .sum::<f64>()
            + f64::from(bf[oc]);
        assert!((got - want).abs() < 1e-6, "channel {oc}: {got} vs {want}");
    }
    // no conv bias: b' = beta - mean * s
    let (_, bf0) = fold_batchnorm(&w, None, &g, &beta, &mean, &var, eps).unwrap();
    let s0 = f64::from(g[0]) / (f64::from(var[0]) + 1e-5).sqrt();
    assert!((f64::from(bf0[0]) - (f64::from(beta[0]) - f64::from(mean[0]) * s0)).abs() < 1e-7);

    // transposed: weight [C_in=2, O=3, 2, 2], output channel on axis 1
    let wt = Tensor::from_fn(&[2, o, 2, 2], |i| 1.0 + i as f32);
    let (wtf, _) = fold_batchnorm_transposed(&wt, None, &g, &beta, &mean, &var, eps).unwrap();
    for i in 0..wt.len() {
        let oc = (i / 4) % o;
        let s = f64::from(g[oc]) / (f64::from(var[oc]) + 1e-5).sqrt();
        assert_eq!(wtf.data()[i], (f64::from(wt.data()[i]) * s) as f32, "{i}");
    }

    // wrong lengths are typed errors
    assert!(matches!(
        fold_batchnorm(&w, None, &g[..2], &beta, &mean, &var, eps),
        Err(WeightError::FoldShape {
            what: "gamma",
            expected: 3,
            found: 2
        })
    ));
    assert!(fold_batchnorm(&w, Some(&b[..1]), &g, &beta, &mean, &var, eps).is_err());
    let scalar = Tensor::scalar(1.0);
    assert!(matches!(
        fold_batchnorm_transposed(&scalar, None, &g, &beta, &mean, &var, eps),
        Err(WeightError::FoldRank { .. })
    ));
}

#[test]
fn batchnorm_params_via_path() {
    let keys: Vec<(String, Vec<usize>)> = ["weight", "bias", "running_mean", "running_var"]
        .iter()
        .map(|n| (format!("net.0.bn.{n}"), vec![4]))
        .chain([("net.0.conv.weight".to_string(), vec![4, 2, 3, 3])])
        .collect();
    let w = Weights::synth(&keys, 5);
    let p = w.pp("net").pp(0);
    assert_eq!(p.prefix(), "net.0");
    let bn = p.pp("bn").batchnorm(4).unwrap();
    assert_eq!(
        bn.running_var,
        synth_tensor("net.0.bn.running_var", &[4], 5)
    );
    let conv = p.pp("conv").get("weight", &[4, 2, 3, 3]).unwrap();
    let (wf, bf) = bn.fold_into(&conv, None, 1e-5).unwrap();
    assert_eq!(wf.shape(), &[4, 2, 3, 3]);
    assert_eq!(bf.len(), 4);
    assert!(p.pp("bn").batchnorm(5).is_err());
    assert_eq!(p.get_opt("nothing", &[1]).unwrap(), None);
    assert!(p.contains("conv.weight"));
    let rep = w.report();
    assert_eq!(rep.applied.len(), 5);
    assert_eq!(rep.mismatched.len(), 1); // the batchnorm(5) attempt
}

/// NaN and +-inf are refused by key, in every float dtype (an f16 inf is an inf too).
#[test]
fn non_finite_values_are_refused_by_key() {
    let f = TempFile::new("nonfinite.safetensors");
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let cases: Vec<(Dtype, Vec<u8>, usize, &str)> = vec![
        (Dtype::F32, f32s(&[1.0, f32::NAN, 2.0, f32::NAN]), 1, "NaN"),
        (
            Dtype::F32,
            f32s(&[f32::NEG_INFINITY, 0.0, 0.0, 0.0]),
            0,
            "-inf",
        ),
        (
            Dtype::F16,
            [0x3c00u16, 0x3c00, 0x7c00, 0]
                .iter()
                .flat_map(|h| h.to_le_bytes())
                .collect(),
            2,
            "inf",
        ),
        (
            Dtype::BF16,
            [0u16, 0, 0, 0x7fc0]
                .iter()
                .flat_map(|h| h.to_le_bytes())
                .collect(),
            3,
            "NaN",
        ),
        (
            Dtype::F64,
            [1.0f64, f64::INFINITY, 0.0, 0.0]
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect(),
            1,
            "inf",
        ),
    ];
    for (dtype, bytes, index, word) in cases {
        write_raw(
            f.path(),
            &[
                ("ok.weight".into(), Dtype::F32, vec![2], f32s(&[1.0, 2.0])),
                ("net.conv1.weight".into(), dtype, vec![2, 2], bytes),
            ],
        )
        .unwrap();
        let err = Weights::from_file(f.path()).unwrap_err();
        match &err {
            WeightError::NonFinite { key, index: i, .. } => {
                assert_eq!(key, "net.conv1.weight");
                assert_eq!(*i, index, "{dtype:?}");
            }
            other => panic!("{dtype:?}: expected NonFinite, got {other:?}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains("nonfinite.safetensors") && msg.contains(word),
            "{msg}"
        );
    }
}

/// Every way a header can be wrong is said in words, never as a safetensors variant name.
#[test]
fn header_errors_are_described_in_words() {
    let file = |h: &[u8], data: usize| {
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h);
        b.extend(std::iter::repeat_n(0u8, data));
        b
    };
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (file(b"{\"a\": [1, 2", 0), "invalid JSON"),
        (file(b"[1, 2]", 0), "not an object"),
        (file(br#"{"a": 5}"#, 0), "entry `a` is not an object"),
        (
            file(br#"{"a":{"shape":[1],"data_offsets":[0,4]}}"#, 4),
            "has no `dtype`",
        ),
        (
            file(br#"{"a":{"dtype":"F32","data_offsets":[0,4]}}"#, 4),
            "has no `shape`",
        ),
        (
            file(br#"{"a":{"dtype":"F32","shape":[1]}}"#, 4),
            "has no `data_offsets`",
        ),
        (
            file(
                br#"{"a":{"dtype":"Q4","shape":[1],"data_offsets":[0,4]}}"#,
                4,
            ),
            "unknown dtype \"Q4\"",
        ),
        (
            file(
                br#"{"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}}"#,
                4,
            ),
            "`shape` is not a list",
        ),
        (
            file(
                br#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0]}}"#,
                4,
            ),
            "`data_offsets` is not a pair",
        ),
        (file(br#"{"__metadata__":{"x":1}}"#, 0), "`__metadata__`"),
        (file(&[0xff, 0xfe], 0), "UTF-8"),
        (
            file(
                br#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#,
                4,
            ),
            "does not match its dtype and shape",
        ),
        (
            file(
                br#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
                8,
            ),
            "truncated or has bytes appended",
        ),
        (
            file(
                br#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
                8,
            ),
            "`a`",
        ),
    ];
    for (bytes, words) in cases {
        let msg = Weights::from_bytes(&bytes, "case.safetensors")
            .unwrap_err()
            .to_string();
        assert!(msg.contains(words), "expected {words:?} in: {msg}");
        for raw in [
            "InvalidHeader",
            "TensorInvalidInfo",
            "Deserialization",
            "InvalidOffset",
            "MetadataIncompleteBuffer",
        ] {
            assert!(!msg.contains(raw), "raw name {raw} in: {msg}");
        }
    }
}

/// Without a policy the crate knows no aliases and no optional keys: a `norm3` key does not
/// stand in for `downsample.1`, and a training-only key is plainly unused.
#[test]
fn exact_policy_has_no_aliases_or_optional_keys() {
    let mut map = HashMap::new();
    map.insert("net.layer2.0.norm3.weight".to_string(), Tensor::zeros(&[4]));
    map.insert("spx.0.weight".to_string(), Tensor::zeros(&[2]));
    let exact = Weights::from_tensors(map.clone());
    assert!(!exact.contains("net.layer2.0.downsample.1.weight"));
    assert!(exact.get("net.layer2.0.downsample.1.weight", &[4]).is_err());
    let rep = exact.report();
    assert_eq!(rep.missing.len(), 1);
    assert_eq!(rep.unused.len(), 2, "{rep}");
    assert!(rep.optional_unused.is_empty());

    let with = with_policy(Weights::from_tensors(map));
    assert!(with.get("net.layer2.0.downsample.1.weight", &[4]).is_ok());
    let rep = with.report();
    assert!(rep.is_ok() && rep.unused.is_empty(), "{rep}");
    assert_eq!(rep.optional_unused, vec!["spx.0.weight".to_string()]);
}
