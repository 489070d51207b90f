//! A counting global allocator: live bytes, the peak since the last reset, and a hard cap.
//!
//! A binary that wants allocation checks installs it with
//! `#[global_allocator] static A: great_fuzz::alloc::Tracking = great_fuzz::alloc::Tracking;`.
//! Without it the counters stay at zero and the runner reports tracking as off.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static LARGEST: AtomicUsize = AtomicUsize::new(0);

/// No single request may exceed this while fuzzing (16 GiB): such a request would be a
/// bug, and failing it (an abort, with Rust's "memory allocation failed" message) is better
/// than letting it take the machine.
pub const HARD_CAP: usize = 16 << 30;

/// The counting allocator (forwards to the system allocator).
pub struct Tracking;

unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > HARD_CAP {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            add(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > HARD_CAP {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            add(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > HARD_CAP {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_sub(layout.size(), Relaxed);
            add(new_size);
        }
        p
    }
}

fn add(n: usize) {
    let live = LIVE.fetch_add(n, Relaxed) + n;
    PEAK.fetch_max(live, Relaxed);
    LARGEST.fetch_max(n, Relaxed);
}

/// Starts a new measurement: the peak becomes the bytes live now, which are returned.
pub fn reset() -> usize {
    let live = LIVE.load(Relaxed);
    PEAK.store(live, Relaxed);
    LARGEST.store(0, Relaxed);
    live
}

/// The most bytes live at once since [`reset`].
pub fn peak() -> usize {
    PEAK.load(Relaxed)
}

/// The largest single request since [`reset`].
pub fn largest() -> usize {
    LARGEST.load(Relaxed)
}

/// Whether the tracking allocator is installed (something is live once it is).
pub fn installed() -> bool {
    let probe = vec![0u8; 64];
    let on = LIVE.load(Relaxed) >= probe.len();
    drop(probe);
    on
}
