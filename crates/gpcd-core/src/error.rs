//! The library's error type. Every fallible public function returns [`Result`].
//!
//! Errors are meant to be shown to a user as one line (`{err}`); the binary maps any of them
//! to exit code 2.

use std::path::PathBuf;

/// Library result alias.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in the library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An OS-level I/O failure, with the path involved.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An I/O failure where no path is known (stdin, sockets, in-memory buffers).
    #[error("i/o error: {0}")]
    IoPlain(#[from] std::io::Error),
    /// A file whose contents do not follow its format.
    #[error("{path}: malformed {format} file: {reason}")]
    Malformed {
        path: PathBuf,
        format: &'static str,
        reason: String,
    },
    /// A file extension (or format name) the tool does not read or write.
    #[error("{path}: unsupported format {ext:?} (supported: {supported})")]
    UnsupportedFormat {
        path: PathBuf,
        ext: String,
        supported: &'static str,
    },
    /// A cloud with no points where at least one is needed.
    #[error("{what} is empty")]
    Empty { what: String },
    /// A NaN or infinite coordinate.
    #[error("{what} has a non-finite coordinate at point {index}")]
    NonFinite { what: String, index: usize },
    /// Inputs that do not fit together (sizes, shapes, names).
    #[error("mismatched inputs: {0}")]
    Mismatch(String),
    /// An argument or configuration value out of its valid range.
    #[error("invalid {name}: {reason}")]
    InvalidArgument { name: String, reason: String },
    /// Model weights that are missing a tensor or have the wrong shape/dtype.
    #[error("weights {path}: {reason}")]
    Weights { path: PathBuf, reason: String },
    /// A wire frame (native or ROS 2) that cannot be decoded.
    #[error("malformed frame: {0}")]
    Frame(String),
    /// A zenoh session, declaration or publication failure (daemon).
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// Anything else, with a message.
    #[error("{0}")]
    Other(String),
}

impl Error {
    /// Wraps an [`std::io::Error`] with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// A malformed-file error.
    pub fn malformed(
        path: impl Into<PathBuf>,
        format: &'static str,
        reason: impl Into<String>,
    ) -> Self {
        Error::Malformed {
            path: path.into(),
            format,
            reason: reason.into(),
        }
    }

    /// An invalid-argument error.
    pub fn invalid(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidArgument {
            name: name.into(),
            reason: reason.into(),
        }
    }
}
