//! Shared by the binary's integration tests: scratch folders, running the binary, clean
//! success / failure assertions, and the acceptance rule against the torch goldens.
#![allow(dead_code)] // each test file uses its own subset

use great_tensor::testing::{load_golden_f64, testdata};
use great_weights::pth_archive_bytes;
use great_weights::synth::{parse_key_list, synth_tensor};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub const BIN: &str = env!("CARGO_BIN_EXE_great-infer");

// ---------------------------------------------------------------------------------------
// helpers

/// A fresh, empty scratch folder for one test, removed again when the test passes (kept
/// for a look when it fails). The weights files in them are tens of MB each.
pub struct Scratch(pub PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
            // The per-process parent goes once the last test has cleaned up.
            if let Some(parent) = self.0.parent() {
                let _ = std::fs::remove_dir(parent);
            }
        }
    }
}

pub fn scratch(name: &str) -> Scratch {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("great-infer-cli-{}", std::process::id()))
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Scratch(dir)
}

/// A fresh, empty folder `sub` inside `dir`.
pub fn subdir(dir: &Path, sub: &str) -> PathBuf {
    let d = dir.join(sub);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn pair(name: &str) -> (PathBuf, PathBuf) {
    (
        testdata(&format!("igev/{name}_left.png")),
        testdata(&format!("igev/{name}_right.png")),
    )
}

pub fn run<I, S>(args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(BIN)
        .args(args)
        .output()
        .expect("great-infer starts")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts a clean success (exit 0, no panic) and returns stderr.
#[track_caller]
pub fn assert_ok(o: &Output) -> String {
    let err = stderr(o);
    assert!(
        o.status.success(),
        "great-infer failed ({:?}):\n{err}",
        o.status
    );
    assert!(!err.contains("panicked"), "panic on stderr:\n{err}");
    err
}

/// Asserts a clean failure: a nonzero exit code (not a signal), no panic, and every word
/// of `words` in stderr (case-insensitive). Returns stderr.
#[track_caller]
pub fn assert_fails(o: &Output, words: &[&str]) -> String {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "great-infer should have failed:\n{err}"
    );
    assert!(
        matches!(o.status.code(), Some(c) if c != 0),
        "exit status {:?} (killed?):\n{err}",
        o.status
    );
    assert!(!err.contains("panicked"), "panic on stderr:\n{err}");
    assert!(err.contains("error"), "no error message on stderr:\n{err}");
    let lower = err.to_lowercase();
    for w in words {
        assert!(
            lower.contains(&w.to_lowercase()),
            "stderr lacks {w:?}:\n{err}"
        );
    }
    err
}

/// The names in a folder (temporary files included: they start with a dot).
pub fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[track_caller]
pub fn assert_empty(dir: &Path) {
    let e = entries(dir);
    assert!(
        e.is_empty(),
        "{} should be empty, holds {e:?}",
        dir.display()
    );
}

/// The IGEV key list of testdata/keys (the official checkpoint format).
pub fn igev_key_list() -> Vec<(String, Vec<usize>, String)> {
    let text = std::fs::read_to_string(testdata("keys/great_igev.txt")).unwrap();
    parse_key_list(&text).unwrap()
}

/// (mean, p99, max) of |ours - truth|; a non-finite value of ours counts as infinite.
pub fn err_stats(ours: &[f32], truth: &[f64]) -> (f64, f64, f64) {
    assert_eq!(ours.len(), truth.len(), "length");
    let mut d: Vec<f64> = ours
        .iter()
        .zip(truth)
        .map(|(&a, &b)| {
            if a.is_finite() {
                (a as f64 - b).abs()
            } else {
                f64::INFINITY
            }
        })
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    d.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let p99 = d[((d.len() as f64 * 0.99).ceil() as usize).saturating_sub(1)];
    (mean, p99, d[d.len() - 1])
}

/// torch-f32's (mean, p99, max) error against float64 for a case of error_stats.json.
pub fn torch_error(case: &str) -> (f64, f64, f64) {
    torch_error_in(&testdata("igev/error_stats.json"), case)
}

/// [`torch_error`] from another error_stats.json (the format of the official one).
pub fn torch_error_in(path: &Path, case: &str) -> (f64, f64, f64) {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let f = |k: &str| {
        v[case][k]
            .as_f64()
            .unwrap_or_else(|| panic!("{case}.{k} missing in {}", path.display()))
    };
    (f("disp_meanabs"), f("disp_p99abs"), f("disp_maxabs"))
}

/// The limits of the acceptance rule for torch-f32 error t.
pub fn limits(t: (f64, f64, f64)) -> (f64, f64, f64) {
    (
        (4.0 * t.0).max(2e-5),
        (4.0 * t.1).max(1e-4),
        (8.0 * t.2).max(1e-3),
    )
}

/// The acceptance rule of the reference README against the `_f64` golden.
#[track_caller]
pub fn assert_accepted(what: &str, ours: &[f32], truth: &[f64], case: &str) {
    assert_within_rule(&format!("{what} vs {case}"), ours, truth, torch_error(case));
}

/// The acceptance rule for torch-f32 error `t` = (mean, p99, max).
#[track_caller]
pub fn assert_within_rule(what: &str, ours: &[f32], truth: &[f64], t: (f64, f64, f64)) {
    let e = err_stats(ours, truth);
    let l = limits(t);
    assert!(
        e.0 <= l.0 && e.1 <= l.1 && e.2 <= l.2,
        "{what}: mean {:.3e} p99 {:.3e} max {:.3e} outside the limits {:.3e} {:.3e} {:.3e}",
        e.0,
        e.1,
        e.2,
        l.0,
        l.1,
        l.2
    );
}

/// The float64 golden disparity `name` of testdata/igev/<pair>.safetensors, [H, W].
pub fn golden(pair: &str, name: &str) -> (Vec<usize>, Vec<f64>) {
    load_golden_f64(&testdata(&format!("igev/{pair}.safetensors")), name)
}

/// Runs synth:0, 1 iteration, on crop64x128 into `out` with extra arguments.
pub fn run_crop64(out: &Path, extra: &[&str]) -> Output {
    let (l, r) = pair("crop64x128");
    let mut args: Vec<std::ffi::OsString> = ["--weights", "synth:0", "--iters", "1"]
        .iter()
        .map(Into::into)
        .collect();
    args.extend(extra.iter().map(Into::into));
    args.extend([l.into(), r.into(), "-o".into(), out.into()]);
    run(args)
}

/// Writes a gray 8-bit RGB PNG of `w x h`.
pub fn write_png(path: &Path, w: u32, h: u32) {
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 90]))
        .save(path)
        .unwrap();
}

/// `great-infer batch --weights synth:0 --iters 1` plus `extra`.
pub fn synth_batch(extra: &[&str]) -> Output {
    let mut a = vec!["batch", "--weights", "synth:0", "--iters", "1"];
    a.extend_from_slice(extra);
    run(a)
}

/// The official key list of `model` (a testdata/keys file stem, e.g. `great_igev`).
pub fn key_list(model: &str) -> Vec<(String, Vec<usize>, String)> {
    let text = std::fs::read_to_string(great_tensor::testing::testdata(&format!(
        "keys/{model}.txt"
    )))
    .unwrap();
    parse_key_list(&text).unwrap()
}

fn binunicode(p: &mut Vec<u8>, s: &str) {
    p.push(b'X');
    p.extend_from_slice(&(s.len() as u32).to_le_bytes());
    p.extend_from_slice(s.as_bytes());
}

fn binint(p: &mut Vec<u8>, v: usize) {
    p.push(b'J');
    p.extend_from_slice(&(v as i32).to_le_bytes());
}

/// torch.save(OrderedDict) of the whole key list, as nn.DataParallel saves it: `module.`
/// keys, float32 parameters, int64 `num_batches_tracked`, each `norm3` tensor a view of its
/// `downsample.1` twin's storage (synth-v1 values of the twin, seed 0).
pub fn official_pth(keys: &[(String, Vec<usize>, String)]) -> Vec<u8> {
    let names: std::collections::HashSet<&str> = keys.iter().map(|(k, _, _)| k.as_str()).collect();
    let mut storages: Vec<(String, Vec<u8>)> = Vec::new();
    let mut storage_of: std::collections::HashMap<String, usize> = Default::default();
    let mut p = vec![0x80, 2];
    p.extend_from_slice(b"ccollections\nOrderedDict\n)R(");
    // twins first, so that norm3 can point at its downsample.1 storage
    let mut order: Vec<&(String, Vec<usize>, String)> = keys.iter().collect();
    order.sort_by_key(|(k, _, _)| k.contains(".norm3."));
    for (key, shape, dtype) in order {
        let numel: usize = shape.iter().product();
        let long = dtype == "int64";
        // upstream registers `X.norm3` again as `X.downsample.1`: one storage, two keys
        let twin = Some(key.replace(".norm3.", ".downsample.1."))
            .filter(|t| key.contains(".norm3.") && names.contains(t.as_str()));
        let sid = match twin.and_then(|t| storage_of.get(&t).copied()) {
            Some(s) => s,
            None => {
                let bytes = if long {
                    vec![0u8; numel * 8]
                } else {
                    synth_tensor(key, shape, 0)
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect()
                };
                storages.push((storages.len().to_string(), bytes));
                storages.len() - 1
            }
        };
        storage_of.insert(key.clone(), sid);
        binunicode(&mut p, &format!("module.{key}"));
        p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        binunicode(&mut p, "storage");
        p.extend_from_slice(if long {
            b"ctorch\nLongStorage\n"
        } else {
            b"ctorch\nFloatStorage\n"
        });
        binunicode(&mut p, &sid.to_string());
        binunicode(&mut p, "cpu");
        binint(&mut p, numel);
        p.extend_from_slice(b"tQ");
        binint(&mut p, 0);
        p.push(b'(');
        for &d in shape {
            binint(&mut p, d);
        }
        p.push(b't');
        p.push(b'(');
        let mut stride = vec![1usize; shape.len()];
        for i in (0..shape.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * shape[i + 1];
        }
        for s in stride {
            binint(&mut p, s);
        }
        p.extend_from_slice(b"t\x89ccollections\nOrderedDict\n)RtR");
    }
    p.extend_from_slice(b"u.");
    let refs: Vec<(&str, &[u8])> = storages
        .iter()
        .map(|(k, v)| (k.as_str(), v.as_slice()))
        .collect();
    pth_archive_bytes("archive", &p, &refs)
}
