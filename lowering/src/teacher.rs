//! An EMA teacher that lives inside the parameter dict of its student (AFRO's `target_encoder.*` next to
//! `encoder.*`): copy the student into it at start, then move it towards the student after every step.

use pyo3::exceptions::PyKeyError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The (teacher name, student name) pairs of a flat parameter dict; every teacher entry needs its student.
fn pairs(params: &Bound<'_, PyDict>, student: &str, teacher: &str) -> PyResult<Vec<(String, String)>> {
    let (sp, tp) = (format!("{student}."), format!("{teacher}."));
    let mut out = vec![];
    for key in params.keys() {
        let name: String = key.extract()?;
        if let Some(rest) = name.strip_prefix(&tp) {
            let from = format!("{sp}{rest}");
            if !params.contains(&from)? {
                return Err(PyKeyError::new_err(format!("teacher parameter `{name}` has no student `{from}`")));
            }
            out.push((name, from));
        }
    }
    if out.is_empty() {
        return Err(PyKeyError::new_err(format!("no parameters under `{teacher}.` to pair with `{student}.`")));
    }
    Ok(out)
}

/// A new dict in which every `teacher.*` entry is a copy of its `student.*` entry.
pub fn copy_into_teacher<'py>(
    params: &Bound<'py, PyDict>,
    student: &str,
    teacher: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let out = params.copy()?;
    let jnp = params.py().import("jax.numpy")?;
    for (t, s) in pairs(params, student, teacher)? {
        out.set_item(t, jnp.call_method1("array", (params.get_item(s)?,))?)?;
    }
    Ok(out)
}

/// `teacher <- m teacher + (1 - m) student` for every pair; other entries pass through.
#[pyclass(frozen, weakref, module = "afro", name = "TeacherEmaFn")]
pub struct TeacherEmaFn {
    student: String,
    teacher: String,
}

#[pymethods]
impl TeacherEmaFn {
    fn __call__<'py>(
        &self,
        py: Python<'py>,
        params: Bound<'py, PyDict>,
        momentum: Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let out = params.copy()?;
        let optax = py.import("optax")?;
        let one_minus = momentum.neg()?.add(1.0)?;
        for (t, s) in pairs(&params, &self.student, &self.teacher)? {
            let new =
                optax.call_method1("incremental_update", (params.get_item(s)?, params.get_item(&t)?, &one_minus))?;
            out.set_item(t, new)?;
        }
        Ok(out)
    }

    #[getter]
    fn __name__(&self) -> String {
        format!("teacher_ema_{}", self.teacher)
    }
}

/// The jitted `update(params, momentum)` for one student/teacher prefix pair, donating `params`.
pub fn teacher_ema(py: Python<'_>, student: &str, teacher: &str) -> PyResult<Py<PyAny>> {
    let f = TeacherEmaFn { student: student.to_string(), teacher: teacher.to_string() };
    let kw = PyDict::new(py);
    kw.set_item("donate_argnums", (0,))?;
    Ok(crate::functions::jit(py, f, Some(&kw))?.unbind())
}
