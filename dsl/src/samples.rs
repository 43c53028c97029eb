//! Two small graphs built with the Rust API, used by the tests (TOML/Rust parity) and `afro bench lowering`.
//! The model zoo proper (encoders, DiT, U-Net) belongs to the models crate.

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
    let loss = b.mse(&pred, &target)?;
    b.output("pred", &pred)?;
    b.output("loss", &loss)?;
    b.finish()
}

/// One DiT block with AdaLN-Zero conditioning (Peebles & Xie 2023): tokens `x [B, T, H]`, condition `c [B, H]`;
/// outputs `y` and `loss` = MSE(y, target) (for train-step benchmarks).
/// adaLN: SiLU -> Linear(H, 6H) (zero-initialised) -> shift/scale/gate for attention and MLP;
/// LayerNorm without affine (eps 1e-6); MLP ratio 4 with tanh-GELU.
pub fn dit_block(hidden: usize, heads: usize, tokens: usize) -> Result<Graph> {
    let mut b = ModelBuilder::new("dit_block");
    b.example_dim("B", 64);
    let h = Dim::new("hidden", hidden);
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("tok", tokens), h.clone()])?;
    let c = b.input_f32("c", vec![Dim::sym("batch", "B"), h.clone()])?;
    let target = b.input_f32("target", vec![Dim::sym("batch", "B"), Dim::new("tok", tokens), h.clone()])?;
    let y = b.scoped("block", |b| {
        let act = b.activation(Activation::Silu, &c)?;
        let m = b.scoped("adaLN_modulation", |b| {
            b.linear("1", &act, Dim::new("mod", 6 * hidden), LinearInit::Zeros, true)
        })?;
        let chunks = b.split(&m, "mod", 6)?;
        // Each chunk becomes [B, 1, H] so it broadcasts over the tokens.
        let bcast = |b: &mut ModelBuilder, t| b.reshape(t, vec![Dim::sym("batch", "B"), Dim::new("one", 1), h.clone()]);
        let mods = chunks.iter().map(|t| bcast(b, t)).collect::<Result<Vec<_>>>()?;
        let (shift_msa, scale_msa, gate_msa) = (&mods[0], &mods[1], &mods[2]);
        let (shift_mlp, scale_mlp, gate_mlp) = (&mods[3], &mods[4], &mods[5]);
        let modulate = |b: &mut ModelBuilder, name: &str, x, shift, scale| {
            let n = b.layer_norm(name, x, "hidden", 1e-6, false)?;
            let s1 = b.shift(scale, 1.0)?;
            let m = b.mul(&n, &s1)?;
            b.add(&m, shift)
        };
        let a_in = modulate(b, "norm1", &x, shift_msa, scale_msa)?;
        let a = b.self_attention("attn", &a_in, heads, LinearInit::Xavier)?;
        let ga = b.mul(gate_msa, &a)?;
        let x1 = b.add(&x, &ga)?;
        let m_in = modulate(b, "norm2", &x1, shift_mlp, scale_mlp)?;
        let widths = [Dim::new("mlp_hidden", 4 * hidden), h.clone()];
        let f = b.scoped("mlp", |b| {
            let h1 = b.linear("fc1", &m_in, widths[0].clone(), LinearInit::Xavier, true)?;
            let g = b.activation(Activation::GeluTanh, &h1)?;
            b.linear("fc2", &g, widths[1].clone(), LinearInit::Xavier, true)
        })?;
        let gf = b.mul(gate_mlp, &f)?;
        b.add(&x1, &gf)
    })?;
    let loss = b.mse(&y, &target)?;
    b.output("y", &y)?;
    b.output("loss", &loss)?;
    b.finish()
}
