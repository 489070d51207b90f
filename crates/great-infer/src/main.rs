//! great-infer: GREAT-Stereo disparity from a rectified stereo pair, on the CPU.
//!
//! `great-infer --weights great_igev.safetensors left.png right.png -o disp.pfm` runs one
//! pair; `great-infer batch` runs folders of pairs (one bad pair is reported and skipped);
//! `great-infer synth` writes synth-v1 weights for a model's key list. This binary is the
//! only place that uses anyhow: everything below it returns typed errors.

mod batch;
mod limits;
mod memory;
mod paths;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use great_model::{
    igev_optional_key, GreatIgev, IgevConfig, InputPadder, ModelKind, Trace, MIN_INPUT_SIDE,
};
use great_tensor::Tensor;
use great_weights::{synth::parse_key_list, Weights};
use indicatif::{ProgressBar, ProgressStyle};
use paths::OutputGuard;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "great-infer",
    version,
    about = "GREAT-Stereo disparity on the CPU: great-infer --weights W.safetensors LEFT RIGHT -o OUT.pfm",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Runs every pair of two folders (files with the same name in both).
    Batch(BatchArgs),
    /// Writes synth-v1 weights for a model's official key list to a safetensors file.
    Synth(SynthArgs),
    /// Converts a PyTorch .pth checkpoint to safetensors, without Python (no code in the
    /// file is run: only state dicts are read).
    Convert(ConvertArgs),
}

#[derive(Args)]
struct ConvertArgs {
    /// The .pth checkpoint (torch.save zip format, torch >= 1.6).
    input: PathBuf,
    /// The .safetensors file to write.
    output: PathBuf,
    /// Remove the `module.` prefix of a DataParallel checkpoint (great-infer strips it on
    /// load either way).
    #[arg(long)]
    strip_module: bool,
}

#[derive(Args, Clone)]
struct ModelArgs {
    /// Network; inferred from the checkpoint's keys when left out.
    #[arg(long, value_parser = ["great-igev", "great-raft", "great-selective"])]
    model: Option<String>,
    /// Weights: the authors' PyTorch .pth checkpoint (read directly, no code run), a
    /// safetensors file, or `synth:SEED` for synth-v1 synthetic weights (pipeline check
    /// only, not real depth).
    #[arg(long, short = 'w')]
    weights: Option<String>,
    /// GRU iterations.
    #[arg(long, default_value_t = 32, value_parser = limits::positive, allow_hyphen_values = true)]
    iters: usize,
    /// Maximum disparity in pixels at full resolution (a multiple of 32, at most the image
    /// width).
    #[arg(long, default_value_t = DEFAULT_MAX_DISP, value_parser = limits::max_disp, allow_hyphen_values = true)]
    max_disp: usize,
    /// Fail on checkpoint keys the model does not use (warned about otherwise).
    #[arg(long)]
    strict: bool,
    /// Worker threads (default: all cores).
    #[arg(long, value_parser = limits::positive, allow_hyphen_values = true)]
    threads: Option<usize>,
    /// Memory the run may use (e.g. 6G, 800M, or `unlimited`); by default the memory
    /// available on this machine. A pair whose estimated peak is larger is refused up front.
    #[arg(long, value_parser = limits::memory_size)]
    max_memory: Option<u64>,
    /// Print the time of each stage and the peak memory.
    #[arg(long)]
    timings: bool,
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Left image (PNG, JPEG, PPM/PGM or TIFF).
    left: Option<PathBuf>,
    /// Right image, same size as the left one.
    right: Option<PathBuf>,
    /// Output disparity: .pfm (float32), .png (KITTI uint16, disp*256), .exr or .npy.
    #[arg(long, short = 'o')]
    output: Option<PathBuf>,
    /// Also write a colour-mapped PNG preview here.
    #[arg(long)]
    preview: Option<PathBuf>,
}

#[derive(Args)]
struct BatchArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Folder of left images.
    left_dir: PathBuf,
    /// Folder of right images (matched to the left ones by file name).
    right_dir: PathBuf,
    /// Output folder (created if missing).
    #[arg(long, short = 'o')]
    out_dir: PathBuf,
    /// Output format: pfm, png, exr or npy.
    #[arg(long, default_value = "pfm", value_parser = ["pfm", "png", "exr", "npy"])]
    format: String,
}

#[derive(Args)]
struct SynthArgs {
    /// Which official key list to fill.
    #[arg(long, default_value = "great-igev", value_parser = ["great-igev", "great-raft", "great-selective"])]
    model: String,
    /// Any other key list instead (`key<TAB>[shape]<TAB>dtype` per line, like
    /// testdata/keys/*.txt).
    #[arg(long, conflicts_with = "model")]
    keys: Option<PathBuf>,
    /// synth-v1 global seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Prefix for every key, e.g. `module.` to mimic an official DataParallel checkpoint.
    #[arg(long, default_value = "")]
    prefix: String,
    /// Output safetensors file.
    #[arg(long, short = 'o')]
    output: PathBuf,
}

/// The official evaluators' maximum disparity.
const DEFAULT_MAX_DISP: usize = 192;

fn main() {
    install_signal_cleanup();
    if let Err(e) = run() {
        eprintln!("error: {}", error_message(&e));
        std::process::exit(1);
    }
}

/// On SIGINT, SIGTERM or SIGHUP: remove the temporary files of outputs not yet in place
/// (waiting for a commit in progress to finish), then die of the same signal so the caller
/// sees what happened.
fn install_signal_cleanup() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
        return;
    };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            great_io::remove_pending_files();
            let _ = signal_hook::low_level::emulate_default_handler(sig);
            std::process::exit(128 + sig);
        }
    });
}

/// The error and its causes joined by ": ", like `{:#}`, but a cause whose text the
/// message already holds is left out: several of the typed errors below print their
/// source in their own message as well, which `{:#}` would show twice.
fn error_message(e: &anyhow::Error) -> String {
    let mut msg = String::new();
    for cause in e.chain() {
        let s = cause.to_string();
        if msg.contains(&s) {
            continue;
        }
        if !msg.is_empty() {
            msg.push_str(": ");
        }
        msg.push_str(&s);
    }
    msg
}

const SUBCOMMANDS: [&str; 3] = ["batch", "synth", "convert"];

/// A first argument that is no file and looks like a misspelt subcommand (`bach`) gets its
/// own message; clap would otherwise read it as the left image and complain about the rest.
fn check_subcommand_typo(args: &[std::ffi::OsString]) -> Result<()> {
    let Some(first) = args.get(1).and_then(|a| a.to_str()) else {
        return Ok(());
    };
    if first.starts_with('-') || SUBCOMMANDS.contains(&first) || Path::new(first).exists() {
        return Ok(());
    }
    let lower = first.to_ascii_lowercase();
    if let Some(cmd) = SUBCOMMANDS
        .iter()
        .find(|c| edit_distance(&lower, c) <= 2 && Path::new(first).extension().is_none())
    {
        bail!("unknown subcommand '{first}': did you mean '{cmd}'? (no file of that name exists either; see --help)");
    }
    Ok(())
}

/// Levenshtein distance, for the subcommand hint.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

fn run() -> Result<()> {
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    check_subcommand_typo(&args)?;
    let cli = Cli::parse_from(args);
    match cli.command {
        Some(Command::Synth(a)) => synth(a),
        Some(Command::Convert(a)) => convert(a),
        Some(Command::Batch(a)) => batch(a),
        None => single(cli.run),
    }
}

/// The flags that need no file: bounds on iterations and threads, checked first.
fn check_model_args(m: &ModelArgs) -> Result<()> {
    limits::check_iters(m.iters)?;
    if let Some(n) = m.threads {
        limits::check_threads(n)?;
    }
    if m.weights.is_none() {
        bail!("no weights given: pass --weights FILE.safetensors (see README: exporting the authors' checkpoints) or --weights synth:SEED");
    }
    Ok(())
}

/// The weights file of `--weights`, unless it is `synth:SEED`.
fn weights_file(m: &ModelArgs) -> Option<&Path> {
    m.weights
        .as_deref()
        .filter(|w| !w.starts_with("synth:"))
        .map(Path::new)
}

fn init_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("cannot start the worker threads")?;
    }
    Ok(())
}

fn synth(a: SynthArgs) -> Result<()> {
    let (keys, what) = match &a.keys {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading key list {}", path.display()))?;
            let keys = parse_key_list(&text)
                .with_context(|| format!("parsing key list {}", path.display()))?;
            (keys, path.display().to_string())
        }
        None => {
            let kind = ModelKind::from_name(&a.model).context("unknown model")?;
            (
                parse_key_list(kind.key_list()).context("embedded key list")?,
                kind.to_string(),
            )
        }
    };
    let mut guard = OutputGuard::new();
    if let Some(k) = &a.keys {
        guard.input("key list", k);
    }
    guard.output("-o", &a.output)?;
    paths::check_writable_dir(&paths::parent_dir(&a.output), "-o")?;
    let bytes = great_weights::synth_file_bytes(&keys, a.seed, &a.prefix)
        .with_context(|| format!("writing synth-v1 weights to {}", a.output.display()))?;
    let mut out = great_io::StagedOutputs::new();
    out.stage(&a.output, &bytes)?;
    out.commit()?;
    eprintln!(
        "wrote {} synth-v1 tensors (seed {}) for {what} to {}",
        keys.len(),
        a.seed,
        a.output.display()
    );
    Ok(())
}

/// `great-infer convert IN.pth OUT.safetensors`: the restricted .pth reader, then the
/// tensors with their own dtypes and keys, written all-or-nothing.
fn convert(a: ConvertArgs) -> Result<()> {
    let mut guard = OutputGuard::new();
    guard.input("checkpoint", &a.input);
    guard.output("OUTPUT", &a.output)?;
    paths::check_writable_dir(&paths::parent_dir(&a.output), "OUTPUT")?;
    let bytes = std::fs::read(&a.input)
        .with_context(|| format!("reading checkpoint {}", a.input.display()))?;
    let name = a.input.display().to_string();
    let conv = great_weights::convert_pth_to_safetensors(&bytes, &name, a.strip_module)
        .with_context(|| format!("converting {name}"))?;
    drop(bytes);
    for note in &conv.notes {
        eprintln!("note: {name}: {note}");
    }
    let mut out = great_io::StagedOutputs::new();
    out.stage(&a.output, &conv.bytes)?;
    out.commit()?;
    eprintln!(
        "wrote {}: {} tensors, {} float values, dtypes {}{}",
        a.output.display(),
        conv.tensors,
        conv.float_values,
        conv.dtypes.join(", "),
        if conv.prefix_stripped {
            ", `module.` prefix removed"
        } else {
            ""
        }
    );
    Ok(())
}

/// A loaded network, ready for pairs.
struct Engine {
    kind: ModelKind,
    model: GreatIgev,
    iters: usize,
    max_disp: usize,
    max_memory: Option<u64>,
    timings: bool,
}

fn load_engine(m: &ModelArgs) -> Result<Engine> {
    init_threads(m.threads)?;
    let spec = m
        .weights
        .as_deref()
        .context("no weights given: pass --weights FILE.safetensors or --weights synth:SEED")?;
    let requested = m.model.as_deref().and_then(ModelKind::from_name);
    let t0 = Instant::now();
    let (weights, kind) = if let Some(seed) = spec.strip_prefix("synth:") {
        let seed: u64 = seed
            .parse()
            .with_context(|| format!("--weights synth:SEED needs an integer seed, got {seed:?}"))?;
        let kind = requested.unwrap_or(ModelKind::GreatIgev);
        let keys: Vec<(String, Vec<usize>)> = parse_key_list(kind.key_list())?
            .into_iter()
            .map(|(k, s, _)| (k, s))
            .collect();
        eprintln!(
            "note: synth-v1 weights (seed {seed}): the output shows the pipeline, not real depth"
        );
        (Weights::synth(&keys, seed), kind)
    } else {
        let path = Path::new(spec);
        let w = Weights::from_file(path)
            .with_context(|| format!("loading weights {}", path.display()))?;
        for note in w.notes() {
            eprintln!("note: {}: {note}", path.display());
        }
        let detected = ModelKind::detect(w.keys());
        let kind = match (requested, detected) {
            (Some(r), Some(d)) if r != d => bail!("{}: --model {r} given, but the checkpoint's keys are those of {d}", path.display()),
            (Some(r), _) => r,
            (None, Some(d)) => d,
            (None, None) => bail!(
                "{}: the keys match no GREAT-Stereo model (is this a GREAT-IGEV/-RAFT/-Selective checkpoint?); pass --model to see which keys are missing",
                path.display()
            ),
        };
        (w, kind)
    };
    if kind != ModelKind::GreatIgev {
        bail!(
            "{}: this is a {kind} checkpoint; {kind} is recognised but not supported yet, only great-igev runs in this version",
            weights.source()
        );
    }
    let expected: Vec<(String, Vec<usize>)> = parse_key_list(kind.key_list())?
        .into_iter()
        .filter(|(k, _, _)| !igev_optional_key(k))
        .map(|(k, s, _)| (k, s))
        .collect();
    let pre = weights.missing_keys_for(&expected);
    if !pre.is_ok() {
        bail!(
            "{}: not a complete {kind} checkpoint:\n{pre}",
            weights.source()
        );
    }
    let cfg = IgevConfig {
        max_disp: m.max_disp,
        ..IgevConfig::default()
    };
    let model = GreatIgev::load(&weights, cfg)
        .with_context(|| format!("building {kind} from {}", weights.source()))?;
    let report = weights.report(&igev_optional_key);
    report
        .check(m.strict)
        .with_context(|| format!("{}: load report:\n{report}", weights.source()))?;
    if !report.unused.is_empty() {
        eprintln!(
            "warning: {} checkpoint keys are not used by {kind} (use --strict to fail):\n{report}",
            report.unused.len()
        );
    }
    if m.timings {
        eprintln!("loaded {kind} in {:.2} s", t0.elapsed().as_secs_f64());
    }
    Ok(Engine {
        kind,
        model,
        iters: m.iters,
        max_disp: m.max_disp,
        max_memory: m.max_memory,
        timings: m.timings,
    })
}

/// A decoded stereo pair, checked for the network before any compute.
struct InputPair {
    left: Tensor,
    right: Tensor,
    /// (height, width)
    size: (usize, usize),
}

/// Reads both images and checks what can be checked without the weights: equal sizes, the
/// minimum size, and `--max-disp` against the width.
fn read_pair(left: &Path, right: &Path, max_disp: usize) -> Result<InputPair> {
    let l = great_io::read_image(left)?;
    let r = great_io::read_image(right)?;
    let (_, _, h, w) = l.dims4("left image")?;
    let (_, _, rh, rw) = r.dims4("right image")?;
    if (h, w) != (rh, rw) {
        bail!(
            "{} is {w}x{h} but {} is {rw}x{rh}: a stereo pair must have equal sizes",
            left.display(),
            right.display()
        );
    }
    if h < MIN_INPUT_SIDE || w < MIN_INPUT_SIDE {
        bail!(
            "{} / {}: images of {w}x{h} are too small: at least {MIN_INPUT_SIDE}x{MIN_INPUT_SIDE} pixels are needed",
            left.display(),
            right.display()
        );
    }
    let (_, padded_w) = InputPadder::new(h, w, 32).padded();
    limits::check_max_disp(max_disp, padded_w, DEFAULT_MAX_DISP)
        .with_context(|| format!("{} / {}", left.display(), right.display()))?;
    Ok(InputPair {
        left: l,
        right: r,
        size: (h, w),
    })
}

impl Engine {
    /// Refuses a pair whose estimated peak memory exceeds what the run may use.
    fn estimate(&self, pair: &InputPair) -> u64 {
        let (h, w) = pair.size;
        great_model::estimate_peak_bytes(self.kind, h, w, self.max_disp)
    }

    fn check_memory(&self, pair: &InputPair) -> Result<()> {
        let (h, w) = pair.size;
        let need = self.estimate(pair);
        let (limit, whose) = match self.max_memory {
            Some(m) => (Some(m), "--max-memory"),
            None => (limits::available_memory(), "available memory"),
        };
        if let Some(limit) = limit {
            if need > limit {
                bail!(
                    "{w}x{h} with {} and --max-disp {} needs about {} at its peak, more than the {} {whose}; use smaller images, or --max-memory SIZE if you know more is available",
                    self.kind,
                    self.max_disp,
                    limits::mib(need),
                    limits::mib(limit)
                );
            }
        }
        Ok(())
    }

    /// Runs the network on a checked pair; returns the disparity map `[H, W]`.
    fn infer(&self, pair: &InputPair, names: (&Path, &Path)) -> Result<Tensor> {
        self.check_memory(pair)?;
        let mut trace = if self.timings {
            Trace::timed()
        } else {
            Trace::off()
        };
        let t0 = Instant::now();
        let out = self
            .model
            .infer(&pair.left, &pair.right, self.iters, &mut trace)
            .with_context(|| format!("running on {} / {}", names.0.display(), names.1.display()))?;
        let disp = squeeze_map(out.disparity)?;
        if self.timings {
            for (stage, d) in trace.laps() {
                eprintln!("  {stage:<18} {:8.3} s", d.as_secs_f64());
            }
            eprintln!("  {:<18} {:8.3} s", "total", t0.elapsed().as_secs_f64());
            match memory::peak_rss_bytes() {
                Some(b) => eprintln!(
                    "  peak memory        {:8.1} MiB (estimated {:.1} MiB)",
                    b as f64 / (1024.0 * 1024.0),
                    self.estimate(pair) as f64 / (1024.0 * 1024.0)
                ),
                None => eprintln!("  peak memory        unavailable on this platform"),
            }
        }
        Ok(disp)
    }
}

/// Writes the disparity (and the preview) all or nothing: both are encoded, staged and then
/// renamed into place together, so a failure leaves every earlier file as it was.
fn write_outputs(out: &Path, preview: Option<&Path>, disp: &Tensor) -> Result<()> {
    let mut staged = great_io::StagedOutputs::new();
    staged.stage(out, &great_io::encode_disparity(out, disp)?)?;
    if let Some(p) = preview {
        staged.stage(p, &great_io::encode_preview_png(p, disp, None)?)?;
    }
    // A test hook: hold the staged temporaries for a while so a test can interrupt the
    // process exactly here and check that nothing is left behind.
    if let Some(ms) = std::env::var("GREAT_INFER_TEST_PAUSE_BEFORE_COMMIT_MS")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
    {
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
    staged.commit()?;
    Ok(())
}

fn squeeze_map(t: Tensor) -> Result<Tensor> {
    let (_, _, h, w) = t.dims4("disparity")?;
    Ok(t.reshape(&[h, w])?)
}

/// A note for maps a newcomer may take for a failure: KITTI PNG stores disparities <= 0 as 0
/// (invalid), and synth-v1 weights give mostly negative values.
fn note_non_positive(out: &Path, disp: &Tensor) {
    let n = disp
        .data()
        .iter()
        .filter(|&&d| d <= 0.0 || d.is_nan())
        .count();
    if n == 0 {
        return;
    }
    let pct = 100.0 * n as f64 / disp.data().len().max(1) as f64;
    let kitti = matches!(
        great_io::DisparityFormat::from_path(out),
        Ok(great_io::DisparityFormat::KittiPng)
    );
    if kitti {
        eprintln!("note: {pct:.1}% of the pixels have disparity <= 0, stored as 0 (= invalid) in the KITTI PNG {}", out.display());
    } else if pct >= 50.0 {
        eprintln!("note: {pct:.1}% of the pixels have disparity <= 0 (synth-v1 weights give such maps; real checkpoints give positive disparities)");
    }
}

fn single(a: RunArgs) -> Result<()> {
    let (Some(left), Some(right)) = (a.left.as_ref(), a.right.as_ref()) else {
        bail!("need LEFT and RIGHT images (see --help)");
    };
    let out = a
        .output
        .as_ref()
        .context("need an output file: -o disp.pfm")?;
    check_model_args(&a.model)?;
    // Every output is checked before any work: format, not an input, not twice, a folder
    // that exists and takes files.
    great_io::DisparityFormat::from_path(out)?;
    let mut guard = OutputGuard::new();
    guard.input("left image", left);
    guard.input("right image", right);
    if let Some(w) = weights_file(&a.model) {
        guard.input("weights file", w);
    }
    guard.output("-o", out)?;
    paths::check_writable_dir(&paths::parent_dir(out), "-o")?;
    if let Some(p) = &a.preview {
        check_preview_extension(p)?;
        guard.output("--preview", p)?;
        paths::check_writable_dir(&paths::parent_dir(p), "--preview")?;
    }
    let pair = read_pair(left, right, a.model.max_disp)?;
    let engine = load_engine(&a.model)?;
    let disp = engine.infer(&pair, (left, right))?;
    write_outputs(out, a.preview.as_deref(), &disp)?;
    note_non_positive(out, &disp);
    eprintln!("wrote {}", out.display());
    if let Some(p) = &a.preview {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn check_preview_extension(p: &Path) -> Result<()> {
    let png = p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !png {
        bail!(
            "--preview {}: the preview is a PNG image; name it *.png",
            p.display()
        );
    }
    Ok(())
}

fn batch(a: BatchArgs) -> Result<()> {
    check_model_args(&a.model)?;
    // The folders and every pair's output are checked before the weights are read.
    let plan = batch::plan(&a.left_dir, &a.right_dir, &a.out_dir, &a.format)?;
    let mut guard = OutputGuard::new();
    for p in &plan.pairs {
        guard.input("left image", &p.left);
        guard.input("right image", &p.right);
    }
    if let Some(w) = weights_file(&a.model) {
        guard.input("weights file", w);
    }
    for p in &plan.pairs {
        guard.output("output", &p.out)?;
    }
    paths::check_creatable_dir(&a.out_dir, "-o")?;
    for f in &plan.not_images {
        eprintln!(
            "note: skipping {} (not an image: {})",
            f.display(),
            batch::IMAGE_EXTENSIONS.join(", ")
        );
    }
    let engine = load_engine(&a.model)?;
    let bar = ProgressBar::new(plan.pairs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} pairs, {elapsed} elapsed, eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut failed = Vec::new();
    for p in &plan.pairs {
        let res = (|| -> Result<()> {
            let pair = read_pair(&p.left, &p.right, engine.max_disp)?;
            let disp = engine.infer(&pair, (&p.left, &p.right))?;
            // Created only now that there is something to write.
            std::fs::create_dir_all(&a.out_dir)
                .with_context(|| format!("creating {}", a.out_dir.display()))?;
            write_outputs(&p.out, None, &disp)
        })();
        if let Err(e) = res {
            // Not bar.println: that prints nothing when stderr is not a terminal (logs, CI).
            let msg = error_message(&e);
            let name = p.left.display().to_string();
            let line = if msg.contains(&name) {
                format!("error: {msg}")
            } else {
                format!("error: {name}: {msg}")
            };
            bar.suspend(|| eprintln!("{line}"));
            failed.push(p.left.clone());
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let total = plan.pairs.len();
    let ok = total - failed.len();
    eprintln!("{ok} of {total} pairs written to {}", a.out_dir.display());
    let one_sided = |names: &[String], here: &Path, there: &Path| {
        if !names.is_empty() {
            eprintln!(
                "not run: {} image(s) of {} have no namesake in {}: {}",
                names.len(),
                here.display(),
                there.display(),
                names.join(", ")
            );
        }
    };
    one_sided(&plan.left_only, &a.left_dir, &a.right_dir);
    one_sided(&plan.right_only, &a.right_dir, &a.left_dir);
    if !plan.not_images.is_empty() {
        eprintln!(
            "skipped: {} file(s) that are not images",
            plan.not_images.len()
        );
    }
    let unpaired = plan.left_only.len() + plan.right_only.len();
    match (failed.len(), unpaired) {
        (0, 0) => {}
        (0, u) => bail!("{u} image(s) had no partner and were not run (listed above)"),
        (f, 0) => bail!("{f} of {total} pairs failed"),
        (f, u) => bail!("{f} of {total} pairs failed, and {u} image(s) had no partner"),
    }
    Ok(())
}
