//! IR -> JAX at trace time. `evaluate` walks the graph once per trace, calling jax.numpy / lax on the tracers
//! it is given; after that the jit cache holds and no Rust runs per call.

use afro_dsl::{BinaryOp, DType, Dim, Graph, Init, Op, ReduceKind, SinCosOrder, Size, TensorType, UnaryOp, ValueId};
use pyo3::exceptions::{PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyCFunction, PyDict, PyList, PySlice, PyTuple};
use std::collections::HashMap;

/// Handles to the Python modules the lowering calls, imported once.
pub struct Jax {
    pub jax: Py<PyModule>,
    pub jnp: Py<PyModule>,
    pub lax: Py<PyModule>,
    pub nn: Py<PyModule>,
    pub random: Py<PyModule>,
    pub optax: Py<PyModule>,
}

impl Jax {
    pub fn import(py: Python<'_>) -> PyResult<Jax> {
        Ok(Jax {
            jax: py.import("jax")?.unbind(),
            jnp: py.import("jax.numpy")?.unbind(),
            lax: py.import("jax.lax")?.unbind(),
            nn: py.import("jax.nn")?.unbind(),
            random: py.import("jax.random")?.unbind(),
            optax: py.import("optax")?.unbind(),
        })
    }
}

/// Options fixed when a graph is lowered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LowerOptions {
    /// dtype of floating-point compute; parameters stay in their declared dtype (f32) and are cast at entry.
    pub compute: DType,
}

impl Default for LowerOptions {
    fn default() -> Self {
        LowerOptions { compute: DType::F32 }
    }
}

/// The nodes needed for a set of outputs, and the inputs those nodes read.
#[derive(Clone, Debug)]
pub struct Plan {
    pub outputs: Vec<(String, ValueId)>,
    pub needed: Vec<bool>,
    pub inputs: Vec<String>,
}

impl Plan {
    /// Plans the given outputs (all when `None`); unknown names are an error.
    pub fn new(g: &Graph, outputs: Option<&[&str]>) -> Result<Plan, String> {
        let outs: Vec<(String, ValueId)> = match outputs {
            None => g.outputs.clone(),
            Some(names) => names
                .iter()
                .map(|n| {
                    g.output(n).map(|id| (n.to_string(), id)).ok_or_else(|| {
                        let known: Vec<&str> = g.outputs.iter().map(|(k, _)| k.as_str()).collect();
                        format!("model `{}` has no output `{n}` (outputs: {known:?})", g.name)
                    })
                })
                .collect::<Result<_, _>>()?,
        };
        let mut needed = vec![false; g.nodes.len()];
        let mut stack: Vec<ValueId> = outs.iter().map(|(_, id)| *id).collect();
        while let Some(id) = stack.pop() {
            if !needed[id.0] {
                needed[id.0] = true;
                stack.extend(g.node(id).inputs.iter().copied());
            }
        }
        let inputs = g.inputs.iter().filter(|(_, id)| needed[id.0]).map(|(n, _)| n.clone()).collect();
        Ok(Plan { outputs: outs, needed, inputs })
    }
}

fn value_err(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

fn shape_of(x: &Bound<'_, PyAny>) -> PyResult<Vec<usize>> {
    x.getattr("shape")?.extract()
}

fn dtype_name(x: &Bound<'_, PyAny>) -> PyResult<String> {
    x.getattr("dtype")?.str().map(|s| s.to_string())
}

/// Symbol values bound from the actual input shapes.
#[derive(Default)]
struct Bindings(HashMap<String, usize>);

impl Bindings {
    fn bind(&mut self, what: &str, ty: &TensorType, actual: &[usize]) -> PyResult<()> {
        let mismatch = || value_err(format!("{what}: expected {ty}, got shape {actual:?}"));
        if actual.len() != ty.rank() {
            return Err(mismatch());
        }
        for (d, &n) in ty.dims.iter().zip(actual) {
            match &d.size {
                Size::Known(k) if *k != n => return Err(mismatch()),
                Size::Known(_) => {}
                Size::Sym(s) => match self.0.get(s) {
                    Some(&bound) if bound != n => {
                        return Err(value_err(format!(
                            "{what}: symbol {s} is {bound} from an earlier input but {n} here (expected {ty}, got {actual:?})"
                        )))
                    }
                    _ => {
                        self.0.insert(s.clone(), n);
                    }
                },
            }
        }
        Ok(())
    }

    fn size(&self, d: &Dim) -> PyResult<usize> {
        match &d.size {
            Size::Known(n) => Ok(*n),
            Size::Sym(s) => self.0.get(s).copied().ok_or_else(|| {
                value_err(format!("symbol {s} (dimension `{}`) is not bound by any input of this call", d.name))
            }),
        }
    }

    fn shape(&self, dims: &[Dim]) -> PyResult<Vec<usize>> {
        dims.iter().map(|d| self.size(d)).collect()
    }
}

/// One call of a lowered graph.
pub struct Call<'a, 'py> {
    pub py: Python<'py>,
    pub jx: &'a Jax,
    pub graph: &'a Graph,
    pub plan: &'a Plan,
    pub opts: LowerOptions,
    pub params: &'a Bound<'py, PyDict>,
    /// Parameters held out of differentiation (looked up after `params`).
    pub frozen: Option<&'a Bound<'py, PyDict>>,
    pub inputs: &'a Bound<'py, PyDict>,
    pub rng: Option<Bound<'py, PyAny>>,
    pub train: bool,
}

impl<'py> Call<'_, 'py> {
    /// The dtype a declared dtype computes in: f32 follows the compute option; explicit others stay.
    fn dt(&self, d: DType) -> DType {
        if d == DType::F32 {
            self.opts.compute
        } else {
            d
        }
    }

    fn jnp_dtype(&self, d: DType) -> PyResult<Bound<'py, PyAny>> {
        self.jx.jnp.bind(self.py).getattr(self.dt(d).numpy_name())
    }

    fn jnp(&self, name: &str) -> PyResult<Bound<'py, PyAny>> {
        self.jx.jnp.bind(self.py).getattr(name)
    }

    fn lax(&self, name: &str) -> PyResult<Bound<'py, PyAny>> {
        self.jx.lax.bind(self.py).getattr(name)
    }

    fn cast(&self, x: &Bound<'py, PyAny>, d: DType) -> PyResult<Bound<'py, PyAny>> {
        x.call_method1("astype", (self.jnp_dtype(d)?,))
    }

    fn key(&self, node: usize) -> PyResult<Bound<'py, PyAny>> {
        let Some(rng) = &self.rng else {
            return Err(value_err(format!(
                "model `{}` draws random numbers: pass an rng key (jax.random.key)",
                self.graph.name
            )));
        };
        // The key is the op's rank among the graph's random ops, not its node index, so two graphs that draw the
        // same numbers in the same order (AFRO's pair and window objectives) draw the same values.
        let ordinal = self.graph.nodes[..node].iter().filter(|n| n.op.uses_rng()).count();
        self.jx.random.bind(self.py).call_method1("fold_in", (rng, ordinal as u64))
    }

    /// Evaluates the planned outputs; returns a dict name -> array.
    pub fn evaluate(&self) -> PyResult<Bound<'py, PyDict>> {
        let g = self.graph;
        let mut b = Bindings::default();
        for name in &self.plan.inputs {
            let ty = g.input_type(name).expect("planned input exists");
            let Some(x) = self.inputs.get_item(name)? else {
                return Err(PyKeyError::new_err(format!("model `{}` needs input `{name}` ({ty})", g.name)));
            };
            b.bind(&format!("input `{name}`"), ty, &shape_of(&x)?)?;
        }
        // Inputs given but not needed still bind symbols (a symbol may be fixed only by them).
        for (name, id) in &g.inputs {
            if !self.plan.inputs.contains(name) {
                if let Some(x) = self.inputs.get_item(name)? {
                    b.bind(&format!("input `{name}`"), &g.node(*id).ty, &shape_of(&x)?)?;
                }
            }
        }
        let mut vals: Vec<Option<Bound<'py, PyAny>>> = vec![None; g.nodes.len()];
        for (i, node) in g.nodes.iter().enumerate() {
            if !self.plan.needed[i] {
                continue;
            }
            let args: Vec<&Bound<'py, PyAny>> =
                node.inputs.iter().map(|v| vals[v.0].as_ref().expect("topological order")).collect();
            let out = self.lower_node(i, &node.op, &args, &node.ty, &b).map_err(|e| {
                let msg = e.value(self.py).str().map(|s| s.to_string()).unwrap_or_default();
                let ty = e.get_type(self.py);
                PyErr::from_type(ty, format!("in `{}` ({}): {msg}", node.path, node.op.kind()))
            })?;
            vals[i] = Some(out);
        }
        let out = PyDict::new(self.py);
        for (name, id) in &self.plan.outputs {
            out.set_item(name, vals[id.0].as_ref().expect("planned"))?;
        }
        Ok(out)
    }

    fn lower_node(
        &self,
        index: usize,
        op: &Op,
        a: &[&Bound<'py, PyAny>],
        ty: &TensorType,
        b: &Bindings,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = self.py;
        let axis = |t: &TensorType, name: &str| t.axis(name).expect("checked by inference");
        let in_ty = |k: usize| &self.graph.node(self.graph.node(ValueId(index)).inputs[k]).ty;
        Ok(match op {
            Op::Input { name } => {
                let x = self.inputs.get_item(name)?.expect("checked in evaluate");
                let want = self.dt(ty.dtype);
                let x = self.jnp("asarray")?.call1((x,))?;
                let have = dtype_name(&x)?;
                if have == want.numpy_name() {
                    x
                } else if ty.dtype.is_float() && matches!(have.as_str(), "float32" | "bfloat16" | "float16") {
                    self.cast(&x, ty.dtype)?
                } else {
                    return Err(value_err(format!("input `{name}`: expected dtype {want}, got {have}")));
                }
            }
            Op::Param { name } => {
                let found = match self.params.get_item(name)? {
                    Some(p) => Some(p),
                    None => match self.frozen {
                        Some(f) => f.get_item(name)?,
                        None => None,
                    },
                };
                let Some(p) = found else {
                    return Err(PyKeyError::new_err(format!("missing parameter `{name}` ({ty})")));
                };
                let shape = shape_of(&p)?;
                let want = b.shape(&ty.dims)?;
                if shape != want {
                    return Err(value_err(format!("parameter `{name}`: expected {ty}, got shape {shape:?}")));
                }
                if self.dt(ty.dtype) != ty.dtype {
                    self.cast(&p, ty.dtype)?
                } else {
                    p
                }
            }
            Op::Scalar { value, dtype } => self.jnp("asarray")?.call1((*value, self.jnp_dtype(*dtype)?))?,
            Op::Constant { values, dims, dtype } => {
                let flat = self.jnp("asarray")?.call1((PyList::new(py, values)?, self.jnp_dtype(*dtype)?))?;
                self.jnp("reshape")?.call1((flat, PyTuple::new(py, b.shape(dims)?)?))?
            }
            Op::Unary(u) => self.unary(*u, a[0])?,
            Op::Binary(op) => {
                let f = match op {
                    BinaryOp::Add => "add",
                    BinaryOp::Sub => "subtract",
                    BinaryOp::Mul => "multiply",
                    BinaryOp::Div => "divide",
                    BinaryOp::Pow => "power",
                    BinaryOp::Maximum => "maximum",
                    BinaryOp::Minimum => "minimum",
                };
                self.jnp(f)?.call1((a[0], a[1]))?
            }
            Op::MatMul => self.jnp("matmul")?.call1((a[0], a[1]))?,
            Op::Einsum { out } => {
                let (x, y) = (in_ty(0), in_ty(1));
                let mut letters: HashMap<String, char> = HashMap::new();
                let mut letter = |n: &str| {
                    let next = (b'a' + letters.len() as u8) as char;
                    *letters.entry(n.to_string()).or_insert(next)
                };
                let sx: String = x.dims.iter().map(|d| letter(&d.name)).collect();
                let sy: String = y.dims.iter().map(|d| letter(&d.name)).collect();
                let so: String = out.iter().map(|n| letter(n)).collect();
                self.jnp("einsum")?.call1((format!("{sx},{sy}->{so}"), a[0], a[1]))?
            }
            Op::Reduce { kind, dims } => {
                let t = in_ty(0);
                let axes = PyTuple::new(py, dims.iter().map(|d| axis(t, d)))?;
                let kw = PyDict::new(py);
                kw.set_item("axis", axes)?;
                let f = match kind {
                    ReduceKind::Sum => "sum",
                    ReduceKind::Mean => "mean",
                    ReduceKind::Max => "max",
                    ReduceKind::Min => "min",
                    ReduceKind::Var { ddof } => {
                        kw.set_item("ddof", *ddof)?;
                        "var"
                    }
                };
                self.jnp(f)?.call((a[0],), Some(&kw))?
            }
            Op::Softmax { dim } => {
                let kw = PyDict::new(py);
                kw.set_item("axis", axis(in_ty(0), dim))?;
                self.jx.nn.bind(py).getattr("softmax")?.call((a[0],), Some(&kw))?
            }
            Op::LayerNorm { dim, eps, affine } => {
                let t = in_ty(0);
                let ax = axis(t, dim) as i64 - t.rank() as i64;
                self.normalize(a, &[ax], *eps, *affine, &[ax], t.rank())?
            }
            Op::GroupNorm { groups, eps, affine } => {
                let t = in_ty(0);
                let shape = b.shape(&t.dims)?;
                let r = shape.len();
                let (c, l) = (shape[r - 2], shape[r - 1]);
                let mut grouped = shape[..r - 2].to_vec();
                grouped.extend([*groups, c / groups, l]);
                let xg = self.jnp("reshape")?.call1((a[0], PyTuple::new(py, &grouped)?))?;
                let normed = self.normalize(&[&xg], &[-2, -1], *eps, false, &[], 0)?;
                let x = self.jnp("reshape")?.call1((normed, PyTuple::new(py, &shape)?))?;
                if *affine {
                    let scale = self.jnp("reshape")?.call1((a[1], (c, 1)))?;
                    let bias = self.jnp("reshape")?.call1((a[2], (c, 1)))?;
                    x.mul(scale)?.add(bias)?
                } else {
                    x
                }
            }
            Op::Conv1d { stride, padding, dilation, .. } => {
                self.conv(a, ty, b, *stride, (*padding as i64, *padding as i64), 1, *dilation, false)?
            }
            Op::ConvTranspose1d { stride, padding, output_padding, dilation, .. } => {
                let k = b.size(&in_ty(1).dims[2])?;
                let edge = dilation * (k - 1);
                // PyTorch's transposed conv = conv over the stride-dilated input with the flipped kernel;
                // padding beyond the kernel span becomes negative padding (cropping), which lax accepts.
                let lo = edge as i64 - *padding as i64;
                let hi = lo + *output_padding as i64;
                self.conv(a, ty, b, 1, (lo, hi), *stride, *dilation, true)?
            }
            Op::Attention { heads, causal } => self.attention(a, in_ty(0), in_ty(1), in_ty(2), b, *heads, *causal)?,
            Op::Concat { dim } => {
                let kw = PyDict::new(py);
                kw.set_item("axis", axis(in_ty(0), dim))?;
                self.jnp("concatenate")?.call((PyList::new(py, a)?,), Some(&kw))?
            }
            Op::Slice { dim, start, len } => {
                let kw = PyDict::new(py);
                kw.set_item("axis", axis(in_ty(0), dim))?;
                self.lax("slice_in_dim")?.call((a[0], *start, start + len), Some(&kw))?
            }
            Op::Reshape { dims } => self.jnp("reshape")?.call1((a[0], PyTuple::new(py, b.shape(dims)?)?))?,
            Op::Transpose { order } => {
                let t = in_ty(0);
                let perm = PyTuple::new(py, order.iter().map(|n| axis(t, n)))?;
                self.jnp("transpose")?.call1((a[0], perm))?
            }
            Op::BroadcastTo { dims } => self.jnp("broadcast_to")?.call1((a[0], PyTuple::new(py, b.shape(dims)?)?))?,
            Op::Gather { dim } => {
                // data[(arange(P0)[:, None..], ..., idx)] -> P + I + S
                let (data_t, idx_t) = (in_ty(0), in_ty(1));
                let p = axis(data_t, dim);
                let idx_rank = idx_t.rank();
                let mut index: Vec<Bound<'py, PyAny>> = Vec::with_capacity(p + 1);
                for j in 0..p {
                    let n = b.size(&data_t.dims[j])?;
                    let mut shape = vec![1usize; idx_rank];
                    shape[j] = n;
                    let ar = self.jnp("arange")?.call1((n,))?;
                    index.push(self.jnp("reshape")?.call1((ar, PyTuple::new(py, &shape)?))?);
                }
                index.push(a[1].clone());
                a[0].get_item(PyTuple::new(py, index)?)?
            }
            Op::TopK { dim, k, largest, .. } => {
                let ax = axis(in_ty(0), dim) as i64;
                let moved = self.jnp("moveaxis")?.call1((a[0], ax, -1))?;
                let scores = if *largest { moved } else { moved.neg()? };
                let res = self.lax("top_k")?.call1((scores, *k))?;
                let idx = res.get_item(1)?;
                let idx = self.jnp("moveaxis")?.call1((idx, -1, ax))?;
                self.cast(&idx, DType::I32)?
            }
            Op::FarthestPointSample { k, .. } => self.farthest_point_sample(a[0], in_ty(0), ty, b, *k)?,
            Op::Sinusoidal { dim, max_period, order, shift } => {
                let half = b.size(dim)? / 2;
                let f32 = self.jnp("float32")?;
                let kw = PyDict::new(py);
                kw.set_item("dtype", &f32)?;
                let i = self.jnp("arange")?.call((half,), Some(&kw))?;
                let rate = -max_period.ln() / (half - shift) as f64;
                let freqs = self.jnp("exp")?.call1((i.mul(rate)?,))?;
                let t = self.jnp("asarray")?.call1((a[0], &f32))?;
                let t = self.jnp("expand_dims")?.call1((t, -1))?;
                let args = t.mul(freqs)?;
                let (s, c) = (self.jnp("sin")?.call1((&args,))?, self.jnp("cos")?.call1((&args,))?);
                let parts = match order {
                    SinCosOrder::CosSin => [c, s],
                    SinCosOrder::SinCos => [s, c],
                };
                let kw = PyDict::new(py);
                kw.set_item("axis", -1)?;
                let e = self.jnp("concatenate")?.call((PyList::new(py, parts)?,), Some(&kw))?;
                self.cast(&e, ty.dtype)?
            }
            Op::DimSize { dim, dtype } => {
                let n = b.size(&in_ty(0).dims[axis(in_ty(0), dim)])?;
                self.jnp("asarray")?.call1((n, self.jnp_dtype(*dtype)?))?
            }
            Op::StopGradient => self.lax("stop_gradient")?.call1((a[0],))?,
            Op::Cast { dtype } => self.cast(a[0], *dtype)?,
            Op::RandomNormal { dims, dtype } => {
                let shape = PyTuple::new(py, b.shape(dims)?)?;
                self.jx.random.bind(py).getattr("normal")?.call1((self.key(index)?, shape, self.jnp_dtype(*dtype)?))?
            }
            Op::RandomInt { dims, low, high } => {
                let shape = PyTuple::new(py, b.shape(dims)?)?;
                let i32 = self.jnp("int32")?;
                self.jx.random.bind(py).getattr("randint")?.call1((self.key(index)?, shape, *low, *high, i32))?
            }
            Op::Dropout { rate } => {
                if !self.train || *rate == 0.0 {
                    a[0].clone()
                } else {
                    let shape = a[0].getattr("shape")?;
                    let keep =
                        self.jx.random.bind(py).getattr("bernoulli")?.call1((self.key(index)?, 1.0 - rate, shape))?;
                    let scaled = a[0].div(1.0 - rate)?;
                    let zero = self.jnp("zeros_like")?.call1((a[0],))?;
                    self.jnp("where")?.call1((keep, scaled, zero))?
                }
            }
        })
    }

    fn unary(&self, u: UnaryOp, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let nn = self.jx.nn.bind(self.py);
        Ok(match u {
            UnaryOp::Neg => self.jnp("negative")?.call1((x,))?,
            UnaryOp::Exp => self.jnp("exp")?.call1((x,))?,
            UnaryOp::Log => self.jnp("log")?.call1((x,))?,
            UnaryOp::Sqrt => self.jnp("sqrt")?.call1((x,))?,
            UnaryOp::Rsqrt => self.lax("rsqrt")?.call1((x,))?,
            UnaryOp::Abs => self.jnp("abs")?.call1((x,))?,
            UnaryOp::Square => self.jnp("square")?.call1((x,))?,
            UnaryOp::Tanh => self.jnp("tanh")?.call1((x,))?,
            UnaryOp::Sin => self.jnp("sin")?.call1((x,))?,
            UnaryOp::Cos => self.jnp("cos")?.call1((x,))?,
            UnaryOp::Sigmoid => nn.getattr("sigmoid")?.call1((x,))?,
            UnaryOp::Relu => nn.getattr("relu")?.call1((x,))?,
            UnaryOp::Gelu | UnaryOp::GeluTanh => {
                let kw = PyDict::new(self.py);
                kw.set_item("approximate", u == UnaryOp::GeluTanh)?;
                nn.getattr("gelu")?.call((x,), Some(&kw))?
            }
            UnaryOp::Silu => nn.getattr("silu")?.call1((x,))?,
            UnaryOp::Mish => nn.getattr("mish")?.call1((x,))?,
            UnaryOp::Softplus => nn.getattr("softplus")?.call1((x,))?,
        })
    }

    /// Farthest point sampling of `k` points along axis -2 of `x [..., n, c]`, starting from point 0; each step
    /// picks the argmax (lowest index on ties) of the squared distance to the nearest point picked so far.
    fn farthest_point_sample(
        &self,
        x: &Bound<'py, PyAny>,
        x_ty: &TensorType,
        out_ty: &TensorType,
        b: &Bindings,
        k: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = self.py;
        let shape = b.shape(&x_ty.dims)?;
        let r = shape.len();
        let (n, c) = (shape[r - 2], shape[r - 1]);
        // One explicit batch axis, so the loop body is the same code for any number of leading dims.
        let lead: usize = shape[..r - 2].iter().product();
        // Indices carry no gradient, and f32 keeps the picks independent of a bf16 compute dtype.
        let x = self.lax("stop_gradient")?.call1((x,))?;
        let pts = self.jnp("reshape")?.call1((x.call_method1("astype", (self.jnp("float32")?,))?, (lead, n, c)))?;
        let kw = PyDict::new(py);
        kw.set_item("dtype", self.jnp("int32")?)?;
        // Slot 0 stays 0: the first pick. The distances start at inf so the first minimum is the distance itself.
        let idx0 = self.jnp("zeros")?.call(((lead, k),), Some(&kw))?;
        let kw = PyDict::new(py);
        kw.set_item("dtype", self.jnp("float32")?)?;
        let dist0 = self.jnp("full")?.call(((lead, n), f64::INFINITY), Some(&kw))?;
        // fori_loop calls back into Python with tracers, so the body holds owned handles rather than borrows.
        let jnp = self.jx.jnp.clone_ref(py);
        let pts = pts.unbind();
        let body = PyCFunction::new_closure(py, Some(c"farthest_point_step"), None, move |args, _| {
            let py = args.py();
            let (jnp, pts) = (jnp.bind(py), pts.bind(py));
            let (i, carry) = (args.get_item(0)?, args.get_item(1)?);
            let (idx, dist) = (carry.get_item(0)?, carry.get_item(1)?);
            let last = idx.get_item((PySlice::full(py), i.sub(1)?))?;
            let last = jnp.getattr("reshape")?.call1((last, (lead, 1, 1)))?;
            let p = jnp.getattr("take_along_axis")?.call1((pts, last, 1))?;
            let kw = PyDict::new(py);
            kw.set_item("axis", -1)?;
            let d = jnp.getattr("sum")?.call((jnp.getattr("square")?.call1((pts.sub(p)?,))?,), Some(&kw))?;
            let dist = jnp.getattr("minimum")?.call1((dist, d))?;
            let next = jnp.getattr("argmax")?.call((&dist,), Some(&kw))?;
            let next = next.call_method1("astype", (jnp.getattr("int32")?,))?;
            let idx = idx.getattr("at")?.get_item((PySlice::full(py), i))?.call_method1("set", (next,))?;
            PyResult::Ok(PyTuple::new(py, [idx, dist])?.into_any().unbind())
        })?;
        let res = self.lax("fori_loop")?.call1((1, k, body, (idx0, dist0)))?;
        self.jnp("reshape")?.call1((res.get_item(0)?, PyTuple::new(py, b.shape(&out_ty.dims)?)?))
    }

    /// (x - mean) / sqrt(var + eps) over `axes`, in f32 even when compute is lower precision;
    /// with `affine`, `a[1]` and `a[2]` scale and shift along `param_axes` (negative axes of a rank-`rank` x).
    fn normalize(
        &self,
        a: &[&Bound<'py, PyAny>],
        axes: &[i64],
        eps: f64,
        affine: bool,
        param_axes: &[i64],
        rank: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = self.py;
        let x = a[0];
        let orig = x.getattr("dtype")?;
        let x32 = x.call_method1("astype", (self.jnp("float32")?,))?;
        let kw = PyDict::new(py);
        kw.set_item("axis", PyTuple::new(py, axes)?)?;
        kw.set_item("keepdims", true)?;
        let mean = self.jnp("mean")?.call((&x32,), Some(&kw))?;
        let centered = x32.sub(&mean)?;
        let var = self.jnp("mean")?.call((self.jnp("square")?.call1((&centered,))?,), Some(&kw))?;
        let inv = self.lax("rsqrt")?.call1((var.add(eps)?,))?;
        let mut y = centered.mul(inv)?.call_method1("astype", (orig,))?;
        if affine {
            // Scale/bias are [d]; reshape so they broadcast along their axis.
            let ax = (param_axes[0] + rank as i64) as usize;
            let mut shape = vec![1i64; rank - ax];
            shape[0] = -1;
            let s = self.jnp("reshape")?.call1((a[1], PyTuple::new(py, &shape)?))?;
            let bias = self.jnp("reshape")?.call1((a[2], PyTuple::new(py, &shape)?))?;
            y = y.mul(s)?.add(bias)?;
        }
        Ok(y)
    }

    #[allow(clippy::too_many_arguments)]
    fn conv(
        &self,
        a: &[&Bound<'py, PyAny>],
        out_ty: &TensorType,
        b: &Bindings,
        stride: usize,
        pad: (i64, i64),
        lhs_dilation: usize,
        rhs_dilation: usize,
        transpose: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = self.py;
        let x = a[0];
        let xs = shape_of(x)?;
        let r = xs.len();
        // lax wants exactly one batch dimension: fold the leading ones (or add one).
        let lead: usize = xs[..r - 2].iter().product();
        let x3 = self.jnp("reshape")?.call1((x, (lead, xs[r - 2], xs[r - 1])))?;
        let w = if transpose {
            let flipped = self.jnp("flip")?.call1((a[1], 2))?;
            self.jnp("transpose")?.call1((flipped, (1, 0, 2)))?
        } else {
            a[1].clone()
        };
        // As K strided slices of the padded (and, for a transposed conv, stride-dilated) input and one
        // contraction over (channel, tap), not lax.conv_general_dilated: XLA's CPU convolution is pathological
        // when the sequence is not much longer than the kernel (the U-Net's deepest level, length 4 with kernel
        // 5: 44 ms against 2 ms as a contraction at batch 32, 256 channels), and the contraction costs the same
        // FLOPs on every backend.
        let (n, c, h) = (lead, xs[r - 2] as i64, xs[r - 1] as i64);
        let taps = shape_of(&w)?[2] as i64;
        let zero = self.jnp("zeros")?.call1(((), x3.getattr("dtype")?))?;
        let dilate = lhs_dilation as i64 - 1;
        let config = PyList::new(py, [(0i64, 0i64, 0i64), (0, 0, 0), (pad.0, pad.1, dilate)])?;
        let xp = self.lax("pad")?.call1((&x3, zero, config))?;
        let span = (h - 1) * (dilate + 1) + 1 + pad.0 + pad.1;
        let reach = (taps - 1) * rhs_dilation as i64;
        let out_len = (span - reach - 1) / stride as i64 + 1;
        let mut cols = Vec::with_capacity(taps as usize);
        for k in 0..taps {
            let start = k * rhs_dilation as i64;
            let end = start + (out_len - 1) * stride as i64 + 1;
            let col = self.lax("slice")?.call1((&xp, (0, 0, start), (n as i64, c, end), (1, 1, stride)))?;
            cols.push(col);
        }
        let kw = PyDict::new(py);
        kw.set_item("axis", 2)?;
        let cols = self.jnp("stack")?.call((PyList::new(py, cols)?,), Some(&kw))?;
        let mut y = self.jnp("einsum")?.call1(("nckl,ock->nol", cols, w))?;
        if let Some(bias) = a.get(2) {
            y = y.add(self.jnp("reshape")?.call1((*bias, (-1, 1)))?)?;
        }
        self.jnp("reshape")?.call1((y, PyTuple::new(py, b.shape(&out_ty.dims)?)?))
    }

    #[allow(clippy::too_many_arguments)]
    fn attention(
        &self,
        a: &[&Bound<'py, PyAny>],
        qt: &TensorType,
        kt: &TensorType,
        vt: &TensorType,
        b: &Bindings,
        heads: usize,
        causal: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = self.py;
        let split = |x: &Bound<'py, PyAny>, t: &TensorType| -> PyResult<Bound<'py, PyAny>> {
            let mut s = b.shape(&t.dims)?;
            let e = s.pop().expect("rank >= 2");
            s.extend([heads, e / heads]);
            self.jnp("reshape")?.call1((x, PyTuple::new(py, &s)?))
        };
        let (q, k, v) = (split(a[0], qt)?, split(a[1], kt)?, split(a[2], vt)?);
        let head_dim = b.size(qt.dims.last().expect("rank"))? / heads;
        let logits = self.jnp("einsum")?.call1(("...qhd,...khd->...hqk", q, k))?;
        let mut logits = logits.mul(1.0 / (head_dim as f64).sqrt())?;
        if causal {
            let (tq, tk) = (b.size(&qt.dims[qt.rank() - 2])?, b.size(&kt.dims[kt.rank() - 2])?);
            let ones = self.jnp("ones")?.call1(((tq, tk), self.jnp("bool_")?))?;
            let mask = self.jnp("tril")?.call1((ones,))?;
            let neg = self.jnp("finfo")?.call1((logits.getattr("dtype")?,))?.getattr("min")?;
            logits = self.jnp("where")?.call1((mask, logits, neg))?;
        }
        let kw = PyDict::new(py);
        kw.set_item("axis", -1)?;
        let w = self.jx.nn.bind(py).getattr("softmax")?.call((logits,), Some(&kw))?;
        let o = self.jnp("einsum")?.call1(("...hqk,...khd->...qhd", w, v))?;
        let mut out = b.shape(&qt.dims)?;
        *out.last_mut().expect("rank") = b.size(vt.dims.last().expect("rank"))?;
        self.jnp("reshape")?.call1((o, PyTuple::new(py, &out)?))
    }
}

/// Draws one parameter from its initialiser with `key`.
pub fn init_param<'py>(
    py: Python<'py>,
    jx: &Jax,
    key: &Bound<'py, PyAny>,
    init: &Init,
    shape: &[usize],
    dtype: DType,
) -> PyResult<Bound<'py, PyAny>> {
    let jnp = jx.jnp.bind(py);
    let random = jx.random.bind(py);
    let dt = jnp.getattr(dtype.numpy_name())?;
    let shape = PyTuple::new(py, shape)?;
    let uniform = |lo: f64, hi: f64| -> PyResult<Bound<'py, PyAny>> {
        let kw = PyDict::new(py);
        kw.set_item("minval", lo)?;
        kw.set_item("maxval", hi)?;
        random.getattr("uniform")?.call((key, &shape, &dt), Some(&kw))
    };
    match init {
        Init::Zeros => jnp.call_method1("zeros", (&shape, &dt)),
        Init::Ones => jnp.call_method1("ones", (&shape, &dt)),
        Init::Constant { value } => jnp.call_method1("full", (&shape, *value, &dt)),
        Init::Normal { std } => random.call_method1("normal", (key, &shape, &dt))?.mul(*std),
        Init::TruncatedNormal { std } => {
            random.call_method1("truncated_normal", (key, -2.0, 2.0, &shape, &dt))?.mul(*std)
        }
        Init::Uniform { low, high } => uniform(*low, *high),
        Init::XavierUniform { fan_in, fan_out } => {
            let a = (6.0 / (*fan_in + *fan_out) as f64).sqrt();
            uniform(-a, a)
        }
        Init::TorchDefault { fan_in } => {
            let a = 1.0 / (*fan_in as f64).sqrt();
            uniform(-a, a)
        }
    }
}
