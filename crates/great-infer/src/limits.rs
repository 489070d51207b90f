//! Bounds on the numbers a user types (a typo must not start hours of compute or spawn
//! thousands of threads) and the memory check made before a pair is computed.

use anyhow::{bail, Result};

/// The memory check reads the same figure as the Python package (great-host).
pub use great_host::mib;

/// The official evaluators run 32 iterations; far more only costs time (the GRU converges).
pub const ITERS_WARN: usize = 128;
/// Beyond this it is a typo, not a choice: 10,000 iterations are hours at KITTI size.
pub const ITERS_MAX: usize = 10_000;
/// Threads beyond this multiple of the cores only add scheduling overhead.
pub const THREADS_PER_CORE_MAX: usize = 4;

/// clap value parser for counts that must be at least 1 (`--iters`, `--threads`): reads
/// signed text so `-1` gets "must be at least 1", not clap's hint to write `-- -1`.
pub fn positive(s: &str) -> std::result::Result<usize, String> {
    match s.trim().parse::<i128>() {
        Ok(v) if v >= 1 => usize::try_from(v).map_err(|_| format!("{v} is too large")),
        Ok(v) => Err(format!("must be at least 1, got {v}")),
        Err(_) => Err(format!("expected a whole number, got {s:?}")),
    }
}

/// clap value parser for `--max-disp`: a positive multiple of 32 (the volume is halved three
/// times at 1/4 resolution).
pub fn max_disp(s: &str) -> std::result::Result<usize, String> {
    let v = positive(s)?;
    if !v.is_multiple_of(32) {
        return Err(format!(
            "must be a positive multiple of 32 (e.g. 192, the default, or {}), got {v}",
            v.div_ceil(32) * 32
        ));
    }
    Ok(v)
}

/// `--scale` beyond this enlarges the pair so much that it is a typo, not a choice.
pub const SCALE_MAX: f64 = 4.0;

/// clap value parser for `--scale`: a factor in (0, 4].
pub fn scale(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("expected a factor such as 0.5, got {s:?}"))?;
    if !(v.is_finite() && v > 0.0 && v <= SCALE_MAX) {
        return Err(format!("must be above 0 and at most {SCALE_MAX}, got {s}"));
    }
    Ok(v)
}

/// The size the network sees under `--scale s`: each side rounded to the nearest pixel.
pub fn scaled_size((h, w): (usize, usize), s: f64) -> (usize, usize) {
    if s == 1.0 {
        return (h, w);
    }
    let side = |n: usize| ((n as f64 * s).round() as usize).max(1);
    (side(h), side(w))
}

/// clap value parser for `--max-memory`: bytes with an optional K/M/G/T suffix (binary
/// units; `8G` = 8 GiB), or `unlimited` to skip the memory check.
pub fn memory_size(s: &str) -> std::result::Result<u64, String> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("unlimited") {
        return Ok(u64::MAX);
    }
    let lower = t.to_ascii_lowercase();
    let body = lower.trim_end_matches("ib").trim_end_matches('b');
    let (num, shift) = match body.chars().last() {
        Some('k') => (&body[..body.len() - 1], 10),
        Some('m') => (&body[..body.len() - 1], 20),
        Some('g') => (&body[..body.len() - 1], 30),
        Some('t') => (&body[..body.len() - 1], 40),
        _ => (body, 0),
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("expected a size such as 6G, 800M or 'unlimited', got {s:?}"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("must be a positive size, got {s:?}"));
    }
    Ok((v * (1u64 << shift) as f64).min(u64::MAX as f64) as u64)
}

/// The number of cores this process may use.
pub fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// `--threads` within `THREADS_PER_CORE_MAX` times the cores.
pub fn check_threads(n: usize) -> Result<()> {
    let max = THREADS_PER_CORE_MAX * cores();
    if n > max {
        bail!(
            "--threads {n} is far more than the {} cores here (at most {max}); leave it out to use every core",
            cores()
        );
    }
    Ok(())
}

/// `--iters`: refused beyond `ITERS_MAX`; a warning beyond `ITERS_WARN`.
pub fn check_iters(n: usize) -> Result<()> {
    if n > ITERS_MAX {
        bail!(
            "--iters {n}: more than {ITERS_MAX} GRU iterations is not a useful setting (the official evaluators use 32; each iteration is about 0.6 s at 384x1248)"
        );
    }
    if n > ITERS_WARN {
        eprintln!(
            "warning: --iters {n}: the official evaluators use 32 iterations; time grows linearly with the count"
        );
    }
    Ok(())
}

/// `--max-disp` against the image: a disparity cannot exceed the (padded) width, so a larger
/// maximum is a typo that would only grow the cost volume. The default (192) is always
/// allowed, so small images run without a flag.
pub fn check_max_disp(max_disp: usize, padded_width: usize, default: usize) -> Result<()> {
    let limit = padded_width.max(default);
    if max_disp > limit {
        bail!(
            "--max-disp {max_disp} is larger than the image ({padded_width} px wide after padding): a disparity cannot exceed the width; use at most {limit}"
        );
    }
    Ok(())
}
