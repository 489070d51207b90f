//! great-fuzz: mutation fuzzing, on the stable toolchain, of every great-infer reader that
//! takes a user's file.
//!
//! cargo-fuzz needs nightly; this crate needs nothing but std. Each [`Target`] is one reader
//! as the binary calls it (safetensors and `.pth` through `WeightFile::from_bytes`, the
//! `.pth` pickle on its own inside a well-formed archive, PFM, the image decoders through
//! `great_io::decode_image`, the key lists). Inputs are the committed fixtures and small
//! files made here, mutated by bit flips, interesting bytes, length-field edits (2^31,
//! 2^32-1, 2^60, ...), number edits in text headers, truncations, deletions, duplications
//! and splices of two inputs; mutants a reader accepts join the corpus. Every input runs
//! under `catch_unwind` (a panic is a finding), a watchdog (an input running past the hang
//! limit aborts the run, saving the input first) and, where the binary installs
//! [`alloc::Tracking`], an allocation check: the peak of live bytes during one input may
//! not exceed the target's budget ([`Target::budget`], a small multiple of the input's
//! size). `tests/smoke.rs` runs it briefly in CI; `cargo run --release -p great-fuzz` runs
//! it long (docs/fuzzing.md has the figures).

pub mod alloc;
mod mutate;
mod seeds;

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub use mutate::Rng;

/// One reader of user files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// `WeightFile::from_bytes` on safetensors-like bytes.
    Safetensors,
    /// `WeightFile::from_bytes` (then `convert_pth_to_safetensors` when it reads) on whole
    /// `.pth` archives, mutated as bytes.
    Pth,
    /// `read_pth` on a well-formed torch-layout archive whose `data.pkl` is mutated: the
    /// restricted unpickler and the state-dict walk, past the zip checksums.
    Pickle,
    /// `great_io::decode_pfm`.
    Pfm,
    /// `great_io::decode_image` (PNG, JPEG, TIFF, PNM).
    Image,
    /// `great_weights::synth::parse_key_list`.
    KeyList,
}

impl Target {
    pub const ALL: [Target; 6] = [
        Target::Safetensors,
        Target::Pth,
        Target::Pickle,
        Target::Pfm,
        Target::Image,
        Target::KeyList,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Target::Safetensors => "safetensors",
            Target::Pth => "pth",
            Target::Pickle => "pickle",
            Target::Pfm => "pfm",
            Target::Image => "image",
            Target::KeyList => "keylist",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == s)
    }

    /// The most bytes one input of `len` bytes may have live at once (above what was live
    /// before it). Each is a small multiple of the input, from what the reader must hold:
    /// - safetensors: the bytes as f32 (x2 for f16) and the parsed header: 16x;
    /// - pth / pickle: tensors up to `MAX_EXPANSION` (4x) the file, as f32 (x2 for f16),
    ///   plus the zip directory and the pickle's value arena (about 40 bytes per opcode
    ///   byte): 64x;
    /// - pfm: the values twice (file order, then planar): 8x;
    /// - image: `decode_image`'s decoder limit (`MAX_DECODE_RATIO` x the file) and the f32
    ///   planes (12 bytes per pixel): 16 x that limit;
    /// - keylist: one entry per line: 32x.
    ///
    /// Plus 1 MiB for fixed costs (tables, small buffers).
    pub fn budget(self, len: usize) -> usize {
        let mib = 1 << 20;
        match self {
            Target::Safetensors => 16 * len + mib,
            Target::Pth | Target::Pickle => 64 * len + mib,
            Target::Pfm => 8 * len + mib,
            Target::Image => 16 * (great_io::MAX_DECODE_RATIO as usize * len + mib),
            Target::KeyList => 32 * len + mib,
        }
    }

    /// Runs the reader; `true` when it accepted the input.
    pub fn run(self, input: &[u8]) -> bool {
        match self {
            Target::Safetensors => great_weights::WeightFile::from_bytes(input, "fuzz").is_ok(),
            Target::Pth => {
                let ok = great_weights::WeightFile::from_bytes(input, "fuzz.pth").is_ok();
                if ok {
                    let _ = great_weights::convert_pth_to_safetensors(input, "fuzz.pth", true);
                }
                ok
            }
            Target::Pickle => great_weights::read_pth(input).is_ok(),
            Target::Pfm => great_io::decode_pfm(input).is_ok(),
            Target::Image => great_io::decode_image(input, Path::new("fuzz")).is_ok(),
            Target::KeyList => match std::str::from_utf8(input) {
                Ok(text) => great_weights::synth::parse_key_list(text).is_ok(),
                Err(_) => false,
            },
        }
    }
}

/// What one fuzz run is told.
#[derive(Debug, Clone)]
pub struct Config {
    pub targets: Vec<Target>,
    /// Time for each target.
    pub per_target: Duration,
    pub seed: u64,
    /// An input running longer than this is a hang: the run saves it and aborts.
    pub hang_limit: Duration,
    /// An input running longer than this is reported as slow (a finding).
    pub slow_limit: Duration,
    /// Mutants are cut to this length.
    pub max_len: usize,
    /// Where findings (and a hanging input) are written; none: kept in memory only.
    pub save_dir: Option<PathBuf>,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            targets: Target::ALL.to_vec(),
            per_target: Duration::from_secs(4),
            seed: 0x6752_4541_5446_555a,
            hang_limit: Duration::from_secs(20),
            slow_limit: Duration::from_secs(2),
            max_len: 1 << 20,
            save_dir: None,
        }
    }
}

/// A problem an input revealed.
#[derive(Debug, Clone)]
pub struct Finding {
    pub target: Target,
    /// `panic`, `slow` or `alloc`.
    pub kind: &'static str,
    pub detail: String,
    pub input: Vec<u8>,
    /// Where it was saved, if a save folder was given.
    pub saved: Option<PathBuf>,
}

/// The figures of one target's run.
#[derive(Debug, Clone)]
pub struct Stats {
    pub target: Target,
    pub inputs: u64,
    /// Inputs the reader accepted (the rest it refused with an error).
    pub accepted: u64,
    pub seconds: f64,
    pub corpus: usize,
    /// The slowest input, in milliseconds.
    pub slowest_ms: f64,
    /// The largest (peak live bytes) / (input bytes) seen; 0 when tracking is off.
    pub worst_alloc_ratio: f64,
    /// The largest peak of live bytes one input caused.
    pub worst_alloc_bytes: usize,
    pub findings: Vec<Finding>,
}

thread_local! {
    static PANIC_MSG: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// Runs every target of `cfg` for its time slice, one after the other.
pub fn fuzz(cfg: &Config) -> Vec<Stats> {
    let tracking = alloc::installed();
    // Panics are findings, not noise: record the message and location quietly.
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        PANIC_MSG.with(|m| *m.borrow_mut() = Some(format!("{msg}{at}")));
    }));

    // The watchdog: an input that runs past the hang limit is saved and the run aborted
    // (a stuck reader cannot be interrupted from outside its thread).
    let started = Arc::new(AtomicU64::new(0));
    let active = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let current: Arc<Mutex<(Target, Vec<u8>)>> = Arc::new(Mutex::new((Target::Pfm, Vec::new())));
    let epoch = Instant::now();
    let watchdog = {
        let (started, active, done, current) = (
            started.clone(),
            active.clone(),
            done.clone(),
            current.clone(),
        );
        let (limit, save_dir) = (cfg.hang_limit, cfg.save_dir.clone());
        std::thread::spawn(move || {
            while !done.load(Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
                let now = epoch.elapsed().as_nanos() as u64;
                if active.load(Relaxed)
                    && now.saturating_sub(started.load(Relaxed)) > limit.as_nanos() as u64
                {
                    let (target, input) = current
                        .lock()
                        .map(|c| c.clone())
                        .unwrap_or((Target::Pfm, Vec::new()));
                    let saved = save(&save_dir, target, "hang", &input);
                    eprintln!(
                        "great-fuzz: HANG: a {}-byte {} input ran longer than {:?}{}",
                        input.len(),
                        target.name(),
                        limit,
                        saved
                            .map(|p| format!(", saved to {}", p.display()))
                            .unwrap_or_default()
                    );
                    std::process::abort();
                }
            }
        })
    };

    let mut rng = Rng::new(cfg.seed);
    let mut all = Vec::new();
    for &target in &cfg.targets {
        let mut corpus = seeds::seeds(target);
        let seed_count = corpus.len();
        let mut st = Stats {
            target,
            inputs: 0,
            accepted: 0,
            seconds: 0.0,
            corpus: 0,
            slowest_ms: 0.0,
            worst_alloc_ratio: 0.0,
            worst_alloc_bytes: 0,
            findings: Vec::new(),
        };
        let t0 = Instant::now();
        let mut round = 0u64;
        while t0.elapsed() < cfg.per_target {
            // Every seed once as it is, then mutants.
            let input = if (round as usize) < seed_count {
                corpus[round as usize].clone()
            } else {
                let i = rng.below(corpus.len());
                let other = corpus[rng.below(corpus.len())].clone();
                let mut m = corpus[i].clone();
                mutate::mutate(&mut m, &other, &mut rng, cfg.max_len);
                m
            };
            round += 1;
            // The pickle target mutates data.pkl alone and reads it inside an archive.
            let bytes = if target == Target::Pickle {
                seeds::pickle_archive(&input)
            } else {
                input.clone()
            };
            if let Ok(mut c) = current.lock() {
                c.0 = target;
                c.1.clear();
                c.1.extend_from_slice(&bytes);
            }
            let base = alloc::reset();
            started.store(epoch.elapsed().as_nanos() as u64, Relaxed);
            active.store(true, Relaxed);
            let t = Instant::now();
            let r = std::panic::catch_unwind(AssertUnwindSafe(|| target.run(&bytes)));
            let dt = t.elapsed();
            active.store(false, Relaxed);
            let extra = alloc::peak().saturating_sub(base);
            st.inputs += 1;
            st.slowest_ms = st.slowest_ms.max(dt.as_secs_f64() * 1e3);
            if tracking {
                st.worst_alloc_bytes = st.worst_alloc_bytes.max(extra);
                st.worst_alloc_ratio = st
                    .worst_alloc_ratio
                    .max(extra as f64 / bytes.len().max(1) as f64);
            }
            let mut finding = |kind: &'static str, detail: String| {
                if st.findings.iter().filter(|f| f.kind == kind).count() < 20 {
                    let saved = save(&cfg.save_dir, target, kind, &bytes);
                    st.findings.push(Finding {
                        target,
                        kind,
                        detail,
                        input: bytes.clone(),
                        saved,
                    });
                }
            };
            match r {
                Ok(true) => {
                    st.accepted += 1;
                    if round as usize > seed_count && corpus.len() < 512 {
                        corpus.push(input);
                    }
                }
                Ok(false) => {}
                Err(_) => {
                    let msg = PANIC_MSG
                        .with(|m| m.borrow_mut().take())
                        .unwrap_or_default();
                    finding("panic", msg);
                }
            }
            if dt > cfg.slow_limit {
                finding("slow", format!("{:.2} s", dt.as_secs_f64()));
            }
            if tracking && extra > target.budget(bytes.len()) {
                finding(
                    "alloc",
                    format!(
                        "{extra} bytes live for a {}-byte input (budget {}, largest request {})",
                        bytes.len(),
                        target.budget(bytes.len()),
                        alloc::largest()
                    ),
                );
            }
        }
        st.seconds = t0.elapsed().as_secs_f64();
        st.corpus = corpus.len();
        all.push(st);
    }
    done.store(true, Relaxed);
    let _ = watchdog.join();
    std::panic::set_hook(previous);
    all
}

/// Runs one input as the fuzzer does (catching a panic, measuring the allocation peak when
/// tracking is installed): `Ok(accepted)`, or `Err` describing a panic or an allocation
/// over the target's budget. For regression inputs (tests/regressions.rs).
pub fn check_one(target: Target, bytes: &[u8]) -> Result<bool, String> {
    let base = alloc::reset();
    let r = std::panic::catch_unwind(AssertUnwindSafe(|| target.run(bytes)));
    let extra = alloc::peak().saturating_sub(base);
    let accepted = r.map_err(|p| {
        p.downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".into())
    })?;
    if extra > target.budget(bytes.len()) {
        return Err(format!(
            "{extra} bytes live for a {}-byte input (budget {})",
            bytes.len(),
            target.budget(bytes.len())
        ));
    }
    Ok(accepted)
}

fn save(dir: &Option<PathBuf>, target: Target, kind: &str, input: &[u8]) -> Option<PathBuf> {
    let dir = dir.as_ref()?;
    std::fs::create_dir_all(dir).ok()?;
    let h = input.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    });
    let p = dir.join(format!("{}-{kind}-{h:016x}.bin", target.name()));
    std::fs::write(&p, input).ok()?;
    Some(p)
}

/// The figures as a Markdown table (what docs/fuzzing.md quotes).
pub fn table(stats: &[Stats], tracking: bool) -> String {
    let mut s = String::from(
        "| target | inputs | accepted | seconds | inputs/s | corpus | slowest (ms) | worst alloc / input | findings |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for st in stats {
        let alloc = if tracking {
            format!(
                "{:.1}x ({:.1} MiB)",
                st.worst_alloc_ratio,
                st.worst_alloc_bytes as f64 / (1 << 20) as f64
            )
        } else {
            "off".into()
        };
        s.push_str(&format!(
            "| {} | {} | {} | {:.0} | {:.0} | {} | {:.1} | {} | {} |\n",
            st.target.name(),
            st.inputs,
            st.accepted,
            st.seconds,
            st.inputs as f64 / st.seconds.max(1e-9),
            st.corpus,
            st.slowest_ms,
            alloc,
            st.findings.len()
        ));
    }
    s
}

/// The repository's testdata folder.
pub fn testdata() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../testdata")
}
