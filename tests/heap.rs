//! The fixed-footprint heap itself: its checks can fail, exhaustion names the flag, the report
//! prints region size and high-water mark.

use std::process::Command;

use sailnav::heap::{self, FixedHeap};

#[global_allocator]
static HEAP: FixedHeap = FixedHeap::new();

/// The tests share one heap and one fault counter: one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Also reserves the region, whichever test runs first: the 1 MiB bootstrap pool alone would
/// not hold a child's captured output, and a failing test's backtrace (RUST_BACKTRACE=1 reads
/// this binary's debug info) needs tens of MiB: running out while panicking deadlocks in std's
/// out-of-memory hook instead of failing.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    let g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let _ = heap::reserve(&HEAP, 384 << 20, false);
    g
}

fn runtime(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_runtime")).args(args).current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).output().unwrap()
}

/// The measures tests/fixed_memory.rs relies on move when they should: a loop that keeps what it
/// allocates moves the high-water mark and the furthest offset; touching fresh pages counts as
/// minor page faults. (All in one test: they share the process's heap and fault counter.)
#[test]
fn the_measures_move_when_memory_grows() {
    let _one = serial();
    heap::reset_high_water();
    let before = heap::report();
    let kept: Vec<Vec<u8>> = (0..100).map(|i| vec![i as u8; 100_000]).collect();
    let after = heap::report();
    assert!(after.high_water >= before.high_water + 100 * 100_000, "high-water {} -> {}", before.high_water, after.high_water);
    assert!(after.region_top > before.region_top, "furthest offset {} -> {}", before.region_top, after.region_top);
    drop(kept);
    // Freed blocks are reused: the same allocations again move neither.
    let again: Vec<Vec<u8>> = (0..100).map(|i| vec![i as u8; 100_000]).collect();
    let r = heap::report();
    assert_eq!((r.high_water, r.region_top), (after.high_water, after.region_top));
    drop(again);

    // Fresh anonymous pages fault on first touch; the region's pages were faulted in at reserve.
    let n = 64 * 4096;
    // Safety: a fresh private mapping, unmapped below.
    let p = unsafe { libc::mmap(std::ptr::null_mut(), n, libc::PROT_READ | libc::PROT_WRITE, libc::MAP_PRIVATE | libc::MAP_ANONYMOUS, -1, 0) } as *mut u8;
    assert_ne!(p as *mut libc::c_void, libc::MAP_FAILED);
    let f0 = heap::minor_faults();
    for off in (0..n).step_by(4096) {
        // Safety: inside the mapping.
        unsafe { std::ptr::write_volatile(p.add(off), 1) };
    }
    let f1 = heap::minor_faults();
    // Safety: the mapping made above.
    unsafe { libc::munmap(p.cast(), n) };
    assert!(f1 - f0 >= 32, "touching 64 fresh pages counted {} minor faults", f1 - f0);
    let big: Vec<u8> = vec![1; 8 << 20];
    let f2 = heap::minor_faults();
    assert_eq!(f2 - f1, 0, "an 8 MiB allocation from the pre-faulted region took page faults");
    drop(big);
}

#[test]
fn exhaustion_names_the_flag_and_never_falls_back() {
    let _one = serial();
    let o = runtime(&["--heap-mib", "2", "eval", "--model", "models/lo-grid", "--limit", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a 2 MiB heap ran a model load: {err}");
    assert!(err.contains("the fixed heap is exhausted") && err.contains("--heap-mib"), "{err}");
}

#[test]
fn heap_report_prints_region_and_high_water() {
    let _one = serial();
    let o = runtime(&["--heap-report", "--heap-mib", "96", "eval", "--model", "models/lo-grid", "--limit", "2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let line = err.lines().find(|l| l.starts_with("heap (tlsf): region 97.0 MiB, high-water ")).unwrap_or_else(|| panic!("no heap report in: {err}"));
    assert!(!line.contains("high-water 0.0 MiB"), "{line}");
}

#[test]
fn bad_heap_settings_are_refused_by_name() {
    let _one = serial();
    let o = Command::new(env!("CARGO_BIN_EXE_runtime")).args(["check"]).env("SAILNAV_HEAP_MIB", "lots").output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("SAILNAV_HEAP_MIB"), "{err}");
    let o = runtime(&["--heap-mib", "100000000", "check"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--heap-mib"), "{err}");
}

/// A benchmark, not a test (`cargo test --release --test heap -- --ignored --nocapture`): ns per
/// allocate + free pair through the global TLSF heap (spin lock included), through a bare
/// `rlsf::Tlsf` with no lock, and through the system allocator. Sizes cycle over what tract asks
/// for in a step (64 B to 256 KiB), 64 blocks live at a time. Best of 7 trials of 200 000 pairs.
#[test]
#[ignore]
fn bench_allocate_free_pairs() {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::mem::MaybeUninit;
    use std::time::Instant;
    let _one = serial();
    let sizes: Vec<Layout> = [64usize, 200, 1024, 4096, 800, 16 << 10, 96, 64 << 10, 3000, 256 << 10].iter().map(|&s| Layout::from_size_align(s, 64).unwrap()).collect();
    const N: usize = 200_000;
    fn trial(alloc: &mut dyn FnMut(Layout) -> *mut u8, free: &mut dyn FnMut(*mut u8, Layout), sizes: &[Layout]) -> f64 {
        let mut live: [(*mut u8, Layout); 64] = [(std::ptr::null_mut(), sizes[0]); 64];
        let t = Instant::now();
        for i in 0..N {
            let slot = &mut live[i % 64];
            if !slot.0.is_null() {
                free(slot.0, slot.1);
            }
            let l = sizes[i % sizes.len()];
            let p = alloc(l);
            assert!(!p.is_null());
            // Safety: just allocated with at least one byte.
            unsafe { p.write_volatile(1) };
            *slot = (p, l);
        }
        for (p, l) in live {
            if !p.is_null() {
                free(p, l);
            }
        }
        t.elapsed().as_secs_f64() * 1e9 / N as f64
    }
    let best = |f: &mut dyn FnMut() -> f64| (0..7).map(|_| f()).fold(f64::INFINITY, f64::min);
    // Safety (all three): each pointer is freed once, with the layout it was allocated with.
    let global = best(&mut || trial(&mut |l| unsafe { HEAP.alloc(l) }, &mut |p, l| unsafe { HEAP.dealloc(p, l) }, &sizes));
    let system = best(&mut || trial(&mut |l| unsafe { System.alloc(l) }, &mut |p, l| unsafe { System.dealloc(p, l) }, &sizes));
    let mut pool: Vec<MaybeUninit<u8>> = vec![MaybeUninit::uninit(); 32 << 20];
    let mut bare: rlsf::Tlsf<'_, u32, u32, 28, 32> = rlsf::Tlsf::new();
    bare.insert_free_block(&mut pool);
    let bare = std::cell::RefCell::new(bare);
    let unlocked = best(&mut || {
        trial(
            &mut |l| bare.borrow_mut().allocate(l).unwrap().as_ptr(),
            // Safety: allocated by `bare` with this alignment.
            &mut |p, l| unsafe { bare.borrow_mut().deallocate(std::ptr::NonNull::new_unchecked(p), l.align()) },
            &sizes,
        )
    });
    eprintln!("allocate + free pair, ns (best of 7 x {N}): global TLSF heap (spin lock + accounting) {global:.1}; bare rlsf::Tlsf {unlocked:.1}; system allocator {system:.1}");
}

/// The daemon's own loop, through `runtime drive` (sim + daemon as separate processes over
/// iceoryx2): after 30 warm-up steps the daemon's high-water mark does not move and no step
/// (model step + publishing the action) takes a minor page fault. 100 jelly test episodes (about
/// 300 steps, 20 s here), not 10 000 steps: through two processes those would take about 10
/// minutes on CI's 2 cores; the in-process test (tests/fixed_memory.rs) runs 10 000 per mode.
#[test]
fn daemon_loop_keeps_a_fixed_footprint() {
    let _one = serial();
    let logs = std::env::temp_dir().join(format!("sailnav-heap-drive-{}", std::process::id()));
    // Locked as a robot would run it where permitted (root: CAP_IPC_LOCK): mlockall's
    // MCL_FUTURE also faults in iceoryx2's shared-memory segments when they are mapped; unlocked,
    // the first use of a segment page takes a minor fault in whichever step touches it.
    // Safety: no preconditions.
    let lock = if unsafe { libc::geteuid() } == 0 { "1" } else { "0" };
    let o = Command::new(env!("CARGO_BIN_EXE_runtime"))
        .args(["drive", "--model", "models/vg-jelly", "--map", "jelly", "--limit", "100", "--logs", logs.to_str().unwrap()])
        .env("SAILNAV_HEAP_LOCK", lock)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .unwrap();
    assert!(o.status.success(), "drive failed: {}", String::from_utf8_lossy(&o.stderr));
    let log = std::fs::read_dir(&logs).unwrap().flatten().find(|e| e.file_name().to_string_lossy().ends_with("daemon.log")).expect("no daemon log");
    let text = std::fs::read_to_string(log.path()).unwrap();
    std::fs::remove_dir_all(&logs).ok();
    let line = text.lines().find(|l| l.starts_with("daemon: heap (tlsf)")).unwrap_or_else(|| panic!("the daemon logged no heap line:\n{text}"));
    eprintln!("{line}");
    let line = &line[line.find("loop: step high-water").unwrap_or_else(|| panic!("no loop figures in {line}"))..];
    let num = |after: &str| -> u64 {
        let rest = &line[line.find(after).unwrap_or_else(|| panic!("no {after:?} in {line}")) + after.len()..];
        rest.split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    let steps = num("MiB, ");
    assert!(steps >= 200, "only {steps} steady daemon steps: {line}");
    assert_eq!(num("high-water moved "), 0, "{line}");
    if lock == "1" {
        assert_eq!(num("bytes, "), 0, "minor page faults in the daemon's steps: {line}");
    } else {
        eprintln!("not root: the daemon ran unlocked, its steps' page faults are not checked");
    }
}
