//! OptimizerSpec -> optax: AdamW with a schedule, optionally after global-norm clipping.

use afro_dsl::{OptimizerSpec, Schedule};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The optax schedule for `spec` (a float for a constant rate).
pub fn build_schedule<'py>(py: Python<'py>, spec: &OptimizerSpec) -> PyResult<Bound<'py, PyAny>> {
    let optax = py.import("optax")?;
    match &spec.schedule {
        Schedule::Constant => optax.call_method1("constant_schedule", (spec.lr,)),
        Schedule::WarmupCosine { warmup_steps, decay_steps, end_value } => {
            let kw = PyDict::new(py);
            kw.set_item("init_value", 0.0)?;
            kw.set_item("peak_value", spec.lr)?;
            kw.set_item("warmup_steps", *warmup_steps)?;
            kw.set_item("decay_steps", *decay_steps)?;
            kw.set_item("end_value", *end_value)?;
            optax.getattr("warmup_cosine_decay_schedule")?.call((), Some(&kw))
        }
    }
}

/// The optax GradientTransformation for `spec`.
pub fn build_optimizer<'py>(py: Python<'py>, spec: &OptimizerSpec) -> PyResult<Bound<'py, PyAny>> {
    let optax = py.import("optax")?;
    let kw = PyDict::new(py);
    kw.set_item("learning_rate", build_schedule(py, spec)?)?;
    kw.set_item("b1", spec.b1)?;
    kw.set_item("b2", spec.b2)?;
    kw.set_item("eps", spec.eps)?;
    kw.set_item("weight_decay", spec.weight_decay)?;
    let adamw = optax.getattr("adamw")?.call((), Some(&kw))?;
    match spec.clip_grad_norm {
        None => Ok(adamw),
        Some(c) => optax.call_method1("chain", (optax.call_method1("clip_by_global_norm", (c,))?, adamw)),
    }
}
