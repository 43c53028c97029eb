//! The wheel's native module `afro._native`: the CLI's `run(argv)` and the Python API classes.

use afro_lowering::pyenv::{set_host, Host};
use pyo3::prelude::*;

/// Runs the afro CLI with `argv` (program name first); returns the exit code.
#[pyfunction]
fn run(py: Python<'_>, argv: Vec<String>) -> i32 {
    py.detach(|| afro::run(argv))
}

#[pyfunction]
fn version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // Inside a host Python: use its packages, never build a venv.
    set_host(Host::Extension);
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(version, m)?)?;
    afro_lowering::py_api::register(m)
}
