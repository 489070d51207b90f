//! great-host: what great-infer needs from the process it runs in, shared by the CLI and
//! the Python package (great-py) so that both run the networks the same way: the global
//! allocator that asks the kernel for transparent huge pages for large blocks (which
//! matters for speed, see [`HugePageHint`]), the peak resident size (for timings and
//! `eval`), and the memory still available (for the memory guard before a pair runs).

/// Peak resident set size in bytes (Linux: VmHWM of /proc/self/status).
pub fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// A size field of /proc/self/status ("VmHWM:", "VmRSS:"), in bytes.
fn status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets the peak resident size to the current one (Linux: `5` to /proc/self/clear_refs),
/// so that the next [`peak_rss_bytes`] is the peak since now; false where that is not
/// possible (the peak then stays the process's).
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Freed blocks of at least this many bytes go back to the kernel at once after
/// [`return_freed_blocks`].
const RETURN_FREED_MIN: usize = 1 << 20;

/// Makes the C allocator (glibc) give every block of 1 MiB or more its own mapping, which
/// goes back to the kernel when the block is freed. By default glibc raises that
/// threshold (up to 32 MiB) each time a large block is freed, and the blocks below it
/// then come from its heap, where freed ones stay resident: at Middlebury-F under the
/// lean plan, whose bands are 1-100 MiB blocks that come and go, 105 MiB of
/// Selective-IGEV's peak resident memory was such freed blocks (3062 against 2957 MiB).
/// For the lean plan: each new large block then costs its page faults (its huge pages,
/// see [`HugePageHint`]): about 3% more time over a 3-iteration run there. Once set it
/// stays for the process. Returns whether the allocator took it.
///
/// Undoes [`keep_freed_memory`] first ([`give_back_freed_memory`]).
pub fn return_freed_blocks() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        give_back_freed_memory();
        // SAFETY: mallopt only sets an allocator parameter.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, RETURN_FREED_MIN as libc::c_int) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// glibc's own defaults of the parameters [`keep_freed_memory`] changes.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const GLIBC_DEFAULT_MMAP_MAX: libc::c_int = 65536;
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const GLIBC_DEFAULT_TRIM_THRESHOLD: libc::c_int = 128 * 1024;

/// Whether [`keep_freed_memory`] may act (`GREAT_KEEP_FREED`, read by [`configure_allocator`]).
static KEEP_FREED_ON: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);
/// Whether it did (until [`give_back_freed_memory`]).
static KEEP_FREED_SET: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes the C allocator (glibc) keep freed memory for the program's next blocks: no block
/// gets a mapping of its own (by default every block over 32 MiB does, and goes back to
/// the kernel when freed) and the heap is not trimmed. A network's tensors come and go by
/// the hundred; each block that went back to the kernel comes back as fresh pages, which
/// the kernel must fault in, clear and, for huge pages, often compact memory for. On the
/// 2-core AMD EPYC Zen 5 VM a GREAT-IGEV pair at 384x1248 took 2.6 GB of fresh pages for
/// a 0.9 GB peak (1046 huge-page faults), 0.9 GB when freed memory is kept (270), and its
/// system time went from 2.0-2.9 to 0.6-0.8 s; the peak resident size grew by 1-4% at
/// that size, 8% for IGEV-Stereo at 1.5 MP (docs/performance.md, issue 28, tenth round).
/// For whole-map runs; the lean plan, which is about the peak, calls
/// [`return_freed_blocks`] instead. `GREAT_KEEP_FREED=0` (or `off`) leaves glibc's
/// defaults; [`give_back_freed_memory`] undoes it. Returns whether the allocator took it.
pub fn keep_freed_memory() -> bool {
    if !KEEP_FREED_ON.load(std::sync::atomic::Ordering::Relaxed) {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets allocator parameters.
        let set = unsafe {
            libc::mallopt(libc::M_MMAP_MAX, 0) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
        };
        KEEP_FREED_SET.store(set, std::sync::atomic::Ordering::Relaxed);
        set
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Makes every thread allocate from glibc's one main heap instead of an arena of its own
/// (glibc makes up to 8 a core), for a process that is ours alone (the CLI), before its
/// threads start. With freed memory kept ([`keep_freed_memory`]), free memory in one
/// thread's arena cannot serve another's blocks: GREAT-Selective's peak at 384x1248 was
/// 950 MiB with arenas, 917 with one heap (910 with glibc's defaults), and the run no
/// slower (the kernels allocate outside their loops). Returns whether the allocator took it.
pub fn use_one_heap() -> bool {
    if !KEEP_FREED_ON.load(std::sync::atomic::Ordering::Relaxed) {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets an allocator parameter.
        unsafe { libc::mallopt(libc::M_ARENA_MAX, 1) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Undoes [`keep_freed_memory`]: glibc's default mapping count and trim threshold again
/// (its dynamic mmap threshold, which setting them turns off, stays off: blocks over the
/// threshold it had get their own mappings), and the free memory it kept given back to
/// the kernel (malloc_trim). For a caller that goes on with other work after a
/// pair (the Python package, whose process is the user's); nothing where it was not set.
pub fn give_back_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if KEEP_FREED_SET.swap(false, std::sync::atomic::Ordering::Relaxed) {
            // SAFETY: mallopt only sets allocator parameters; malloc_trim only gives free
            // memory of the heap back to the kernel.
            unsafe {
                libc::mallopt(libc::M_MMAP_MAX, GLIBC_DEFAULT_MMAP_MAX);
                libc::mallopt(libc::M_TRIM_THRESHOLD, GLIBC_DEFAULT_TRIM_THRESHOLD);
                libc::malloc_trim(0);
            }
        }
    }
}

/// Blocks of at least this many bytes are marked for transparent huge pages (the 2 MiB
/// pages wholly inside them). Below it a block holds at most one huge page, and the small
/// tensors and scratch buffers gain nothing.
const HUGE_PAGE_HINT_MIN: usize = 4 << 20;

/// The transparent huge page size on x86-64 Linux.
#[cfg(target_os = "linux")]
const HUGE_PAGE: usize = 2 << 20;

/// When large blocks are marked ([`configure_allocator`] sets it once at start-up):
/// [`HUGE_PAGES_AUTO`] (while freed memory is not kept), always, or never.
static HUGE_PAGES: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(HUGE_PAGES_AUTO);
const HUGE_PAGES_AUTO: u8 = 0;
const HUGE_PAGES_ALWAYS: u8 = 1;
const HUGE_PAGES_NEVER: u8 = 2;

/// The allocator's settings from the environment, before any large allocation:
/// `GREAT_HUGE_PAGES` (`1` or `on`: the huge-page hint on every large block; `0` or
/// `off`: on none; unset: while freed memory is not kept, see [`HugePageHint`]) and
/// `GREAT_KEEP_FREED` (`0` or `off` turns [`keep_freed_memory`] and [`use_one_heap`] off).
pub fn configure_allocator() {
    let var = |name| std::env::var(name).ok();
    let off = |name| matches!(var(name).as_deref(), Some("0" | "off"));
    let on = |name| matches!(var(name).as_deref(), Some("1" | "on"));
    set_huge_pages(if on("GREAT_HUGE_PAGES") {
        HUGE_PAGES_ALWAYS
    } else if off("GREAT_HUGE_PAGES") {
        HUGE_PAGES_NEVER
    } else {
        HUGE_PAGES_AUTO
    });
    KEEP_FREED_ON.store(
        !off("GREAT_KEEP_FREED"),
        std::sync::atomic::Ordering::Relaxed,
    );
}

fn set_huge_pages(mode: u8) {
    HUGE_PAGES.store(mode, std::sync::atomic::Ordering::Relaxed);
}

/// Whether a large block handed out now gets the huge-page hint.
fn huge_pages_now() -> bool {
    use std::sync::atomic::Ordering::Relaxed;
    match HUGE_PAGES.load(Relaxed) {
        HUGE_PAGES_ALWAYS => true,
        HUGE_PAGES_NEVER => false,
        _ => !KEEP_FREED_SET.load(Relaxed),
    }
}

/// The system allocator, with every block of [`HUGE_PAGE_HINT_MIN`] or more marked
/// `MADV_HUGEPAGE` as it is handed out while the process gives freed blocks back to the
/// kernel (not after [`keep_freed_memory`]; `GREAT_HUGE_PAGES` overrides, see
/// [`configure_allocator`]).
///
/// Why: when freed blocks go back to the kernel, a pair's tensors come back as fresh
/// pages again and again: a fresh 4 KiB page costs the kernel a fault and a clear (about
/// 3 us each on the 2-core AMD EPYC Zen 2 VM), and a GREAT-IGEV pair at 384x1248 touched
/// 0.85 M of them (3.3 GB); a 2 MiB page costs one fault: 0.85 M -> 0.12 M faults, system
/// time 2.7-3.3 -> 1.4 s. With freed memory kept, a pair touches each page of its peak
/// once, and on the Zen 5 VM (a guest whose free 2 MiB blocks go back to its host) a
/// fresh huge page cost 1.6-3.1 ms per MiB against 0.5-0.6 for small pages: system time
/// 2.0-2.8 -> 0.7-1.2 s a pair with the hint off, the kept memory no slower to compute on
/// (docs/performance.md, issue 28, eleventh round). Only the huge pages wholly inside a
/// block are marked, so no page outside a block is made resident and the peak stays where
/// it was. Where THP is off (`never`) or not built into the kernel, the hint does nothing.
pub struct HugePageHint;

impl HugePageHint {
    #[cfg(target_os = "linux")]
    fn advise(p: *mut u8, size: usize) {
        if p.is_null() || size < HUGE_PAGE_HINT_MIN || !huge_pages_now() {
            return;
        }
        let start = (p as usize).next_multiple_of(HUGE_PAGE);
        let end = (p as usize + size) / HUGE_PAGE * HUGE_PAGE;
        if end > start {
            // SAFETY: [start, end) lies inside the block just allocated; MADV_HUGEPAGE only
            // changes how its future faults are served, never its contents. A failure
            // (a kernel without THP) leaves the pages as they were, which is fine.
            unsafe {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
            }
        }
    }

    #[cfg(not(target_os = "linux"))]
    fn advise(_p: *mut u8, _size: usize) {}
}

/// Bytes the program holds from the allocator now, and the most since the last
/// [`stage_peak_heap`]: what the tensors need, beside the resident size (which also
/// counts what the allocator keeps of freed blocks).
static HEAP_NOW: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static HEAP_PEAK: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

fn heap_grew(size: usize) {
    use std::sync::atomic::Ordering::Relaxed;
    let now = HEAP_NOW.fetch_add(size, Relaxed) + size;
    HEAP_PEAK.fetch_max(now, Relaxed);
}

fn heap_shrank(size: usize) {
    HEAP_NOW.fetch_sub(size, std::sync::atomic::Ordering::Relaxed);
}

/// The most bytes held from the allocator (through [`HugePageHint`]) since the previous
/// call, and that peak reset to now; `None` when the allocator is not [`HugePageHint`].
/// `--timings`' per-stage reading: unlike a reset of the kernel's resident peak (VmHWM,
/// also what a parent's wait4 reports as the process's peak), it changes nothing outside
/// the process.
pub fn stage_peak_heap() -> Option<u64> {
    use std::sync::atomic::Ordering::Relaxed;
    let peak = HEAP_PEAK.swap(HEAP_NOW.load(Relaxed), Relaxed);
    (peak > 0).then_some(peak as u64)
}

// SAFETY: every block comes from and goes back to `System` unchanged; the hint does not
// touch the memory, and the byte counts are only counts.
unsafe impl std::alloc::GlobalAlloc for HugePageHint {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: forwarded as received.
        let p = unsafe { std::alloc::System.alloc(layout) };
        if !p.is_null() {
            heap_grew(layout.size());
        }
        Self::advise(p, layout.size());
        p
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: forwarded as received.
        let p = unsafe { std::alloc::System.alloc_zeroed(layout) };
        if !p.is_null() {
            heap_grew(layout.size());
        }
        Self::advise(p, layout.size());
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: std::alloc::Layout) {
        heap_shrank(layout.size());
        // SAFETY: forwarded as received.
        unsafe { std::alloc::System.dealloc(p, layout) }
    }

    unsafe fn realloc(&self, p: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        // SAFETY: forwarded as received.
        let q = unsafe { std::alloc::System.realloc(p, layout, new_size) };
        if !q.is_null() {
            heap_shrank(layout.size());
            heap_grew(new_size);
        }
        Self::advise(q, new_size);
        q
    }
}

/// Bytes of memory this process can still use: the least of the kernel's MemAvailable, the
/// cgroup's limit minus its usage (v2 and v1), and the address-space limit (`ulimit -v`).
/// `None` where none of them can be read (not Linux).
pub fn available_memory() -> Option<u64> {
    let mut best: Option<u64> = None;
    let mut take = |v: Option<u64>| {
        if let Some(v) = v {
            best = Some(best.map_or(v, |b| b.min(v)));
        }
    };
    take(meminfo_available());
    take(cgroup_headroom());
    take(address_space_headroom());
    best.map(|b| b + kept_free_bytes())
}

/// Resident bytes the allocator keeps free for this process's next blocks
/// ([`keep_freed_memory`]): the resident size less what the program holds (which also
/// leaves the code and stacks in, a few MiB). Counted as available, so that in a batch a
/// pair is not refused, or sent to the lean plan, for the memory the one before freed.
fn kept_free_bytes() -> u64 {
    if !KEEP_FREED_SET.load(std::sync::atomic::Ordering::Relaxed) {
        return 0;
    }
    let held = HEAP_NOW.load(std::sync::atomic::Ordering::Relaxed) as u64;
    status_bytes("VmRSS:").map_or(0, |r| r.saturating_sub(held))
}

/// The memory guard's decision, shared by the CLI and the Python package: the budget is
/// `explicit` (the caller's --max-memory / max_memory) or else [`available_memory`];
/// `Some((budget, explicit_given))` when `need` exceeds it, `None` when it fits or no
/// budget can be known. The callers word the refusal in their own flag names.
pub fn over_budget(need: u64, explicit: Option<u64>) -> Option<(u64, bool)> {
    let (limit, given) = match explicit {
        Some(m) => (m, true),
        None => (available_memory()?, false),
    };
    (need > limit).then_some((limit, given))
}

/// MiB, for messages.
pub fn mib(bytes: u64) -> String {
    format!("{:.0} MiB", bytes as f64 / (1024.0 * 1024.0))
}

fn meminfo_available() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn read_u64(path: &str) -> Option<u64> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}

fn cgroup_headroom() -> Option<u64> {
    // v2: the process's own group from /proc/self/cgroup ("0::/path").
    let own = std::fs::read_to_string("/proc/self/cgroup").ok();
    let v2_path = own
        .as_deref()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("0::")))
        .map(|p| format!("/sys/fs/cgroup{}", p.trim_end_matches('/')));
    if let Some(dir) = v2_path {
        if let Some(limit) = read_u64(&format!("{dir}/memory.max")) {
            let used = read_u64(&format!("{dir}/memory.current")).unwrap_or(0);
            return Some(limit.saturating_sub(used));
        }
    }
    let limit = read_u64("/sys/fs/cgroup/memory/memory.limit_in_bytes")?;
    // v1 reports "no limit" as a huge number near 2^63.
    if limit >= 1 << 60 {
        return None;
    }
    let used = read_u64("/sys/fs/cgroup/memory/memory.usage_in_bytes").unwrap_or(0);
    Some(limit.saturating_sub(used))
}

fn address_space_headroom() -> Option<u64> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = limits
        .lines()
        .find(|l| l.starts_with("Max address space"))?;
    let soft = line.split_whitespace().nth(3)?;
    let limit: u64 = soft.parse().ok()?; // "unlimited" does not parse: no limit
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let vm_kb: u64 = status
        .lines()
        .find(|l| l.starts_with("VmSize:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(limit.saturating_sub(vm_kb * 1024))
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;
    use std::alloc::{GlobalAlloc, Layout};

    /// The VmFlags of the mapping holding `addr` (/proc/self/smaps).
    fn vm_flags(addr: usize) -> String {
        let smaps = std::fs::read_to_string("/proc/self/smaps").expect("smaps");
        let mut inside = false;
        for line in smaps.lines() {
            let head = line.split_whitespace().next().unwrap_or("");
            if let Some((a, b)) = head.split_once('-') {
                if let (Ok(a), Ok(b)) = (usize::from_str_radix(a, 16), usize::from_str_radix(b, 16))
                {
                    inside = (a..b).contains(&addr);
                    continue;
                }
            }
            if inside {
                if let Some(flags) = line.strip_prefix("VmFlags:") {
                    return flags.trim().to_string();
                }
            }
        }
        panic!("no mapping holds {addr:#x}");
    }

    /// Held by each test that changes the allocator's process-wide settings: with freed
    /// memory kept, a block could reuse heap memory an earlier block had marked.
    static ALLOCATOR_SETTINGS: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn allocator_settings() -> std::sync::MutexGuard<'static, ()> {
        ALLOCATOR_SETTINGS.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Minor page faults of the calling thread so far.
    fn thread_minor_faults() -> i64 {
        // SAFETY: getrusage writes the struct it is given.
        unsafe {
            let mut u: libc::rusage = std::mem::zeroed();
            assert_eq!(libc::getrusage(libc::RUSAGE_THREAD, &mut u), 0);
            u.ru_minflt
        }
    }

    /// With freed memory kept, a large block freed and asked for again costs no fresh
    /// pages; given back (glibc's defaults: its own mapping, unmapped when freed), each
    /// round faults its pages in anew. Page faults of this thread only, so the other
    /// test does not count.
    #[cfg(target_env = "gnu")]
    #[test]
    fn kept_memory_comes_back_without_fresh_pages() {
        let _settings = allocator_settings();
        let size = 48 << 20;
        let round = || {
            let before = thread_minor_faults();
            // SAFETY: the block is written within its size, then freed once.
            unsafe {
                let p = libc::malloc(size) as *mut u8;
                assert!(!p.is_null());
                std::ptr::write_bytes(p, 1, size);
                assert_eq!(*p.add(size - 1), 1);
                libc::free(p as *mut libc::c_void);
            }
            thread_minor_faults() - before
        };
        assert!(keep_freed_memory(), "glibc took the parameters");
        round();
        let kept = round();
        give_back_freed_memory();
        round();
        let given_back = round();
        // 48 MiB is 12288 pages of 4 KiB (libc::malloc's blocks get no huge-page hint).
        assert!(given_back >= 6000, "{given_back} faults after giving back");
        assert!(kept < 100, "{kept} faults with freed memory kept");
    }

    /// A large block is marked (`hg`) and usable; a small one and, with the hint off, a
    /// large one are not. Skipped where the kernel has no THP at all.
    #[test]
    fn large_blocks_are_marked_for_huge_pages() {
        if !std::path::Path::new("/sys/kernel/mm/transparent_hugepage").exists() {
            eprintln!("this kernel has no transparent huge pages: nothing to check");
            return;
        }
        // The one test that switches the flag (this binary's other tests would see it).
        let _settings = allocator_settings();
        let big = Layout::from_size_align(64 << 20, 64).unwrap();
        let small = Layout::from_size_align(1 << 20, 64).unwrap();
        for on in [true, false] {
            set_huge_pages(if on {
                HUGE_PAGES_ALWAYS
            } else {
                HUGE_PAGES_NEVER
            });
            // SAFETY: non-zero layouts; each block is written within its size and freed
            // with its own layout.
            unsafe {
                let p = HugePageHint.alloc(big);
                assert!(!p.is_null());
                std::ptr::write_bytes(p, 7, big.size());
                assert_eq!(*p.add(big.size() - 1), 7);
                let mid = p as usize + big.size() / 2;
                assert_eq!(
                    vm_flags(mid).split(' ').any(|f| f == "hg"),
                    on,
                    "64 MiB block, hint {on}"
                );
                let q = HugePageHint.alloc_zeroed(small);
                assert!(!q.is_null() && *q.add(small.size() - 1) == 0);
                HugePageHint.dealloc(q, small);
                let r = HugePageHint.realloc(p, big, 2 * big.size());
                assert!(!r.is_null());
                assert_eq!(*r.add(big.size() - 1), 7, "realloc keeps the contents");
                let mid = r as usize + big.size() * 3 / 2;
                assert_eq!(
                    vm_flags(mid).split(' ').any(|f| f == "hg"),
                    on,
                    "grown block, hint {on}"
                );
                HugePageHint.dealloc(r, Layout::from_size_align(2 * big.size(), 64).unwrap());
            }
        }
        set_huge_pages(HUGE_PAGES_AUTO);
    }

    /// By default a large block is marked while freed blocks go back to the kernel and
    /// not while freed memory is kept (each page of the kept heap is fresh only once).
    #[cfg(target_env = "gnu")]
    #[test]
    fn huge_pages_only_while_freed_memory_goes_back() {
        if !std::path::Path::new("/sys/kernel/mm/transparent_hugepage").exists() {
            eprintln!("this kernel has no transparent huge pages: nothing to check");
            return;
        }
        let _settings = allocator_settings();
        set_huge_pages(HUGE_PAGES_AUTO);
        let big = Layout::from_size_align(64 << 20, 64).unwrap();
        let marked = || {
            // SAFETY: a non-zero layout; the block is written within its size and freed
            // with its own layout.
            unsafe {
                let p = HugePageHint.alloc(big);
                assert!(!p.is_null());
                std::ptr::write_bytes(p, 3, big.size());
                let hg = vm_flags(p as usize + big.size() / 2)
                    .split(' ')
                    .any(|f| f == "hg");
                HugePageHint.dealloc(p, big);
                hg
            }
        };
        assert!(marked(), "freed blocks given back: marked");
        assert!(keep_freed_memory(), "glibc took the parameters");
        let while_kept = marked();
        give_back_freed_memory();
        assert!(!while_kept, "freed memory kept: not marked");
        assert!(marked(), "given back again: marked");
    }
}
