//! Paths to remove if the process is stopped early: scratch folders and temporary files
//! register here while they exist, and a signal handler in the binary calls [`remove_all`]
//! before exiting (destructors do not run on SIGINT/SIGTERM).
//!
//! [`create_registered`] creates and registers a path in one step under the same lock as
//! [`remove_all`], and refuses to create anything once `remove_all` has run, so a signal
//! that arrives while a scratch folder is being made leaves nothing behind.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Attempts at removing one registered folder in [`remove_all`] (2 ms apart).
pub const REMOVE_TRIES: usize = 50;

/// The process-wide registry the signal handler empties.
static GLOBAL: Registry = Registry::new();

/// Registered paths, and whether the registry was emptied for exit.
struct Registry {
    live: Mutex<Live>,
    next: AtomicU64,
}

struct Live {
    paths: Vec<(u64, PathBuf)>,
    exiting: bool,
}

/// A registration; dropping it forgets the path (the owner removed or renamed it).
#[derive(Debug)]
pub struct Registered {
    id: u64,
    registry: &'static Registry,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Registry")
    }
}

impl Drop for Registered {
    fn drop(&mut self) {
        if let Ok(mut live) = self.registry.live.lock() {
            live.paths.retain(|(id, _)| *id != self.id);
        }
    }
}

impl Registry {
    const fn new() -> Registry {
        Registry {
            live: Mutex::new(Live {
                paths: Vec::new(),
                exiting: false,
            }),
            next: AtomicU64::new(0),
        }
    }

    fn register(&'static self, path: &Path) -> Registered {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut live) = self.live.lock() {
            live.paths.push((id, path.to_path_buf()));
        }
        Registered { id, registry: self }
    }

    fn create_registered<T>(
        &'static self,
        path: &Path,
        create: impl FnOnce(&Path) -> std::io::Result<T>,
    ) -> std::io::Result<(T, Registered)> {
        let mut live = self
            .live
            .lock()
            .map_err(|_| std::io::Error::other("the cleanup registry is poisoned"))?;
        if live.exiting {
            return Err(std::io::Error::new(
                std::io::ErrorKind::Interrupted,
                "interrupted: the process is exiting",
            ));
        }
        let made = create(path)?;
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        live.paths.push((id, path.to_path_buf()));
        Ok((made, Registered { id, registry: self }))
    }

    fn exiting(&self) -> bool {
        // A poisoned lock (a creation that panicked) is not a signal: reading `true` there
        // would park `main` for ever. `remove_all` sets the flag only through a good lock.
        self.live.lock().is_ok_and(|live| live.exiting)
    }

    fn remove_all(&self) -> usize {
        let paths: Vec<PathBuf> = match self.live.lock() {
            Ok(mut live) => {
                live.exiting = true;
                live.paths.drain(..).map(|(_, p)| p).collect()
            }
            Err(_) => return 0,
        };
        paths
            .iter()
            .filter(|p| {
                if p.is_dir() {
                    remove_folder(p)
                } else {
                    std::fs::remove_file(p).is_ok()
                }
            })
            .count()
    }
}

/// Removes a folder that other threads may still be writing files into: first renamed (so
/// their next file, opened by the old path, fails instead of landing in it), then emptied
/// and removed, tried again up to [`REMOVE_TRIES`] times.
fn remove_folder(p: &Path) -> bool {
    let mut name = p.file_name().unwrap_or_default().to_os_string();
    name.push(".removing");
    let moved = p.with_file_name(name);
    let target = if std::fs::rename(p, &moved).is_ok() {
        moved
    } else {
        p.to_path_buf()
    };
    (0..REMOVE_TRIES).any(|t| {
        if t > 0 {
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        std::fs::remove_dir_all(&target).is_ok() || !target.exists()
    })
}

/// Registers `path` (a file or a folder) for [`remove_all`] until the guard is dropped.
pub fn register(path: &Path) -> Registered {
    GLOBAL.register(path)
}

/// Creates `path` with `create` and registers it, with no moment in between at which
/// [`remove_all`] could miss it; once `remove_all` has run nothing is created (an
/// `Interrupted` error). Errors of `create` are returned as they are (nothing registered).
pub fn create_registered<T>(
    path: &Path,
    create: impl FnOnce(&Path) -> std::io::Result<T>,
) -> std::io::Result<(T, Registered)> {
    GLOBAL.create_registered(path, create)
}

/// Removes every registered path that still exists (folders with their contents); returns
/// how many were removed. For a process about to exit: from then on [`create_registered`]
/// refuses to create anything. A folder that other threads are still writing files into
/// can fail to go at the first try (a file created while it is being emptied): it is tried
/// again, up to [`REMOVE_TRIES`] times.
pub fn remove_all() -> usize {
    GLOBAL.remove_all()
}

/// Whether [`remove_all`] has started: the process is exiting for a signal. Work that fails
/// from then on most likely failed because its scratch was removed under it, so the binary
/// leaves the exit (and its code, 128 + signal) to the signal thread instead of reporting
/// that error.
pub fn exiting() -> bool {
    GLOBAL.exiting()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registered_paths_are_removed_until_released() {
        // A registry of its own: the process-wide one serves the other tests.
        let registry: &'static Registry = Box::leak(Box::new(Registry::new()));
        let dir = std::env::temp_dir().join(format!(
            "gpcd-cleanup-{}",
            crate::util::unique::random_suffix()
        ));
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("sub/f"), b"x").unwrap();
        let kept = dir.join("kept");
        std::fs::write(&kept, b"x").unwrap();
        let g1 = registry.register(&dir.join("sub"));
        let g2 = registry.register(&kept);
        drop(g2); // released: the owner kept it
        assert!(!registry.exiting());
        // Created and registered in one step.
        let made = dir.join("made");
        let ((), g3) = registry
            .create_registered(&made, |p| std::fs::create_dir(p))
            .unwrap();
        assert!(made.is_dir());
        // A failed creation registers nothing (and keeps the existing folder).
        let again = registry.create_registered(&made, |p| std::fs::create_dir(p));
        assert_eq!(again.unwrap_err().kind(), std::io::ErrorKind::AlreadyExists);
        assert_eq!(registry.remove_all(), 2);
        assert!(registry.exiting());
        assert!(!dir.join("sub").exists());
        assert!(!made.exists());
        assert!(kept.exists());
        // Once emptied for exit, nothing new is created.
        let late = dir.join("late");
        let err = registry
            .create_registered(&late, |p| std::fs::create_dir(p))
            .unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::Interrupted);
        assert!(!late.exists());
        drop((g1, g3));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_folder_filled_while_it_is_removed_still_goes() {
        let registry: &'static Registry = Box::leak(Box::new(Registry::new()));
        let dir = std::env::temp_dir().join(format!(
            "gpcd-cleanup-busy-{}",
            crate::util::unique::random_suffix()
        ));
        let ((), _guard) = registry
            .create_registered(&dir, |p| std::fs::create_dir(p))
            .unwrap();
        // A writer keeps adding files until the folder is gone (as spill writers do until
        // the process exits).
        let writer = {
            let dir = dir.clone();
            std::thread::spawn(move || {
                let mut n = 0u64;
                while std::fs::write(dir.join(format!("f{n}")), b"x").is_ok() {
                    n += 1;
                }
                n
            })
        };
        while std::fs::read_dir(&dir).map_or(0, |d| d.count()) < 100 {
            std::thread::yield_now();
        }
        assert_eq!(registry.remove_all(), 1);
        assert!(!dir.exists());
        assert!(writer.join().unwrap() >= 100);
    }
}
