//! The Python API of the wheel: `afro.Model` over a TOML spec, plus the optimiser and EMA helpers.
//! Thin by design: everything it does is the Rust API above, callable from Python tests and notebooks.

use crate::emit::{emit, Emit, Emitted};
use crate::error::LoweringError;
use crate::functions::{ema_update as ema_jit, loss_fn, EmaFn, GraphFn, InitFn, Model, TrainStep, TrainStepFn};
use crate::lower::LowerOptions;
use crate::optim::build_optimizer;
use afro_dsl::{load_model_file, parse_model, DType, ModelSpec, OptimizerSpec};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use std::collections::BTreeMap;
use std::path::Path;

fn to_py(e: LoweringError) -> PyErr {
    match e {
        // Problems with what the caller asked for are ValueErrors; environment and Python failures are not.
        LoweringError::Spec(s) => PyValueError::new_err(s.to_string()),
        LoweringError::Other(m) => PyValueError::new_err(m),
        other => PyRuntimeError::new_err(other.to_string()),
    }
}

fn load(spec: &str) -> PyResult<ModelSpec> {
    let looks_like_path = spec.trim_end().ends_with(".toml") && !spec.contains('\n');
    let r = if looks_like_path { load_model_file(Path::new(spec)) } else { parse_model(spec) };
    r.map_err(|e| PyValueError::new_err(e.to_string()))
}

fn compute(s: &str) -> PyResult<LowerOptions> {
    match DType::parse(s) {
        Some(d) if d.is_float() => Ok(LowerOptions { compute: d }),
        _ => Err(PyValueError::new_err(format!("compute dtype must be f32, bf16 or f16, got `{s}`"))),
    }
}

fn parse_optimizer(toml_text: Option<&str>, fallback: Option<OptimizerSpec>) -> PyResult<OptimizerSpec> {
    let spec = match toml_text {
        Some(t) => toml::from_str::<OptimizerSpec>(t).map_err(|e| PyValueError::new_err(format!("optimizer: {e}")))?,
        None => fallback
            .ok_or_else(|| PyValueError::new_err("no optimizer: pass one or add [optimizer] to the model file"))?,
    };
    spec.validate().map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(spec)
}

/// `Model(spec, outputs=None, compute="f32")`: `spec` is a model file path or TOML text.
#[pyclass(frozen, module = "afro", name = "Model")]
pub struct PyModel {
    model: Model,
    spec: ModelSpec,
}

impl PyModel {
    /// A model from a graph built in Rust (the model zoo); it has no optimiser of its own.
    pub fn from_graph(
        py: Python<'_>,
        graph: afro_dsl::Graph,
        outputs: Option<Vec<String>>,
        compute: &str,
    ) -> PyResult<PyModel> {
        let names: Option<Vec<&str>> = outputs.as_ref().map(|o| o.iter().map(String::as_str).collect());
        let model = Model::lower(py, graph.clone(), names.as_deref(), self::compute(compute)?).map_err(to_py)?;
        Ok(PyModel { model, spec: ModelSpec { graph, optimizer: None, description: None } })
    }
}

#[pymethods]
impl PyModel {
    #[new]
    #[pyo3(signature = (spec, outputs=None, compute="f32"))]
    fn new(py: Python<'_>, spec: &str, outputs: Option<Vec<String>>, compute: &str) -> PyResult<PyModel> {
        let spec = load(spec)?;
        let names: Option<Vec<&str>> = outputs.as_ref().map(|o| o.iter().map(String::as_str).collect());
        let model = Model::lower(py, spec.graph.clone(), names.as_deref(), self::compute(compute)?).map_err(to_py)?;
        Ok(PyModel { model, spec })
    }

    /// Parameters drawn from `jax.random.key(seed)`.
    fn init<'py>(&self, py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyDict>> {
        self.model.init(py, seed)
    }

    /// The jitted `init(key)`.
    #[getter]
    fn init_fn(&self, py: Python<'_>) -> Py<PyAny> {
        self.model.init_jit.clone_ref(py)
    }

    /// The jitted `apply(params, inputs, rng=None, train=False)`.
    #[getter]
    fn apply(&self, py: Python<'_>) -> Py<PyAny> {
        self.model.apply_jit.clone_ref(py)
    }

    /// The raw callable (not jitted), for jax.jit / jax.grad / jax.vmap of your own.
    #[getter]
    fn r#fn(&self, py: Python<'_>) -> Py<GraphFn> {
        self.model.apply_fn.clone_ref(py)
    }

    /// Times the graph was traced by this model's apply and init callables (a loss or train step built from
    /// the model has its own counter).
    #[getter]
    fn trace_count(&self) -> usize {
        self.model.trace_count()
    }

    /// `f(params, batch, rng=None, train=False) -> (loss, aux)` over the named scalar output.
    #[pyo3(signature = (loss="loss"))]
    fn loss_fn(&self, py: Python<'_>, loss: &str) -> PyResult<Py<GraphFn>> {
        loss_fn(py, self.spec.graph.clone(), loss, self.model.lowered.opts).map_err(to_py)
    }

    /// `(step, opt)`: the jitted, buffer-donating `step(params, opt_state, batch, rng)` and its optimiser, whose
    /// `opt.init(params)` builds the state for the trainable parameters only (`opt.tx` is the optax object).
    /// `optimizer` is TOML text of an [optimizer] table (default: the model file's).
    #[pyo3(signature = (loss="loss", optimizer=None))]
    fn train_step<'py>(&self, py: Python<'py>, loss: &str, optimizer: Option<&str>) -> PyResult<Bound<'py, PyTuple>> {
        let opt = parse_optimizer(optimizer, self.spec.optimizer.clone())?;
        let step = TrainStep::new(py, self.spec.graph.clone(), loss, &opt, self.model.lowered.opts).map_err(to_py)?;
        let step_jit = step.step_jit.clone_ref(py).into_any();
        let opt = Py::new(py, PyOptimizer { step })?.into_any();
        PyTuple::new(py, [step_jit, opt])
    }

    /// `[(name, shape, init)]` in definition order.
    fn param_specs(&self) -> Vec<(String, Vec<usize>, String)> {
        self.spec
            .graph
            .params
            .iter()
            .map(|p| {
                (p.name.clone(), p.ty.dims.iter().filter_map(|d| d.size.known()).collect(), format!("{:?}", p.init))
            })
            .collect()
    }

    #[getter]
    fn param_count(&self) -> Option<usize> {
        self.spec.graph.param_count()
    }

    /// Inputs the planned outputs need.
    #[getter]
    fn input_names(&self) -> Vec<String> {
        self.model.lowered.plan.inputs.clone()
    }

    fn summary(&self) -> String {
        afro_dsl::summary(&self.spec.graph)
    }

    /// `"jaxpr"` or `"stablehlo"` text, or `"export"` bytes, at the given symbol sizes.
    #[pyo3(signature = (kind, dims=None))]
    fn emit(&self, py: Python<'_>, kind: &str, dims: Option<BTreeMap<String, usize>>) -> PyResult<Py<PyAny>> {
        let what = match kind {
            "jaxpr" => Emit::Jaxpr,
            "stablehlo" => Emit::StableHlo,
            "export" => Emit::Export,
            other => {
                return Err(PyValueError::new_err(format!("unknown emit kind `{other}` (jaxpr, stablehlo, export)")))
            }
        };
        match emit(py, &self.model, what, &dims.unwrap_or_default()).map_err(to_py)? {
            Emitted::Text(t) => Ok(t.into_pyobject(py)?.into_any().unbind()),
            Emitted::Bytes { data, .. } => Ok(pyo3::types::PyBytes::new(py, &data).into_any().unbind()),
        }
    }
}

/// The optimiser of a train step. Frozen parameters have no optimiser state, so `init` must split the
/// parameters the way the step does; optax's own `tx.init(params)` would not.
#[pyclass(frozen, module = "afro", name = "Optimizer")]
pub struct PyOptimizer {
    step: TrainStep,
}

#[pymethods]
impl PyOptimizer {
    fn init<'py>(&self, py: Python<'py>, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        self.step.init_state(py, &params)
    }

    #[getter]
    fn tx(&self, py: Python<'_>) -> Py<PyAny> {
        self.step.tx.clone_ref(py)
    }
}

/// The optax optimiser for an [optimizer] TOML table.
#[pyfunction]
fn optimizer<'py>(py: Python<'py>, toml_text: &str) -> PyResult<Bound<'py, PyAny>> {
    build_optimizer(py, &parse_optimizer(Some(toml_text), None)?)
}

/// The jitted `ema(target, online, momentum)` (donates `target`).
#[pyfunction]
fn ema_update(py: Python<'_>) -> PyResult<Py<PyAny>> {
    ema_jit(py)
}

/// `params` with every `teacher.*` entry replaced by a copy of its `student.*` entry.
#[pyfunction]
fn copy_into_teacher<'py>(params: Bound<'py, PyDict>, student: &str, teacher: &str) -> PyResult<Bound<'py, PyDict>> {
    crate::teacher::copy_into_teacher(&params, student, teacher)
}

/// The jitted `update(params, momentum)`: teacher <- m teacher + (1 - m) student (donates `params`).
#[pyfunction]
fn teacher_ema(py: Python<'_>, student: &str, teacher: &str) -> PyResult<Py<PyAny>> {
    crate::teacher::teacher_ema(py, student, teacher)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyModel>()?;
    m.add_class::<PyOptimizer>()?;
    m.add_class::<GraphFn>()?;
    m.add_class::<InitFn>()?;
    m.add_class::<TrainStepFn>()?;
    m.add_class::<EmaFn>()?;
    m.add_function(wrap_pyfunction!(optimizer, m)?)?;
    m.add_function(wrap_pyfunction!(ema_update, m)?)?;
    m.add_class::<crate::teacher::TeacherEmaFn>()?;
    m.add_function(wrap_pyfunction!(copy_into_teacher, m)?)?;
    m.add_function(wrap_pyfunction!(teacher_ema, m)?)?;
    Ok(())
}
