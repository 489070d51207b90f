//! great-tensor: the tensor type every other great-infer crate speaks.
//!
//! A [`Tensor`] is a contiguous, row-major f32 buffer with a shape (NCHW for images,
//! NCDHW for cost volumes). Every op that can see a user-controlled shape returns a
//! typed [`TensorError`] instead of panicking. The ops here are the cheap, memory-bound
//! ones (element-wise, reductions, norms, pooling, resizing, layout); the compute-bound
//! ones (GEMM, convolutions, attention cores, sampling) live in `great-kernels`.
//!
//! Each op is written once, plainly; where that plain version is also the hot path it is
//! parallelised with rayon over independent output planes, which keeps results
//! bit-identical for any thread count.

mod error;
mod tensor;

pub mod ops;

pub use error::{Result, TensorError};
pub use tensor::{limit_spare_buffers, release_spare_buffers, BandReuse, BufferReuse, Tensor};

#[cfg(feature = "testing")]
pub mod testing;
