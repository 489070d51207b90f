//! `--memory-plan` and the memory guard (issue 26): the lean plan writes the same file as
//! whole maps; `auto` takes whole maps where their estimate fits the budget and the lean
//! plan where only that fits; a budget below the lean plan's estimate is refused before any
//! work with the estimate, the budget and what would fit (--max-disp, --scale).

mod common;
use common::*;
use std::path::{Path, PathBuf};

/// A tall pair (512 x 128): the context trunk's 128 output rows run in bands.
fn tall_pair(dir: &Path) -> (PathBuf, PathBuf) {
    pair(dir, 512, 128)
}

/// A pair where the lean plan's estimate is below the whole maps' at max_disp 768 (above
/// ~0.21 MP for IGEV-Stereo: below that a band is about the whole map, and the estimate
/// takes the whole maps' line for both plans).
fn wide_pair(dir: &Path) -> (PathBuf, PathBuf) {
    pair(dir, 320, 832)
}

fn pair(dir: &Path, h: u32, w: u32) -> (PathBuf, PathBuf) {
    let mut out = Vec::new();
    for (side, shift) in [("left", 0.0f32), ("right", 3.0)] {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            let v = |c: f32| {
                (127.0 + 100.0 * ((x as f32 + shift + 5.0 * c) * 0.19 + y as f32 * 0.11).sin())
                    as u8
            };
            image::Rgb([v(0.0), v(1.0), v(2.0)])
        });
        let p = dir.join(format!("{side}.png"));
        img.save(&p).unwrap();
        out.push(p);
    }
    (out[0].clone(), out[1].clone())
}

fn args(l: &Path, r: &Path, out: &Path, extra: &[&str]) -> Vec<std::ffi::OsString> {
    args_disp(l, r, out, "64", extra)
}

fn args_disp(
    l: &Path,
    r: &Path,
    out: &Path,
    max_disp: &str,
    extra: &[&str],
) -> Vec<std::ffi::OsString> {
    let mut a: Vec<std::ffi::OsString> = ["--weights", "synth:0", "--model", "igev-stereo"]
        .iter()
        .map(Into::into)
        .collect();
    a.extend([
        "--iters".into(),
        "1".into(),
        "--max-disp".into(),
        max_disp.into(),
    ]);
    a.extend(extra.iter().map(Into::into));
    a.extend([l.into(), r.into(), "-o".into(), out.into()]);
    a
}

/// The estimate (bytes, to the MiB) a plan prints when it is refused for a 1 MiB budget.
fn estimate(l: &Path, r: &Path, dir: &Path, plan: &str) -> u64 {
    estimate_disp(l, r, dir, "64", plan)
}

fn estimate_disp(l: &Path, r: &Path, dir: &Path, max_disp: &str, plan: &str) -> u64 {
    let out = dir.join("refused.pfm");
    let err = assert_fails(
        &run(args_disp(
            l,
            r,
            &out,
            max_disp,
            &["--memory-plan", plan, "--max-memory", "1M"],
        )),
        &["needs about", "MiB", "1 MiB", "--max-memory"],
    );
    assert!(!out.exists(), "nothing written by a refused run");
    let mib: u64 = err
        .split("needs about ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no estimate in:\n{err}"));
    mib << 20
}

#[test]
fn the_lean_plan_writes_the_same_disparity_as_whole_maps() {
    let dir = scratch("plan-same");
    let (l, r) = tall_pair(&dir);
    let (whole, lean) = (dir.join("whole.pfm"), dir.join("lean.pfm"));
    assert_ok(&run(args(&l, &r, &whole, &["--memory-plan", "whole"])));
    let err = assert_ok(&run(args(
        &l,
        &r,
        &lean,
        &["--memory-plan", "lean", "--timings"],
    )));
    assert!(err.contains("lean memory plan"), "{err}");
    assert_eq!(
        std::fs::read(&whole).unwrap(),
        std::fs::read(&lean).unwrap()
    );
}

#[test]
fn auto_takes_the_lean_plan_only_where_whole_maps_do_not_fit() {
    let dir = scratch("plan-auto");
    let (l, r) = wide_pair(&dir);
    let d = "768";
    let (whole_need, lean_need) = (
        estimate_disp(&l, &r, &dir, d, "whole"),
        estimate_disp(&l, &r, &dir, d, "lean"),
    );
    assert!(
        lean_need + (4 << 20) < whole_need,
        "lean {lean_need} vs whole {whole_need}"
    );
    let between = ((lean_need + whole_need) / 2).to_string();
    let out = dir.join("auto.pfm");
    let err = assert_ok(&run(args_disp(
        &l,
        &r,
        &out,
        d,
        &["--max-memory", &between, "--timings"],
    )));
    assert!(err.contains("lean memory plan"), "{err}");
    let plenty = (whole_need + (64 << 20)).to_string();
    let out2 = dir.join("auto_whole.pfm");
    let err = assert_ok(&run(args_disp(
        &l,
        &r,
        &out2,
        d,
        &["--max-memory", &plenty, "--timings"],
    )));
    assert!(!err.contains("lean memory plan"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&out2).unwrap());
}

#[test]
fn a_budget_below_the_lean_plan_is_refused_with_what_would_fit() {
    let dir = scratch("plan-refuse");
    let (l, r) = tall_pair(&dir);
    let need = estimate(&l, &r, &dir, "lean").min(estimate(&l, &r, &dir, "whole"));
    // Just below both plans' needs: a lower --max-disp or a --scale fits.
    let budget = (need - (1 << 20)).to_string();
    let out = dir.join("o.pfm");
    let err = assert_fails(
        &run(args(&l, &r, &out, &["--max-memory", &budget])),
        &[
            "128x512",
            "needs about",
            "lean memory plan",
            "--max-memory",
            "would fit",
        ],
    );
    assert!(
        err.contains("--scale 0.") || err.contains("--max-disp 32"),
        "{err}"
    );
    assert!(!out.exists());
}
