//! The TOML front end: a model file is a list of named layers over named values, built through the same
//! builder as Rust code, so both front ends give the same graph.
//!
//! ```toml
//! [model]
//! name = "mlp"
//! [dims]            # example sizes of the symbols
//! B = 32
//! [[input]]
//! name = "x"
//! shape = ["batch:B", "feat:3"]
//! [[layer]]
//! name = "net"
//! op = "mlp"
//! input = "x"
//! widths = ["hidden:64", "out:10"]
//! [outputs]
//! pred = "net"
//! ```

use crate::builder::{ModelBuilder, Tensor};
use crate::error::{Result, SpecError};
use crate::graph::{BinaryOp, Graph, Init, Op, ReduceKind, SinCosOrder, UnaryOp};
use crate::layers::{Activation, LinearInit};
use crate::optim::OptimizerSpec;
use crate::types::{DType, Dim};
use serde::de::DeserializeOwned;
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    model: ModelMeta,
    #[serde(default)]
    dims: BTreeMap<String, usize>,
    #[serde(default)]
    input: Vec<InputDecl>,
    #[serde(default)]
    layer: Vec<toml::Table>,
    outputs: toml::Table,
    #[serde(default)]
    optimizer: Option<OptimizerSpec>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelMeta {
    name: String,
    #[serde(default)]
    description: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InputDecl {
    name: String,
    shape: Vec<String>,
    #[serde(default = "f32")]
    dtype: String,
}

fn f32() -> String {
    "f32".into()
}
fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}
fn ln_eps() -> f64 {
    1e-5
}
fn relu() -> Activation {
    Activation::Relu
}
fn period() -> f64 {
    10_000.0
}
fn cos_sin() -> SinCosOrder {
    SinCosOrder::CosSin
}

/// The layers a file can name, each with its own fields (unknown fields are rejected).
#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
#[allow(clippy::enum_variant_names)]
enum Layer {
    Linear {
        input: String,
        out: String,
        #[serde(default)]
        init: LinearInit,
        #[serde(default = "yes")]
        bias: bool,
    },
    Mlp {
        input: String,
        widths: Vec<String>,
        #[serde(default = "relu")]
        activation: Activation,
        #[serde(default)]
        final_activation: bool,
        #[serde(default)]
        init: LinearInit,
    },
    LayerNorm {
        input: String,
        dim: String,
        #[serde(default = "ln_eps")]
        eps: f64,
        #[serde(default = "yes")]
        affine: bool,
    },
    GroupNorm {
        input: String,
        groups: usize,
        #[serde(default = "ln_eps")]
        eps: f64,
    },
    Conv1d {
        input: String,
        out: String,
        kernel: usize,
        #[serde(default = "one")]
        stride: usize,
        #[serde(default)]
        padding: usize,
        out_length: String,
    },
    ConvTranspose1d {
        input: String,
        out: String,
        kernel: usize,
        #[serde(default = "one")]
        stride: usize,
        #[serde(default)]
        padding: usize,
        #[serde(default)]
        output_padding: usize,
        out_length: String,
    },
    SelfAttention {
        input: String,
        heads: usize,
        #[serde(default)]
        init: LinearInit,
    },
    CrossAttention {
        input: String,
        context: String,
        heads: usize,
        #[serde(default)]
        init: LinearInit,
    },
    Attention {
        q: String,
        k: String,
        v: String,
        heads: usize,
        #[serde(default)]
        causal: bool,
    },
    Param {
        shape: Vec<String>,
        init: Init,
        #[serde(default = "f32")]
        dtype: String,
    },
    Scale {
        input: String,
        by: f64,
    },
    Shift {
        input: String,
        by: f64,
    },
    Matmul {
        inputs: [String; 2],
    },
    Einsum {
        inputs: [String; 2],
        out: Vec<String>,
    },
    Reduce {
        input: String,
        kind: String,
        dims: Vec<String>,
        #[serde(default)]
        ddof: u32,
    },
    Softmax {
        input: String,
        dim: String,
    },
    Concat {
        inputs: Vec<String>,
        dim: String,
    },
    Slice {
        input: String,
        dim: String,
        start: usize,
        len: usize,
    },
    Reshape {
        input: String,
        dims: Vec<String>,
    },
    Transpose {
        input: String,
        order: Vec<String>,
    },
    BroadcastTo {
        input: String,
        dims: Vec<String>,
    },
    Gather {
        input: String,
        indices: String,
        dim: String,
    },
    TopK {
        input: String,
        dim: String,
        k: usize,
        #[serde(default = "yes")]
        largest: bool,
        out_dim: String,
    },
    FarthestPointSample {
        input: String,
        dim: String,
        k: usize,
        out_dim: String,
    },
    Sinusoidal {
        input: String,
        dim: String,
        #[serde(default = "period")]
        max_period: f64,
        #[serde(default = "cos_sin")]
        order: SinCosOrder,
        #[serde(default)]
        shift: usize,
    },
    StopGradient {
        input: String,
    },
    Cast {
        input: String,
        dtype: String,
    },
    RandomNormal {
        dims: Vec<String>,
        #[serde(default = "f32")]
        dtype: String,
    },
    RandomInt {
        dims: Vec<String>,
        low: i64,
        high: i64,
    },
    Dropout {
        input: String,
        rate: f64,
    },
    Mse {
        inputs: [String; 2],
    },
}

/// Elementwise layers named by their function: `op = "gelu"`, `op = "add"`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct UnaryLayer {
    input: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BinaryLayer {
    inputs: [String; 2],
}

/// A parsed model file: the graph, and the optimiser if the file names one.
#[derive(Debug, Clone)]
pub struct ModelSpec {
    pub graph: Graph,
    pub optimizer: Option<OptimizerSpec>,
    pub description: Option<String>,
}

/// Reads and checks a model file.
pub fn load_model_file(path: &Path) -> Result<ModelSpec> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| SpecError::Spec(format!("cannot read model file {}: {e}", path.display())))?;
    parse_model(&text).map_err(|e| match e {
        SpecError::Spec(m) => SpecError::Spec(format!("{}: {m}", path.display())),
        SpecError::Op { path: p, op, message } => {
            SpecError::Op { path: p, op, message: format!("{message} [in {}]", path.display()) }
        }
    })
}

fn parse_dims(list: &[String], what: &str) -> Result<Vec<Dim>> {
    list.iter().map(|s| Dim::parse(s).map_err(|e| SpecError::Spec(format!("{what}: {e}")))).collect()
}

fn parse_dim(s: &str, what: &str) -> Result<Dim> {
    Dim::parse(s).map_err(|e| SpecError::Spec(format!("{what}: {e}")))
}

fn parse_dtype(s: &str, what: &str) -> Result<DType> {
    DType::parse(s).ok_or_else(|| SpecError::Spec(format!("{what}: unknown dtype `{s}` (f32, bf16, f16, i32, bool)")))
}

fn from_table<T: DeserializeOwned>(table: toml::Table, what: &str) -> Result<T> {
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| SpecError::Spec(format!("{what}: {}", e.message())))
}

/// Parses a model file's text.
pub fn parse_model(text: &str) -> Result<ModelSpec> {
    let file: ModelFile = toml::from_str(text).map_err(|e| SpecError::Spec(e.to_string().trim_end().to_string()))?;
    let mut b = ModelBuilder::new(&file.model.name);
    for (sym, n) in &file.dims {
        b.example_dim(sym, *n);
    }
    let mut values: HashMap<String, Tensor> = HashMap::new();
    for decl in &file.input {
        let what = format!("input `{}`", decl.name);
        let t = b.input(&decl.name, parse_dtype(&decl.dtype, &what)?, parse_dims(&decl.shape, &what)?)?;
        values.insert(decl.name.clone(), t);
    }
    for mut table in file.layer {
        let name = match table.remove("name") {
            Some(toml::Value::String(s)) => s,
            _ => return Err(SpecError::Spec("every [[layer]] needs a string `name`".into())),
        };
        if values.contains_key(&name) {
            return Err(SpecError::Spec(format!("layer name `{name}` is already used by another value")));
        }
        let t = build_layer(&mut b, &values, &name, table)?;
        values.insert(name, t);
    }
    for (out, v) in &file.outputs {
        let Some(src) = v.as_str() else {
            return Err(SpecError::Spec(format!("output `{out}` must name a value as a string")));
        };
        let t = lookup(&values, src, &format!("output `{out}`"))?;
        b.output(out, &t)?;
    }
    if let Some(o) = &file.optimizer {
        o.validate()?;
    }
    Ok(ModelSpec { graph: b.finish()?, optimizer: file.optimizer, description: file.model.description })
}

fn lookup(values: &HashMap<String, Tensor>, name: &str, what: &str) -> Result<Tensor> {
    values.get(name).cloned().ok_or_else(|| {
        let mut known: Vec<&String> = values.keys().collect();
        known.sort();
        SpecError::Spec(format!("{what} refers to unknown value `{name}` (defined so far: {known:?})"))
    })
}

/// Runs a parameter-free layer inside the scope of its whole (dotted) name, so messages name the layer.
fn in_layer_scope(
    b: &mut ModelBuilder,
    name: &str,
    f: &mut dyn FnMut(&mut ModelBuilder) -> Result<Tensor>,
) -> Result<Tensor> {
    match name.split_once('.') {
        None => b.scoped(name, |b| f(b)),
        Some((head, rest)) => {
            let rest = rest.to_string();
            b.scoped(head, |b| in_layer_scope(b, &rest, f))
        }
    }
}

/// Runs `f` inside the scopes named by the dotted `name`, passing the last part as the layer's own name.
fn in_scopes(
    b: &mut ModelBuilder,
    name: &str,
    f: &mut dyn FnMut(&mut ModelBuilder, &str) -> Result<Tensor>,
) -> Result<Tensor> {
    match name.split_once('.') {
        None => f(b, name),
        Some((head, rest)) => {
            let rest = rest.to_string();
            b.scoped(head, |b| in_scopes(b, &rest, f))
        }
    }
}

fn build_layer(
    b: &mut ModelBuilder,
    values: &HashMap<String, Tensor>,
    name: &str,
    table: toml::Table,
) -> Result<Tensor> {
    let what = format!("layer `{name}`");
    let op_name = table.get("op").and_then(|v| v.as_str()).map(str::to_string);
    let Some(op_name) = op_name else {
        return Err(SpecError::Spec(format!("{what} needs a string `op`")));
    };
    let get = |n: &str| lookup(values, n, &what);

    // Elementwise functions are named directly by `op`.
    if let Ok(u) = toml::Value::String(op_name.clone()).try_into::<UnaryOp>() {
        let mut t = table;
        t.remove("op");
        let l: UnaryLayer = from_table(t, &what)?;
        let x = get(&l.input)?;
        return in_layer_scope(b, name, &mut |b| b.unary(u, &x));
    }
    if let Ok(op) = toml::Value::String(op_name.clone()).try_into::<BinaryOp>() {
        let mut t = table;
        t.remove("op");
        let l: BinaryLayer = from_table(t, &what)?;
        let (x, y) = (get(&l.inputs[0])?, get(&l.inputs[1])?);
        return in_layer_scope(b, name, &mut |b| b.binary(op, &x, &y));
    }

    let layer: Layer = from_table(table, &what)?;
    match layer {
        Layer::Linear { input, out, init, bias } => {
            let (x, out) = (get(&input)?, parse_dim(&out, &what)?);
            in_scopes(b, name, &mut |b, n| b.linear(n, &x, out.clone(), init, bias))
        }
        Layer::Mlp { input, widths, activation, final_activation, init } => {
            let (x, widths) = (get(&input)?, parse_dims(&widths, &what)?);
            in_scopes(b, name, &mut |b, n| b.mlp(n, &x, &widths, activation, final_activation, init))
        }
        Layer::LayerNorm { input, dim, eps, affine } => {
            let x = get(&input)?;
            in_scopes(b, name, &mut |b, n| b.layer_norm(n, &x, &dim, eps, affine))
        }
        Layer::GroupNorm { input, groups, eps } => {
            let x = get(&input)?;
            in_scopes(b, name, &mut |b, n| b.group_norm(n, &x, groups, eps))
        }
        Layer::Conv1d { input, out, kernel, stride, padding, out_length } => {
            let (x, out) = (get(&input)?, parse_dim(&out, &what)?);
            in_scopes(b, name, &mut |b, n| b.conv1d(n, &x, out.clone(), kernel, stride, padding, &out_length))
        }
        Layer::ConvTranspose1d { input, out, kernel, stride, padding, output_padding, out_length } => {
            let (x, out) = (get(&input)?, parse_dim(&out, &what)?);
            in_scopes(b, name, &mut |b, n| {
                b.conv_transpose1d(n, &x, out.clone(), kernel, stride, padding, output_padding, &out_length)
            })
        }
        Layer::SelfAttention { input, heads, init } => {
            let x = get(&input)?;
            in_scopes(b, name, &mut |b, n| b.self_attention(n, &x, heads, init))
        }
        Layer::CrossAttention { input, context, heads, init } => {
            let (x, c) = (get(&input)?, get(&context)?);
            in_scopes(b, name, &mut |b, n| b.cross_attention(n, &x, &c, heads, init))
        }
        Layer::Attention { q, k, v, heads, causal } => {
            let (q, k, v) = (get(&q)?, get(&k)?, get(&v)?);
            in_layer_scope(b, name, &mut |b| b.attention(&q, &k, &v, heads, causal))
        }
        Layer::Param { shape, init, dtype } => {
            let (dims, dtype) = (parse_dims(&shape, &what)?, parse_dtype(&dtype, &what)?);
            in_scopes(b, name, &mut |b, n| b.param(n, dims.clone(), dtype, init.clone()))
        }
        Layer::Scale { input, by } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.scale(&x, by))
        }
        Layer::Shift { input, by } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.shift(&x, by))
        }
        Layer::Matmul { inputs } => {
            let (x, y) = (get(&inputs[0])?, get(&inputs[1])?);
            in_layer_scope(b, name, &mut |b| b.matmul(&x, &y))
        }
        Layer::Einsum { inputs, out } => {
            let (x, y) = (get(&inputs[0])?, get(&inputs[1])?);
            let out: Vec<&str> = out.iter().map(String::as_str).collect();
            in_layer_scope(b, name, &mut |b| b.einsum(&x, &y, &out))
        }
        Layer::Reduce { input, kind, dims, ddof } => {
            let x = get(&input)?;
            let kind = match kind.as_str() {
                "sum" => ReduceKind::Sum,
                "mean" => ReduceKind::Mean,
                "max" => ReduceKind::Max,
                "min" => ReduceKind::Min,
                "var" => ReduceKind::Var { ddof },
                other => {
                    return Err(SpecError::Spec(format!(
                        "{what}: unknown reduction `{other}` (sum, mean, max, min, var)"
                    )))
                }
            };
            let dims: Vec<&str> = dims.iter().map(String::as_str).collect();
            in_layer_scope(b, name, &mut |b| b.reduce(kind, &x, &dims))
        }
        Layer::Softmax { input, dim } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.softmax(&x, &dim))
        }
        Layer::Concat { inputs, dim } => {
            let xs = inputs.iter().map(|n| get(n)).collect::<Result<Vec<_>>>()?;
            let refs: Vec<&Tensor> = xs.iter().collect();
            in_layer_scope(b, name, &mut |b| b.concat(&refs, &dim))
        }
        Layer::Slice { input, dim, start, len } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.slice(&x, &dim, start, len))
        }
        Layer::Reshape { input, dims } => {
            let (x, dims) = (get(&input)?, parse_dims(&dims, &what)?);
            in_layer_scope(b, name, &mut |b| b.reshape(&x, dims.clone()))
        }
        Layer::Transpose { input, order } => {
            let x = get(&input)?;
            let order: Vec<&str> = order.iter().map(String::as_str).collect();
            in_layer_scope(b, name, &mut |b| b.transpose(&x, &order))
        }
        Layer::BroadcastTo { input, dims } => {
            let (x, dims) = (get(&input)?, parse_dims(&dims, &what)?);
            in_layer_scope(b, name, &mut |b| b.broadcast_to(&x, dims.clone()))
        }
        Layer::Gather { input, indices, dim } => {
            let (x, i) = (get(&input)?, get(&indices)?);
            in_layer_scope(b, name, &mut |b| b.gather(&x, &i, &dim))
        }
        Layer::TopK { input, dim, k, largest, out_dim } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.top_k(&x, &dim, k, largest, &out_dim))
        }
        Layer::FarthestPointSample { input, dim, k, out_dim } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.farthest_point_sample(&x, &dim, k, &out_dim))
        }
        Layer::Sinusoidal { input, dim, max_period, order, shift } => {
            let (x, dim) = (get(&input)?, parse_dim(&dim, &what)?);
            let op = Op::Sinusoidal { dim, max_period, order, shift };
            in_layer_scope(b, name, &mut |b| b.apply(op.clone(), &[&x]))
        }
        Layer::StopGradient { input } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.stop_gradient(&x))
        }
        Layer::Cast { input, dtype } => {
            let (x, dtype) = (get(&input)?, parse_dtype(&dtype, &what)?);
            in_layer_scope(b, name, &mut |b| b.cast(&x, dtype))
        }
        Layer::RandomNormal { dims, dtype } => {
            let (dims, dtype) = (parse_dims(&dims, &what)?, parse_dtype(&dtype, &what)?);
            in_layer_scope(b, name, &mut |b| b.random_normal(dims.clone(), dtype))
        }
        Layer::RandomInt { dims, low, high } => {
            let dims = parse_dims(&dims, &what)?;
            in_layer_scope(b, name, &mut |b| b.random_int(dims.clone(), low, high))
        }
        Layer::Dropout { input, rate } => {
            let x = get(&input)?;
            in_layer_scope(b, name, &mut |b| b.dropout(&x, rate))
        }
        Layer::Mse { inputs } => {
            let (x, y) = (get(&inputs[0])?, get(&inputs[1])?);
            in_layer_scope(b, name, &mut |b| b.mse(&x, &y))
        }
    }
}
