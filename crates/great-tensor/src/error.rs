use thiserror::Error;

/// Errors of tensor construction and shape-checked ops.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TensorError {
    /// A buffer's length does not match the product of the shape it was given.
    #[error("{op}: shape {shape:?} needs {expected} elements, found {found}")]
    DataLength {
        op: &'static str,
        shape: Vec<usize>,
        expected: usize,
        found: usize,
    },
    /// Two operands (or an operand and a parameter) disagree on shape.
    #[error("{op}: expected shape {expected}, found {found:?}")]
    ShapeMismatch {
        op: &'static str,
        expected: String,
        found: Vec<usize>,
    },
    /// A tensor of the wrong rank was passed.
    #[error("{op}: expected a rank-{expected} tensor, found shape {found:?}")]
    Rank {
        op: &'static str,
        expected: usize,
        found: Vec<usize>,
    },
    /// An axis index beyond the tensor's rank.
    #[error("{op}: axis {axis} out of range for shape {shape:?}")]
    Axis {
        op: &'static str,
        axis: usize,
        shape: Vec<usize>,
    },
    /// A parameter (kernel size, stride, split size, ...) that cannot apply to this input.
    #[error("{op}: {msg}")]
    Invalid { op: &'static str, msg: String },
}

pub type Result<T> = std::result::Result<T, TensorError>;
