//! Allocation accounting hook. The library has no allocator of its own; a binary or test that
//! installs a counting global allocator registers its counter here, and the navigator then
//! reports how much of a step's allocation happens inside tract and how much outside.

use std::sync::OnceLock;

static COUNTER: OnceLock<fn() -> (u64, u64)> = OnceLock::new();

/// Registers a function returning (allocations, bytes allocated) so far.
pub fn install(counter: fn() -> (u64, u64)) {
    let _ = COUNTER.set(counter);
}

/// (allocations, bytes) so far; zeros when no counter is installed.
pub fn allocs() -> (u64, u64) {
    COUNTER.get().map_or((0, 0), |f| f())
}
