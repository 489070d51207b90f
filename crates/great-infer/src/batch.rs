//! Which pairs a `batch` run will compute, worked out in full before any weights are read:
//! images are paired by file name across the two folders, other files are skipped with a
//! note, names found on one side only are listed, and two pairs that would write the same
//! output file are an error.

use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The extensions `great_io::read_image` decodes (compared case-insensitively).
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "ppm", "pgm", "pnm", "tif", "tiff"];

/// One pair of a batch and where its result goes.
#[derive(Debug, Clone)]
pub struct Pair {
    pub left: PathBuf,
    pub right: PathBuf,
    pub out: PathBuf,
}

/// Everything a batch run will do, and what it leaves out.
#[derive(Debug, Default)]
pub struct Plan {
    pub pairs: Vec<Pair>,
    /// Files in either folder that are not images (by extension).
    pub not_images: Vec<PathBuf>,
    /// Image names found only in the left folder.
    pub left_only: Vec<String>,
    /// Image names found only in the right folder.
    pub right_only: Vec<String>,
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.as_str()))
}

/// The files of `dir` (not recursive, sorted), split into images by name and the rest.
fn list(dir: &Path, side: &str) -> Result<(BTreeMap<String, PathBuf>, Vec<PathBuf>)> {
    match std::fs::metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            bail!("{side} folder {} does not exist", dir.display())
        }
        Err(e) => bail!("{side} folder {}: {e}", dir.display()),
        Ok(m) if !m.is_dir() => bail!("{side} folder {} is not a folder", dir.display()),
        Ok(_) => {}
    }
    let mut images = BTreeMap::new();
    let mut others = Vec::new();
    let entries = std::fs::read_dir(dir)
        .with_context(|| format!("reading {side} folder {}", dir.display()))?;
    for entry in entries {
        let entry = entry.with_context(|| format!("reading {side} folder {}", dir.display()))?;
        let path = entry.path();
        // Sub-folders are not pairs; symlinks to files are followed.
        if !path.is_file() {
            continue;
        }
        if is_image(&path) {
            images.insert(entry.file_name().to_string_lossy().into_owned(), path);
        } else {
            others.push(path);
        }
    }
    others.sort();
    Ok((images, others))
}

/// Pairs `left_dir` and `right_dir` by file name; each result is `out_dir/<stem>.<ext>`.
pub fn plan(left_dir: &Path, right_dir: &Path, out_dir: &Path, ext: &str) -> Result<Plan> {
    let (left, mut not_images) = list(left_dir, "left")?;
    let (right, right_others) = list(right_dir, "right")?;
    not_images.extend(right_others);
    let mut plan = Plan {
        not_images,
        ..Plan::default()
    };
    for (name, l) in &left {
        match right.get(name) {
            Some(r) => {
                let out = out_dir.join(Path::new(name).with_extension(ext));
                plan.pairs.push(Pair {
                    left: l.clone(),
                    right: r.clone(),
                    out,
                });
            }
            None => plan.left_only.push(name.clone()),
        }
    }
    plan.right_only = right
        .keys()
        .filter(|n| !left.contains_key(*n))
        .cloned()
        .collect();
    if plan.pairs.is_empty() {
        bail!(
            "no pairs: {} and {} have no image file names in common ({} left, {} right images)",
            left_dir.display(),
            right_dir.display(),
            left.len(),
            right.len()
        );
    }
    // `a.png` and `a.ppm` both map to `a.pfm`: a run would silently keep only one.
    let mut by_out: BTreeMap<&Path, Vec<&Pair>> = BTreeMap::new();
    for p in &plan.pairs {
        by_out.entry(p.out.as_path()).or_default().push(p);
    }
    let clashes: Vec<String> = by_out
        .iter()
        .filter(|(_, ps)| ps.len() > 1)
        .map(|(out, ps)| {
            let names: Vec<String> = ps
                .iter()
                .map(|p| {
                    p.left
                        .file_name()
                        .unwrap_or_default()
                        .to_string_lossy()
                        .into_owned()
                })
                .collect();
            format!("  {} <- {}", out.display(), names.join(", "))
        })
        .collect();
    if !clashes.is_empty() {
        bail!(
            "{} output file(s) would be written by more than one pair (rename or move the inputs, or run them in separate batches):\n{}",
            clashes.len(),
            clashes.join("\n")
        );
    }
    Ok(plan)
}
