//! A model written with the Rust builder API, checked, lowered to JAX and run.
//!   cargo run --example custom_model
//! It builds a tiny point-cloud encoder (per-point MLP, max-pool over points, LayerNorm), prints its
//! summary, then jit-compiles `apply` and runs it on random points.

use afro_dsl::{Activation, Dim, LinearInit, ModelBuilder};
use afro_lowering::emit::example_inputs;
use afro_lowering::{LowerOptions, Model};
use pyo3::prelude::*;
use std::collections::BTreeMap;

fn main() -> anyhow::Result<()> {
    let mut b = ModelBuilder::new("tiny_pointnet");
    b.example_dim("B", 8);
    let pts = b.input_f32("points", vec![Dim::sym("batch", "B"), Dim::new("points", 512), Dim::new("xyz", 3)])?;
    let widths = [Dim::new("feat", 64), Dim::new("feat", 128)];
    let h = b.mlp("mlp", &pts, &widths, Activation::Relu, true, LinearInit::Torch)?;
    let pooled = b.max(&h, &["points"])?;
    let z = b.linear("proj", &pooled, Dim::new("z", 64), LinearInit::Torch, true)?;
    let z = b.layer_norm("norm", &z, "z", 1e-5, true)?;
    b.output("z", &z)?;
    let graph = b.finish()?;
    print!("{}", afro_dsl::summary(&graph));

    afro_lowering::pyenv::start_python()?;
    pyo3::Python::attach(|py| -> anyhow::Result<()> {
        let model = Model::lower(py, graph, None, LowerOptions::default())?;
        let params = model.init(py, 0)?;
        let inputs = example_inputs(py, &model, &BTreeMap::from([("B".to_string(), 8)]), 1)?;
        let out = model.apply(py, params.as_any(), inputs.as_any(), None, false)?;
        let z = out.get_item("z")?.expect("output z");
        println!("\nz: shape {} dtype {}", z.getattr("shape")?, z.getattr("dtype")?);
        Ok(())
    })
}
