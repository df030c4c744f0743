//! Turning panics into errors without the default hook's "thread … panicked at" print.
//!
//! [`catch`] runs a closure under `catch_unwind`. While any `catch` is running anywhere in the
//! process, a panic hook installed on first use records the panic's message and location in
//! the log (`tracing`, debug) instead of printing it; outside a `catch` the previous hook runs
//! as before. Process-wide rather than per thread, because a panic inside a rayon job is
//! raised on a worker thread and only re-raised in the thread that called `catch`.

use std::panic::{AssertUnwindSafe, PanicHookInfo};
use std::sync::Once;
use std::sync::atomic::{AtomicUsize, Ordering};

static ACTIVE: AtomicUsize = AtomicUsize::new(0);
static INSTALL: Once = Once::new();

fn install_hook() {
    INSTALL.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info: &PanicHookInfo<'_>| {
            if ACTIVE.load(Ordering::SeqCst) > 0 {
                let at = info
                    .location()
                    .map(|l| format!("{}:{}", l.file(), l.line()))
                    .unwrap_or_default();
                tracing::debug!(at, "caught panic: {}", message(info.payload()));
            } else {
                previous(info);
            }
        }));
    });
}

/// The text of a panic payload (`&str` or `String`; anything else is "unknown panic").
pub fn message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

struct Active;

impl Active {
    fn enter() -> Active {
        ACTIVE.fetch_add(1, Ordering::SeqCst);
        Active
    }
}

impl Drop for Active {
    fn drop(&mut self) {
        ACTIVE.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Runs `f`; a panic inside it (or in rayon jobs it waits for) comes back as `Err(message)`.
///
/// Only for code whose state is dropped or rebuilt after a panic (a frame's work, a
/// third-party decoder's call): the closure is treated as unwind safe.
pub fn catch<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    install_hook();
    let _active = Active::enter();
    std::panic::catch_unwind(AssertUnwindSafe(f)).map_err(|p| message(p.as_ref()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn panics_become_errors_also_from_rayon_jobs() {
        assert_eq!(catch(|| 7), Ok(7));
        let e = catch(|| -> u8 { panic!("boom {}", 3) }).unwrap_err();
        assert_eq!(e, "boom 3");
        let e = catch(|| {
            (0..64u32)
                .into_par_iter()
                .map(|i| if i == 40 { panic!("lane {i}") } else { i })
                .sum::<u32>()
        })
        .unwrap_err();
        assert_eq!(e, "lane 40");
        // Nothing stays active afterwards: the previous hook is back in charge.
        assert_eq!(ACTIVE.load(Ordering::SeqCst), 0);
    }
}
