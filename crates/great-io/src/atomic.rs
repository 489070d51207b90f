//! All-or-nothing output: files are written to temporaries beside their targets and renamed
//! into place together, so after a run every output path holds either its old content
//! (or nothing, if it had none) or a whole new file, also when one of several outputs fails
//! or the process is interrupted.

use crate::IoError;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// Every temporary or backup file this process has created and not yet renamed or removed.
///
/// A signal handler calls [`remove_pending_files`], which takes this lock: creating a
/// temporary and a whole [`StagedOutputs::commit`] hold it too, so an interruption sees
/// either no temporary or a registered one, and never a half-done commit.
static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn pending() -> MutexGuard<'static, Vec<PathBuf>> {
    // A panic while holding the lock leaves a list that is still valid; keep using it.
    PENDING.lock().unwrap_or_else(|p| p.into_inner())
}

fn forget(list: &mut Vec<PathBuf>, path: &Path) {
    if let Some(i) = list.iter().position(|p| p == path) {
        list.swap_remove(i);
    }
}

/// Removes every temporary file this process has not renamed into place yet (and every
/// backup of a commit in progress, after putting the old file back), and returns how many
/// it removed. For signal handlers: it waits for a commit in progress to finish first, so
/// outputs are never left half-committed. Errors are ignored (best effort on the way out).
pub fn remove_pending_files() -> usize {
    let mut list = pending();
    let n = list.len();
    for p in list.drain(..) {
        let _ = fs::remove_file(p);
    }
    n
}

/// One file written to its temporary and waiting for the commit.
#[derive(Debug)]
struct Staged {
    tmp: PathBuf,
    target: PathBuf,
}

/// A set of output files that appear together or not at all.
///
/// [`stage`](Self::stage) writes each file's bytes (already encoded: by now only I/O can
/// fail) to a fresh temporary beside its target and syncs it; [`commit`](Self::commit)
/// renames all of them into place. A commit that fails part-way puts back the files the
/// earlier renames replaced (hard-linked backups are taken first), so a failed run leaves
/// every pre-existing file as it was. Dropping a set without committing removes its
/// temporaries.
#[derive(Debug, Default)]
pub struct StagedOutputs {
    staged: Vec<Staged>,
}

impl StagedOutputs {
    pub fn new() -> Self {
        Self::default()
    }

    /// The targets staged so far.
    pub fn targets(&self) -> impl Iterator<Item = &Path> {
        self.staged.iter().map(|s| s.target.as_path())
    }

    /// Writes `bytes` to a temporary for `path`. Two stages of one path are an error.
    pub fn stage(&mut self, path: &Path, bytes: &[u8]) -> Result<(), IoError> {
        let wrap = |source| IoError::Write {
            path: path.to_path_buf(),
            source,
        };
        if self.staged.iter().any(|s| s.target == path) {
            return Err(wrap(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "the same output is written twice in one run",
            )));
        }
        let tmp = temp_path(path, "tmp");
        let mut file = {
            let mut list = pending();
            let f = OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&tmp)
                .map_err(wrap)?;
            list.push(tmp.clone());
            f
        };
        let written = write_and_sync(&mut file, bytes);
        drop(file);
        if let Err(e) = written {
            remove_tmp(&tmp);
            return Err(wrap(e));
        }
        self.staged.push(Staged {
            tmp,
            target: path.to_path_buf(),
        });
        Ok(())
    }

    /// Renames every staged file into place, all or none.
    pub fn commit(mut self) -> Result<(), IoError> {
        let staged = std::mem::take(&mut self.staged);
        let mut list = pending();
        // Backups of the files about to be replaced, taken before any rename.
        let mut backups: Vec<Option<PathBuf>> = Vec::with_capacity(staged.len());
        for s in &staged {
            match backup(&s.target, &mut list) {
                Ok(b) => backups.push(b),
                Err(e) => {
                    restore(&staged[..0], &backups, &mut list);
                    discard(&staged, &mut list);
                    return Err(IoError::Write {
                        path: s.target.clone(),
                        source: e,
                    });
                }
            }
        }
        for (i, s) in staged.iter().enumerate() {
            if let Err(e) = fs::rename(&s.tmp, &s.target) {
                restore(&staged[..i], &backups, &mut list);
                discard(&staged[i..], &mut list);
                return Err(IoError::Write {
                    path: s.target.clone(),
                    source: e,
                });
            }
            forget(&mut list, &s.tmp);
        }
        for b in backups.iter().flatten() {
            let _ = fs::remove_file(b);
            forget(&mut list, b);
        }
        Ok(())
    }
}

impl Drop for StagedOutputs {
    fn drop(&mut self) {
        if !self.staged.is_empty() {
            let mut list = pending();
            discard(&self.staged, &mut list);
        }
    }
}

fn write_and_sync(f: &mut File, bytes: &[u8]) -> std::io::Result<()> {
    f.write_all(bytes)?;
    // On disk before the rename makes the name visible: a crash must not leave a
    // complete-looking name over incomplete data.
    f.sync_all()
}

fn remove_tmp(tmp: &Path) {
    let _ = fs::remove_file(tmp);
    forget(&mut pending(), tmp);
}

/// A second name for an existing `target` (hard link; a copy where links are not
/// possible), registered as pending; `None` when there is nothing to keep.
fn backup(target: &Path, list: &mut Vec<PathBuf>) -> std::io::Result<Option<PathBuf>> {
    match fs::symlink_metadata(target) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e),
        Ok(m) if m.is_dir() => {
            return Err(std::io::Error::new(
                std::io::ErrorKind::IsADirectory,
                "a directory of that name exists",
            ))
        }
        Ok(_) => {}
    }
    let bak = temp_path(target, "bak");
    if fs::hard_link(target, &bak).is_err() {
        fs::copy(target, &bak)?;
    }
    list.push(bak.clone());
    Ok(Some(bak))
}

/// Undoes the renames of `done`: each target gets its backup back, or is removed if it had
/// none.
fn restore(done: &[Staged], backups: &[Option<PathBuf>], list: &mut Vec<PathBuf>) {
    for (s, b) in done.iter().zip(backups) {
        match b {
            Some(b) => {
                if fs::rename(b, &s.target).is_ok() {
                    forget(list, b);
                }
            }
            None => {
                let _ = fs::remove_file(&s.target);
            }
        }
    }
    for b in backups.iter().skip(done.len()).flatten() {
        let _ = fs::remove_file(b);
        forget(list, b);
    }
}

fn discard(staged: &[Staged], list: &mut Vec<PathBuf>) {
    for s in staged {
        let _ = fs::remove_file(&s.tmp);
        forget(list, &s.tmp);
    }
}

/// Writes `bytes` to `path` atomically (a one-file [`StagedOutputs`]).
///
/// The temporary lives in the same directory as `path`, because `rename` is only atomic
/// within one file system; its name carries the process id and a counter so that parallel
/// writers (threads, or several runs into one folder) never share a temporary.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    let mut set = StagedOutputs::new();
    set.stage(path, bytes)?;
    set.commit()
}

/// `<dir>/.<name>.<kind>-<pid>-<n>` beside `path`.
pub(crate) fn temp_path(path: &Path, kind: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".into());
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp_name = format!(".{name}.{kind}-{}-{n}", std::process::id());
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(tmp_name),
        _ => PathBuf::from(tmp_name),
    }
}

/// Checks that a new file can be created in `dir` (creates a registered temporary there and
/// removes it at once): the honest test of "writable", which permission bits alone are not
/// (read-only mounts, ACLs, root).
pub fn probe_writable(dir: &Path) -> Result<(), IoError> {
    let tmp = temp_path(&dir.join("write-probe"), "tmp");
    let created = {
        let mut list = pending();
        let f = OpenOptions::new().write(true).create_new(true).open(&tmp);
        if f.is_ok() {
            list.push(tmp.clone());
        }
        f
    };
    match created {
        Ok(f) => {
            drop(f);
            remove_tmp(&tmp);
            Ok(())
        }
        Err(source) => Err(IoError::Write {
            path: dir.to_path_buf(),
            source,
        }),
    }
}
