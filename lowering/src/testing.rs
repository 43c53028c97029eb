//! For tests and tools: run a closure with the project's interpreter, panicking with the Python traceback.

use pyo3::prelude::*;

pub fn with_py<T>(f: impl FnOnce(Python<'_>) -> PyResult<T>) -> T {
    crate::pyenv::start_python().expect("the project's Python environment");
    Python::attach(|py| match f(py) {
        Ok(v) => v,
        Err(e) => panic!("{}", crate::error::describe(py, &e)),
    })
}
