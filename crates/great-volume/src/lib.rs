//! great-volume (in progress).
