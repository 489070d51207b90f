//! `great-infer eval`: scores predictions against ground truth, for one map or a whole
//! benchmark split, as a table (default), JSON or CSV on stdout. A pair that cannot be
//! scored (missing prediction or ground truth, sizes that differ) is reported and the rest
//! go on; the exit code is nonzero if any failed.

use crate::batch::dataset_arg;
use crate::{error_message, EvalArgs};
use anyhow::{bail, Result};
use great_data::metrics::{self, Counts, PairCounts, Scores, BAD_THRESHOLDS};
use great_data::{GroundTruth, Layout, NocSource};
use std::path::PathBuf;

/// One scored (or failed) pair of the report.
struct Row {
    name: String,
    pred: PathBuf,
    result: std::result::Result<PairCounts, String>,
}

pub fn run(a: EvalArgs) -> Result<()> {
    if !a.model.is_empty() {
        return crate::compare::run(&a);
    }
    let rows = if a.dataset.is_some() {
        over_dataset(&a)?
    } else {
        vec![single(&a)?]
    };
    let report = Report::new(&rows);
    if a.json {
        println!("{}", report.json(&rows));
    } else if a.csv {
        print!("{}", report.csv(&rows));
    } else {
        print!("{}", report.table(&rows));
    }
    let failed = rows.iter().filter(|r| r.result.is_err()).count();
    for r in &rows {
        if let Err(e) = &r.result {
            eprintln!("error: {}: {e}", r.name);
        }
    }
    if failed > 0 {
        bail!("{failed} of {} pairs could not be scored", rows.len());
    }
    Ok(())
}

fn single(a: &EvalArgs) -> Result<Row> {
    let [pred, gt] = a.paths.as_slice() else {
        bail!("eval needs PRED GT (or --dataset NAME ROOT PRED_DIR)");
    };
    // A 16-bit PNG is a KITTI disp_noc map; anything else an 8-bit mask.
    let noc = a.mask.as_ref().map(|m| match great_io::read_kitti_png(m) {
        Ok(_) => NocSource::Disparity(m.clone()),
        Err(_) => NocSource::Mask(m.clone()),
    });
    let truth = GroundTruth {
        disparity: gt.clone(),
        noc,
    };
    // One map: an error is the command's error, not a row.
    let counts = metrics::score_files(pred, &truth, a.max_gt_disp)?;
    Ok(Row {
        name: pred.display().to_string(),
        pred: pred.clone(),
        result: Ok(counts),
    })
}

fn over_dataset(a: &EvalArgs) -> Result<Vec<Row>> {
    let (dataset, root) = dataset_arg(a.dataset.as_deref())?;
    let [pred_dir] = a.paths.as_slice() else {
        bail!("eval --dataset NAME ROOT needs one PRED_DIR (the folder batch wrote)");
    };
    if !pred_dir.is_dir() {
        bail!("prediction folder {} does not exist", pred_dir.display());
    }
    let found = great_data::from_dataset(dataset, &root, a.split.as_deref())?;
    let layout = Layout::from_name(&a.layout, &a.method)?;
    let format = layout.format(a.format.as_deref())?;
    let max_gt = a.max_gt_disp.or(dataset.max_gt_disparity());
    let with_gt: Vec<_> = found.pairs.iter().filter(|p| p.gt.is_some()).collect();
    if with_gt.is_empty() {
        bail!(
            "the {} split of {dataset} has no ground truth to score against",
            dataset.split(a.split.as_deref())?
        );
    }
    Ok(with_gt
        .into_iter()
        .map(|p| {
            let pred = layout.outputs(p, pred_dir, &format).disparity;
            let result = match &p.gt {
                Some(gt) if !pred.is_file() => Err(format!(
                    "no prediction {} (for ground truth {})",
                    pred.display(),
                    gt.disparity.display()
                )),
                Some(gt) => metrics::score_files(&pred, gt, max_gt)
                    .map_err(|e| error_message(&anyhow::Error::new(e))),
                None => Err("no ground truth".into()),
            };
            Row {
                name: p.rel.display().to_string(),
                pred,
                result,
            }
        })
        .collect())
}

/// The summary rows: mean over pairs (each pair weighs the same) and all pixels pooled.
struct Report {
    mean_all: Option<Scores>,
    mean_noc: Option<Scores>,
    pooled_all: Option<Scores>,
    pooled_noc: Option<Scores>,
}

pub(crate) const COLUMNS: [&str; 8] = [
    "pixels", "epe", "d1", "bad0.5", "bad1", "bad2", "bad3", "bad4",
];

pub(crate) fn values(s: &Scores) -> [f64; 7] {
    [
        s.epe, s.d1, s.bad[0], s.bad[1], s.bad[2], s.bad[3], s.bad[4],
    ]
}

impl Report {
    fn new(rows: &[Row]) -> Self {
        let ok: Vec<&PairCounts> = rows.iter().filter_map(|r| r.result.as_ref().ok()).collect();
        let all: Vec<Scores> = ok.iter().filter_map(|c| c.all.scores()).collect();
        let noc: Vec<Scores> = ok
            .iter()
            .filter_map(|c| c.noc.and_then(|n| n.scores()))
            .collect();
        let pool = |pick: &dyn Fn(&PairCounts) -> Option<Counts>| {
            let mut c = Counts::default();
            for p in &ok {
                if let Some(x) = pick(p) {
                    c.merge(&x);
                }
            }
            c.scores()
        };
        Self {
            mean_all: Scores::mean(&all),
            mean_noc: Scores::mean(&noc),
            pooled_all: pool(&|p| Some(p.all)),
            pooled_noc: pool(&|p| p.noc),
        }
    }

    fn summary_rows(&self) -> Vec<(&'static str, &'static str, Scores)> {
        let mut v = Vec::new();
        for (name, region, s) in [
            ("mean", "all", self.mean_all),
            ("mean", "noc", self.mean_noc),
            ("pooled", "all", self.pooled_all),
            ("pooled", "noc", self.pooled_noc),
        ] {
            if let Some(s) = s {
                v.push((name, region, s));
            }
        }
        v
    }

    fn table(&self, rows: &[Row]) -> String {
        let width = rows.iter().map(|r| r.name.len()).max().unwrap_or(4).max(6);
        let mut out = format!("{:<width$}  {:<6}", "pair", "region");
        for c in COLUMNS {
            out.push_str(&format!(" {c:>9}"));
        }
        out.push('\n');
        let line = |out: &mut String, name: &str, region: &str, s: &Scores| {
            out.push_str(&format!("{name:<width$}  {region:<6} {:>9}", s.pixels));
            for v in values(s) {
                out.push_str(&format!(" {v:>9.4}"));
            }
            out.push('\n');
        };
        for r in rows {
            match &r.result {
                Ok(c) => {
                    match c.all.scores() {
                        Some(s) => line(&mut out, &r.name, "all", &s),
                        None => out.push_str(&format!(
                            "{:<width$}  all    no valid ground-truth pixels\n",
                            r.name
                        )),
                    }
                    if let Some(s) = c.noc.and_then(|n| n.scores()) {
                        line(&mut out, &r.name, "noc", &s);
                    }
                }
                Err(_) => out.push_str(&format!("{:<width$}  failed (see below)\n", r.name)),
            }
        }
        for (name, region, s) in self.summary_rows() {
            line(&mut out, name, region, &s);
        }
        out.push_str(&format!(
            "epe: mean |pred - gt| px; d1: % > 3 px and > 5% of gt; badT: % > T px (T = {}); mean: average over pairs; pooled: all pixels together\n",
            BAD_THRESHOLDS.map(|t| t.to_string()).join(", ")
        ));
        out
    }

    fn csv(&self, rows: &[Row]) -> String {
        let mut out = format!("pair,region,{}\n", COLUMNS.join(","));
        let line = |out: &mut String, name: &str, region: &str, s: &Scores| {
            let vals: Vec<String> = values(s).iter().map(|v| v.to_string()).collect();
            out.push_str(&format!(
                "{},{region},{},{}\n",
                csv_field(name),
                s.pixels,
                vals.join(",")
            ));
        };
        for r in rows {
            if let Ok(c) = &r.result {
                if let Some(s) = c.all.scores() {
                    line(&mut out, &r.name, "all", &s);
                }
                if let Some(s) = c.noc.and_then(|n| n.scores()) {
                    line(&mut out, &r.name, "noc", &s);
                }
            }
        }
        for (name, region, s) in self.summary_rows() {
            line(&mut out, name, region, &s);
        }
        out
    }

    fn json(&self, rows: &[Row]) -> String {
        use serde_json::{json, Value};
        let scores = scores_json;
        let pairs: Vec<Value> = rows
            .iter()
            .filter_map(|r| r.result.as_ref().ok().map(|c| (r, c)))
            .map(|(r, c)| {
                json!({
                    "pair": r.name,
                    "prediction": r.pred.display().to_string(),
                    "all": scores(c.all.scores()),
                    "noc": scores(c.noc.and_then(|n| n.scores())),
                })
            })
            .collect();
        let failed: Vec<Value> = rows
            .iter()
            .filter_map(|r| {
                r.result
                    .as_ref()
                    .err()
                    .map(|e| json!({"pair": r.name, "error": e}))
            })
            .collect();
        let v = json!({
            "pairs": pairs,
            "mean": {"all": scores(self.mean_all), "noc": scores(self.mean_noc)},
            "pooled": {"all": scores(self.pooled_all), "noc": scores(self.pooled_noc)},
            "failed": failed,
        });
        serde_json::to_string_pretty(&v).unwrap_or_default()
    }
}

/// One row's scores as a JSON object (`null` without any).
pub(crate) fn scores_json(s: Option<Scores>) -> serde_json::Value {
    use serde_json::{json, Value};
    let Some(s) = s else {
        return Value::Null;
    };
    let mut m = serde_json::Map::new();
    m.insert("pixels".into(), json!(s.pixels));
    for (k, v) in COLUMNS[1..].iter().zip(values(&s)) {
        // JSON has no infinity: an infinite EPE (non-finite predictions) is null.
        m.insert(
            (*k).into(),
            if v.is_finite() { json!(v) } else { Value::Null },
        );
    }
    Value::Object(m)
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
