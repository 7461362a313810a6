//! The crate's error type: every failure names what a user can fix.

use std::path::{Path, PathBuf};

/// Errors from loading data and running the model. Messages name the file
/// and say what was expected.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file the manifest lists is not there.
    #[error("{}: missing (the manifest lists it; regenerate the data or fix the manifest)", path.display())]
    Missing { path: PathBuf },
    /// A file exists but its content is not what the format says.
    #[error("{file}: {msg}")]
    Format { file: String, msg: String },
    /// A file was written by a format version this build does not read.
    #[error("{file}: format version {found} is not supported; this egopm reads version {expected} (regenerate the data with the matching tools/metaworld/generate.py)")]
    Version {
        file: String,
        found: u64,
        expected: u64,
    },
    /// An argument is out of range or inconsistent.
    #[error("{0}")]
    Invalid(String),
    /// A tensor operation failed (a shape that does not fit, a missing weight).
    #[cfg(feature = "model")]
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
    /// An image could not be encoded or decoded.
    #[cfg(feature = "model")]
    #[error("image: {0}")]
    Image(#[from] image::ImageError),
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    #[cfg_attr(target_arch = "wasm32", allow(dead_code))]
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            Error::Missing { path: path.to_path_buf() }
        } else {
            Error::Io { path: path.to_path_buf(), source }
        }
    }

    #[cfg_attr(not(feature = "model"), allow(dead_code))]
    pub(crate) fn format(file: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Format { file: file.into(), msg: msg.into() }
    }
}
