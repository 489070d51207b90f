use great_tensor::TensorError;
use great_weights::{LoadReport, WeightError};
use thiserror::Error;

/// Errors of loading, building or running a GREAT-Stereo network.
#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Tensor(#[from] TensorError),
    #[error(transparent)]
    Weights(#[from] WeightError),

    // ---- which network a checkpoint holds ----
    /// The keys are far from every network's key list.
    #[error("{source_name}: the keys match no network great-infer runs ({known}); {closest} ({differences}); pass --model to check the file against one network key by key")]
    UnknownModel {
        source_name: String,
        /// The closest network and how many of its keys are there.
        closest: String,
        /// A few of its missing keys and of the file's unexpected ones.
        differences: String,
        /// Every registered network.
        known: String,
    },
    /// A network was asked for, but the keys are another's.
    #[error("{source_name}: --model {requested} given, but the checkpoint's keys are those of {detected}")]
    WrongModel {
        source_name: String,
        requested: &'static str,
        detected: &'static str,
    },
    /// Keys of the network are missing or have another shape; the report names them all.
    #[error("{source_name}: not a complete {model} checkpoint:\n{report}")]
    Incomplete {
        source_name: String,
        model: &'static str,
        report: Box<LoadReport>,
    },

    /// Input images or options the network cannot take (sizes, iteration count, ...).
    #[error("{0}")]
    Input(String),

    /// The caller asked the run to stop (see [`crate::Trace::with_cancel`]).
    #[error("cancelled")]
    Cancelled,
}

pub type Result<T> = std::result::Result<T, ModelError>;
