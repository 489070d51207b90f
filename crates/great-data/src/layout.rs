//! Where each pair's result goes: a mirror of the input tree, or a benchmark's submission
//! layout. Two pairs never share an output ([`check_unique`]).

use crate::{DataError, Pair};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// An output layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Layout {
    /// `<out>/<path of the left image below the input root>` with the format's extension.
    Plain,
    /// KITTI submission: `<out>/disp_0/<name>.png`, uint16, disparity * 256.
    Kitti,
    /// MiddEval3 submission: `<out>/<scene>/disp0<METHOD>.pfm` and `time<METHOD>.txt`.
    Middlebury { method: String },
    /// ETH3D two-view submission: `<out>/<scene>.pfm` and `<out>/<scene>.txt` (`runtime <s>`).
    Eth3d,
}

/// The run time file a layout asks for beside the disparity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TimeFile {
    /// Middlebury: the seconds alone, e.g. `1.234`.
    Seconds(PathBuf),
    /// ETH3D: `runtime 1.234`.
    Runtime(PathBuf),
}

impl TimeFile {
    pub fn path(&self) -> &Path {
        match self {
            TimeFile::Seconds(p) | TimeFile::Runtime(p) => p,
        }
    }

    /// The file's content for a run time of `seconds`.
    pub fn content(&self, seconds: f64) -> String {
        match self {
            TimeFile::Seconds(_) => format!("{seconds:.3}\n"),
            TimeFile::Runtime(_) => format!("runtime {seconds:.3}\n"),
        }
    }
}

/// The files one pair writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairOutputs {
    pub disparity: PathBuf,
    pub time: Option<TimeFile>,
}

impl PairOutputs {
    pub fn paths(&self) -> Vec<&Path> {
        let mut v = vec![self.disparity.as_path()];
        if let Some(t) = &self.time {
            v.push(t.path());
        }
        v
    }
}

impl Layout {
    /// `plain`, `kitti`, `middlebury` or `eth3d`; `method` names the Middlebury files.
    pub fn from_name(name: &str, method: &str) -> Result<Self, DataError> {
        match name.to_ascii_lowercase().as_str() {
            "plain" => Ok(Layout::Plain),
            "kitti" => Ok(Layout::Kitti),
            "middlebury" => {
                if method.is_empty()
                    || !method
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
                {
                    return Err(DataError::Layout(format!(
                        "--method {method:?}: the Middlebury file names need a method name of letters, digits, '_' or '-'"
                    )));
                }
                Ok(Layout::Middlebury {
                    method: method.to_string(),
                })
            }
            "eth3d" => Ok(Layout::Eth3d),
            other => Err(DataError::Layout(format!(
                "unknown layout {other:?} (use plain, kitti, middlebury or eth3d)"
            ))),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Layout::Plain => "plain",
            Layout::Kitti => "kitti",
            Layout::Middlebury { .. } => "middlebury",
            Layout::Eth3d => "eth3d",
        }
    }

    /// The disparity format the layout prescribes, if any.
    pub fn required_format(&self) -> Option<&'static str> {
        match self {
            Layout::Plain => None,
            Layout::Kitti => Some("png"),
            Layout::Middlebury { .. } | Layout::Eth3d => Some("pfm"),
        }
    }

    /// The format to write: `requested` (or pfm) for plain; the layout's own otherwise,
    /// where asking for another is an error.
    pub fn format(&self, requested: Option<&str>) -> Result<String, DataError> {
        match (self.required_format(), requested) {
            (None, r) => Ok(r.unwrap_or("pfm").to_ascii_lowercase()),
            (Some(f), None) => Ok(f.to_string()),
            (Some(f), Some(r)) if r.eq_ignore_ascii_case(f) => Ok(f.to_string()),
            (Some(f), Some(r)) => Err(DataError::Layout(format!(
                "the {} layout writes .{f} files; --format {r} does not fit it",
                self.name()
            ))),
        }
    }

    /// Where `pair`'s results go under `out`, in format `ext`.
    pub fn outputs(&self, pair: &Pair, out: &Path, ext: &str) -> PairOutputs {
        match self {
            Layout::Plain => PairOutputs {
                disparity: out.join(pair.rel.with_extension(ext)),
                time: None,
            },
            Layout::Kitti => {
                let stem = pair.left.file_stem().unwrap_or_default();
                PairOutputs {
                    disparity: out
                        .join("disp_0")
                        .join(Path::new(stem).with_extension("png")),
                    time: None,
                }
            }
            Layout::Middlebury { method } => {
                let dir = out.join(&pair.scene);
                PairOutputs {
                    disparity: dir.join(format!("disp0{method}.pfm")),
                    time: Some(TimeFile::Seconds(dir.join(format!("time{method}.txt")))),
                }
            }
            Layout::Eth3d => PairOutputs {
                disparity: out.join(format!("{}.pfm", pair.scene)),
                time: Some(TimeFile::Runtime(out.join(format!("{}.txt", pair.scene)))),
            },
        }
    }
}

/// Fails when two pairs would write one file (`a.png` and `a.ppm` both to `a.pfm`, two
/// scenes of one name, ...), listing every such file and the pairs behind it.
pub fn check_unique(pairs: &[Pair], outputs: &[PairOutputs]) -> Result<(), DataError> {
    let mut by_path: BTreeMap<&Path, Vec<&Pair>> = BTreeMap::new();
    for (p, o) in pairs.iter().zip(outputs) {
        for path in o.paths() {
            by_path.entry(path).or_default().push(p);
        }
    }
    let clashes: Vec<String> = by_path
        .iter()
        .filter(|(_, ps)| ps.len() > 1)
        .map(|(out, ps)| {
            let names: Vec<String> = ps.iter().map(|p| p.rel.display().to_string()).collect();
            format!("  {} <- {}", out.display(), names.join(", "))
        })
        .collect();
    if clashes.is_empty() {
        Ok(())
    } else {
        Err(DataError::Clash {
            count: clashes.len(),
            list: clashes.join("\n"),
        })
    }
}
