//! The one error type of spec building: every message names the layer path and the op.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum SpecError {
    /// A rule of an op was broken; `message` carries the shapes involved.
    #[error("spec error in `{path}` ({op}): {message}")]
    Op { path: String, op: String, message: String },
    /// A problem with the spec as a whole (duplicate names, unknown references, TOML form).
    #[error("spec error: {0}")]
    Spec(String),
}

impl SpecError {
    pub fn op(path: &str, op: &str, message: impl Into<String>) -> SpecError {
        SpecError::Op { path: path.to_string(), op: op.to_string(), message: message.into() }
    }
}

pub type Result<T, E = SpecError> = std::result::Result<T, E>;
