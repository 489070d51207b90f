//! Checks on the files a run will write, made before any work: an output must not be one of
//! the run's inputs (after resolving symlinks, `..` and hard links), two outputs must not be
//! one file, and every output folder must exist and take files. A user's file is never
//! touched by a run that did not ask for it.

use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

/// A file the run reads and must never write.
struct Input {
    role: String,
    given: PathBuf,
}

/// (device, inode): the same file under two names, hard links included.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct FileId(u64, u64);

#[cfg(unix)]
fn file_id(path: &Path) -> Option<FileId> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path)
        .ok()
        .map(|m| FileId(m.dev(), m.ino()))
}

#[cfg(not(unix))]
fn file_id(_path: &Path) -> Option<FileId> {
    None
}

/// The absolute, symlink-free form of a path that may not exist yet: the longest existing
/// ancestor is canonicalised and the rest appended with `.` and `..` applied, so
/// `out/../L/a.png` and a symlinked folder both resolve to the file they would write.
pub fn resolve(path: &Path) -> PathBuf {
    if let Ok(p) = std::fs::canonicalize(path) {
        return p;
    }
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .unwrap_or_else(|_| PathBuf::from("."))
            .join(path)
    };
    // The longest prefix that exists is resolved by the file system (symlinks, and `..`
    // after a symlink); the rest cannot hold symlinks, so it is applied lexically.
    let parts: Vec<Component> = abs.components().collect();
    let mut split = 0;
    let mut prefix = PathBuf::new();
    for (i, c) in parts.iter().enumerate() {
        prefix.push(c.as_os_str());
        if std::fs::symlink_metadata(&prefix).is_ok() {
            split = i + 1;
        } else {
            break;
        }
    }
    let head: PathBuf = parts[..split].iter().map(|c| c.as_os_str()).collect();
    let mut out = std::fs::canonicalize(&head).unwrap_or(head);
    for c in &parts[split..] {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other.as_os_str()),
        }
    }
    out
}

/// The inputs of a run and the outputs it has claimed so far, indexed by resolved path and
/// by file id so that a batch of thousands of pairs is checked in linear time.
#[derive(Default)]
pub struct OutputGuard {
    inputs: Vec<Input>,
    input_by_path: HashMap<PathBuf, usize>,
    input_by_id: HashMap<FileId, usize>,
    outputs: HashMap<PathBuf, (String, PathBuf)>,
}

impl OutputGuard {
    pub fn new() -> Self {
        Self::default()
    }

    /// Registers a file the run reads (`role`: "left image", "weights", ...).
    pub fn input(&mut self, role: impl Into<String>, path: &Path) {
        let i = self.inputs.len();
        self.inputs.push(Input {
            role: role.into(),
            given: path.to_path_buf(),
        });
        self.input_by_path.entry(resolve(path)).or_insert(i);
        if let Some(id) = file_id(path) {
            self.input_by_id.entry(id).or_insert(i);
        }
    }

    /// Claims `path` as an output (`flag`: "-o", "--preview", ...): refused when it is one of
    /// the inputs, an output already claimed, or an existing folder.
    pub fn output(&mut self, flag: &str, path: &Path) -> Result<()> {
        let resolved = resolve(path);
        let hit = self
            .input_by_path
            .get(&resolved)
            .or_else(|| file_id(path).and_then(|id| self.input_by_id.get(&id)));
        if let Some(&i) = hit {
            let input = &self.inputs[i];
            bail!(
                "refusing to write {flag} {}: it is the {} {} (resolved: {}); choose another output path",
                path.display(),
                input.role,
                input.given.display(),
                resolved.display()
            );
        }
        if let Some((other_flag, other)) = self.outputs.get(&resolved) {
            bail!(
                "{flag} {} and {other_flag} {} are the same file: one would overwrite the other",
                path.display(),
                other.display()
            );
        }
        if path.is_dir() {
            bail!(
                "{flag} {}: is a folder; give a file name such as {}",
                path.display(),
                path.join("disp.pfm").display()
            );
        }
        self.outputs
            .insert(resolved, (flag.to_string(), path.to_path_buf()));
        Ok(())
    }
}

/// The folder a file will be written into (`.` for a bare name).
pub fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Checks that `dir` exists, is a folder and takes new files (a probe file is created and
/// removed at once), for the output named by `what`.
pub fn check_writable_dir(dir: &Path, what: &str) -> Result<()> {
    match std::fs::metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            bail!(
                "{what}: the folder {} does not exist (create it first)",
                dir.display()
            )
        }
        Err(e) => bail!("{what}: cannot use the folder {}: {e}", dir.display()),
        Ok(m) if !m.is_dir() => bail!("{what}: {} is not a folder", dir.display()),
        Ok(_) => {}
    }
    great_io::probe_writable(dir).with_context(|| format!("{what}: cannot write there"))?;
    Ok(())
}

/// For a folder that may not exist yet (created later, once there is something to write):
/// it is a folder if it exists, or its nearest existing ancestor is a writable folder.
pub fn check_creatable_dir(dir: &Path, what: &str) -> Result<()> {
    if dir.exists() {
        return check_writable_dir(dir, what);
    }
    let mut ancestor = dir.to_path_buf();
    loop {
        if !ancestor.pop() || ancestor.as_os_str().is_empty() {
            ancestor = PathBuf::from(".");
            break;
        }
        if std::fs::symlink_metadata(&ancestor).is_ok() {
            break;
        }
    }
    check_writable_dir(&ancestor, what)
        .with_context(|| format!("{what}: {} cannot be created", dir.display()))
}
