//! The errors a report can stop on; each names the file (and line) at fault.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{}: no such file or directory", .0.display())]
    NotFound(PathBuf),
    #[error("no summary.json found under {0}")]
    NoRuns(String),
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: malformed JSON: {source}", path.display())]
    BadJson { path: PathBuf, source: serde_json::Error },
    #[error("{}:{line}: {msg}", path.display())]
    BadLine { path: PathBuf, line: usize, msg: String },
    #[error("{}: {msg}", path.display())]
    BadFile { path: PathBuf, msg: String },
    #[error("{0}")]
    Inconsistent(String),
}

impl ReportError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        let path = path.into();
        if source.kind() == std::io::ErrorKind::NotFound {
            return ReportError::NotFound(path);
        }
        ReportError::Io { path, source }
    }

    pub(crate) fn bad_file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        ReportError::BadFile { path: path.into(), msg: msg.into() }
    }
}

pub type Result<T, E = ReportError> = std::result::Result<T, E>;
