use std::path::PathBuf;

/// What can go wrong finding pairs, planning outputs or scoring results. Every variant
/// names the file, folder or pattern involved.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{what} {} does not exist", path.display())]
    Missing { what: &'static str, path: PathBuf },

    #[error("{what} {} is not a folder", path.display())]
    NotAFolder { what: &'static str, path: PathBuf },

    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("bad glob pattern {pattern:?}: {msg}")]
    Pattern { pattern: String, msg: String },

    #[error("{side} glob {pattern:?} matches no file")]
    EmptyGlob { side: &'static str, pattern: String },

    #[error("the left glob matches {left} files but the right glob {right}: pairs are taken in sorted order, so the counts must be equal ({left_pattern:?} vs {right_pattern:?})")]
    CountMismatch {
        left: usize,
        right: usize,
        left_pattern: String,
        right_pattern: String,
    },

    #[error("no pairs: {0}")]
    NoPairs(String),

    #[error("unknown data set {0:?} (known: kitti2015, kitti2012, middlebury, eth3d, sceneflow)")]
    UnknownDataset(String),

    #[error("{dataset} has no split {split:?} (known: {known})")]
    UnknownSplit {
        dataset: &'static str,
        split: String,
        known: String,
    },

    #[error("{0}")]
    Layout(String),

    #[error("{count} output file(s) would be written by more than one pair:\n{list}")]
    Clash { count: usize, list: String },

    #[error("bad --shard {0:?}: expected I/N with 0 <= I < N, e.g. 0/4")]
    Shard(String),

    #[error(transparent)]
    Io(#[from] great_io::IoError),

    #[error("{pred} is {pw}x{ph} but the ground truth {gt} is {gw}x{gh}", pred = pred.display(), gt = gt.display())]
    SizeMismatch {
        pred: PathBuf,
        gt: PathBuf,
        pw: usize,
        ph: usize,
        gw: usize,
        gh: usize,
    },
}
