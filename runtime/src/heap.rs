//! A fixed-footprint heap: a TLSF allocator (`rlsf::Tlsf`) over memory that is set aside once,
//! so that the robot's loop never asks the kernel for memory and never takes a page fault on the
//! heap.
//!
//! Two pools feed one `Tlsf`:
//! - a static bootstrap pool (`BOOTSTRAP`, in .bss) that serves what Rust's runtime, argument
//!   parsing and the manifest read allocate before the region exists;
//! - the region, one anonymous mapping reserved by [`reserve`] at start, every page faulted in
//!   in 2 MiB pages where the kernel has them (`MADV_HUGEPAGE`), optionally locked (`mlockall`).
//!
//! Nothing falls back to the system allocator: when both pools are exhausted the allocator writes
//! a message naming `--heap-mib` / `SAILNAV_HEAP_MIB` to stderr and returns null, and Rust aborts.
//! [`use_system_allocator`] switches new allocations to the system allocator for one purpose
//! only, comparing the two in a benchmark; it is chosen explicitly at start (`--heap system`),
//! never as a fallback.
//!
//! Thread safety: tract's thread pool, rayon and iceoryx2 may allocate from several threads, so
//! a spin lock guards the `Tlsf`. The lock is uncontended in the step loop (one thread), where it
//! costs one atomic compare-exchange and one store per call; after a short spin it yields, so a
//! holder preempted on a busy core is not spun against.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};
use std::ptr::{null_mut, NonNull};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::*};

/// Second-level lists per power of two (32: at most ~3 % lost to size classes) and first-level
/// classes enough for blocks up to 8 GiB (GRANULARITY 32 << 28).
type Pool = rlsf::Tlsf<'static, u32, u32, 28, 32>;

/// Enough for Rust's runtime init, clap and the manifest read before `reserve` (measured: a few
/// tens of KiB); the rest of the process's life it is part of the heap like the region.
pub const BOOTSTRAP_BYTES: usize = 1 << 20;

#[repr(C, align(4096))]
struct Bootstrap(UnsafeCell<[MaybeUninit<u8>; BOOTSTRAP_BYTES]>);
// Safety: handed to the Tlsf once, under the lock; afterwards only the Tlsf touches it.
unsafe impl Sync for Bootstrap {}
static BOOTSTRAP: Bootstrap = Bootstrap(UnsafeCell::new([MaybeUninit::uninit(); BOOTSTRAP_BYTES]));

/// The global allocator. Declare it in a binary or test as
/// `#[global_allocator] static H: sailnav::heap::FixedHeap = sailnav::heap::FixedHeap::new();`
/// and call [`reserve`] early in `main`.
pub struct FixedHeap {
    lock: AtomicBool,
    tlsf: UnsafeCell<Pool>,
}

// Safety: the Tlsf is only reached with `lock` held.
unsafe impl Sync for FixedHeap {}

static BOOTSTRAPPED: AtomicBool = AtomicBool::new(false);
static SYSTEM: AtomicBool = AtomicBool::new(false);
/// The region's address range ([start, end)); 0, 0 before `reserve`.
static REGION: (AtomicUsize, AtomicUsize) = (AtomicUsize::new(0), AtomicUsize::new(0));
static COUNT: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);
/// Bytes requested and not yet freed through the Tlsf, and their highest value so far.
static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// The highest `IN_USE` since start (never reset): what sizing the region must cover.
static PEAK_EVER: AtomicUsize = AtomicUsize::new(0);
/// The furthest byte of the region any allocation has reached, as an offset from its start: the
/// footprint actually used, fragmentation included.
static TOP: AtomicUsize = AtomicUsize::new(0);
static LOCKED: AtomicBool = AtomicBool::new(false);
/// The heap `reserve` was given (the binary's global allocator), for `reset_high_water`.
static INSTANCE: std::sync::atomic::AtomicPtr<FixedHeap> = std::sync::atomic::AtomicPtr::new(null_mut());

impl FixedHeap {
    pub const fn new() -> FixedHeap {
        FixedHeap { lock: AtomicBool::new(false), tlsf: UnsafeCell::new(Pool::new()) }
    }

    fn with<R>(&self, f: impl FnOnce(&mut Pool) -> R) -> R {
        let mut spins = 0u32;
        while self.lock.compare_exchange_weak(false, true, Acquire, Relaxed).is_err() {
            spins += 1;
            if spins < 64 {
                std::hint::spin_loop();
            } else {
                // Safety: no preconditions; never allocates.
                unsafe { libc::sched_yield() };
            }
        }
        // Safety: the lock is held.
        let tlsf = unsafe { &mut *self.tlsf.get() };
        if !BOOTSTRAPPED.load(Relaxed) {
            BOOTSTRAPPED.store(true, Relaxed);
            let p = BOOTSTRAP.0.get() as *mut u8;
            // Safety: the pool is static, handed over once, and never used otherwise.
            unsafe { tlsf.insert_free_block_ptr(NonNull::slice_from_raw_parts(NonNull::new(p).unwrap(), BOOTSTRAP_BYTES)) };
        }
        let r = f(tlsf);
        self.lock.store(false, Release);
        r
    }
}

impl Default for FixedHeap {
    fn default() -> Self {
        FixedHeap::new()
    }
}

fn ours(p: *mut u8) -> bool {
    let a = p as usize;
    let b = BOOTSTRAP.0.get() as usize;
    (a >= b && a < b + BOOTSTRAP_BYTES) || (a >= REGION.0.load(Relaxed) && a < REGION.1.load(Relaxed))
}

/// Books an allocation of `n` bytes at `p`. Called with the lock held, so plain loads and stores
/// do (a locked read-modify-write per counter would double the heap's cost per call).
fn grow(p: NonNull<u8>, n: usize) {
    COUNT.store(COUNT.load(Relaxed) + 1, Relaxed);
    BYTES.store(BYTES.load(Relaxed) + n as u64, Relaxed);
    let now = IN_USE.load(Relaxed) + n;
    IN_USE.store(now, Relaxed);
    if now > PEAK.load(Relaxed) {
        PEAK.store(now, Relaxed);
        if now > PEAK_EVER.load(Relaxed) {
            PEAK_EVER.store(now, Relaxed);
        }
    }
    let start = REGION.0.load(Relaxed);
    let end = p.as_ptr() as usize + n;
    if start != 0 && end > start && end - start > TOP.load(Relaxed) {
        TOP.store(end - start, Relaxed);
    }
}

/// Writes to stderr without allocating (the allocator is what failed).
fn say(parts: &[&[u8]]) {
    for p in parts {
        // Safety: a valid buffer; a failed write has nowhere to be reported.
        unsafe { libc::write(2, p.as_ptr().cast(), p.len()) };
    }
}

fn fmt_u(mut n: usize, buf: &mut [u8; 24]) -> &[u8] {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 {
            return &buf[i..];
        }
    }
}

#[cold]
fn exhausted(l: Layout) {
    let (mut a, mut b, mut c) = ([0; 24], [0; 24], [0; 24]);
    let region = REGION.1.load(Relaxed) - REGION.0.load(Relaxed);
    if region == 0 {
        say(&[b"error: the fixed heap's bootstrap pool (", fmt_u(BOOTSTRAP_BYTES, &mut a), b" bytes) is exhausted before the region was reserved: call sailnav::heap::reserve first\n"]);
    } else {
        say(&[
            b"error: the fixed heap is exhausted: ",
            fmt_u(l.size(), &mut a),
            b" bytes requested, ",
            fmt_u(IN_USE.load(Relaxed), &mut b),
            b" in use of a ",
            fmt_u(region >> 20, &mut c),
            b" MiB region: raise --heap-mib (or SAILNAV_HEAP_MIB)\n",
        ]);
    }
}

unsafe impl GlobalAlloc for FixedHeap {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if SYSTEM.load(Relaxed) {
            COUNT.fetch_add(1, Relaxed);
            BYTES.fetch_add(l.size() as u64, Relaxed);
            return unsafe { System.alloc(l) };
        }
        match self.with(|t| t.allocate(l).inspect(|&p| grow(p, l.size()))) {
            Some(p) => p.as_ptr(),
            None => {
                exhausted(l);
                null_mut()
            }
        }
    }

    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        if !ours(p) {
            return unsafe { System.dealloc(p, l) };
        }
        self.with(|t| {
            IN_USE.store(IN_USE.load(Relaxed) - l.size(), Relaxed);
            // Safety: `p` came from this Tlsf (it lies in one of its pools) with `l`'s alignment.
            unsafe { t.deallocate(NonNull::new_unchecked(p), l.align()) }
        })
    }

    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if !ours(p) {
            COUNT.fetch_add(1, Relaxed);
            BYTES.fetch_add(n as u64, Relaxed);
            // Allocated by the system allocator in `--heap system` mode.
            return unsafe { System.realloc(p, l, n) };
        }
        // Safety: the caller guarantees a valid new size for `l`'s alignment.
        let nl = unsafe { Layout::from_size_align_unchecked(n, l.align()) };
        // Safety: `p` came from this Tlsf with `l`'s alignment.
        let r = self.with(|t| unsafe { t.reallocate(NonNull::new_unchecked(p), nl) }.inspect(|&q| {
            IN_USE.store(IN_USE.load(Relaxed) - l.size(), Relaxed);
            grow(q, n);
        }));
        match r {
            Some(q) => q.as_ptr(),
            None => {
                exhausted(nl);
                null_mut()
            }
        }
    }
}

/// Reserves the region: `bytes` of anonymous memory, every page faulted in now, handed to the
/// heap; with `lock`, `mlockall` keeps all of the process's pages (and future ones) resident.
/// Call once, early in `main`, before other threads start. Also faults in the bootstrap pool's
/// pages, so that no heap page is touched for the first time later.
const HUGE_PAGE: usize = 2 << 20;

pub fn reserve(heap: &FixedHeap, bytes: usize, lock: bool) -> Result<(), String> {
    if REGION.1.load(Relaxed) != 0 {
        return Err("the heap region is already reserved".into());
    }
    // 2 MiB pages where the kernel has them (transparent huge pages, asked for with madvise): the
    // graphs' weights and buffers then take a few TLB entries instead of hundreds, which a step's
    // matrix products feel (bench --latency vg-jelly, four runs each, idle: total p50 2.29 -> 2.17
    // ms, p99 6.2 -> 5.5). The region is aligned to 2 MiB within a mapping one huge page larger,
    // and faulted in below, after the advice; where THP is off the advice does nothing.
    let bytes = bytes.next_multiple_of(HUGE_PAGE);
    // Safety: a fresh private anonymous mapping; checked below.
    let m = unsafe { libc::mmap(null_mut(), bytes + HUGE_PAGE, libc::PROT_READ | libc::PROT_WRITE, libc::MAP_PRIVATE | libc::MAP_ANONYMOUS, -1, 0) };
    let p = if m == libc::MAP_FAILED { m } else { (m as usize).next_multiple_of(HUGE_PAGE) as *mut libc::c_void };
    if p != libc::MAP_FAILED {
        // Safety: advice on pages of the fresh mapping; a failure (no THP) leaves 4 KiB pages.
        unsafe { libc::madvise(p, bytes, libc::MADV_HUGEPAGE) };
    }
    if p == libc::MAP_FAILED {
        return Err(format!(
            "cannot reserve a {} MiB heap region: {}; lower --heap-mib (or SAILNAV_HEAP_MIB)",
            bytes >> 20,
            std::io::Error::last_os_error()
        ));
    }
    // Writing one byte per page makes every page present and private (not the shared zero page)
    // before the Tlsf writes its headers.
    for off in (0..bytes).step_by(4096) {
        // Safety: inside the fresh mapping.
        unsafe { std::ptr::write_volatile((p as *mut u8).add(off), 0) };
    }
    heap.with(|t| {
        // The bootstrap pool's untouched pages would fault on first use: write each byte back
        // (single-threaded start, under the heap lock, so no allocation changes under us).
        let b = BOOTSTRAP.0.get() as *mut u8;
        for off in (0..BOOTSTRAP_BYTES).step_by(4096) {
            // Safety: inside the static pool.
            unsafe { std::ptr::write_volatile(b.add(off), std::ptr::read_volatile(b.add(off))) };
        }
        // Safety: the mapping lives as long as the process and is handed over once.
        unsafe { t.insert_free_block_ptr(NonNull::slice_from_raw_parts(NonNull::new(p as *mut u8).unwrap(), bytes)) };
    });
    REGION.0.store(p as usize, Relaxed);
    REGION.1.store(p as usize + bytes, Relaxed);
    INSTANCE.store(heap as *const FixedHeap as *mut FixedHeap, Relaxed);
    if lock {
        // Safety: no preconditions.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            return Err(format!(
                "--heap-lock: mlockall failed: {} (needs CAP_IPC_LOCK or a memlock limit, `ulimit -l`, above the process's size); drop --heap-lock to run unlocked",
                std::io::Error::last_os_error()
            ));
        }
        LOCKED.store(true, Relaxed);
    }
    Ok(())
}

/// From now on new allocations come from the system allocator (those already made stay in the
/// pools and are freed there). Only for measuring the TLSF heap against it (`--heap system`).
pub fn use_system_allocator() {
    SYSTEM.store(true, Relaxed);
}

/// (allocations, bytes allocated) since the process started; `probe::install_counter(counted)`
/// makes the navigator split them into tract's and the runtime's own.
pub fn counted() -> (u64, u64) {
    (COUNT.load(Relaxed), BYTES.load(Relaxed))
}

/// What the heap holds now.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct HeapReport {
    /// "tlsf" or "system".
    pub allocator: &'static str,
    /// The region reserved at start plus the bootstrap pool, bytes.
    pub size: usize,
    /// Bytes requested and not freed, now and at most so far (0 under `--heap system`, except
    /// what was allocated before the switch).
    pub in_use: usize,
    pub high_water: usize,
    /// The highest in use since start (`high_water` may have been reset for a loop's window).
    pub high_water_since_start: usize,
    /// The furthest offset into the region any allocation has reached (fragmentation included).
    pub region_top: usize,
    pub locked: bool,
}

pub fn report() -> HeapReport {
    let region = REGION.1.load(Relaxed) - REGION.0.load(Relaxed);
    HeapReport {
        allocator: if SYSTEM.load(Relaxed) { "system" } else { "tlsf" },
        size: region + BOOTSTRAP_BYTES,
        in_use: IN_USE.load(Relaxed),
        high_water: PEAK.load(Relaxed),
        high_water_since_start: PEAK_EVER.load(Relaxed),
        region_top: TOP.load(Relaxed),
        locked: LOCKED.load(Relaxed),
    }
}

impl std::fmt::Display for HeapReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mib = |b: usize| b as f64 / (1 << 20) as f64;
        write!(
            f,
            "heap ({}): region {:.1} MiB, high-water {:.1} MiB ({:.0} %; furthest offset reached {:.1} MiB), in use {:.1} MiB{}",
            self.allocator,
            mib(self.size),
            mib(self.high_water_since_start),
            100.0 * self.high_water_since_start as f64 / self.size as f64,
            mib(self.region_top),
            mib(self.in_use),
            if self.locked { ", locked" } else { "" }
        )
    }
}

/// Starts a new high-water window: the high-water mark becomes what is in use now (the furthest
/// offset is not reset: it only records the footprint). Tests call it after loading, so that the
/// step loop's own high-water is what they compare.
/// Does nothing before `reserve` (or under `--heap system`).
pub fn reset_high_water() {
    let h = INSTANCE.load(Relaxed);
    if !h.is_null() {
        // Safety: set by `reserve` from a `&FixedHeap` that is the (static) global allocator.
        unsafe { &*h }.with(|_| PEAK.store(IN_USE.load(Relaxed), Relaxed));
    }
}

/// A long-running loop's check of its own footprint (the daemon's): after `warmup` steps, does a
/// step's high-water mark rise above the warm-up's, and do steps take minor page faults? `begin`
/// and `end` bracket each step (one `getrusage` each). The window is the step only: what runs
/// between steps (the encoder at an instruction's start) has a data-dependent peak of its own.
#[derive(Debug, Default)]
pub struct LoopWatch {
    warmup: u64,
    steps: u64,
    at: u64,
    /// The high-water mark before this step's window, restored (raised) at its end.
    outer_peak: usize,
    /// The highest step high-water in the warm-up, and after it.
    pub warm_step_peak: usize,
    pub steady_step_peak: usize,
    pub steady_faults: u64,
    pub faulting_steps: u64,
}

impl LoopWatch {
    pub fn new(warmup: u64) -> LoopWatch {
        LoopWatch { warmup, ..LoopWatch::default() }
    }
    pub fn begin(&mut self) {
        self.outer_peak = PEAK.load(Relaxed);
        reset_high_water();
        self.at = minor_faults();
    }
    pub fn end(&mut self) {
        let f = minor_faults() - self.at;
        let peak = PEAK.load(Relaxed);
        self.steps += 1;
        if self.steps <= self.warmup {
            self.warm_step_peak = self.warm_step_peak.max(peak);
        } else {
            self.steady_step_peak = self.steady_step_peak.max(peak);
            if f > 0 {
                self.steady_faults += f;
                self.faulting_steps += 1;
            }
        }
        // Keep the process-wide high-water as if no window had been taken (racy only against
        // another thread allocating in the same instant: the daemon's loop is one thread).
        if self.outer_peak > peak {
            PEAK.store(self.outer_peak, Relaxed);
        }
    }
    /// Steps after the warm-up.
    pub fn steady_steps(&self) -> u64 {
        self.steps.saturating_sub(self.warmup)
    }
    /// How far a steady step's high-water rose above the warm-up steps', bytes.
    pub fn high_water_moved(&self) -> usize {
        self.steady_step_peak.saturating_sub(self.warm_step_peak)
    }
}

impl std::fmt::Display for LoopWatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}; loop: step high-water {:.1} MiB, {} steps after {} warm-up: high-water moved {} bytes, {} minor page faults in {} steps",
            report(),
            self.warm_step_peak as f64 / (1 << 20) as f64,
            self.steady_steps(),
            self.warmup.min(self.steps),
            self.high_water_moved(),
            self.steady_faults,
            self.faulting_steps
        )
    }
}

/// Minor page faults of the whole process so far (`getrusage`).
pub fn minor_faults() -> u64 {
    let mut u = MaybeUninit::<libc::rusage>::zeroed();
    // Safety: a valid out pointer.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, u.as_mut_ptr()) };
    // Safety: zeroed and filled by getrusage.
    unsafe { u.assume_init() }.ru_minflt as u64
}

/// The heap's command-line flags (global to every job of the `runtime` binary).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct HeapArgs {
    /// Heap region in MiB, reserved and faulted in at start; the process aborts naming this flag
    /// when it is exhausted (or SAILNAV_HEAP_MIB; default: derived from the job's model, see the
    /// README).
    #[arg(long, global = true)]
    pub heap_mib: Option<usize>,
    /// Lock every page in memory (`mlockall`; or SAILNAV_HEAP_LOCK=1); fails at start when not
    /// permitted.
    #[arg(long, global = true)]
    pub heap_lock: bool,
    /// Print the region's size and high-water mark to stderr at exit.
    #[arg(long, global = true)]
    pub heap_report: bool,
    /// `system`: allocate from the system allocator instead (to measure the TLSF heap against
    /// it; no fixed footprint).
    #[arg(long, global = true, value_parser = ["tlsf", "system"], default_value = "tlsf")]
    pub heap: String,
}

/// What a job's heap is sized by.
pub enum Sizing {
    /// One model folder (daemon, bench, eval, drive, atlas).
    Model(PathBuf),
    /// A folder of model folders loaded one after another (eval --all, robustness).
    Models(PathBuf),
    /// Offline jobs over whole maps or generated worlds (render, worlds, dataset, bench-render).
    Offline,
    /// Jobs with no model and small buffers (check, map, sim, bench-ipc).
    Small,
}

const MIB: usize = 1 << 20;

/// The region's default size: see the README's "Fixed-footprint heap" section for the rule and
/// the measured high-water marks it leaves room for.
pub fn default_bytes(sizing: &Sizing) -> usize {
    match sizing {
        Sizing::Model(dir) => model_bytes(dir),
        Sizing::Models(dir) => std::fs::read_dir(dir)
            .map(|rd| rd.flatten().map(|e| model_bytes(&e.path())).max().unwrap_or(0))
            .unwrap_or(0)
            .max(64 * MIB),
        Sizing::Offline => 512 * MIB,
        Sizing::Small => 64 * MIB,
    }
}

/// 64 MiB + 16 × the model's ONNX bytes. tract's load (the protobuf, the typed and optimised
/// graphs, one plan per batch rung) holds several copies of the weights at once; the step loop
/// itself needs a few MiB.
fn model_bytes(dir: &Path) -> usize {
    let onnx: u64 = std::fs::read_dir(dir)
        .map(|rd| rd.flatten().filter(|e| e.path().extension().is_some_and(|x| x == "onnx")).filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
        .unwrap_or(0);
    64 * MIB + 16 * onnx as usize
}

/// Reserves the job's region (`--heap-mib`, else the default for `sizing`), or switches to the
/// system allocator under `--heap system`.
pub fn start(heap: &FixedHeap, args: &HeapArgs, sizing: Sizing) -> anyhow::Result<()> {
    if args.heap == "system" {
        use_system_allocator();
        return Ok(());
    }
    let env_mib = match std::env::var("SAILNAV_HEAP_MIB") {
        Ok(v) => Some(v.trim().parse::<usize>().map_err(|_| anyhow::anyhow!("SAILNAV_HEAP_MIB={v:?} is not a whole number of MiB"))?),
        Err(_) => None,
    };
    let lock = args.heap_lock || std::env::var("SAILNAV_HEAP_LOCK").is_ok_and(|v| v == "1");
    let bytes = args.heap_mib.or(env_mib).map_or_else(|| default_bytes(&sizing), |m| m * MIB);
    reserve(heap, bytes, lock).map_err(anyhow::Error::msg)
}
