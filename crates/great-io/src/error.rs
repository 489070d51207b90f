use std::path::PathBuf;
use thiserror::Error;

/// Everything that can go wrong reading an image or writing a disparity map.
///
/// Every variant names the file, because the binary reports these straight to the user and
/// "no such file" without the name is useless when two images and an output are in play.
#[derive(Debug, Error)]
pub enum IoError {
    /// The input file does not exist.
    #[error("{}: no such file", path.display())]
    NotFound { path: PathBuf },

    /// The file exists but could not be read (permissions, a directory, an I/O error).
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },

    /// The bytes are not in any image format we decode.
    #[error("{}: not an image (expected PNG, JPEG, TIFF or PNM)", path.display())]
    NotAnImage { path: PathBuf },

    /// The format was recognised but decoding failed (truncated or corrupt data).
    #[error("{}: cannot decode image: {msg}", path.display())]
    Decode { path: PathBuf, msg: String },

    /// A well-formed file that this crate does not handle (e.g. zero-sized image, 3-channel PFM
    /// where one channel is needed).
    #[error("{}: unsupported content: {msg}", path.display())]
    Unsupported { path: PathBuf, msg: String },

    /// A PFM/NPY file whose header or length is wrong.
    #[error("{}: malformed {format} file: {msg}", path.display())]
    Malformed {
        path: PathBuf,
        format: &'static str,
        msg: String,
    },

    /// The output extension selects no writer.
    #[error("{}: unsupported output extension {ext:?} (use .pfm, .png, .exr or .npy)", path.display())]
    UnsupportedExtension { path: PathBuf, ext: String },

    /// The tensor handed to a writer is not a single [H, W] map.
    #[error("{}: cannot write a tensor of shape {shape:?}: {msg}", path.display())]
    Shape {
        path: PathBuf,
        shape: Vec<usize>,
        msg: String,
    },

    /// Encoding into the output format failed before anything was written.
    #[error("{}: cannot encode {format}: {msg}", path.display())]
    Encode {
        path: PathBuf,
        format: &'static str,
        msg: String,
    },

    /// Creating, writing or renaming the output failed; no output file was left behind.
    #[error("{}: cannot write: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl IoError {
    /// The file the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            IoError::NotFound { path }
            | IoError::Read { path, .. }
            | IoError::NotAnImage { path }
            | IoError::Decode { path, .. }
            | IoError::Unsupported { path, .. }
            | IoError::Malformed { path, .. }
            | IoError::UnsupportedExtension { path, .. }
            | IoError::Shape { path, .. }
            | IoError::Encode { path, .. }
            | IoError::Write { path, .. } => path,
        }
    }
}
