//! great-weights (in progress).
