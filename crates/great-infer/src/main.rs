//! great-infer: GREAT-Stereo disparity from a rectified stereo pair, on the CPU.
//!
//! `great-infer --weights great_igev.safetensors left.png right.png -o disp.pfm` runs one
//! pair; `great-infer batch` runs folders of pairs (one bad pair is reported and skipped);
//! `great-infer synth` writes synth-v1 weights for a model's key list. This binary is the
//! only place that uses anyhow: everything below it returns typed errors.

mod memory;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use great_model::{LoadOptions, ModelKind, RunConfig, StereoModel, Trace};
use great_tensor::Tensor;
use great_weights::{synth::parse_key_list, Weights};
use indicatif::{ProgressBar, ProgressStyle};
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
}

#[derive(Args, Clone)]
struct ModelArgs {
    /// Network; inferred from the checkpoint's keys when left out.
    #[arg(long, value_parser = ["great-igev", "great-raft", "great-selective"])]
    model: Option<String>,
    /// Weights: a safetensors file exported with tools/export_checkpoint.py, or
    /// `synth:SEED` for synth-v1 synthetic weights (pipeline check only, not real depth).
    #[arg(long, short = 'w')]
    weights: Option<String>,
    /// GRU iterations.
    #[arg(long, default_value_t = 32)]
    iters: usize,
    /// Maximum disparity in pixels at full resolution (a multiple of 32).
    #[arg(long, default_value_t = 192)]
    max_disp: usize,
    /// Fail on checkpoint keys the model does not use (warned about otherwise).
    #[arg(long)]
    strict: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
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

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {}", error_message(&e));
        std::process::exit(1);
    }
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

fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Synth(a)) => synth(a),
        Some(Command::Batch(a)) => batch(a),
        None => single(cli.run),
    }
}

fn init_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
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
    great_weights::write_synth_file(&keys, a.seed, &a.prefix, &a.output)
        .with_context(|| format!("writing synth-v1 weights to {}", a.output.display()))?;
    eprintln!(
        "wrote {} synth-v1 tensors (seed {}) for {what} to {}",
        keys.len(),
        a.seed,
        a.output.display()
    );
    Ok(())
}

/// A loaded network, ready for pairs.
struct Engine {
    model: Box<dyn StereoModel>,
    iters: usize,
    timings: bool,
}

fn load_engine(m: &ModelArgs) -> Result<Engine> {
    init_threads(m.threads)?;
    if m.iters == 0 {
        bail!("--iters must be at least 1");
    }
    // Checked before a checkpoint of hundreds of MB is read.
    if m.max_disp == 0 || !m.max_disp.is_multiple_of(32) {
        bail!(
            "--max-disp must be a positive multiple of 32, got {}",
            m.max_disp
        );
    }
    let spec = m
        .weights
        .as_deref()
        .context("no weights given: pass --weights FILE.safetensors (see README: exporting the authors' checkpoints) or --weights synth:SEED")?;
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
    // The library tells the network from the keys, checks every key, builds it and
    // reports the load.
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
        great_model::load_model(w, &opts)?
    };
    let kind = loaded.kind;
    let report = &loaded.report;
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
        model: loaded.model,
        iters: m.iters,
        timings: m.timings,
    })
}

impl Engine {
    /// Reads a pair, runs the network and writes `out` (atomically: a failure leaves nothing).
    fn run_pair(
        &self,
        left: &Path,
        right: &Path,
        out: &Path,
        preview: Option<&Path>,
    ) -> Result<()> {
        let l = great_io::read_image(left)?;
        let r = great_io::read_image(right)?;
        // Sizes (equal, large enough) are checked by the model, before any work.
        let mut trace = if self.timings {
            Trace::timed()
        } else {
            Trace::off()
        };
        let t0 = Instant::now();
        let out_t = self
            .model
            .infer(&l, &r, self.iters, &mut trace)
            .with_context(|| format!("running on {} / {}", left.display(), right.display()))?;
        let disp = squeeze_map(out_t.disparity)?;
        great_io::write_disparity(out, &disp)?;
        if let Some(p) = preview {
            if let Err(e) = great_io::write_colormap_png(p, &disp, None) {
                // The run failed: the disparity just written must not stay behind.
                let _ = std::fs::remove_file(out);
                return Err(e.into());
            }
        }
        if self.timings {
            for (stage, d) in trace.laps() {
                eprintln!("  {stage:<18} {:8.3} s", d.as_secs_f64());
            }
            eprintln!("  {:<18} {:8.3} s", "total", t0.elapsed().as_secs_f64());
            match memory::peak_rss_bytes() {
                Some(b) => eprintln!(
                    "  peak memory        {:8.1} MiB",
                    b as f64 / (1024.0 * 1024.0)
                ),
                None => eprintln!("  peak memory        unavailable on this platform"),
            }
        }
        Ok(())
    }
}

fn squeeze_map(t: Tensor) -> Result<Tensor> {
    let (_, _, h, w) = t.dims4("disparity")?;
    Ok(t.reshape(&[h, w])?)
}

fn single(a: RunArgs) -> Result<()> {
    let (Some(left), Some(right)) = (a.left.as_ref(), a.right.as_ref()) else {
        bail!("need LEFT and RIGHT images (see --help)");
    };
    let out = a
        .output
        .as_ref()
        .context("need an output file: -o disp.pfm")?;
    // Check the output extension before minutes of compute.
    great_io::DisparityFormat::from_path(out)?;
    let engine = load_engine(&a.model)?;
    engine.run_pair(left, right, out, a.preview.as_deref())?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

fn batch(a: BatchArgs) -> Result<()> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(&a.left_dir)
        .with_context(|| format!("reading folder {}", a.left_dir.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    names.sort();
    if names.is_empty() {
        bail!("{}: no images", a.left_dir.display());
    }
    std::fs::create_dir_all(&a.out_dir)
        .with_context(|| format!("creating {}", a.out_dir.display()))?;
    let engine = load_engine(&a.model)?;
    let bar = ProgressBar::new(names.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} pairs, {elapsed} elapsed, eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut failed = Vec::new();
    for left in &names {
        let file = left.file_name().map(PathBuf::from).unwrap_or_default();
        let right = a.right_dir.join(&file);
        let out = a.out_dir.join(file.with_extension(&a.format));
        let res = if right.is_file() {
            engine.run_pair(left, &right, &out, None)
        } else {
            Err(anyhow::anyhow!(
                "{}: no right image of that name",
                right.display()
            ))
        };
        if let Err(e) = res {
            // Not bar.println: that prints nothing when stderr is not a terminal (logs, CI).
            let msg = error_message(&e);
            let name = left.display().to_string();
            let line = if msg.contains(&name) {
                format!("error: {msg}")
            } else {
                format!("error: {name}: {msg}")
            };
            bar.suspend(|| eprintln!("{line}"));
            failed.push(left.clone());
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let ok = names.len() - failed.len();
    eprintln!(
        "{ok} of {} pairs written to {}",
        names.len(),
        a.out_dir.display()
    );
    if !failed.is_empty() {
        bail!("{} of {} pairs failed", failed.len(), names.len());
    }
    Ok(())
}
