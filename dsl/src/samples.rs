//! A small graph built with the Rust API, used by the tests (TOML/Rust parity) and `afro bench lowering`.
//! The model zoo proper (encoders, DiT, U-Net) is the afro-models crate.

use crate::builder::ModelBuilder;
use crate::error::Result;
use crate::graph::Graph;
use crate::layers::{Activation, LinearInit};
use crate::types::Dim;

/// The model of `configs/models/mlp.toml`: a 3-layer GELU MLP 3 -> 64 -> 64 -> 10 with an MSE loss.
pub fn mlp() -> Result<Graph> {
    let mut b = ModelBuilder::new("mlp");
    b.example_dim("B", 32);
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("feat", 3)])?;
    let target = b.input_f32("target", vec![Dim::sym("batch", "B"), Dim::new("out", 10)])?;
    let widths = [Dim::new("hidden", 64), Dim::new("hidden", 64), Dim::new("out", 10)];
    let pred = b.mlp("net", &x, &widths, Activation::Gelu, false, LinearInit::Torch)?;
    let loss = b.scoped("loss", |b| b.mse(&pred, &target))?;
    b.output("pred", &pred)?;
    b.output("loss", &loss)?;
    b.finish()
}
