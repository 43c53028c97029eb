//! Layers with parameters, built from the primitive ops. Parameter names follow PyTorch's
//! (`<layer>.weight`, `<layer>.bias`, Sequential indices in MLPs) so checkpoints map onto reference code.

use crate::builder::{ModelBuilder, Tensor};
use crate::error::{Result, SpecError};
use crate::graph::{Init, Op, UnaryOp};
use crate::types::{DType, Dim};
use serde::{Deserialize, Serialize};

/// How a linear layer's weight and bias start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearInit {
    /// PyTorch default: weight and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    #[default]
    Torch,
    /// Xavier-uniform weight, zero bias (DiT).
    Xavier,
    /// Normal(0, std) weight, zero bias.
    Normal { std: f64 },
    /// Truncated normal(0, std) weight, zero bias.
    TruncatedNormal { std: f64 },
    /// Zero weight and bias (AdaLN-Zero modulation, final layers).
    Zeros,
}

/// The activation functions a layer list can name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Relu,
    Gelu,
    GeluTanh,
    Silu,
    Mish,
    Tanh,
    Sigmoid,
}

impl Activation {
    pub fn op(self) -> UnaryOp {
        match self {
            Activation::Relu => UnaryOp::Relu,
            Activation::Gelu => UnaryOp::Gelu,
            Activation::GeluTanh => UnaryOp::GeluTanh,
            Activation::Silu => UnaryOp::Silu,
            Activation::Mish => UnaryOp::Mish,
            Activation::Tanh => UnaryOp::Tanh,
            Activation::Sigmoid => UnaryOp::Sigmoid,
        }
    }
}

fn known(b: &ModelBuilder, d: &Dim, what: &str) -> Result<usize> {
    d.size.known().ok_or_else(|| {
        SpecError::op(&b.path(), what, format!("dimension {d} must have a known size for a parameterised layer"))
    })
}

impl ModelBuilder {
    /// `y = x @ W + b` over x's last dimension; W is `[in, out]`.
    pub fn linear(&mut self, name: &str, x: &Tensor, out: Dim, init: LinearInit, bias: bool) -> Result<Tensor> {
        self.scoped(name, |b| {
            let Some(inp) = x.ty.last().cloned() else {
                return Err(SpecError::op(&b.path(), "linear", format!("needs at least one dimension, got {}", x.ty)));
            };
            let fan_in = known(b, &inp, "linear")?;
            let fan_out = known(b, &out, "linear")?;
            let (w_init, b_init) = match init {
                LinearInit::Torch => (Init::TorchDefault { fan_in }, Init::TorchDefault { fan_in }),
                LinearInit::Xavier => (Init::XavierUniform { fan_in, fan_out }, Init::Zeros),
                LinearInit::Normal { std } => (Init::Normal { std }, Init::Zeros),
                LinearInit::TruncatedNormal { std } => (Init::TruncatedNormal { std }, Init::Zeros),
                LinearInit::Zeros => (Init::Zeros, Init::Zeros),
            };
            let w = b.param("weight", vec![inp, out.clone()], x.ty.dtype, w_init)?;
            let y = b.matmul(x, &w)?;
            if !bias {
                return Ok(y);
            }
            let bv = b.param("bias", vec![out], x.ty.dtype, b_init)?;
            b.add(&y, &bv)
        })
    }

    pub fn activation(&mut self, act: Activation, x: &Tensor) -> Result<Tensor> {
        self.unary(act.op(), x)
    }

    /// Linear layers of the given widths with `act` between them (and after the last when `final_act`).
    /// Layers are named like a PyTorch Sequential: `<name>.0`, `<name>.2`, ...
    pub fn mlp(
        &mut self,
        name: &str,
        x: &Tensor,
        widths: &[Dim],
        act: Activation,
        final_act: bool,
        init: LinearInit,
    ) -> Result<Tensor> {
        if widths.is_empty() {
            return Err(SpecError::op(&self.path(), "mlp", "needs at least one layer width"));
        }
        self.scoped(name, |b| {
            let mut h = x.clone();
            for (i, w) in widths.iter().enumerate() {
                h = b.linear(&(2 * i).to_string(), &h, w.clone(), init, true)?;
                if i + 1 < widths.len() || final_act {
                    h = b.activation(act, &h)?;
                }
            }
            Ok(h)
        })
    }

    /// LayerNorm over `dim`, with a learned scale (ones) and bias (zeros) when `affine`.
    pub fn layer_norm(&mut self, name: &str, x: &Tensor, dim: &str, eps: f64, affine: bool) -> Result<Tensor> {
        self.scoped(name, |b| {
            let op = Op::LayerNorm { dim: dim.to_string(), eps, affine };
            if !affine {
                return b.apply(op, &[x]);
            }
            let Some(d) = x.ty.dim(dim).cloned() else {
                return Err(SpecError::op(&b.path(), "layer_norm", format!("no dimension named `{dim}` in {}", x.ty)));
            };
            let w = b.param("weight", vec![d.clone()], x.ty.dtype, Init::Ones)?;
            let bias = b.param("bias", vec![d], x.ty.dtype, Init::Zeros)?;
            b.apply(op, &[x, &w, &bias])
        })
    }

    /// GroupNorm on `[..., channels, length]` with per-channel scale and bias.
    pub fn group_norm(&mut self, name: &str, x: &Tensor, groups: usize, eps: f64) -> Result<Tensor> {
        self.scoped(name, |b| {
            if x.ty.rank() < 2 {
                return Err(SpecError::op(
                    &b.path(),
                    "group_norm",
                    format!("needs [..., channels, length], got {}", x.ty),
                ));
            }
            let c = x.ty.dims[x.ty.rank() - 2].clone();
            let w = b.param("weight", vec![c.clone()], x.ty.dtype, Init::Ones)?;
            let bias = b.param("bias", vec![c], x.ty.dtype, Init::Zeros)?;
            b.apply(Op::GroupNorm { groups, eps, affine: true }, &[x, &w, &bias])
        })
    }

    /// PyTorch-style Conv1d on `[..., c_in, length]`; the output length dimension is called `out_length`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv1d(
        &mut self,
        name: &str,
        x: &Tensor,
        out_channels: Dim,
        kernel: usize,
        stride: usize,
        padding: usize,
        out_length: &str,
    ) -> Result<Tensor> {
        self.scoped(name, |b| {
            let c_in = channels(b, x, "conv1d")?;
            let fan_in = known(b, &c_in, "conv1d")? * kernel;
            let (w, bias) =
                conv_params(b, x, vec![out_channels.clone(), c_in, Dim::new("k", kernel)], out_channels, fan_in)?;
            let op = Op::Conv1d { stride, padding, dilation: 1, out_length: out_length.to_string() };
            b.apply(op, &[x, &w, &bias])
        })
    }

    /// PyTorch-style ConvTranspose1d; weight `[c_in, c_out, k]`, whose PyTorch fan-in is `c_out * k`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_transpose1d(
        &mut self,
        name: &str,
        x: &Tensor,
        out_channels: Dim,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
        out_length: &str,
    ) -> Result<Tensor> {
        self.scoped(name, |b| {
            let c_in = channels(b, x, "conv_transpose1d")?;
            let fan_in = known(b, &out_channels, "conv_transpose1d")? * kernel;
            let (w, bias) =
                conv_params(b, x, vec![c_in, out_channels.clone(), Dim::new("k", kernel)], out_channels, fan_in)?;
            let op = Op::ConvTranspose1d {
                stride,
                padding,
                output_padding,
                dilation: 1,
                out_length: out_length.to_string(),
            };
            b.apply(op, &[x, &w, &bias])
        })
    }

    /// Multi-head self-attention on `[..., seq, features]` with a fused qkv projection and an output
    /// projection (timm / DiT layout: `<name>.qkv`, `<name>.proj`).
    pub fn self_attention(&mut self, name: &str, x: &Tensor, heads: usize, init: LinearInit) -> Result<Tensor> {
        self.scoped(name, |b| {
            let Some(feat) = x.ty.last().cloned() else {
                return Err(SpecError::op(&b.path(), "self_attention", "needs [..., seq, features]"));
            };
            let e = known(b, &feat, "self_attention")?;
            let qkv = b.linear("qkv", x, Dim::new("qkv", 3 * e), init, true)?;
            let parts = b.split(&qkv, "qkv", 3)?;
            let att = b.attention(&parts[0], &parts[1], &parts[2], heads, false)?;
            b.linear("proj", &att, feat, init, true)
        })
    }

    /// Multi-head cross-attention: queries from `x`, keys and values from `context`.
    pub fn cross_attention(
        &mut self,
        name: &str,
        x: &Tensor,
        context: &Tensor,
        heads: usize,
        init: LinearInit,
    ) -> Result<Tensor> {
        self.scoped(name, |b| {
            let Some(feat) = x.ty.last().cloned() else {
                return Err(SpecError::op(&b.path(), "cross_attention", "needs [..., seq, features]"));
            };
            let e = known(b, &feat, "cross_attention")?;
            let q = b.linear("q", x, Dim::new("qk", e), init, true)?;
            let k = b.linear("k", context, Dim::new("qk", e), init, true)?;
            let v = b.linear("v", context, Dim::new("v", e), init, true)?;
            let att = b.attention(&q, &k, &v, heads, false)?;
            b.linear("proj", &att, feat, init, true)
        })
    }

    /// Mean squared error over every element (a scalar).
    pub fn mse(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let d = self.sub(a, b)?;
        let sq = self.square(&d)?;
        self.mean_all(&sq)
    }

    /// A float input of the given dims (shorthand).
    pub fn input_f32(&mut self, name: &str, dims: Vec<Dim>) -> Result<Tensor> {
        self.input(name, DType::F32, dims)
    }
}

/// A conv weight of the given layout and its bias, both with PyTorch's default initialiser for `fan_in`.
fn conv_params(
    b: &mut ModelBuilder,
    x: &Tensor,
    weight_dims: Vec<Dim>,
    out_channels: Dim,
    fan_in: usize,
) -> Result<(Tensor, Tensor)> {
    let w = b.param("weight", weight_dims, x.ty.dtype, Init::TorchDefault { fan_in })?;
    let bias = b.param("bias", vec![out_channels], x.ty.dtype, Init::TorchDefault { fan_in })?;
    Ok((w, bias))
}

fn channels(b: &ModelBuilder, x: &Tensor, what: &str) -> Result<Dim> {
    if x.ty.rank() < 2 {
        return Err(SpecError::op(&b.path(), what, format!("needs [..., channels, length], got {}", x.ty)));
    }
    Ok(x.ty.dims[x.ty.rank() - 2].clone())
}
