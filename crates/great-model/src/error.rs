use great_tensor::TensorError;
use great_weights::WeightError;
use thiserror::Error;

/// Errors of building or running a GREAT-Stereo network.
#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Tensor(#[from] TensorError),
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// Input images or options the network cannot take (sizes, iteration count, ...).
    #[error("{0}")]
    Input(String),
}

pub type Result<T> = std::result::Result<T, ModelError>;
