//! Concrete example arguments for a lowered model, and what `afro compile --emit` prints or writes:
//! the jaxpr, the StableHLO module text, or a serialized jax.export artifact.

use crate::error::{LoweringError, PyResultExt, Result};
use crate::functions::Model;
use afro_dsl::{Graph, Size, TensorType};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Emit {
    Jaxpr,
    StableHlo,
    Export,
}

/// Symbol sizes: `overrides` first, then the model's example dims.
pub fn resolve_dims(g: &Graph, overrides: &BTreeMap<String, usize>) -> Result<BTreeMap<String, usize>> {
    let mut out = g.example_dims.clone();
    out.extend(overrides.iter().map(|(k, v)| (k.clone(), *v)));
    for s in g.symbols() {
        if !out.contains_key(&s) {
            return Err(LoweringError::Other(format!(
                "symbol {s} of model `{}` has no size: give one with --dim {s}=N or a [dims] entry",
                g.name
            )));
        }
    }
    Ok(out)
}

fn concrete(ty: &TensorType, dims: &BTreeMap<String, usize>) -> Vec<usize> {
    ty.dims
        .iter()
        .map(|d| match &d.size {
            Size::Known(n) => *n,
            Size::Sym(s) => dims[s],
        })
        .collect()
}

/// `jax.ShapeDtypeStruct`s for the model's planned inputs and its parameters.
pub fn abstract_args<'py>(
    py: Python<'py>,
    model: &Model,
    dims: &BTreeMap<String, usize>,
) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
    let jax = py.import("jax")?;
    let jnp = py.import("jax.numpy")?;
    let sds = |ty: &TensorType| -> PyResult<Bound<'py, PyAny>> {
        let shape = PyTuple::new(py, concrete(ty, dims))?;
        jax.getattr("ShapeDtypeStruct")?.call1((shape, jnp.getattr(ty.dtype.numpy_name())?))
    };
    let g = model.graph();
    let params = PyDict::new(py);
    for p in &g.params {
        params.set_item(&p.name, sds(&p.ty)?)?;
    }
    let inputs = PyDict::new(py);
    for name in &model.lowered.plan.inputs {
        inputs.set_item(name, sds(g.input_type(name).expect("planned"))?)?;
    }
    Ok((params, inputs))
}

/// Random arrays for the model's planned inputs (normal floats, zero integers), for benchmarks.
pub fn example_inputs<'py>(
    py: Python<'py>,
    model: &Model,
    dims: &BTreeMap<String, usize>,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let random = py.import("jax.random")?;
    let jnp = py.import("jax.numpy")?;
    let g = model.graph();
    let key = random.call_method1("key", (seed,))?;
    let out = PyDict::new(py);
    for (i, name) in model.lowered.plan.inputs.iter().enumerate() {
        let ty = g.input_type(name).expect("planned");
        let shape = PyTuple::new(py, concrete(ty, dims))?;
        let dt = jnp.getattr(ty.dtype.numpy_name())?;
        let x = if ty.dtype.is_float() {
            let k = random.call_method1("fold_in", (&key, i as u64))?;
            random.call_method1("normal", (k, shape, dt))?
        } else {
            jnp.call_method1("zeros", (shape, dt))?
        };
        out.set_item(name, x)?;
    }
    Ok(out)
}

/// What `afro compile --emit` produces.
pub enum Emitted {
    Text(String),
    Bytes { data: Vec<u8>, description: String },
}

pub fn emit(py: Python<'_>, model: &Model, what: Emit, dims: &BTreeMap<String, usize>) -> Result<Emitted> {
    let dims = resolve_dims(model.graph(), dims)?;
    let run = || -> PyResult<Emitted> {
        let jax = py.import("jax")?;
        let (params, inputs) = abstract_args(py, model, &dims)?;
        // Graphs without random ops get no key, so the artifacts carry no unused argument.
        let rng =
            if model.graph().uses_rng() { Some(py.import("jax.random")?.call_method1("key", (0,))?) } else { None };
        let f = model.apply_fn.bind(py);
        match what {
            Emit::Jaxpr => {
                let kw = PyDict::new(py);
                kw.set_item("static_argnums", (3,))?;
                let mk = jax.getattr("make_jaxpr")?.call((f,), Some(&kw))?;
                Ok(Emitted::Text(mk.call1((params, inputs, rng, false))?.str()?.to_string()))
            }
            Emit::StableHlo => {
                let kw = PyDict::new(py);
                kw.set_item("train", false)?;
                let lowered = model.apply_jit.bind(py).call_method("lower", (params, inputs, rng), Some(&kw))?;
                Ok(Emitted::Text(lowered.call_method0("as_text")?.extract()?))
            }
            Emit::Export => {
                let export = py.import("jax.export")?;
                let kw = PyDict::new(py);
                kw.set_item("static_argnums", (3,))?;
                let jitted = jax.getattr("jit")?.call((f,), Some(&kw))?;
                let exp = export.getattr("export")?.call1((jitted,))?.call1((params, inputs, rng, false))?;
                let data: Vec<u8> = exp.call_method0("serialize")?.extract()?;
                let description = format!(
                    "jax.export artifact: platforms {}, {} inputs, {} outputs (load with jax.export.deserialize)",
                    exp.getattr("platforms")?.str()?,
                    exp.getattr("in_avals")?.len()?,
                    exp.getattr("out_avals")?.len()?
                );
                Ok(Emitted::Bytes { data, description })
            }
        }
    };
    run().py_context(py, "emitting")
}
