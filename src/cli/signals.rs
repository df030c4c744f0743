//! SIGINT, SIGTERM and SIGHUP for the batch commands: remove the registered scratch folders
//! and temporary files (`gpcd::util::cleanup`), then exit with 128 + the signal number.
//!
//! The signals are blocked in the main thread before any other thread starts (so every
//! thread inherits the mask) and taken by one thread in `sigwait`: no code runs inside a
//! signal handler. Not used by the daemon, which drains its streams on the same signals
//! through tokio.

/// Starts the signal thread; call before any other thread is spawned.
#[cfg(unix)]
pub fn clean_up_on_signal() {
    // SAFETY: plain libc calls on a zeroed, then initialised, local signal set.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaddset(&mut set, s);
        }
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        set
    };
    let spawned = std::thread::Builder::new()
        .name("gpcd-signals".into())
        .spawn(move || {
            let mut sig: libc::c_int = 0;
            // SAFETY: `set` is a valid signal set and `sig` a valid out pointer.
            if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
                return;
            }
            let removed = gpcd::util::cleanup::remove_all();
            eprintln!("interrupted (signal {sig}): removed {removed} temporary path(s)");
            std::process::exit(128 + sig);
        });
    if spawned.is_err() {
        // No watcher thread: restore the default behaviour rather than ignore the signals.
        // SAFETY: as above.
        unsafe {
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}

/// Called by `main` before it exits on its own: if a signal is being handled, parks the
/// thread so the signal thread alone exits (with 128 + the signal). Without this, an error
/// that the removal itself caused (a worker's spill file vanished) could win the race and
/// exit with 2 and a misleading message.
pub fn wait_if_interrupted() {
    if gpcd::util::cleanup::exiting() {
        loop {
            std::thread::park();
        }
    }
}

/// Without unix signals there is nothing to install.
#[cfg(not(unix))]
pub fn clean_up_on_signal() {}
