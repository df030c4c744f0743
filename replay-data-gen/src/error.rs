//! The simulator's error type. Every fallible public function returns [`Result`].

use std::path::PathBuf;

/// Library result alias.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in the simulator and replayer.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An error from the gpcd core (I/O, frames, meshes, arguments).
    #[error(transparent)]
    Core(#[from] gpcd_core::Error),
    /// A sensor preset, scene or trajectory description that cannot be used.
    #[error("{what}: {reason}")]
    Config { what: String, reason: String },
    /// A TOML file that does not parse or does not match the schema.
    #[error("{path}: {reason}")]
    Toml { path: PathBuf, reason: String },
    /// A LAS/LAZ writing failure.
    #[error("LAS output {path}: {reason}")]
    Las { path: PathBuf, reason: String },
    /// A zenoh session or publication failure.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl Error {
    /// A configuration error about `what`.
    pub fn config(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config {
            what: what.into(),
            reason: reason.into(),
        }
    }

    /// An I/O error with its path (wrapped as a core error).
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Core(gpcd_core::Error::io(path, source))
    }
}
