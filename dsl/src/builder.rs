//! The Rust builder API: typed handles, scopes for hierarchical parameter names, and one method per op.
//! Every method infers the result type at once, so a bad spec fails where it is written.

use crate::error::{Result, SpecError};
use crate::graph::{BinaryOp, Graph, Init, Node, Op, ParamSpec, ReduceKind, SinCosOrder, UnaryOp, ValueId};
use crate::infer::infer;
use crate::types::{DType, Dim, TensorType};

/// A value in the graph under construction, with its inferred type.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub id: ValueId,
    pub ty: TensorType,
}

impl Tensor {
    /// The dimension called `name` (panics if absent: use `ty.dim` to test).
    pub fn dim(&self, name: &str) -> Dim {
        self.ty.dim(name).cloned().unwrap_or_else(|| panic!("no dimension `{name}` in {}", self.ty))
    }

    pub fn last_dim(&self) -> Dim {
        self.ty.dims.last().cloned().expect("scalar has no last dimension")
    }
}

pub struct ModelBuilder {
    graph: Graph,
    scope: Vec<String>,
    /// Inside `reuse`: parameters that exist are shared instead of redefined.
    reuse: bool,
    /// Inside `frozen`: new parameters are not trainable.
    frozen: bool,
}

impl ModelBuilder {
    pub fn new(name: impl Into<String>) -> ModelBuilder {
        ModelBuilder {
            graph: Graph { name: name.into(), ..Graph::default() },
            scope: vec![],
            reuse: false,
            frozen: false,
        }
    }

    /// The current scope as a dotted path (`""` at the root).
    pub fn path(&self) -> String {
        self.scope.join(".")
    }

    fn qualified(&self, local: &str) -> String {
        if self.scope.is_empty() {
            local.to_string()
        } else {
            format!("{}.{}", self.path(), local)
        }
    }

    /// Runs `f` inside the child scope `name`; parameters made there are called `<path>.<name>.<param>`.
    pub fn scoped<T>(&mut self, name: &str, f: impl FnOnce(&mut Self) -> Result<T>) -> Result<T> {
        if name.is_empty() || name.contains('.') {
            return Err(SpecError::Spec(format!("scope name `{name}` must be non-empty and without dots")));
        }
        self.scope.push(name.to_string());
        let out = f(self);
        self.scope.pop();
        out
    }

    fn push(&mut self, op: Op, inputs: Vec<ValueId>, ty: TensorType) -> Tensor {
        let id = ValueId(self.graph.nodes.len());
        let path = if self.scope.is_empty() { "<root>".to_string() } else { self.path() };
        self.graph.nodes.push(Node { op, inputs, ty: ty.clone(), path });
        Tensor { id, ty }
    }

    pub fn input(&mut self, name: &str, dtype: DType, dims: Vec<Dim>) -> Result<Tensor> {
        if self.graph.inputs.iter().any(|(n, _)| n == name) {
            return Err(SpecError::Spec(format!("input `{name}` is declared twice")));
        }
        let ty = TensorType::new(dtype, dims);
        let t = self.push(Op::Input { name: name.to_string() }, vec![], ty);
        self.graph.inputs.push((name.to_string(), t.id));
        Ok(t)
    }

    /// A parameter called `<scope>.<local>`.
    pub fn param(&mut self, local: &str, dims: Vec<Dim>, dtype: DType, init: Init) -> Result<Tensor> {
        let name = self.qualified(local);
        let ty = TensorType::new(dtype, dims);
        if let Some(p) = self.graph.params.iter().find(|p| p.name == name) {
            if !self.reuse {
                return Err(SpecError::Spec(format!(
                    "parameter `{name}` is defined twice (to share it, build the second use inside `reuse`)"
                )));
            }
            if p.ty != ty {
                return Err(SpecError::op(
                    &name,
                    "param",
                    format!("shared parameter is {}, this use needs {ty}", p.ty),
                ));
            }
            return Ok(self.push(Op::Param { name }, vec![], ty));
        }
        if self.reuse {
            return Err(SpecError::Spec(format!("`reuse` of parameter `{name}`, which was never defined")));
        }
        if ty.numel().is_none() {
            return Err(SpecError::op(&name, "param", format!("parameter shapes must be known, got {ty}")));
        }
        let trainable = !self.frozen;
        self.graph.params.push(ParamSpec { name: name.clone(), ty: ty.clone(), init, trainable });
        Ok(self.push(Op::Param { name }, vec![], ty))
    }

    /// Builds `f` sharing the parameters it names with an earlier use of the same scope (weight tying:
    /// the same encoder on two frames, the same denoiser at every sampling step).
    pub fn reuse<T>(&mut self, f: impl FnOnce(&mut Self) -> Result<T>) -> Result<T> {
        let before = std::mem::replace(&mut self.reuse, true);
        let out = f(self);
        self.reuse = before;
        out
    }

    /// Builds `f` with its new parameters frozen (no gradient, no optimiser state).
    pub fn frozen<T>(&mut self, f: impl FnOnce(&mut Self) -> Result<T>) -> Result<T> {
        let before = std::mem::replace(&mut self.frozen, true);
        let out = f(self);
        self.frozen = before;
        out
    }

    /// The size of `x`'s dimension `dim` as a scalar (bound at trace time for symbols).
    pub fn dim_size(&mut self, x: &Tensor, dim: &str, dtype: DType) -> Result<Tensor> {
        self.apply(Op::DimSize { dim: dim.to_string(), dtype }, &[x])
    }

    pub fn scalar(&mut self, value: f64, dtype: DType) -> Tensor {
        self.push(Op::Scalar { value, dtype }, vec![], TensorType::scalar(dtype))
    }

    /// A constant tensor; `values` are row-major and must fill `dims` exactly.
    pub fn constant(&mut self, values: Vec<f64>, dims: Vec<Dim>, dtype: DType) -> Result<Tensor> {
        let ty = TensorType::new(dtype, dims.clone());
        match ty.numel() {
            Some(n) if n == values.len() => {}
            _ => {
                return Err(SpecError::op(
                    &self.path(),
                    "constant",
                    format!("{} values do not fill {ty} (sizes must be known)", values.len()),
                ))
            }
        }
        Ok(self.push(Op::Constant { values, dims, dtype }, vec![], ty))
    }

    /// Adds any op; the result type comes from shape inference.
    pub fn apply(&mut self, op: Op, inputs: &[&Tensor]) -> Result<Tensor> {
        let types: Vec<&TensorType> = inputs.iter().map(|t| &t.ty).collect();
        let path = if self.scope.is_empty() { "<root>".to_string() } else { self.path() };
        let ty = infer(&op, &types, &path)?;
        Ok(self.push(op, inputs.iter().map(|t| t.id).collect(), ty))
    }

    pub fn output(&mut self, name: &str, t: &Tensor) -> Result<()> {
        if self.graph.outputs.iter().any(|(n, _)| n == name) {
            return Err(SpecError::Spec(format!("output `{name}` is declared twice")));
        }
        self.graph.outputs.push((name.to_string(), t.id));
        Ok(())
    }

    /// Records an example size for a symbol (used by `afro compile` and benchmarks).
    pub fn example_dim(&mut self, symbol: &str, size: usize) {
        self.graph.example_dims.insert(symbol.to_string(), size);
    }

    pub fn finish(self) -> Result<Graph> {
        if self.graph.outputs.is_empty() {
            return Err(SpecError::Spec(format!("model `{}` declares no output", self.graph.name)));
        }
        Ok(self.graph)
    }

    // ---- elementwise ----

    pub fn unary(&mut self, op: UnaryOp, x: &Tensor) -> Result<Tensor> {
        self.apply(Op::Unary(op), &[x])
    }

    pub fn binary(&mut self, op: BinaryOp, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.apply(Op::Binary(op), &[a, b])
    }

    pub fn add(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Add, a, b)
    }

    pub fn sub(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Sub, a, b)
    }

    pub fn mul(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Mul, a, b)
    }

    pub fn div(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Div, a, b)
    }

    /// `x * c` for a constant `c` of x's dtype.
    pub fn scale(&mut self, x: &Tensor, c: f64) -> Result<Tensor> {
        let s = self.scalar(c, x.ty.dtype);
        self.mul(x, &s)
    }

    /// `x + c` for a constant `c` of x's dtype.
    pub fn shift(&mut self, x: &Tensor, c: f64) -> Result<Tensor> {
        let s = self.scalar(c, x.ty.dtype);
        self.add(x, &s)
    }

    pub fn relu(&mut self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Relu, x)
    }

    pub fn square(&mut self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Square, x)
    }

    // ---- structure ----

    pub fn matmul(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.apply(Op::MatMul, &[a, b])
    }

    pub fn einsum(&mut self, a: &Tensor, b: &Tensor, out: &[&str]) -> Result<Tensor> {
        self.apply(Op::Einsum { out: out.iter().map(|s| s.to_string()).collect() }, &[a, b])
    }

    pub fn reduce(&mut self, kind: ReduceKind, x: &Tensor, dims: &[&str]) -> Result<Tensor> {
        self.apply(Op::Reduce { kind, dims: dims.iter().map(|s| s.to_string()).collect() }, &[x])
    }

    pub fn mean(&mut self, x: &Tensor, dims: &[&str]) -> Result<Tensor> {
        self.reduce(ReduceKind::Mean, x, dims)
    }

    pub fn sum(&mut self, x: &Tensor, dims: &[&str]) -> Result<Tensor> {
        self.reduce(ReduceKind::Sum, x, dims)
    }

    pub fn max(&mut self, x: &Tensor, dims: &[&str]) -> Result<Tensor> {
        self.reduce(ReduceKind::Max, x, dims)
    }

    /// Mean over every dimension (a scalar).
    pub fn mean_all(&mut self, x: &Tensor) -> Result<Tensor> {
        let names: Vec<String> = x.ty.dims.iter().map(|d| d.name.clone()).collect();
        if names.is_empty() {
            return Ok(x.clone());
        }
        self.apply(Op::Reduce { kind: ReduceKind::Mean, dims: names }, &[x])
    }

    pub fn softmax(&mut self, x: &Tensor, dim: &str) -> Result<Tensor> {
        self.apply(Op::Softmax { dim: dim.to_string() }, &[x])
    }

    pub fn concat(&mut self, xs: &[&Tensor], dim: &str) -> Result<Tensor> {
        self.apply(Op::Concat { dim: dim.to_string() }, xs)
    }

    pub fn slice(&mut self, x: &Tensor, dim: &str, start: usize, len: usize) -> Result<Tensor> {
        self.apply(Op::Slice { dim: dim.to_string(), start, len }, &[x])
    }

    /// Splits `dim` into `parts` equal slices.
    pub fn split(&mut self, x: &Tensor, dim: &str, parts: usize) -> Result<Vec<Tensor>> {
        let n = x.ty.dim(dim).and_then(|d| d.size.known()).unwrap_or(0);
        if parts == 0 || !n.is_multiple_of(parts) {
            return Err(SpecError::op(&self.path(), "split", format!("cannot split `{dim}` of {} into {parts}", x.ty)));
        }
        (0..parts).map(|i| self.slice(x, dim, i * n / parts, n / parts)).collect()
    }

    pub fn reshape(&mut self, x: &Tensor, dims: Vec<Dim>) -> Result<Tensor> {
        self.apply(Op::Reshape { dims }, &[x])
    }

    pub fn transpose(&mut self, x: &Tensor, order: &[&str]) -> Result<Tensor> {
        self.apply(Op::Transpose { order: order.iter().map(|s| s.to_string()).collect() }, &[x])
    }

    pub fn broadcast_to(&mut self, x: &Tensor, dims: Vec<Dim>) -> Result<Tensor> {
        self.apply(Op::BroadcastTo { dims }, &[x])
    }

    pub fn gather(&mut self, data: &Tensor, indices: &Tensor, dim: &str) -> Result<Tensor> {
        self.apply(Op::Gather { dim: dim.to_string() }, &[data, indices])
    }

    pub fn top_k(&mut self, x: &Tensor, dim: &str, k: usize, largest: bool, out_dim: &str) -> Result<Tensor> {
        self.apply(Op::TopK { dim: dim.to_string(), k, largest, out_dim: out_dim.to_string() }, &[x])
    }

    pub fn farthest_point_sample(&mut self, x: &Tensor, dim: &str, k: usize, out_dim: &str) -> Result<Tensor> {
        self.apply(Op::FarthestPointSample { dim: dim.to_string(), k, out_dim: out_dim.to_string() }, &[x])
    }

    pub fn sinusoidal(&mut self, t: &Tensor, dim: Dim, order: SinCosOrder, shift: usize) -> Result<Tensor> {
        self.apply(Op::Sinusoidal { dim, max_period: 10_000.0, order, shift }, &[t])
    }

    pub fn stop_gradient(&mut self, x: &Tensor) -> Result<Tensor> {
        self.apply(Op::StopGradient, &[x])
    }

    pub fn cast(&mut self, x: &Tensor, dtype: DType) -> Result<Tensor> {
        self.apply(Op::Cast { dtype }, &[x])
    }

    pub fn attention(&mut self, q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, causal: bool) -> Result<Tensor> {
        self.apply(Op::Attention { heads, causal }, &[q, k, v])
    }

    pub fn random_normal(&mut self, dims: Vec<Dim>, dtype: DType) -> Result<Tensor> {
        self.apply(Op::RandomNormal { dims, dtype }, &[])
    }

    pub fn random_int(&mut self, dims: Vec<Dim>, low: i64, high: i64) -> Result<Tensor> {
        self.apply(Op::RandomInt { dims, low, high }, &[])
    }

    pub fn dropout(&mut self, x: &Tensor, rate: f64) -> Result<Tensor> {
        self.apply(Op::Dropout { rate }, &[x])
    }
}
