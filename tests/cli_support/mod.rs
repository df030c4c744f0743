//! Running the `gpcd` binary from integration tests: one runner and one scratch-folder helper
//! for every test file that drives the CLI.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// Exit code and captured output of one `gpcd` run.
pub struct Out {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

/// Which ../shared the binary sees.
#[derive(Clone, Copy)]
pub enum Shared {
    /// Whatever this machine has (the published weights when ../shared is present).
    AsFound,
    /// None: `GPCD_SHARED_DIR` points at a folder that does not exist (and `GPCD_MODELS_DIR`
    /// is unset), so the run takes the paths a fresh clone without ../shared takes.
    Hidden,
}

/// Runs `gpcd args` in `cwd` with logging quiet (`GPCD_LOG=error`, no `RUST_LOG`).
pub fn run_gpcd(args: &[&str], cwd: &Path, shared: Shared) -> Out {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gpcd"));
    cmd.args(args)
        .current_dir(cwd)
        .env_remove("RUST_LOG")
        .env("GPCD_LOG", "error");
    if let Shared::Hidden = shared {
        cmd.env("GPCD_SHARED_DIR", cwd.join("no-shared-here"))
            .env_remove("GPCD_MODELS_DIR");
    }
    let o = cmd.output().expect("run gpcd");
    Out {
        code: o.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// An empty folder `gpcd-<prefix>-<name>-<pid>` under the system temp dir.
pub fn scratch_dir(prefix: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gpcd-{prefix}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create scratch folder");
    d
}
