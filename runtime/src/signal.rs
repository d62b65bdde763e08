//! SIGINT and SIGTERM for the daemon: a flag, set by a handler that `main` installs before it
//! does anything else, so that a signal at any moment of start-up (heap region, model, atlas) or
//! of serving ends the daemon cleanly instead of killing it.
//!
//! iceoryx2 has its own handlers: the first time anything asks for its signal state, it puts a
//! handler on every non-fatal signal that records the last one, which `Node::wait` reports (and
//! which zeroing a new shared-memory segment clears, or turns into a creation failure). `install`
//! makes that happen first and then takes SIGINT and SIGTERM for this flag, so no later iceoryx2
//! call changes who gets them. A signal that interrupts the main thread's sleep in `Node::wait`
//! still ends that sleep at once (no `SA_RESTART`).

use std::sync::atomic::{AtomicI32, Ordering};

use anyhow::{bail, Result};

static REQUESTED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Async-signal-safe: one atomic store.
    REQUESTED.store(sig, Ordering::SeqCst);
}

fn both() -> libc::sigset_t {
    // SAFETY: sigemptyset/sigaddset initialise the set they are given.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        set
    }
}

/// Takes SIGINT and SIGTERM for `requested()`, and unblocks them: a parent that started this
/// process with them blocked (the signal mask survives exec) has its signal delivered now, to
/// this handler. Call first thing in `main`, before other threads exist.
pub fn install() -> Result<()> {
    // iceoryx2's handlers go in now, not later over this one.
    let _ = iceoryx2_bb_posix::signal::SignalHandler::last_signal();
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction with a valid handler and an empty mask.
        let r = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as libc::sighandler_t;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = 0;
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if r != 0 {
            bail!("cannot install the handler of {}: {}", name(sig), std::io::Error::last_os_error());
        }
    }
    let set = both();
    // SAFETY: a valid set; the old mask is not wanted.
    let r = unsafe { libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut()) };
    if r != 0 {
        bail!("cannot unblock SIGINT and SIGTERM: {}", std::io::Error::from_raw_os_error(r));
    }
    Ok(())
}

/// Blocks SIGINT and SIGTERM in the calling thread (and the threads it starts), so that the main
/// thread gets them and its sleep ends at once. For worker threads.
pub fn block_in_this_thread() {
    let set = both();
    // SAFETY: a valid set; the old mask is not wanted.
    unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
}

/// The signal received since `install`, if any.
pub fn requested() -> Option<i32> {
    match REQUESTED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

pub fn name(sig: i32) -> &'static str {
    match sig {
        libc::SIGINT => "SIGINT",
        libc::SIGTERM => "SIGTERM",
        _ => "a signal",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigterm_sets_the_flag_instead_of_killing() {
        install().unwrap();
        assert_eq!(requested(), None);
        // SAFETY: raise(3) to this process, whose handler is installed above.
        unsafe { libc::raise(libc::SIGTERM) };
        assert_eq!(requested(), Some(libc::SIGTERM));
        assert_eq!(name(libc::SIGTERM), "SIGTERM");
    }
}
