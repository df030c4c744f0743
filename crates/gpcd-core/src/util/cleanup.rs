//! Paths to remove if the process is stopped early: scratch folders and temporary files
//! register here while they exist, and a signal handler in the binary calls [`remove_all`]
//! before exiting (destructors do not run on SIGINT/SIGTERM).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

static LIVE: Mutex<Vec<(u64, PathBuf)>> = Mutex::new(Vec::new());
static NEXT: AtomicU64 = AtomicU64::new(0);

/// A registration; dropping it forgets the path (the owner removed or renamed it).
#[derive(Debug)]
pub struct Registered(u64);

impl Drop for Registered {
    fn drop(&mut self) {
        if let Ok(mut live) = LIVE.lock() {
            live.retain(|(id, _)| *id != self.0);
        }
    }
}

/// Registers `path` (a file or a folder) for [`remove_all`] until the guard is dropped.
pub fn register(path: &Path) -> Registered {
    let id = NEXT.fetch_add(1, Ordering::Relaxed);
    if let Ok(mut live) = LIVE.lock() {
        live.push((id, path.to_path_buf()));
    }
    Registered(id)
}

/// Removes every registered path that still exists (folders with their contents); returns
/// how many were removed. For a process about to exit.
pub fn remove_all() -> usize {
    let paths: Vec<PathBuf> = match LIVE.lock() {
        Ok(mut live) => live.drain(..).map(|(_, p)| p).collect(),
        Err(_) => return 0,
    };
    paths
        .iter()
        .filter(|p| {
            if p.is_dir() {
                std::fs::remove_dir_all(p).is_ok()
            } else {
                std::fs::remove_file(p).is_ok()
            }
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registered_paths_are_removed_until_released() {
        let dir = std::env::temp_dir().join(format!(
            "gpcd-cleanup-{}",
            crate::util::unique::random_suffix()
        ));
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("sub/f"), b"x").unwrap();
        let kept = dir.join("kept");
        std::fs::write(&kept, b"x").unwrap();
        let g1 = register(&dir.join("sub"));
        let g2 = register(&kept);
        drop(g2); // released: the owner kept it
        assert!(remove_all() >= 1);
        assert!(!dir.join("sub").exists());
        assert!(kept.exists());
        drop(g1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
