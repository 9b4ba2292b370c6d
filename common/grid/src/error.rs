//! The crate's one error type.

use thiserror::Error;

/// Every fallible operation in `imsm-grid` returns this error.
#[derive(Debug, Error)]
pub enum Error {
    /// An argument, an option or a network is out of range, inconsistent or unsolvable; names what.
    #[error("invalid `{what}`: {reason}")]
    Invalid { what: String, reason: String },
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

impl Error {
    pub fn invalid(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Invalid { what: what.into(), reason: reason.into() }
    }
}
