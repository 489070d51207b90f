//! Every input great-fuzz ever found a problem with, kept in testdata/fuzz/ under a name
//! that says what it broke (`<target>_<what>.bin`), runs cleanly: no panic, allocations
//! within the target's budget, and refused (none of them is a valid file).

use great_fuzz::{check_one, testdata, Target};

#[global_allocator]
static ALLOC: great_fuzz::alloc::Tracking = great_fuzz::alloc::Tracking;

#[test]
fn found_inputs_stay_fixed() {
    let dir = testdata().join("fuzz");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "bin") {
            continue;
        }
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let target = Target::ALL
            .into_iter()
            .find(|t| name.starts_with(&format!("{}_", t.name())))
            .unwrap_or_else(|| panic!("{name}: name does not start with a target"));
        let bytes = std::fs::read(&p).unwrap();
        match check_one(target, &bytes) {
            Ok(false) => {}
            Ok(true) => panic!("{name}: accepted"),
            Err(e) => panic!("{name}: {e}"),
        }
        n += 1;
    }
    assert!(n >= 2, "only {n} regression inputs in {}", dir.display());
}
