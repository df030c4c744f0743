//! Gives the daemon's build info (`gpcd_build_info{git_sha}` on /metrics, `/status`) the
//! commit it was built from: `GPCD_GIT_SHA` from the environment when set (the Dockerfile's
//! build argument), else `git rev-parse --short=12 HEAD` of the checkout this crate sits in.
//! Outside a git checkout (a source tarball) or without git the daemon reports `unknown`.

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(args)
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let s = String::from_utf8(out.stdout).ok()?.trim().to_owned();
    (!s.is_empty()).then_some(s)
}

fn main() {
    println!("cargo:rerun-if-env-changed=GPCD_GIT_SHA");
    if std::env::var_os("GPCD_GIT_SHA").is_some() {
        return;
    }
    let Some(manifest) = std::env::var_os("CARGO_MANIFEST_DIR") else {
        return;
    };
    let dir = PathBuf::from(manifest);
    let Some(git_dir) = git(&dir, &["rev-parse", "--absolute-git-dir"]) else {
        return;
    };
    // Rerun when HEAD moves: the HEAD file (a checkout of another branch or commit) and the
    // branch's ref, loose or packed. Only paths that exist are named (a missing one would
    // rerun this script on every build).
    let git_dir = PathBuf::from(git_dir);
    let head = git_dir.join("HEAD");
    let mut watch = vec![head.clone()];
    if let Ok(text) = std::fs::read_to_string(&head)
        && let Some(reference) = text.trim().strip_prefix("ref: ")
    {
        watch.push(git_dir.join(reference));
        watch.push(git_dir.join("packed-refs"));
    }
    for path in watch.iter().filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    if let Some(sha) = git(&dir, &["rev-parse", "--short=12", "HEAD"]) {
        println!("cargo:rustc-env=GPCD_GIT_SHA={sha}");
    }
}
