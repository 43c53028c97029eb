//! The graph IR: a list of typed nodes in topological order, with named inputs, parameters and outputs.
//!
//! Every op here has one lowering rule (lowering/src/lower.rs) and one shape rule (infer.rs).

use crate::types::{DType, Dim, TensorType};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Index of a node's result in `Graph::nodes`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct ValueId(pub usize);

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnaryOp {
    Neg,
    Exp,
    Log,
    Sqrt,
    Rsqrt,
    Abs,
    Square,
    Tanh,
    Sigmoid,
    Sin,
    Cos,
    Relu,
    /// Exact (erf) GELU.
    Gelu,
    /// tanh-approximated GELU.
    GeluTanh,
    Silu,
    Mish,
    Softplus,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
    Maximum,
    Minimum,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReduceKind {
    Sum,
    Mean,
    Max,
    Min,
    /// Variance with `ddof` degrees of freedom removed (0: biased, 1: unbiased).
    Var {
        ddof: u32,
    },
}

/// Order of the two halves of a sinusoidal embedding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SinCosOrder {
    /// [cos, sin], as in DiT.
    CosSin,
    /// [sin, cos], as in the DP3 U-Net.
    SinCos,
}

/// Parameter initialisers. Fans are fixed when the layer is built, so the lowering needs no layout knowledge.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Init {
    Zeros,
    Ones,
    Constant {
        value: f64,
    },
    Normal {
        std: f64,
    },
    /// Normal(0, std) truncated to +-2 std.
    TruncatedNormal {
        std: f64,
    },
    Uniform {
        low: f64,
        high: f64,
    },
    /// Glorot uniform: U(-a, a) with a = sqrt(6 / (fan_in + fan_out)).
    XavierUniform {
        fan_in: usize,
        fan_out: usize,
    },
    /// PyTorch's Linear/Conv default (kaiming_uniform with a = sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    TorchDefault {
        fan_in: usize,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Op {
    Input {
        name: String,
    },
    Param {
        name: String,
    },
    /// A scalar constant of the given dtype (shape []).
    Scalar {
        value: f64,
        dtype: DType,
    },
    /// A constant tensor (row-major `values`), e.g. a noise-schedule table or a mask.
    Constant {
        values: Vec<f64>,
        dims: Vec<Dim>,
        dtype: DType,
    },
    Unary(UnaryOp),
    Binary(BinaryOp),
    /// `a[..., k] @ b[k, n] -> [..., n]`.
    MatMul,
    /// Contract two tensors over the dimension names they share that are not in `out`.
    Einsum {
        out: Vec<String>,
    },
    Reduce {
        kind: ReduceKind,
        dims: Vec<String>,
    },
    Softmax {
        dim: String,
    },
    /// Normalise over `dim`; inputs `[x]` or `[x, scale, bias]` when `affine`.
    LayerNorm {
        dim: String,
        eps: f64,
        affine: bool,
    },
    /// PyTorch GroupNorm on `[..., channels, length]`; inputs `[x]` or `[x, scale, bias]`.
    GroupNorm {
        groups: usize,
        eps: f64,
        affine: bool,
    },
    /// PyTorch Conv1d on `[..., c_in, length]` with weight `[c_out, c_in, k]` (inputs `[x, w]` or `[x, w, b]`).
    Conv1d {
        stride: usize,
        padding: usize,
        dilation: usize,
        out_length: String,
    },
    /// PyTorch ConvTranspose1d with weight `[c_in, c_out, k]`.
    ConvTranspose1d {
        stride: usize,
        padding: usize,
        output_padding: usize,
        dilation: usize,
        out_length: String,
    },
    /// Scaled dot-product attention over `heads` heads: q `[..., tq, e]`, k `[..., tk, e]`, v `[..., tk, ev]`.
    Attention {
        heads: usize,
        causal: bool,
    },
    Concat {
        dim: String,
    },
    Slice {
        dim: String,
        start: usize,
        len: usize,
    },
    Reshape {
        dims: Vec<Dim>,
    },
    Transpose {
        order: Vec<String>,
    },
    BroadcastTo {
        dims: Vec<Dim>,
    },
    /// data `P + [dim] + S`, indices `P + I` (i32) -> `P + I + S`.
    Gather {
        dim: String,
    },
    /// Indices (i32) of the `k` largest (or smallest) entries along `dim`; `dim` becomes `out_dim` of size k.
    TopK {
        dim: String,
        k: usize,
        largest: bool,
        out_dim: String,
    },
    /// Farthest point sampling from point 0 of `x [..., dim, coord]`: i32 indices `[..., out_dim]` of size k.
    FarthestPointSample {
        dim: String,
        k: usize,
        out_dim: String,
    },
    /// Sinusoidal embedding of `t [...]` -> `[..., dim]`, frequencies exp(-ln(max_period) i / (half - shift)).
    Sinusoidal {
        dim: Dim,
        max_period: f64,
        order: SinCosOrder,
        shift: usize,
    },
    StopGradient,
    Cast {
        dtype: DType,
    },
    /// Standard normal noise of the given shape, drawn from the call's rng.
    RandomNormal {
        dims: Vec<Dim>,
        dtype: DType,
    },
    /// Uniform integers in [low, high).
    RandomInt {
        dims: Vec<Dim>,
        low: i64,
        high: i64,
    },
    /// The bound size of dimension `dim` of the input, as a scalar of `dtype` (e.g. a batch size for a mean).
    DimSize {
        dim: String,
        dtype: DType,
    },
    /// Inverted dropout, active only when the function is called with train = true.
    Dropout {
        rate: f64,
    },
}

impl Op {
    /// A short name for messages and summaries.
    pub fn kind(&self) -> String {
        match self {
            Op::Unary(u) => format!("{u:?}").to_lowercase(),
            Op::Binary(b) => format!("{b:?}").to_lowercase(),
            other => {
                let dbg = format!("{other:?}");
                let head = dbg.split([' ', '{', '(']).next().unwrap_or("op");
                let mut out = String::new();
                for (i, c) in head.chars().enumerate() {
                    if c.is_uppercase() && i > 0 {
                        out.push('_');
                    }
                    out.push(c.to_ascii_lowercase());
                }
                out
            }
        }
    }

    /// Whether the op consumes the call's random key.
    pub fn uses_rng(&self) -> bool {
        matches!(self, Op::RandomNormal { .. } | Op::RandomInt { .. } | Op::Dropout { .. })
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Node {
    pub op: Op,
    pub inputs: Vec<ValueId>,
    pub ty: TensorType,
    /// Hierarchical path of the layer that made the node (for messages).
    pub path: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamSpec {
    /// Hierarchical name, e.g. `encoder.fc1.weight`.
    pub name: String,
    pub ty: TensorType,
    pub init: Init,
    /// Frozen parameters (an EMA teacher, a frozen encoder) get no gradient and no optimiser state.
    #[serde(default = "trainable_default")]
    pub trainable: bool,
}

fn trainable_default() -> bool {
    true
}

impl ParamSpec {
    pub fn count(&self) -> Option<usize> {
        self.ty.numel()
    }
}

/// A whole model (or loss): the unit the lowering compiles.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Graph {
    pub name: String,
    pub nodes: Vec<Node>,
    pub inputs: Vec<(String, ValueId)>,
    pub params: Vec<ParamSpec>,
    pub outputs: Vec<(String, ValueId)>,
    /// Example sizes of the symbols, used where concrete shapes are needed (compile, bench).
    pub example_dims: BTreeMap<String, usize>,
}

impl Graph {
    pub fn node(&self, id: ValueId) -> &Node {
        &self.nodes[id.0]
    }

    pub fn input_type(&self, name: &str) -> Option<&TensorType> {
        self.inputs.iter().find(|(n, _)| n == name).map(|(_, id)| &self.node(*id).ty)
    }

    pub fn output(&self, name: &str) -> Option<ValueId> {
        self.outputs.iter().find(|(n, _)| n == name).map(|(_, id)| *id)
    }

    pub fn param(&self, name: &str) -> Option<&ParamSpec> {
        self.params.iter().find(|p| p.name == name)
    }

    /// Total parameter count, when every parameter shape is known.
    /// Names of the parameters that receive gradients.
    pub fn trainable_params(&self) -> Vec<&str> {
        self.params.iter().filter(|p| p.trainable).map(|p| p.name.as_str()).collect()
    }

    pub fn param_count(&self) -> Option<usize> {
        self.params.iter().map(ParamSpec::count).sum()
    }

    /// Symbols used by the inputs, in first-use order.
    pub fn symbols(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for (_, id) in &self.inputs {
            for d in &self.node(*id).ty.dims {
                if let crate::types::Size::Sym(s) = &d.size {
                    if !out.contains(s) {
                        out.push(s.clone());
                    }
                }
            }
        }
        out
    }

    pub fn uses_rng(&self) -> bool {
        self.nodes.iter().any(|n| n.op.uses_rng())
    }
}
