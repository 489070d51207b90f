//! great-kernels (in progress).
