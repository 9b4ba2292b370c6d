//! The library's one error type.

use thiserror::Error;

/// Every fallible operation in `imsm-common` returns this error.
#[derive(Debug, Error)]
pub enum Error {
    /// A configuration value is out of range or inconsistent; names the field.
    #[error("invalid config field `{field}`: {reason}")]
    Config { field: String, reason: String },
    /// Two tensors or buffers whose sizes must agree do not.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape { what: String, expected: usize, got: usize },
    /// A named parameter blob does not match the model's layout.
    #[error("parameter layout mismatch: {0}")]
    Layout(String),
    /// An unknown name was given (environment, activation, ...).
    #[error("unknown {kind} `{name}` (known: {known})")]
    Unknown { kind: &'static str, name: String, known: String },
    /// Zenoh could not be configured or a session operation failed.
    #[error("zenoh: {0}")]
    Transport(String),
    /// Saved state (of an environment, a collector, a module) does not fit.
    #[error("saved state does not fit: {0}")]
    State(String),
    /// A checkpoint could not be read.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: String, reason: String },
    /// A data file (a network case) is malformed; names the file and line.
    #[error("{file}:{line}: {reason}")]
    Parse { file: String, line: usize, reason: String },
    /// An iterative solver stopped without meeting its tolerance.
    #[error("{method} did not converge in {iterations} iterations (largest mismatch {mismatch:.3e} pu)")]
    NoConvergence { method: &'static str, iterations: usize, mismatch: f64 },
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The power-systems crate's errors, as this crate has always reported them: an invalid input
/// names its field as a config error does, so the binaries' messages stay what they were.
impl From<imsm_grid::Error> for Error {
    fn from(e: imsm_grid::Error) -> Self {
        match e {
            imsm_grid::Error::Invalid { what, reason } => Error::Config { field: what, reason },
            imsm_grid::Error::Parse { file, line, reason } => Error::Parse { file, line, reason },
            imsm_grid::Error::NoConvergence { method, iterations, mismatch } => {
                Error::NoConvergence { method, iterations, mismatch }
            }
            imsm_grid::Error::Io { path, source } => Error::Io { path, source },
        }
    }
}

impl Error {
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config { field: field.into(), reason: reason.into() }
    }

    pub fn shape(what: impl Into<String>, expected: usize, got: usize) -> Self {
        Error::Shape { what: what.into(), expected, got }
    }
}
