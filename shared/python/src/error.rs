//! The crate's one error type, free of PyO3 so the logic it reports on
//! is testable with `cargo test`; converted to a Python exception at the
//! boundary (`From<Error> for PyErr`).

use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyTypeError, PyValueError};
use pyo3::PyErr;

/// A bad input or an unreadable file, its message naming the field or path.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// `ValueError`: wrong shape, out-of-range or non-finite value, a
    /// corrupt or mismatched file.
    Value(String),
    /// `TypeError`: an argument of the wrong kind.
    Type(String),
    /// `FileNotFoundError`.
    NotFound(String),
    /// `OSError`: any other I/O failure.
    Io(String),
}

impl Error {
    pub fn value(msg: impl Into<String>) -> Self {
        Error::Value(msg.into())
    }

    /// An I/O error on `what` (a path or a field naming one), by kind.
    pub fn io(what: &str, e: &std::io::Error) -> Self {
        match e.kind() {
            std::io::ErrorKind::NotFound => Error::NotFound(format!("{what}: {e}")),
            _ => Error::Io(format!("{what}: {e}")),
        }
    }

    pub fn message(&self) -> &str {
        match self {
            Error::Value(m) | Error::Type(m) | Error::NotFound(m) | Error::Io(m) => m,
        }
    }
}

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.message())
    }
}

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        match e {
            Error::Value(m) => PyValueError::new_err(m),
            Error::Type(m) => PyTypeError::new_err(m),
            Error::NotFound(m) => PyFileNotFoundError::new_err(m),
            Error::Io(m) => PyOSError::new_err(m),
        }
    }
}

/// A config error: a missing file is `FileNotFoundError`, the rest
/// (parse errors, a field out of range, an unknown preset) `ValueError`.
impl From<tandem::ConfigError> for Error {
    fn from(e: tandem::ConfigError) -> Self {
        match &e {
            tandem::ConfigError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                Error::NotFound(e.to_string())
            }
            tandem::ConfigError::Io { .. } => Error::Io(e.to_string()),
            _ => Error::Value(e.to_string()),
        }
    }
}

impl From<tandem::model::roll::RollLibraryError> for Error {
    fn from(e: tandem::model::roll::RollLibraryError) -> Self {
        match &e {
            tandem::model::roll::RollLibraryError::Io { source, .. }
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                Error::NotFound(e.to_string())
            }
            tandem::model::roll::RollLibraryError::Io { .. } => Error::Io(e.to_string()),
            _ => Error::Value(e.to_string()),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
