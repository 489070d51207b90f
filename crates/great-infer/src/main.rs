//! great-infer: GREAT-Stereo disparity from a rectified stereo pair, on the CPU.
//!
//! `great-infer --weights great_igev.safetensors left.png right.png -o disp.pfm` runs one
//! pair; `great-infer batch` runs folders of pairs (one bad pair is reported and skipped);
//! `great-infer synth` writes synth-v1 weights for a model's key list. This binary is the
//! only place that uses anyhow: everything below it returns typed errors.

mod batch;
mod compare;
mod eval;
mod limits;
mod memory;
mod paths;
mod products;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use great_model::{
    InputPadder, LoadOptions, MemoryPlan, ModelKind, RunConfig, StereoModel, Trace, MIN_INPUT_SIDE,
};
use great_tensor::Tensor;
use great_weights::{synth::parse_key_list, Weights};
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
    /// Runs many pairs: two folders (same file names), two globs (-l/-r, paired in sorted
    /// order) or a benchmark's folder structure (--dataset NAME ROOT).
    Batch(Box<BatchArgs>),
    /// Scores disparity maps against ground truth: EPE, D1, bad-0.5/1/2/3/4.
    Eval(EvalArgs),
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

/// `--model` takes the registry's names (every network great-model lists).
fn model_names() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(ModelKind::names())
}

#[derive(Args, Clone)]
struct ModelArgs {
    /// Network; inferred from the checkpoint's keys when left out.
    #[arg(long, value_parser = model_names())]
    model: Option<String>,
    /// Weights: the authors' PyTorch .pth checkpoint (read directly, no code run), a
    /// safetensors file, or `synth:SEED` for synth-v1 synthetic weights (pipeline check
    /// only, not real depth).
    #[arg(long, short = 'w', alias = "restore_ckpt")]
    weights: Option<String>,
    /// GRU iterations (default: the network's upstream evaluation setting, 32; 7 for
    /// raft-stereo-realtime).
    #[arg(long, visible_alias = "valid-iters", alias = "valid_iters", value_parser = limits::positive, allow_hyphen_values = true)]
    iters: Option<usize>,
    /// Maximum disparity in pixels at full resolution (a multiple of 32, at most the image
    /// width).
    #[arg(long, alias = "max_disp", default_value_t = DEFAULT_MAX_DISP, value_parser = limits::max_disp, allow_hyphen_values = true)]
    max_disp: usize,
    /// Run the network on the pair resized by this factor (antialiased bilinear; 0.5 is
    /// Middlebury's half resolution) and resize the disparity back to the input size with
    /// its values divided by the factor, so depth, point clouds and eval stay right.
    /// --max-disp counts pixels of the resized pair.
    #[arg(long, default_value_t = 1.0, value_parser = limits::scale)]
    scale: f64,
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
    /// How a pair is computed: `auto` (whole maps where the estimate fits the memory,
    /// else the lean plan), `whole`, or `lean` (encoders, cost volume and the GRU's finest
    /// level in row bands, correlations looked up on the fly: the same output in less
    /// than half the memory at Middlebury-F size, somewhat slower).
    #[arg(long, value_enum, default_value_t = PlanArg::Auto)]
    memory_plan: PlanArg,
    /// Precision of the convolutions' products: `f32` (the default: the output the
    /// goldens check), or `bf16` (products of bf16-rounded operands summed in f32, on
    /// CPUs with AVX512_BF16 only; faster, and far less close to the float64 result
    /// than f32: docs/numerics.md).
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32)]
    precision: PrecisionArg,
    /// Print the time of each stage and the peak memory.
    #[arg(long)]
    timings: bool,
}

/// `--precision` (great_model::Precision).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum PrecisionArg {
    F32,
    Bf16,
}

impl From<PrecisionArg> for great_model::Precision {
    fn from(a: PrecisionArg) -> Self {
        match a {
            PrecisionArg::F32 => Self::F32,
            PrecisionArg::Bf16 => Self::Bf16,
        }
    }
}

/// `--memory-plan` (great_model::PlanChoice).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum PlanArg {
    Auto,
    Whole,
    Lean,
}

impl From<PlanArg> for great_model::PlanChoice {
    fn from(a: PlanArg) -> Self {
        match a {
            PlanArg::Auto => Self::Auto,
            PlanArg::Whole => Self::Whole,
            PlanArg::Lean => Self::Lean,
        }
    }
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
    /// Also write a colour-mapped PNG preview of the disparity here (--color, --range).
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Metric depth (needs --calib): .pfm / .exr / .npy in metres (inf = no depth), or .png
    /// as uint16 millimetres (0 = no depth).
    #[arg(long)]
    depth: Option<PathBuf>,
    /// A colour-mapped PNG of the depth (needs --calib; --color, --depth-range).
    #[arg(long)]
    depth_preview: Option<PathBuf>,
    /// A binary PLY point cloud in the left camera's frame, metres, coloured from the left
    /// image (needs --calib; --max-depth).
    #[arg(long)]
    ply: Option<PathBuf>,
    /// With --lr-check: an 8-bit confidence PNG, 255 * exp(-|d_L - d_R| / THRESHOLD).
    #[arg(long, requires = "lr_check")]
    confidence: Option<PathBuf>,
    /// With --lr-check: an 8-bit mask PNG, 255 = consistent, 0 = rejected.
    #[arg(long, requires = "lr_check")]
    lr_mask: Option<PathBuf>,
    #[command(flatten)]
    view: products::ViewArgs,
}

#[derive(Args)]
struct BatchArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Folder of left images.
    left_dir: Option<PathBuf>,
    /// Folder of right images (matched to the left ones by file name).
    right_dir: Option<PathBuf>,
    /// Left images as a glob, e.g. 'data/*/im0.png' (sorted; paired in order with
    /// --right-imgs, as upstream's demo `-l`).
    #[arg(
        short = 'l',
        long = "left-imgs",
        alias = "left_imgs",
        requires = "right_imgs"
    )]
    left_imgs: Option<String>,
    /// Right images as a glob (sorted).
    #[arg(
        short = 'r',
        long = "right-imgs",
        alias = "right_imgs",
        requires = "left_imgs"
    )]
    right_imgs: Option<String>,
    /// A benchmark in its own folder structure: kitti2015, kitti2012, middlebury (MiddEval3),
    /// eth3d (two-view) or sceneflow (FlyingThings3D TEST), and its root folder.
    #[arg(long, num_args = 2, value_names = ["NAME", "ROOT"])]
    dataset: Option<Vec<PathBuf>>,
    /// The data set's split (kitti: training|testing; middlebury: trainingH|trainingF|
    /// trainingQ|testH|testF|testQ; eth3d: training|test; sceneflow: finalpass|cleanpass).
    #[arg(long, requires = "dataset")]
    split: Option<String>,
    /// Output folder (created when the first result is written).
    #[arg(long = "output-directory", short = 'o', alias = "output_directory")]
    out_dir: PathBuf,
    /// Output format: pfm, png (KITTI uint16), exr or npy (default pfm; the kitti,
    /// middlebury and eth3d layouts fix their own).
    #[arg(long, value_parser = ["pfm", "png", "exr", "npy"])]
    format: Option<String>,
    /// Write .npy (upstream's --save_numpy): the same as --format npy.
    #[arg(long = "save-numpy", alias = "save_numpy", conflicts_with = "format")]
    save_numpy: bool,
    /// Output layout: plain (mirror of the inputs), kitti (disp_0/NAME.png), middlebury
    /// (SCENE/disp0METHOD.pfm + timeMETHOD.txt) or eth3d (SCENE.pfm + SCENE.txt).
    #[arg(long, default_value = "plain", value_parser = ["plain", "kitti", "middlebury", "eth3d"])]
    layout: String,
    /// Method name in the Middlebury file names.
    #[arg(long, default_value = "GREAT")]
    method: String,
    /// Recompute pairs whose output exists (by default they are skipped, so an interrupted
    /// run resumes).
    #[arg(long)]
    overwrite: bool,
    #[command(flatten)]
    view: products::ViewArgs,
    /// Also write `<output>_preview.png` for each pair (plain layout).
    #[arg(long)]
    save_preview: bool,
    /// Also write metric depth `<output>_depth.FORMAT` (pfm, exr, npy, or png in uint16
    /// millimetres; needs --calib; plain layout).
    #[arg(long, value_name = "FORMAT", value_parser = ["pfm", "exr", "npy", "png"])]
    save_depth: Option<String>,
    /// Also write `<output>_depth_preview.png` (needs --calib; plain layout).
    #[arg(long)]
    save_depth_preview: bool,
    /// Also write a point cloud `<output>.ply` (needs --calib; plain layout).
    #[arg(long)]
    save_ply: bool,
    /// With --lr-check: also write `<output>_confidence.png` (plain layout).
    #[arg(long, requires = "lr_check")]
    save_confidence: bool,
    /// With --lr-check: also write `<output>_lrmask.png` (plain layout).
    #[arg(long, requires = "lr_check")]
    save_lr_mask: bool,
    /// Only shard I of N of the sorted pairs (pair k runs in shard k mod N; 0 <= I < N),
    /// e.g. --shard $SLURM_ARRAY_TASK_ID/8.
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
}

#[derive(Args)]
struct EvalArgs {
    /// PRED GT for one map, or with --dataset the folder of predictions (none with
    /// --model: the networks run on the data set).
    #[arg(value_name = "PRED [GT]")]
    paths: Vec<PathBuf>,
    /// Run these networks (comma-separated, e.g. great-igev,igev-stereo,raft-stereo) on the
    /// --dataset pairs and print one row per network: scores, time per pair, peak memory.
    #[arg(long, requires = "dataset", value_delimiter = ',', value_parser = model_names())]
    model: Vec<String>,
    /// With --model: the weights of each network in the same order (comma-separated), or
    /// one `synth:SEED` for all.
    #[arg(long, short = 'w', requires = "model", value_delimiter = ',')]
    weights: Vec<String>,
    /// With --model: GRU iterations (default: each network's own).
    #[arg(long, visible_alias = "valid-iters", alias = "valid_iters", requires = "model", value_parser = limits::positive, allow_hyphen_values = true)]
    iters: Option<usize>,
    /// With --model: maximum disparity at full resolution.
    #[arg(long, alias = "max_disp", default_value_t = DEFAULT_MAX_DISP, value_parser = limits::max_disp, allow_hyphen_values = true)]
    max_disp: usize,
    /// With --model: worker threads (default: all cores).
    #[arg(long, requires = "model", value_parser = limits::positive, allow_hyphen_values = true)]
    threads: Option<usize>,
    /// With --model: run the networks on the pairs resized by this (as for a run).
    #[arg(long, default_value_t = 1.0, requires = "model", value_parser = limits::scale)]
    scale: f64,
    /// With --model: memory a pair may use (as for a run).
    #[arg(long, requires = "model", value_parser = limits::memory_size)]
    max_memory: Option<u64>,
    /// With --model: the memory plan of each pair (as for a run).
    #[arg(long, value_enum, default_value_t = PlanArg::Auto)]
    memory_plan: PlanArg,
    /// With --model: the precision of the convolutions' products (as for a run).
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32, requires = "model")]
    precision: PrecisionArg,
    /// Non-occluded pixels of a single pair: an 8-bit mask (255 = non-occluded, as
    /// Middlebury's mask0nocc.png) or a KITTI disp_noc PNG.
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Score a whole benchmark split: NAME ROOT (as for batch), predictions in PRED.
    #[arg(long, num_args = 2, value_names = ["NAME", "ROOT"])]
    dataset: Option<Vec<PathBuf>>,
    /// The data set's split (as for batch; only training splits have ground truth).
    #[arg(long, requires = "dataset")]
    split: Option<String>,
    /// How the predictions are laid out in PRED (as batch wrote them).
    #[arg(long, default_value = "plain", value_parser = ["plain", "kitti", "middlebury", "eth3d"])]
    layout: String,
    /// Method name in Middlebury file names.
    #[arg(long, default_value = "GREAT")]
    method: String,
    /// Format of the predictions in PRED (plain layout; default pfm).
    #[arg(long, value_parser = ["pfm", "png", "exr", "npy"])]
    format: Option<String>,
    /// Leave out ground truth with |d| at or above this (default: 192 for KITTI and
    /// SceneFlow as upstream, none otherwise).
    #[arg(long)]
    max_gt_disp: Option<f32>,
    /// Print JSON instead of a table.
    #[arg(long, conflicts_with = "csv")]
    json: bool,
    /// Print CSV instead of a table.
    #[arg(long)]
    csv: bool,
}

#[derive(Args)]
struct SynthArgs {
    /// Which official key list to fill.
    #[arg(long, default_value = "great-igev", value_parser = model_names())]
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

/// Large blocks get transparent huge pages where freed memory is not kept (see [`memory::HugePageHint`]).
#[global_allocator]
static ALLOC: memory::HugePageHint = memory::HugePageHint;

fn main() {
    memory::configure_allocator();
    // Whole-map runs reuse freed memory; a lean-plan pair undoes it (see `run`).
    great_host::use_one_heap();
    great_host::keep_freed_memory();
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

const SUBCOMMANDS: [&str; 4] = ["batch", "eval", "synth", "convert"];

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
        Some(Command::Batch(a)) => batch::run(*a),
        Some(Command::Eval(a)) => eval::run(a),
        Some(Command::Convert(a)) => convert(a),
        None => single(cli.run),
    }
}

/// The flags that need no file: bounds on iterations and threads, checked first.
fn check_model_args(m: &ModelArgs) -> Result<()> {
    if let Some(n) = m.iters {
        limits::check_iters(n)?;
    }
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
    model: Box<dyn StereoModel>,
    iters: usize,
    max_disp: usize,
    /// `--scale`: the network runs on the pair resized by this.
    scale: f64,
    max_memory: Option<u64>,
    memory_plan: great_model::PlanChoice,
    timings: bool,
    /// Show a progress bar of each pair's stages and iterations (single runs on a terminal;
    /// a batch has its own bar over the pairs).
    pair_progress: bool,
}

fn load_engine(m: &ModelArgs) -> Result<Engine> {
    init_threads(m.threads)?;
    // Weights are packed in the chosen precision as the network is built (refused, before
    // any work, where the CPU cannot run it).
    great_model::precision::set_weight_precision(m.precision.into())?;
    let spec = m
        .weights
        .as_deref()
        .context("no weights given: pass --weights FILE.safetensors or --weights synth:SEED")?;
    let requested = match m.model.as_deref() {
        Some(name) => Some(ModelKind::from_name(name).with_context(|| {
            format!(
                "unknown --model {name}; known: {}",
                ModelKind::names().join(", ")
            )
        })?),
        None => None,
    };
    let opts = LoadOptions {
        model: requested,
        config: RunConfig {
            max_disp: m.max_disp,
        },
        strict: m.strict,
    };
    let t0 = Instant::now();
    // The library tells the network from the keys (or checks --model against them), checks
    // every key, builds the network and reports the load.
    let loaded = if let Some(seed) = spec.strip_prefix("synth:") {
        let seed: u64 = seed
            .parse()
            .with_context(|| format!("--weights synth:SEED needs an integer seed, got {seed:?}"))?;
        eprintln!(
            "note: synth-v1 weights (seed {seed}): the output shows the pipeline, not real depth"
        );
        great_model::load_synth(seed, &opts)?
    } else {
        let path = Path::new(spec);
        let w = Weights::from_file(path)
            .with_context(|| format!("loading weights {}", path.display()))?;
        for note in w.notes() {
            eprintln!("note: {}: {note}", path.display());
        }
        great_model::load_model(w, &opts)?
    };
    let kind = loaded.kind;
    if let Some(why) = &loaded.detection {
        if requested.is_none() {
            eprintln!("note: the checkpoint's keys are those of {why}");
        }
    }
    let report = &loaded.report;
    if !report.unused.is_empty() {
        eprintln!(
            "warning: {} checkpoint keys are not used by {kind} (use --strict to fail):\n{report}",
            report.unused.len()
        );
    }
    if m.timings {
        let precision = match m.precision {
            PrecisionArg::F32 => "",
            PrecisionArg::Bf16 => " (bf16 products, f32 sums)",
        };
        eprintln!(
            "loaded {kind} in {:.2} s{precision}",
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(Engine {
        kind,
        model: loaded.model,
        iters: m.iters.unwrap_or(kind.network().default_iters),
        max_disp: m.max_disp,
        scale: m.scale,
        max_memory: m.max_memory,
        memory_plan: m.memory_plan.into(),
        timings: m.timings,
        pair_progress: false,
    })
}

/// A decoded stereo pair, checked for the network before any compute.
struct InputPair {
    left: Pixels,
    right: Pixels,
    /// (height, width)
    size: (usize, usize),
}

/// A decoded image `[1, 3, H, W]` (values 0..255) held as compactly as its values allow
/// while the network runs: bytes where every value is an integer 0..=255 (8-bit files: a
/// quarter of the f32 map, 35 instead of 135 MiB for a Middlebury-F pair), else f32
/// (16-bit files). [`Pixels::tensor`] gives the decoded map back, bit for bit.
enum Pixels {
    Bytes { shape: Vec<usize>, data: Vec<u8> },
    Floats(Tensor),
}

impl Pixels {
    fn new(t: Tensor) -> Self {
        let exact = t
            .data()
            .iter()
            .all(|&v| ((v as u8) as f32).to_bits() == v.to_bits());
        if !exact {
            return Self::Floats(t);
        }
        Self::Bytes {
            shape: t.shape().to_vec(),
            data: t.data().iter().map(|&v| v as u8).collect(),
        }
    }

    fn tensor(&self) -> Result<Tensor> {
        Ok(match self {
            Self::Bytes { shape, data } => {
                Tensor::new(shape, data.iter().map(|&b| f32::from(b)).collect())?
            }
            Self::Floats(t) => t.clone(),
        })
    }
}

/// Reads both images and checks what can be checked without the weights: equal sizes, the
/// minimum size (of the pair the network sees, after `--scale`), and `--max-disp` against
/// that width.
fn read_pair(left: &Path, right: &Path, max_disp: usize, scale: f64) -> Result<InputPair> {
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
    let (sh, sw) = limits::scaled_size((h, w), scale);
    if sh < MIN_INPUT_SIDE || sw < MIN_INPUT_SIDE {
        bail!(
            "{} / {}: --scale {scale} makes the {w}x{h} pair {sw}x{sh}, below the network's minimum of {MIN_INPUT_SIDE}x{MIN_INPUT_SIDE}; use a larger --scale",
            left.display(),
            right.display()
        );
    }
    let (_, padded_w) = InputPadder::new(sh, sw, 32).padded();
    limits::check_max_disp(max_disp, padded_w, DEFAULT_MAX_DISP)
        .with_context(|| format!("{} / {}", left.display(), right.display()))?;
    Ok(InputPair {
        left: Pixels::new(l),
        right: Pixels::new(r),
        size: (h, w),
    })
}

impl Engine {
    /// The estimated peak of a pair of `h x w` (network input) at `max_disp` under `plan`.
    fn estimate_at(&self, h: usize, w: usize, max_disp: usize, plan: &MemoryPlan) -> u64 {
        great_model::estimate_peak_bytes_for(
            self.kind,
            (h, w),
            max_disp,
            plan,
            rayon::current_num_threads(),
        )
    }

    /// The plan a pair runs under, and its estimated peak: the first allowed plan whose
    /// estimate fits what the run may use. A pair that no plan fits is refused before any
    /// work, with the estimate, the budget and what would fit.
    fn plan(&self, pair: &InputPair) -> Result<(MemoryPlan, u64)> {
        let (h, w) = limits::scaled_size(pair.size, self.scale);
        let fits = |need| great_host::over_budget(need, self.max_memory).is_none();
        let (leanest, need) = match great_model::choose_plan(
            self.kind,
            (h, w),
            self.max_disp,
            self.memory_plan,
            rayon::current_num_threads(),
            fits,
        ) {
            Ok(chosen) => return Ok(chosen),
            Err(refused) => refused,
        };
        let Some((limit, given)) = great_host::over_budget(need, self.max_memory) else {
            return Ok((leanest, need));
        };
        let whose = if given {
            "--max-memory"
        } else {
            "available memory"
        };
        let plan_name = if leanest.is_lean() {
            "in the lean memory plan"
        } else {
            "(--memory-plan whole)"
        };
        bail!(
            "{w}x{h} with {} and --max-disp {} needs about {} at its peak {plan_name}, more than the {} {whose}; {}",
            self.kind,
            self.max_disp,
            limits::mib(need),
            limits::mib(limit),
            self.what_fits(pair, limit, &leanest)
        );
    }

    /// What would fit `limit` under `plan`: the largest --max-disp (networks with a
    /// disparity range) and the largest --scale, as advice for the refusal.
    fn what_fits(&self, pair: &InputPair, limit: u64, plan: &MemoryPlan) -> String {
        let (h, w) = limits::scaled_size(pair.size, self.scale);
        let mut ways = Vec::new();
        if self.kind.network().memory.per_pixel_disparity > 0.0 {
            let fits = (1..self.max_disp / 32)
                .rev()
                .map(|k| 32 * k)
                .find(|&d| self.estimate_at(h, w, d, plan) <= limit);
            if let Some(d) = fits {
                ways.push(format!("--max-disp {d}"));
            }
        }
        // The largest scale in steps of 0.05 below the current one whose size fits.
        let steps = (self.scale / 0.05).ceil() as usize;
        let fits = (1..steps).rev().map(|k| k as f64 * 0.05).find(|&s| {
            let (sh, sw) = limits::scaled_size(pair.size, s);
            sh >= 32 && sw >= 32 && self.estimate_at(sh, sw, self.max_disp, plan) <= limit
        });
        if let Some(s) = fits {
            ways.push(format!("--scale {s:.2}"));
        }
        if ways.is_empty() {
            "use smaller images, or --max-memory SIZE if you know more is available".into()
        } else {
            format!(
                "{} would fit (or --max-memory SIZE if you know more is available)",
                ways.join(", or ")
            )
        }
    }

    /// Runs the network on a checked pair; returns the disparity map `[H, W]`.
    fn infer(&self, pair: &InputPair, names: (&Path, &Path)) -> Result<Tensor> {
        let (plan, estimate) = self.plan(pair)?;
        let mut trace = if self.timings {
            // Held bytes per stage (the allocator's count): resetting the kernel's resident
            // peak per stage would also reset what a parent's wait4 reports.
            Trace::timed().with_memory_probe(|| (None, great_host::stage_peak_heap()))
        } else {
            Trace::off()
        }
        .with_plan(plan);
        if plan.is_lean() {
            // The lean plan is about the peak: freed bands go back to the kernel.
            great_host::return_freed_blocks();
            if self.timings {
                let why = match self.memory_plan {
                    great_model::PlanChoice::Lean => "asked for with --memory-plan lean",
                    _ => "the whole-map estimate does not fit the memory",
                };
                eprintln!("  lean memory plan ({why})");
            }
        }
        let bar = self.pair_progress.then(|| pair_bar(self.iters));
        if let Some(bar) = &bar {
            let bar = bar.clone();
            trace = trace.with_progress(move |p| match p {
                great_model::Progress::Stage(name) => bar.set_message(format!("{name} done")),
                great_model::Progress::Iteration { done, of } => {
                    bar.set_message(format!("GRU iteration {} of {of}", done + 1));
                    bar.set_position(done as u64);
                }
            });
        }
        let t0 = Instant::now();
        let net_size = limits::scaled_size(pair.size, self.scale);
        // The network's own f32 copies, dropped as soon as they are padded (or resized).
        let (mut left, mut right) = (pair.left.tensor()?, pair.right.tensor()?);
        if net_size != pair.size {
            let r = |t: Tensor| great_tensor::ops::resize_antialiased(&t, net_size.0, net_size.1);
            left = r(left)?;
            right = r(right)?;
            trace.lap("--scale input");
        }
        let out = self
            .model
            .infer_owned(left, right, self.iters, &mut trace)
            .with_context(|| format!("running on {} / {}", names.0.display(), names.1.display()))?;
        let mut disp = out.disparity;
        if net_size != pair.size {
            // Back to the input's pixels: resampled to its size, and the values (pixels of
            // the resized pair) divided by the factor.
            disp = great_tensor::ops::resize_antialiased(&disp, pair.size.0, pair.size.1)?;
            let s = self.scale as f32;
            disp = disp.map(|v| v / s);
            trace.lap("--scale output");
        }
        if let Some(bar) = bar {
            bar.finish_and_clear();
        }
        let disp = squeeze_map(disp)?;
        if self.timings {
            let (peaks, macs) = (trace.stage_peaks(), trace.stage_macs());
            let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
            for (i, (stage, d)) in trace.laps().iter().enumerate() {
                let secs = d.as_secs_f64();
                let held = match peaks.get(i) {
                    Some(&(_, Some(held))) => format!("  held {:7.1} MiB", mib(held)),
                    _ => String::new(),
                };
                // Multiply-adds of the kernels' GEMMs (a Winograd conv's own, then at the
                // direct definition's count) and what they make per second: 2 flops each.
                let work = match macs.get(i) {
                    Some(m) if m.executed > 0 && secs > 0.0 => format!(
                        "  {:8.1} GMAC ({:.1} direct)  {:6.1} GFLOP/s ({:.1} direct)",
                        m.executed as f64 * 1e-9,
                        m.direct as f64 * 1e-9,
                        2.0 * m.executed as f64 * 1e-9 / secs,
                        2.0 * m.direct as f64 * 1e-9 / secs
                    ),
                    _ => String::new(),
                };
                eprintln!("  {stage:<18} {secs:8.3} s{held}{work}");
            }
            eprintln!("  {:<18} {:8.3} s", "total", t0.elapsed().as_secs_f64());
            match memory::peak_rss_bytes() {
                Some(b) => eprintln!(
                    "  peak memory        {:8.1} MiB (estimated {:.1} MiB)",
                    b as f64 / (1024.0 * 1024.0),
                    estimate as f64 / (1024.0 * 1024.0)
                ),
                None => eprintln!("  peak memory        unavailable on this platform"),
            }
        }
        Ok(disp)
    }
}

/// The bar of one long pair: its GRU iterations as the length, the stage in the message.
/// Drawn on stderr only when it is a terminal (hidden otherwise, so logs and tests see
/// nothing of it).
fn pair_bar(iters: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(iters as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] [{bar:30}] {pos}/{len} iterations  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    bar.set_message("starting");
    bar
}

/// Stages every file, then renames them into place together.
fn commit_files(files: &[(PathBuf, Vec<u8>)]) -> Result<()> {
    let mut staged = great_io::StagedOutputs::new();
    for (path, bytes) in files {
        staged.stage(path, bytes)?;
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
    let opts = products::Options::from_args(&a.view)?;
    let outs = products::Outputs {
        disparity: out.clone(),
        preview: a.preview.clone(),
        depth: a.depth.clone(),
        depth_preview: a.depth_preview.clone(),
        ply: a.ply.clone(),
        confidence: a.confidence.clone(),
        lr_mask: a.lr_mask.clone(),
        time: None,
    };
    // Every output is checked before any work: format, not an input, not twice, a folder
    // that exists and takes files.
    outs.check_extensions()?;
    let calib_path = match a.view.calib.as_deref() {
        Some("auto") => bail!("--calib auto takes each scene's own file in a --dataset batch; give the calibration file here"),
        Some(p) => Some(PathBuf::from(p)),
        None => None,
    };
    if outs.needs_calibration() && calib_path.is_none() {
        bail!("--depth, --depth-preview and --ply need the cameras: add --calib FILE (Middlebury calib.txt, KITTI calib_cam_to_cam.txt or `fx cx cy baseline`)");
    }
    let mut guard = OutputGuard::new();
    guard.input("left image", left);
    guard.input("right image", right);
    if let Some(w) = weights_file(&a.model) {
        guard.input("weights file", w);
    }
    if let Some(c) = &calib_path {
        guard.input("calibration file", c);
    }
    for (flag, p) in outs.all() {
        guard.output(flag, p)?;
        paths::check_writable_dir(&paths::parent_dir(p), flag)?;
    }
    let pair = read_pair(left, right, a.model.max_disp, a.model.scale)?;
    let calib = match &calib_path {
        Some(c) => Some(products::load_calibration(c, pair.size.1, pair.size.0)?),
        None => None,
    };
    if calib.is_some() && !outs.needs_calibration() {
        eprintln!("note: --calib is only used by --depth, --depth-preview and --ply");
    }
    let mut engine = load_engine(&a.model)?;
    engine.pair_progress = !a.model.timings;
    let produced = products::produce(&engine, &pair, (left, right), calib.as_ref(), &opts, &outs)?;
    commit_files(&produced.files)?;
    note_non_positive(out, &produced.disparity);
    for (path, _) in &produced.files {
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
