//! The long fuzz run: `cargo run --release -p great-fuzz -- [--seconds N] [--seed S]
//! [--target NAME]... [--out DIR]`. N seconds per target (default 300); findings are
//! written to DIR (default target/fuzz-findings) and the figures printed as the Markdown
//! table docs/fuzzing.md quotes. Exit status 1 when anything was found.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use great_fuzz::{fuzz, table, Config, Target};

#[global_allocator]
static ALLOC: great_fuzz::alloc::Tracking = great_fuzz::alloc::Tracking;

fn main() {
    let mut cfg = Config {
        per_target: Duration::from_secs(300),
        save_dir: Some(PathBuf::from("target/fuzz-findings")),
        ..Config::default()
    };
    let mut targets = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || {
            args.next()
                .unwrap_or_else(|| usage(&format!("{a} needs a value")))
        };
        match a.as_str() {
            "--seconds" => {
                let s: f64 = value()
                    .parse()
                    .unwrap_or_else(|_| usage("--seconds takes a number"));
                cfg.per_target = Duration::from_secs_f64(s);
            }
            "--seed" => {
                cfg.seed = value()
                    .parse()
                    .unwrap_or_else(|_| usage("--seed takes an integer"))
            }
            "--target" => {
                let v = value();
                targets.push(
                    Target::from_name(&v).unwrap_or_else(|| usage(&format!("unknown target {v}"))),
                );
            }
            "--out" => cfg.save_dir = Some(PathBuf::from(value())),
            "-h" | "--help" => usage(""),
            other => usage(&format!("unknown argument {other}")),
        }
    }
    if !targets.is_empty() {
        cfg.targets = targets;
    }
    let t0 = Instant::now();
    let stats = fuzz(&cfg);
    let tracking = great_fuzz::alloc::installed();
    println!("{}", table(&stats, tracking));
    let inputs: u64 = stats.iter().map(|s| s.inputs).sum();
    let findings: usize = stats.iter().map(|s| s.findings.len()).sum();
    println!(
        "seed {:#x}: {inputs} inputs in {:.0} s, {findings} findings",
        cfg.seed,
        t0.elapsed().as_secs_f64()
    );
    for f in stats.iter().flat_map(|s| &s.findings) {
        println!(
            "{} {}: {} ({} bytes{})",
            f.target.name(),
            f.kind,
            f.detail,
            f.input.len(),
            f.saved
                .as_ref()
                .map(|p| format!(", saved to {}", p.display()))
                .unwrap_or_default()
        );
    }
    if findings > 0 {
        std::process::exit(1);
    }
}

fn usage(msg: &str) -> ! {
    if !msg.is_empty() {
        eprintln!("error: {msg}");
    }
    eprintln!("usage: great-fuzz [--seconds N per target] [--seed S] [--target safetensors|pth|pickle|pfm|image|keylist]... [--out DIR]");
    std::process::exit(2);
}
