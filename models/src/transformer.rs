//! A pre-LN transformer (timm / ViT layout: norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2) with an
//! optional causal mask: the deterministic FDM of AFRO's ablation and DynaMo's causal inverse and forward models.

use afro_dsl::{Activation, Dim, LinearInit, ModelBuilder, Result, SpecError, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransformerConfig {
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        TransformerConfig { hidden: 256, depth: 4, heads: 4, mlp_ratio: 4 }
    }
}

/// x + Attn(LN(x)); x + MLP(LN(x)) on tokens `[..., tok, hidden]`; with `causal`, token i sees tokens <= i.
pub fn block(
    b: &mut ModelBuilder,
    name: &str,
    x: &Tensor,
    heads: usize,
    mlp_ratio: usize,
    causal: bool,
) -> Result<Tensor> {
    let h = x.last_dim();
    let hidden = h.size.known().ok_or_else(|| SpecError::op(&b.path(), "transformer", "hidden size must be known"))?;
    b.scoped(name, |b| {
        let n = b.layer_norm("norm1", x, &h.name, 1e-6, true)?;
        let a = b.scoped("attn", |b| {
            let qkv = b.linear("qkv", &n, Dim::new("qkv", 3 * hidden), LinearInit::Xavier, true)?;
            let p = b.split(&qkv, "qkv", 3)?;
            let att = b.attention(&p[0], &p[1], &p[2], heads, causal)?;
            b.linear("proj", &att, h.clone(), LinearInit::Xavier, true)
        })?;
        let x1 = b.add(x, &a)?;
        let n = b.layer_norm("norm2", &x1, &h.name, 1e-6, true)?;
        let f = b.scoped("mlp", |b| {
            let h1 = b.linear("fc1", &n, Dim::new("mlp_hidden", mlp_ratio * hidden), LinearInit::Xavier, true)?;
            let g = b.activation(Activation::Gelu, &h1)?;
            b.linear("fc2", &g, h.clone(), LinearInit::Xavier, true)
        })?;
        b.add(&x1, &f)
    })
}

/// `cfg.depth` blocks (`<name>.blocks.<i>`) and a final LayerNorm (`<name>.norm`).
pub fn transformer(
    b: &mut ModelBuilder,
    name: &str,
    x: &Tensor,
    cfg: &TransformerConfig,
    causal: bool,
) -> Result<Tensor> {
    if cfg.heads == 0 || !cfg.hidden.is_multiple_of(cfg.heads) {
        return Err(SpecError::op(
            &b.path(),
            "transformer",
            format!("{} heads do not divide {} features", cfg.heads, cfg.hidden),
        ));
    }
    b.scoped(name, |b| {
        let mut t = x.clone();
        b.scoped("blocks", |b| {
            for i in 0..cfg.depth {
                t = block(b, &i.to_string(), &t, cfg.heads, cfg.mlp_ratio, causal)?;
            }
            Ok(())
        })?;
        let h = t.last_dim();
        b.layer_norm("norm", &t, &h.name, 1e-6, true)
    })
}

/// The deterministic forward model of AFRO's ablation ("FDM as a plain transformer, no diffusion"):
/// tokens [Linear(z, H)(z_cond), Linear(act, H)(alpha)] plus learned position embeddings, a transformer, and
/// Linear(H, z) on the first token predicts the target feature `[..., z]` directly.
pub fn transformer_fdm(
    b: &mut ModelBuilder,
    name: &str,
    z_cond: &Tensor,
    alpha: &Tensor,
    cfg: &TransformerConfig,
) -> Result<Tensor> {
    let out = z_cond.last_dim();
    let h = Dim::new("hidden", cfg.hidden);
    b.scoped(name, |b| {
        let zc = b.linear("z_embedder", z_cond, h.clone(), LinearInit::Xavier, true)?;
        let ac = b.linear("a_embedder", alpha, h.clone(), LinearInit::Xavier, true)?;
        let lead = zc.ty.dims[..zc.ty.rank() - 1].to_vec();
        let one = |b: &mut ModelBuilder, x: &Tensor| {
            let mut d = lead.clone();
            d.extend([Dim::new("tok", 1), h.clone()]);
            b.reshape(x, d)
        };
        let (zc, ac) = (one(b, &zc)?, one(b, &ac)?);
        let tokens = b.concat(&[&zc, &ac], "tok")?;
        let pos = b.param(
            "pos_embed",
            vec![Dim::new("tok", 2), h.clone()],
            afro_dsl::DType::F32,
            afro_dsl::Init::Normal { std: 0.02 },
        )?;
        let tokens = b.add(&tokens, &pos)?;
        let t = transformer(b, "encoder", &tokens, cfg, false)?;
        let first = b.slice(&t, "tok", 0, 1)?;
        let mut d = lead.clone();
        d.push(h.clone());
        let first = b.reshape(&first, d)?;
        b.linear("final", &first, out, LinearInit::Xavier, true)
    })
}
