//! great-model (in progress).
