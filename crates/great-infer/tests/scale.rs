//! `--scale S` (issue 26): the network runs on the pair resized by S and the disparity comes
//! back at the input size with its values divided by S. Checked against the same steps done
//! by hand with the library (antialiased resize, the network, resize back, divide), bit for
//! bit, and against the run without the flag at S = 1.

mod common;
use common::*;
use great_model::{load_synth, LoadOptions, ModelKind, RunConfig, Trace};
use great_tensor::ops;

#[test]
fn scaled_run_is_the_resized_pairs_disparity_at_the_input_size() {
    let dir = scratch("scale");
    let (l, r) = pair("crop64x128");
    let run_scale = |scale: Option<&str>, out: &std::path::Path| {
        let mut a: Vec<std::ffi::OsString> = [
            "--weights",
            "synth:0",
            "--model",
            "great-raft",
            "--iters",
            "2",
        ]
        .iter()
        .map(Into::into)
        .collect();
        if let Some(s) = scale {
            a.extend(["--scale".into(), s.into()]);
        }
        a.extend([l.clone().into(), r.clone().into(), "-o".into(), out.into()]);
        assert_ok(&run(a));
        great_io::read_pfm(out).unwrap()
    };
    let half = run_scale(Some("0.75"), &dir.join("half.pfm"));
    assert_eq!(half.shape(), [64, 128], "the input's size");

    // By hand: 64x128 * 0.75 = 48x96.
    let net = load_synth(
        0,
        &LoadOptions {
            model: ModelKind::from_name("great-raft"),
            config: RunConfig::default(),
            strict: true,
        },
    )
    .unwrap()
    .model;
    let left = great_io::read_image(&l).unwrap();
    let right = great_io::read_image(&r).unwrap();
    let shrink = |t| ops::resize_antialiased(t, 48, 96).unwrap();
    let out = net
        .infer(&shrink(&left), &shrink(&right), 2, &mut Trace::off())
        .unwrap();
    let back = ops::resize_antialiased(&out.disparity, 64, 128)
        .unwrap()
        .map(|v| v / 0.75);
    assert_eq!(
        half.data(),
        back.data(),
        "CLI --scale 0.75 vs the steps by hand"
    );
    // The values are those of the small map divided by 0.75, not the small map's.
    let small_mean: f32 = out.disparity.data().iter().sum::<f32>() / out.disparity.len() as f32;
    let big_mean: f32 = half.data().iter().sum::<f32>() / half.len() as f32;
    assert!(
        (big_mean - small_mean / 0.75).abs() <= 0.05 * small_mean.abs().max(1.0),
        "{big_mean} vs {small_mean} / 0.75"
    );

    let plain = run_scale(None, &dir.join("plain.pfm"));
    let one = run_scale(Some("1"), &dir.join("one.pfm"));
    assert_eq!(plain.data(), one.data(), "--scale 1 changes nothing");

    // A factor that leaves too few pixels, and one out of range: refused, nothing written.
    let small = dir.join("small.pfm");
    let o = run([
        "--weights".as_ref(),
        "synth:0".as_ref(),
        "--scale".as_ref(),
        "0.2".as_ref(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        small.as_os_str(),
    ]);
    assert_fails(&o, &["--scale 0.2", "26x13", "minimum"]);
    assert!(!small.exists());
    let o = run([
        "--weights".as_ref(),
        "synth:0".as_ref(),
        "--scale".as_ref(),
        "0".as_ref(),
        l.as_os_str(),
        r.as_os_str(),
        "-o".as_ref(),
        small.as_os_str(),
    ]);
    assert_fails(&o, &["--scale", "above 0"]);
}
