//! synth-v1 in Rust gives the same bits as the Python twin (tools/synth_v1.py), on the
//! vectors tools/gen_synth_vectors.py wrote.

use std::path::PathBuf;

use great_weights::synth::{fnv1a64, offset_amp, parse_key_list, synth_tensor};
use great_weights::{WeightFile, Weights};

fn testdata(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../testdata")
        .join(rel)
}

#[test]
fn fnv1a64_known_constants() {
    assert_eq!(fnv1a64(""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a64("a"), 0xaf63_dc4c_8601_ec8c);
    assert_eq!(fnv1a64("foobar"), 0x8594_4171_f739_67e8);
}

#[test]
fn rust_synth_matches_python_bit_for_bit() {
    let file = WeightFile::open(&testdata("synth/synth_v1_vectors.safetensors")).unwrap();
    let mut seeds = std::collections::BTreeSet::new();
    let mut compared = 0usize;
    for (name, t) in &file.tensors {
        let (seed, key) = name
            .strip_prefix('s')
            .and_then(|r| r.split_once('/'))
            .unwrap_or_else(|| panic!("unexpected vector name {name}"));
        let seed: u64 = seed.parse().unwrap();
        seeds.insert(seed);
        let ours = synth_tensor(key, t.shape(), seed);
        assert_eq!(ours.len(), t.len(), "{name}");
        for (i, (a, b)) in ours.iter().zip(t.data()).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "{name}[{i}]: rust {a} python {b}");
        }
        compared += t.len();
    }
    assert_eq!(seeds, [0, 7, (1u64 << 63) + 5].into_iter().collect());
    assert!(file.tensors.len() >= 30, "{} tensors", file.tensors.len());
    assert!(compared > 40_000, "{compared} values");
    // num_batches_tracked is int64 zeros in the file: a known key, no values.
    assert_eq!(file.int_keys.len(), 3);
    assert!(file
        .int_keys
        .iter()
        .all(|k| k.ends_with("num_batches_tracked")));
}

#[test]
fn offset_amp_follows_rule_order() {
    assert_eq!(offset_amp("a.running_var", &[4]), (1.0, 0.5));
    assert_eq!(offset_amp("a.running_mean", &[4]), (0.0, 0.1));
    assert_eq!(
        offset_amp("a.weight", &[8, 4, 3, 3]).1,
        (3.0f64 / 36.0).sqrt()
    );
    assert_eq!(offset_amp("a.weight", &[4]), (1.0, 0.2));
    assert_eq!(offset_amp("a.bias", &[4]), (0.0, 0.1));
    // values stay inside offset +- amp
    let v = synth_tensor("x.running_var", &[1000], 3);
    assert!(v.iter().all(|&x| (0.5..1.5).contains(&x)));
}

#[test]
fn parse_key_list_reads_the_official_lists() {
    for (file, n) in [
        ("great_igev.txt", 1263),
        ("great_raft.txt", 443),
        ("great_selective.txt", 1278),
    ] {
        let text = std::fs::read_to_string(testdata("keys").join(file)).unwrap();
        let keys = parse_key_list(&text).unwrap();
        assert_eq!(keys.len(), n, "{file}");
        assert_eq!(keys[0].0, "cnet.norm1.weight");
        assert_eq!(keys[0].1, vec![64]);
        assert_eq!(keys[4].1, Vec::<usize>::new());
        assert_eq!(keys[4].2, "int64");
    }
    let err = parse_key_list("a.weight\t[3, x]\tfloat32\n").unwrap_err();
    assert!(err.to_string().contains("line 1"), "{err}");
    assert!(parse_key_list("a.weight [3]\n").is_err());
    assert!(parse_key_list("a.weight\t3\tfloat32\n").is_err());
}

#[test]
fn weights_synth_equals_synth_tensor() {
    let keys = vec![
        ("a.conv.weight".to_string(), vec![4, 2, 3, 3]),
        ("a.bn.num_batches_tracked".to_string(), vec![]),
    ];
    let w = Weights::synth(&keys, 11);
    let t = w.get("a.conv.weight", &[4, 2, 3, 3]).unwrap();
    assert_eq!(t.data(), synth_tensor("a.conv.weight", &[4, 2, 3, 3], 11));
    assert!(w.contains("a.bn.num_batches_tracked"));
    assert!(w.get("a.bn.num_batches_tracked", &[]).is_err());
}
