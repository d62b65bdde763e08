//! Measurement: percentiles, and allocation accounting. `Counting` is the system allocator with counters; a binary or test
//! that wants figures declares it as its `#[global_allocator]` and calls `install()`, and the
//! navigator then reports how much of a step's allocation happens inside tract and how much
//! outside. The library never installs it itself.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::OnceLock;

static COUNTER: OnceLock<fn() -> (u64, u64)> = OnceLock::new();

/// Registers a function returning (allocations, bytes allocated) so far.
pub fn install_counter(counter: fn() -> (u64, u64)) {
    let _ = COUNTER.set(counter);
}

/// Registers `Counting`'s counters (the caller declared it as the global allocator).
pub fn install() {
    install_counter(counted);
}

/// (allocations, bytes) so far; zeros when no counter is installed.
pub fn allocs() -> (u64, u64) {
    COUNTER.get().map_or((0, 0), |f| f())
}

/// The system allocator, counting allocations, bytes allocated and bytes freed. Three relaxed
/// atomic adds at most per call.
pub struct Counting;

static COUNT: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);
static FREED: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        COUNT.fetch_add(1, Relaxed);
        BYTES.fetch_add(l.size() as u64, Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        COUNT.fetch_add(1, Relaxed);
        BYTES.fetch_add(l.size() as u64, Relaxed);
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        FREED.fetch_add(l.size() as u64, Relaxed);
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        COUNT.fetch_add(1, Relaxed);
        BYTES.fetch_add(n as u64, Relaxed);
        FREED.fetch_add(l.size() as u64, Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

/// (allocations, bytes allocated) counted by `Counting` since the process started.
pub fn counted() -> (u64, u64) {
    (COUNT.load(Relaxed), BYTES.load(Relaxed))
}

/// Bytes allocated through `Counting` and not yet freed.
pub fn live_bytes() -> i64 {
    BYTES.load(Relaxed) as i64 - FREED.load(Relaxed) as i64
}

/// The `q` quantile (0 ..= 1) of ascending `sorted` samples, nearest rank; the default (zero)
/// when there are none.
pub fn percentile<T: Copy + Default>(sorted: &[T], q: f64) -> T {
    match sorted.len() {
        0 => T::default(),
        n => sorted[((n - 1) as f64 * q).round() as usize],
    }
}
