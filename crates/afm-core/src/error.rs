//! The one error type of afm-core. Every variant names the file (and key or frame) it concerns
//! and says what was expected, so a user can fix the input without reading the source.

use std::path::{Path, PathBuf};

/// Errors raised by afm-core.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O failure on a named file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file whose contents are not what the format says (bad JSON, a missing key,
    /// a frame of the wrong size, a matrix that is not rigid, ...).
    #[error("{path}: {what}")]
    Format { path: PathBuf, what: String },
    /// An argument or in-memory input that cannot be used.
    #[error("{0}")]
    Invalid(String),
}

/// Result alias used throughout afm-core.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
    /// A format error on `path`.
    pub fn format(path: impl AsRef<Path>, what: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            what: what.into(),
        }
    }
    /// An invalid argument.
    pub fn invalid(what: impl Into<String>) -> Self {
        Error::Invalid(what.into())
    }
}
