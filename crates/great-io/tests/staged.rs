//! All-or-nothing outputs: a set of staged files appears together or not at all, a failed
//! commit puts back the files it had already replaced, and temporaries never outlive a run
//! (dropped sets; `remove_pending_files` is in staged_signal.rs, a process of its own, because
//! it clears the temporaries of every thread).

mod common;
use common::{listing, scratch};
use great_io::{probe_writable, IoError, StagedOutputs};

#[test]
fn a_commit_puts_every_file_in_place() {
    let dir = scratch("staged_commit");
    std::fs::write(dir.join("a.pfm"), b"old a").unwrap();
    let mut set = StagedOutputs::new();
    set.stage(&dir.join("a.pfm"), b"new a").unwrap();
    set.stage(&dir.join("b.png"), b"new b").unwrap();
    // Staged, not yet visible: the old file is intact and b does not exist.
    assert_eq!(std::fs::read(dir.join("a.pfm")).unwrap(), b"old a");
    assert!(!dir.join("b.png").exists());
    set.commit().unwrap();
    assert_eq!(std::fs::read(dir.join("a.pfm")).unwrap(), b"new a");
    assert_eq!(std::fs::read(dir.join("b.png")).unwrap(), b"new b");
    assert_eq!(
        listing(&dir),
        ["a.pfm", "b.png"],
        "no temporary or backup left"
    );
}

/// The second rename fails (its temporary vanished): the first target gets its old
/// content back, a target that did not exist before is gone again, nothing stray remains.
#[test]
fn a_failed_commit_restores_what_it_replaced() {
    let dir = scratch("staged_restore");
    let (d1, d2) = (dir.join("one"), dir.join("two"));
    std::fs::create_dir_all(&d1).unwrap();
    std::fs::create_dir_all(&d2).unwrap();
    std::fs::write(d1.join("a.pfm"), b"old a").unwrap();
    let mut set = StagedOutputs::new();
    set.stage(&d1.join("a.pfm"), b"new a").unwrap();
    set.stage(&d1.join("c.npy"), b"new c").unwrap();
    set.stage(&d2.join("b.png"), b"new b").unwrap();
    for name in listing(&d2) {
        std::fs::remove_file(d2.join(name)).unwrap();
    }
    let e = set.commit().unwrap_err();
    assert!(matches!(e, IoError::Write { .. }), "{e}");
    assert!(e.to_string().contains("b.png"), "{e}");
    assert_eq!(std::fs::read(d1.join("a.pfm")).unwrap(), b"old a");
    assert_eq!(listing(&d1), ["a.pfm"], "c.npy undone, no backup left");
    assert!(listing(&d2).is_empty());
}

/// A target that is a folder fails before any rename; nothing else is touched.
#[test]
fn a_folder_in_the_way_fails_before_any_rename() {
    let dir = scratch("staged_folder");
    std::fs::write(dir.join("a.pfm"), b"old a").unwrap();
    std::fs::create_dir(dir.join("b.png")).unwrap();
    let mut set = StagedOutputs::new();
    set.stage(&dir.join("a.pfm"), b"new a").unwrap();
    set.stage(&dir.join("b.png"), b"new b").unwrap();
    let e = set.commit().unwrap_err();
    assert!(e.to_string().contains("b.png"), "{e}");
    assert_eq!(std::fs::read(dir.join("a.pfm")).unwrap(), b"old a");
    assert!(dir.join("b.png").is_dir());
    assert_eq!(listing(&dir), ["a.pfm", "b.png"]);
}

#[test]
fn dropping_a_set_removes_its_temporaries() {
    let dir = scratch("staged_drop");
    {
        let mut set = StagedOutputs::new();
        set.stage(&dir.join("a.pfm"), b"x").unwrap();
        assert_eq!(listing(&dir).len(), 1, "the temporary exists while staged");
    }
    assert!(listing(&dir).is_empty());
}

#[test]
fn the_same_target_twice_is_refused() {
    let dir = scratch("staged_twice");
    let mut set = StagedOutputs::new();
    set.stage(&dir.join("a.png"), b"x").unwrap();
    let e = set.stage(&dir.join("a.png"), b"y").unwrap_err();
    assert!(e.to_string().contains("twice"), "{e}");
    drop(set);
    assert!(listing(&dir).is_empty());
}

#[test]
fn probe_writable_leaves_nothing_and_names_a_missing_folder() {
    let dir = scratch("probe");
    probe_writable(&dir).unwrap();
    assert!(listing(&dir).is_empty());
    let e = probe_writable(&dir.join("missing")).unwrap_err();
    assert!(e.to_string().contains("missing"), "{e}");
}
