//! `great_infer.load` and the `Network` it returns: the CLI's load (`load_engine`) and
//! run (`Engine::infer`) with Python arguments, the GIL released while a network runs.

use crate::arrays::{image_from_numpy, map_to_numpy};
use crate::errors;
use great_model::network::check_pair;
use great_model::{
    LoadOptions, LoadedModel, ModelKind, Precision, RunConfig, StereoModel, StereoOutput, Trace,
};
use great_weights::Weights;
use numpy::PyArray2;
use pyo3::exceptions::{PyMemoryError, PyUserWarning};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

/// The official evaluators' maximum disparity (the CLI's `--max-disp` default).
const DEFAULT_MAX_DISP: usize = 192;
/// The CLI's bounds (great-infer's limits.rs): more iterations are a typo, not a choice.
const ITERS_WARN: usize = 128;
const ITERS_MAX: usize = 10_000;
const THREADS_PER_CORE_MAX: usize = 4;
/// How long the waiting thread sleeps without the GIL between two looks at Python's
/// signals: the delay of Ctrl-C before the run is told to stop.
const SIGNAL_SLICE: Duration = Duration::from_millis(20);

/// Where the weights come from; kept to build the network again for another max_disp.
#[derive(Clone)]
enum Source {
    Synth(u64),
    File(PathBuf),
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn check_iters(n: i64) -> PyResult<usize> {
    if n < 1 {
        return Err(errors::value(format!("iters must be at least 1, got {n}")));
    }
    let n = n as usize;
    if n > ITERS_MAX {
        return Err(errors::value(format!(
            "iters {n}: more than {ITERS_MAX} GRU iterations is not a useful setting (the official evaluators use 32; each iteration is about 0.6 s at 384x1248)"
        )));
    }
    Ok(n)
}

fn check_max_disp(v: i64) -> PyResult<usize> {
    if v < 1 || v % 32 != 0 {
        let hint = if v < 1 {
            192
        } else {
            (v as usize).div_ceil(32) * 32
        };
        return Err(errors::value(format!(
            "max_disp must be a positive multiple of 32 (e.g. 192, the default, or {hint}), got {v}"
        )));
    }
    Ok(v as usize)
}

fn check_threads(n: i64) -> PyResult<usize> {
    let max = THREADS_PER_CORE_MAX * cores();
    if n < 1 {
        return Err(errors::value(format!(
            "threads must be at least 1, got {n}"
        )));
    }
    if n as usize > max {
        return Err(errors::value(format!(
            "threads {n} is far more than the {} cores here (at most {max}); leave it out to use every core",
            cores()
        )));
    }
    Ok(n as usize)
}

/// Runs `job` on a worker thread with the GIL released; meanwhile this thread wakes every
/// [`SIGNAL_SLICE`] to let Python handle signals. On an exception there (Ctrl-C:
/// `KeyboardInterrupt`) `cancel` is set, the worker is waited for (it stops at the next
/// [`Trace::check_cancel`]) and the exception is raised. A panic in the worker becomes
/// `great_infer.Error`, never a crash.
fn run_released<T: Send>(
    py: Python<'_>,
    cancel: &AtomicBool,
    job: impl FnOnce() -> PyResult<T> + Send,
) -> PyResult<T> {
    let (tx, rx) = mpsc::channel();
    std::thread::scope(|s| {
        s.spawn(move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(job));
            let _ = tx.send(r);
        });
        let mut rx = rx;
        let mut interrupted: Option<PyErr> = None;
        loop {
            // The receiver goes into the GIL-free closure and comes back (it is not Sync).
            let (back, got) = py.allow_threads(move || {
                let got = rx.recv_timeout(SIGNAL_SLICE);
                (rx, got)
            });
            rx = back;
            match got {
                Ok(result) => {
                    if let Some(e) = interrupted {
                        return Err(e);
                    }
                    return match result {
                        Ok(r) => r,
                        Err(panic) => {
                            let what = panic
                                .downcast_ref::<&str>()
                                .map(|s| s.to_string())
                                .or_else(|| panic.downcast_ref::<String>().cloned())
                                .unwrap_or_default();
                            Err(errors::internal(format!(
                                "internal error in great-infer (please report): {what}"
                            )))
                        }
                    };
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if interrupted.is_none() {
                        if let Err(e) = py.check_signals() {
                            cancel.store(true, Ordering::Relaxed);
                            interrupted = Some(e);
                        }
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(errors::internal("the worker thread ended without a result"))
                }
            }
        }
    })
}

/// Serialises the builds of this process: the precision weights are packed in is a
/// process-wide setting read while a network is built, so each build sets its own under
/// this lock.
static BUILD: Mutex<()> = Mutex::new(());

/// The load the CLI does in `load_engine`, minus its printing, with the weights packed in
/// `precision`.
fn load_from(
    source: &Source,
    kind: Option<ModelKind>,
    max_disp: usize,
    strict: bool,
    precision: Precision,
) -> PyResult<LoadedModel> {
    let _build = BUILD.lock().unwrap_or_else(|e| e.into_inner());
    great_model::precision::set_weight_precision(precision)
        .map_err(|e| errors::value(e.to_string()))?;
    let opts = LoadOptions {
        model: kind,
        config: RunConfig { max_disp },
        strict,
    };
    match source {
        Source::Synth(seed) => great_model::load_synth(*seed, &opts).map_err(errors::model),
        Source::File(path) => {
            let w = Weights::from_file(path).map_err(errors::weights)?;
            great_model::load_model(w, &opts).map_err(errors::model)
        }
    }
}

/// What `Network.info` returns, computed once at load.
struct Info {
    parameters: u64,
    source: String,
    detection: Option<String>,
    applied: usize,
    unused: Vec<String>,
    training_only: usize,
    alias_warnings: Vec<String>,
    prefix_stripped: bool,
    report_text: String,
}

/// A loaded network; call it on a pair: `disp = net(left, right)`. Several Python threads
/// may call one network at once.
#[pyclass(frozen, module = "great_infer", name = "Network")]
pub struct Network {
    kind: ModelKind,
    source: Source,
    strict: bool,
    max_disp: usize,
    max_memory: Option<u64>,
    /// `memory_plan=`: the plans a pair may run under (the CLI's --memory-plan).
    memory_plan: great_model::PlanChoice,
    /// `precision=`: the CLI's --precision, for every build of this network.
    precision: Precision,
    threads: Option<usize>,
    /// Its own worker threads (`threads=N`); `None`: rayon's global pool (all cores), as
    /// the CLI without `--threads`.
    pool: Option<rayon::ThreadPool>,
    /// The network built for each max_disp asked for so far (the first: load's).
    models: Mutex<Vec<(usize, Arc<dyn StereoModel>)>>,
    info: Info,
}

impl Network {
    fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }

    /// The network for `max_disp`, built from the same weights the first time it is asked
    /// for (the disparity range is fixed when a network is built).
    fn model_for(&self, max_disp: usize) -> PyResult<Arc<dyn StereoModel>> {
        let mut models = self
            .models
            .lock()
            .map_err(|_| errors::internal("a previous build failed midway"))?;
        if let Some((_, m)) = models.iter().find(|(d, _)| *d == max_disp) {
            return Ok(m.clone());
        }
        let loaded = load_from(
            &self.source,
            Some(self.kind),
            max_disp,
            self.strict,
            self.precision,
        )?;
        let m: Arc<dyn StereoModel> = Arc::from(loaded.model);
        models.push((max_disp, m.clone()));
        Ok(m)
    }

    /// Checks the arguments as the CLI does, then runs the network without the GIL.
    fn run(
        &self,
        py: Python<'_>,
        left: &Bound<'_, PyAny>,
        right: &Bound<'_, PyAny>,
        iters: Option<i64>,
        max_disp: Option<i64>,
    ) -> PyResult<StereoOutput> {
        let iters = match iters {
            Some(n) => check_iters(n)?,
            None => self.kind.network().default_iters,
        };
        if iters > ITERS_WARN {
            let msg = format!("iters {iters}: the official evaluators use 32 iterations; time grows linearly with the count");
            let msg = std::ffi::CString::new(msg).unwrap_or_default();
            PyErr::warn(py, &py.get_type::<PyUserWarning>(), &msg, 1)?;
        }
        let max_disp = match max_disp {
            Some(v) => check_max_disp(v)?,
            None => self.max_disp,
        };
        let l = image_from_numpy("left", left)?;
        let r = image_from_numpy("right", right)?;
        let padder = check_pair(&l, &r, iters).map_err(errors::model)?;
        let (_, _, h, w) = l
            .dims4("left")
            .map_err(|e| errors::internal(e.to_string()))?;
        let (_, padded_w) = padder.padded();
        let limit = padded_w.max(DEFAULT_MAX_DISP);
        if max_disp > limit {
            return Err(errors::value(format!(
                "max_disp {max_disp} is larger than the image ({padded_w} px wide after padding): a disparity cannot exceed the width; use at most {limit}"
            )));
        }
        let plan = self.check_memory(h, w, max_disp)?;
        if plan.is_lean() {
            // As the CLI: under the lean plan freed bands go back to the kernel.
            great_host::return_freed_blocks();
        } else {
            // As the CLI, freed memory is reused during the pair; unlike the CLI, the
            // process is the caller's, so it goes back once the pair is done.
            great_host::keep_freed_memory();
        }
        let cancel = Arc::new(AtomicBool::new(false));
        let token = cancel.clone();
        let out = run_released(py, &cancel, move || {
            self.install(move || {
                let model = self.model_for(max_disp)?;
                let mut trace = Trace::off().with_cancel(token).with_plan(plan);
                model
                    .infer_owned(l, r, iters, &mut trace)
                    .map_err(errors::model)
            })
        });
        great_host::give_back_freed_memory();
        out
    }

    /// The CLI's memory guard and plan: the first plan `memory_plan` allows whose
    /// estimated peak fits the memory available (or `max_memory`); a pair that none fits
    /// is refused before any compute.
    fn check_memory(
        &self,
        h: usize,
        w: usize,
        max_disp: usize,
    ) -> PyResult<great_model::MemoryPlan> {
        let fits = |need| great_host::over_budget(need, self.max_memory).is_none();
        let (plan, need) = match great_model::choose_plan(
            self.kind,
            (h, w),
            max_disp,
            self.memory_plan,
            self.install(rayon::current_num_threads),
            fits,
        ) {
            Ok((plan, _)) => return Ok(plan),
            Err(refused) => refused,
        };
        match great_host::over_budget(need, self.max_memory) {
            Some((limit, given)) => {
                let whose = if given {
                    "max_memory"
                } else {
                    "available memory"
                };
                let how = if plan.is_lean() {
                    "in the lean memory plan"
                } else {
                    "(memory_plan=\"whole\")"
                };
                Err(PyMemoryError::new_err(format!(
                    "{w}x{h} with {} and max_disp {max_disp} needs about {} at its peak {how}, more than the {} {whose}; use smaller images or a lower max_disp, or load(..., max_memory=BYTES) if you know more is available",
                    self.kind,
                    great_host::mib(need),
                    great_host::mib(limit)
                )))
            }
            None => Ok(plan),
        }
    }
}

#[pymethods]
impl Network {
    /// The disparity of a rectified pair: HxW float32, at the input size.
    #[pyo3(signature = (left, right, iters=None, max_disp=None))]
    fn __call__<'py>(
        &self,
        py: Python<'py>,
        left: &Bound<'py, PyAny>,
        right: &Bound<'py, PyAny>,
        iters: Option<i64>,
        max_disp: Option<i64>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let out = self.run(py, left, right, iters, max_disp)?;
        map_to_numpy(py, out.disparity)
    }

    /// `(disparity, init)`: the disparity and the official forward's first output, at 1/4
    /// of the padded size (1/8 for raft-stereo-realtime; IGEV family: the initial disparity before any GRU iteration;
    /// RAFT family: the final low-resolution x-flow, i.e. minus the disparity).
    #[pyo3(signature = (left, right, iters=None, max_disp=None))]
    fn infer_with_init<'py>(
        &self,
        py: Python<'py>,
        left: &Bound<'py, PyAny>,
        right: &Bound<'py, PyAny>,
        iters: Option<i64>,
        max_disp: Option<i64>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let out = self.run(py, left, right, iters, max_disp)?;
        let disp = map_to_numpy(py, out.disparity)?;
        let init = map_to_numpy(py, out.low_res)?;
        PyTuple::new(py, [disp.into_any(), init.into_any()])
    }

    /// The network's name (`great-igev`, ...).
    #[getter]
    fn name(&self) -> &'static str {
        self.kind.name()
    }

    /// Iterations a call runs when `iters` is left out (the upstream evaluation setting).
    #[getter]
    fn default_iters(&self) -> usize {
        self.kind.network().default_iters
    }

    /// The network, its size and the report of the load, as a dict.
    #[getter]
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let net = self.kind.network();
        let i = &self.info;
        let d = PyDict::new(py);
        d.set_item("name", net.name)?;
        d.set_item("title", net.title)?;
        d.set_item("repo", net.repo)?;
        d.set_item("parameters", i.parameters)?;
        d.set_item("default_iters", net.default_iters)?;
        d.set_item("max_disp", self.max_disp)?;
        d.set_item(
            "threads",
            self.threads.unwrap_or_else(rayon::current_num_threads),
        )?;
        d.set_item("weights", &i.source)?;
        d.set_item("detection", &i.detection)?;
        let r = PyDict::new(py);
        r.set_item("applied", i.applied)?;
        r.set_item("unused", i.unused.len())?;
        r.set_item("training_only", i.training_only)?;
        r.set_item("unused_keys", PyList::new(py, &i.unused)?)?;
        r.set_item("alias_warnings", PyList::new(py, &i.alias_warnings)?)?;
        r.set_item("prefix_stripped", i.prefix_stripped)?;
        r.set_item("text", &i.report_text)?;
        d.set_item("report", r)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!(
            "<great_infer.Network {} ({}) from {}>",
            self.kind.name(),
            self.kind.network().title,
            self.info.source
        )
    }
}

/// Loads a checkpoint (.pth, safetensors, or "synth:SEED") as the CLI does: the network is
/// told from the keys unless `model` names one.
#[pyfunction]
#[pyo3(signature = (weights, model=None, threads=None, max_disp=192, strict=false, max_memory=None, memory_plan="auto", precision="f32"))]
#[allow(clippy::too_many_arguments)]
pub fn load(
    py: Python<'_>,
    weights: PathBuf,
    model: Option<&str>,
    threads: Option<i64>,
    max_disp: i64,
    strict: bool,
    max_memory: Option<u64>,
    memory_plan: &str,
    precision: &str,
) -> PyResult<Network> {
    let precision: Precision = precision.parse().map_err(errors::value)?;
    let memory_plan = great_model::PlanChoice::from_name(memory_plan).ok_or_else(|| {
        errors::value(format!(
            "memory_plan must be \"auto\", \"whole\" or \"lean\", got {memory_plan:?}"
        ))
    })?;
    let threads = threads.map(check_threads).transpose()?;
    let max_disp = check_max_disp(max_disp)?;
    let requested = match model {
        Some(name) => Some(ModelKind::from_name(name).ok_or_else(|| {
            errors::value(format!(
                "unknown model {name:?}; known: {}",
                ModelKind::names().join(", ")
            ))
        })?),
        None => None,
    };
    let spec = weights.to_string_lossy().into_owned();
    let source = match spec.strip_prefix("synth:") {
        Some(seed) => Source::Synth(seed.parse().map_err(|_| {
            errors::value(format!("synth:SEED needs an integer seed, got {seed:?}"))
        })?),
        None => Source::File(weights),
    };
    let pool = match threads {
        Some(n) => Some(
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| errors::internal(format!("cannot start the worker threads: {e}")))?,
        ),
        None => None,
    };
    let never = AtomicBool::new(false);
    // Built in the network's own pool, as the CLI builds under --threads.
    let loaded = {
        let source = &source;
        let pool = &pool;
        run_released(py, &never, move || {
            let job = move || load_from(source, requested, max_disp, strict, precision);
            match pool {
                Some(p) => p.install(job),
                None => job(),
            }
        })?
    };
    let report = &loaded.report;
    let info = Info {
        parameters: loaded.kind.parameter_count(),
        source: report.source.clone(),
        detection: loaded.detection.clone(),
        applied: report.applied.len(),
        unused: report.unused.clone(),
        training_only: report.optional_unused.len(),
        alias_warnings: report.alias_warnings.clone(),
        prefix_stripped: report.prefix_stripped,
        report_text: report.to_string(),
    };
    if !report.unused.is_empty() {
        // The CLI's warning, through Python's warnings.
        let msg = format!(
            "{} checkpoint keys are not used by {} (use strict=True to fail):\n{report}",
            report.unused.len(),
            loaded.kind
        );
        let msg = std::ffi::CString::new(msg).unwrap_or_default();
        PyErr::warn(py, &py.get_type::<PyUserWarning>(), &msg, 1)?;
    }
    let model: Arc<dyn StereoModel> = Arc::from(loaded.model);
    Ok(Network {
        kind: loaded.kind,
        source,
        strict,
        max_disp,
        max_memory,
        memory_plan,
        precision,
        threads,
        pool,
        models: Mutex::new(vec![(max_disp, model)]),
        info,
    })
}
