//! DiT with AdaLN-Zero (Peebles & Xie 2023) as AFRO's forward dynamics model h_theta.
//!
//! Block: adaLN = SiLU -> Linear(H, 6H) (zero-initialised) -> shift/scale/gate for attention and MLP;
//! x += gate_msa * Attn(LN(x) * (1 + scale_msa) + shift_msa); x += gate_mlp * MLP(LN(x) * (1 + scale_mlp) + shift_mlp);
//! LN without affine (eps 1e-6), MLP ratio 4 with tanh-GELU, xavier-uniform linears. So a block is the identity
//! at initialisation.

use afro_dsl::{Activation, DType, Dim, Graph, Init, LinearInit, ModelBuilder, Result, SinCosOrder, SpecError, Tensor};
use serde::{Deserialize, Serialize};

/// One DiT block on tokens `x [..., tok, hidden]` conditioned on `c [..., hidden]`.
pub fn block(b: &mut ModelBuilder, name: &str, x: &Tensor, c: &Tensor, heads: usize) -> Result<Tensor> {
    let h = x.last_dim();
    let hidden = h.size.known().ok_or_else(|| SpecError::op(&b.path(), "dit_block", "hidden size must be known"))?;
    b.scoped(name, |b| {
        let act = b.activation(Activation::Silu, c)?;
        let m = b.scoped("adaLN_modulation", |b| {
            b.linear("1", &act, Dim::new("mod", 6 * hidden), LinearInit::Zeros, true)
        })?;
        let chunks = b.split(&m, "mod", 6)?;
        // Each chunk [..., H] becomes [..., 1, H] so it broadcasts over the tokens.
        let mut lead = c.ty.dims[..c.ty.rank() - 1].to_vec();
        lead.push(Dim::new("one", 1));
        lead.push(h.clone());
        let mods = chunks.iter().map(|t| b.reshape(t, lead.clone())).collect::<Result<Vec<_>>>()?;
        let modulate = |b: &mut ModelBuilder, name: &str, x: &Tensor, shift: &Tensor, scale: &Tensor| {
            let n = b.layer_norm(name, x, &h.name, 1e-6, false)?;
            let s1 = b.shift(scale, 1.0)?;
            let m = b.mul(&n, &s1)?;
            b.add(&m, shift)
        };
        let a_in = modulate(b, "norm1", x, &mods[0], &mods[1])?;
        let a = b.self_attention("attn", &a_in, heads, LinearInit::Xavier)?;
        let ga = b.mul(&mods[2], &a)?;
        let x1 = b.add(x, &ga)?;
        let m_in = modulate(b, "norm2", &x1, &mods[3], &mods[4])?;
        let f = b.scoped("mlp", |b| {
            let h1 = b.linear("fc1", &m_in, Dim::new("mlp_hidden", 4 * hidden), LinearInit::Xavier, true)?;
            let g = b.activation(Activation::GeluTanh, &h1)?;
            b.linear("fc2", &g, h.clone(), LinearInit::Xavier, true)
        })?;
        let gf = b.mul(&mods[5], &f)?;
        b.add(&x1, &gf)
    })
}

/// A standalone DiT block graph: `x [B, T, H]`, `c [B, H]`, outputs `y` and `loss` = MSE(y, target)
/// (the case `afro bench lowering` times).
pub fn block_graph(hidden: usize, heads: usize, tokens: usize) -> Result<Graph> {
    let mut b = ModelBuilder::new("dit_block");
    b.example_dim("B", 64);
    let h = Dim::new("hidden", hidden);
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("tok", tokens), h.clone()])?;
    let c = b.input_f32("c", vec![Dim::sym("batch", "B"), h.clone()])?;
    let target = b.input_f32("target", vec![Dim::sym("batch", "B"), Dim::new("tok", tokens), h])?;
    let y = block(&mut b, "block", &x, &c, heads)?;
    let loss = b.mse(&y, &target)?;
    b.output("y", &y)?;
    b.output("loss", &loss)?;
    b.finish()
}

/// How the timestep embedder's two Linears start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimestepInit {
    /// normal(0.02) weights, zero bias (DiT's `initialize_weights`).
    #[default]
    Normal,
    /// xavier-uniform weights, zero bias (AFRO's reference code: its blanket xavier init is not overridden).
    Xavier,
}

impl TimestepInit {
    fn linear(self) -> LinearInit {
        match self {
            TimestepInit::Normal => LinearInit::Normal { std: 0.02 },
            TimestepInit::Xavier => LinearInit::Xavier,
        }
    }
}

/// DiT's timestep embedder: 256 sinusoidal frequencies exp(-ln(1e4) i/128) as [cos, sin], then
/// Linear(256, H) - SiLU - Linear(H, H), initialised by `init`.
pub fn timestep_embedder(
    b: &mut ModelBuilder,
    name: &str,
    t: &Tensor,
    hidden: usize,
    freq: usize,
    init: TimestepInit,
) -> Result<Tensor> {
    b.scoped(name, |b| {
        let t = if t.ty.dtype.is_float() { t.clone() } else { b.cast(t, DType::F32)? };
        let e = b.sinusoidal(&t, Dim::new("freq", freq), SinCosOrder::CosSin, 0)?;
        b.scoped("mlp", |b| {
            let h = b.linear("0", &e, Dim::new("hidden", hidden), init.linear(), true)?;
            let h = b.activation(Activation::Silu, &h)?;
            b.linear("2", &h, Dim::new("hidden", hidden), init.linear(), true)
        })
    })
}

/// The forward model's form (paper ablation: a plain transformer without diffusion).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FdmKind {
    /// DiT with AdaLN-Zero denoising the noisy teacher target (AFRO).
    Dit,
    /// A deterministic pre-LN transformer over [z_cond, alpha] tokens ([`crate::transformer::transformer_fdm`]).
    Transformer,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FdmConfig {
    pub kind: FdmKind,
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    /// DiT: sinusoidal frequencies of the timestep embedding.
    pub freq: usize,
    /// DiT: the output layer starts at zero (DiT's choice), so the first prediction is 0; `false` gives
    /// xavier-uniform with zero bias (AFRO's reference code).
    pub zero_init_output: bool,
    /// DiT: the timestep embedder's init (DiT's normal(0.02) or the reference code's xavier).
    pub timestep_init: TimestepInit,
}

impl Default for FdmConfig {
    fn default() -> Self {
        FdmConfig {
            kind: FdmKind::Dit,
            hidden: 256,
            depth: 4,
            heads: 4,
            freq: 256,
            zero_init_output: true,
            timestep_init: TimestepInit::Normal,
        }
    }
}

/// The forward model: predicts the clean target feature `[..., z]` from its noisy version, the diffusion
/// step `tau [...]`, the conditioning feature `z_cond [..., z]` and the latent action `alpha [..., act]`.
/// One token: Linear(z, H)(noisy) + a learned position embedding; condition
/// c = MLP([t_emb, Linear(z, H)(z_cond), Linear(act, H)(alpha)]) 3H -> H, SiLU, H -> H.
pub fn fdm(
    b: &mut ModelBuilder,
    name: &str,
    noisy: &Tensor,
    tau: &Tensor,
    z_cond: &Tensor,
    alpha: &Tensor,
    cfg: &FdmConfig,
) -> Result<Tensor> {
    let out = noisy.last_dim();
    let h = Dim::new("hidden", cfg.hidden);
    b.scoped(name, |b| {
        let x = b.linear("x_embedder", noisy, h.clone(), LinearInit::Xavier, true)?;
        let pos = b.param("pos_embed", vec![h.clone()], DType::F32, Init::Normal { std: 0.02 })?;
        let x = b.add(&x, &pos)?;
        let t = timestep_embedder(b, "t_embedder", tau, cfg.hidden, cfg.freq, cfg.timestep_init)?;
        let zc = b.linear("z_embedder", z_cond, h.clone(), LinearInit::Xavier, true)?;
        let ac = b.linear("a_embedder", alpha, h.clone(), LinearInit::Xavier, true)?;
        let cat = b.concat(&[&t, &zc, &ac], "hidden")?;
        let c = b.scoped("cond", |b| {
            let c = b.linear("0", &cat, h.clone(), LinearInit::Xavier, true)?;
            let c = b.activation(Activation::Silu, &c)?;
            b.linear("2", &c, h.clone(), LinearInit::Xavier, true)
        })?;
        let mut tok_dims = x.ty.dims[..x.ty.rank() - 1].to_vec();
        tok_dims.push(Dim::new("tok", 1));
        tok_dims.push(h.clone());
        let mut tokens = b.reshape(&x, tok_dims)?;
        b.scoped("blocks", |b| {
            for i in 0..cfg.depth {
                tokens = block(b, &i.to_string(), &tokens, &c, cfg.heads)?;
            }
            Ok(())
        })?;
        let flat = b.reshape(&tokens, x.ty.dims.clone())?;
        let init = if cfg.zero_init_output { LinearInit::Zeros } else { LinearInit::Xavier };
        b.linear("final", &flat, out, init, true)
    })
}
