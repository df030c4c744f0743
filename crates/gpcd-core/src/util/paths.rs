//! Where shared, read-only assets live (published weights, meshes, LAS samples).
//!
//! The project never commits those assets; it reads them from the `shared/` folder that sits
//! beside the repository (`../shared` from the repo root), or from `$GPCD_SHARED_DIR`.

use std::path::PathBuf;

/// The shared asset folder, if one can be found: `$GPCD_SHARED_DIR`, then `../shared`
/// relative to the current directory, then `../shared` relative to this crate's sources.
pub fn shared_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("GPCD_SHARED_DIR") {
        let d = PathBuf::from(d);
        return d.is_dir().then_some(d);
    }
    let candidates = [
        PathBuf::from("../shared"),
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared")),
    ];
    candidates
        .into_iter()
        .find(|d| d.join("spec").is_dir() || d.join("models").is_dir())
}

/// A file or folder under the shared folder, if it exists.
pub fn shared_path(rel: &str) -> Option<PathBuf> {
    shared_dir().map(|d| d.join(rel)).filter(|p| p.exists())
}

/// For tests: the shared path, or `None` after printing why the test is skipped.
pub fn shared_or_skip(rel: &str, test: &str) -> Option<PathBuf> {
    let p = shared_path(rel);
    if p.is_none() {
        eprintln!("SKIP {test}: ../shared/{rel} not found (set GPCD_SHARED_DIR to run it)");
    }
    p
}
