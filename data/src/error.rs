//! The one error type of the crate. Every variant names the file and says what is wrong in one line, so the CLI
//! can print it as `error: ...` as it is.

use std::path::{Path, PathBuf};

/// What went wrong reading or writing an episode dataset. Each message names the path and the cause.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file does not exist.
    #[error("{}: no such file", path.display())]
    NotFound { path: PathBuf },
    /// An I/O error other than a missing file (permissions, a full disk, ...).
    #[error("cannot {action} {}: {err}", path.display())]
    Io { path: PathBuf, action: &'static str, err: std::io::Error },
    /// The file does not start with the MCAP magic bytes.
    #[error("{} is not an MCAP file: {detail}", path.display())]
    NotMcap { path: PathBuf, detail: String },
    /// The file is an MCAP file that stops early (no footer / end magic): an interrupted write or a cut copy.
    #[error("{} is truncated: {detail}", path.display())]
    Truncated { path: PathBuf, detail: String },
    /// A record of the file cannot be parsed, fails its CRC, or disagrees with the index.
    #[error("{} is corrupt: {detail}", path.display())]
    Corrupt { path: PathBuf, detail: String },
    /// A valid MCAP file that lacks a record, topic, channel or metadata key the format requires.
    #[error("{} is not a complete afro episode dataset: {detail}", path.display())]
    Missing { path: PathBuf, detail: String },
    /// Steps of one file whose arrays do not have the same shapes.
    #[error("{}: inconsistent shapes: {detail}", path.display())]
    Shape { path: PathBuf, detail: String },
    /// A bad argument: a reserved metadata key, calls out of order, an episode index out of range, ...
    #[error("{}: {detail}", path.display())]
    Invalid { path: PathBuf, detail: String },
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    pub(crate) fn io(path: &Path, action: &'static str, err: std::io::Error) -> Self {
        if err.kind() == std::io::ErrorKind::NotFound && action == "open" {
            DataError::NotFound { path: path.to_path_buf() }
        } else {
            DataError::Io { path: path.to_path_buf(), action, err }
        }
    }

    /// The path the error is about.
    pub fn path(&self) -> &Path {
        match self {
            DataError::NotFound { path }
            | DataError::Io { path, .. }
            | DataError::NotMcap { path, .. }
            | DataError::Truncated { path, .. }
            | DataError::Corrupt { path, .. }
            | DataError::Missing { path, .. }
            | DataError::Shape { path, .. }
            | DataError::Invalid { path, .. } => path,
        }
    }
}

/// `e` and its sources joined by `: ` on one line (the mcap and binrw errors keep their detail in sources and
/// some of them span several lines).
pub(crate) fn describe(e: &dyn std::error::Error) -> String {
    let mut parts = vec![e.to_string()];
    let mut src = e.source();
    while let Some(s) = src {
        let t = s.to_string();
        if !parts.iter().any(|p| p.contains(&t)) {
            parts.push(t);
        }
        src = s.source();
    }
    parts.join(": ").split_whitespace().collect::<Vec<_>>().join(" ")
}
