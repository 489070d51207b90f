//! `great-infer eval --model a,b,c --weights wa,wb,wc --dataset NAME ROOT`: several networks
//! over one data set, one row per network (scores, time per pair, peak memory). The
//! networks run one after the other in this process, each loaded, run over every pair with
//! ground truth, scored in memory (nothing is written) and dropped before the next, so each
//! row's peak is its own network's.

use crate::batch::dataset_arg;
use crate::eval::{scores_json, values, COLUMNS};
use crate::{error_message, init_threads, limits, load_engine, memory, read_pair};
use crate::{EvalArgs, ModelArgs};
use anyhow::{bail, Result};
use great_data::metrics::{self, PairCounts, Scores};
use great_data::Pair;
use std::path::Path;
use std::time::Instant;

/// One network's results.
struct NetworkRow {
    model: String,
    weights: String,
    /// Pairs scored, and the pairs that failed with why.
    scored: Vec<PairCounts>,
    failed: Vec<(String, String)>,
    /// The network could not be loaded at all.
    load_error: Option<String>,
    /// Inference seconds of the scored pairs (image decoding and scoring not included).
    seconds: f64,
    /// Peak resident memory while this network was loaded and ran, when it can be told
    /// apart from the earlier networks' (Linux).
    peak_bytes: Option<u64>,
}

impl NetworkRow {
    fn mean(&self, noc: bool) -> Option<Scores> {
        let s: Vec<Scores> = self
            .scored
            .iter()
            .filter_map(|c| if noc { c.noc?.scores() } else { c.all.scores() })
            .collect();
        Scores::mean(&s)
    }

    fn seconds_per_pair(&self) -> Option<f64> {
        (!self.scored.is_empty()).then(|| self.seconds / self.scored.len() as f64)
    }

    fn peak_mib(&self) -> Option<f64> {
        self.peak_bytes.map(|b| b as f64 / (1024.0 * 1024.0))
    }
}

/// The weights of each network: as many as networks, or one `synth:SEED` for all.
fn weights_per_network(a: &EvalArgs) -> Result<Vec<String>> {
    let n = a.model.len();
    Ok(match a.weights.as_slice() {
        [] => bail!("eval --model needs --weights: one per network in the same order (comma-separated), or one synth:SEED for all"),
        [w] if w.starts_with("synth:") => vec![w.clone(); n],
        ws if ws.len() == n => ws.to_vec(),
        ws => bail!(
            "--model names {n} networks but --weights gives {} files: one per network in the same order, or one synth:SEED for all",
            ws.len()
        ),
    })
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let (dataset, root) = dataset_arg(a.dataset.as_deref())?;
    if !a.paths.is_empty() {
        bail!(
            "eval --model runs the networks itself and needs no prediction folder (got {})",
            a.paths[0].display()
        );
    }
    let weights = weights_per_network(a)?;
    if let Some(n) = a.iters {
        limits::check_iters(n)?;
    }
    if let Some(n) = a.threads {
        limits::check_threads(n)?;
    }
    // Every weights file is checked before the first network runs.
    for w in weights.iter().filter(|w| !w.starts_with("synth:")) {
        if !Path::new(w).is_file() {
            bail!("weights file {w} does not exist");
        }
    }
    let found = great_data::from_dataset(dataset, &root, a.split.as_deref())?;
    let max_gt = a.max_gt_disp.or(dataset.max_gt_disparity());
    let pairs: Vec<&Pair> = found.pairs.iter().filter(|p| p.gt.is_some()).collect();
    if pairs.is_empty() {
        bail!(
            "the {} split of {dataset} has no ground truth to score against",
            dataset.split(a.split.as_deref())?
        );
    }
    init_threads(a.threads)?;
    let rows: Vec<NetworkRow> = a
        .model
        .iter()
        .zip(&weights)
        .map(|(model, w)| evaluate(a, model, w, &pairs, max_gt))
        .collect();
    if a.json {
        println!("{}", json(&rows, pairs.len()));
    } else if a.csv {
        print!("{}", csv(&rows));
    } else {
        print!("{}", table(&rows, pairs.len()));
    }
    let mut failed = 0;
    for r in &rows {
        if let Some(e) = &r.load_error {
            eprintln!("error: {}: {e}", r.model);
            failed += 1;
        }
        for (pair, e) in &r.failed {
            eprintln!("error: {}: {pair}: {e}", r.model);
        }
        failed += usize::from(!r.failed.is_empty());
    }
    if failed > 0 {
        bail!(
            "{failed} of {} networks did not score every pair",
            rows.len()
        );
    }
    Ok(())
}

fn evaluate(
    a: &EvalArgs,
    model: &str,
    weights: &str,
    pairs: &[&Pair],
    max_gt: Option<f32>,
) -> NetworkRow {
    let mut row = NetworkRow {
        model: model.to_string(),
        weights: weights.to_string(),
        scored: Vec::new(),
        failed: Vec::new(),
        load_error: None,
        seconds: 0.0,
        peak_bytes: None,
    };
    // The previous network's buffers are gone: the peak from here on is this one's.
    great_tensor::release_spare_buffers();
    let own_peak = memory::reset_peak_rss();
    let args = ModelArgs {
        model: Some(model.to_string()),
        weights: Some(weights.to_string()),
        iters: a.iters,
        max_disp: a.max_disp,
        scale: a.scale,
        strict: false,
        // The pool is started once, by the caller.
        threads: None,
        max_memory: a.max_memory,
        memory_plan: a.memory_plan,
        precision: a.precision,
        timings: false,
    };
    let engine = match load_engine(&args) {
        Ok(e) => e,
        Err(e) => {
            row.load_error = Some(error_message(&e));
            return row;
        }
    };
    eprintln!(
        "{model}: {} pairs, {} iterations",
        pairs.len(),
        engine.iters
    );
    for p in pairs {
        let name = p.rel.display().to_string();
        let result = (|| -> Result<(PairCounts, f64)> {
            let input = read_pair(&p.left, &p.right, a.max_disp, engine.scale)?;
            let t0 = Instant::now();
            let disp = engine.infer(&input, (&p.left, &p.right))?;
            let secs = t0.elapsed().as_secs_f64();
            let Some(gt) = &p.gt else {
                bail!("no ground truth");
            };
            Ok((metrics::score_prediction(&disp, &p.left, gt, max_gt)?, secs))
        })();
        match result {
            Ok((counts, secs)) => {
                row.scored.push(counts);
                row.seconds += secs;
            }
            Err(e) => row.failed.push((name, error_message(&e))),
        }
    }
    drop(engine);
    row.peak_bytes = memory::peak_rss_bytes().filter(|_| own_peak);
    row
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.digits$}"))
}

fn table(rows: &[NetworkRow], total: usize) -> String {
    let width = rows.iter().map(|r| r.model.len()).max().unwrap_or(7).max(7);
    let mut out = format!("{:<width$}  {:<6} {:>6}", "network", "region", "pairs");
    for c in &COLUMNS[1..] {
        out.push_str(&format!(" {c:>9}"));
    }
    out.push_str(&format!(" {:>9} {:>9}\n", "s/pair", "peak MiB"));
    for r in rows {
        if let Some(e) = &r.load_error {
            out.push_str(&format!("{:<width$}  not loaded: {e}\n", r.model));
            continue;
        }
        for (region, s) in [("all", r.mean(false)), ("noc", r.mean(true))] {
            let Some(s) = s else {
                if region == "all" {
                    out.push_str(&format!("{:<width$}  all    no pair scored\n", r.model));
                }
                continue;
            };
            out.push_str(&format!(
                "{:<width$}  {region:<6} {:>6}",
                r.model,
                format!("{}/{total}", r.scored.len())
            ));
            for v in values(&s) {
                out.push_str(&format!(" {v:>9.4}"));
            }
            out.push_str(&format!(
                " {:>9} {:>9}\n",
                fmt_opt(r.seconds_per_pair(), 3),
                fmt_opt(r.peak_mib(), 1)
            ));
        }
    }
    out.push_str("scores: mean over pairs; s/pair: inference time per pair; peak MiB: the process's peak resident memory while that network ran\n");
    out
}

fn csv(rows: &[NetworkRow]) -> String {
    let mut out = format!(
        "network,region,pairs,{},seconds_per_pair,peak_mib\n",
        COLUMNS[1..].join(",")
    );
    for r in rows {
        for (region, s) in [("all", r.mean(false)), ("noc", r.mean(true))] {
            let Some(s) = s else { continue };
            let vals: Vec<String> = values(&s).iter().map(|v| v.to_string()).collect();
            out.push_str(&format!(
                "{},{region},{},{},{},{}\n",
                r.model,
                r.scored.len(),
                vals.join(","),
                r.seconds_per_pair()
                    .map_or(String::new(), |v| v.to_string()),
                r.peak_mib().map_or(String::new(), |v| v.to_string())
            ));
        }
    }
    out
}

fn json(rows: &[NetworkRow], total: usize) -> String {
    use serde_json::{json, Value};
    let scores = scores_json;
    let nets: Vec<Value> = rows
        .iter()
        .map(|r| {
            json!({
                "network": r.model,
                "weights": r.weights,
                "pairs": total,
                "scored": r.scored.len(),
                "load_error": r.load_error,
                "failed": r.failed.iter().map(|(p, e)| json!({"pair": p, "error": e})).collect::<Vec<_>>(),
                "mean": {"all": scores(r.mean(false)), "noc": scores(r.mean(true))},
                "seconds_per_pair": r.seconds_per_pair(),
                "peak_mib": r.peak_mib(),
            })
        })
        .collect();
    serde_json::to_string_pretty(&json!({ "networks": nets })).unwrap_or_default()
}
