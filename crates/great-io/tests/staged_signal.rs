//! `remove_pending_files`, as the binary's signal handler calls it. Alone in this file (its
//! own test process) because it removes the temporaries of every thread of the process.

mod common;
use common::{listing, scratch};
use great_io::{remove_pending_files, StagedOutputs};

/// What the binary's signal handler does: every temporary not yet renamed is removed.
#[test]
fn remove_pending_files_clears_staged_temporaries() {
    let dir = scratch("staged_signal");
    let mut set = StagedOutputs::new();
    set.stage(&dir.join("a.pfm"), b"x").unwrap();
    set.stage(&dir.join("b.pfm"), b"y").unwrap();
    assert_eq!(listing(&dir).len(), 2);
    assert_eq!(remove_pending_files(), 2);
    assert!(listing(&dir).is_empty());
    // The set's own cleanup afterwards finds nothing and does not fail.
    drop(set);
}
