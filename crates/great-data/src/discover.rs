//! Finding the pairs of a run: two folders, two globs, or a benchmark's folder structure.

use crate::{DataError, Dataset};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The extensions `great_io::read_image` decodes (compared case-insensitively).
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "ppm", "pgm", "pnm", "tif", "tiff"];

/// Which pixels of a pair count as non-occluded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NocSource {
    /// A second disparity map valid only where not occluded (KITTI `disp_noc`).
    Disparity(PathBuf),
    /// An 8-bit mask, 255 = non-occluded (Middlebury and ETH3D `mask0nocc.png`).
    Mask(PathBuf),
}

/// A pair's ground truth.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GroundTruth {
    /// Disparity of the left view (PFM: inf / NaN invalid; KITTI PNG: 0 invalid).
    pub disparity: PathBuf,
    pub noc: Option<NocSource>,
}

/// One stereo pair of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pair {
    pub left: PathBuf,
    pub right: PathBuf,
    /// The left image's path relative to the input root; the plain layout mirrors it.
    pub rel: PathBuf,
    /// The scene name for the Middlebury / ETH3D layouts (the left image's folder) and
    /// reports.
    pub scene: String,
    pub gt: Option<GroundTruth>,
    /// The pair's own calibration file, where the data set ships one (Middlebury and ETH3D
    /// `calib.txt` beside the images, KITTI `calib_cam_to_cam/NNNNNN.txt`); it may not exist.
    pub calib: Option<PathBuf>,
}

/// The pairs found, and what was left out.
#[derive(Debug, Default)]
pub struct Discovery {
    pub pairs: Vec<Pair>,
    /// Files in the input folders that are not images (by extension).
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

fn check_dir(path: &Path, what: &'static str) -> Result<(), DataError> {
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(DataError::Missing {
            what,
            path: path.to_path_buf(),
        }),
        Err(source) => Err(DataError::Read {
            path: path.to_path_buf(),
            source,
        }),
        Ok(m) if !m.is_dir() => Err(DataError::NotAFolder {
            what,
            path: path.to_path_buf(),
        }),
        Ok(_) => Ok(()),
    }
}

/// The files of `dir` (not recursive), split into images by name and the rest.
fn list(
    dir: &Path,
    what: &'static str,
) -> Result<(BTreeMap<String, PathBuf>, Vec<PathBuf>), DataError> {
    check_dir(dir, what)?;
    let read_err = |source| DataError::Read {
        path: dir.to_path_buf(),
        source,
    };
    let mut images = BTreeMap::new();
    let mut others = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_err)? {
        let entry = entry.map_err(read_err)?;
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

fn scene_of(path: &Path) -> String {
    path.parent()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn stem_of(path: &Path) -> String {
    path.file_stem()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Pairs the images of two folders by file name.
pub fn from_folders(left_dir: &Path, right_dir: &Path) -> Result<Discovery, DataError> {
    let (left, mut not_images) = list(left_dir, "left folder")?;
    let (right, right_others) = list(right_dir, "right folder")?;
    not_images.extend(right_others);
    let mut d = Discovery {
        not_images,
        ..Discovery::default()
    };
    for (name, l) in &left {
        match right.get(name) {
            Some(r) => d.pairs.push(Pair {
                left: l.clone(),
                right: r.clone(),
                rel: PathBuf::from(name),
                scene: stem_of(l),
                gt: None,
                calib: None,
            }),
            None => d.left_only.push(name.clone()),
        }
    }
    d.right_only = right
        .keys()
        .filter(|n| !left.contains_key(*n))
        .cloned()
        .collect();
    if d.pairs.is_empty() {
        return Err(DataError::NoPairs(format!(
            "{} and {} have no image file names in common ({} left, {} right images)",
            left_dir.display(),
            right_dir.display(),
            left.len(),
            right.len()
        )));
    }
    Ok(d)
}

fn glob_files(pattern: &str, side: &'static str) -> Result<Vec<PathBuf>, DataError> {
    let paths = glob::glob(pattern).map_err(|e| DataError::Pattern {
        pattern: pattern.to_string(),
        msg: e.to_string(),
    })?;
    let mut files = Vec::new();
    for p in paths {
        let p = p.map_err(|e| DataError::Read {
            path: e.path().to_path_buf(),
            source: std::io::Error::new(e.error().kind(), e.error().to_string()),
        })?;
        if p.is_file() {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DataError::EmptyGlob {
            side,
            pattern: pattern.to_string(),
        });
    }
    Ok(files)
}

/// The deepest folder holding every path.
fn common_dir(paths: &[PathBuf]) -> PathBuf {
    let mut common: Option<PathBuf> = None;
    for p in paths {
        let dir = p.parent().unwrap_or(Path::new("")).to_path_buf();
        common = Some(match common {
            None => dir,
            Some(c) => {
                let mut out = PathBuf::new();
                for (a, b) in c.components().zip(dir.components()) {
                    if a != b {
                        break;
                    }
                    out.push(a.as_os_str());
                }
                out
            }
        });
    }
    common.unwrap_or_default()
}

/// Two globs, each sorted, paired in order (as the upstream demo scripts pair `-l` and `-r`).
/// The plain layout mirrors the left paths below the deepest folder they share.
pub fn from_globs(left: &str, right: &str) -> Result<Discovery, DataError> {
    let l = glob_files(left, "left")?;
    let r = glob_files(right, "right")?;
    if l.len() != r.len() {
        return Err(DataError::CountMismatch {
            left: l.len(),
            right: r.len(),
            left_pattern: left.to_string(),
            right_pattern: right.to_string(),
        });
    }
    let root = common_dir(&l);
    let pairs = l
        .into_iter()
        .zip(r)
        .map(|(left, right)| Pair {
            rel: left.strip_prefix(&root).unwrap_or(&left).to_path_buf(),
            scene: scene_of(&left),
            left,
            right,
            gt: None,
            calib: None,
        })
        .collect();
    Ok(Discovery {
        pairs,
        ..Discovery::default()
    })
}

/// Every file matching `pattern` under `root` (a glob relative to it), sorted.
fn under(root: &Path, pattern: &str) -> Result<Vec<PathBuf>, DataError> {
    let escaped = glob::Pattern::escape(&root.to_string_lossy());
    let full = format!("{escaped}/{pattern}");
    let paths = glob::glob(&full).map_err(|e| DataError::Pattern {
        pattern: full.clone(),
        msg: e.to_string(),
    })?;
    let mut v: Vec<PathBuf> = paths
        .filter_map(Result::ok)
        .filter(|p| p.is_file())
        .collect();
    v.sort();
    Ok(v)
}

/// A left image's path below `root`.
fn rel_to(root: &Path) -> impl Fn(&Path) -> PathBuf + '_ {
    move |p: &Path| p.strip_prefix(root).unwrap_or(p).to_path_buf()
}

/// A pair of a scene folder (Middlebury, ETH3D): named after the folder, with the
/// folder's `calib.txt`.
fn scene_pair(
    left: PathBuf,
    right: PathBuf,
    rel: impl Fn(&Path) -> PathBuf,
    gt: Option<GroundTruth>,
) -> Pair {
    Pair {
        rel: rel(&left),
        scene: scene_of(&left),
        calib: Some(left.with_file_name("calib.txt")),
        left,
        right,
        gt,
    }
}

/// The first of `candidates` that is a folder.
fn first_dir(candidates: &[PathBuf]) -> Option<PathBuf> {
    candidates.iter().find(|p| p.is_dir()).cloned()
}

/// The pairs of a benchmark split under `root`, in the benchmark's own folder structure,
/// with ground truth where the split has it. A missing image of a pair is an error; a
/// missing ground-truth file is not (eval reports it for that pair).
pub fn from_dataset(
    dataset: Dataset,
    root: &Path,
    split: Option<&str>,
) -> Result<Discovery, DataError> {
    check_dir(root, "data set root")?;
    let split = dataset.split(split)?;
    let rel = rel_to(root);
    let mut pairs = Vec::new();
    let missing = |what: &'static str, path: PathBuf| DataError::Missing { what, path };
    match dataset {
        Dataset::Kitti2015 | Dataset::Kitti2012 => {
            let (l, r, occ, noc) = if dataset == Dataset::Kitti2015 {
                ("image_2", "image_3", "disp_occ_0", "disp_noc_0")
            } else {
                ("colored_0", "colored_1", "disp_occ", "disp_noc")
            };
            let base = root.join(split);
            check_dir(&base.join(l), "KITTI left image folder")?;
            for left in under(&base.join(l), "*_10.png")? {
                let name = left.file_name().unwrap_or_default().to_os_string();
                let right = base.join(r).join(&name);
                if !right.is_file() {
                    return Err(missing("right image", right));
                }
                let gt = (split == "training").then(|| GroundTruth {
                    disparity: root.join("training").join(occ).join(&name),
                    noc: Some(NocSource::Disparity(
                        root.join("training").join(noc).join(&name),
                    )),
                });
                let id = stem_of(&left);
                let id = id.strip_suffix("_10").unwrap_or(&id).to_string();
                pairs.push(Pair {
                    rel: rel(&left),
                    scene: stem_of(&left),
                    calib: Some(base.join("calib_cam_to_cam").join(format!("{id}.txt"))),
                    left,
                    right,
                    gt,
                });
            }
        }
        Dataset::Middlebury => {
            // The official MiddEval3 zips unpack to MiddEval3/<split>/<scene>/ with the
            // ground truth (MiddEval3-GT0-*.zip) in the same folders; the GREAT-Stereo
            // scripts use MiddEval3/training/<split>/ and MiddEval3/training/gt/gt0/<split>/.
            let group = if split.starts_with("training") {
                "training"
            } else {
                "test"
            };
            let candidates = [
                root.join(split),
                root.join("MiddEval3").join(split),
                root.join("MiddEval3").join(group).join(split),
                root.join(group).join(split),
            ];
            let base = first_dir(&candidates)
                .ok_or_else(|| missing("Middlebury split folder", candidates[0].clone()))?;
            let gt_base = [
                base.clone(),
                base.parent()
                    .map(|p| p.join("gt/gt0").join(split))
                    .unwrap_or_default(),
            ];
            for left in under(&base, "*/im0.png")? {
                let dir = left.parent().unwrap_or(&base).to_path_buf();
                let right = dir.join("im1.png");
                if !right.is_file() {
                    return Err(missing("right image", right));
                }
                let scene = scene_of(&left);
                let gt = group.eq("training").then(|| {
                    let gdir = gt_base
                        .iter()
                        .map(|b| b.join(&scene))
                        .find(|d| d.join("disp0GT.pfm").is_file())
                        .unwrap_or_else(|| dir.clone());
                    GroundTruth {
                        disparity: gdir.join("disp0GT.pfm"),
                        noc: Some(NocSource::Mask(gdir.join("mask0nocc.png"))),
                    }
                });
                pairs.push(scene_pair(left, right, rel_to(root), gt));
            }
        }
        Dataset::Eth3d => {
            let base = root.join(format!("two_view_{split}"));
            check_dir(&base, "ETH3D split folder")?;
            for left in under(&base, "*/im0.png")? {
                let right = left.with_file_name("im1.png");
                if !right.is_file() {
                    return Err(missing("right image", right));
                }
                let scene = scene_of(&left);
                let gt = (split == "training").then(|| {
                    let gdir = root.join("two_view_training_gt").join(&scene);
                    GroundTruth {
                        disparity: gdir.join("disp0GT.pfm"),
                        noc: Some(NocSource::Mask(gdir.join("mask0nocc.png"))),
                    }
                });
                pairs.push(scene_pair(left, right, rel_to(root), gt));
            }
        }
        Dataset::Sceneflow => {
            let frames = root.join(format!("frames_{split}")).join("TEST");
            check_dir(&frames, "SceneFlow test folder")?;
            for left in under(&frames, "*/*/left/*.png")? {
                let seq = left
                    .parent()
                    .and_then(Path::parent)
                    .unwrap_or(&frames)
                    .to_path_buf();
                let name = left.file_name().unwrap_or_default().to_os_string();
                let right = seq.join("right").join(&name);
                if !right.is_file() {
                    return Err(missing("right image", right));
                }
                let seq_rel = seq.strip_prefix(&frames).unwrap_or(&seq).to_path_buf();
                let gt = GroundTruth {
                    disparity: root
                        .join("disparity/TEST")
                        .join(&seq_rel)
                        .join("left")
                        .join(format!("{}.pfm", stem_of(&left))),
                    noc: None,
                };
                let scene = format!(
                    "{}_{}",
                    seq_rel.to_string_lossy().replace(['/', '\\'], "_"),
                    stem_of(&left)
                );
                pairs.push(Pair {
                    rel: rel(&left),
                    scene,
                    left,
                    right,
                    gt: Some(gt),
                    calib: None,
                });
            }
        }
    }
    if pairs.is_empty() {
        return Err(DataError::NoPairs(format!(
            "no {dataset} {split} pairs under {}",
            root.display()
        )));
    }
    Ok(Discovery {
        pairs,
        ..Discovery::default()
    })
}

/// Shard `spec` ("I/N", 0 <= I < N) of a pair list: pair k belongs to shard k mod N, so N
/// runs with I = 0 .. N-1 cover the sorted list exactly once between them, each with an
/// even share.
pub fn shard<T: Clone>(items: &[T], spec: &str) -> Result<Vec<T>, DataError> {
    let bad = || DataError::Shard(spec.to_string());
    let (i, n) = spec.split_once('/').ok_or_else(bad)?;
    let i: usize = i.trim().parse().map_err(|_| bad())?;
    let n: usize = n.trim().parse().map_err(|_| bad())?;
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok(items
        .iter()
        .enumerate()
        .filter(|(k, _)| k % n == i)
        .map(|(_, p)| p.clone())
        .collect())
}
