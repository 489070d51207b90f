use std::path::PathBuf;

/// What can go wrong turning a disparity map into 3-D.
#[derive(Debug, thiserror::Error)]
pub enum DepthError {
    #[error("{}: cannot read calibration: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The file's format was recognised but a value is missing or wrong.
    #[error("{}: {format} calibration: {msg}", path.display())]
    Calib {
        path: PathBuf,
        format: &'static str,
        msg: String,
    },

    /// No known calibration format.
    #[error("{}: not a calibration file we know (expected Middlebury calib.txt with cam0= / baseline=, KITTI calib_cam_to_cam.txt with P_rect_02: / P_rect_03:, or one line `fx cx cy baseline`)", path.display())]
    UnknownFormat { path: PathBuf },

    /// The calibration is for images of another size.
    #[error("{}: the calibration is for {cw}x{ch} images but the images are {w}x{h}", path.display())]
    SizeMismatch {
        path: PathBuf,
        cw: usize,
        ch: usize,
        w: usize,
        h: usize,
    },

    #[error("{what}: expected {expected:?}, got {found:?}")]
    Shape {
        what: &'static str,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
}
