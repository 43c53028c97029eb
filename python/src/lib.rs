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

/// `zoo(name, config=None, outputs=None, compute="f32")`: a model of the zoo (`afro compile --zoo`) from its
/// TOML config text.
#[pyfunction]
#[pyo3(signature = (name, config=None, outputs=None, compute="f32"))]
fn zoo(
    py: Python<'_>,
    name: &str,
    config: Option<&str>,
    outputs: Option<Vec<String>>,
    compute: &str,
) -> PyResult<afro_lowering::py_api::PyModel> {
    let graph =
        afro_models::zoo::build(name, config).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
    afro_lowering::py_api::PyModel::from_graph(py, graph, outputs, compute)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // Inside a host Python: use its packages, never build a venv.
    set_host(Host::Extension);
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(version, m)?)?;
    m.add_function(wrap_pyfunction!(zoo, m)?)?;
    afro_lowering::py_api::register(m)
}
