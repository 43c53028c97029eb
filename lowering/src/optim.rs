//! OptimizerSpec -> optax: AdamW with a schedule, optionally after global-norm clipping.

use afro_dsl::{OptimizerSpec, Schedule};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The optax schedule for `spec` peaking at `lr`.
pub fn build_schedule<'py>(py: Python<'py>, spec: &OptimizerSpec, lr: f64) -> PyResult<Bound<'py, PyAny>> {
    let optax = py.import("optax")?;
    match &spec.schedule {
        Schedule::Constant => optax.call_method1("constant_schedule", (lr,)),
        Schedule::WarmupCosine { warmup_steps, decay_steps, end_value } => {
            let kw = PyDict::new(py);
            kw.set_item("init_value", 0.0)?;
            kw.set_item("peak_value", lr)?;
            kw.set_item("warmup_steps", *warmup_steps)?;
            kw.set_item("decay_steps", *decay_steps)?;
            kw.set_item("end_value", *end_value)?;
            optax.getattr("warmup_cosine_decay_schedule")?.call((), Some(&kw))
        }
    }
}

fn adamw<'py>(py: Python<'py>, spec: &OptimizerSpec, lr: f64) -> PyResult<Bound<'py, PyAny>> {
    let kw = PyDict::new(py);
    kw.set_item("learning_rate", build_schedule(py, spec, lr)?)?;
    kw.set_item("b1", spec.b1)?;
    kw.set_item("b2", spec.b2)?;
    kw.set_item("eps", spec.eps)?;
    kw.set_item("weight_decay", spec.weight_decay)?;
    py.import("optax")?.getattr("adamw")?.call((), Some(&kw))
}

/// The optax GradientTransformation for `spec` over parameters called `names` (needed only with groups:
/// optax.multi_transform then gives each group its own AdamW at its learning rate).
pub fn build_optimizer_for<'py>(py: Python<'py>, spec: &OptimizerSpec, names: &[&str]) -> PyResult<Bound<'py, PyAny>> {
    let optax = py.import("optax")?;
    let adamw = if spec.groups.is_empty() {
        adamw(py, spec, spec.lr)?
    } else {
        let transforms = PyDict::new(py);
        transforms.set_item("default", adamw(py, spec, spec.lr)?)?;
        for (i, g) in spec.groups.iter().enumerate() {
            transforms.set_item(format!("group{i}"), adamw(py, spec, g.lr)?)?;
        }
        let labels = PyDict::new(py);
        for n in names {
            let label = spec.group_of(n).map(|i| format!("group{i}")).unwrap_or_else(|| "default".into());
            labels.set_item(*n, label)?;
        }
        optax.call_method1("multi_transform", (transforms, labels))?
    };
    match spec.clip_grad_norm {
        None => Ok(adamw),
        Some(c) => optax.call_method1("chain", (optax.call_method1("clip_by_global_norm", (c,))?, adamw)),
    }
}

/// The optax GradientTransformation for `spec` without parameter groups.
pub fn build_optimizer<'py>(py: Python<'py>, spec: &OptimizerSpec) -> PyResult<Bound<'py, PyAny>> {
    if !spec.groups.is_empty() {
        return Err(pyo3::exceptions::PyValueError::new_err(
            "optimizer groups need the parameter names: use build_optimizer_for",
        ));
    }
    build_optimizer_for(py, spec, &[])
}
