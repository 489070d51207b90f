//! The bounded fuzz run CI does: every target for a few seconds (GREAT_FUZZ_SECONDS in all,
//! default 24), allocation tracking on. Any panic, slow input or allocation over budget
//! fails the test and is printed with the input's size; a hang aborts the run.

use std::time::Duration;

use great_fuzz::{fuzz, table, Config, Target};

#[global_allocator]
static ALLOC: great_fuzz::alloc::Tracking = great_fuzz::alloc::Tracking;

#[test]
fn bounded_fuzz_run_finds_nothing() {
    let total: f64 = std::env::var("GREAT_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(24.0);
    let cfg = Config {
        per_target: Duration::from_secs_f64(total / Target::ALL.len() as f64),
        save_dir: Some(std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-findings")),
        ..Config::default()
    };
    assert!(
        great_fuzz::alloc::installed(),
        "tracking allocator not installed"
    );
    let stats = fuzz(&cfg);
    eprintln!("{}", table(&stats, true));
    let findings: Vec<String> = stats
        .iter()
        .flat_map(|s| &s.findings)
        .map(|f| {
            format!(
                "{} {}: {} ({} bytes{})",
                f.target.name(),
                f.kind,
                f.detail,
                f.input.len(),
                f.saved
                    .as_ref()
                    .map(|p| format!(", saved to {}", p.display()))
                    .unwrap_or_default()
            )
        })
        .collect();
    assert!(
        findings.is_empty(),
        "fuzz findings:\n{}",
        findings.join("\n")
    );
    for s in &stats {
        assert!(
            s.inputs > 50,
            "{}: only {} inputs ran",
            s.target.name(),
            s.inputs
        );
        assert!(
            s.accepted > 0,
            "{}: no input was accepted (seeds broken?)",
            s.target.name()
        );
    }
}
