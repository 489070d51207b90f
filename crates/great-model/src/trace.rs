//! Optional capture of named intermediate tensors, for tests that compare a forward pass
//! block by block with the torch reference (names follow the reference's INDEX.txt); the
//! stage timer of `--timings`; and the cancellation token a caller (the Python package on
//! Ctrl-C) sets to stop a run at the next [`Trace::check_cancel`]; and the progress of a
//! long run (stages and GRU iterations) for a progress bar.

use crate::{ModelError, Result};
use great_kernels::counters::MacCount;
use great_tensor::Tensor;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What a run tells its progress display: a stage has ended, or a GRU iteration begins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// The stage of this name (as in [`Trace::lap`]) is done.
    Stage(&'static str),
    /// Iteration `done + 1` of `of` begins (`done` are finished).
    Iteration { done: usize, of: usize },
}

/// The progress callback of [`Trace::with_progress`].
type ProgressFn = Box<dyn FnMut(Progress) + Send>;

/// The memory probe of [`Trace::with_memory_probe`]: the peak resident bytes and the
/// peak bytes held from the allocator since its previous call (it resets both as it reads
/// them).
pub type MemoryProbe = fn() -> StagePeaks;

/// One stage's (peak resident, peak held) bytes, where known.
pub type StagePeaks = (Option<u64>, Option<u64>);

/// Collects named intermediates when enabled, and per-stage wall times when asked;
/// costs nothing but a branch when off.
#[derive(Default)]
pub struct Trace {
    enabled: bool,
    tensors: BTreeMap<String, Tensor>,
    laps: Option<(Instant, Vec<(&'static str, Duration)>)>,
    /// With the laps: the kernels' multiply-adds at the last lap, and each stage's.
    macs: Option<(MacCount, Vec<MacCount>)>,
    memory: Option<(MemoryProbe, Vec<StagePeaks>)>,
    plan: crate::memory::MemoryPlan,
    cancel: Option<Arc<AtomicBool>>,
    progress: Option<ProgressFn>,
}

impl std::fmt::Debug for Trace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trace")
            .field("enabled", &self.enabled)
            .field("tensors", &self.tensors.len())
            .field("laps", &self.laps)
            .field("macs", &self.macs)
            .field("memory", &self.memory.as_ref().map(|(_, p)| p))
            .field("cancel", &self.cancel)
            .field("plan", &self.plan)
            .field("progress", &self.progress.is_some())
            .finish()
    }
}

impl Trace {
    pub fn off() -> Self {
        Self::default()
    }

    pub fn on() -> Self {
        Self {
            enabled: true,
            ..Self::default()
        }
    }

    /// No tensors, but wall time per stage (see [`Trace::lap`]).
    pub fn timed() -> Self {
        Self {
            laps: Some((Instant::now(), Vec::new())),
            macs: Some((great_kernels::counters::mac_count(), Vec::new())),
            ..Self::default()
        }
    }

    /// Ends the stage `name`: records the time since the previous lap (or creation).
    pub fn lap(&mut self, name: &'static str) {
        if let Some((last, laps)) = &mut self.laps {
            let now = Instant::now();
            laps.push((name, now - *last));
            *last = now;
        }
        if let Some((last, macs)) = &mut self.macs {
            let now = great_kernels::counters::mac_count();
            macs.push(now.since(*last));
            *last = now;
        }
        if let Some((probe, peaks)) = &mut self.memory {
            peaks.push(probe());
        }
        if let Some(p) = &mut self.progress {
            p(Progress::Stage(name));
        }
    }

    /// Runs under `plan` (how the stages trade time for memory; the default is whole maps).
    pub fn with_plan(mut self, plan: crate::memory::MemoryPlan) -> Self {
        self.plan = plan;
        self
    }

    /// The memory plan of the run.
    pub fn plan(&self) -> crate::memory::MemoryPlan {
        self.plan
    }

    /// Adds a per-stage memory reading: at every [`Trace::lap`], `probe` gives the peak
    /// resident bytes since the previous lap (see [`Trace::stage_peaks`]).
    pub fn with_memory_probe(mut self, probe: MemoryProbe) -> Self {
        probe();
        self.memory = Some((probe, Vec::new()));
        self
    }

    /// The peaks (resident, held) of each stage of [`Trace::laps`], in order, where a
    /// probe was given.
    pub fn stage_peaks(&self) -> &[StagePeaks] {
        self.memory.as_ref().map_or(&[], |(_, p)| p.as_slice())
    }

    /// Adds a progress callback, told of every stage's end and every GRU iteration.
    pub fn with_progress(mut self, f: impl FnMut(Progress) + Send + 'static) -> Self {
        self.progress = Some(Box::new(f));
        self
    }

    /// The start of GRU iteration `done + 1` of `of`: reports it to the progress callback
    /// and fails with [`ModelError::Cancelled`] once the cancellation token is set (see
    /// [`Trace::check_cancel`]). Every network's GRU loop calls it first in each iteration.
    pub fn iteration(&mut self, done: usize, of: usize) -> Result<()> {
        self.check_cancel()?;
        if let Some(p) = &mut self.progress {
            p(Progress::Iteration { done, of });
        }
        Ok(())
    }

    /// Adds a cancellation token: once `flag` is set (from any thread), the next
    /// [`Trace::check_cancel`] of the run fails with [`ModelError::Cancelled`].
    pub fn with_cancel(mut self, flag: Arc<AtomicBool>) -> Self {
        self.cancel = Some(flag);
        self
    }

    /// `Err(ModelError::Cancelled)` once the token of [`Trace::with_cancel`] is set; `Ok`
    /// without a token. The networks call it once per GRU iteration (the long part of a
    /// run), so a cancelled run ends within one iteration. Separate from [`Trace::lap`],
    /// which returns nothing and is not called inside the loops.
    pub fn check_cancel(&self) -> Result<()> {
        match &self.cancel {
            Some(flag) if flag.load(Ordering::Relaxed) => Err(ModelError::Cancelled),
            _ => Ok(()),
        }
    }

    /// The multiply-adds the kernels executed in each stage of [`Trace::laps`], in order
    /// (a timed trace's; see [`great_kernels::counters`] for what is counted). The count is
    /// process-wide: another run on other threads at the same time adds to it.
    pub fn stage_macs(&self) -> &[MacCount] {
        self.macs.as_ref().map_or(&[], |(_, m)| m.as_slice())
    }

    /// Stage times recorded by [`Trace::lap`], in order.
    pub fn laps(&self) -> &[(&'static str, Duration)] {
        self.laps.as_ref().map_or(&[], |(_, l)| l.as_slice())
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Records a copy of `t` under `name` (only when enabled).
    pub fn put(&mut self, name: impl Into<String>, t: &Tensor) {
        if self.enabled {
            self.tensors.insert(name.into(), t.clone());
        }
    }

    /// Records `t` built lazily (only when enabled).
    pub fn put_with(&mut self, name: impl Into<String>, f: impl FnOnce() -> Option<Tensor>) {
        if self.enabled {
            if let Some(t) = f() {
                self.tensors.insert(name.into(), t);
            }
        }
    }

    /// Records a left/right pair on the batch axis `[2, ...]` as `{name}.left`,
    /// `{name}.right`, `{name}.0` and `{name}.1` (only when enabled).
    pub fn put_pair(&mut self, name: &str, pair: &Tensor) -> great_tensor::Result<()> {
        if self.enabled {
            let halves = great_tensor::ops::split(pair, &[1, 1], 0)?;
            self.put(format!("{name}.left"), &halves[0]);
            self.put(format!("{name}.right"), &halves[1]);
            self.put(format!("{name}.0"), &halves[0]);
            self.put(format!("{name}.1"), &halves[1]);
        }
        Ok(())
    }

    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    pub fn into_map(self) -> BTreeMap<String, Tensor> {
        self.tensors
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_cancel_fails_once_the_token_is_set() {
        assert!(
            Trace::off().check_cancel().is_ok(),
            "no token: never cancelled"
        );
        let flag = Arc::new(AtomicBool::new(false));
        let trace = Trace::timed().with_cancel(flag.clone());
        assert!(trace.check_cancel().is_ok());
        flag.store(true, Ordering::Relaxed);
        assert!(matches!(trace.check_cancel(), Err(ModelError::Cancelled)));
    }
}
