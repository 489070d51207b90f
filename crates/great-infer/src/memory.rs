//! This process's memory: the huge-page allocator, peak resident size and its reset live in
//! great-host, which the Python package shares, so both run with the same allocator.

pub use great_host::{configure_allocator, peak_rss_bytes, reset_peak_rss, HugePageHint};
