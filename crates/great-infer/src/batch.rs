//! `great-infer batch`: many pairs, from two folders, two globs or a benchmark's folder
//! structure, into a plain mirror or a submission layout. Everything that can be checked
//! is checked before the weights are read (folders, globs, clashing outputs, outputs that
//! are inputs); pairs whose outputs exist are skipped unless `--overwrite` (so a killed run
//! resumes); `--shard I/N` takes every N-th pair; one bad pair is reported and the run goes
//! on.

use crate::paths::{self, OutputGuard};
use crate::products::{self, Options, Outputs};
use crate::{
    check_model_args, commit_files, error_message, load_engine, read_pair, weights_file, BatchArgs,
};
use anyhow::{bail, Context, Result};
use great_data::{Dataset, Discovery, Layout, Pair, PairOutputs};
use great_depth::Calibration;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The pairs of the run's input mode (exactly one of folders, globs, data set).
fn discover(a: &BatchArgs) -> Result<Discovery> {
    let folders = a.left_dir.is_some() || a.right_dir.is_some();
    let globs = a.left_imgs.is_some();
    let modes = usize::from(folders) + usize::from(globs) + usize::from(a.dataset.is_some());
    if modes != 1 {
        bail!("give the pairs one way: LEFT_DIR RIGHT_DIR, or -l 'GLOB' -r 'GLOB', or --dataset NAME ROOT");
    }
    if folders {
        let (Some(l), Some(r)) = (&a.left_dir, &a.right_dir) else {
            bail!("need both LEFT_DIR and RIGHT_DIR");
        };
        return Ok(great_data::from_folders(l, r)?);
    }
    if let (Some(l), Some(r)) = (&a.left_imgs, &a.right_imgs) {
        return Ok(great_data::from_globs(l, r)?);
    }
    let (dataset, root) = dataset_arg(a.dataset.as_deref())?;
    Ok(great_data::from_dataset(
        dataset,
        &root,
        a.split.as_deref(),
    )?)
}

/// `--dataset NAME ROOT`.
pub fn dataset_arg(v: Option<&[PathBuf]>) -> Result<(Dataset, PathBuf)> {
    match v {
        Some([name, root]) => Ok((Dataset::from_name(&name.to_string_lossy())?, root.clone())),
        _ => bail!("--dataset needs NAME ROOT"),
    }
}

/// What happened to one pair.
enum Outcome {
    Done(Duration),
    Failed(String),
}

pub fn run(a: BatchArgs) -> Result<()> {
    check_model_args(&a.model)?;
    let found = discover(&a)?;
    let layout = Layout::from_name(&a.layout, &a.method)?;
    let requested = if a.save_numpy {
        Some("npy")
    } else {
        a.format.as_deref()
    };
    let format = layout.format(requested)?;
    let planned: Vec<PairOutputs> = found
        .pairs
        .iter()
        .map(|p| layout.outputs(p, &a.out_dir, &format))
        .collect();
    // Over the whole list, before sharding: every shard sees the same clashes.
    great_data::check_unique(&found.pairs, &planned)?;
    let opts = Options::from_args(&a.view)?;
    let extras = a.save_preview
        || a.save_depth.is_some()
        || a.save_depth_preview
        || a.save_ply
        || a.save_confidence
        || a.save_lr_mask;
    if extras && layout != Layout::Plain {
        bail!("--save-* outputs go beside the disparity in the plain layout; the {} layout is a benchmark submission and takes nothing else", layout.name());
    }
    let outputs: Vec<Outputs> = planned.into_iter().map(|o| extra_outputs(&a, o)).collect();
    let calib = calibration_source(&a, &outputs)?;
    let mut guard = OutputGuard::new();
    for p in &found.pairs {
        guard.input("left image", &p.left);
        guard.input("right image", &p.right);
    }
    if let Some(w) = weights_file(&a.model) {
        guard.input("weights file", w);
    }
    if let CalibSource::File(path, _) = &calib {
        guard.input("calibration file", path);
    }
    for o in &outputs {
        for (_, path) in o.all() {
            guard.output("output", path)?;
        }
    }
    paths::check_creatable_dir(&a.out_dir, "-o")?;
    let mut jobs: Vec<(Pair, Outputs)> = found.pairs.iter().cloned().zip(outputs).collect();
    if let Some(spec) = &a.shard {
        jobs = great_data::shard(&jobs, spec)?;
    }
    for f in &found.not_images {
        eprintln!(
            "note: skipping {} (not an image: {})",
            f.display(),
            great_data::IMAGE_EXTENSIONS.join(", ")
        );
    }
    let (todo, skipped): (Vec<_>, Vec<_>) = jobs
        .into_iter()
        .partition(|(_, o)| a.overwrite || !o.all().iter().all(|(_, p)| p.exists()));
    if !skipped.is_empty() {
        eprintln!(
            "{} pair(s) already have their output and are skipped (--overwrite to redo them)",
            skipped.len()
        );
    }
    let mut results: Vec<(&Pair, Outcome)> = Vec::with_capacity(todo.len());
    if !todo.is_empty() {
        let engine = load_engine(&a.model)?;
        let tty = std::io::stderr().is_terminal();
        let bar = if tty {
            let b = ProgressBar::new(todo.len() as u64);
            b.set_style(
                ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} pairs  {per_sec}  {elapsed} elapsed  eta {eta}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b
        } else {
            ProgressBar::hidden()
        };
        for (k, (pair, out)) in todo.iter().enumerate() {
            let t0 = Instant::now();
            let res = run_one(&engine, pair, out, &a.out_dir, &calib, &opts);
            let outcome = match res {
                Ok(compute) => {
                    if !tty {
                        eprintln!(
                            "[{}/{}] {} -> {} ({:.2} s)",
                            k + 1,
                            todo.len(),
                            pair.rel.display(),
                            out.disparity.display(),
                            t0.elapsed().as_secs_f64()
                        );
                    }
                    Outcome::Done(compute)
                }
                Err(e) => {
                    // Not bar.println: that prints nothing when stderr is not a terminal.
                    let msg = error_message(&e);
                    let name = pair.left.display().to_string();
                    let line = if msg.contains(&name) {
                        format!("error: {msg}")
                    } else {
                        format!("error: {name}: {msg}")
                    };
                    bar.suspend(|| eprintln!("{line}"));
                    Outcome::Failed(msg)
                }
            };
            results.push((pair, outcome));
            bar.inc(1);
        }
        bar.finish_and_clear();
    }
    summary(&a, &found, &results, skipped.len())
}

/// Where each pair's calibration comes from.
enum CalibSource {
    None,
    /// One file for every pair (`--calib FILE`), parsed once.
    File(PathBuf, Calibration),
    /// Each pair's own file (`--calib auto` with --dataset).
    PerPair,
}

/// `--calib`: required when depth or point clouds are asked for; `auto` only for data sets
/// that ship per-scene files.
fn calibration_source(a: &BatchArgs, outputs: &[Outputs]) -> Result<CalibSource> {
    let needed = outputs.first().is_some_and(Outputs::needs_calibration);
    match a.view.calib.as_deref() {
        None if needed => bail!("--save-depth, --save-depth-preview and --save-ply need the cameras: add --calib FILE, or --calib auto with --dataset"),
        None => Ok(CalibSource::None),
        Some("auto") => {
            if a.dataset.is_none() {
                bail!("--calib auto takes each pair's own calibration file, which only --dataset knows; give --calib FILE");
            }
            Ok(CalibSource::PerPair)
        }
        Some(p) => {
            let path = PathBuf::from(p);
            let c = Calibration::from_file(&path)?;
            Ok(CalibSource::File(path, c))
        }
    }
}

/// A pair's layout outputs plus the `--save-*` products beside the disparity.
fn extra_outputs(a: &BatchArgs, o: PairOutputs) -> Outputs {
    let stem = o.disparity.with_extension("");
    let beside = |suffix: &str| -> PathBuf {
        let mut s = stem.clone().into_os_string();
        s.push(suffix);
        PathBuf::from(s)
    };
    Outputs {
        preview: a.save_preview.then(|| beside("_preview.png")),
        depth: a
            .save_depth
            .as_ref()
            .map(|f| beside(&format!("_depth.{f}"))),
        depth_preview: a.save_depth_preview.then(|| beside("_depth_preview.png")),
        ply: a.save_ply.then(|| beside(".ply")),
        confidence: a.save_confidence.then(|| beside("_confidence.png")),
        lr_mask: a.save_lr_mask.then(|| beside("_lrmask.png")),
        time: o.time,
        disparity: o.disparity,
    }
}

/// One pair: read, check, infer, write all of its files together. Returns the compute time.
fn run_one(
    engine: &crate::Engine,
    pair: &Pair,
    out: &Outputs,
    out_dir: &Path,
    calib: &CalibSource,
    opts: &Options,
) -> Result<Duration> {
    let input = read_pair(&pair.left, &pair.right, engine.max_disp, engine.scale)?;
    let (h, w) = input.size;
    let calib = match calib {
        CalibSource::None => None,
        CalibSource::File(path, c) => {
            c.check_size(path, w, h)?;
            Some(*c)
        }
        CalibSource::PerPair => {
            let path = pair
                .calib
                .as_ref()
                .context("this data set has no per-scene calibration files; give --calib FILE")?;
            Some(products::load_calibration(path, w, h)?)
        }
    };
    let produced = products::produce(
        engine,
        &input,
        (&pair.left, &pair.right),
        calib.as_ref(),
        opts,
        out,
    )?;
    // Folders are created only now that there is something to write.
    for (path, _) in &produced.files {
        let dir = paths::parent_dir(path);
        std::fs::create_dir_all(&dir).with_context(|| {
            format!("creating {} (inside {})", dir.display(), out_dir.display())
        })?;
    }
    commit_files(&produced.files)?;
    Ok(produced.compute)
}

fn summary(
    a: &BatchArgs,
    found: &Discovery,
    results: &[(&Pair, Outcome)],
    skipped: usize,
) -> Result<()> {
    let done: Vec<Duration> = results
        .iter()
        .filter_map(|(_, o)| match o {
            Outcome::Done(d) => Some(*d),
            Outcome::Failed(_) => None,
        })
        .collect();
    let failed: Vec<(&Pair, &str)> = results
        .iter()
        .filter_map(|(p, o)| match o {
            Outcome::Failed(m) => Some((*p, m.as_str())),
            Outcome::Done(_) => None,
        })
        .collect();
    let total = results.len();
    let mean = if done.is_empty() {
        String::new()
    } else {
        let s: f64 = done.iter().map(Duration::as_secs_f64).sum();
        format!(", {:.2} s per pair", s / done.len() as f64)
    };
    eprintln!(
        "{} of {total} pairs written to {}{mean}; {skipped} skipped (output present), {} failed",
        done.len(),
        a.out_dir.display(),
        failed.len()
    );
    for (p, msg) in &failed {
        eprintln!("  failed: {}: {msg}", p.rel.display());
    }
    let one_sided = |names: &[String], here: &Option<PathBuf>, there: &Option<PathBuf>| {
        if let (false, Some(here), Some(there)) = (names.is_empty(), here, there) {
            eprintln!(
                "not run: {} image(s) of {} have no namesake in {}: {}",
                names.len(),
                here.display(),
                there.display(),
                names.join(", ")
            );
        }
    };
    one_sided(&found.left_only, &a.left_dir, &a.right_dir);
    one_sided(&found.right_only, &a.right_dir, &a.left_dir);
    if !found.not_images.is_empty() {
        eprintln!(
            "skipped: {} file(s) that are not images",
            found.not_images.len()
        );
    }
    let unpaired = found.left_only.len() + found.right_only.len();
    match (failed.len(), unpaired) {
        (0, 0) => Ok(()),
        (0, u) => bail!("{u} image(s) had no partner and were not run (listed above)"),
        (f, 0) => bail!("{f} of {total} pairs failed"),
        (f, u) => bail!("{f} of {total} pairs failed, and {u} image(s) had no partner"),
    }
}
