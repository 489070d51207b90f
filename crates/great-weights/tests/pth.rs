//! The `.pth` reader against the fixtures of testdata/pth (written by torch with
//! tools/gen_pth_fixtures.py; expected tensors in expected.safetensors, from torch's own
//! `torch.load(weights_only=True)`), and against hand-written pickles that must be refused.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use great_weights::{
    convert_pth_to_safetensors, pth_archive_bytes, read_pth, PthError, StorageDtype, WeightError,
    WeightFile, Weights,
};
use safetensors::SafeTensors;

fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../testdata/pth")
        .join(name)
}

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(fixture_path(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// `<fixture>/<key>` -> (dtype, shape, bytes), from torch.
fn expected() -> BTreeMap<String, (String, Vec<usize>, Vec<u8>)> {
    let bytes = fixture("expected.safetensors");
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.iter()
        .map(|(k, v)| {
            (
                k.to_string(),
                (
                    format!("{:?}", v.dtype()),
                    v.shape().to_vec(),
                    v.data().to_vec(),
                ),
            )
        })
        .collect()
}

const VALID: &[&str] = &[
    "dtypes",
    "protocol4",
    "views",
    "shared_dataparallel",
    "wrap_state_dict",
    "wrap_model",
    "wrap_model_state_dict",
    "wrap_net",
    "wrap_module",
    "wrap_nested",
    "mixed_entries",
    "big_endian",
];

fn pth_err(name: &str) -> PthError {
    match read_pth(&fixture(&format!("{name}.pth"))) {
        Ok(c) => panic!(
            "{name}: read {} tensors, expected a refusal",
            c.tensors.len()
        ),
        Err(e) => e,
    }
}

#[test]
fn every_valid_fixture_matches_torch_bit_for_bit() {
    let want = expected();
    let mut seen = BTreeSet::new();
    for stem in VALID {
        let ckpt =
            read_pth(&fixture(&format!("{stem}.pth"))).unwrap_or_else(|e| panic!("{stem}: {e}"));
        let keys: BTreeSet<String> = want
            .keys()
            .filter_map(|k| k.strip_prefix(&format!("{stem}/")).map(str::to_string))
            .collect();
        let got: BTreeSet<String> = ckpt.tensors.iter().map(|t| t.key.clone()).collect();
        assert_eq!(got, keys, "{stem}: keys");
        for t in &ckpt.tensors {
            let name = format!("{stem}/{}", t.key);
            let (dtype, shape, bytes) = &want[&name];
            assert_eq!(&format!("{:?}", t.dtype.safetensors()), dtype, "{name}");
            assert_eq!(&t.shape, shape, "{name}");
            assert_eq!(&t.data, bytes, "{name}: values differ from torch's");
            seen.insert(name);
        }
    }
    let unchecked: Vec<&String> = want.keys().filter(|k| !seen.contains(*k)).collect();
    assert!(
        unchecked.is_empty(),
        "expected tensors no test read: {unchecked:?}"
    );
}

#[test]
fn dtypes_convert_like_safetensors() {
    let f = WeightFile::from_bytes(&fixture("dtypes.pth"), "dtypes.pth").unwrap();
    let get = |k: &str| {
        f.tensors
            .iter()
            .find(|(n, _)| n == k)
            .unwrap_or_else(|| panic!("{k}"))
            .1
            .clone()
    };
    assert_eq!(get("layer.f16").data()[4], 5.9604645e-8); // f16 subnormal, exact
    assert_eq!(get("layer.f16").data()[3], -65504.0);
    assert_eq!(get("layer.bf16").shape(), &[3, 2]);
    assert_eq!(get("layer.f64").data()[0], 0.1f64 as f32);
    assert!(get("layer.f32").data()[1].is_sign_negative());
    assert_eq!(get("scalar").shape(), &[] as &[usize]);
    assert_eq!(get("scalar").data(), &[2.5]);
    assert_eq!(get("empty").shape(), &[0, 3]);
    // integer buffers: known keys only, like a safetensors file's
    assert!(f.int_keys.contains("bn.num_batches_tracked"));
    assert!(f.int_keys.contains("bn.int32_count.num_batches_tracked"));
    assert_eq!(f.tensors.len(), 6);
    // protocol 4 (FRAME, MEMOIZE, SHORT_BINUNICODE) gives the same file
    let p4 = WeightFile::from_bytes(&fixture("protocol4.pth"), "protocol4.pth").unwrap();
    assert_eq!(p4.tensors, f.tensors);
    assert_eq!(p4.int_keys, f.int_keys);
}

#[test]
fn dataparallel_checkpoint_loads_through_the_same_importer() {
    let path = fixture_path("shared_dataparallel.pth");
    let w = Weights::from_file(&path).unwrap();
    assert!(w.prefix_stripped(), "module. prefix must be stripped");
    assert!(w.source().ends_with("shared_dataparallel.pth"));
    assert!(w.notes().is_empty(), "{:?}", w.notes());
    assert!(w.keys().all(|k| !k.starts_with("module.")));
    assert!(w.contains("layer1.0.norm1.num_batches_tracked"));
    // norm3 and downsample.1 share one storage in the file: two equal tensors here
    let n3 = w.get("layer1.0.norm3.running_var", &[3]).unwrap();
    let ds = w.get("layer1.0.downsample.1.running_var", &[3]).unwrap();
    assert_eq!(n3, ds);
    // the values are torch's (compared through expected.safetensors)
    let want = expected();
    let (_, shape, bytes) = &want["shared_dataparallel/module.head.weight"];
    let t = w.get("head.weight", shape).unwrap();
    let vals: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(t.data(), vals.as_slice());
}

#[test]
fn wrappers_are_unpacked_and_reported() {
    for (stem, container) in [
        ("wrap_state_dict", "checkpoint['state_dict']"),
        ("wrap_model", "checkpoint['model']"),
        ("wrap_model_state_dict", "checkpoint['model_state_dict']"),
        ("wrap_net", "checkpoint['net']"),
        ("wrap_module", "checkpoint['module']"),
        ("wrap_nested", "checkpoint['model']['state_dict']"),
    ] {
        let c = read_pth(&fixture(&format!("{stem}.pth"))).unwrap();
        assert_eq!(c.container, container, "{stem}");
        assert_eq!(c.tensors.len(), 2, "{stem}");
        assert!(c.skipped.is_empty(), "{stem}: {:?}", c.skipped);
        let w = Weights::from_file(&fixture_path(&format!("{stem}.pth"))).unwrap();
        assert!(w.prefix_stripped());
        assert!(w.notes()[0].contains(container), "{:?}", w.notes());
    }
    let c = read_pth(&fixture("mixed_entries.pth")).unwrap();
    assert_eq!(c.container, "checkpoint");
    assert_eq!(c.skipped, ["epoch"]);
    let w = Weights::from_file(&fixture_path("mixed_entries.pth")).unwrap();
    assert!(
        w.notes().iter().any(|n| n.contains("skipped: epoch")),
        "{:?}",
        w.notes()
    );
}

#[test]
fn hostile_and_broken_files_are_refused_by_name() {
    type Case = (&'static str, fn(&PthError) -> bool, &'static [&'static str]);
    let cases: &[Case] = &[
        (
            "os_system",
            |e| matches!(e, PthError::RefusedGlobal { name, .. } if name == "posix.system"),
            &["`posix.system`", "refused", "runs no code"],
        ),
        (
            "whole_module",
            |e| matches!(e, PthError::RefusedGlobal { name, .. } if name == "torch.nn.modules.linear.Linear"),
            &["torch.nn.modules.linear.Linear", "state_dict()"],
        ),
        (
            "numpy_scalar",
            |e| matches!(e, PthError::RefusedGlobal { name, .. } if name.starts_with("numpy")),
            &["multiarray.scalar", "--trust"],
        ),
        (
            "legacy",
            |e| matches!(e, PthError::Legacy),
            &["legacy", "torch >= 1.6"],
        ),
        (
            "truncated",
            |e| matches!(e, PthError::Zip { .. }),
            &["not a readable zip archive"],
        ),
        (
            "missing_storage",
            |e| matches!(e, PthError::MissingStorage { key, entry } if key == "a.bias" && entry == "missing_storage/data/1"),
            &["`a.bias`", "missing_storage/data/1", "not in the archive"],
        ),
        (
            "short_storage",
            |e| {
                matches!(
                    e,
                    PthError::StorageSize {
                        found: 20,
                        numel: 6,
                        ..
                    }
                )
            },
            &[
                "short_storage/data/0",
                "20 bytes",
                "6 float32 values (24 bytes)",
            ],
        ),
        (
            "huge_numel",
            |e| matches!(e, PthError::StorageSize { found: 24, .. }),
            &["1152921504606846976 float32 values"],
        ),
        (
            "expanded",
            |e| matches!(e, PthError::View { .. }),
            &["`w`", "more than its storage's 1"],
        ),
        (
            "view_out_of_bounds",
            |e| matches!(e, PthError::View { .. }),
            &[
                "`w`",
                "stride [3, 1]",
                "storage offset 2",
                "reaches element 7",
            ],
        ),
        (
            "storage_conflict",
            |e| matches!(e, PthError::StorageConflict { .. }),
            &["6 float32 values", "12 float16 values"],
        ),
        (
            "deflated",
            |e| matches!(e, PthError::Entry { .. }),
            &["compressed (deflate)", "torch.save"],
        ),
    ];
    for (stem, pred, words) in cases {
        let e = pth_err(stem);
        assert!(pred(&e), "{stem}: wrong error {e:?}");
        let msg = e.to_string();
        for w in *words {
            assert!(msg.contains(w), "{stem}: {msg:?} lacks {w:?}");
        }
        // Through the loader the message also names the file.
        let path = fixture_path(&format!("{stem}.pth"));
        let err = Weights::from_file(&path).unwrap_err();
        assert!(matches!(err, WeightError::Pth { .. }), "{stem}: {err:?}");
        assert!(err.to_string().contains(&format!("{stem}.pth")), "{err}");
    }
    assert!(
        !std::path::Path::new("/tmp/great_pth_pwned").exists(),
        "the os.system payload ran"
    );
}

#[test]
fn every_truncation_and_bit_flip_is_an_error_not_a_panic() {
    let whole = fixture("shared_dataparallel.pth");
    for len in 0..whole.len() {
        let r = WeightFile::from_bytes(&whole[..len], "cut.pth");
        assert!(r.is_err(), "a {len}-byte prefix read as a checkpoint");
    }
    // A flipped bit anywhere: an error or (rarely, e.g. in an unused field) a success,
    // never a panic; a flip in a storage must fail the CRC check.
    // The local header of the first storage: 30 bytes, then its name and extra field.
    let name_at = find(&whole, b"shared_dataparallel/data/0").unwrap();
    let header = name_at - 30;
    let u16_at = |i: usize| u16::from_le_bytes([whole[i], whole[i + 1]]) as usize;
    let data_start = header + 30 + u16_at(header + 26) + u16_at(header + 28);
    let mut errors = 0;
    for i in (0..whole.len()).step_by(7) {
        let mut b = whole.clone();
        b[i] ^= 0x10;
        if WeightFile::from_bytes(&b, "flip.pth").is_err() {
            errors += 1;
        }
    }
    assert!(errors > whole.len() / 14, "{errors}");
    let mut b = whole.clone();
    b[data_start + 3] ^= 1;
    let e = read_pth(&b).unwrap_err();
    assert!(e.to_string().contains("checksum"), "{e}");
}

#[test]
fn an_inflated_zip_directory_count_is_refused_before_the_zip_reader_sizes_a_table() {
    let whole = fixture("shared_dataparallel.pth");
    let eocd = whole.len() - 22;
    let cases: [(&[usize], u16, &str); 5] = [
        (&[8, 10], 0xfffe, "inconsistent"),
        (&[8, 10], 40, "inconsistent"),
        (&[8], 21, "entries 21/22"),
        (&[8, 10], 0xffff, "zip64"),
        (&[4], 1, "one-disk"),
    ];
    for (fields, value, words) in cases {
        let mut b = whole.clone();
        for &f in fields {
            b[eocd + f..eocd + f + 2].copy_from_slice(&value.to_le_bytes());
        }
        let e = read_pth(&b).unwrap_err();
        assert!(
            matches!(&e, PthError::Zip { detail } if detail.contains(words)),
            "{fields:?} = {value}: {e:?}"
        );
    }
    // a directory entry that the zip reader would fail on (it would then search the file
    // for another end record): caught here first
    let cd = u32::from_le_bytes(whole[eocd + 16..eocd + 20].try_into().unwrap()) as usize;
    let mut b = whole.clone();
    b[cd + 30] = 4; // extra field length of entry 0
    let e = read_pth(&b).unwrap_err();
    assert!(e.to_string().contains("extra fields"), "{e}");
    // a comment or appended bytes move the record away from the end
    let mut b = whole.clone();
    b.extend_from_slice(b"junk");
    assert!(matches!(read_pth(&b).unwrap_err(), PthError::Zip { .. }));
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

// ---------------------------------------------------------------------------------------
// hand-written pickles

/// A pickle body (after PROTO 2) in a torch-layout archive with one 6-float storage "0".
fn archive(body: &[u8]) -> Vec<u8> {
    let mut p = vec![0x80, 2];
    p.extend_from_slice(body);
    let six: Vec<u8> = (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect();
    pth_archive_bytes("t", &p, &[("0", &six)])
}

fn unicode(s: &str) -> Vec<u8> {
    let mut v = vec![b'X'];
    v.extend_from_slice(&(s.len() as u32).to_le_bytes());
    v.extend_from_slice(s.as_bytes());
    v
}

/// `{key: _rebuild_tensor_v2(('storage', FloatStorage, '0', 'cpu', 6), off, size, stride, False, OrderedDict())}`
fn tensor_dict(key: &str, offset: u8, size: &[u8], stride: &[u8]) -> Vec<u8> {
    let mut b = b"}(".to_vec();
    b.extend(unicode(key));
    b.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    b.extend_from_slice(b"(");
    b.extend(unicode("storage"));
    b.extend_from_slice(b"ctorch\nFloatStorage\n");
    b.extend(unicode("0"));
    b.extend(unicode("cpu"));
    b.extend_from_slice(b"K\x06tQ");
    b.extend_from_slice(&[b'K', offset]);
    b.push(b'(');
    for &d in size {
        b.extend_from_slice(&[b'K', d]);
    }
    b.push(b't');
    b.push(b'(');
    for &s in stride {
        b.extend_from_slice(&[b'K', s]);
    }
    b.push(b't');
    b.push(0x89);
    b.extend_from_slice(b"ccollections\nOrderedDict\n)R");
    b.extend_from_slice(b"tRu.");
    b
}

#[test]
fn hand_written_state_dict_reads() {
    let c = read_pth(&archive(&tensor_dict("w", 1, &[2, 2], &[1, 2]))).unwrap();
    let t = &c.tensors[0];
    assert_eq!(
        (t.key.as_str(), t.dtype, t.shape.as_slice()),
        ("w", StorageDtype::F32, &[2usize, 2][..])
    );
    let vals: Vec<f32> = t
        .data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    // storage 0..6, offset 1, stride (1, 2): [[1, 3], [2, 4]]
    assert_eq!(vals, [1.0, 3.0, 2.0, 4.0]);
}

#[test]
fn opcodes_and_globals_outside_the_subset_are_refused() {
    let refused_global = |body: &[u8], name: &str| {
        let e = read_pth(&archive(body)).unwrap_err();
        assert!(
            matches!(&e, PthError::RefusedGlobal { name: n, .. } if n == name),
            "{name}: {e:?}"
        );
    };
    refused_global(b"cbuiltins\neval\n(X\x01\x00\x00\x001tR.", "builtins.eval");
    refused_global(b"cos\nsystem\n.", "os.system");
    refused_global(b"ctorch\nload\n.", "torch.load");
    refused_global(
        b"ctorch._utils\n_rebuild_from_type_v2\n.",
        "torch._utils._rebuild_from_type_v2",
    );
    // STACK_GLOBAL (protocol 4) is checked the same way
    let mut sg = unicode("subprocess");
    sg.extend(unicode("Popen"));
    sg.extend_from_slice(&[0x93, b'.']);
    refused_global(&sg, "subprocess.Popen");

    let refused_op = |body: &[u8], what: &str| {
        let e = read_pth(&archive(body)).unwrap_err();
        assert!(
            matches!(&e, PthError::RefusedOpcode { opcode, .. } if opcode.starts_with(what)),
            "{what}: {e:?}"
        );
        assert!(e.to_string().contains("no code is run"), "{e}");
    };
    refused_op(b"(ios\nsystem\nX\x01\x00\x00\x00x.", "INST");
    refused_op(b"(o.", "OBJ");
    refused_op(b")\x81.", "NEWOBJ");
    refused_op(b"\x82\x01.", "EXT1");
    refused_op(b"I1\n.", "INT");
    refused_op(b"Pid\n.", "PERSID");
    refused_op(b"\x97.", "NEXT_BUFFER");

    // REDUCE of an allowed name in an unexpected way
    let e = read_pth(&archive(b"ccollections\nOrderedDict\n(K\x01tR.")).unwrap_err();
    assert!(
        e.to_string().contains("OrderedDict(...) with arguments"),
        "{e}"
    );
    // BUILD on a tensor (a subclass with Python state)
    let mut b = tensor_dict("w", 0, &[6], &[1]);
    let at = b.len() - 2; // before "u.", after the tensor
    b.splice(at..at, b"}b".iter().copied());
    let e = read_pth(&archive(&b)).unwrap_err();
    assert!(
        e.to_string().contains("BUILD sets the state of a tensor"),
        "{e}"
    );
    // a persistent id that is not a storage
    let e = read_pth(&archive(b"X\x01\x00\x00\x00aQ.")).unwrap_err();
    assert!(e.to_string().contains("persistent id"), "{e}");
}

#[test]
fn malformed_pickles_are_errors_with_offsets() {
    let bad = |body: &[u8], words: &str| {
        let e = read_pth(&archive(body)).unwrap_err();
        assert!(matches!(e, PthError::Pickle { .. }), "{words}: {e:?}");
        assert!(e.to_string().contains(words), "{e}");
    };
    bad(b"", "ends without STOP");
    bad(b"}", "ends without STOP");
    bad(b".", "empty stack");
    bad(b"u.", "MARK");
    bad(b"h\x05.", "memo entry 5 is read before");
    bad(b"j\xff\xff\xff\xff.", "memo entry 4294967295");
    // length fields far beyond the data: refused before any allocation
    bad(b"X\xff\xff\xff\xff", "needs 4294967295 more bytes");
    bad(b"\x8d\x00\x00\x00\x00\x00\x00\x00\x10", "more bytes");
    bad(b"\x8e\xff\xff\xff\xff\xff\xff\xff\xff", "more bytes");
    bad(b"\x8b\xff\xff\xff\x7f", "more bytes");
    bad(b"cnot terminated", "newline");
    bad(b"\xfe", "unknown opcode 0xfe");
    // a memo index of 2^32-1 costs one map entry, not a 2^32 table
    let e = read_pth(&archive(b"}r\xff\xff\xff\xff.")).unwrap_err();
    assert!(matches!(e, PthError::NotStateDict { .. }), "{e:?}");
}

#[test]
fn deep_nesting_and_cycles_do_not_recurse() {
    // 200k nested lists: built in a flat arena, dropped without recursion
    let mut body = vec![b']'; 200_000];
    body.extend(std::iter::repeat_n(b'a', 199_999));
    body.push(b'.');
    let e = read_pth(&archive(&body)).unwrap_err();
    assert!(e.to_string().contains("is a list"), "{e}");
    // a dict that holds itself under "state_dict": the wrapper walk is bounded
    let mut cyc = b"}q\x00".to_vec();
    cyc.extend(unicode("state_dict"));
    cyc.extend_from_slice(b"h\x00s.");
    let e = read_pth(&archive(&cyc)).unwrap_err();
    assert!(e.to_string().contains("nest more than"), "{e}");
    // a list appended to itself
    let e = read_pth(&archive(b"]q\x00h\x00a.")).unwrap_err();
    assert!(e.to_string().contains("is a list"), "{e}");
}

#[test]
fn convert_keeps_keys_dtypes_and_values() {
    for stem in [
        "shared_dataparallel",
        "dtypes",
        "views",
        "wrap_model",
        "big_endian",
    ] {
        let bytes = fixture(&format!("{stem}.pth"));
        let conv = convert_pth_to_safetensors(&bytes, &format!("{stem}.pth"), false).unwrap();
        let from_pth = WeightFile::from_bytes(&bytes, "x").unwrap();
        let from_st = WeightFile::from_bytes(&conv.bytes, "x").unwrap();
        assert_eq!(from_pth.tensors, from_st.tensors, "{stem}");
        assert_eq!(from_pth.int_keys, from_st.int_keys, "{stem}");
        assert!(!conv.prefix_stripped);
        // dtypes and raw bytes kept
        let ckpt = read_pth(&bytes).unwrap();
        let st = SafeTensors::deserialize(&conv.bytes).unwrap();
        for t in &ckpt.tensors {
            let v = st.tensor(&t.key).unwrap();
            assert_eq!(v.dtype(), t.dtype.safetensors(), "{stem} {}", t.key);
            assert_eq!(v.data(), t.data.as_slice(), "{stem} {}", t.key);
        }
        assert_eq!(conv.tensors, ckpt.tensors.len());
    }
    let bytes = fixture("shared_dataparallel.pth");
    let conv = convert_pth_to_safetensors(&bytes, "shared_dataparallel.pth", true).unwrap();
    assert!(conv.prefix_stripped);
    let st = SafeTensors::deserialize(&conv.bytes).unwrap();
    assert!(st.names().iter().all(|k| !k.starts_with("module.")));
    let (_, meta) = SafeTensors::read_metadata(&conv.bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    assert_eq!(meta["source"], "shared_dataparallel.pth");
    assert_eq!(meta["format"], "pt");
    // refusals are the reader's
    let e =
        convert_pth_to_safetensors(&fixture("os_system.pth"), "os_system.pth", false).unwrap_err();
    assert!(e.to_string().contains("posix.system"), "{e}");
}

#[test]
fn non_finite_values_are_refused_by_key() {
    let mut b = tensor_dict("w", 0, &[6], &[1]);
    b.truncate(b.len());
    let mut p = vec![0x80, 2];
    p.extend_from_slice(&b);
    let mut six: Vec<u8> = (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect();
    six[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    let bytes = pth_archive_bytes("t", &p, &[("0", &six)]);
    let e = WeightFile::from_bytes(&bytes, "nan.pth").unwrap_err();
    assert!(
        matches!(&e, WeightError::NonFinite { key, index: 2, .. } if key == "w"),
        "{e:?}"
    );
    let e = convert_pth_to_safetensors(&bytes, "nan.pth", false).unwrap_err();
    assert!(
        matches!(&e, WeightError::NonFinite { key, .. } if key == "w"),
        "{e:?}"
    );
}
