//! great-io (in progress).
