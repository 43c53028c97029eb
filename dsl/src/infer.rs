//! Shape and dtype inference: one rule per op. A broken rule becomes a `SpecError` that names the layer path,
//! the op and every shape involved, so a bad spec is rejected before any Python runs.

use crate::error::{Result, SpecError};
use crate::graph::{Op, ReduceKind};
use crate::types::{DType, Dim, Size, TensorType};

struct Ctx<'a> {
    path: &'a str,
    op: String,
    inputs: &'a [&'a TensorType],
}

impl Ctx<'_> {
    fn err<T>(&self, message: impl Into<String>) -> Result<T> {
        let shapes: Vec<String> = self.inputs.iter().map(|t| t.to_string()).collect();
        let mut m = message.into();
        if !shapes.is_empty() {
            m.push_str(&format!(" (inputs: {})", shapes.join(", ")));
        }
        Err(SpecError::op(self.path, &self.op, m))
    }

    fn arity(&self, allowed: &[usize]) -> Result<()> {
        if allowed.contains(&self.inputs.len()) {
            Ok(())
        } else {
            self.err(format!("takes {allowed:?} inputs, got {}", self.inputs.len()))
        }
    }

    fn axis(&self, t: &TensorType, name: &str) -> Result<usize> {
        match t.axis(name) {
            Some(a) => Ok(a),
            None => self.err(format!("no dimension named `{name}` in {t}")),
        }
    }

    fn float(&self, t: &TensorType) -> Result<()> {
        if t.dtype.is_float() {
            Ok(())
        } else {
            self.err(format!("needs a floating-point tensor, got {t}"))
        }
    }

    fn same_dtype(&self) -> Result<DType> {
        let d = self.inputs[0].dtype;
        if let Some(t) = self.inputs.iter().find(|t| t.dtype != d) {
            return self.err(format!("dtypes differ: {} and {}", d, t.dtype));
        }
        Ok(d)
    }

    fn known(&self, d: &Dim) -> Result<usize> {
        match d.size {
            Size::Known(n) => Ok(n),
            Size::Sym(ref s) => self.err(format!("dimension `{}` must have a known size here, not symbol {s}", d.name)),
        }
    }
}

/// Numpy broadcasting of trailing dimensions, where aligned dimensions must also share a name
/// (or one of them is a size-1 dimension).
fn broadcast(cx: &Ctx, a: &TensorType, b: &TensorType) -> Result<Vec<Dim>> {
    let n = a.rank().max(b.rank());
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let da = (i + a.rank()).checked_sub(n).map(|j| &a.dims[j]);
        let db = (i + b.rank()).checked_sub(n).map(|j| &b.dims[j]);
        let d = match (da, db) {
            (Some(x), None) | (None, Some(x)) => x.clone(),
            (Some(x), Some(y)) if x == y => x.clone(),
            (Some(x), Some(y)) if y.size == Size::Known(1) => x.clone(),
            (Some(x), Some(y)) if x.size == Size::Known(1) => y.clone(),
            (Some(x), Some(y)) => {
                return cx.err(format!("cannot broadcast dimension {x} against {y} ({a} with {b})"));
            }
            (None, None) => unreachable!(),
        };
        out.push(d);
    }
    Ok(out)
}

/// Checks that two lists of dimensions describe the same number of elements.
fn same_numel(cx: &Ctx, from: &[Dim], to: &[Dim]) -> Result<()> {
    let split = |ds: &[Dim]| {
        let mut known = 1usize;
        let mut syms: Vec<String> = vec![];
        for d in ds {
            match &d.size {
                Size::Known(n) => known *= n,
                Size::Sym(s) => syms.push(s.clone()),
            }
        }
        syms.sort();
        (known, syms)
    };
    if split(from) != split(to) {
        let show = |ds: &[Dim]| ds.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ");
        return cx.err(format!("element counts differ: [{}] vs [{}]", show(from), show(to)));
    }
    Ok(())
}

fn unique_names(cx: &Ctx, dims: &[Dim]) -> Result<()> {
    for (i, d) in dims.iter().enumerate() {
        if dims[..i].iter().any(|e| e.name == d.name) {
            return cx.err(format!("dimension name `{}` appears twice", d.name));
        }
    }
    Ok(())
}

fn conv_out_len(cx: &Ctx, len: &Dim, k: usize, stride: usize, pad: usize, dil: usize) -> Result<usize> {
    let l = cx.known(len)?;
    let span = dil * (k - 1) + 1;
    if l + 2 * pad < span {
        return cx.err(format!("length {l} (+2x{pad} padding) is shorter than the kernel span {span}"));
    }
    Ok((l + 2 * pad - span) / stride + 1)
}

/// Infers the result type of `op` applied to `inputs`; `path` names the layer for messages.
pub fn infer(op: &Op, inputs: &[&TensorType], path: &str) -> Result<TensorType> {
    let cx = Ctx { path, op: op.kind(), inputs };
    let x = inputs.first().copied();
    match op {
        Op::Input { .. } | Op::Param { .. } | Op::Scalar { .. } | Op::Constant { .. } => {
            cx.err("leaf ops are created by the builder, not inferred")
        }
        Op::Unary(_) | Op::StopGradient => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            if matches!(op, Op::Unary(_)) {
                cx.float(x)?;
            }
            Ok(x.clone())
        }
        Op::Dropout { rate } => {
            cx.arity(&[1])?;
            if !(0.0..1.0).contains(rate) {
                return cx.err(format!("rate {rate} is outside [0, 1)"));
            }
            cx.float(x.unwrap())?;
            Ok(x.unwrap().clone())
        }
        Op::DimSize { dim, dtype } => {
            cx.arity(&[1])?;
            cx.axis(x.unwrap(), dim)?;
            Ok(TensorType::scalar(*dtype))
        }
        Op::Cast { dtype } => {
            cx.arity(&[1])?;
            Ok(x.unwrap().with_dtype(*dtype))
        }
        Op::Binary(_) => {
            cx.arity(&[2])?;
            let dtype = cx.same_dtype()?;
            Ok(TensorType::new(dtype, broadcast(&cx, inputs[0], inputs[1])?))
        }
        Op::MatMul => {
            cx.arity(&[2])?;
            let (a, b) = (inputs[0], inputs[1]);
            let dtype = cx.same_dtype()?;
            if a.rank() < 1 || b.rank() != 2 {
                return cx.err(format!("needs a[..., k] and b[k, n], got {a} and {b}"));
            }
            let (k1, k2) = (a.last().unwrap(), &b.dims[0]);
            if k1 != k2 {
                return cx.err(format!("contracted dimensions differ: {k1} in {a} vs {k2} in {b}"));
            }
            let mut dims = a.dims[..a.rank() - 1].to_vec();
            dims.push(b.dims[1].clone());
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(dtype, dims))
        }
        Op::Einsum { out } => {
            cx.arity(&[2])?;
            let dtype = cx.same_dtype()?;
            let all: Vec<&Dim> = inputs.iter().flat_map(|t| t.dims.iter()).collect();
            for d in &all {
                if let Some(e) = all.iter().find(|e| e.name == d.name && e.size != d.size) {
                    return cx.err(format!("dimension `{}` has two sizes: {} and {}", d.name, d.size, e.size));
                }
            }
            let mut dims = vec![];
            for name in out {
                match all.iter().find(|d| &d.name == name) {
                    Some(d) => dims.push((*d).clone()),
                    None => return cx.err(format!("output dimension `{name}` is in neither input")),
                }
            }
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(dtype, dims))
        }
        Op::Reduce { kind, dims } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            if matches!(kind, ReduceKind::Mean | ReduceKind::Var { .. }) {
                cx.float(x)?;
            }
            if dims.is_empty() {
                return cx.err("names no dimension to reduce");
            }
            for d in dims {
                cx.axis(x, d)?;
            }
            let kept = x.dims.iter().filter(|d| !dims.contains(&d.name)).cloned().collect();
            Ok(TensorType::new(x.dtype, kept))
        }
        Op::Softmax { dim } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            cx.float(x)?;
            cx.axis(x, dim)?;
            Ok(x.clone())
        }
        Op::LayerNorm { dim, eps, affine } => {
            cx.arity(if *affine { &[3] } else { &[1] })?;
            let x = x.unwrap();
            cx.float(x)?;
            if *eps <= 0.0 {
                return cx.err(format!("eps must be positive, got {eps}"));
            }
            let d = x.dim(dim).cloned();
            let Some(d) = d else {
                return cx.err(format!("no dimension named `{dim}` in {x}"));
            };
            if *affine {
                for p in &inputs[1..] {
                    if p.dims != vec![d.clone()] {
                        return cx.err(format!("scale and bias must be [{d}], got {p}"));
                    }
                }
            }
            Ok(x.clone())
        }
        Op::GroupNorm { groups, eps, affine } => {
            cx.arity(if *affine { &[3] } else { &[1] })?;
            let x = x.unwrap();
            cx.float(x)?;
            if x.rank() < 2 {
                return cx.err(format!("needs [..., channels, length], got {x}"));
            }
            let c = &x.dims[x.rank() - 2];
            let nc = cx.known(c)?;
            if *groups == 0 || nc % groups != 0 {
                return cx.err(format!("{groups} groups do not divide {nc} channels"));
            }
            if *eps <= 0.0 {
                return cx.err(format!("eps must be positive, got {eps}"));
            }
            if *affine {
                for p in &inputs[1..] {
                    if p.dims != vec![c.clone()] {
                        return cx.err(format!("scale and bias must be [{c}], got {p}"));
                    }
                }
            }
            Ok(x.clone())
        }
        Op::Conv1d { stride, padding, dilation, out_length }
        | Op::ConvTranspose1d { stride, padding, dilation, out_length, .. } => {
            let transpose = matches!(op, Op::ConvTranspose1d { .. });
            cx.arity(&[2, 3])?;
            let dtype = cx.same_dtype()?;
            let (x, w) = (inputs[0], inputs[1]);
            if x.rank() < 2 || w.rank() != 3 {
                return cx.err(format!("needs x[..., c_in, length] and a rank-3 weight, got {x} and {w}"));
            }
            if *stride == 0 || *dilation == 0 {
                return cx.err("stride and dilation must be at least 1");
            }
            let c_in = &x.dims[x.rank() - 2];
            let len = &x.dims[x.rank() - 1];
            // Conv1d weight [c_out, c_in, k]; ConvTranspose1d weight [c_in, c_out, k] (PyTorch layouts).
            let (w_in, w_out) = if transpose { (&w.dims[0], &w.dims[1]) } else { (&w.dims[1], &w.dims[0]) };
            if w_in != c_in {
                return cx.err(format!("input channels {c_in} of {x} do not match weight in-channels {w_in} of {w}"));
            }
            if let Some(b) = inputs.get(2) {
                if b.dims != vec![w_out.clone()] {
                    return cx.err(format!("bias must be [{w_out}], got {b}"));
                }
            }
            let k = cx.known(&w.dims[2])?;
            let l_out = if let Op::ConvTranspose1d { output_padding, .. } = op {
                let l = cx.known(len)?;
                if *output_padding >= (*stride).max(*dilation) {
                    return cx.err(format!("output_padding {output_padding} must be below stride or dilation"));
                }
                let full = (l - 1) * stride + dilation * (k - 1) + output_padding + 1;
                if full <= 2 * padding {
                    return cx.err(format!("padding {padding} leaves no output"));
                }
                full - 2 * padding
            } else {
                conv_out_len(&cx, len, k, *stride, *padding, *dilation)?
            };
            let mut dims = x.dims[..x.rank() - 2].to_vec();
            dims.push(w_out.clone());
            dims.push(Dim::new(out_length.clone(), l_out));
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(dtype, dims))
        }
        Op::Attention { heads, .. } => {
            cx.arity(&[3])?;
            let dtype = cx.same_dtype()?;
            cx.float(inputs[0])?;
            let (q, k, v) = (inputs[0], inputs[1], inputs[2]);
            if q.rank() < 2 || k.rank() != q.rank() || v.rank() != q.rank() {
                return cx.err("q, k and v need the same rank >= 2: [..., seq, features]");
            }
            let r = q.rank();
            if q.dims[..r - 2] != k.dims[..r - 2] || q.dims[..r - 2] != v.dims[..r - 2] {
                return cx.err("q, k and v must share their leading dimensions");
            }
            if q.dims[r - 1] != k.dims[r - 1] {
                return cx.err(format!("query features {} differ from key features {}", q.dims[r - 1], k.dims[r - 1]));
            }
            if k.dims[r - 2] != v.dims[r - 2] {
                return cx.err(format!("keys have {} positions, values {}", k.dims[r - 2], v.dims[r - 2]));
            }
            for t in [q, v] {
                let e = cx.known(&t.dims[r - 1])?;
                if *heads == 0 || e % heads != 0 {
                    return cx.err(format!("{heads} heads do not divide {e} features"));
                }
            }
            let mut dims = q.dims[..r - 1].to_vec();
            dims.push(v.dims[r - 1].clone());
            Ok(TensorType::new(dtype, dims))
        }
        Op::Concat { dim } => {
            if inputs.len() < 2 {
                return cx.err("needs at least two inputs");
            }
            let dtype = cx.same_dtype()?;
            let a = inputs[0];
            let ax = cx.axis(a, dim)?;
            let mut total = 0;
            for t in inputs {
                let bx = cx.axis(t, dim)?;
                let same_rest =
                    t.rank() == a.rank() && bx == ax && (0..a.rank()).all(|i| i == ax || t.dims[i] == a.dims[i]);
                if !same_rest {
                    return cx.err(format!("all inputs must match except along `{dim}`: {a} vs {t}"));
                }
                total += cx.known(&t.dims[bx])?;
            }
            let mut dims = a.dims.clone();
            dims[ax] = Dim::new(dim.clone(), total);
            Ok(TensorType::new(dtype, dims))
        }
        Op::Slice { dim, start, len } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            let ax = cx.axis(x, dim)?;
            let n = cx.known(&x.dims[ax])?;
            if *len == 0 || start + len > n {
                return cx.err(format!("slice [{start}, {}) is outside `{dim}` of size {n}", start + len));
            }
            let mut dims = x.dims.clone();
            dims[ax] = Dim::new(dim.clone(), *len);
            Ok(TensorType::new(x.dtype, dims))
        }
        Op::Reshape { dims } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            unique_names(&cx, dims)?;
            same_numel(&cx, &x.dims, dims)?;
            Ok(TensorType::new(x.dtype, dims.clone()))
        }
        Op::Transpose { order } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            if order.len() != x.rank() {
                return cx.err(format!("order {order:?} must name all {} dimensions of {x}", x.rank()));
            }
            let mut dims = vec![];
            for name in order {
                dims.push(x.dims[cx.axis(x, name)?].clone());
            }
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(x.dtype, dims))
        }
        Op::BroadcastTo { dims } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            let target = TensorType::new(x.dtype, dims.clone());
            unique_names(&cx, dims)?;
            let b = broadcast(&cx, x, &target)?;
            if b != *dims {
                return cx.err(format!("{x} does not broadcast to {target}"));
            }
            Ok(target)
        }
        Op::Gather { dim } => {
            cx.arity(&[2])?;
            let (data, idx) = (inputs[0], inputs[1]);
            if idx.dtype != DType::I32 {
                return cx.err(format!("indices must be i32, got {idx}"));
            }
            let ax = cx.axis(data, dim)?;
            let prefix = &data.dims[..ax];
            if idx.rank() < ax || idx.dims[..ax] != *prefix {
                return cx.err(format!("indices {idx} must start with the dimensions before `{dim}` in {data}"));
            }
            let mut dims = idx.dims.clone();
            dims.extend_from_slice(&data.dims[ax + 1..]);
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(data.dtype, dims))
        }
        Op::TopK { dim, k, out_dim, .. } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            let ax = cx.axis(x, dim)?;
            let n = cx.known(&x.dims[ax])?;
            if *k == 0 || *k > n {
                return cx.err(format!("k = {k} must be in 1..={n} (size of `{dim}`)"));
            }
            let mut dims = x.dims.clone();
            dims[ax] = Dim::new(out_dim.clone(), *k);
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(DType::I32, dims))
        }
        Op::FarthestPointSample { dim, k, out_dim } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            cx.float(x)?;
            let r = x.rank();
            if r < 2 {
                return cx.err(format!("needs points and coordinates [..., {dim}, coord], got {x}"));
            }
            let ax = cx.axis(x, dim)?;
            // The lowering reads the last axis as the coordinates and the one before it as the points.
            if ax != r - 2 {
                let (before, last) = (&x.dims[r - 2].name, &x.dims[r - 1].name);
                return cx.err(format!(
                    "`{dim}` must be the second-to-last dimension (points, then coordinates `{last}`), \
                     but the second-to-last of {x} is `{before}`"
                ));
            }
            let n = cx.known(&x.dims[ax])?;
            if *k == 0 || *k > n {
                return cx.err(format!("k = {k} must be in 1..={n} (size of `{dim}`)"));
            }
            let mut dims = x.dims[..ax].to_vec();
            dims.push(Dim::new(out_dim.clone(), *k));
            unique_names(&cx, &dims)?;
            Ok(TensorType::new(DType::I32, dims))
        }
        Op::Sinusoidal { dim, shift, .. } => {
            cx.arity(&[1])?;
            let x = x.unwrap();
            let n = cx.known(dim)?;
            if n % 2 != 0 || n / 2 <= *shift {
                return cx.err(format!("embedding size {n} must be even and above {}", 2 * shift));
            }
            let mut dims = x.dims.clone();
            dims.push(dim.clone());
            unique_names(&cx, &dims)?;
            let dtype = if x.dtype.is_float() { x.dtype } else { DType::F32 };
            Ok(TensorType::new(dtype, dims))
        }
        Op::RandomNormal { dims, dtype } => {
            cx.arity(&[0])?;
            if !dtype.is_float() {
                return cx.err(format!("normal noise must be floating point, got {dtype}"));
            }
            unique_names(&cx, dims)?;
            Ok(TensorType::new(*dtype, dims.clone()))
        }
        Op::RandomInt { dims, low, high } => {
            cx.arity(&[0])?;
            if low >= high {
                return cx.err(format!("empty range [{low}, {high})"));
            }
            unique_names(&cx, dims)?;
            Ok(TensorType::new(DType::I32, dims.clone()))
        }
    }
}
