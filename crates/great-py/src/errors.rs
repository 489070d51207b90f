//! Which Python exception each library error becomes. The message is always the library's
//! own text, the one the CLI prints after `error:`.
//!
//! - a missing file: `FileNotFoundError` (the message names the path);
//! - a file that cannot be read or written: `OSError`;
//! - a bad checkpoint (unknown network, missing or mis-shaped keys, corrupt file, NaN
//!   weights, unused keys under `strict`): `great_infer.WeightsError`;
//! - bad inputs or options (shapes, dtypes, sizes, iterations, max_disp, a malformed
//!   disparity file, an unknown extension): `ValueError`;
//! - anything else (an internal error): `great_infer.Error`, the base of `WeightsError`.

use great_io::IoError;
use great_model::ModelError;
use great_weights::WeightError;
use pyo3::exceptions::{
    PyException, PyFileNotFoundError, PyKeyboardInterrupt, PyOSError, PyValueError,
};
use pyo3::PyErr;

pyo3::create_exception!(
    great_infer,
    Error,
    PyException,
    "Base of great_infer's own errors."
);
pyo3::create_exception!(
    great_infer,
    WeightsError,
    Error,
    "A checkpoint great_infer cannot load: unknown network, missing or mis-shaped keys, a corrupt file, non-finite weights, unused keys with strict=True."
);

pub fn weights(e: WeightError) -> PyErr {
    let msg = e.to_string();
    match e {
        WeightError::NotFound { .. } => PyFileNotFoundError::new_err(msg),
        WeightError::Read { .. } => PyOSError::new_err(msg),
        _ => WeightsError::new_err(msg),
    }
}

pub fn model(e: ModelError) -> PyErr {
    let msg = e.to_string();
    match e {
        ModelError::Weights(w) => weights(w),
        ModelError::UnknownModel { .. }
        | ModelError::WrongModel { .. }
        | ModelError::Incomplete { .. } => WeightsError::new_err(msg),
        ModelError::Input(_) => PyValueError::new_err(msg),
        ModelError::Cancelled => PyKeyboardInterrupt::new_err("the run was cancelled"),
        // Tensor shape errors inside a network are bugs, not user errors.
        _ => Error::new_err(msg),
    }
}

pub fn io(e: IoError) -> PyErr {
    let msg = e.to_string();
    match e {
        IoError::NotFound { .. } => PyFileNotFoundError::new_err(msg),
        IoError::Read { .. } | IoError::Write { .. } => PyOSError::new_err(msg),
        _ => PyValueError::new_err(msg),
    }
}

/// Bad arguments (iterations, threads, max_disp, arrays).
pub fn value(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

pub fn internal(msg: impl Into<String>) -> PyErr {
    Error::new_err(msg.into())
}
