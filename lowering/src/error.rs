//! Errors of the bridge. A Python exception keeps its type, message and traceback text so the CLI can show
//! one clear message naming the cause.

use pyo3::prelude::*;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum LoweringError {
    #[error(transparent)]
    Spec(#[from] afro_dsl::SpecError),
    #[error("Python environment: {0}")]
    Env(String),
    #[error("{0}")]
    Python(String),
    #[error("{0}")]
    Other(String),
}

pub type Result<T, E = LoweringError> = std::result::Result<T, E>;

/// Renders a Python exception as `Type: message` plus the last traceback lines.
pub fn describe(py: Python<'_>, err: &PyErr) -> String {
    let value = err.value(py);
    let kind = value.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "Exception".into());
    let msg = value.str().map(|s| s.to_string()).unwrap_or_default();
    let mut text = format!("{kind}: {msg}");
    if std::env::var_os("AFRO_TRACEBACK").is_some() {
        if let Some(tb) = err.traceback(py) {
            if let Ok(t) = tb.format() {
                text = format!("{t}{text}");
            }
        }
    }
    text
}

/// Turns a Python exception into an `anyhow` error carrying its text (for `map_err` in callers using anyhow).
pub fn py_error(py: Python<'_>) -> impl Fn(PyErr) -> anyhow::Error + Copy + '_ {
    move |e| anyhow::anyhow!(describe(py, &e))
}

impl LoweringError {
    pub fn from_py(py: Python<'_>, err: PyErr) -> LoweringError {
        LoweringError::Python(describe(py, &err))
    }
}

/// Converts a `PyResult` into this crate's error with the exception text.
pub trait PyResultExt<T> {
    fn py_context(self, py: Python<'_>, what: &str) -> Result<T>;
}

impl<T> PyResultExt<T> for PyResult<T> {
    fn py_context(self, py: Python<'_>, what: &str) -> Result<T> {
        self.map_err(|e| LoweringError::Python(format!("{what}: {}", describe(py, &e))))
    }
}
